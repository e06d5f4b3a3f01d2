"""The TSDF volume: a ray cast of frames fused at their exact poses reproduces a held-out frame's depth and colour."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from recon.synthetic import SyntheticConfig, SyntheticSequence, render_sequence
from recon.tsdf import TsdfVolume

HELD_OUT = 10


@pytest.fixture(scope="module")
def sequence() -> SyntheticSequence:
    """20 frames at 320 x 240 over 40 degrees of the synthetic loop (exact poses and depth)."""
    return render_sequence(SyntheticConfig(n_frames=20, width=320, height=240, deg_per_frame=2.0))


@pytest.fixture(scope="module")
def volume(sequence: SyntheticSequence) -> TsdfVolume:
    """Every frame but ``HELD_OUT`` fused at 1 cm."""
    volume = TsdfVolume(0.01, 4.0, 0.1, 5.0, block_count=4000)
    for k in range(len(sequence.poses)):
        if k != HELD_OUT:
            assert volume.integrate(sequence.colors[k], sequence.depths[k], sequence.poses[k], sequence.intrinsics)
    return volume


@pytest.mark.parametrize(("width", "color_error"), [(320, 1.5), (160, 6.0), (236, 4.0)])
def test_ray_cast_reproduces_a_held_out_view(
    sequence: SyntheticSequence, volume: TsdfVolume, width: int, color_error: float
) -> None:
    view = render_sequence(
        SyntheticConfig(n_frames=HELD_OUT + 1, width=width, height=width * 3 // 4, deg_per_frame=2.0)
    )
    assert np.allclose(view.poses[HELD_OUT], sequence.poses[HELD_OUT])
    truth_depth, truth_color = view.depths[HELD_OUT], view.colors[HELD_OUT].astype(np.float64)
    color, depth = volume.ray_cast(sequence.poses[HELD_OUT], view.intrinsics, sequence.depths[HELD_OUT], 1.0)
    assert depth.shape == truth_depth.shape and color.shape == truth_color.shape and color.dtype == np.uint8
    both = (depth > 0) & (truth_depth > 0)
    assert both.mean() > 0.9 * (truth_depth > 0).mean()  # the fused frames see almost all of the view
    # Open3D's cast finds the surface to within a voxel (1 cm; see recon.tsdf), and the colour shows that its pixel
    # centres are recon's: at the fused frames' size a half-pixel shift doubles the colour error (1 -> 2).
    assert np.median(np.abs(depth[both] - truth_depth[both])) < 0.01
    assert np.median(np.abs(color[both].astype(np.float64) - truth_color[both])) <= color_error


def test_ray_cast_of_an_empty_volume_or_view_is_blank(sequence: SyntheticSequence, volume: TsdfVolume) -> None:
    empty = TsdfVolume(0.01, 4.0, 0.1, 5.0)
    color, depth = empty.ray_cast(sequence.poses[0], sequence.intrinsics, sequence.depths[0], 1.0)
    assert not depth.any() and not color.any()
    assert empty.extract_mesh(1.0).is_empty
    assert not empty.integrate(sequence.colors[0], np.zeros_like(sequence.depths[0]), np.eye(4), sequence.intrinsics)
    # Voxels need more observations than any voxel has: no surface.
    _, depth = volume.ray_cast(sequence.poses[HELD_OUT], sequence.intrinsics, sequence.depths[HELD_OUT], 100.0)
    assert not depth.any()


def test_a_volume_without_colour_casts_the_same_depth(sequence: SyntheticSequence, volume: TsdfVolume) -> None:
    geometry = TsdfVolume(0.01, 4.0, 0.1, 5.0, block_count=4000, color=False)
    for k in range(len(sequence.poses)):
        if k != HELD_OUT:
            assert geometry.integrate(sequence.colors[k], sequence.depths[k], sequence.poses[k], sequence.intrinsics)
    pose, frustum = sequence.poses[HELD_OUT], sequence.depths[HELD_OUT]
    # Open3D grows its ray-range buffer during a cast that needed more, and that cast can miss up to 1% of the
    # pixels (seen once in CI): both volumes cast once first, so that the compared casts have the buffer they need.
    for warm_up in (geometry, volume):
        warm_up.ray_cast(pose, sequence.intrinsics, frustum, 1.0)
    color, depth = geometry.ray_cast(pose, sequence.intrinsics, frustum, 1.0)
    _, coloured_depth = volume.ray_cast(pose, sequence.intrinsics, frustum, 1.0)
    assert depth.any() and not color.any()
    # Open3D estimates each 8 x 8 tile's ray range anew in every cast: now and then one tile's rays start a step
    # apart and meet the surface about a voxel (1 cm) apart (64 pixels once in CI; one pixel 1.009 cm apart in a
    # fresh clone), so not every pixel is equal, and those that differ differ by a voxel and its interpolation.
    assert (depth == coloured_depth).mean() > 0.99
    np.testing.assert_allclose(depth, coloured_depth, rtol=0, atol=0.015)
    mesh, coloured_mesh = geometry.extract_mesh(1.0).canonical(), volume.extract_mesh(1.0).canonical()
    np.testing.assert_array_equal(mesh.vertices, coloured_mesh.vertices)
    assert not mesh.colors.any() and coloured_mesh.colors.any()


def test_a_view_not_in_whole_tiles_of_8_pixels_is_cast() -> None:
    """Open3D's own cast never returns for some such sizes (240 x 180): the cast runs in a child process
    so that a regression fails here instead of hanging the suite."""
    script = textwrap.dedent(
        """
        import numpy as np
        from recon.synthetic import SyntheticConfig, render_sequence
        from recon.tsdf import TsdfVolume
        fused = render_sequence(SyntheticConfig(n_frames=12, width=320, height=240, deg_per_frame=2.0))
        view = render_sequence(SyntheticConfig(n_frames=12, width=240, height=180, deg_per_frame=2.0))
        volume = TsdfVolume(0.01, 4.0, 0.1, 5.0, block_count=4000, color=False)
        for k in range(11):
            volume.integrate(fused.colors[k], fused.depths[k], fused.poses[k], fused.intrinsics)
        for _ in range(3):
            _, depth = volume.ray_cast(fused.poses[11], view.intrinsics, view.depths[11], 1.0)
        print("cast", *depth.shape, np.count_nonzero(depth) / np.count_nonzero(view.depths[11]))
        """
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60, check=True)
    _, h, w, seen = next(line for line in done.stdout.splitlines() if line.startswith("cast ")).split()
    assert (int(h), int(w)) == (180, 240) and float(seen) > 0.9


def test_the_blocks_a_frame_touches_are_counted_without_allocating_them(sequence: SyntheticSequence) -> None:
    counter, fresh = TsdfVolume(0.01, 4.0, 0.1, 5.0, block_count=1), TsdfVolume(0.01, 4.0, 0.1, 5.0, block_count=1)
    k = HELD_OUT
    touched = counter.blocks_touched(sequence.depths[k], sequence.poses[k], sequence.intrinsics)
    assert touched > 100 and counter.blocks == 0
    fresh.integrate(sequence.colors[k], sequence.depths[k], sequence.poses[k], sequence.intrinsics)
    assert fresh.blocks == touched
    assert counter.blocks_touched(np.zeros_like(sequence.depths[k]), sequence.poses[k], sequence.intrinsics) == 0
