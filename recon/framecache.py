"""Decoded frames by index: the one frame cache every stage, the trainer's evaluation and the benchmarks read through.

A keyframe takes part in several edges and loop candidates, so decoding it once per stage matters; a frame that
cannot be decoded is reported, not fatal.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from collections.abc import Callable

import numpy as np

from recon.errors import InputError
from recon.types import Frame, Sequence

logger = logging.getLogger(__name__)

FrameGetter = Callable[[int], "Frame | None"]
"""Frame index -> decoded ``Frame``, or None where the frame cannot be decoded."""


class FrameCache:
    """Decoded frames of a sequence by index, the ``capacity`` most recently used kept (LRU).

    ``get(i)`` returns None (and records the reason in ``unreadable``) for a frame whose images cannot
    be decoded, so that one corrupt file is reported rather than fatal. ``decodes`` counts decodes;
    ``on_decode(index, frame)`` sees each frame decoded (a later stage's ``recon.stages.fuse.HeldFrames``).
    """

    def __init__(
        self, sequence: Sequence, capacity: int = 32, on_decode: Callable[[int, Frame], None] | None = None
    ) -> None:
        self.sequence = sequence
        self.capacity = max(int(capacity), 1)
        self.on_decode = on_decode
        self._cache: OrderedDict[int, Frame | None] = OrderedDict()
        self.decodes = 0
        self.unreadable: dict[int, str] = {}
        self._errors: dict[int, InputError] = {}

    def __call__(self, index: int) -> Frame | None:
        return self.get(index)

    def get(self, index: int) -> Frame | None:
        index = int(index)
        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        self.decodes += 1
        try:
            frame: Frame | None = self.sequence[index]
        except InputError as exc:
            logger.warning("frame %d cannot be read: %s", index, exc)
            self.unreadable[index] = str(exc)
            self._errors[index] = exc
            frame = None
        if frame is not None and self.on_decode is not None:
            self.on_decode(index, frame)
        self._cache[index] = frame
        if len(self._cache) > self.capacity:
            self._cache.popitem(last=False)
        return frame

    def require(self, index: int) -> Frame:
        """``get`` for a frame that must be readable: the reader's InputError (naming the file) otherwise."""
        frame = self.get(index)
        if frame is None:
            error = self._errors.get(int(index))
            raise error if error is not None else InputError(self.sequence.source, f"frame {index} cannot be read")
        return frame


def valid_depth_pixels(frame: Frame | None, depth_max: float = np.inf) -> int:
    """Pixels with finite depth in (0, depth_max] metres; 0 for a missing frame."""
    if frame is None:
        return 0
    d = frame.depth
    return int(np.count_nonzero(np.isfinite(d) & (d > 0) & (d <= depth_max)))
