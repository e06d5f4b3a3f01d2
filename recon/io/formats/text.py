"""Whitespace-separated numeric text files of the dataset layouts: tables, matrices and 4x4 poses.

Every reader raises ``InputError`` naming the file, and the line where there is one: a missing or
unreadable file, a line with the wrong number of columns, a field that is not a number. Lines that are
blank or start with ``#`` are skipped.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from recon.errors import InputError


@contextlib.contextmanager
def text_errors(path: Path) -> Iterator[None]:
    """Turn a missing file, undecodable text or an OS error while opening/reading ``path`` into an InputError."""
    try:
        yield
    except FileNotFoundError:
        raise InputError(path, "file does not exist") from None
    except UnicodeDecodeError:
        raise InputError(path, "not a text file") from None
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror})") from None


def read_rows(path: Path) -> list[tuple[int, list[str]]]:
    """(line number from 1, whitespace-split fields) of every non-blank line not starting with ``#``."""
    path = Path(path)
    with text_errors(path):
        text = path.read_text(encoding="utf-8")
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            rows.append((number, stripped.split()))
    return rows


def parse_floats(path: Path, number: int, fields: list[str]) -> list[float]:
    """Fields of line ``number`` of ``path`` as floats; InputError naming the line otherwise."""
    try:
        return [float(f) for f in fields]
    except ValueError:
        bad = next(f for f in fields if not _is_float(f))
        raise InputError(path, f"line {number}: {bad!r} is not a number") from None


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def read_table(path: Path, columns: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    """A numeric text table: ((N, columns) float64 values, (N,) line numbers).

    Every data line must have exactly ``columns`` numbers, described by ``what`` in the error message.
    """
    rows = read_rows(path)
    values = np.empty((len(rows), columns))
    lines = np.empty(len(rows), dtype=np.int64)
    for k, (number, fields) in enumerate(rows):
        if len(fields) != columns:
            raise InputError(path, f"line {number} has {len(fields)} columns, expected {columns} ({what})")
        values[k] = parse_floats(path, number, fields)
        lines[k] = number
    return values, lines


def read_matrix(path: Path, rows: int, cols: int) -> np.ndarray:
    """(rows, cols) float64 matrix from a whitespace-separated text file (``#`` comments allowed)."""
    table = read_rows(path)
    if len(table) != rows or any(len(fields) != cols for _, fields in table):
        widths = "/".join(str(n) for n in sorted({len(fields) for _, fields in table}))
        found = f"{len(table)} rows of {widths} numbers" if table else "no numbers"
        raise InputError(path, f"expected a {rows}x{cols} matrix, found {found}")
    return np.array([parse_floats(path, number, fields) for number, fields in table], dtype=np.float64)


def check_monotonic(path: Path, times: np.ndarray, lines: np.ndarray) -> None:
    """InputError naming the first line of ``path`` whose timestamp does not increase."""
    steps = np.diff(times)
    bad = np.flatnonzero(~(steps > 0))
    if len(bad):
        k = int(bad[0]) + 1
        raise InputError(
            path,
            f"line {lines[k]}: timestamp {times[k]:.6f} is not after the previous {times[k - 1]:.6f} "
            "(timestamps must increase)",
        )


def parse_pose(path: Path, values: list[float]) -> np.ndarray | None:
    """(4, 4) pose from 16 numbers read from ``path``; None when any is inf/nan (a frame without pose)."""
    if len(values) != 16:
        raise InputError(path, f"expected a 4x4 pose (16 numbers), found {len(values)}")
    T = np.array(values, dtype=np.float64).reshape(4, 4)
    if not np.isfinite(T).all():
        return None
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise InputError(path, f"last row of the 4x4 pose is {T[3].tolist()}, expected [0, 0, 0, 1]")
    return T


def read_pose_file(path: Path) -> np.ndarray | None:
    """(4, 4) camera-to-world pose from a text file of 16 numbers; None when it holds inf/nan."""
    values: list[float] = []
    for number, fields in read_rows(path):
        values.extend(parse_floats(path, number, fields))  # float() reads ScanNet's "-inf" and "nan"
    return parse_pose(path, values)
