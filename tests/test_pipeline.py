"""``recon run`` end to end on small synthetic sequences: outputs, caching, resumption after SIGKILL, bad input.

Most runs use ``register.method=sift-refit`` (fast, no model weights needed) and ``train.steps=0``. With
``register.refine.enabled=false`` a run is bit-reproducible (trajectories, g2o and mesh files byte-equal); Open3D's
tensor RGB-D odometry is not (its float32 reductions differ by ~1e-7 between identical calls, even on one
thread), so runs with refinement are compared with tolerances.
"""

from __future__ import annotations

import dataclasses
import gc
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from recon.config import Config, load_config
from recon.errors import ConfigError, InputError, ReconError, RunDirError
from recon.io.formats.json import read_json
from recon.io.formats.mesh import read_mesh
from recon.io.formats.trajectory import read_g2o, read_kitti, read_log, read_tum
from recon.odometry import CloudCache
from recon.pipeline import STAGES, run_pipeline
from recon.rundir import RunDir
from recon.stages import records
from recon.stages.loops import suppress_neighbours
from recon.stages.loops.candidates import LoopCandidate
from recon.stages.register import RegisterResult
from recon.synthetic import SyntheticConfig, render_sequence, write_synthetic
from recon.types import Sequence

FAST = ["train.steps=0", "register.method=sift-refit"]
"""No training, SIFT + RANSAC pairs: runs in seconds without model weights."""

REPRODUCIBLE = [*FAST, "register.refine.enabled=false"]
"""Without Open3D's (not bit-reproducible) odometry refinement."""

OUTPUTS = [
    "mesh.ply",
    "trajectory.tum",
    "trajectory.kitti",
    "trajectory.log",
    "posegraph.g2o",
    "trajectory.png",
    "config.yaml",
    "report.json",
    "report.html",
]
BYTE_STABLE = ["mesh.ply", "trajectory.tum", "trajectory.kitti", "trajectory.log", "posegraph.g2o", "trajectory.png"]


def config(*overrides: str) -> Config:
    return load_config(overrides=list(overrides))


@pytest.fixture(scope="module")
def small_seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """40 frames, 160 x 120, TUM layout with ground truth."""
    return write_synthetic(
        tmp_path_factory.mktemp("seq") / "small", SyntheticConfig(n_frames=40, width=160, height=120)
    )


@pytest.fixture(scope="module")
def medium_seq(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """60 frames, 320 x 240, TUM layout with ground truth."""
    return write_synthetic(
        tmp_path_factory.mktemp("seq") / "medium", SyntheticConfig(n_frames=60, width=320, height=240)
    )


@pytest.fixture(scope="module")
def small_run(small_seq: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished reproducible run of ``small_seq``; tests copy it before changing it."""
    out = tmp_path_factory.mktemp("runs") / "small"
    run_pipeline(small_seq, out, config(*REPRODUCIBLE))
    return out


def copy_run(run: Path, tmp_path: Path) -> Path:
    out = tmp_path / "run"
    shutil.copytree(run, out)
    return out


def statuses(result) -> dict[str, str]:
    return {s.name: s.status for s in result.stages}


def memory_sequence(n: int = 40, seed: int = 0, **kwargs) -> tuple[Sequence, np.ndarray, np.ndarray]:
    """An in-memory synthetic sequence (160 x 120) and its mutable colour and depth arrays."""
    rendered = render_sequence(SyntheticConfig(n_frames=n, width=160, height=120, seed=seed, **kwargs))
    return rendered.to_sequence(), rendered.colors, rendered.depths


# ---------------------------------------------------------------------------------------------- outputs


def summary_edges(report: dict) -> int:
    """Keyframe edges (odometry, skip, bridge) by the report's summary."""
    s = report["summary"]
    return s["edges_odometry"] + s["edges_skip"] + s["edges_bridge"]


def test_full_run_writes_every_output(medium_seq: Path, tmp_path: Path) -> None:
    result = run_pipeline(medium_seq, tmp_path / "run", config(*FAST))
    out = tmp_path / "run"
    for name in OUTPUTS:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert statuses(result) == {"train": "skipped", **{s: "ran" for s in STAGES[1:]}}

    mesh = read_mesh(out / "mesh.ply")
    assert len(mesh.triangles) > 1000 and mesh.colors is not None and mesh.colors.std() > 0.01
    tum = read_tum(out / "trajectory.tum")
    assert len(tum) == 60
    kitti = read_kitti(out / "trajectory.kitti", tum.timestamps)
    log = read_log(out / "trajectory.log", tum.timestamps)
    np.testing.assert_allclose(kitti.poses, tum.poses, atol=1e-9)
    np.testing.assert_allclose(log.poses, tum.poses, atol=1e-9)
    graph = read_g2o(out / "posegraph.g2o")
    keyframes = graph.ids
    np.testing.assert_allclose(graph.poses, tum.poses[keyframes], atol=1e-9)
    assert len(graph.edges) >= len(keyframes) - 1

    report = read_json(out / "report.json")
    for key in ("summary", "timings", "metrics", "loops", "failures", "segments", "edges", "train", "invocation"):
        assert key in report, key
    assert report["trust"]["trusted"] and report["trust"]["reasons"] == []  # an exact room, registered well
    # Every keyframe edge names the method whose pose won; on a textured room SIFT (the configured method) wins.
    edges = report["keyframe_edges"]
    assert len(edges) == summary_edges(report) and {e["method"] for e in edges if e["kind"] == "odometry"} == {
        "sift-refit"
    }
    assert report["edges"]["odometry"]["methods"] == {"sift-refit": report["edges"]["odometry"]["count"]}
    assert 0 <= report["summary"]["moving_depth_share"] < 0.02  # a static room: (almost) nothing left out as moving
    assert report["color_registration"]["applied"] is False  # rendered colour is registered to its depth
    machine = report["invocation"]["machine"]  # the CPU and the precision chosen for it
    assert machine["precision"] == "auto" and machine["cpu_model"]
    assert machine["compute_dtype"] == ("bfloat16" if machine["native_bf16"] else "float32")
    assert set(report["timings"]) == set(STAGES[1:])
    summary = report["summary"]
    assert summary["frames"] == 60 and summary["frames_reconstructed"] == 60 and summary["segments"] == 1
    assert summary["keyframes"] == len(keyframes) and summary["edges_bridge"] == 0
    assert 30 <= summary["frames_fused"] <= 60  # never two frames in a row skipped as a duplicate view
    assert report["metrics"]["ate"]["rmse_m"] < 0.02  # a few cm at most; ~1 mm measured
    assert report["metrics"]["rpe"]["pairs"] == 59
    assert result.ate_rmse_m == report["metrics"]["ate"]["rmse_m"]
    check = report["depth_check"]  # exact rendered depth, an estimate ~1 mm off: both at the depth's scale
    assert check["gap_frames"] == 5
    assert check["estimate_scale"] == pytest.approx(1.0, abs=0.03)
    assert check["ground_truth_scale"] == pytest.approx(1.0, abs=0.03)
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and "ATE" in html.upper()
    assert read_json(out / "report.json")["train"] == {"skipped": True, "reason": "train.steps=0"}
    assert load_config([out / "config.yaml"]).register.method == "sift-refit"  # the run's config, reloadable


def test_a_finished_run_holds_no_refinement_clouds(small_seq: Path, tmp_path: Path) -> None:
    """The run's objects sit in a reference cycle, so whatever they hold lives until a garbage collection, maybe past
    the interpreter's exit, where Open3D ends the process with exit status 1 for tensors still allocated (the ICP
    clouds a refining method caches). With the collector off, none may outlive the run."""
    gc.collect()
    gc.disable()
    try:
        run_pipeline(small_seq, tmp_path / "run", config(*FAST, "register.refine.method=hybrid+icp"))
        alive = [o for o in gc.get_objects() if isinstance(o, CloudCache)]
    finally:
        gc.enable()
    assert alive == []


def test_rerun_skips_every_stage_and_changes_nothing(small_run: Path, small_seq: Path, tmp_path: Path) -> None:
    out = copy_run(small_run, tmp_path)
    before = {name: (out / name).read_bytes() for name in BYTE_STABLE}
    report_before = read_json(out / "report.json")
    result = run_pipeline(small_seq, out, config(*REPRODUCIBLE))
    assert statuses(result) == {"train": "skipped", **{s: "cached" for s in STAGES[1:]}}
    assert {name: (out / name).read_bytes() for name in BYTE_STABLE} == before
    report = read_json(out / "report.json")
    assert report["invocation"]["stages"]["fuse"]["status"] == "cached"
    report.pop("invocation"), report_before.pop("invocation")
    assert report == report_before  # timings are those of the run that computed each stage


def test_changing_the_voxel_size_reruns_fuse_and_export_only(small_run: Path, small_seq: Path, tmp_path: Path) -> None:
    out = copy_run(small_run, tmp_path)
    trajectory = (out / "trajectory.tum").read_bytes()
    triangles = len(read_mesh(out / "mesh.ply").triangles)
    result = run_pipeline(small_seq, out, config(*REPRODUCIBLE, "fuse.voxel_size=0.02"))
    expected = {"train": "skipped", "register": "cached", "loops": "cached", "optimize": "cached"}
    assert statuses(result) == {**expected, "fuse": "ran", "export": "ran"}
    assert (out / "trajectory.tum").read_bytes() == trajectory
    assert len(read_mesh(out / "mesh.ply").triangles) < triangles  # coarser voxels, fewer triangles
    assert "voxel_size: 0.02" in (out / "config.yaml").read_text()


def test_force_reruns_from_the_named_stage(small_run: Path, small_seq: Path, tmp_path: Path) -> None:
    out = copy_run(small_run, tmp_path)
    before = {name: (out / name).read_bytes() for name in BYTE_STABLE}
    result = run_pipeline(small_seq, out, config(*REPRODUCIBLE), force="register")
    assert statuses(result) == {"train": "skipped", **{s: "ran" for s in STAGES[1:]}}
    assert {name: (out / name).read_bytes() for name in BYTE_STABLE} == before  # reproducible settings
    with pytest.raises(ConfigError, match="not a stage"):
        run_pipeline(small_seq, out, config(*REPRODUCIBLE), force="everything")


def test_a_second_run_into_a_run_directory_in_use_is_refused(small_seq: Path, tmp_path: Path) -> None:
    with RunDir(tmp_path / "run"), pytest.raises(RunDirError, match="in use"):
        run_pipeline(small_seq, tmp_path / "run", config(*REPRODUCIBLE))
    assert not (tmp_path / "run" / "state.json").exists()


# ------------------------------------------------------------------------------------------- resumption

_RUN_SCRIPT = textwrap.dedent(
    """
    import os, signal, sys
    from recon.config import load_config
    from recon.pipeline import run_pipeline
    from recon.rundir import RunDir

    stage, _, point = sys.argv[3].partition(":")
    mark_done = RunDir.mark_done

    def mark_done_then_die(self, name, *args, **kwargs):
        if name == stage and point == "outputs":  # the stage's outputs are written, its state entry is not
            os.kill(os.getpid(), signal.SIGKILL)
        mark_done(self, name, *args, **kwargs)
        if name == stage:
            os.kill(os.getpid(), signal.SIGKILL)

    if stage:
        RunDir.mark_done = mark_done_then_die
    run_pipeline(sys.argv[1], sys.argv[2], load_config(overrides=sys.argv[4:]))
    """
)
"""The pipeline in a fresh interpreter; ``argv[3]`` = ``STAGE`` kills it right after STAGE's state entry is
written, ``STAGE:outputs`` after its outputs but before its entry, '' not at all."""


def run_killed(sequence: Path, out: Path, overrides: list[str], kill_at: str | None, delay: float | None = None) -> int:
    """Run the pipeline in a subprocess that SIGKILLs itself at ``kill_at`` (or is killed after ``delay`` s)."""
    cmd = [sys.executable, "-c", _RUN_SCRIPT, str(sequence), str(out), kill_at or "", *overrides]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if delay is not None:
        try:
            proc.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
    return proc.wait(timeout=120)


@pytest.mark.parametrize("kill_at", ["register", "optimize:outputs", "fuse:outputs", "export"])
def test_sigkill_then_rerun_gives_the_uninterrupted_result(
    small_run: Path, small_seq: Path, tmp_path: Path, kill_at: str
) -> None:
    out = tmp_path / "run"
    assert run_killed(small_seq, out, REPRODUCIBLE, kill_at) == -signal.SIGKILL
    stage, _, point = kill_at.partition(":")
    done = RunDir(out).read_state()["stages"]
    assert (stage in done) == (point != "outputs")  # killed after / before the stage's entry
    result = run_pipeline(small_seq, out, config(*REPRODUCIBLE))
    status = statuses(result)
    assert status[stage] == ("cached" if point != "outputs" else "ran")
    for name in BYTE_STABLE:
        assert (out / name).read_bytes() == (small_run / name).read_bytes(), name


def test_sigkill_at_a_random_moment_with_refinement(medium_seq: Path, tmp_path: Path) -> None:
    reference = run_pipeline(medium_seq, tmp_path / "reference", config(*FAST))
    out = tmp_path / "run"
    assert run_killed(medium_seq, out, FAST, None, delay=4.0) == -signal.SIGKILL  # in register or fuse
    result = run_pipeline(medium_seq, out, config(*FAST))
    assert result.report["summary"]["keyframes"] == reference.report["summary"]["keyframes"]
    # Open3D's odometry differs by ~1e-7 per pose between identical calls: compare with tolerances.
    a, b = read_tum(tmp_path / "reference" / "trajectory.tum"), read_tum(out / "trajectory.tum")
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-4)
    ta, tb = len(read_mesh(tmp_path / "reference" / "mesh.ply").triangles), len(read_mesh(out / "mesh.ply").triangles)
    assert abs(ta - tb) <= 0.005 * ta


# ------------------------------------------------------------------------------------------- bad input


def test_a_sequence_of_one_frame_fails_with_one_line(tmp_path: Path) -> None:
    seq = write_synthetic(tmp_path / "one", SyntheticConfig(n_frames=1, width=160, height=120))
    with pytest.raises(ReconError) as info:
        run_pipeline(seq, tmp_path / "run", config(*FAST))
    assert "at least 2 frames" in str(info.value) and "\n" not in str(info.value)
    assert not (tmp_path / "run").exists()


def test_no_valid_depth_anywhere_fails_with_one_line(tmp_path: Path) -> None:
    sequence, _, depths = memory_sequence(12)
    depths[:] = 0
    with pytest.raises(ReconError) as info:
        run_pipeline(sequence, tmp_path / "run", config(*FAST))
    assert "no frame has" in str(info.value) and "\n" not in str(info.value)


def test_blank_depth_and_a_textureless_keyframe_are_bridged_and_reported(tmp_path: Path) -> None:
    sequence, colors, depths = memory_sequence(40)
    depths[18:23] = 0  # no depth: keyframe 20 moves to 23
    colors[30] = 128  # a textureless keyframe: SIFT finds nothing, so its pairs fail
    # the schedule this scenario is built on
    every5 = ["register.keyframes.policy=every_n", "register.keyframes.every=5", "register.skip_edges=true"]
    result = run_pipeline(sequence, tmp_path / "run", config(*REPRODUCIBLE, *every5))
    failures = result.report["failures"]
    kinds = {f["kind"] for f in failures}
    assert {"no_depth", "bridged"} <= kinds
    assert [f["frames"] for f in failures if f["kind"] == "no_depth"] == [[20, 22]]
    assert any(f["frames"] == [25, 30] for f in failures if f["kind"] == "bridged")
    assert 23 in read_g2o(tmp_path / "run" / "posegraph.g2o").ids
    assert result.report["summary"]["frames_reconstructed"] == 40 and result.report["summary"]["edges_bridge"] >= 1
    assert result.ate_rmse_m < 0.05


def test_unreadable_frames_between_keyframes_leave_the_run_and_its_depth_check(tmp_path: Path) -> None:
    """Frames 8 and 13 fail to decode (between keyframes): the run reconstructs every frame (their poses
    interpolated, fused blank), reports both, and the depth check skips the pairs that need them."""
    sequence, _, _ = memory_sequence(30)
    load = sequence.load

    def broken(i: int) -> tuple[np.ndarray, np.ndarray]:
        if i in (8, 13):
            raise InputError(f"frame-{i:06d}.png", "corrupt PNG")
        return load(i)

    result = run_pipeline(dataclasses.replace(sequence, load=broken), tmp_path / "run", config(*REPRODUCIBLE))
    assert result.report["summary"]["frames_reconstructed"] == 30
    unreadable = [f for f in result.report["failures"] if f["kind"] == "unreadable"]
    assert [f["frames"] for f in unreadable] == [[8, 8], [13, 13]]
    assert all("corrupt PNG" in f["reason"] for f in unreadable)
    assert result.report["depth_check"]["estimate_scale"] == pytest.approx(1.0, abs=0.05)


def test_duplicate_timestamps_are_dropped_and_reported(tmp_path: Path) -> None:
    sequence, _, _ = memory_sequence(30)
    timestamps = sequence.timestamps.copy()
    timestamps[11] = timestamps[10]
    sequence = dataclasses.replace(sequence, timestamps=timestamps, ground_truth=None, ground_truth_index=None)
    result = run_pipeline(sequence, tmp_path / "run", config(*REPRODUCIBLE))
    duplicates = [f for f in result.report["failures"] if f["kind"] == "duplicate_timestamp"]
    assert duplicates == [{"kind": "duplicate_timestamp", "frames": [11], "reason": duplicates[0]["reason"]}]
    assert result.report["summary"]["frames"] == 29
    assert len(read_tum(tmp_path / "run" / "trajectory.tum")) == 29
    assert result.report["metrics"] == {}  # no ground truth, no ATE
    assert set(result.report["depth_check"]) == {"gap_frames", "estimate_scale"}  # but the depth check


def test_lost_tracking_splits_into_segments_and_reconstructs_the_largest(tmp_path: Path) -> None:
    first, colors_a, depths_a = memory_sequence(30, seed=0)
    _, colors_b, depths_b = memory_sequence(20, seed=3, start_phase_deg=160.0)
    colors, depths = np.concatenate([colors_a, colors_b]), np.concatenate([depths_a, depths_b])
    timestamps = np.arange(50) / 30.0
    sequence = dataclasses.replace(
        first, timestamps=timestamps, load=lambda i: (colors[i], depths[i]), ground_truth=None, ground_truth_index=None
    )
    every5 = ["register.keyframes.policy=every_n", "register.keyframes.every=5"]
    overrides = [*REPRODUCIBLE, "register.lost_after_frames=3", *every5]
    result = run_pipeline(sequence, tmp_path / "run", config(*overrides))
    report = result.report
    assert report["summary"]["segments"] == 2 and report["summary"]["main_segment"] == 0
    # Frames 26-29 lie after segment 0's last keyframe (25): tracking is found lost only at keyframe 30.
    assert [s["frames"] for s in report["segments"]] == [[0, 25], [30, 49]]
    assert any(f["kind"] == "tracking_lost" and f["frames"] == [25, 30] for f in report["failures"])
    assert len(read_tum(tmp_path / "run" / "trajectory.tum")) == 26


# ------------------------------------------------------------------------------------- train and learned


def test_train_stage_adapts_and_reports_before_and_after(small_seq: Path, tmp_path: Path) -> None:
    overrides = [
        "register.checkpoint=random-init",
        "register.keyframes.every=10",
        "loops.enabled=false",
        "train.steps=2",
        "train.batch_size=1",
        "train.frame_gap=5",
        "train.val_pairs=2",
        "train.budget=0",
        "register.refine.enabled=false",
    ]
    result = run_pipeline(small_seq, tmp_path / "run", config(*overrides))
    train = result.report["train"]
    assert train["steps"] == 2 and train["init"] == "random-init" and train["pairs"] == 2
    for key in ("rgb", "depth", "corr", "total", "rot_err_deg_median", "trans_err_m_median"):
        assert np.isfinite(train["before"][key]) and np.isfinite(train["after"][key]), key
    assert (tmp_path / "run" / "stages" / "train" / "model.pt").is_file()
    again = run_pipeline(small_seq, tmp_path / "run", config(*overrides))
    assert statuses(again)["train"] == "cached" and statuses(again)["register"] == "cached"


def test_adapted_weights_are_adopted_only_when_they_lower_the_loss(small_seq: Path, tmp_path: Path) -> None:
    base = [
        "register.checkpoint=random-init",
        "register.keyframes.every=10",
        "loops.enabled=false",
        "register.refine.enabled=false",
    ]
    adapt = ["train.steps=2", "train.batch_size=1", "train.frame_gap=5", "train.val_pairs=2", "train.budget=0"]
    run_pipeline(small_seq, tmp_path / "untrained", config(*base, "train.steps=0"))
    kept = run_pipeline(small_seq, tmp_path / "kept", config(*base, *adapt, "train.adopt_min_gain=1.0"))
    assert kept.stage("train").status == "ran" and kept.report["train"]["adopted"] is False
    # registration used the starting weights: the same trajectory as without the train stage
    assert (tmp_path / "kept" / "trajectory.tum").read_bytes() == (
        tmp_path / "untrained" / "trajectory.tum"
    ).read_bytes()
    adopted = run_pipeline(small_seq, tmp_path / "adopted", config(*base, *adapt, "train.adopt_min_gain=-1.0"))
    assert adopted.report["train"]["adopted"] is True
    assert (tmp_path / "adopted" / "trajectory.tum").read_bytes() != (
        tmp_path / "untrained" / "trajectory.tum"
    ).read_bytes()


def test_a_train_budget_too_small_for_its_steps_trains_nothing(small_seq: Path, tmp_path: Path) -> None:
    base = ["register.checkpoint=random-init", "register.keyframes.every=10", "loops.enabled=false"]
    base.append("register.refine.enabled=false")  # refinement is not bit-reproducible
    run_pipeline(small_seq, tmp_path / "untrained", config(*base, "train.steps=0"))
    # the default budget: a fifth of frames x the measured decode-and-fuse time, far below 20 steps of the model
    result = run_pipeline(small_seq, tmp_path / "run", config(*base, "train.min_steps=20"))
    train = result.report["train"]
    assert result.stage("train").status == "ran" and train["steps"] == 0 and train["adopted"] is False
    assert "not trained" in train["reason"] and 0 < train["budget_seconds"] < 1
    assert result.stage("train").seconds < result.stage("register").seconds + result.stage("fuse").seconds
    assert not (tmp_path / "run" / "stages" / "train" / "model.pt").exists()
    assert (tmp_path / "run" / "trajectory.tum").read_bytes() == (
        tmp_path / "untrained" / "trajectory.tum"
    ).read_bytes()


def test_learned_method_runs_end_to_end(small_seq: Path, tmp_path: Path) -> None:
    overrides = ["train.steps=0", "register.checkpoint=random-init", "register.keyframes.every=10"]
    result = run_pipeline(small_seq, tmp_path / "run", config(*overrides))
    assert result.report["summary"]["method"] == "learned+refine"
    assert result.report["summary"]["edges_bridge"] == 0
    assert result.ate_rmse_m < 0.03


# ------------------------------------------------------------------------------------- register options


@pytest.mark.parametrize(
    "options", [["register.keyframes.policy=motion"], ["register.intermediate=odometry"]], ids=["motion", "odometry"]
)
def test_keyframes_by_motion_and_odometry_for_the_frames_between(
    small_seq: Path, tmp_path: Path, options: list[str]
) -> None:
    result = run_pipeline(small_seq, tmp_path / "run", config(*FAST, *options))
    run = RunDir(tmp_path / "run")
    register = records.from_record(RegisterResult, run.load_arrays("register"), run.load_json("register"))
    assert len(register.tracked_frames) > 0  # non-keyframes measured by odometry, not interpolated
    assert set(register.tracked_frames.tolist()).isdisjoint(register.keyframes.tolist())
    assert result.report["summary"]["frames_reconstructed"] == 40
    assert result.ate_rmse_m < 0.02


def test_neighbouring_loop_candidates_are_suppressed() -> None:
    ranked = [
        LoopCandidate(0, 100, "a"),
        LoopCandidate(5, 100, "a"),
        LoopCandidate(5, 140, "p"),
        LoopCandidate(40, 95, "p"),
    ]
    assert [(c.i, c.j) for c in suppress_neighbours(ranked, 15)] == [(0, 100), (5, 140), (40, 95)]


def test_a_closed_loop_is_found_verified_kept_and_exported(tmp_path: Path) -> None:
    seq = write_synthetic(tmp_path / "loop", SyntheticConfig(n_frames=48, width=160, height=120, deg_per_frame=7.5))
    result = run_pipeline(seq, tmp_path / "run", config(*FAST, "register.keyframes.every=1"))
    kept = [r for r in result.report["loops"] if r["accepted"]]
    assert kept and all(r["stage"] == "optimize" and r["j"] - r["i"] >= 30 for r in kept)
    assert result.report["summary"]["loops_kept"] == len(kept)
    edges = {(e.i, e.j) for e in read_g2o(tmp_path / "run" / "posegraph.g2o").edges}
    assert {(r["i"], r["j"]) for r in kept} <= edges
    html = (tmp_path / "run" / "report.html").read_text()
    assert f"{len(kept)} kept" in html


def test_a_sequence_where_no_pair_registers_fails_with_one_line(tmp_path: Path) -> None:
    sequence, colors, _ = memory_sequence(20)
    colors[:] = 128  # textureless everywhere: SIFT registers nothing, and nothing is bridged from no motion
    with pytest.raises(ReconError) as info:
        run_pipeline(sequence, tmp_path / "run", config(*REPRODUCIBLE))
    assert "tracking never held" in str(info.value) and "\n" not in str(info.value)
    assert RunDir(tmp_path / "run").read_state()["stages"].keys() >= {"register", "loops"}  # finished stages kept


def test_run_on_an_mcap_gives_the_trajectory_of_the_folder(tmp_path: Path, shared_data: Path) -> None:
    """The same frames as a 7-Scenes-style folder and as a ROS 2 MCAP reconstruct identically."""
    from recon.io import open_sequence
    from recon.io.convert import convert_sequence

    folder = open_sequence(shared_data / "sun3d-studyroom" / "fragment-2-rgbd-frames").select(range(20))
    recording = convert_sequence(folder, tmp_path / "fragment-2.mcap", "mcap")  # millimetre depth: lossless
    deterministic = config("train.steps=0", "register.refine.enabled=false", "fuse.voxel_size=0.04")
    from_folder = run_pipeline(folder, tmp_path / "run-folder", deterministic)
    from_mcap = run_pipeline(recording, tmp_path / "run-mcap", deterministic)
    a, b = read_tum(tmp_path / "run-folder" / "trajectory.tum"), read_tum(tmp_path / "run-mcap" / "trajectory.tum")
    np.testing.assert_allclose(b.timestamps, a.timestamps, atol=1e-6)  # MCAP stores whole nanoseconds
    # Same frames, same deterministic config: equal up to the nanosecond rounding of the timestamps, which
    # only enters through the interpolation of the frames between keyframes.
    np.testing.assert_allclose(b.poses, a.poses, rtol=0, atol=1e-8)
    assert from_mcap.report["summary"]["frames"] == from_folder.report["summary"]["frames"] == 20


def test_a_sequence_shorter_than_the_training_gap_is_reconstructed_untrained(tmp_path: Path) -> None:
    folder = write_synthetic(tmp_path / "short", SyntheticConfig(n_frames=12, width=160, height=120))
    result = run_pipeline(folder, tmp_path / "run", config("train.steps=5", "register.method=sift-refit"))
    assert result.stage("train").status == "skipped"
    assert "too short" in result.report["train"]["reason"]
    assert result.ate_rmse_m is not None and result.ate_rmse_m < 0.02
