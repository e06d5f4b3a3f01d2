"""recon: offline RGB-D reconstruction around the UnsupervisedR&R pairwise registration model."""

from typing import Any

from recon.types import Frame, Intrinsics, PairResult, Sequence, Trajectory

__version__ = "0.1.0"
__all__ = ["Frame", "Intrinsics", "PairResult", "Sequence", "Trajectory", "open_sequence", "__version__"]


def __getattr__(name: str) -> Any:
    # Lazy so that importing recon.geometry or recon.types does not load OpenCV and every reader.
    if name == "open_sequence":
        from recon.io import open_sequence

        return open_sequence
    raise AttributeError(f"module 'recon' has no attribute {name!r}")
