"""MCAP recordings (ROS 2 bags, Foxglove): reading them as sequences, and writing sequences and results.

Reading: ``reader`` (the ``READER`` registered in ``recon.io.FORMATS``) chooses the topics (``topics``),
builds or loads the recording's index (``index``, ``cache``; ``records`` parses the MCAP records) and
decodes frames lazily (``loader``, ``fetch``, ``messages``); ``tf`` turns transforms into camera poses.
Writing: ``write`` (a sequence as ROS 2 messages, for ``recon convert``) and ``results`` (a run's results
as Foxglove messages). The ``mcap`` packages are imported only when a recording is read or written.
"""
