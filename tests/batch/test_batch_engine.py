"""recon batch's engine: config errors and a missing Dask without a cluster, and real loopback Dask clusters
running the pipeline (isolation, retries, resumption, a killed worker).

The cluster tests run ``recon.pipeline.run_pipeline`` for real on tiny synthetic TUM folders (20 frames at
160 x 120) with fast config overrides, plus one broken folder whose ``rgb.txt`` names missing images.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import psutil
import pytest
import yaml

from recon.batch.engine import run_batch
from recon.batch.spec import BatchSpec, SequenceSpec
from recon.batch.summary import read_result
from recon.errors import ReconError
from recon.synthetic import SyntheticConfig, write_synthetic

FAST = {
    "train": {"steps": 0},
    "register": {"method": "sift-refit"},
    "fuse": {"voxel_size": 0.05, "block_count": 2000},
    "export": {"plot": False},
}
"""Config overrides that keep one pipeline run on a 20-frame, 160 x 120 sequence to a few seconds."""


def _synthetic(folder: Path, seed: int) -> Path:
    return write_synthetic(folder, SyntheticConfig(n_frames=20, width=160, height=120, seed=seed))


@pytest.fixture(scope="module")
def sequences(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Three good synthetic sequences and one broken one (its rgb.txt names images that do not exist)."""
    root = tmp_path_factory.mktemp("sequences")
    good = {f"room-{k}": _synthetic(root / f"room-{k}", seed) for seed, k in enumerate("abc")}
    broken = root / "broken"
    broken.mkdir()
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt", "intrinsics.txt"):
        shutil.copy(good["room-a"] / name, broken / name)
    shutil.copytree(good["room-a"] / "depth", broken / "depth")
    return {**good, "broken": broken}


def _spec_file(folder: Path, paths: list[Path]) -> Path:
    spec = {"overrides": FAST, "sequences": [str(p) for p in paths]}
    path = folder / "batch.yaml"
    path.write_text(yaml.safe_dump(spec), encoding="utf-8")
    return path


def test_config_error_fails_only_its_sequence_without_a_cluster(tmp_path: Path) -> None:
    spec = BatchSpec((SequenceSpec(tmp_path / "seq", "seq", overrides=("nosuchsection.key=1",)),))
    summary = run_batch(spec, tmp_path / "out")
    (row,) = summary.sequences
    assert row.status == "failed" and "nosuchsection" in (row.error or "")
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["sequences"][0]["status"] == "failed"


def test_missing_dask_is_a_one_line_error_with_the_install_hint(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    spec = BatchSpec((SequenceSpec(tmp_path / "seq", "seq"),))
    with pytest.raises(ReconError, match=r"pip install 'recon\[batch\]'"):
        run_batch(spec, tmp_path / "out")


# ------------------------------------------------------------------------------------------ clusters


def _listening_hosts() -> set[str]:
    """Addresses that this process and its children (the local cluster: scheduler, nannies, workers) listen on."""
    me = psutil.Process()
    hosts = set()
    for proc in [me, *me.children(recursive=True)]:
        with contextlib.suppress(psutil.Error):
            hosts |= {c.laddr.ip for c in proc.net_connections(kind="inet") if c.status == psutil.CONN_LISTEN}
    return hosts


def _mtimes(run_dir: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in run_dir.iterdir() if p.is_file()}


def test_batch_on_local_cluster_isolates_failures_and_resumes(sequences: dict[str, Path], tmp_path: Path) -> None:
    spec = _spec_file(tmp_path, [sequences["room-a"], sequences["room-b"], sequences["broken"]])
    out = tmp_path / "out"
    calls: list[tuple[int, int]] = []
    listening: set[str] = set()

    def progress(done: int, total: int) -> None:
        calls.append((done, total))
        if done == 1:  # the cluster is up
            listening.update(_listening_hosts())

    summary = run_batch(spec, out, workers=2, retries=1, progress=progress)
    assert listening and listening <= {"127.0.0.1"}  # loopback only

    rows = {s.name: s for s in summary.sequences}
    assert [rows[n].status for n in ("room-a", "room-b", "broken")] == ["ok", "ok", "failed"]
    assert "InputError" in rows["broken"].error and "does not exist" in rows["broken"].error
    assert rows["broken"].attempts == 1  # an input error fails the same way again: recorded, not retried
    assert calls[0] == (0, 3) and calls[-1] == (3, 3)
    data = json.loads((out / "summary.json").read_text())
    for row in data["sequences"]:
        assert {"name", "status", "frames", "wall_s", "ate_rmse_m", "error"} <= set(row)
    for name in ("room-a", "room-b"):
        row = next(r for r in data["sequences"] if r["name"] == name)
        assert row["status"] == "ok" and row["error"] is None and row["frames"] == 20
        assert row["ate_rmse_m"] is not None and row["ate_rmse_m"] < 0.5 and row["wall_s"] > 0
        assert read_result(out / name) is not None
    assert data["totals"]["ok"] == 2 and data["totals"]["failed"] == 1
    assert read_result(out / "broken") is None and (out / "broken" / "batch_error.json").is_file()
    assert (out / "summary.csv").is_file() and (out / "summary.md").is_file()

    before = {name: _mtimes(out / name) for name in ("room-a", "room-b")}
    again = run_batch(spec, out, workers=2, retries=0)
    rows = {s.name: s for s in again.sequences}
    for name in ("room-a", "room-b"):
        assert rows[name].status == "ok" and rows[name].cached and rows[name].attempts == 0
        assert _mtimes(out / name) == before[name]  # nothing in its run directory was touched
    assert rows["broken"].status == "failed" and rows["broken"].attempts == 1  # redone, and failed again


@pytest.fixture
def cluster() -> Iterator[object]:
    """A loopback cluster the test can reach into (to kill one of its workers)."""
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as local:
        yield local


def _kill_a_busy_worker(address: str, out: Path, killed: list[str], timeout: float = 60.0) -> None:
    """Once a sequence's pipeline holds its run directory's lock, SIGKILL the worker process running it."""
    from distributed import Client

    with Client(address, timeout="10s") as client:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not killed:
            started = {p.parent.name for p in out.glob("*/.lock")}
            for worker, keys in client.processing().items():
                running = [name for name in started if any(f"recon-batch-{name}-" in str(k) for k in keys)]
                if running:
                    pid = client.run(os.getpid, workers=[worker])[worker]
                    os.kill(pid, signal.SIGKILL)
                    killed.append(running[0])
                    return
            time.sleep(0.02)


def test_batch_survives_a_killed_worker(sequences: dict[str, Path], tmp_path: Path, cluster: object) -> None:
    address = cluster.scheduler_address  # type: ignore[attr-defined]
    assert address.startswith("tcp://127.0.0.1:")
    spec = _spec_file(tmp_path, [sequences[k] for k in ("room-a", "room-b", "room-c")])
    out = tmp_path / "out"
    killed: list[str] = []
    killer = threading.Thread(target=_kill_a_busy_worker, args=(address, out, killed), daemon=True)
    killer.start()
    summary = run_batch(spec, out, scheduler=address, retries=0)
    killer.join(timeout=5)

    assert killed, "no worker was killed"
    assert [s.status for s in summary.sequences] == ["ok", "ok", "ok"], [s.error for s in summary.sequences]
    assert all(read_result(tmp_path / "out" / s.name) is not None for s in summary.sequences)
