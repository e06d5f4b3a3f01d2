"""The frame cache: each frame decoded once while cached, corrupt frames reported."""

from __future__ import annotations

import numpy as np
import pytest

from recon.errors import InputError
from recon.framecache import FrameCache
from recon.types import Intrinsics, Sequence

BROKEN = 5


class _Loader:
    """Frame i: colour filled with i, depth i metres; frame ``BROKEN`` cannot be decoded. Records what it decoded."""

    def __init__(self) -> None:
        self.calls: list[int] = []

    def __call__(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        self.calls.append(i)
        if i == BROKEN:
            raise InputError(f"frame-{i}.png", "not a PNG file")
        return np.full((4, 6, 3), i, np.uint8), np.full((4, 6), float(i), np.float32)


def _sequence(loader: _Loader, n: int = 12) -> Sequence:
    return Sequence("toy", "test", Intrinsics(5.0, 5.0, 3.0, 2.0, 6, 4), np.arange(n) / 30.0, loader)


def test_each_frame_is_decoded_once_while_it_is_cached() -> None:
    loader = _Loader()
    cache = FrameCache(_sequence(loader), capacity=2)
    for i in (0, 1, 0, 1, 2, 0):
        frame = cache.get(i)
        assert frame is not None and frame.index == i and frame.depth[0, 0] == i
    assert loader.calls == [0, 1, 2, 0]  # 0 was evicted by 2 (least recently used)
    assert cache.decodes == 4


def test_on_decode_sees_each_frame_decoded_and_no_cache_hit() -> None:
    seen: list[tuple[int, float]] = []
    cache = FrameCache(_sequence(_Loader()), capacity=2, on_decode=lambda i, f: seen.append((i, f.depth[0, 0])))
    for i in (0, 1, 0, BROKEN, 2, 0):
        cache.get(i)
    assert seen == [(0, 0.0), (1, 1.0), (2, 2.0), (0, 0.0)]  # not the hit on 0, not the frame that failed


def test_a_frame_that_cannot_be_decoded_is_reported_not_fatal() -> None:
    cache = FrameCache(_sequence(_Loader()))
    assert cache.get(BROKEN) is None
    assert "not a PNG file" in cache.unreadable[BROKEN]
    with pytest.raises(InputError, match="frame-5.png"):
        cache.require(BROKEN)
