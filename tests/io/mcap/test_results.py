"""results.mcap: the Foxglove recording of a run, written from small arrays and by the pipeline, read back
with the public ``mcap`` reader and ``mcap_protobuf``'s decoder."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

pytest.importorskip("mcap_protobuf")

from mcap.reader import make_reader  # noqa: E402
from mcap_protobuf.decoder import DecoderFactory  # noqa: E402

from recon.config import load_config  # noqa: E402
from recon.errors import ReconError  # noqa: E402
from recon.geometry import make_pose, quaternion_to_matrix, so3_exp  # noqa: E402
from recon.io.mcap.results import write_results_mcap  # noqa: E402
from recon.pipeline import run_pipeline  # noqa: E402
from recon.stages.export.mcap import export_run_mcap  # noqa: E402
from recon.synthetic import SyntheticConfig, write_synthetic  # noqa: E402
from recon.types import Intrinsics, Trajectory  # noqa: E402

W, H = 32, 24
INTRINSICS = Intrinsics(30.0, 31.0, 15.5, 11.5, W, H)
SCHEMAS = {
    "/tf": "foxglove.FrameTransform",
    "/trajectory/estimate": "foxglove.PosesInFrame",
    "/trajectory/ground_truth": "foxglove.PosesInFrame",
    "/camera/color": "foxglove.CompressedImage",
    "/camera/calibration": "foxglove.CameraCalibration",
    "/mesh": "foxglove.SceneUpdate",
}


def read_all(path: Path) -> tuple[dict[str, str], list[tuple[str, int, int, Any]]]:
    """({topic: schema name}, [(topic, log_time, sequence, decoded message)] in file order)."""
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        messages = [
            (channel.topic, message.log_time, message.sequence, decoded)
            for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False)
        ]
    return schemas, messages


def trajectory(n: int, t0: float = 1_300_000_000.25, seed: int = 3) -> Trajectory:
    rng = np.random.default_rng(seed)
    poses = np.stack([make_pose(so3_exp(0.4 * rng.normal(size=3)), rng.normal(size=3)) for _ in range(n)])
    return Trajectory(t0 + 0.1 * np.arange(n), poses)


def frames(times: np.ndarray) -> list[tuple[float, np.ndarray, np.ndarray]]:
    yy, xx = np.mgrid[0:H, 0:W]
    color = np.stack([xx * 8, yy * 10, np.full_like(xx, 128)], axis=-1).astype(np.uint8)
    return [(float(t), color, np.full((H, W), 1.5, dtype=np.float32)) for t in times]


def cube_mesh() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    vertices = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64)
    triangles = np.array([[0, 1, 2], [1, 3, 2], [4, 6, 5], [5, 6, 7], [0, 4, 1], [1, 4, 5]], dtype=np.int64)
    return vertices, triangles, vertices * 0.5 + 0.25


def pose_of(translation: Any, rotation: Any) -> np.ndarray:
    q = np.array([rotation.x, rotation.y, rotation.z, rotation.w])
    return make_pose(quaternion_to_matrix(q), np.array([translation.x, translation.y, translation.z]))


def test_results_from_arrays(tmp_path: Path) -> None:
    est, gt = trajectory(10), trajectory(10, seed=5)
    ids = np.arange(100, 110)
    path = write_results_mcap(
        tmp_path / "results.mcap",
        estimate=est,
        ground_truth=gt,
        frames=iter(frames(est.timestamps)),
        intrinsics=INTRINSICS,
        mesh=cube_mesh(),
        frame_ids=ids,
        image_every=3,
    )
    schemas, messages = read_all(path)
    assert schemas == SCHEMAS
    counts = Counter(topic for topic, *_ in messages)
    assert counts == {
        "/tf": 10,
        "/trajectory/estimate": 1,
        "/trajectory/ground_truth": 1,
        "/camera/color": 4,  # frames 0, 3, 6, 9
        "/camera/calibration": 4,
        "/mesh": 1,
    }
    log_times = [t for _, t, *_ in messages]
    assert log_times == sorted(log_times) and log_times[0] == 1_300_000_000_250_000_000

    tf = [(t, s, m) for topic, t, s, m in messages if topic == "/tf"]
    for k, (log_time, sequence, m) in enumerate(tf):
        assert (m.parent_frame_id, m.child_frame_id) == ("world", "camera")
        assert sequence == ids[k] and log_time == m.timestamp.seconds * 10**9 + m.timestamp.nanos
        assert abs(log_time * 1e-9 - est.timestamps[k]) < 1e-6
        np.testing.assert_allclose(pose_of(m.translation, m.rotation), est.poses[k], atol=1e-9)
    by_topic = {topic: m for topic, _, _, m in messages}
    for topic, expected in (("/trajectory/estimate", est), ("/trajectory/ground_truth", gt)):
        poses = by_topic[topic].poses
        assert by_topic[topic].frame_id == "world" and len(poses) == 10
        np.testing.assert_allclose([pose_of(p.position, p.orientation) for p in poses], expected.poses, atol=1e-9)

    image = by_topic["/camera/color"]
    assert image.format == "jpeg" and image.frame_id == "camera"
    decoded = cv2.imdecode(np.frombuffer(image.data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    assert np.abs(decoded.astype(int) - frames(est.timestamps[:1])[0][1]).mean() < 3
    calibration = by_topic["/camera/calibration"]
    assert (calibration.width, calibration.height) == (W, H)
    np.testing.assert_allclose(calibration.K, INTRINSICS.K.reshape(-1))

    mesh = by_topic["/mesh"].entities[0]
    assert mesh.frame_id == "world" and len(mesh.triangles) == 1
    primitive = mesh.triangles[0]
    assert len(primitive.indices) // 3 == 6 and len(primitive.points) == 8 and len(primitive.colors) == 8
    np.testing.assert_array_equal(np.reshape(primitive.indices, (-1, 3)), cube_mesh()[1])
    np.testing.assert_allclose([[c.r, c.g, c.b] for c in primitive.colors], cube_mesh()[2])


def test_huge_mesh_becomes_point_cloud_and_optional_parts(tmp_path: Path) -> None:
    est = trajectory(3, t0=0.0)
    vertices, triangles, colors = cube_mesh()
    path = write_results_mcap(
        tmp_path / "r.mcap",
        estimate=est,
        mesh=(vertices, triangles, colors),
        max_triangles=5,
        depth=True,
        frames=frames(est.timestamps),
    )
    schemas, messages = read_all(path)
    assert schemas == {
        "/tf": "foxglove.FrameTransform",
        "/trajectory/estimate": "foxglove.PosesInFrame",
        "/camera/color": "foxglove.CompressedImage",
        "/camera/depth": "foxglove.RawImage",
        "/mesh": "foxglove.PointCloud",
    }
    cloud = next(m for topic, _, _, m in messages if topic == "/mesh")
    assert cloud.point_stride == 16 and len(cloud.data) == 16 * len(vertices)
    xyz = np.frombuffer(cloud.data, dtype=np.dtype([("xyz", "<f4", 3), ("rgba", "u1", 4)]))["xyz"]
    np.testing.assert_allclose(xyz, vertices)
    depth = next(m for topic, _, _, m in messages if topic == "/camera/depth")
    assert depth.encoding == "16UC1" and np.all(np.frombuffer(depth.data, "<u2") == 1500)


def test_bad_input_leaves_no_file(tmp_path: Path) -> None:
    est = trajectory(3)
    with pytest.raises(ValueError, match="strictly increasing"):
        write_results_mcap(tmp_path / "r.mcap", estimate=Trajectory(est.timestamps[::-1], est.poses))
    with pytest.raises(ValueError, match="image_every"):
        write_results_mcap(tmp_path / "r.mcap", estimate=est, image_every=0)
    assert list(tmp_path.iterdir()) == []


def test_pipeline_and_export_command(tmp_path: Path) -> None:
    seq = write_synthetic(tmp_path / "seq", SyntheticConfig(n_frames=20, width=160, height=120))
    config = load_config([], ["train.steps=0", "register.method=sift-refit", "export.mcap=true"])
    result = run_pipeline(seq, tmp_path / "run", config)
    path = tmp_path / "run" / "results.mcap"
    assert result.outputs["results.mcap"] == path and path.is_file()
    schemas, messages = read_all(path)
    assert schemas == SCHEMAS
    counts = Counter(topic for topic, *_ in messages)
    assert counts["/tf"] == 20 and counts["/camera/color"] == 4 and counts["/mesh"] == 1
    triangles = next(m for topic, _, _, m in messages if topic == "/mesh").entities[0].triangles[0]
    assert len(triangles.indices) // 3 == result.report["summary"]["mesh_triangles"]
    estimate = next(m for topic, _, _, m in messages if topic == "/trajectory/estimate").poses
    truth = next(m for topic, _, _, m in messages if topic == "/trajectory/ground_truth").poses
    # The ground truth is drawn in the estimate's world frame: the camera centres nearly coincide.
    centres = np.array([[[p.position.x, p.position.y, p.position.z] for p in poses] for poses in (estimate, truth)])
    assert centres.shape == (2, 20, 3) and np.linalg.norm(centres[0] - centres[1], axis=1).max() < 0.05

    from recon.cli import main

    path.unlink()
    assert main(["export", "mcap", str(tmp_path / "run"), "--every", "10"]) == 0
    schemas_again, messages_again = read_all(path)
    assert schemas_again == SCHEMAS
    assert Counter(topic for topic, *_ in messages_again)["/camera/color"] == 2
    tf = [m for topic, _, _, m in messages if topic == "/tf"]
    tf_again = [m for topic, _, _, m in messages_again if topic == "/tf"]
    for a, b in zip(tf, tf_again, strict=True):
        np.testing.assert_allclose(pose_of(a.translation, a.rotation), pose_of(b.translation, b.rotation), atol=1e-9)


def test_export_refuses_unfinished_run(tmp_path: Path) -> None:
    with pytest.raises(ReconError, match="no such run directory"):
        export_run_mcap(tmp_path / "nothing")
    (tmp_path / "run").mkdir()
    with pytest.raises(ReconError, match="not a recon run directory"):
        export_run_mcap(tmp_path / "run")
    assert list((tmp_path / "run").iterdir()) == []
    (tmp_path / "run" / "state.json").write_text('{"format": 1, "stages": {}}')
    with pytest.raises(ReconError, match="not a finished recon run"):
        export_run_mcap(tmp_path / "run")
