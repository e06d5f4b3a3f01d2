"""The run directory: lock, stage records written last, output hashes, fingerprints, temporaries."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from recon.errors import RunDirError
from recon.rundir import RunDir, fingerprint, sha256_file


def test_fingerprint_is_canonical_and_sensitive() -> None:
    a = fingerprint({"x": 1.0, "y": [1, 2]}, np.arange(3.0))
    assert a == fingerprint({"y": [1, 2], "x": 1.0}, np.arange(3.0))  # key order does not matter
    assert a != fingerprint({"x": 1.0 + 1e-15, "y": [1, 2]}, np.arange(3.0))  # floats compared exactly
    assert a != fingerprint({"x": 1.0, "y": [1, 2]}, np.arange(3.0).astype(np.float32))  # dtype matters
    assert a != fingerprint({"x": 1.0, "y": [1, 2]}, np.arange(3.0).reshape(3, 1))  # shape matters
    assert fingerprint(None) != fingerprint("None")


def test_second_lock_in_the_same_process_is_refused(tmp_path: Path) -> None:
    with RunDir(tmp_path / "run") as run:
        assert run.locked
        with pytest.raises(RunDirError, match="in use by another recon run"):
            RunDir(tmp_path / "run").acquire()
    with RunDir(tmp_path / "run") as again:  # released on exit
        assert again.locked


def test_lock_held_by_another_process_is_refused(tmp_path: Path) -> None:
    script = textwrap.dedent(
        f"""
        import sys, time
        from recon.rundir import RunDir
        with RunDir({str(tmp_path / "run")!r}):
            print("locked", flush=True)
            sys.stdin.readline()
        """
    )
    holder = subprocess.Popen([sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "locked"
        with pytest.raises(RunDirError, match=rf"in use by another recon run \(pid {holder.pid}\)"):
            RunDir(tmp_path / "run").acquire()
    finally:
        holder.communicate("\n", timeout=30)
    with RunDir(tmp_path / "run"):
        pass


def test_a_file_is_not_a_run_directory(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("x")
    with pytest.raises(RunDirError, match="not a folder"):
        RunDir(tmp_path / "file").acquire()


def test_stage_is_done_only_after_its_entry_and_while_outputs_keep_their_hash(tmp_path: Path) -> None:
    with RunDir(tmp_path) as run:
        arrays = run.save_arrays("register", {"poses": np.eye(4)[None], "ids": np.arange(3)})
        meta = run.save_json("register", {"failures": []})
        assert not run.is_done("register", "fp1")  # outputs written, entry not yet: not done
        run.mark_done("register", "fp1", [arrays, meta], seconds=1.5)
        assert run.is_done("register", "fp1")
        assert not run.is_done("register", "fp2")  # another fingerprint: stale
        assert run.stage_entry("register")["seconds"] == 1.5
        assert run.stage_entry("register")["outputs"]["stages/register.npz"] == sha256_file(arrays)
        np.testing.assert_array_equal(run.load_arrays("register")["ids"], np.arange(3))
        assert run.load_json("register") == {"failures": []}
        meta.write_text("{}")  # changed behind the run's back
        assert not run.is_done("register", "fp1")
        run.forget("register")
        assert run.stage_entry("register") is None


def test_writes_need_the_lock(tmp_path: Path) -> None:
    run = RunDir(tmp_path)
    with pytest.raises(RunDirError, match="without holding its lock"):
        run.save_json("x", {})


def test_temporaries_of_a_killed_run_are_removed(tmp_path: Path) -> None:
    (tmp_path / "stages" / "train").mkdir(parents=True)
    left = [tmp_path / ".mesh.123.abcd.tmp.ply", tmp_path / "stages" / "train" / ".checkpoint.pt.x1y2.tmp"]
    for path in left:
        path.write_bytes(b"half")
    kept = tmp_path / "mesh.ply"
    kept.write_bytes(b"whole")
    with RunDir(tmp_path):
        pass
    assert not any(p.exists() for p in left)
    assert kept.read_bytes() == b"whole"


def test_unreadable_state_is_a_clear_error(tmp_path: Path) -> None:
    (tmp_path / "state.json").write_text("{not json")
    with RunDir(tmp_path) as run, pytest.raises(RunDirError, match="state.json: unreadable"):
        run.read_state()
