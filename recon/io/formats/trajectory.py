"""Trajectory and pose-graph files: TUM, KITTI, Open3D/Redwood ``.log`` and g2o.

Every reader and writer takes a path or an open text file handle. Writes to a path are atomic (a
temporary file in the same folder, then ``os.replace``). Poses are (4, 4) float64 ``T_world_cam``
(camera-to-world, metres); see ``recon.types``.

Precision: every number is written with ``repr`` (the shortest text that reads back to the same
float64), so timestamps, translations, KITTI/.log matrices and g2o information matrices round-trip
exactly. Rotations stored as quaternions (TUM, g2o) cannot round-trip bit for bit through a matrix, so
quaternion components are written on a grid of 1e-14 (rotation error below 1e-13), each one chosen
such that reading the file and writing it again reproduces the same text.

Readers raise ``InputError`` naming the file and line for a wrong number of columns, a value that is
not a finite number, or (TUM) timestamps that do not increase.
"""

from __future__ import annotations

import contextlib
import itertools
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np

from recon.errors import InputError
from recon.geometry import matrix_to_quaternion, orthonormalize_poses, quaternion_to_matrix
from recon.io.formats.atomic import atomic_write_text
from recon.io.formats.text import text_errors
from recon.types import Edge, Trajectory

__all__ = [
    "PoseGraph",
    "read_g2o",
    "read_kitti",
    "read_log",
    "read_trajectory",
    "read_tum",
    "write_g2o",
    "write_kitti",
    "write_log",
    "write_trajectory",
    "write_tum",
]

Source = str | os.PathLike | IO[str]
"""A path, or a text file handle open for reading (readers) or writing (writers)."""

TRAJECTORY_SUFFIXES = {".tum": "tum", ".txt": "tum", ".kitti": "kitti", ".log": "log"}
"""File suffix -> format, for ``read_trajectory`` / ``write_trajectory``."""

_QUAT_SCALE = 10**14
"""Quaternion components are written as integer multiples of 1 / _QUAT_SCALE (see module docstring)."""

# ------------------------------------------------------------------------------------------------- TUM


def read_tum(source: Source) -> Trajectory:
    """Read a TUM trajectory: one pose per line, ``t tx ty tz qx qy qz qw``.

    ``t`` in seconds, translation in metres, quaternion (x, y, z, w) of the camera-to-world rotation
    (normalised on reading). ``#`` starts a comment line; commas are accepted as separators.
    Timestamps must strictly increase.
    """
    name, rows = _read_rows(source)
    _check_nonempty(name, rows)
    times = np.empty(len(rows))
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    for k, (line, fields) in enumerate(rows):
        values = _numbers(name, line, fields, 8, "t tx ty tz qx qy qz qw")
        if k and not values[0] > times[k - 1]:
            raise InputError(
                name,
                f"line {line}: timestamp {_num(values[0])} is not after the previous one ({_num(times[k - 1])}); "
                "TUM trajectories must be sorted by time",
            )
        times[k] = values[0]
        poses[k, :3, :3] = _rotation(name, line, values[4:8])
        poses[k, :3, 3] = values[1:4]
    return Trajectory(times, poses)


def write_tum(target: Source, trajectory: Trajectory, header: bool = True) -> None:
    """Write ``trajectory`` as TUM ``t tx ty tz qx qy qz qw`` lines (camera-to-world, metres, seconds).

    header: start with a ``#`` comment naming the columns.
    """
    _check_finite(trajectory.poses, "poses")
    _check_finite(trajectory.timestamps, "timestamps")
    if not np.all(np.diff(trajectory.timestamps) > 0):
        raise ValueError("TUM timestamps must strictly increase")
    lines = ["# timestamp tx ty tz qx qy qz qw"] if header else []
    for t, T in zip(trajectory.timestamps, trajectory.poses, strict=True):
        lines.append(" ".join([_num(t), *map(_num, T[:3, 3]), *_quaternion_text(T[:3, :3])]))
    _write_text(target, lines)


# ----------------------------------------------------------------------------------------------- KITTI


def read_kitti(source: Source, timestamps: np.ndarray | None = None) -> Trajectory:
    """Read a KITTI odometry pose file: 12 numbers per line, the top 3x4 of ``T_world_cam``, row-major.

    KITTI files carry no time: ``timestamps`` (N,) seconds if given (one per pose), else the pose
    index 0, 1, 2, ... as float.
    """
    name, rows = _read_rows(source)
    _check_nonempty(name, rows)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    for k, (line, fields) in enumerate(rows):
        poses[k, :3, :] = np.reshape(_numbers(name, line, fields, 12, "the top 3x4 of a pose, row-major"), (3, 4))
    return Trajectory(_timestamps_for(name, timestamps, len(poses)), orthonormalize_poses(poses))


def write_kitti(target: Source, trajectory: Trajectory) -> None:
    """Write the top 3x4 of each ``T_world_cam``, row-major, 12 numbers per line. Timestamps are not written."""
    _check_finite(trajectory.poses, "poses")
    _write_text(target, [" ".join(map(_num, T[:3, :].reshape(-1))) for T in trajectory.poses])


# ------------------------------------------------------------------------------------- Open3D / Redwood


def read_log(source: Source, timestamps: np.ndarray | None = None) -> Trajectory:
    """Read an Open3D / Redwood ``.log`` trajectory.

    Per pose: a metadata line of three integers (``frame_id frame_id count`` as Open3D writes it), then
    four lines of four numbers, the (4, 4) ``T_world_cam``. The file has no time: ``timestamps`` (N,)
    seconds if given, else each pose's frame id (the first metadata number) as float.
    """
    name, rows = _read_rows(source)
    _check_nonempty(name, rows)
    if len(rows) % 5:
        line = rows[-(len(rows) % 5)][0]
        raise InputError(name, f"line {line}: incomplete pose (each pose is a metadata line and 4 rows of 4 numbers)")
    frame_ids = np.empty(len(rows) // 5)
    poses = np.empty((len(rows) // 5, 4, 4))
    for k in range(len(frame_ids)):
        line, fields = rows[5 * k]
        frame_ids[k] = _log_metadata(name, line, fields)[0]
        for r in range(4):
            line, fields = rows[5 * k + 1 + r]
            poses[k, r] = _numbers(name, line, fields, 4, "one row of a 4x4 pose")
        if not np.allclose(poses[k, 3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
            raise InputError(name, f"line {line}: last row of the pose is {poses[k, 3].tolist()}, expected 0 0 0 1")
    return Trajectory(
        frame_ids if timestamps is None else _timestamps_for(name, timestamps, len(poses)), orthonormalize_poses(poses)
    )


def write_log(target: Source, trajectory: Trajectory, frame_ids: np.ndarray | None = None) -> None:
    """Write an Open3D ``.log``: per pose ``id id id+1`` then the 4 rows of ``T_world_cam``.

    frame_ids: (N,) integers for the metadata lines; default 0, 1, 2, ... Timestamps are not written.
    """
    ids = np.arange(len(trajectory)) if frame_ids is None else np.asarray(frame_ids, dtype=np.int64)
    if len(ids) != len(trajectory):
        raise ValueError(f"{len(ids)} frame ids for {len(trajectory)} poses")
    _check_finite(trajectory.poses, "poses")
    lines = []
    for i, T in zip(ids, trajectory.poses, strict=True):
        lines.append(f"{int(i)} {int(i)} {int(i) + 1}")
        lines.extend(" ".join(map(_num, row)) for row in T)
    _write_text(target, lines)


# ------------------------------------------------------------------------------------------------- g2o


@dataclass
class PoseGraph:
    """A 3D pose graph: vertex ``ids[k]`` has pose ``poses[k]`` (T_world_cam), plus edges.

    ids: (N,) int64, unique. poses: (N, 4, 4) float64. fixed: ids of vertices held fixed (g2o ``FIX``).
    """

    ids: np.ndarray
    poses: np.ndarray
    edges: list[Edge] = field(default_factory=list)
    fixed: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.ids = np.asarray(self.ids, dtype=np.int64).reshape(-1)
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        if len(self.ids) != len(self.poses):
            raise ValueError(f"{len(self.ids)} vertex ids for {len(self.poses)} poses")
        if len(np.unique(self.ids)) != len(self.ids):
            raise ValueError("vertex ids are not unique")

    def pose(self, vertex_id: int) -> np.ndarray:
        """(4, 4) pose of vertex ``vertex_id``; KeyError if there is none."""
        hits = np.flatnonzero(self.ids == vertex_id)
        if not len(hits):
            raise KeyError(vertex_id)
        return self.poses[hits[0]]


_G2O_VERTEX = "VERTEX_SE3:QUAT"
_G2O_EDGE = "EDGE_SE3:QUAT"
_G2O_FIX = "FIX"
_UPPER = np.triu_indices(6)
_SWAP = np.array([3, 4, 5, 0, 1, 2])
"""Index permutation between (rotation, translation) and g2o's (translation, rotation); its own inverse."""


def read_g2o(source: Source) -> PoseGraph:
    """Read a 3D g2o pose graph: ``VERTEX_SE3:QUAT``, ``EDGE_SE3:QUAT`` and ``FIX`` lines.

    ``VERTEX_SE3:QUAT id x y z qx qy qz qw``: vertex pose ``x_id`` (T_world_cam).
    ``EDGE_SE3:QUAT i j x y z qx qy qz qw`` + the 21 upper-triangular entries (row-major) of the 6x6
    information matrix: measurement ``T_i_j = x_i^-1 x_j``. g2o orders the information (translation,
    rotation); it is permuted here to recon's (rotation, translation). Only the order changes: the
    matrix keeps g2o's meaning otherwise (the same as GTSAM's ``readG2o``). Other element types are an
    ``InputError``; so is an edge or ``FIX`` naming a vertex the file does not define.
    """
    name, rows = _read_rows(source)
    ids: list[int] = []
    poses: list[np.ndarray] = []
    edges: list[tuple[int, Edge]] = []
    fixed: list[tuple[int, int]] = []
    for line, fields in rows:
        tag, args = fields[0], fields[1:]
        if tag == _G2O_VERTEX:
            values = _numbers(name, line, args, 8, f"{_G2O_VERTEX} id x y z qx qy qz qw")
            ids.append(_integer(name, line, args[0]))
            poses.append(_pose_from_vector(name, line, values[1:]))
        elif tag == _G2O_EDGE:
            values = _numbers(name, line, args, 30, f"{_G2O_EDGE} i j x y z qx qy qz qw and 21 information entries")
            info = np.zeros((6, 6))
            info[_UPPER] = values[9:]
            info = info + np.triu(info, 1).T
            i, j = _integer(name, line, args[0]), _integer(name, line, args[1])
            edges.append((line, Edge(i, j, _pose_from_vector(name, line, values[2:9]), info[np.ix_(_SWAP, _SWAP)])))
        elif tag == _G2O_FIX:
            if not args:
                raise InputError(name, f"line {line}: FIX names no vertex")
            fixed.extend((line, _integer(name, line, a)) for a in args)
        else:
            raise InputError(
                name, f"line {line}: unsupported g2o element {tag!r} (supported: {_G2O_VERTEX}, {_G2O_EDGE}, FIX)"
            )
    known = set(ids)
    if len(known) != len(ids):
        duplicate = next(v for v, n in zip(*np.unique(ids, return_counts=True), strict=True) if n > 1)
        raise InputError(name, f"vertex {int(duplicate)} is defined more than once")
    for line, edge in edges:
        if edge.i not in known or edge.j not in known:
            raise InputError(name, f"line {line}: edge {edge.i} -> {edge.j} names a vertex the file does not define")
    for line, vertex in fixed:
        if vertex not in known:
            raise InputError(name, f"line {line}: FIX names vertex {vertex}, which the file does not define")
    stack = np.stack(poses) if poses else np.zeros((0, 4, 4))
    return PoseGraph(np.array(ids, dtype=np.int64), stack, [e for _, e in edges], [v for _, v in fixed])


def write_g2o(target: Source, graph: PoseGraph) -> None:
    """Write ``graph`` as g2o ``VERTEX_SE3:QUAT`` / ``EDGE_SE3:QUAT`` / ``FIX`` lines.

    Each edge's information (rotation, translation) is permuted to g2o's (translation, rotation) and
    written as its 21 upper-triangular entries; it must be symmetric (ValueError otherwise).
    """
    _check_finite(graph.poses, "vertex poses")
    lines = []
    for vertex_id, T in zip(graph.ids, graph.poses, strict=True):
        lines.append(" ".join([_G2O_VERTEX, str(int(vertex_id)), *_pose_vector_text(T)]))
    for edge in graph.edges:
        info = edge.information
        _check_finite(edge.T_i_j, f"edge {edge.i} -> {edge.j} pose")
        _check_finite(info, f"edge {edge.i} -> {edge.j} information")
        if not np.allclose(info, info.T, rtol=1e-9, atol=1e-12):
            raise ValueError(f"edge {edge.i} -> {edge.j}: information matrix is not symmetric")
        upper = info[np.ix_(_SWAP, _SWAP)][_UPPER]
        lines.append(" ".join([_G2O_EDGE, str(edge.i), str(edge.j), *_pose_vector_text(edge.T_i_j), *map(_num, upper)]))
    if graph.fixed:
        lines.append(" ".join([_G2O_FIX, *(str(int(v)) for v in graph.fixed)]))
    _write_text(target, lines)


# ------------------------------------------------------------------------------------------- by suffix


def read_trajectory(path: str | os.PathLike, timestamps: np.ndarray | None = None) -> Trajectory:
    """Read a trajectory, choosing the format by suffix: ``.tum``/``.txt`` TUM, ``.kitti`` KITTI, ``.log`` Open3D.

    timestamps: (N,) seconds for the formats without time (KITTI, .log); ignored for TUM.
    """
    fmt = _format_for(path)
    if fmt == "tum":
        return read_tum(path)
    if fmt == "kitti":
        return read_kitti(path, timestamps)
    return read_log(path, timestamps)


def write_trajectory(path: str | os.PathLike, trajectory: Trajectory) -> None:
    """Write a trajectory atomically in the format its suffix names (see ``read_trajectory``)."""
    writers = {"tum": write_tum, "kitti": write_kitti, "log": write_log}
    writers[_format_for(path)](path, trajectory)


def _format_for(path: str | os.PathLike) -> str:
    suffix = Path(path).suffix.lower()
    if suffix not in TRAJECTORY_SUFFIXES:
        supported = ", ".join(TRAJECTORY_SUFFIXES)
        raise InputError(path, f"unknown trajectory format {suffix or '(no suffix)'!r} (supported: {supported})")
    return TRAJECTORY_SUFFIXES[suffix]


# --------------------------------------------------------------------------------------------- reading


def _read_rows(source: Source) -> tuple[str, list[tuple[int, list[str]]]]:
    """(name for messages, [(line number from 1, fields)]) of the non-blank, non-``#`` lines of ``source``."""
    with _open_text(source) as (name, handle):
        try:
            rows = []
            for number, text in enumerate(handle, start=1):
                stripped = text.strip()
                if stripped and not stripped.startswith("#"):
                    rows.append((number, stripped.replace(",", " ").split()))
        except UnicodeDecodeError:
            raise InputError(name, "not a text file") from None
    return name, rows


@contextlib.contextmanager
def _open_text(source: Source) -> Iterator[tuple[str, IO[str]]]:
    if hasattr(source, "read"):
        yield str(getattr(source, "name", "<stream>")), source  # type: ignore[misc]
        return
    path = Path(source)  # type: ignore[arg-type]
    with text_errors(path):
        try:
            handle = open(path, encoding="utf-8")  # noqa: SIM115 (closed below)
        except IsADirectoryError:
            raise InputError(path, "is a folder, expected a file") from None
    with handle:
        yield str(path), handle


def _check_nonempty(name: str, rows: list[tuple[int, list[str]]]) -> None:
    if not rows:
        raise InputError(name, "contains no poses")


def _numbers(name: str, line: int, fields: list[str], count: int, what: str) -> np.ndarray:
    """(count,) float64 of ``fields``; InputError naming file and line for a wrong count or a non-number."""
    if len(fields) != count:
        raise InputError(name, f"line {line}: expected {count} numbers ({what}), found {len(fields)}")
    values = np.empty(count)
    for k, text in enumerate(fields):
        try:
            values[k] = float(text)
        except ValueError:
            raise InputError(name, f"line {line}: {text!r} (column {k + 1}) is not a number") from None
        if not np.isfinite(values[k]):
            raise InputError(name, f"line {line}: {text!r} (column {k + 1}) is not a finite number")
    return values


def _integer(name: str, line: int, text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise InputError(name, f"line {line}: {text!r} is not an integer id") from None


def _rotation(name: str, line: int, q: np.ndarray) -> np.ndarray:
    if not np.linalg.norm(q) > 1e-12:
        raise InputError(name, f"line {line}: quaternion {q.tolist()} has zero length")
    return quaternion_to_matrix(q)


def _pose_from_vector(name: str, line: int, values: np.ndarray) -> np.ndarray:
    """(4, 4) pose from ``x y z qx qy qz qw``."""
    T = np.eye(4)
    T[:3, :3] = _rotation(name, line, values[3:7])
    T[:3, 3] = values[:3]
    return T


def _log_metadata(name: str, line: int, fields: list[str]) -> list[int]:
    if len(fields) != 3:
        raise InputError(
            name, f"line {line}: expected a metadata line of 3 integers (id id count), found {len(fields)} fields"
        )
    try:
        return [int(f) for f in fields]
    except ValueError:
        raise InputError(name, f"line {line}: metadata line {' '.join(fields)!r} is not 3 integers") from None


def _timestamps_for(name: str, timestamps: np.ndarray | None, count: int) -> np.ndarray:
    if timestamps is None:
        return np.arange(count, dtype=np.float64)
    times = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    if len(times) != count:
        raise InputError(name, f"{count} poses in the file but {len(times)} timestamps were given")
    return times


# --------------------------------------------------------------------------------------------- writing


def _check_finite(values: np.ndarray, what: str) -> None:
    """ValueError when ``values`` hold inf or nan: the readers would reject the file."""
    if not np.isfinite(values).all():
        raise ValueError(f"{what} contain inf or nan")


def _num(value: float) -> str:
    """Shortest text that reads back as the same float64."""
    return repr(float(value))


def _pose_vector_text(T: np.ndarray) -> list[str]:
    """``x y z qx qy qz qw`` of a (4, 4) pose as text."""
    return [*map(_num, T[:3, 3]), *_quaternion_text(T[:3, :3])]


def _quaternion_text(R: np.ndarray) -> list[str]:
    """Text of the quaternion (x, y, z, w), w >= 0, of rotation R, stable under read -> write.

    Components are multiples of 1e-14. Of the grid points next to the exact quaternion, the first (nearest
    first) whose matrix converts back to itself is written, so re-writing a read file gives the same text.
    """
    q = matrix_to_quaternion(R)
    base = np.rint(q * _QUAT_SCALE).astype(np.int64)
    for step in _QUAT_STEPS:
        k = base + step
        if _quaternion_is_stable(k):
            return [_num(v) for v in k / _QUAT_SCALE]
    return [_num(v) for v in base / _QUAT_SCALE]  # not seen in practice; still within 1e-14 of R


def _quaternion_is_stable(k: np.ndarray) -> bool:
    again = matrix_to_quaternion(quaternion_to_matrix(k / _QUAT_SCALE))
    return bool(np.array_equal(np.rint(again * _QUAT_SCALE).astype(np.int64), k))


_QUAT_STEPS = sorted(itertools.product((0, 1, -1), repeat=4), key=lambda s: sum(map(abs, s)))
"""Grid offsets tried around the rounded quaternion, nearest first (the zero offset first)."""


def _write_text(target: Source, lines: list[str]) -> None:
    """Write ``lines`` (newline-terminated) to a handle, or atomically to a path."""
    text = "".join(f"{line}\n" for line in lines)
    if hasattr(target, "write"):
        target.write(text)  # type: ignore[union-attr]
        return
    atomic_write_text(Path(target), text)  # type: ignore[arg-type]
