"""The export stage: the run's final files (``files``: mesh, trajectories, pose graph, plot), the results MCAP
(``mcap``), report.json (``report``) and its HTML page and trajectory plot (``html``): the page's verdict and key
figures (``verdict``), its pictures (``figures``: the mesh views of ``views``, the plots of ``plots``)."""
