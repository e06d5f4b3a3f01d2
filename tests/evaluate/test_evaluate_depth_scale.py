"""The depth-consistent scale of a trajectory's translations."""

from __future__ import annotations

import pytest

from recon.evaluate.depth_scale import depth_consistent_scale
from recon.geometry import invert_pose
from recon.synthetic import SyntheticConfig, render_sequence


@pytest.mark.parametrize("stretch", [1.0, 1.25, 0.9])
def test_depth_consistent_scale_finds_how_much_the_translations_are_stretched(stretch: float) -> None:
    """Exact synthetic depth against its true poses whose translations are multiplied by ``stretch``: the depth
    agrees best with them shrunk back by 1 / stretch."""
    room = render_sequence(SyntheticConfig(n_frames=40, width=160, height=120))
    poses = room.poses.copy()
    poses[:, :3, 3] = poses[0, :3, 3] + stretch * (poses[:, :3, 3] - poses[0, :3, 3])
    pairs = [(room.depths[i], room.depths[i + 8], invert_pose(poses[i]) @ poses[i + 8]) for i in range(0, 32, 4)]
    result = depth_consistent_scale(pairs, room.intrinsics)
    assert result.pairs == 8
    assert result.scale == pytest.approx(1.0 / stretch, abs=0.01)
    assert result.disagreement.min() < 0.5 * result.disagreement.max()
    with pytest.raises(ValueError, match="no frame pairs"):
        depth_consistent_scale([], room.intrinsics)
