"""Where log output goes: Open3D's lines and other libraries' chatter into the log file, the rest unchanged.

These run a small script in a child process, so that its file descriptors 1 and 2 are real (pytest's own
capture replaces ``sys.stdout``, which Open3D's Python binding prints through).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

SCRIPT = textwrap.dedent(
    """
    import logging, os, sys
    from recon.logs import capture_native_output, configure_logging, run_log

    configure_logging(verbose="-v" in sys.argv)
    import open3d as o3d

    with capture_native_output() as terminal, run_log(sys.argv[1]):
        print("python print line")
        os.write(1, b"raw fd1 line\\n")
        os.write(2, b"raw fd2 line\\n")
        o3d.io.read_point_cloud("/nonexistent/cloud.ply")  # [Open3D WARNING] Read PLY failed ...
        os.write(1, b"\\x1b[1;33m[Open3D WARNING] coloured by hand\\x1b[0;m\\n")
        logging.getLogger("recon.example").warning("recon's own warning")
        logging.getLogger("recon.example").debug("recon's debug line")
        logging.getLogger("somelib").warning("another library's warning")
        logging.getLogger("somelib").error("another library's error")
        terminal.stderr.write("straight to the terminal\\n")
        sys.stdout.write("partial...")
        sys.stdout.flush()
        print(" done")
    print("after the capture")
    """
)


def run_script(tmp_path: Path, *args: str) -> tuple[subprocess.CompletedProcess[str], str]:
    log = tmp_path / "recon.log"
    done = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(log), *args], capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 0, done.stderr
    return done, log.read_text()


def test_open3d_and_library_chatter_go_to_the_log_the_rest_to_the_terminal(tmp_path: Path) -> None:
    done, log = run_script(tmp_path)
    out, err = done.stdout, done.stderr
    assert out.splitlines() == ["python print line", "raw fd1 line", "partial... done", "after the capture"]
    assert "Open3D" not in out + err and "Read PLY failed" not in out + err
    for line in (
        "raw fd2 line",
        "WARNING recon.example: recon's own warning",
        "ERROR somelib: another library's error",
    ):
        assert line in err, line
    assert "straight to the terminal" in err
    assert "another library's warning" not in err and "debug line" not in err
    for line in (
        "WARNING open3d: Read PLY failed: unable to open file: /nonexistent/cloud.ply",
        "WARNING open3d: coloured by hand",
        "DEBUG recon.example: recon's debug line",
        "WARNING somelib: another library's warning",
    ):
        assert line in log, line
    assert "raw fd" not in log and "python print line" not in log


def test_verbose_brings_everything_back_to_the_console(tmp_path: Path) -> None:
    done, log = run_script(tmp_path, "-v")
    console = done.stdout + done.stderr
    for line in ("open3d: Read PLY failed", "somelib: another library's warning", "recon.example: recon's debug line"):
        assert line in console and line in log, line


def test_a_closed_terminal_does_not_hang_the_process(tmp_path: Path) -> None:
    """Like ``recon info ... | head -1``: once the reader is gone, the output is dropped, not blocked on."""
    script = textwrap.dedent(
        """
        import os
        from recon.logs import capture_native_output

        with capture_native_output():
            for k in range(20000):
                os.write(1, b"line %d of much more than a pipe holds\\n" % k)
        """
    )
    child = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    assert child.stdout is not None
    assert child.stdout.readline().startswith(b"line 0")
    child.stdout.close()
    assert child.wait(timeout=120) == 0
