"""Files recon reads and writes whole: trajectories and pose graphs, meshes, checkpoints, JSON, text tables.

``trajectory`` (TUM, KITTI, Open3D ``.log``, g2o), ``mesh`` (PLY, OBJ, GLB), ``checkpoint`` (model
weights), ``json`` (JSON with numpy values), ``text`` (the numeric text tables and 4x4 pose files of the
dataset layouts) and ``atomic``: the temporary-file-then-rename writes every writer in recon goes through.
"""
