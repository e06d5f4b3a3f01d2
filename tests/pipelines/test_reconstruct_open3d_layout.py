"""pipelines/reconstruct/open3d_system.py: a recon sequence -> Open3D reconstruction-system input, and back.

Cheap: a 3-frame 32x24 sequence built in memory; nothing here needs the open3d 0.19 environment.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from recon.io import open_sequence
from recon.io.formats.trajectory import write_log
from recon.types import Intrinsics, Sequence, Trajectory

MODULE = Path(__file__).resolve().parents[2] / "pipelines" / "reconstruct" / "open3d_system.py"


@pytest.fixture(scope="module")
def o3s():
    spec = importlib.util.spec_from_file_location("open3d_system", MODULE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _tiny_sequence(n: int = 3, width: int = 32, height: int = 24) -> Sequence:
    rng = np.random.default_rng(0)
    colors = rng.integers(0, 256, size=(n, height, width, 3), dtype=np.uint8)
    depths = rng.uniform(0.5, 2.5, size=(n, height, width)).astype(np.float32)
    depths[:, 0, 0] = 0.0  # invalid stays invalid
    # TUM-like depth resolution (1/5000 m): not representable in millimetres, rounded by the conversion
    depths[:, 1, 1] = 1.0002
    intrinsics = Intrinsics(30.0, 31.0, 15.5, 11.5, width, height, distortion=(0.1, 0.0, 0.0, 0.0, 0.0))
    return Sequence("tiny", "test", intrinsics, np.arange(n) * 0.1 + 5.0, lambda i: (colors[i], depths[i]))


def test_layout_round_trips_through_recons_open3d_reader(o3s, tmp_path: Path) -> None:
    seq = _tiny_sequence()
    layout = o3s.write_layout(seq, tmp_path / "dataset")
    assert layout["frames"] == 3
    assert sorted(p.name for p in (tmp_path / "dataset" / "color").iterdir()) == [f"{k:06d}.png" for k in range(3)]
    back = open_sequence(tmp_path / "dataset")  # recon's Open3D-folder reader: color/ + depth/ + intrinsic JSON
    assert len(back) == 3
    k = back.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (30.0, 31.0, 15.5, 11.5, 32, 24)
    for i in range(3):
        ref, got = seq[i], back[i]
        np.testing.assert_array_equal(got.color, ref.color)
        np.testing.assert_allclose(got.depth, ref.depth, atol=0.5e-3 + 1e-6)  # millimetres, rounded
        assert got.depth[0, 0] == 0.0
        assert got.depth[1, 1] == pytest.approx(1.0)


def test_intrinsic_json_is_column_major(o3s) -> None:
    data = o3s.intrinsic_json(Intrinsics(500.0, 510.0, 320.0, 240.0, 640, 480))
    assert data["width"] == 640 and data["height"] == 480
    assert data["intrinsic_matrix"] == [500.0, 0.0, 0.0, 0.0, 510.0, 0.0, 320.0, 240.0, 1.0]


def test_depth_to_mm_invalid_and_range(o3s) -> None:
    mm = o3s.depth_to_mm(np.array([[0.0, 1.2344, np.nan, 70.0]], dtype=np.float32))
    assert mm.dtype == np.uint16
    assert mm.tolist() == [[0, 1234, 0, 0]]


def test_config_has_v019_defaults_and_paths(o3s, tmp_path: Path) -> None:
    config = o3s.system_config(tmp_path / "dataset", tmp_path / "dataset" / "intrinsic.json", "x")
    assert config["path_dataset"].endswith("/")
    assert config["depth_scale"] == 1000.0 and config["depth_max"] == 3.0 and config["tsdf_cubic_size"] == 3.0
    assert config["n_frames_per_fragment"] == 100 and config["python_multi_threading"] is False
    json.dumps(config)


def test_trajectory_read_back_gets_the_sequence_timestamps(o3s, tmp_path: Path) -> None:
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 0, 3] = [0.0, 0.1, 0.2]
    (tmp_path / "scene").mkdir()
    write_log(tmp_path / "scene" / "trajectory.log", Trajectory(np.arange(3.0), poses))
    traj = o3s.read_system_trajectory(tmp_path, np.array([5.0, 5.1, 5.2]))
    np.testing.assert_allclose(traj.timestamps, [5.0, 5.1, 5.2])
    np.testing.assert_allclose(traj.poses, poses)
    with pytest.raises(ValueError, match="3 poses for 4 frames"):
        o3s.read_system_trajectory(tmp_path, np.arange(4.0))


def test_parse_step_seconds(o3s) -> None:
    text = "- Making fragments    0:01:02.500000\n- Register fragments  0:00:00.005958\n- Integrate frames    1:00:00\n"
    assert o3s.parse_step_seconds(text) == {"make": 62.5, "register": 0.005958, "integrate": 3600.0}


def test_without_opencv_hides_cv2_from_the_system_only(o3s, tmp_path: Path) -> None:
    """``--without-opencv``: the system's child cannot import cv2 (as where OpenCV is not installed), while the
    same child without it can (recon's environment has OpenCV); stands in for run_system.py."""
    import sys

    script = tmp_path / "probe.py"
    script.write_text("try:\n    import cv2\n    print('cv2 imported')\nexcept ImportError as exc:\n    print(exc)\n")
    config = tmp_path / "config.json"
    config.write_text("{}")
    for hide, expected in ((None, "cv2 imported"), (tmp_path / "hidden", "OpenCV hidden by --without-opencv")):
        log = tmp_path / "system.log"
        code, *_ = o3s.run_system(Path(sys.executable), script, config, log, 1, hide)
        assert code == 0 and expected in log.read_text()
