"""Where log output goes: recon's own warnings on the console, everything else in the run's log file.

- ``configure_logging(verbose)``: the console handler (stderr) shows recon's warnings and errors and other
  libraries' errors only; ``verbose`` shows every record from DEBUG up. Recon's records are kept from DEBUG
  and other libraries' from INFO, so that a run's log file (``run_log``) gets them all.
- ``capture_native_output()``: Open3D's C++ logger prints ``[Open3D WARNING] ...`` lines to the process's
  standard output (through Python's ``print`` or straight to the file descriptor), which Python logging
  cannot filter. While this context is open, file descriptors 1 and 2 go through pipes read by threads: each
  Open3D line becomes a record of the ``open3d`` logger at its level (so it lands in the run's log, and on
  the console only with ``verbose``); everything else is passed on to the real terminal unchanged. It
  yields the real terminal's streams, for output that must see a terminal (progress bars).
- ``run_log(path)``: every record of a run (DEBUG up) appended to ``path`` (``RUN_DIR/recon.log``).
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import queue
import re
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

__all__ = ["LOG_NAME", "Terminal", "capture_native_output", "configure_logging", "flush_native_output", "run_log"]

LOG_NAME = "recon.log"
"""The run's log file in the run directory."""

_FORMAT = "%(levelname)s %(name)s: %(message)s"
_FILE_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
_ANSI = rb"(?:\x1b\[[0-9;]*m)*"
_OPEN3D_LINE = re.compile(_ANSI + rb"\[Open3D (DEBUG|INFO|WARNING|ERROR)\] ?(.*?)" + _ANSI + rb"\r?\n?$", re.S)
_OPEN3D_PREFIX = b"[Open3D "
_LEVELS = {b"DEBUG": logging.DEBUG, b"INFO": logging.INFO, b"WARNING": logging.WARNING, b"ERROR": logging.ERROR}

open3d_logger = logging.getLogger("open3d")


class _ConsoleFilter(logging.Filter):
    """Recon's records from WARNING, other libraries' from ERROR; everything when verbose."""

    def __init__(self, verbose: bool) -> None:
        super().__init__()
        self.verbose = verbose

    def filter(self, record: logging.LogRecord) -> bool:
        if self.verbose:
            return True
        ours = record.name == "recon" or record.name.startswith("recon.") or record.name == "__main__"
        return record.levelno >= (logging.WARNING if ours else logging.ERROR)


def configure_logging(verbose: bool = False) -> None:
    """The root logger's console handler (stderr, see ``_ConsoleFilter``) and levels; replaces any earlier
    configuration's handlers. Python warnings become records of ``py.warnings``."""
    root = logging.getLogger()
    for handler in [h for h in root.handlers if getattr(h, "_recon_console", False)]:
        root.removeHandler(handler)
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter(_FORMAT))
    handler.addFilter(_ConsoleFilter(verbose))
    handler._recon_console = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.setLevel(logging.DEBUG if verbose else logging.INFO)
    logging.getLogger("recon").setLevel(logging.DEBUG)
    logging.captureWarnings(True)


@contextlib.contextmanager
def run_log(path: str | os.PathLike) -> Iterator[Path]:
    """Append every log record (recon's from DEBUG, the rest from INFO; see ``configure_logging``) to ``path``
    while the context is open."""
    path = Path(path)
    handler = logging.FileHandler(path, mode="a", encoding="utf-8")
    handler.setLevel(logging.DEBUG)
    handler.setFormatter(logging.Formatter(_FILE_FORMAT))
    root = logging.getLogger()
    root.addHandler(handler)
    logging.getLogger(__name__).info("log of %s (pid %d)", path.parent, os.getpid())
    try:
        yield path
    finally:
        flush_native_output()  # Open3D's last lines, still in the relays, belong to this run
        root.removeHandler(handler)
        handler.close()


@dataclass
class Terminal:
    """The real standard output and error while ``capture_native_output`` holds file descriptors 1 and 2:
    text streams on duplicates of the original descriptors (None outside the context)."""

    stdout: TextIO | None = None
    stderr: TextIO | None = None


class _Relay(threading.Thread):
    """Reads a pipe line by line: Open3D lines go to ``records`` as (level, message), everything else to
    ``out_fd``. It never logs itself, so it never waits on a handler's lock held by a thread that is writing
    into its pipe."""

    def __init__(self, read_fd: int, out_fd: int, records: queue.SimpleQueue) -> None:
        super().__init__(name=f"recon-relay-{out_fd}", daemon=True)
        self.read_fd, self.out_fd, self.records = read_fd, out_fd, records
        self.broken = False  # the terminal went away (a closed pipe): keep draining, drop the output

    def run(self) -> None:
        pending = b""
        while chunk := _read(self.read_fd):
            pending += chunk
            *lines, pending = pending.split(b"\n")
            for line in lines:
                self._line(line + b"\n")
            # A partial line is passed on at once (a prompt, a progress line) unless it may become Open3D's.
            if pending and not _may_be_open3d(pending):
                self._write(pending)
                pending = b""
        if pending:
            self._line(pending)

    def _line(self, line: bytes) -> None:
        if line.startswith(_SYNC):  # flush_native_output's marker: everything before it has been read
            self.records.put((None, line[len(_SYNC) :].strip().decode()))
            return
        match = _OPEN3D_LINE.match(line)
        if match is None:
            self._write(line)
            return
        level, message = match.groups()
        self.records.put((_LEVELS[level], message.decode("utf-8", "replace").rstrip()))

    def _write(self, data: bytes) -> None:
        while data and not self.broken:
            try:
                data = data[os.write(self.out_fd, data) :]
            except OSError:
                self.broken = True


def _emit(records: queue.SimpleQueue) -> None:
    """Log each (level, message) of ``records`` as an ``open3d`` record, until None; a (None, key) item is
    ``flush_native_output``'s marker: it sets that flush's event."""
    while (item := records.get()) is not None:
        level, message = item
        if level is None:
            with contextlib.suppress(KeyError):
                _flushes.pop(message).set()
        else:
            open3d_logger.log(level, "%s", message)


_SYNC = b"\x00recon-flush "
_flushes: dict[str, threading.Event] = {}
_capturing = threading.Event()


def flush_native_output(timeout: float = 2.0) -> None:
    """Wait (up to ``timeout`` seconds) until every line written to file descriptors 1 and 2 so far has been
    relayed and logged, while ``capture_native_output`` is open; at once otherwise."""
    if not _capturing.is_set():
        return
    waits = []
    for stream, fd in ((sys.stdout, 1), (sys.stderr, 2)):
        _flush(stream)
        key, event = f"{fd}-{threading.get_ident()}-{time.monotonic_ns()}", threading.Event()
        _flushes[key] = event
        with contextlib.suppress(OSError):
            os.write(fd, _SYNC + key.encode() + b"\n")
            waits.append(event)
    deadline = time.monotonic() + timeout
    for event in waits:
        event.wait(max(0.0, deadline - time.monotonic()))


def _read(fd: int) -> bytes:
    try:
        return os.read(fd, 65536)
    except OSError:
        return b""


def _may_be_open3d(partial: bytes) -> bool:
    """Whether an unfinished line may still turn out to be an Open3D log line."""
    text = re.sub(rb"^" + _ANSI, b"", partial)
    if partial.startswith(b"\x1b") and not text:
        return True  # only a colour code so far
    return text.startswith(_OPEN3D_PREFIX) or _OPEN3D_PREFIX.startswith(text)


@contextlib.contextmanager
def capture_native_output() -> Iterator[Terminal]:
    """File descriptors 1 and 2 through ``_Relay`` threads while the context is open (see the module
    docstring); yields the real terminal's streams. On exit both descriptors are restored and the relays
    drained (a relay whose pipe a child process still holds open is left behind, with its descriptors)."""
    records: queue.SimpleQueue = queue.SimpleQueue()
    emitter = threading.Thread(target=_emit, args=(records,), name="recon-open3d-log", daemon=True)
    emitter.start()
    saved: list[tuple[int, int, _Relay]] = []  # (fd, a copy of the original, its relay)
    terminal = Terminal()
    try:
        for stream, fd in ((sys.stdout, 1), (sys.stderr, 2)):
            _flush(stream)
            copy = os.dup(fd)
            read_end, write_end = os.pipe()
            relay = _Relay(read_end, copy, records)
            relay.start()
            os.dup2(write_end, fd)
            os.close(write_end)  # fd is now the pipe's only write end
            saved.append((fd, copy, relay))
        terminal.stdout, terminal.stderr = _text_stream(saved[0][1], "stdout"), _text_stream(saved[1][1], "stderr")
        _capturing.set()
        yield terminal
    finally:
        _capturing.clear()
        for stream in (terminal.stdout, terminal.stderr):
            if stream is not None:
                _flush(stream)
                stream.close()
        for fd, copy, relay in reversed(saved):
            _flush(sys.stdout if fd == 1 else sys.stderr)
            os.dup2(copy, fd)  # closes the pipe's write end: the relay reads to the end and stops
            relay.join(timeout=2.0)
            if not relay.is_alive():
                os.close(copy)
                os.close(relay.read_fd)
        records.put(None)
        emitter.join(timeout=2.0)


def _text_stream(fd: int, name: str) -> TextIO:
    """A line-buffered text stream on a duplicate of ``fd``, encoded as the interpreter's own ``name``."""
    original = getattr(sys, f"__{name}__", None)
    encoding = getattr(original, "encoding", None) or "utf-8"
    return io.TextIOWrapper(os.fdopen(os.dup(fd), "wb"), encoding=encoding, errors="replace", line_buffering=True)


def _flush(stream: TextIO | None) -> None:
    with contextlib.suppress(Exception):
        if stream is not None:
            stream.flush()
