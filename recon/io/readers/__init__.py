"""The RGB-D sequence readers, one module per folder layout, and the helpers they share.

Each layout module (``tum``, ``frames``, ``scannet``, ``open3d_folder``, ``generic``) exposes ``READER``,
registered in ``recon.io.FORMATS``. Shared: ``options`` (option names and values), ``intrinsics``
(presets, parsing, the recording's own), ``files`` (listing and sorting), ``images`` (decoding colour and
depth) and ``loader`` (the lazy ``FrameLoader`` and the ``Sequence`` a folder reader returns).
"""
