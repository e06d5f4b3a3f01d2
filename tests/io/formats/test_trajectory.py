"""Trajectory and pose-graph files: exact round trips, file handles, error messages."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import pytest

from recon.errors import InputError
from recon.geometry import make_pose, quaternion_to_matrix
from recon.io.formats.trajectory import (
    PoseGraph,
    read_g2o,
    read_kitti,
    read_log,
    read_trajectory,
    read_tum,
    write_g2o,
    write_kitti,
    write_log,
    write_trajectory,
    write_tum,
)
from recon.types import Edge, Trajectory


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([make_pose(quaternion_to_matrix(rng.normal(size=4)), rng.normal(size=3) * 10) for _ in range(n)])


def random_trajectory(n: int = 50, seed: int = 0) -> Trajectory:
    rng = np.random.default_rng(seed)
    times = 1305031102.175304 + np.cumsum(rng.uniform(0.01, 0.05, n))
    return Trajectory(times, random_poses(n, seed))


def text_of(write, *args) -> str:
    buffer = io.StringIO()
    write(buffer, *args)
    return buffer.getvalue()


# ---------------------------------------------------------------------------------------------- TUM


def test_tum_round_trip(tmp_path: Path) -> None:
    traj = random_trajectory()
    path = tmp_path / "traj.tum"
    write_tum(path, traj)
    back = read_tum(path)
    assert np.array_equal(back.timestamps, traj.timestamps)
    assert np.array_equal(back.poses[:, :3, 3], traj.poses[:, :3, 3])
    assert np.abs(back.poses - traj.poses).max() < 1e-12
    # A file that was read and written again is the same text.
    path2 = tmp_path / "again.tum"
    write_tum(path2, back)
    assert path2.read_text() == path.read_text()
    assert np.array_equal(read_tum(path2).poses, back.poses)


def test_tum_text_stable_for_special_rotations() -> None:
    special = [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    traj = Trajectory(np.arange(4.0), np.stack([make_pose(R, [0.1, 0.2, 0.3]) for R in special]))
    text = text_of(write_tum, traj)
    back = read_tum(io.StringIO(text))
    assert np.abs(back.poses - traj.poses).max() < 1e-12
    assert text_of(write_tum, back) == text


def test_tum_file_handles_and_comments() -> None:
    text = "# comment\n\n1.0 1 2 3 0 0 0 1\n  # indented comment\n2.5,4,5,6,0,0,0,2\n"
    traj = read_tum(io.StringIO(text))
    assert np.array_equal(traj.timestamps, [1.0, 2.5])
    assert np.array_equal(traj.positions, [[1, 2, 3], [4, 5, 6]])
    assert np.array_equal(traj.poses[1, :3, :3], np.eye(3))  # quaternion normalised


def test_tum_errors_name_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.txt"
    path.write_text("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 1\n")
    with pytest.raises(InputError, match=r"bad\.txt: line 2: expected 8 numbers .* found 7"):
        read_tum(path)
    path.write_text("0 0 0 0 0 0 0 1\n1 0 x 0 0 0 0 1\n")
    with pytest.raises(InputError, match=r"bad\.txt: line 2: 'x' \(column 3\) is not a number"):
        read_tum(path)
    path.write_text("0 0 0 0 0 0 0 1\n0 0 0 0 0 0 0 1\n")
    with pytest.raises(InputError, match=r"line 2: timestamp 0\.0 is not after"):
        read_tum(path)
    path.write_text("0 0 0 0 0 0 0 0\n")
    with pytest.raises(InputError, match="zero length"):
        read_tum(path)
    path.write_text("0 nan 0 0 0 0 0 1\n")
    with pytest.raises(InputError, match="not a finite number"):
        read_tum(path)
    path.write_text("# only a comment\n")
    with pytest.raises(InputError, match="no poses"):
        read_tum(path)
    with pytest.raises(InputError, match="does not exist"):
        read_tum(tmp_path / "missing.txt")


def test_handle_errors_use_stream_name() -> None:
    with pytest.raises(InputError, match=r"^<stream>: line 1:"):
        read_tum(io.StringIO("1 2 3\n"))


# -------------------------------------------------------------------------------------------- KITTI


def test_kitti_round_trip_is_exact(tmp_path: Path) -> None:
    traj = random_trajectory(seed=1)
    path = tmp_path / "poses.kitti"
    write_kitti(path, traj)
    back = read_kitti(path, timestamps=traj.timestamps)
    assert np.array_equal(back.poses, traj.poses)
    assert np.array_equal(back.timestamps, traj.timestamps)
    assert np.array_equal(read_kitti(path).timestamps, np.arange(len(traj), dtype=float))
    assert len(path.read_text().splitlines()[0].split()) == 12


def test_kitti_errors(tmp_path: Path) -> None:
    path = tmp_path / "poses.kitti"
    path.write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(InputError, match=r"poses\.kitti: line 1: expected 12 numbers"):
        read_kitti(path)
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(InputError, match="1 poses in the file but 2 timestamps"):
        read_kitti(path, timestamps=np.array([0.0, 1.0]))


# --------------------------------------------------------------------------------------------- .log


def test_log_round_trip_is_exact(tmp_path: Path) -> None:
    traj = Trajectory(np.arange(20.0), random_poses(20, seed=2))
    path = tmp_path / "traj.log"
    write_log(path, traj)
    lines = path.read_text().splitlines()
    assert lines[0] == "0 0 1" and lines[5] == "1 1 2"
    back = read_log(path)
    assert np.array_equal(back.poses, traj.poses)
    assert np.array_equal(back.timestamps, traj.timestamps)
    stamps = np.linspace(0, 1, 20)
    assert np.array_equal(read_log(path, timestamps=stamps).timestamps, stamps)


def test_log_frame_ids_become_timestamps() -> None:
    traj = Trajectory([0.0, 1.0], random_poses(2))
    back = read_log(io.StringIO(text_of(write_log, traj, np.array([7, 9]))))
    assert np.array_equal(back.timestamps, [7.0, 9.0])


def test_log_errors(tmp_path: Path) -> None:
    path = tmp_path / "traj.log"
    good = "0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"
    path.write_text(good + "1 1 2\n1 0 0 0\n")
    with pytest.raises(InputError, match=r"traj\.log: line 6: incomplete pose"):
        read_log(path)
    path.write_text(good.replace("0 1 0 0", "0 1 0"))
    with pytest.raises(InputError, match=r"traj\.log: line 3: expected 4 numbers"):
        read_log(path)
    path.write_text(good.replace("0 0 1\n1 0", "0 a 1\n1 0", 1))
    with pytest.raises(InputError, match="line 1: metadata line"):
        read_log(path)
    path.write_text(good.replace("0 0 0 1", "0 0 1 1"))
    with pytest.raises(InputError, match="line 5: last row"):
        read_log(path)


# ---------------------------------------------------------------------------------------------- g2o


def random_graph(seed: int = 3) -> PoseGraph:
    rng = np.random.default_rng(seed)
    poses = random_poses(6, seed)
    ids = np.array([0, 1, 2, 5, 7, 10])
    edges = []
    for a, b in [(0, 1), (1, 2), (2, 5), (5, 7), (7, 10), (10, 0)]:
        A = rng.normal(size=(6, 6))
        info = A @ A.T + np.eye(6)
        info = np.triu(info) + np.triu(info, 1).T  # exactly symmetric
        edges.append(Edge(a, b, random_poses(1, seed + a)[0], info))
    return PoseGraph(ids, poses, edges, fixed=[0])


def test_g2o_round_trip(tmp_path: Path) -> None:
    graph = random_graph()
    path = tmp_path / "graph.g2o"
    write_g2o(path, graph)
    back = read_g2o(path)
    assert np.array_equal(back.ids, graph.ids)
    assert back.fixed == [0]
    assert np.array_equal(back.poses[:, :3, 3], graph.poses[:, :3, 3])
    assert np.abs(back.poses - graph.poses).max() < 1e-12
    for e, f in zip(back.edges, graph.edges, strict=True):
        assert (e.i, e.j) == (f.i, f.j)
        assert np.array_equal(e.information, f.information)
        assert np.array_equal(e.T_i_j[:3, 3], f.T_i_j[:3, 3])
        assert np.abs(e.T_i_j - f.T_i_j).max() < 1e-12
    path2 = tmp_path / "again.g2o"
    write_g2o(path2, back)
    assert path2.read_text() == path.read_text()


def test_g2o_information_order_is_converted() -> None:
    info = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])  # recon: rotation 1, 2, 3; translation 4, 5, 6
    info[0, 3] = info[3, 0] = 0.5  # rotation x - translation x
    graph = PoseGraph([0, 1], np.stack([np.eye(4), np.eye(4)]), [Edge(0, 1, make_pose(np.eye(3), [1, 0, 0]), info)])
    text = text_of(write_g2o, graph)
    edge_line = next(line for line in text.splitlines() if line.startswith("EDGE_SE3:QUAT"))
    fields = edge_line.split()
    assert fields[1:10] == ["0", "1", "1.0", "0.0", "0.0", "0.0", "0.0", "0.0", "1.0"]
    upper = [float(v) for v in fields[10:]]
    assert len(upper) == 21
    # g2o order: translation first; the upper triangle of row 0 is (t_x t_x, t_x t_y, ..., t_x r_x, ...).
    assert upper[0] == 4.0 and upper[3] == 0.5 and upper[6] == 5.0 and upper[11] == 6.0 and upper[15] == 1.0
    assert np.array_equal(read_g2o(io.StringIO(text)).edges[0].information, info)


def test_g2o_edge_convention() -> None:
    text = (
        "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\n"
        "VERTEX_SE3:QUAT 1 1 0 0 0 0 0.7071067811865476 0.7071067811865476\n"
        "EDGE_SE3:QUAT 0 1 1 0 0 0 0 0.7071067811865476 0.7071067811865476 "
        "1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1\n"
    )
    graph = read_g2o(io.StringIO(text))
    edge = graph.edges[0]
    # T_i_j = x_i^-1 x_j
    assert np.allclose(edge.T_i_j, np.linalg.inv(graph.pose(0)) @ graph.pose(1))
    assert np.array_equal(edge.information, np.eye(6))


def test_g2o_errors(tmp_path: Path) -> None:
    path = tmp_path / "graph.g2o"
    path.write_text("VERTEX_SE3:QUAT 0 0 0 0 0 0 1\n")
    with pytest.raises(InputError, match=r"graph\.g2o: line 1: expected 8 numbers"):
        read_g2o(path)
    path.write_text("VERTEX_SE2 0 0 0 0\n")
    with pytest.raises(InputError, match="line 1: unsupported g2o element 'VERTEX_SE2'"):
        read_g2o(path)
    path.write_text("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nEDGE_SE3:QUAT 0 1 0 0 0 0 0 0 1" + " 1" * 21 + "\n")
    with pytest.raises(InputError, match="line 2: edge 0 -> 1 names a vertex"):
        read_g2o(path)
    path.write_text("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\n")
    with pytest.raises(InputError, match="vertex 0 is defined more than once"):
        read_g2o(path)
    path.write_text("VERTEX_SE3:QUAT 0.5 0 0 0 0 0 0 1\n")
    with pytest.raises(InputError, match="not an integer id"):
        read_g2o(path)


def test_g2o_rejects_asymmetric_information() -> None:
    info = np.eye(6)
    info[0, 1] = 1.0
    graph = PoseGraph([0, 1], np.stack([np.eye(4)] * 2), [Edge(0, 1, np.eye(4), info)])
    with pytest.raises(ValueError, match="not symmetric"):
        write_g2o(io.StringIO(), graph)


# ----------------------------------------------------------------------------- by suffix, atomicity


@pytest.mark.parametrize("suffix", [".tum", ".txt", ".kitti", ".log"])
def test_read_write_trajectory_by_suffix(tmp_path: Path, suffix: str) -> None:
    traj = Trajectory(np.arange(10.0), random_poses(10, seed=4))
    path = tmp_path / f"traj{suffix}"
    write_trajectory(path, traj)
    back = read_trajectory(path)
    assert np.array_equal(back.timestamps, traj.timestamps)
    assert np.abs(back.poses - traj.poses).max() < 1e-12


def test_unknown_trajectory_suffix(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="unknown trajectory format '.csv'"):
        read_trajectory(tmp_path / "traj.csv")
    with pytest.raises(InputError, match="unknown trajectory format"):
        write_trajectory(tmp_path / "traj", random_trajectory(2))


def test_writes_are_atomic_and_leave_no_temp_files(tmp_path: Path) -> None:
    path = tmp_path / "traj.tum"
    path.write_text("old contents\n")
    write_tum(path, random_trajectory(3))
    assert read_tum(path).poses.shape == (3, 4, 4)
    assert sorted(os.listdir(tmp_path)) == ["traj.tum"]
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask


def test_failed_write_keeps_the_old_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "traj.kitti"
    path.write_text("old\n")

    def broken_replace(src: str, dst: str) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        write_kitti(path, random_trajectory(3))
    assert path.read_text() == "old\n"
    assert sorted(os.listdir(tmp_path)) == ["traj.kitti"]


def test_writers_refuse_what_readers_would_reject() -> None:
    traj = random_trajectory(3)
    traj.poses[1, 0, 3] = np.nan
    for write in (write_tum, write_kitti, write_log):
        with pytest.raises(ValueError, match="inf or nan"):
            write(io.StringIO(), traj)
    with pytest.raises(ValueError, match="strictly increase"):
        write_tum(io.StringIO(), Trajectory([1.0, 1.0], random_poses(2)))


def test_write_to_handle_does_not_close_it() -> None:
    buffer = io.StringIO()
    write_kitti(buffer, random_trajectory(2))
    write_kitti(buffer, random_trajectory(2))
    assert len(buffer.getvalue().splitlines()) == 4
