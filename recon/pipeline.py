"""``recon run``: the stage table, the run directory's caching and resumption.

    result = run_pipeline("data/redkitchen", "runs/kitchen", load_config(overrides=["train.steps=0"]))

The input is prepared first (``recon.stages.prepare``); then the stages, in order (``STAGES``):

1. ``train``     ``recon.train.adapt.adapt_model``: fine-tune the model on the sequence (unless ``train_skip_reason``)
2. ``register``  ``recon.stages.register.register_sequence``: keyframes, refined pairwise edges, bridges, segments
3. ``loops``     ``recon.stages.loops.detect_loops``: loop candidates verified by registration + depth check
4. ``optimize``  ``recon.stages.optimize.optimize_segments``: GTSAM pose graph per segment, every frame's pose
5. ``fuse``      ``recon.stages.fuse.fuse_frames``: TSDF of the main segment's frames at the optimised poses
6. ``export``    ``recon.stages.export.files.export_results``: mesh, trajectories, pose graph, plot; then the
                 report (``recon.stages.export.report``)

Caching (``recon.rundir``): each stage's result is stored through ``recon.stages.records`` (arrays + JSON meta),
under a fingerprint of the input (``sequence_fingerprint``), the stage's config sections and the previous stage's
fingerprint; a stage whose fingerprint (and outputs' hashes) match is loaded instead of run. So changing
``fuse.voxel_size`` reruns fuse and export only, and ``force="register"`` reruns register and all after it.
report.json, report.html and config.yaml are rewritten by every invocation. Input that leaves nothing to
reconstruct raises a one-line ``ReconError``; the stages already finished stay valid in the run directory.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from recon.config import Config, config_dict, to_yaml
from recon.errors import ConfigError, ReconError
from recon.framecache import FrameCache
from recon.logs import LOG_NAME, run_log
from recon.pairwise.base import PairwiseMethod
from recon.pairwise.refined import RefinedRegistration
from recon.rundir import RunDir, fingerprint
from recon.stages import checkpoints, records
from recon.stages.export.figures import report_pictures
from recon.stages.export.files import export_results
from recon.stages.export.report import build_report, write_report
from recon.stages.fuse import HeldFrames, fuse_main_segment
from recon.stages.loops import LoopsResult, detect_loops, loops_need_fallback
from recon.stages.optimize import OptimizeResult, optimize_segments
from recon.stages.prepare import PreparedSequence, prepare_sequence, sequence_fingerprint
from recon.stages.register import RegisterResult, register_sequence
from recon.types import Mesh, Sequence

__all__ = ["STAGES", "RunResult", "StageProgress", "StageRecord", "run_pipeline"]

logger = logging.getLogger(__name__)

STAGES = ("train", "register", "loops", "optimize", "fuse", "export")
STAGE_VERSION = 6
"""Part of every fingerprint: bump when a stage's algorithm or stored layout changes, so old runs recompute."""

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
    with RunDir(out_dir) as rundir, run_log(rundir.path / LOG_NAME):  # RUN_DIR/recon.log: every log record
        return _Run(rundir, prepared, config, force, progress).run()


@dataclass
class _Stage:
    """How the pipeline runs and persists one stage: ``record`` results go through ``recon.stages.records``."""

    sections: tuple[str, ...]
    compute: Callable[[], Any]
    record: type | None = None
    save: Callable[[Any], list[Path]] | None = None
    load: Callable[[], Any] | None = None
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
        self.rundir, self.prepared, self.sequence, self.config = rundir, prepared, prepared.sequence, config
        self.force, self.progress = force, progress
        self.sections = config_dict(config)
        self.input_fingerprint = sequence_fingerprint(self.sequence, self.sections["input"])
        self.fingerprints: dict[str, str] = {}
        self.records: list[StageRecord] = []
        self.results: dict[str, Any] = {}
        self.forcing = False
        self._held: HeldFrames | None = HeldFrames(config.fuse, config.run.held_frames_mb << 20)
        self._base: PairwiseMethod | None = None
        self._method: RefinedRegistration | None = None
        self.stages = {
            "train": _Stage(
                ("model", "train"),
                self._compute_train,
                save=lambda r: self._save_record("train", r) + ([Path(r.model_path)] if r.model_path else []),
                load=self._load_train,
                extra=self._train_extra,
                skip=lambda: self._train_skip_reason() is not None,
            ),
            "register": _Stage(
                ("register", "model"), self._compute_register, RegisterResult, extra=self._register_extra
            ),
            "loops": _Stage(("loops",), self._compute_loops, LoopsResult),
            "optimize": _Stage(("optimize",), self._compute_optimize, OptimizeResult),
            "fuse": _Stage(("fuse",), self._compute_fuse, save=self._save_fuse, load=self._load_fuse),
            "export": _Stage(("export",), self._compute_export, save=self._save_export, load=self._load_export),
        }

    def run(self) -> RunResult:
        """The stages in order, then the report."""
        try:
            for name in STAGES:
                self._stage(name)
        finally:
            # This object is in a reference cycle (``self.stages`` holds its bound methods), so what it holds lives
            # until a garbage collection, maybe past the interpreter's exit; the methods' ICP clouds are Open3D
            # tensors, and Open3D ends a process whose tensors are still allocated with exit status 1.
            self._base = self._method = None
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
        outputs = spec.save(result) if spec.save is not None else self._save_record(name, result)
        self.rundir.mark_done(name, fp, outputs, seconds)
        self.results[name] = result
        self.records.append(StageRecord(name, "ran", seconds, time.perf_counter() - start))

    def get(self, name: str) -> Any:
        """A stage's result: this invocation's, or loaded from the run directory."""
        if name not in self.results:
            spec = self.stages[name]
            self.results[name] = spec.load() if spec.load is not None else self._load_record(name, spec.record)
        return self.results[name]

    def _save_record(self, name: str, result: Any) -> list[Path]:
        """``stages/<name>.npz`` (when the result has arrays) and ``stages/<name>.json`` of a stage result."""
        arrays, meta = records.to_record(result)
        npz = [self.rundir.save_arrays(name, arrays)] if records.stores_arrays(type(result)) else []
        return npz + [self.rundir.save_json(name, meta)]

    def _load_record(self, name: str, cls: type) -> Any:
        arrays = self.rundir.load_arrays(name) if records.stores_arrays(cls) else {}
        return records.from_record(cls, arrays, self.rundir.load_json(name))

    def _stage_progress(self, name: str) -> Callable[[int, int], None] | None:
        if self.progress is None:
            return None
        report = self.progress
        return lambda done, total: report(name, done, total)

    def _frames(self, capacity: int | None = None) -> FrameCache:
        """The stage's frame cache; each frame it decodes is also held for the fuse stage until that has run."""
        keep = self._held.keep if self._held is not None else None
        return FrameCache(self.sequence, capacity if capacity is not None else self.config.run.frame_cache, keep)

    # ---------------------------------------------------------------------------------------- train

    def _train_skip_reason(self) -> str | None:
        return checkpoints.train_skip_reason(self.config, len(self.sequence))

    def _load_train(self) -> Any:
        from recon.train.adapt import AdaptResult  # torch: imported only where the train stage is used

        return self._load_record("train", AdaptResult)

    def _train_extra(self) -> Any:
        init = checkpoints.init_checkpoint(self.config)
        return {"init": checkpoints.file_fingerprint(init) if init is not None else "random-init"}

    def _compute_train(self) -> Any:
        from recon.train.adapt import adapt_model, reset_work_dir

        folder = self.rundir.stage_folder("train")
        reset_work_dir(folder, self.fingerprints["train"], force=self.forcing)
        init = checkpoints.init_checkpoint(self.config)
        if init is None and self.config.register.checkpoint != "random-init":
            logger.warning("no shipped weights at %s: training starts from a random init", checkpoints.SHIPPED_WEIGHTS)
        return adapt_model(self.sequence, self.config, folder, init, progress=self._stage_progress("train"))

    # ------------------------------------------------------------------------------------- register

    def _register_checkpoint(self) -> tuple[str, Path | None]:
        adopted = self._train_skip_reason() is None and self.get("train").adopted
        return checkpoints.register_checkpoint(self.config, Path(self.get("train").model_path) if adopted else None)

    def _register_extra(self) -> Any:
        kind, path = self._register_checkpoint()
        return {"checkpoint": kind if path is None or kind == "adapted" else checkpoints.file_fingerprint(path)}

    def base_method(self) -> PairwiseMethod:
        """The configured pairwise method (built once; loading a model takes a while)."""
        if self._base is None:
            self._base = checkpoints.make_base_method(self.config, *self._register_checkpoint())
        return self._base

    def method(self) -> RefinedRegistration:
        """The base method with refinement and the geometric check, as the loops stage verifies candidates (with the
        register stage's fallback method where ``loops.fallback`` asks for it, and ``loops.min_confidence`` ranking
        an unrefined pose under the fallback's where only that one reaches it)."""
        if self._method is None:
            wanted = loops_need_fallback(self.sequence.timestamps, self.config.loops.fallback)
            fallback = checkpoints.make_fallback_method(self.config) if wanted else None
            self._method = RefinedRegistration(
                self.base_method(), self.config.register, fallback, self.config.loops.min_confidence
            )
        return self._method

    def _compute_register(self) -> RegisterResult:
        frames = self._frames()
        result = register_sequence(
            frames,
            self.sequence.timestamps,
            self.base_method(),
            self.config.register,
            self._stage_progress("register"),
            fallback=checkpoints.make_fallback_method(self.config),
        )
        name = self.sequence.source or self.sequence.name
        if len(result.keyframes) == 0:
            raise ReconError(
                f"{name}: no frame has {self.config.register.keyframes.min_depth_pixels} valid depth pixels "
                "(register.keyframes.min_depth_pixels): nothing to reconstruct"
            )
        if len(result.keyframes) == 1:
            raise ReconError(f"{name}: only frame {int(result.keyframes[0])} has usable depth: nothing to register")
        result.seconds["decodes"] = frames.decodes
        return result

    # ------------------------------------------------------------------------------- loops, optimize

    def _compute_loops(self) -> LoopsResult:
        loops, check = self.config.loops, self.config.register.check
        with checkpoints.roll_searching(self.base_method(), loops.roll_search):
            return detect_loops(
                self._frames(), self.get("register"), self.method(), loops, check, self._stage_progress("loops")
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

    # ---------------------------------------------------------------------------------- fuse, export

    def _compute_fuse(self) -> tuple[Mesh, dict[str, Any]]:
        optimized: OptimizeResult = self.get("optimize")
        main = optimized.main_frames
        held, self._held = self._held, None  # what the fuse stage does not take is let go with it
        return fuse_main_segment(
            FrameCache(self.sequence, capacity=1),  # the fuse stage holds the frames it needs
            main,
            optimized.frame_poses[main],
            self.sequence.intrinsics,
            self.config.fuse,
            self._stage_progress("fuse"),
            held,
        )

    def _save_fuse(self, result: tuple[Mesh, dict[str, Any]]) -> list[Path]:
        mesh, stats = result
        arrays, _ = records.to_record(mesh)
        return [self.rundir.save_arrays("fuse", arrays), self.rundir.save_json("fuse", stats)]

    def _load_fuse(self) -> tuple[Mesh, dict[str, Any]]:
        return records.from_record(Mesh, self.rundir.load_arrays("fuse"), {}), self.rundir.load_json("fuse")

    def _compute_export(self) -> dict[str, Any]:
        mesh, _ = self.get("fuse")
        register, loops, optimized = self.get("register"), self.get("loops"), self.get("optimize")
        return export_results(self.rundir.path, self.sequence, mesh, register, loops, optimized, self.config.export)

    def _save_export(self, result: dict[str, Any]) -> list[Path]:
        return [self.rundir.path / name for name in result["files"]] + [self.rundir.save_json("export", result)]

    def _load_export(self) -> dict[str, Any]:
        return self.rundir.load_json("export")

    # ---------------------------------------------------------------------------------------- report

    def _report(self) -> RunResult:
        skipped = self._train_skip_reason()
        results = {name: self.get(name) for name in STAGES if name != "train" or skipped is None}
        reg = self.config.register
        method = f"{reg.method}+refine" if reg.refine.enabled else reg.method
        report = build_report(self.prepared, results, self.records, method, skipped, self.config.model.precision)
        images = {"Trajectory (top view)": self.rundir.path / "trajectory.png"}
        pictures = report_pictures(self.prepared, results, report)
        written = write_report(self.rundir.path, report, to_yaml(self.config), images, pictures)
        outputs = {name: self.rundir.path / name for name in results["export"]["files"]}
        return RunResult(self.rundir.path, self.records, report, outputs | {p.name: p for p in written})
