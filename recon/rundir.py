"""The run directory of ``recon run``: a lock, each stage's outputs under fixed names, and ``state.json``.

Layout (``RUN_DIR``)::

    .lock                 held (fcntl.flock) while a run uses the folder; a second run is refused
    state.json            {"format": 1, "stages": {stage: {"fingerprint", "outputs", "seconds", ...}}}
    stages/<stage>.npz    a stage's arrays (atomic ``np.savez``)
    stages/<stage>.json   a stage's scalars, lists and reports (atomic JSON)
    stages/<stage>/       a stage's own folder where it needs one (the train stage's checkpoints)
    mesh.ply, trajectory.*, report.json, ...   the final outputs (written by the export step)

A stage counts as done only when its outputs AND its state entry are written; the entry is written last
(atomically) and records the SHA-256 of every output, so a run killed at any point leaves either a finished
stage or one that reruns. ``fingerprint`` hashes what a stage's result depends on (the input's fingerprint,
the stage's config sections, the upstream stages' fingerprints); a stage whose recorded fingerprint
differs is stale and reruns.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import fcntl
import hashlib
import json
import logging
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from recon.errors import RunDirError
from recon.io.formats.atomic import atomic_path, atomic_write_text
from recon.io.formats.json import read_json, to_jsonable, write_json

__all__ = ["STATE_FORMAT", "RunDir", "fingerprint", "sha256_file"]

logger = logging.getLogger(__name__)

STATE_FORMAT = 1
LOCK_NAME = ".lock"
STATE_NAME = "state.json"
STAGES_DIR = "stages"


def fingerprint(*parts: Any) -> str:
    """SHA-256 (hex) of ``parts``: JSON-like values, dataclasses and numpy arrays (hashed by dtype, shape, bytes).

    Dict keys are sorted, so equal content gives equal fingerprints regardless of insertion order.
    """
    digest = hashlib.sha256()
    _feed(digest, list(parts))
    return digest.hexdigest()


def _feed(digest: Any, value: Any) -> None:
    """Feed a canonical, type-tagged serialisation of ``value`` into ``digest``."""
    if isinstance(value, np.ndarray):
        array = np.ascontiguousarray(value)
        digest.update(f"<array {array.dtype.str} {array.shape}>".encode())
        digest.update(array.tobytes())
    elif dataclasses.is_dataclass(value) and not isinstance(value, type):
        _feed(digest, {f.name: getattr(value, f.name) for f in dataclasses.fields(value)})
    elif isinstance(value, Mapping):
        digest.update(b"{")
        for key in sorted(value, key=str):
            digest.update(json.dumps(str(key)).encode())
            _feed(digest, value[key])
        digest.update(b"}")
    elif isinstance(value, list | tuple):
        digest.update(b"[")
        for item in value:
            _feed(digest, item)
        digest.update(b"]")
    else:
        # Floats by repr (exact); everything else through the JSON converter (paths, numpy scalars).
        digest.update(json.dumps(to_jsonable(value), sort_keys=True).encode())
    digest.update(b";")


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """SHA-256 (hex) of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(chunk):
            digest.update(block)
    return digest.hexdigest()


class RunDir:
    """One run directory: ``with RunDir(path) as run: ...`` holds its lock for the block.

    Raises RunDirError when ``path`` is not a usable folder, or when another process (or another
    ``RunDir`` of this process) holds the lock.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.stages_dir = self.path / STAGES_DIR
        self._lock_fd: int | None = None

    # ------------------------------------------------------------------------------------------ lock

    def __enter__(self) -> RunDir:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    @property
    def locked(self) -> bool:
        return self._lock_fd is not None

    def acquire(self) -> None:
        """Take the folder's lock (creating the folder), then remove temporary files of killed runs."""
        if self.path.exists() and not self.path.is_dir():
            raise RunDirError(f"{self.path}: exists and is not a folder")
        try:
            self.stages_dir.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as exc:
            raise RunDirError(f"{self.path}: cannot use as a run directory ({exc.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = _read_holder(fd)
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise RunDirError(f"{self.path}: in use by another recon run{holder}") from None
            raise RunDirError(f"{self.path}: cannot lock ({exc.strerror})") from None
        # The pid is for the refusal message only; the flock itself is what excludes.
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._lock_fd = fd
        self._remove_temporaries()

    def release(self) -> None:
        if self._lock_fd is not None:
            fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
            os.close(self._lock_fd)
            self._lock_fd = None

    def _require_lock(self) -> None:
        if self._lock_fd is None:
            raise RunDirError(f"{self.path}: written without holding its lock")

    def _remove_temporaries(self) -> None:
        """Delete the temporary files (``.name...tmp...``) that a killed run left; nobody else writes here."""
        for path in self.path.rglob(".*"):
            if path.is_file() and ".tmp" in path.name and path.name != LOCK_NAME:
                logger.debug("removing %s, left by an interrupted run", path)
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()

    # ----------------------------------------------------------------------------------------- state

    @property
    def state_path(self) -> Path:
        return self.path / STATE_NAME

    def read_state(self) -> dict[str, Any]:
        """The state dict; an empty one when there is none yet. RunDirError when it is unreadable."""
        if not self.state_path.is_file():
            return {"format": STATE_FORMAT, "stages": {}}
        try:
            state = read_json(self.state_path)
        except (OSError, ValueError) as exc:
            raise RunDirError(
                f"{self.state_path}: unreadable ({exc.__class__.__name__}); remove it to start over"
            ) from None
        if (
            not isinstance(state, dict)
            or state.get("format") != STATE_FORMAT
            or not isinstance(state.get("stages"), dict)
        ):
            raise RunDirError(f"{self.state_path}: not a recon run state (format {STATE_FORMAT} expected)")
        return state

    def stage_entry(self, stage: str) -> dict[str, Any] | None:
        """The recorded entry of ``stage``, or None."""
        return self.read_state()["stages"].get(stage)

    def is_done(self, stage: str, stage_fingerprint: str) -> bool:
        """True when ``stage`` is recorded with this fingerprint and every recorded output still has its hash."""
        entry = self.stage_entry(stage)
        if entry is None or entry.get("fingerprint") != stage_fingerprint:
            return False
        for name, digest in entry.get("outputs", {}).items():
            path = self.path / name
            if not path.is_file() or sha256_file(path) != digest:
                logger.warning("%s: output %s is missing or changed; rerunning %s", self.path, name, stage)
                return False
        return True

    def mark_done(
        self,
        stage: str,
        stage_fingerprint: str,
        outputs: list[Path],
        seconds: float,
    ) -> None:
        """Record ``stage`` as finished: call after all its ``outputs`` are written. The state is written last."""
        self._require_lock()
        state = self.read_state()
        state["stages"][stage] = {
            "fingerprint": stage_fingerprint,
            "outputs": {self._relative(p): sha256_file(p) for p in outputs},
            "seconds": float(seconds),
            "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        write_json(self.state_path, state)

    def forget(self, stage: str) -> None:
        """Drop ``stage``'s entry (its outputs stay until overwritten)."""
        self._require_lock()
        state = self.read_state()
        if state["stages"].pop(stage, None) is not None:
            write_json(self.state_path, state)

    def _relative(self, path: Path) -> str:
        try:
            return Path(path).resolve().relative_to(self.path.resolve()).as_posix()
        except ValueError:
            raise RunDirError(f"{path}: a stage output outside the run directory {self.path}") from None

    # ------------------------------------------------------------------------------------ stage files

    def stage_path(self, stage: str, suffix: str) -> Path:
        """``stages/<stage><suffix>``, e.g. ``stage_path("register", ".npz")``."""
        return self.stages_dir / f"{stage}{suffix}"

    def stage_folder(self, stage: str) -> Path:
        """``stages/<stage>/`` (created), for a stage that manages its own files."""
        folder = self.stages_dir / stage
        folder.mkdir(parents=True, exist_ok=True)
        return folder

    def save_arrays(self, stage: str, arrays: Mapping[str, np.ndarray]) -> Path:
        """Write ``stages/<stage>.npz`` atomically (uncompressed: fast to write and read). Returns its path."""
        self._require_lock()
        path = self.stage_path(stage, ".npz")
        with atomic_path(path) as temp, open(temp, "wb") as handle:
            np.savez(handle, **{k: np.asarray(v) for k, v in arrays.items()})
        return path

    def load_arrays(self, stage: str) -> dict[str, np.ndarray]:
        """The arrays of ``stages/<stage>.npz`` (loaded into memory; no pickles)."""
        path = self.stage_path(stage, ".npz")
        try:
            with np.load(path, allow_pickle=False) as data:
                return {k: data[k] for k in data.files}
        except (OSError, ValueError) as exc:
            raise RunDirError(f"{path}: unreadable stage output ({exc.__class__.__name__})") from None

    def save_json(self, stage: str, data: Any) -> Path:
        """Write ``stages/<stage>.json`` atomically. Returns its path."""
        self._require_lock()
        return write_json(self.stage_path(stage, ".json"), data)

    def load_json(self, stage: str) -> Any:
        path = self.stage_path(stage, ".json")
        try:
            return read_json(path)
        except (OSError, ValueError) as exc:
            raise RunDirError(f"{path}: unreadable stage output ({exc.__class__.__name__})") from None

    def write_text(self, name: str, text: str) -> Path:
        """Write ``RUN_DIR/name`` atomically. Returns its path."""
        self._require_lock()
        path = self.path / name
        atomic_write_text(path, text)
        return path


def _read_holder(fd: int) -> str:
    """`` (pid N)`` from the lock file's content, or '' when unreadable."""
    try:
        text = os.pread(fd, 64, 0).decode().strip()
    except OSError:
        return ""
    return f" (pid {text})" if text.isdigit() else ""
