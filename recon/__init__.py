"""recon: offline RGB-D reconstruction around the UnsupervisedR&R pairwise registration model."""

from recon.io import open_sequence
from recon.types import Frame, Intrinsics, Sequence, Trajectory

__version__ = "0.1.0"
__all__ = ["Frame", "Intrinsics", "Sequence", "Trajectory", "open_sequence", "__version__"]
