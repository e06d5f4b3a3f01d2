"""``recon run``: the stage order, the run directory, caching and resumption.

    result = run_pipeline("data/redkitchen", "runs/kitchen", load_config(overrides=["train.steps=0"]))

Stages, in order (``STAGES``), each a plain function of arrays / dataclasses elsewhere in ``recon``:

1. ``train``     ``recon.adapt.adapt_model``: fine-tune the model on this sequence (skipped at ``train.steps=0``)
2. ``register``  ``recon.register.register_sequence``: keyframes, refined pairwise edges, bridges, segments
3. ``loops``     ``recon.graph.detect_loops``: loop candidates verified by registration + depth check
4. ``optimize``  ``recon.graph.optimize_segments``: GTSAM pose graph per segment, every frame's pose
5. ``fuse``      ``recon.fuse.fuse_frames``: TSDF of the main segment's frames at the optimised poses
6. ``export``    ``recon.export.export_run``: mesh, trajectories, pose graph, plot; then the report

Caching (``recon.io.rundir``): each stage's fingerprint hashes the input's fingerprint (sequence metadata,
the ``input`` config section and the decoded content of three frames), the stage's config sections and the
previous stage's fingerprint. A stage whose recorded fingerprint matches (and whose outputs still have their
recorded hashes) is loaded instead of run; so changing ``fuse.voxel_size`` reruns fuse and export only, and
``force="register"`` reruns register and everything after it. report.json, report.html and config.yaml are
rewritten by every invocation (cheap); report.json's ``invocation`` section says which stages ran or were
cached this time, everything else in it is the same for the same results.

Segments: when tracking is lost for good (``register.lost_after_frames``), the register stage starts a new
segment. Each segment is optimised on its own; the one covering most frames is fused and exported, and the
report lists every segment with its frame range. Bad input that leaves nothing to reconstruct (no frames,
one frame, no frame with usable depth, an empty mesh) raises a one-line ``ReconError``; the stages already
finished stay valid in the run directory.

For tests, the environment variable ``RECON_TEST_KILL_AFTER_STAGE=STAGE`` makes the process SIGKILL itself
right after STAGE's state entry is written, and ``STAGE:outputs`` after its outputs but before its entry.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import resource
import shutil
import signal
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from recon.colorreg import ColorRegistration, estimate_color_registration, register_color
from recon.config import Config, InputConfig, ModelConfig, config_dict, to_yaml
from recon.errors import ConfigError, ReconError
from recon.fuse import fuse_frames
from recon.graph import LoopsResult, OptimizeResult, detect_loops, optimize_segments
from recon.io import open_sequence
from recon.io.rundir import RunDir, fingerprint, sha256_file
from recon.io.trajectory import Edge, PoseGraph
from recon.model.precision import precision_report
from recon.register import FrameCache, RefinedRegistration, RegisterResult, register_sequence, valid_depth_pixels
from recon.types import Frame, Mesh, Sequence, Trajectory

__all__ = [
    "STAGES",
    "RunResult",
    "StageRecord",
    "canonical_mesh",
    "PreparedSequence",
    "apply_color_registration",
    "prepare_sequence",
    "run_pipeline",
    "sequence_fingerprint",
]

logger = logging.getLogger(__name__)

STAGES = ("train", "register", "loops", "optimize", "fuse", "export")
STAGE_VERSION = 1
"""Part of every fingerprint: bump when a stage's algorithm changes, so old run directories recompute."""

SHIPPED_WEIGHTS = Path(__file__).resolve().parent / "weights" / "default.pt"
"""The shipped model (``recon.pairwise.learned.DEFAULT_WEIGHTS``; named here so torch loads only when used)."""

KILL_ENV = "RECON_TEST_KILL_AFTER_STAGE"

StageProgress = Callable[[str, int, int], None]
"""``progress(stage, done, total)``, called as a stage advances."""


@dataclass
class StageRecord:
    """What one stage did in this invocation: ``status`` is ``ran``, ``cached`` or ``skipped``.

    seconds: compute time of the stage's result (of the run that produced it, when cached); wall_seconds: this
    invocation's time in the stage (loading included).
    """

    name: str
    status: str
    seconds: float = 0.0
    wall_seconds: float = 0.0


@dataclass
class RunResult:
    """The outcome of ``run_pipeline``: the run directory, per-stage records, the report and the output files."""

    out_dir: Path
    stages: list[StageRecord]
    report: dict[str, Any]
    outputs: dict[str, Path] = field(default_factory=dict)

    def stage(self, name: str) -> StageRecord:
        return next(s for s in self.stages if s.name == name)

    @property
    def ate_rmse_m(self) -> float | None:
        """ATE RMSE in metres, or None without ground truth."""
        return self.report.get("metrics", {}).get("ate", {}).get("rmse_m")


def run_pipeline(
    sequence: str | os.PathLike | Sequence,
    out_dir: str | os.PathLike,
    config: Config | None = None,
    force: str | None = None,
    progress: StageProgress | None = None,
) -> RunResult:
    """Reconstruct ``sequence`` (a path any ``recon.io`` reader understands, or a ``Sequence``) into ``out_dir``.

    config: the resolved configuration (defaults when None). force: a stage name; it and every later stage
    rerun even when cached. Raises RunDirError when another run holds ``out_dir``, ConfigError for an unknown
    stage, InputError / ReconError for input that leaves nothing to reconstruct.
    """
    config = config if config is not None else Config()
    if force is not None and force not in STAGES:
        raise ConfigError(f"--force {force}: not a stage (stages: {', '.join(STAGES)})")
    prepared = prepare_sequence(sequence, config)
    with RunDir(out_dir) as rundir:
        return _Run(rundir, prepared, config, force, progress).run()


# ------------------------------------------------------------------------------------------------ input


@dataclass
class PreparedSequence:
    """The sequence as the stages read it, and what preparing it found.

    failures: report entries (frames dropped for repeated timestamps). color_registration: the fitted
    ``recon.colorreg`` estimate (``as_dict``; given numbers: ``{"given": True, ...}``), or None when off.
    """

    sequence: Sequence
    failures: list[dict[str, Any]]
    color_registration: dict[str, Any] | None


def prepare_sequence(source: str | os.PathLike | Sequence, config: Config) -> PreparedSequence:
    """Open ``source`` with the ``input`` section applied and check that it can be reconstructed.

    Applies ``input.start/stop/step`` (frame selection), ``input.depth_max`` (farther depth becomes invalid)
    and ``input.color_registration`` (colour resampled onto the depth pixels). Frames whose timestamp does
    not increase (duplicates) are dropped and reported. Raises ReconError for a sequence with fewer than two
    frames left, ConfigError for a malformed ``input.color_registration``.
    """
    cfg = config.input
    if isinstance(source, Sequence):
        sequence = source
    else:
        options: dict[str, Any] = {}
        if cfg.intrinsics:
            options["intrinsics"] = cfg.intrinsics
        if cfg.depth_scale > 0:
            options["depth_scale"] = cfg.depth_scale
        for key in ("color_topic", "depth_topic", "camera_info_topic"):
            if getattr(cfg, key):
                options[key] = getattr(cfg, key)
        sequence = open_sequence(Path(source), **options)
    name = sequence.source or sequence.name
    if cfg.step < 1:
        raise ConfigError(f"input.step must be >= 1, got {cfg.step}")
    stop = len(sequence) if cfg.stop < 0 else min(cfg.stop, len(sequence))
    if (cfg.start, stop, cfg.step) != (0, len(sequence), 1):
        sequence = sequence.select(range(cfg.start, stop, cfg.step))
    if cfg.depth_max > 0:
        sequence = _limit_depth(sequence, cfg.depth_max)
    if len(sequence) == 0:
        raise ReconError(f"{name}: the sequence has no frames")
    sequence, failures = _drop_repeated_timestamps(sequence)
    if len(sequence) < 2:
        raise ReconError(f"{name}: {len(sequence)} frame; a reconstruction needs at least 2 frames")
    sequence, record = apply_color_registration(sequence, cfg)
    return PreparedSequence(sequence, failures, record)


def apply_color_registration(sequence: Sequence, cfg: InputConfig) -> tuple[Sequence, dict[str, Any] | None]:
    """``sequence`` with ``cfg.color_registration`` applied (a view whose frames decode registered colour) and
    the report record (``PreparedSequence.color_registration``). Raises ConfigError for a malformed value."""
    registration, record = _color_registration(sequence, cfg)
    if not registration.is_identity:
        sequence = _register_colors(sequence, registration)
    return sequence, record


def _color_registration(sequence: Sequence, cfg: InputConfig) -> tuple[ColorRegistration, dict[str, Any] | None]:
    """(registration to apply, report record) for ``input.color_registration``."""
    mode = str(cfg.color_registration).strip()
    if mode in ("off", ""):
        return ColorRegistration(), None
    if mode != "auto":
        try:
            registration = ColorRegistration(*(float(v) for v in mode.split(",")))
        except (TypeError, ValueError):
            raise ConfigError(
                f"input.color_registration: {mode!r} is not 'auto', 'off' or 'scale,shift_x,shift_y,baseline_x'"
            ) from None
        return registration, {"given": True, **dataclasses.asdict(registration)}
    count = max(1, min(cfg.color_registration_frames, len(sequence)))
    ids = np.unique(np.linspace(0, len(sequence) - 1, count).round().astype(int))
    samples, used = [], []
    for i in ids:
        try:
            samples.append(sequence.load(int(i)))
            used.append(int(i))
        except ReconError as exc:  # a corrupt frame is the register stage's to report
            logger.warning("colour-to-depth registration: frame %d skipped: %s", i, exc)
    estimate = estimate_color_registration(samples, sequence.intrinsics, frame_ids=used)
    return (estimate.registration if estimate.applied else ColorRegistration()), estimate.as_dict()


def _register_colors(sequence: Sequence, registration: ColorRegistration) -> Sequence:
    load = sequence.load

    def registered(i: int) -> tuple[np.ndarray, np.ndarray]:
        color, depth = load(i)
        return register_color(color, depth, sequence.intrinsics, registration), depth

    return dataclasses.replace(sequence, load=registered)


def _limit_depth(sequence: Sequence, depth_max: float) -> Sequence:
    load = sequence.load

    def limited(i: int) -> tuple[np.ndarray, np.ndarray]:
        color, depth = load(i)
        return color, np.where(depth <= depth_max, depth, np.float32(0.0)).astype(np.float32)

    return dataclasses.replace(sequence, load=limited)


def _drop_repeated_timestamps(sequence: Sequence) -> tuple[Sequence, list[dict[str, Any]]]:
    """Keep each frame whose timestamp is after the last kept one's; report the others."""
    ts = sequence.timestamps
    keep, dropped = [0], []
    for k in range(1, len(ts)):
        (keep if ts[k] > ts[keep[-1]] else dropped).append(k)
    if not dropped:
        return sequence, []
    ids = np.asarray(sequence.frame_ids)
    logger.warning("%d frame(s) with repeated or decreasing timestamps dropped", len(dropped))
    failure = {
        "kind": "duplicate_timestamp",
        "frames": [int(ids[k]) for k in dropped],
        "reason": f"{len(dropped)} frame(s) whose timestamp is not after the previous frame's were dropped",
    }
    return sequence.select(keep), [failure]


def sequence_fingerprint(sequence: Sequence, input_section: dict[str, Any]) -> str:
    """Hash of what identifies the input: metadata, timestamps, intrinsics, ground truth, the ``input``
    config section and the decoded images of the first, middle and last frames (not every frame: cheap)."""
    n = len(sequence)
    samples: list[Any] = []
    for i in sorted({0, n // 2, n - 1}):
        try:
            samples.append(sequence.load(i))
        except ReconError as exc:
            samples.append(str(exc))
    gt = None
    if sequence.ground_truth is not None:
        gt = (sequence.ground_truth.timestamps, sequence.ground_truth.poses, sequence.ground_truth_index)
    return fingerprint(
        sequence.name,
        sequence.format,
        sequence.source,
        sequence.timestamps,
        np.asarray(sequence.frame_ids),
        sequence.intrinsics.as_dict(),
        gt,
        input_section,
        samples,
    )


# ------------------------------------------------------------------------------------------------- run


@dataclass
class _Stage:
    """How the pipeline runs and persists one stage."""

    sections: tuple[str, ...]
    compute: Callable[[], Any]
    save: Callable[[Any], list[Path]]
    load: Callable[[], Any]
    extra: Callable[[], Any] = lambda: None
    skip: Callable[[], bool] = lambda: False


class _Run:
    """One invocation of the pipeline over a locked run directory."""

    def __init__(
        self,
        rundir: RunDir,
        prepared: PreparedSequence,
        config: Config,
        force: str | None,
        progress: StageProgress | None,
    ) -> None:
        self.rundir, self.sequence, self.config = rundir, prepared.sequence, config
        self.prepared = prepared
        self.force, self.progress = force, progress
        self.sections = config_dict(config)
        self.input_fingerprint = sequence_fingerprint(self.sequence, self.sections["input"])
        self.fingerprints: dict[str, str] = {}
        self.records: list[StageRecord] = []
        self.results: dict[str, Any] = {}
        self.outputs: dict[str, Path] = {}
        self.forcing = False
        self._method: RefinedRegistration | None = None
        self.stages = {
            "train": _Stage(
                ("model", "train"),
                self._compute_train,
                self._save_train,
                lambda: self._load_meta_result("train"),
                extra=self._train_extra,
                skip=lambda: self._train_skip_reason() is not None,
            ),
            "register": _Stage(
                ("register", "model", "loops"),
                self._compute_register,
                lambda r: self._save_record("register", r),
                lambda: RegisterResult.from_record(rundir.load_arrays("register"), rundir.load_json("register")),
                extra=self._register_extra,
            ),
            "loops": _Stage(
                ("loops",),
                self._compute_loops,
                lambda r: self._save_record("loops", r),
                lambda: LoopsResult.from_record(rundir.load_arrays("loops"), rundir.load_json("loops")),
            ),
            "optimize": _Stage(
                ("optimize",),
                self._compute_optimize,
                lambda r: self._save_record("optimize", r),
                lambda: OptimizeResult.from_record(rundir.load_arrays("optimize"), rundir.load_json("optimize")),
            ),
            "fuse": _Stage(("fuse",), self._compute_fuse, self._save_fuse, self._load_fuse),
            "export": _Stage(("export",), self._compute_export, self._save_export, lambda: rundir.load_json("export")),
        }

    def run(self) -> RunResult:
        """The stages in order, then the report."""
        self._stage("train")
        self._stage("register")
        self._stage("loops")
        self._stage("optimize")
        self._stage("fuse")
        self._stage("export")
        return self._report()

    # ------------------------------------------------------------------------------------ machinery

    def _stage(self, name: str) -> None:
        """Run stage ``name`` unless its recorded result is current; record what happened."""
        spec = self.stages[name]
        previous = STAGES[STAGES.index(name) - 1] if name != STAGES[0] else None
        sections = {s: self.sections[s] for s in spec.sections}
        upstream = self.fingerprints.get(previous) if previous else None
        fp = fingerprint(name, STAGE_VERSION, self.input_fingerprint, sections, upstream, spec.extra())
        self.fingerprints[name] = fp
        self.forcing = self.forcing or self.force == name
        start = time.perf_counter()
        if spec.skip():
            self.records.append(StageRecord(name, "skipped"))
            return
        if not self.forcing and self.rundir.is_done(name, fp):
            entry = self.rundir.stage_entry(name) or {}
            self.records.append(
                StageRecord(name, "cached", float(entry.get("seconds", 0.0)), time.perf_counter() - start)
            )
            logger.info("%s: cached", name)
            return
        logger.info("%s: running", name)
        result = spec.compute()
        seconds = time.perf_counter() - start
        outputs = spec.save(result)
        _test_kill(name, "outputs")
        self.rundir.mark_done(name, fp, outputs, seconds)
        _test_kill(name, "state")
        self.results[name] = result
        self.records.append(StageRecord(name, "ran", seconds, time.perf_counter() - start))

    def get(self, name: str) -> Any:
        """A stage's result: this invocation's, or loaded from the run directory."""
        if name not in self.results:
            self.results[name] = self.stages[name].load()
        return self.results[name]

    def _stage_progress(self, name: str) -> Callable[[int, int], None] | None:
        if self.progress is None:
            return None
        report = self.progress
        return lambda done, total: report(name, done, total)

    def _save_record(self, name: str, result: Any) -> list[Path]:
        """``stages/<name>.npz`` (arrays) and ``stages/<name>.json`` (the rest) of a result with to_arrays/to_meta."""
        return [self.rundir.save_arrays(name, result.to_arrays()), self.rundir.save_json(name, result.to_meta())]

    def _load_meta_result(self, name: str) -> Any:
        from recon.adapt import AdaptResult

        return AdaptResult.from_meta(self.rundir.load_json(name))

    def _frames(self, capacity: int | None = None) -> FrameCache:
        return FrameCache(self.sequence, capacity if capacity is not None else self.config.run.frame_cache)

    # ---------------------------------------------------------------------------------------- train

    def _train_extra(self) -> Any:
        init = self._init_checkpoint()
        return {"init": _file_fingerprint(init) if init is not None else "random-init"}

    def _init_checkpoint(self) -> Path | None:
        """The weights the train stage starts from: ``register.checkpoint``, else the shipped ones, else random."""
        ref = self.config.register.checkpoint
        if ref == "random-init":
            return None
        if ref:
            return Path(ref)
        return SHIPPED_WEIGHTS if SHIPPED_WEIGHTS.is_file() else None

    def _compute_train(self) -> Any:
        import torch

        from recon.adapt import adapt_model

        folder = self.rundir.stage_folder("train")
        marker = folder / "FINGERPRINT"
        # train() resumes from its own checkpoint: right after a kill, wrong after a config change.
        if self.forcing or not marker.is_file() or marker.read_text().strip() != self.fingerprints["train"]:
            shutil.rmtree(folder)
            folder.mkdir(parents=True)
            self.rundir.write_text(f"stages/train/{marker.name}", self.fingerprints["train"] + "\n")
        init = self._init_checkpoint()
        if init is None and self.config.register.checkpoint != "random-init":
            logger.warning("no shipped weights at %s: the train stage starts from a random init", SHIPPED_WEIGHTS)
        threads = torch.get_num_threads()  # train() sets its own thread count; later stages keep the caller's
        try:
            return adapt_model(self.sequence, self.config, folder, init, progress=self._stage_progress("train"))
        finally:
            torch.set_num_threads(threads)

    def _save_train(self, result: Any) -> list[Path]:
        return [self.rundir.save_json("train", result.to_meta()), Path(result.model_path)]

    # ------------------------------------------------------------------------------------- register

    def _register_extra(self) -> Any:
        kind, path = self._register_checkpoint()
        return {"checkpoint": kind if path is None or kind == "adapted" else _file_fingerprint(path)}

    def _register_checkpoint(self) -> tuple[str, Path | None]:
        """(kind, path) of the learned model's weights: adapted / random-init / file / none (other methods)."""
        reg = self.config.register
        if reg.method != "learned":
            return "none", None
        if self._train_skip_reason() is None and self.get("train").adopted:
            return "adapted", Path(self.get("train").model_path)
        if reg.checkpoint == "random-init":
            return "random-init", None
        return "file", Path(reg.checkpoint) if reg.checkpoint else SHIPPED_WEIGHTS

    def method(self) -> RefinedRegistration:
        """The pairwise method of the register and loops stages (built once; loading a model takes a while)."""
        if self._method is None:
            from recon.pairwise import make_method

            reg, model = self.config.register, self.config.model
            kind, path = self._register_checkpoint()
            if kind == "none":
                base = make_method(reg.method)
            elif kind == "random-init":
                threads = self.config.run.num_threads
                base = make_method("learned", random_init=True, seed=model.seed, config=model, num_threads=threads)
            else:
                threads = self.config.run.num_threads
                base = make_method("learned", checkpoint=path, num_threads=threads, **_model_options(model))
            self._method = RefinedRegistration(base, reg, self.config.loops)
        return self._method

    def _compute_register(self) -> RegisterResult:
        frames = self._frames()
        result = register_sequence(
            frames,
            self.sequence.timestamps,
            self.method(),
            self.config.register,
            self.config.loops,
            progress=self._stage_progress("register"),
        )
        name = self.sequence.source or self.sequence.name
        if len(result.keyframes) == 0:
            raise ReconError(
                f"{name}: no frame has {self.config.register.min_depth_pixels} valid depth pixels "
                "(register.min_depth_pixels): nothing to reconstruct"
            )
        if len(result.keyframes) == 1:
            raise ReconError(f"{name}: only frame {int(result.keyframes[0])} has usable depth: nothing to register")
        result.seconds["decodes"] = frames.decodes
        return result

    # ---------------------------------------------------------------------------------- loops, graph

    def _compute_loops(self) -> LoopsResult:
        return detect_loops(
            self._frames(), self.get("register"), self.method(), self.config.loops, self._stage_progress("loops")
        )

    def _compute_optimize(self) -> OptimizeResult:
        register: RegisterResult = self.get("register")
        try:
            result = optimize_segments(register, self.get("loops"), self.sequence.timestamps, self.config.optimize)
        except ValueError as exc:  # a graph the solver cannot take; the message names the edge or nodes
            raise ReconError(f"optimize: {exc}") from None
        main = [s for s in result.segments if s["segment"] == result.main_segment][0]
        if main["keyframes"] < 2:
            raise ReconError("tracking never held for two keyframes in a row: no segment to reconstruct")
        return result

    # ------------------------------------------------------------------------------------------ fuse

    def _compute_fuse(self) -> tuple[Mesh, dict[str, Any]]:
        optimized: OptimizeResult = self.get("optimize")
        cfg = self.config.fuse
        chosen = optimized.main_frames[:: max(cfg.every_kth, 1)]
        stats = {"frames": len(chosen), "no_depth": 0}
        empty = np.zeros((self.sequence.intrinsics.height, self.sequence.intrinsics.width, 3), dtype=np.uint8)

        cache = self._frames(capacity=1)

        def frames() -> Iterator[Frame | tuple[np.ndarray, np.ndarray]]:
            for f in chosen:
                frame = cache.get(int(f))
                if valid_depth_pixels(frame) == 0:
                    stats["no_depth"] += 1
                yield frame if frame is not None else (empty, np.zeros(empty.shape[:2], dtype=np.float32))

        # every_kth is applied above, so that skipped frames are never decoded.
        mesh = fuse_frames(
            frames(),
            optimized.frame_poses[chosen],
            self.sequence.intrinsics,
            dataclasses.replace(cfg, every_kth=1),
            progress=self._stage_progress("fuse"),
        )
        if mesh.is_empty:
            raise ReconError(
                "fusion produced an empty mesh: check the depth units and fuse.depth_min / fuse.depth_max "
                f"({cfg.depth_min}-{cfg.depth_max} m), and that at least fuse.weight_threshold frames see the scene"
            )
        mesh = canonical_mesh(mesh)
        stats.update(vertices=len(mesh.vertices), triangles=len(mesh.triangles))
        stats["unreadable"] = {str(f): reason for f, reason in sorted(cache.unreadable.items())}  # fused blank
        return mesh, stats

    def _save_fuse(self, result: tuple[Mesh, dict[str, Any]]) -> list[Path]:
        mesh, stats = result
        arrays = {"vertices": mesh.vertices, "triangles": mesh.triangles, "colors": mesh.colors}
        return [self.rundir.save_arrays("fuse", arrays), self.rundir.save_json("fuse", stats)]

    def _load_fuse(self) -> tuple[Mesh, dict[str, Any]]:
        a = self.rundir.load_arrays("fuse")
        return Mesh(a["vertices"], a["triangles"], a["colors"]), self.rundir.load_json("fuse")

    # ---------------------------------------------------------------------------------------- export

    def _main_trajectory(self) -> tuple[Trajectory, np.ndarray]:
        optimized: OptimizeResult = self.get("optimize")
        frames = optimized.main_frames
        return Trajectory(self.sequence.timestamps[frames], optimized.frame_poses[frames]), frames

    def _compute_export(self) -> dict[str, Any]:
        from recon.export import depth_check, evaluate_trajectory, export_run

        mesh, _ = self.get("fuse")
        trajectory, frames = self._main_trajectory()
        evaluation = evaluate_trajectory(self.sequence.ground_truth, trajectory, self.config.export.rpe_delta)
        graph, loop_pairs = self._pose_graph(frames)
        paths = export_run(
            self.rundir.path,
            mesh,
            trajectory,
            np.asarray(self.sequence.frame_ids)[frames],
            graph,
            self.config.export,
            self.sequence.ground_truth,
            evaluation,
            loops=loop_pairs,
            title=self.sequence.name,
        )
        if self.config.export.mcap:
            from recon.export_mcap import MCAP_NAME, export_sequence_mcap

            ids = np.asarray(self.sequence.frame_ids)[frames]
            mesh_arrays = (mesh.vertices, mesh.triangles, mesh.colors)
            every = self.config.export.mcap_image_every
            path = self.rundir.path / MCAP_NAME
            paths.append(export_sequence_mcap(path, self.sequence, trajectory, frames, mesh_arrays, ids, every))
        return {
            "files": [p.name for p in paths],
            "metrics": evaluation.metrics if evaluation else {},
            "depth_check": depth_check(self.sequence, trajectory),
        }

    def _save_export(self, result: dict[str, Any]) -> list[Path]:
        return [self.rundir.path / name for name in result["files"]] + [self.rundir.save_json("export", result)]

    def _pose_graph(self, frames: np.ndarray) -> tuple[PoseGraph, list[tuple[int, int]]]:
        """The main segment's keyframes and used edges (vertex ids = frame indices), and the kept loops as
        index pairs into the exported trajectory."""
        register: RegisterResult = self.get("register")
        optimized: OptimizeResult = self.get("optimize")
        loops: LoopsResult = self.get("loops")
        pos = register.segment_keyframes(optimized.main_segment)
        ids = register.keyframes[pos]
        members = set(int(f) for f in ids)
        verdict = {
            (r["i"], r["j"]): r["accepted"] for r in optimized.loops + optimized.skip if r.get("stage") == "optimize"
        }
        edges = [
            Edge(e.i, e.j, e.T_i_j, e.information)
            for e in register.edges
            if e.i in members and e.j in members and (e.origin != "skip" or verdict.get((e.i, e.j), False))
        ]
        kept = [e for e in loops.accepted if e.i in members and e.j in members and verdict.get((e.i, e.j), False)]
        edges += [Edge(e.i, e.j, e.T_i_j, e.information) for e in kept]
        index = {int(f): k for k, f in enumerate(frames)}
        graph = PoseGraph(ids, optimized.keyframe_poses[pos], edges, fixed=[int(ids[0])])
        return graph, [(index[e.i], index[e.j]) for e in kept]

    # ---------------------------------------------------------------------------------------- report

    def _report(self) -> RunResult:
        from recon.export import write_report

        report = self._build_report()
        files = self.get("export")["files"]
        images = {"Trajectory (top view)": self.rundir.path / "trajectory.png"}
        written = write_report(self.rundir.path, report, to_yaml(self.config), images)
        outputs = {name: self.rundir.path / name for name in files} | {p.name: p for p in written}
        return RunResult(self.rundir.path, self.records, report, outputs)

    def _build_report(self) -> dict[str, Any]:
        """report.json: the same for the same results, except the ``invocation`` section."""
        seq = self.sequence
        register: RegisterResult = self.get("register")
        loops: LoopsResult = self.get("loops")
        optimized: OptimizeResult = self.get("optimize")
        _, fuse_stats = self.get("fuse")
        export = self.get("export")
        timings = {s.name: s.seconds for s in self.records if s.status != "skipped"}
        pipeline_seconds = sum(v for k, v in timings.items() if k != "train")
        loop_rows = optimized.loops
        kept = sum(bool(r["accepted"]) for r in loop_rows)
        counts = register.counts
        summary = {
            "sequence": seq.name,
            "format": seq.format,
            "source": seq.source,
            "frames": len(seq),
            "frames_reconstructed": len(optimized.main_frames),
            "keyframes": len(register.keyframes),
            "segments": len(optimized.segments),
            "main_segment": optimized.main_segment,
            "edges_odometry": counts.get("odometry", 0),
            "edges_skip": counts.get("skip", 0),
            "edges_bridge": counts.get("bridge", 0),
            "edges_refined": int(sum(e.refined for e in register.edges)),
            "loop_candidates": loops.candidates,
            "loops_kept": kept,
            "loops_rejected": len(loop_rows) - kept,
            "skip_edges_rejected": sum(not r["accepted"] for r in optimized.skip),
            "mesh_vertices": fuse_stats.get("vertices", 0),
            "mesh_triangles": fuse_stats.get("triangles", 0),
            "frames_per_second": len(seq) / pipeline_seconds if pipeline_seconds > 0 else None,
            "method": self.method_name(),
        }
        report: dict[str, Any] = {
            "title": f"recon run: {seq.name}",
            "summary": summary,
            "timings": timings,
            "metrics": export.get("metrics", {}),
            "depth_check": export.get("depth_check", {}),
            "loops": loop_rows,
            "failures": self.prepared.failures + register.failures + _fuse_failures(fuse_stats, register.failures),
            "color_registration": self.prepared.color_registration,
            "segments": optimized.segments,
            "edges": _edge_summary(register),
            "train": self._train_report(),
            "invocation": {
                "stages": {s.name: {"status": s.status, "wall_s": s.wall_seconds} for s in self.records},
                "peak_memory_mb": _peak_memory_mb(),
                "machine": precision_report(self.config.model.precision),
            },
        }
        return report

    def method_name(self) -> str:
        reg = self.config.register
        return f"{reg.method}+refine" if reg.refine else reg.method

    def _train_skip_reason(self) -> str | None:
        """Why the train stage does not run, or None. A sequence too short for one training pair is still
        reconstructed, with the model as shipped."""
        if self.config.train.steps <= 0:
            return "train.steps=0"
        if len(self.sequence) <= self.config.train.frame_gap:
            gap = self.config.train.frame_gap
            return f"{len(self.sequence)} frames: too short for training pairs {gap} frames apart"
        return None

    def _train_report(self) -> dict[str, Any]:
        reason = self._train_skip_reason()
        if reason is not None:
            return {"skipped": True, "reason": reason}
        result = self.get("train")
        return {
            "steps": result.steps,
            "init": result.init,
            "pairs": len(result.pairs),
            "before": result.before,
            "after": result.after,
            "adopted": result.adopted,
        }


# ---------------------------------------------------------------------------------------------- helpers


def canonical_mesh(mesh: Mesh) -> Mesh:
    """The same mesh with vertices sorted by (x, y, z) and triangles by their vertex indices.

    Open3D's parallel marching cubes emits vertices in a different order on every run; sorting makes equal
    geometry give byte-equal files (so reruns can be compared, and cached results diffed).
    """
    order = np.lexsort(mesh.vertices.T[::-1])
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    triangles = rank[mesh.triangles]
    # Rotate each triangle so its smallest index comes first (orientation kept), then sort the rows.
    first = np.argmin(triangles, axis=1)
    triangles = np.take_along_axis(triangles, (first[:, None] + np.arange(3)[None]) % 3, axis=1)
    triangles = triangles[np.lexsort(triangles.T[::-1])]
    return Mesh(mesh.vertices[order], triangles, mesh.colors[order])


def _fuse_failures(fuse_stats: dict[str, Any], reported: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Report entries for the frames the fuse stage could not decode (fused as blank) that the register stage
    did not already report."""
    known = {f["frames"][0] for f in reported if f["kind"] == "unreadable"}
    return [
        {"kind": "unreadable", "frames": [int(f), int(f)], "reason": reason, "stage": "fuse"}
        for f, reason in fuse_stats.get("unreadable", {}).items()
        if int(f) not in known
    ]


def _edge_summary(register: RegisterResult) -> dict[str, Any]:
    """Per origin: count, refined count, and the depth-overlap quality (min / median) of the keyframe edges."""
    out: dict[str, Any] = {}
    for origin in ("odometry", "skip", "bridge"):
        edges = [e for e in register.edges if e.origin == origin]
        row: dict[str, Any] = {"count": len(edges), "refined": int(sum(e.refined for e in edges))}
        if edges and origin != "bridge":
            quality = np.array([e.quality for e in edges])
            row.update(quality_min=float(quality.min()), quality_median=float(np.median(quality)))
        row["failed"] = int(register.counts.get(f"{origin}_failed", 0))
        out[origin] = row
    return out


def _model_options(model: ModelConfig) -> dict[str, Any]:
    """The ``model`` fields set away from their defaults, minus the architecture (it comes from the checkpoint)."""
    from recon.model.network import ARCHITECTURE_FIELDS

    defaults = dataclasses.asdict(ModelConfig())
    return {k: v for k, v in dataclasses.asdict(model).items() if v != defaults[k] and k not in ARCHITECTURE_FIELDS}


def _file_fingerprint(path: Path) -> str:
    """SHA-256 of a checkpoint file, or a marker naming it when it is missing (loading it then fails clearly)."""
    return sha256_file(path) if path.is_file() else f"missing:{path}"


def _peak_memory_mb() -> float:
    """Peak resident memory of this process, MB (Linux reports KB, macOS bytes)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024.0 * 1024.0) if sys.platform == "darwin" else peak / 1024.0


def _test_kill(stage: str, point: str) -> None:
    """SIGKILL this process when ``RECON_TEST_KILL_AFTER_STAGE`` names this stage (and point): tests only."""
    wanted = os.environ.get(KILL_ENV, "")
    if not wanted:
        return
    name, _, at = wanted.partition(":")
    if name == stage and (at or "state") == point:
        logger.warning("%s=%s: killing this process", KILL_ENV, wanted)
        os.kill(os.getpid(), signal.SIGKILL)
