"""Every kind of bad input is an InputError whose one-line message names the offending file."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from recon.errors import InputError
from recon.io import open_sequence


def _raises(path: Path, needle: str, **options: object) -> InputError:
    """Open ``path``, expect an InputError mentioning ``needle``; return it."""
    with pytest.raises(InputError) as info:
        open_sequence(path, **options)
    message = str(info.value)
    assert needle in message, message
    assert "\n" not in message
    return info.value


def _replace_line(path: Path, index: int, text: str) -> None:
    """Replace the ``index``-th data line (not a # comment) of a text file."""
    lines = path.read_text().splitlines()
    data = [k for k, line in enumerate(lines) if not line.startswith("#")]
    lines[data[index]] = text
    path.write_text("\n".join(lines) + "\n")


def _data_lines(path: Path) -> list[str]:
    return [line for line in path.read_text().splitlines() if not line.startswith("#")]


# ----------------------------------------------------------------------------------------- registry


def test_missing_folder(tmp_path: Path) -> None:
    _raises(tmp_path / "nowhere", "nowhere")


def test_empty_folder(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    _raises(tmp_path / "empty", "empty")


def test_unknown_layout(tmp_path: Path) -> None:
    (tmp_path / "odd").mkdir()
    (tmp_path / "odd" / "notes.txt").write_text("hello")
    _raises(tmp_path / "odd", "no known RGB-D layout")


# ---------------------------------------------------------------------------------------------- TUM


def test_tum_rgb_txt_names_missing_file(make_tum: Callable[..., Path]) -> None:
    folder = make_tum()
    _replace_line(folder / "rgb.txt", 2, "1000.066667 rgb/missing-image.png")
    _raises(folder, "missing-image.png")


def test_tum_depth_txt_names_missing_file(make_tum: Callable[..., Path]) -> None:
    folder = make_tum()
    name = _data_lines(folder / "depth.txt")[1].split()[1]
    (folder / name).unlink()
    _raises(folder, Path(name).name)


@pytest.mark.parametrize("listing", ["rgb.txt", "depth.txt"])
def test_tum_non_monotonic_timestamps(make_tum: Callable[..., Path], listing: str) -> None:
    folder = make_tum()
    lines = _data_lines(folder / listing)
    _replace_line(folder / listing, 2, f"999.0 {lines[2].split()[1]}")
    error = _raises(folder, listing)
    assert "increase" in error.problem


def test_tum_timestamps_that_do_not_pair(make_tum: Callable[..., Path]) -> None:
    folder = make_tum()
    lines = _data_lines(folder / "depth.txt")
    shifted = [f"{float(line.split()[0]) + 5.0:.6f} {line.split()[1]}" for line in lines]
    (folder / "depth.txt").write_text("\n".join(shifted) + "\n")
    error = _raises(folder, "rgb.txt")
    assert "depth.txt" in error.problem and "max_dt" in error.problem


def test_tum_max_dt_option_widens_pairing(make_tum: Callable[..., Path]) -> None:
    folder = make_tum()
    lines = _data_lines(folder / "depth.txt")
    shifted = [f"{float(line.split()[0]) + 0.01:.6f} {line.split()[1]}" for line in lines]
    (folder / "depth.txt").write_text("\n".join(shifted) + "\n")
    assert len(open_sequence(folder)) == 4
    _raises(folder, "rgb.txt", max_dt=0.005)


def test_tum_bad_listing_line(make_tum: Callable[..., Path]) -> None:
    folder = make_tum()
    _replace_line(folder / "rgb.txt", 0, "not-a-time rgb/x.png")
    _raises(folder, "rgb.txt")


def test_tum_groundtruth_wrong_columns(make_tum: Callable[..., Path]) -> None:
    folder = make_tum()
    _replace_line(folder / "groundtruth.txt", 1, "1000.033333 1 2 3 0 0 0")
    error = _raises(folder, "groundtruth.txt")
    assert "columns" in error.problem


def test_tum_groundtruth_not_a_number(make_tum: Callable[..., Path]) -> None:
    folder = make_tum()
    _replace_line(folder / "groundtruth.txt", 1, "1000.033333 1 2 x 0 0 0 1")
    _raises(folder, "groundtruth.txt")


def test_tum_groundtruth_non_monotonic(make_tum: Callable[..., Path]) -> None:
    folder = make_tum()
    _replace_line(folder / "groundtruth.txt", 2, "1.0 1 2 3 0 0 0 1")
    _raises(folder, "groundtruth.txt")


def test_tum_missing_intrinsics(make_tum: Callable[..., Path]) -> None:
    folder = make_tum(name="my-recording")
    (folder / "intrinsics.txt").unlink()
    error = _raises(folder, "my-recording")
    assert "no intrinsics" in error.problem and "input.intrinsics=fx,fy,cx,cy" in error.problem


def test_tum_bad_intrinsics_txt(make_tum: Callable[..., Path]) -> None:
    folder = make_tum()
    (folder / "intrinsics.txt").write_text("30 31 15.5\n")
    _raises(folder, "intrinsics.txt")
    (folder / "intrinsics.txt").write_text("30 31 15.5 11.5 640 480\n")
    _raises(folder, "intrinsics.txt")


def _first_depth(folder: Path) -> Path:
    return folder / _data_lines(folder / "depth.txt")[0].split()[1]


def _first_color(folder: Path) -> Path:
    return folder / _data_lines(folder / "rgb.txt")[0].split()[1]


def test_8bit_depth(make_tum: Callable[..., Path]) -> None:
    folder = make_tum()
    depth = _first_depth(folder)
    cv2.imwrite(str(depth), np.full((24, 32), 100, np.uint8))
    error = _raises(folder, depth.name)
    assert "8-bit" in error.problem


def test_corrupt_first_image(make_tum: Callable[..., Path]) -> None:
    folder = make_tum()
    color = _first_color(folder)
    color.write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    _raises(folder, color.name)


def test_corrupt_later_image_fails_on_load(make_tum: Callable[..., Path]) -> None:
    folder = make_tum()
    seq = open_sequence(folder)
    depth = folder / _data_lines(folder / "depth.txt")[2].split()[1]
    depth.write_bytes(b"")
    with pytest.raises(InputError, match=depth.name):
        seq.load(2)


def test_colour_and_depth_of_different_size(make_tum: Callable[..., Path]) -> None:
    folder = make_tum()
    color, depth = _first_color(folder), _first_depth(folder)
    cv2.imwrite(str(color), np.zeros((12, 16, 3), np.uint8))
    error = _raises(folder, color.name)
    assert depth.name in error.problem


def test_later_frame_of_another_size(make_tum: Callable[..., Path]) -> None:
    folder = make_tum()
    seq = open_sequence(folder)
    color = folder / _data_lines(folder / "rgb.txt")[3].split()[1]
    cv2.imwrite(str(color), np.zeros((12, 16, 3), np.uint8))
    with pytest.raises(InputError, match=color.name) as info:
        seq.load(3)
    assert "16x12" in str(info.value)


# ------------------------------------------------------------------------------------------- frames


def test_frames_colour_without_depth(make_frames: Callable[..., Path]) -> None:
    folder = make_frames()
    (folder / "frame-000011.depth.png").unlink()
    error = _raises(folder, "frame-000011.color.png")
    assert "frame-000011.depth.png" in error.problem


def test_frames_bad_pose(make_frames: Callable[..., Path]) -> None:
    folder = make_frames()
    (folder / "frame-000012.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    _raises(folder, "frame-000012.pose.txt")


def test_frames_bad_camera_intrinsics(make_frames: Callable[..., Path]) -> None:
    folder = make_frames()
    (folder / "camera-intrinsics.txt").write_text("585 0 320\n0 585 240\n")
    _raises(folder, "camera-intrinsics.txt")


def test_frames_missing_intrinsics(make_frames: Callable[..., Path]) -> None:
    folder = make_frames()
    (folder / "camera-intrinsics.txt").unlink()
    error = _raises(folder, "seq-01")
    assert "camera-intrinsics.txt" in error.problem
    assert open_sequence(folder, intrinsics="30,31,15.5,11.5").intrinsics.fy == 31.0


def test_frames_8bit_depth(make_frames: Callable[..., Path]) -> None:
    folder = make_frames()
    cv2.imwrite(str(folder / "frame-000010.depth.png"), np.ones((24, 32), np.uint8))
    _raises(folder, "frame-000010.depth.png")


# ------------------------------------------------------------------------------------------- open3d


def test_open3d_count_mismatch(make_open3d: Callable[..., Path]) -> None:
    folder = make_open3d()
    (folder / "depth" / "00002.png").unlink()
    error = _raises(folder, "open3d")
    assert "3 colour" in error.problem and "2 depth" in error.problem


def test_open3d_log_wrong_columns(make_open3d: Callable[..., Path]) -> None:
    folder = make_open3d()
    lines = (folder / "trajectory.log").read_text().splitlines()
    lines[2] = "0 1 0"
    (folder / "trajectory.log").write_text("\n".join(lines) + "\n")
    error = _raises(folder, "trajectory.log")
    assert "columns" in error.problem


def test_open3d_log_wrong_length(make_open3d: Callable[..., Path]) -> None:
    folder = make_open3d()
    lines = (folder / "trajectory.log").read_text().splitlines()
    (folder / "trajectory.log").write_text("\n".join(lines[:-5]) + "\n")
    _raises(folder, "trajectory.log")


def test_open3d_bad_json(make_open3d: Callable[..., Path]) -> None:
    folder = make_open3d()
    (folder / "camera.json").write_text("{ not json")
    _raises(folder, "camera.json")


def test_open3d_row_major_json_is_refused(make_open3d: Callable[..., Path]) -> None:
    folder = make_open3d()
    data = json.loads((folder / "camera.json").read_text())
    data["intrinsic_matrix"] = np.array(data["intrinsic_matrix"]).reshape(3, 3).T.reshape(-1).tolist()
    (folder / "camera.json").write_text(json.dumps(data))
    _raises(folder, "camera.json")


def test_open3d_json_for_other_size(make_open3d: Callable[..., Path]) -> None:
    folder = make_open3d()
    data = json.loads((folder / "camera.json").read_text())
    data["width"] = 640
    (folder / "camera.json").write_text(json.dumps(data))
    _raises(folder, "camera.json")


# ------------------------------------------------------------------------------------------ scannet


def test_scannet_bad_pose(make_scannet: Callable[..., Path]) -> None:
    folder = make_scannet()
    (folder / "pose" / "2.txt").write_text("1 0 0\n0 1 0\n0 0 1\n")
    _raises(folder, "2.txt")


def test_scannet_missing_colour(make_scannet: Callable[..., Path]) -> None:
    folder = make_scannet()
    (folder / "color" / "1.jpg").unlink()
    _raises(folder, "1.png")


def test_scannet_bad_intrinsics(make_scannet: Callable[..., Path]) -> None:
    folder = make_scannet()
    (folder / "intrinsic" / "intrinsic_depth.txt").write_text("1 2 3\n")
    _raises(folder, "intrinsic_depth.txt")


# ------------------------------------------------------------------------------------------ generic

_GOOD = "color: rgb\ndepth: depth\nintrinsics: {fx: 30, fy: 31, cx: 15.5, cy: 11.5}\ndepth_scale: 1000\n"


def test_generic_unknown_key(make_generic: Callable[..., Path]) -> None:
    error = _raises(make_generic(_GOOD + "colour_glob: '*.png'\n"), "recon.yaml")
    assert "colour_glob" in error.problem


def test_generic_glob_matches_nothing(make_generic: Callable[..., Path]) -> None:
    error = _raises(make_generic(_GOOD.replace("color: rgb", "color: rgb/*.jpg")), "recon.yaml")
    assert "rgb/*.jpg" in error.problem


def test_generic_needs_depth_scale(make_generic: Callable[..., Path]) -> None:
    folder = make_generic(_GOOD.replace("depth_scale: 1000\n", ""))
    _raises(folder, "recon.yaml")
    assert open_sequence(folder, depth_scale=1000).intrinsics.fx == 30.0


def test_generic_needs_intrinsics(make_generic: Callable[..., Path]) -> None:
    folder = make_generic("color: rgb\ndepth: depth\ndepth_scale: 1000\n")
    error = _raises(folder, "recon.yaml")
    assert "input.intrinsics" in error.problem


def test_generic_bad_intrinsics_value(make_generic: Callable[..., Path]) -> None:
    _raises(make_generic(_GOOD.replace("cy: 11.5", "cz: 11.5")), "recon.yaml")


def test_generic_bad_yaml(make_generic: Callable[..., Path]) -> None:
    _raises(make_generic("color: [unclosed\n"), "recon.yaml")


def test_generic_count_mismatch(make_generic: Callable[..., Path]) -> None:
    folder = make_generic(_GOOD)
    (folder / "depth" / "img1.png").unlink()
    _raises(folder, "recon.yaml")
