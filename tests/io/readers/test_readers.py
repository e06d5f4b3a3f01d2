"""The sequence readers on the shared real data and on tiny fixtures written into tmp_path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import recon.io.readers.loader as loader
from recon.errors import ConfigError, InputError
from recon.geometry import make_pose, so3_exp
from recon.io import FORMATS, detect_format, open_sequence
from recon.io.formats.atomic import atomic_write_text
from recon.io.readers.files import natural_sorted
from recon.io.readers.intrinsics import PRESETS, parse_intrinsics
from recon.io.readers.tum import associate, write_sequence
from recon.types import Intrinsics, Sequence

# (folder, options, format, frames, (fx, fy, cx, cy), has ground truth, first frame id)
DATASETS = [
    ("7scenes-redkitchen", {}, "frames", 1000, (585.0, 585.0, 320.0, 240.0), True, 0),
    ("sun3d-studyroom/fragment-1-rgbd-frames", {}, "frames", 50, (570.342205, 570.342205, 320.0, 240.0), True, 935),
    ("sun3d-studyroom/fragment-2-rgbd-frames", {}, "frames", 50, (570.342205, 570.342205, 320.0, 240.0), True, 3160),
    ("icl-livingroom1", {"intrinsics": "icl-nuim"}, "open3d", 211, (525.0, 525.0, 319.5, 239.5), False, 0),
    ("tum-fr1-desk-9", {}, "tum", 9, (517.3, 516.5, 318.6, 255.3), True, 0),
    ("open3d-samples", {}, "open3d", 5, (525.0, 525.0, 319.5, 239.5), False, 0),
]


@pytest.mark.parametrize(("folder", "options", "fmt", "count", "pinhole", "has_gt", "first_id"), DATASETS)
def test_shared_dataset_opens(
    shared_data: Path,
    folder: str,
    options: dict,
    fmt: str,
    count: int,
    pinhole: tuple[float, ...],
    has_gt: bool,
    first_id: int,
) -> None:
    seq = open_sequence(shared_data / folder, **options)
    assert seq.format == fmt
    assert len(seq) == count
    K = seq.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy) == pytest.approx(pinhole)
    assert (K.width, K.height) == (640, 480)
    assert seq.has_ground_truth == has_gt
    if has_gt:
        assert len(seq.ground_truth) == count
    assert seq.frame_ids[0] == first_id
    assert np.all(np.diff(seq.timestamps) > 0)

    frame = seq[0]
    assert frame.color.shape == (480, 640, 3) and frame.color.dtype == np.uint8
    assert frame.depth.shape == (480, 640) and frame.depth.dtype == np.float32
    valid = frame.depth[frame.depth > 0]
    assert valid.size > 0.3 * frame.depth.size
    assert 0.5 < float(np.median(valid)) < 4.0
    assert frame.depth.max() < 15.0  # 65535 (7-Scenes "invalid") must not survive as 65.5 m
    if has_gt:
        T = frame.T_world_cam
        assert T is not None and T.shape == (4, 4)
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-3)


def test_tum_intrinsics_carry_fr1_distortion(shared_data: Path) -> None:
    seq = open_sequence(shared_data / "tum-fr1-desk-9")
    assert seq.intrinsics.distortion == pytest.approx((0.2624, -0.9531, -0.0054, 0.0026, 1.1633))


def test_sun3d_fragment_keeps_frame_numbers(shared_data: Path) -> None:
    seq = open_sequence(shared_data / "sun3d-studyroom" / "fragment-1-rgbd-frames")
    assert seq.frame_ids.tolist() == list(range(935, 985))
    assert seq.timestamps == pytest.approx(np.arange(935, 985) / 30.0)
    pose = np.loadtxt(shared_data / "sun3d-studyroom" / "fragment-1-rgbd-frames" / "frame-000940.pose.txt")
    assert np.allclose(seq.gt_pose(5), pose, atol=1e-5)  # its rotations are stored 4e-6 off orthonormal


def test_7scenes_rotations_are_read_orthonormal(shared_data: Path) -> None:
    """Its pose files' rotations are 2-4e-4 off orthonormal, which reads as a degree of rotation error."""
    seq = open_sequence(shared_data / "7scenes-redkitchen")
    stored = np.loadtxt(shared_data / "7scenes-redkitchen" / "frame-000000.pose.txt")
    assert np.abs(stored[:3, :3] @ stored[:3, :3].T - np.eye(3)).max() > 1e-4
    R = seq.ground_truth.poses[:, :3, :3]
    assert np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max() < 1e-12
    assert np.allclose(seq.gt_pose(0), stored, atol=1e-3)


def test_icl_without_intrinsics_says_how_to_pass_them(shared_data: Path) -> None:
    with pytest.raises(InputError, match="input.intrinsics") as info:
        open_sequence(shared_data / "icl-livingroom1")
    assert "icl-livingroom1" in str(info.value)


def test_opening_decodes_only_one_frame(shared_data: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[Path] = []
    original = loader.read_color
    monkeypatch.setattr(loader, "read_color", lambda path, size=None: calls.append(path) or original(path, size))
    seq = open_sequence(shared_data / "7scenes-redkitchen")
    assert len(calls) == 1
    seq.load(500)
    assert len(calls) == 2 and calls[-1].name == "frame-000500.color.jpg"


def _tum_groundtruth_by_hand(path: Path, t: float) -> np.ndarray:
    """Linear translation and quaternion slerp between the two ground-truth lines around t."""
    rows = [list(map(float, line.split())) for line in path.read_text().splitlines() if not line.startswith("#")]
    i = max(k for k, row in enumerate(rows) if row[0] <= t)
    a, b = np.array(rows[i]), np.array(rows[i + 1])
    s = (t - a[0]) / (b[0] - a[0])
    q0, q1 = a[4:] / np.linalg.norm(a[4:]), b[4:] / np.linalg.norm(b[4:])
    if q0 @ q1 < 0:
        q1 = -q1
    theta = np.arccos(np.clip(q0 @ q1, -1.0, 1.0))
    q = ((1 - s) * q0 + s * q1) if theta < 1e-9 else (np.sin((1 - s) * theta) * q0 + np.sin(s * theta) * q1)
    x, y, z, w = q / np.linalg.norm(q)
    R = np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )
    return make_pose(R, (1 - s) * a[1:4] + s * b[1:4])


def test_tum_ground_truth_is_interpolated_to_colour_times(shared_data: Path) -> None:
    folder = shared_data / "tum-fr1-desk-9"
    seq = open_sequence(folder)
    rgb_times = [float(line.split()[0]) for line in (folder / "rgb.txt").read_text().splitlines() if line[0] != "#"]
    assert seq.timestamps == pytest.approx(rgb_times, abs=1e-6)
    for i in (0, 4, 8):
        expected = _tum_groundtruth_by_hand(folder / "groundtruth.txt", seq.timestamps[i])
        assert np.allclose(seq.gt_pose(i), expected, atol=1e-9)


def test_tum_pairs_colour_with_nearest_depth(shared_data: Path) -> None:
    seq = open_sequence(shared_data / "tum-fr1-desk-9")
    depth_names = [p.name for p in seq.load.depths]
    assert depth_names == sorted(p.name for p in (shared_data / "tum-fr1-desk-9" / "depth").iterdir())


def test_tum_passed_intrinsics_override_the_camera(shared_data: Path) -> None:
    seq = open_sequence(shared_data / "tum-fr1-desk-9", intrinsics="500,500,320,240")
    assert (seq.intrinsics.fx, seq.intrinsics.cx, seq.intrinsics.distortion) == (500.0, 320.0, None)


def test_detection_order_of_shared_data(shared_data: Path) -> None:
    assert detect_format(shared_data / "tum-fr1-desk-9").name == "tum"  # has rgb/ + depth/ like open3d
    assert detect_format(shared_data / "7scenes-redkitchen").name == "frames"
    assert detect_format(shared_data / "icl-livingroom1").name == "open3d"


def test_registry_holds_every_reader() -> None:
    assert set(FORMATS) == {"generic", "scannet", "tum", "frames", "open3d", "mcap"}
    assert list(FORMATS)[:3] == ["generic", "scannet", "tum"]


# --------------------------------------------------------------------------------------- write_sequence


def test_write_sequence_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    n, w, h = 5, 40, 30
    intrinsics = Intrinsics(50.5, 51.25, 19.75, 14.5, w, h, (0.1, -0.2, 0.001, 0.002, 0.05))
    colors = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)]
    depths = [rng.uniform(0.3, 8.0, (h, w)).astype(np.float32) for _ in range(n)]
    depths[2][5:9, 5:9] = 0.0
    times = 1_600_000_000.0 + np.cumsum(rng.uniform(0.02, 0.05, n))
    poses = np.stack([make_pose(so3_exp(rng.normal(size=3)), rng.normal(size=3) * 3) for _ in range(n)])

    folder = tmp_path / "synthetic-seq"
    write_sequence(folder, iter(colors), iter(depths), times, intrinsics, poses)
    assert not list(folder.rglob("*.tmp"))
    seq = open_sequence(folder)

    assert seq.format == "tum" and len(seq) == n
    assert seq.intrinsics == intrinsics
    assert seq.timestamps == pytest.approx(times, abs=1e-6)
    for i in range(n):
        frame = seq[i]
        assert np.array_equal(frame.color, colors[i])
        assert np.abs(frame.depth - depths[i]).max() <= 0.0002
        assert np.allclose(frame.T_world_cam, poses[i], atol=1e-6)
    assert np.all(seq[2].depth[5:9, 5:9] == 0)


def test_write_sequence_without_poses_has_no_ground_truth(make_tum) -> None:
    seq = open_sequence(make_tum(with_poses=False))
    assert not seq.has_ground_truth and seq.gt_pose(0) is None


def test_write_sequence_rejects_mismatched_input(tmp_path: Path, tiny: Intrinsics) -> None:
    color = np.zeros((tiny.height, tiny.width, 3), np.uint8)
    depth = np.ones((tiny.height, tiny.width), np.float32)
    with pytest.raises(ValueError):
        write_sequence(tmp_path / "a", [color, color], [depth], np.array([0.0, 0.1]), tiny)
    with pytest.raises(ValueError, match="increasing"):
        write_sequence(tmp_path / "b", [color, color], [depth, depth], np.array([0.1, 0.1]), tiny)
    with pytest.raises(ValueError, match="colour"):
        write_sequence(tmp_path / "c", [color[:5]], [depth], np.array([0.0]), tiny)


def test_tum_ground_truth_outside_span_is_dropped(make_tum) -> None:
    folder = make_tum(n=5)
    lines = (folder / "groundtruth.txt").read_text().splitlines()
    (folder / "groundtruth.txt").write_text("\n".join(lines[:-2]) + "\n")  # no pose for the last 2 frames
    seq = open_sequence(folder)
    assert seq.ground_truth_index.tolist() == [0, 1, 2]
    assert seq.gt_pose(3) is None


def test_tum_sparse_ground_truth_at_the_frames_own_times(make_tum) -> None:
    """A keyframe-only recording: one pose per frame, 0.7 s apart. Every frame keeps its pose; a frame in a gap
    between poses, near neither, gets none."""
    folder = make_tum(name="keyframes", n=5, fps=1 / 0.7)
    full = open_sequence(folder)
    assert full.ground_truth_index.tolist() == [0, 1, 2, 3, 4]
    poses = [line for line in (folder / "groundtruth.txt").read_text().splitlines() if not line.startswith("#")]
    (folder / "groundtruth.txt").write_text("\n".join(poses[:2] + poses[3:]) + "\n")  # frame 2 now in a 1.4 s gap
    seq = open_sequence(folder)
    assert seq.ground_truth_index.tolist() == [0, 1, 3, 4]
    np.testing.assert_allclose(seq.gt_pose(3), full.gt_pose(3), atol=1e-9)


def test_tum_camera_from_rgb_header(make_tum) -> None:
    folder = make_tum(name="plain")
    (folder / "intrinsics.txt").unlink()
    rgb = folder / "rgb.txt"
    rgb.write_text("# file: 'rgbd_dataset_freiburg3_long_office.bag'\n" + rgb.read_text())
    # the tiny images are 32x24, not the Freiburg 640x480: the camera is recognised, and refused for its size
    with pytest.raises(InputError, match="freiburg3"):
        open_sequence(folder)
    seq = open_sequence(folder, intrinsics="30,31,15.5,11.5")
    assert seq.intrinsics.fx == 30.0


def test_associate_is_one_to_one_and_closest_first() -> None:
    # colour 1's nearest depth is depth 0, which colour 0 is closer to: colour 1 takes depth 1 instead
    assert associate(np.array([0.0, 0.01]), np.array([0.004, 0.02]), 0.02).tolist() == [[0, 0], [1, 1]]
    assert associate(np.array([0.0, 0.01]), np.array([0.004]), 0.02).tolist() == [[0, 0]]
    rgb = np.array([0.0, 0.033, 0.066, 0.2])
    assert associate(rgb, np.array([0.01, 0.04, 0.045, 0.3]), 0.02).tolist() == [[0, 0], [1, 1]]
    assert associate(rgb, rgb + 1.0, 0.02).shape == (0, 2)


# ------------------------------------------------------------------------------------ fixture formats


def test_frames_fixture_with_intrinsics_in_parent(make_frames, tiny: Intrinsics) -> None:
    seq = open_sequence(make_frames(first=935, intrinsics_in_parent=True))
    assert seq.format == "frames"
    assert seq.frame_ids.tolist() == [935, 936, 937]
    assert (seq.intrinsics.fx, seq.intrinsics.cy) == (tiny.fx, tiny.cy)
    assert seq[0].depth[-1, -1] == 0.0  # 65535 = invalid
    assert seq.has_ground_truth


def test_frames_without_poses(make_frames) -> None:
    seq = open_sequence(make_frames(with_poses=False))
    assert not seq.has_ground_truth


def test_scannet_fixture(make_scannet, tiny: Intrinsics) -> None:
    folder = make_scannet()
    assert detect_format(folder).name == "scannet"  # checked before open3d (it also has color/ + depth/)
    seq = open_sequence(folder)
    assert len(seq) == 3
    assert (seq.intrinsics.width, seq.intrinsics.height, seq.intrinsics.fx) == (tiny.width, tiny.height, tiny.fx)
    frame = seq[0]
    assert frame.color.shape == (tiny.height, tiny.width, 3) and frame.color.dtype == np.uint8
    assert frame.depth.shape == (tiny.height, tiny.width)
    assert seq.ground_truth_index.tolist() == [0, 2]  # frame 1's pose is -inf
    assert seq.gt_pose(1) is None
    assert np.allclose(seq.gt_pose(2), np.loadtxt(folder / "pose" / "2.txt"))


def test_open3d_fixture_with_json_and_log(make_open3d, tiny: Intrinsics) -> None:
    folder = make_open3d()
    seq = open_sequence(folder)
    assert seq.format == "open3d"
    assert seq.intrinsics == Intrinsics(tiny.fx, tiny.fy, tiny.cx, tiny.cy, tiny.width, tiny.height)
    assert seq.has_ground_truth and len(seq.ground_truth) == 3
    assert seq.timestamps == pytest.approx([0.0, 1 / 30, 2 / 30])
    assert np.isclose(seq[1].depth, np.round(seq[1].depth * 1000) / 1000, atol=1e-6).all()


def test_open3d_depth_scale_option(make_open3d) -> None:
    folder = make_open3d(with_log=False)
    mm = open_sequence(folder)[0].depth
    scaled = open_sequence(folder, depth_scale=2000)[0].depth
    assert np.allclose(scaled, mm / 2)


def test_generic_fixture_globs(make_generic, tiny: Intrinsics) -> None:
    folder = make_generic(
        "color: rgb/*.png\ndepth: depth\nintrinsics: {fx: 30, fy: 31, cx: 15.5, cy: 11.5}\ndepth_scale: 1000\nfps: 10\n"
    )
    seq = open_sequence(folder)
    assert seq.format == "generic" and len(seq) == 3
    assert seq.intrinsics == Intrinsics(30.0, 31.0, 15.5, 11.5, tiny.width, tiny.height)
    assert seq.timestamps == pytest.approx([0.0, 0.1, 0.2])
    assert seq[2].depth.dtype == np.float32 and not seq.has_ground_truth


def test_generic_preset_and_option_override(make_generic) -> None:
    folder = make_generic("color: rgb\ndepth: depth/*.png\nintrinsics: 30,31,15.5,11.5\ndepth_scale: 1000\n")
    assert open_sequence(folder).intrinsics.fx == 30.0
    assert open_sequence(folder, intrinsics="40,40,16,12").intrinsics.fx == 40.0


def test_sequence_select_stays_lazy(make_tum) -> None:
    seq: Sequence = open_sequence(make_tum(n=4))
    sub = seq.select([1, 3])
    assert len(sub) == 2 and np.array_equal(sub[1].color, seq[3].color)
    assert np.allclose(sub[1].T_world_cam, seq.gt_pose(3))


# ----------------------------------------------------------------------------------------------- common


def test_parse_intrinsics_forms() -> None:
    assert parse_intrinsics("icl-nuim", 640, 480) == PRESETS["icl-nuim"]
    assert parse_intrinsics("Kinect_V1_7scenes", 640, 480).fx == 585.0
    assert parse_intrinsics("tum-fr2", 640, 480).distortion is not None
    assert parse_intrinsics("525, 525, 319.5, 239.5", 640, 480) == PRESETS["primesense"]
    assert parse_intrinsics([1, 2, 3, 4], 8, 6) == Intrinsics(1.0, 2.0, 3.0, 4.0, 8, 6)
    assert parse_intrinsics({"fx": 1, "fy": 2, "cx": 3, "cy": 4}, 8, 6).cy == 4.0
    half = parse_intrinsics("primesense", 320, 240)
    assert (half.fx, half.cx, half.width) == (262.5, 159.5, 320)
    for bad in ("nonsense", "1,2,3", "a,b,c,d", "0,1,2,3", {"fx": 1}):
        with pytest.raises(ValueError):
            parse_intrinsics(bad, 640, 480)
    with pytest.raises(ValueError):
        parse_intrinsics("primesense", 640, 640)  # not a resize of 640x480
    with pytest.raises(ValueError):
        parse_intrinsics(Intrinsics(1, 1, 1, 1, 10, 10), 640, 480)


def test_bad_intrinsics_option_is_a_config_error(make_tum) -> None:
    with pytest.raises(ConfigError, match="intrinsics"):
        open_sequence(make_tum(), intrinsics="not-a-camera")


def test_unknown_option_is_a_config_error(make_frames) -> None:
    with pytest.raises(ConfigError, match="max_dt"):
        open_sequence(make_frames(), max_dt=0.1)


def test_natural_sort_and_atomic_text(tmp_path: Path) -> None:
    names = [Path(n) for n in ("f10.png", "f2.png", "f1.png")]
    assert [p.name for p in natural_sorted(names)] == ["f1.png", "f2.png", "f10.png"]
    target = tmp_path / "out.txt"
    atomic_write_text(target, "one\n")
    atomic_write_text(target, "two\n")
    assert target.read_text() == "two\n" and [p.name for p in tmp_path.iterdir()] == ["out.txt"]
