"""Atomic writes: a temporary file (or folder) in the destination's folder, then ``os.replace``.

An interrupted write never leaves a half file under the final name that a later run would take as
finished. Files get the usual permissions (0666 minus the umask). Every atomic write in recon goes
through this module.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np


def atomic_path(path: str | os.PathLike) -> contextlib.AbstractContextManager[Path]:
    """Yield a temporary path with ``path``'s suffix; on success it is renamed to ``path``.

    For libraries that write to a path themselves (Open3D, trimesh, torch.save) and pick the format
    from the suffix. On an exception the temporary file is removed and ``path`` is untouched.
    """
    path = Path(path)
    temp = path.with_name(f".{path.stem}.{_unique()}.tmp{path.suffix}")
    return _replacing(path, temp, _rename, _unlink)


def atomic_folder(path: str | os.PathLike) -> contextlib.AbstractContextManager[Path]:
    """Yield a temporary folder path beside ``path`` (not yet created); on success it becomes ``path``.

    An existing ``path`` (a file, or a folder that is not empty) is moved aside first and removed once the
    new folder is in place. On an exception the temporary folder is removed and ``path`` is untouched.
    """
    path = Path(path)
    temp = path.with_name(f".{path.name}.{_unique()}.tmp")
    return _replacing(path, temp, _replace_folder, _remove_tree)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically, fsynced before the rename."""
    with atomic_path(path) as temp:
        fd = os.open(temp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write UTF-8 ``text`` (newlines as given) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_png(path: Path, image: np.ndarray) -> None:
    """Write a PNG atomically: (H, W, 3) uint8 RGB colour or (H, W) uint8/uint16 single channel."""
    data = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    ok, encoded = cv2.imencode(".png", data)
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, encoded.tobytes())


@contextlib.contextmanager
def _replacing(
    path: Path, temp: Path, install: Callable[[Path, Path], None], discard: Callable[[Path], None]
) -> Iterator[Path]:
    """Yield ``temp``; then ``install(temp, path)``, or on any exception ``discard(temp)`` and re-raise."""
    try:
        yield temp
        install(temp, path)
    except BaseException:
        discard(temp)
        raise


def _unique() -> str:
    # The pid and a random tag keep concurrent writers (threads, processes) off each other's temporaries.
    return f"{os.getpid()}.{secrets.token_hex(4)}"


def _replace_folder(temp: Path, path: Path) -> None:
    """Move the finished ``temp`` folder to ``path`` (replacing an existing one last)."""
    if path.exists() and not (path.is_dir() and not any(path.iterdir())):
        old = path.with_name(f".{path.name}.{_unique()}.old")
        os.replace(path, old)
        os.replace(temp, path)
        with contextlib.suppress(OSError):
            _remove(old)
        return
    os.replace(temp, path)


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)
    else:
        path.unlink()


def _rename(temp: Path, path: Path) -> None:
    os.replace(temp, path)


def _unlink(path: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)


def _remove_tree(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)
