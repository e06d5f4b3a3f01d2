"""Atomic writes: a temporary file in the destination's folder, then ``os.replace``.

An interrupted write never leaves a half file under the final name that a later run would take as
finished. Files get the usual permissions (0666 minus the umask).
"""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path with ``path``'s suffix; on success it is renamed to ``path``.

    For libraries that write to a path themselves (Open3D, trimesh, torch.save) and pick the format
    from the suffix. On an exception the temporary file is removed and ``path`` is untouched.
    """
    path = Path(path)
    temp = path.with_name(f".{path.stem}.{os.getpid()}.{secrets.token_hex(4)}.tmp{path.suffix}")
    try:
        yield temp
        os.replace(temp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(temp)
        raise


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
