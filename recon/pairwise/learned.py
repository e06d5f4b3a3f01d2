"""The learned pairwise method ("learned"): the trained UnsupervisedR&R model behind ``PairwiseMethod``.

    method = LearnedRegistration()                     # recon/weights/default.pt
    method = LearnedRegistration("runs/train/model.pt")
    method = LearnedRegistration.from_random_init(0)   # the untrained baseline
    result = method.register(frame_a, frame_b)         # T_a_b: points of b into a

Frames are resized to the model's input size (intrinsics scaled to match); the returned
correspondences are in metres in each camera's own frame.
"""

from __future__ import annotations

import logging
import time
import weakref
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from recon.check import GeometricCheck
from recon.config import CheckConfig, ModelConfig
from recon.errors import CheckpointError
from recon.io.formats.checkpoint import load_checkpoint
from recon.model import MODEL_VERSION, RegistrationModel, model_from_checkpoint
from recon.model.augment import roll_pose, roll_views
from recon.model.inputs import resize_frame, to_batch
from recon.model.procrustes import second_motion, transform
from recon.pairwise.base import PairwiseMethodBase, correspondence_information, register_method
from recon.types import Frame, Intrinsics, PairResult

logger = logging.getLogger(__name__)

DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "default.pt"


@dataclass
class _CachedFrame:
    """A frame's model inputs (``LearnedRegistration._prepare``) and, once encoded, its (F, H, W) features.

    The features stand while the frame's colour image is the same object, the inputs while its depth image and
    intrinsics are the same too (a stage may pair one image with other depth). The depth is held weakly: the cache
    keeps no full-size depth alive.
    """

    color: np.ndarray
    depth: weakref.ref | None  # None: not an array (never taken for the same depth)
    intrinsics: Intrinsics
    prepared: tuple[np.ndarray, np.ndarray, np.ndarray]
    features: torch.Tensor | None = None

    def prepares(self, frame: Frame) -> bool:
        return self.depth is not None and self.depth() is frame.depth and self.intrinsics == frame.intrinsics


class LearnedRegistration(PairwiseMethodBase):
    """Pairwise registration with the learned model, in eval mode (BatchNorm uses its running statistics).

    checkpoint: a ``model.pt``/``checkpoint.pt`` written by ``recon.train``; None = the shipped
    ``recon/weights/default.pt`` (CheckpointError when it is missing). options: ModelConfig fields
    that do not change the architecture, e.g. ``matching_test="full"``, ``subsets_test=200``.
    batch_size: pairs per forward pass in ``register_many``; 1 on CPU (batches of 4 measured 1.35x slower
    per pair here: the larger similarity blocks fall out of cache), more on a GPU.
    """

    name = "learned"

    def __init__(
        self,
        checkpoint: str | Path | None = None,
        device: str = "cpu",
        batch_size: int = 1,
        num_threads: int = 0,
        **options: Any,
    ) -> None:
        path = Path(checkpoint) if checkpoint is not None else DEFAULT_WEIGHTS
        if checkpoint is None and not path.is_file():
            raise CheckpointError(
                f"{path}: no shipped weights yet; train a model (recon train SEQ... --out DIR) and pass "
                "its model.pt, or use LearnedRegistration.from_random_init() for the untrained baseline"
            )
        model = model_from_checkpoint(load_checkpoint(path, MODEL_VERSION), options)
        self._setup(model, device, batch_size, num_threads)
        self.checkpoint = str(path)

    @classmethod
    def from_random_init(
        cls,
        seed: int = 0,
        config: ModelConfig | None = None,
        device: str = "cpu",
        batch_size: int = 1,
        num_threads: int = 0,
        **options: Any,
    ) -> LearnedRegistration:
        """The untrained network (random weights from ``seed``): the paper's and our baseline."""
        cfg = config if config is not None else ModelConfig()
        cfg = ModelConfig(**{**cfg.__dict__, **options})
        torch.manual_seed(seed)
        self = cls.__new__(cls)
        self._setup(RegistrationModel(cfg), device, batch_size, num_threads)
        self.checkpoint = f"random-init:{seed}"
        return self

    def _setup(self, model: RegistrationModel, device: str, batch_size: int, num_threads: int) -> None:
        if num_threads > 0:
            torch.set_num_threads(num_threads)
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        # Inference only: the BatchNorms folded into their convolutions (the same features, a frame 12% faster).
        self.encoder = self.model.encoder.fold_batchnorm()
        self.roll_search = True  # False: no roll search at any confidence (``recon.stages.checkpoints.roll_searching``)
        self.config = model.config
        self.check = GeometricCheck(CheckConfig())  # the depth that judges a second motion (``_second_motion``)
        self.batch_size = max(1, batch_size)
        self.feature_cache = 64
        self._frames: OrderedDict[int, _CachedFrame] = OrderedDict()

    def _register(self, frame_a: Frame, frame_b: Frame) -> PairResult:
        return self.register_many([(frame_a, frame_b)])[0]

    def register_many(self, pairs: list[tuple[Frame, Frame]]) -> list[PairResult]:
        """Register each (frame_a, frame_b), ``batch_size`` pairs per forward pass; never raises per pair."""
        results: list[PairResult | None] = [None] * len(pairs)
        ready: list[tuple[int, tuple, tuple]] = []
        for n, (a, b) in enumerate(pairs):
            start = time.perf_counter()
            try:
                pa, pb = self._prepare(a), self._prepare(b)
            except ValueError as exc:
                results[n] = PairResult.failed(f"bad input: {exc}", time.perf_counter() - start)
                continue
            few = [name for name, p in (("a", pa), ("b", pb)) if int((p[1] > 0).sum()) < self.config.min_valid_points]
            if few:
                results[n] = PairResult.failed(
                    f"too few valid depth pixels in frame {' and '.join(few)} "
                    f"(< {self.config.min_valid_points} at {self.config.image_width}x{self.config.image_height})",
                    time.perf_counter() - start,
                )
                continue
            ready.append((n, a, pa, b, pb))
        for chunk_start in range(0, len(ready), self.batch_size):
            chunk = ready[chunk_start : chunk_start + self.batch_size]
            start = time.perf_counter()
            outs = self._run([(c[1], c[2]) for c in chunk], [(c[3], c[4]) for c in chunk])
            seconds = (time.perf_counter() - start) / len(chunk)
            for (n, *_), res in zip(chunk, outs, strict=True):
                res.seconds = seconds
                results[n] = res
        return [r if r is not None else PairResult.failed("not registered") for r in results]

    def _prepare(self, frame: Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The frame at the model's size (``resize_frame``: colour, depth with 0 where invalid, K), from the cache."""
        cached = self._cached(frame)
        if cached is not None and cached.prepares(frame):
            return cached.prepared
        color, depth = np.asarray(frame.color), np.asarray(frame.depth, dtype=np.float32)
        if color.ndim != 3 or color.shape[2] != 3 or depth.ndim != 2:
            raise ValueError(f"expected (H, W, 3) colour and (H, W) depth, got {color.shape} and {depth.shape}")
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
        prepared = resize_frame(color, depth, frame.intrinsics, self.config.image_height, self.config.image_width)
        self._remember(frame, prepared, cached.features if cached is not None else None)  # features: same image
        return prepared

    @torch.no_grad()
    def _run(self, views_a: list[tuple[Frame, tuple]], views_b: list[tuple[Frame, tuple]]) -> list[PairResult]:
        """Register each b to its a: (frame, its resized arrays) per view, features from the cache."""
        _, depth_a, K_a = to_batch(*zip(*(p for _, p in views_a), strict=True), device=self.device)
        _, depth_b, K_b = to_batch(*zip(*(p for _, p in views_b), strict=True), device=self.device)
        feats = self._features([*views_a, *views_b])
        # A fixed seed per call: the same pair always gets the same random subsets, hence the same pose.
        generator = torch.Generator().manual_seed(self.config.seed)
        B = len(views_a)
        out = self.model.align(feats[:B], depth_a, K_a, feats[B:], depth_b, K_b, stage="test", generator=generator)
        results = [self._result(out, i) for i in range(B)]
        results = [
            self._roll_search(result, feats[i], depth_a[i], K_a[i], views_b[i][1]) if self._unsure(result) else result
            for i, result in enumerate(results)
        ]
        if self.config.second_motion_gain > 0:
            results = [
                self._second_motion(r, a, b) for r, (a, _), (b, _) in zip(results, views_a, views_b, strict=True)
            ]
        return results

    def _unsure(self, result: PairResult) -> bool:
        """Whether the roll search should try: it is on (``roll_search``, ``model.roll_search_test``) and ``result``
        failed or its confidence is below ``model.roll_search_below``. Chosen on the training frames (RedKitchen
        0-799, SUN3D fragment 1, pairs 20-60 apart, upright and rolled by up to 60 degrees): searching below 0.2 and
        taking a rolled pose from 0.1 (``model.roll_search_accept``) found more rolled pairs than one threshold of
        0.05-0.4 for both (RANSAC's poses, whose confidences read higher than the paper's subsets', with which 0.2
        was chosen for both). On the same frames the angles -45, -20, 20, 45 found more rolled pairs than -40, 40 or
        -60, -30, 30, 60 (``pipelines/pairwise``)."""
        return (
            self.roll_search
            and bool(self.config.roll_search_test)
            and (not result.success or result.confidence < self.config.roll_search_below)
        )

    def _roll_search(
        self, first: PairResult, feat_a: torch.Tensor, depth_a: torch.Tensor, K_a: torch.Tensor, view_b: tuple
    ) -> PairResult:
        """The best of ``first`` and the poses found with view b rolled by each of ``model.roll_search_test``
        degrees (``recon.model.augment.roll_views``; the roll composed back out of the pose), by confidence; a rolled
        pose must itself reach ``model.roll_search_accept`` (without a floor, 3 of 980 upright RedKitchen pairs took a
        wrong rolled pose, more confident than their right but unsure first one).

        A camera roll of 60 degrees defeats an encoder trained on upright video; rolled by the opposite of a
        nearby search angle, b is nearly upright again."""
        rgb_b, depth_b, K_b = to_batch(*zip(view_b, strict=True), device=self.device)
        best = first
        for angle in self.config.roll_search_test:
            rgb, depth = roll_views(rgb_b, depth_b, K_b, torch.tensor([float(angle)]))
            feat = self.encoder(rgb)
            generator = torch.Generator().manual_seed(self.config.seed)
            out = self.model.align(
                feat_a[None], depth_a[None], K_a[None], feat, depth, K_b, stage="test", generator=generator
            )
            rolled = self._result(out, 0, roll_pose(angle))
            sure = rolled.success and rolled.confidence >= self.config.roll_search_accept
            if sure and (not best.success or rolled.confidence > best.confidence):
                best = rolled
        return best

    def _second_motion(self, first: PairResult, frame_a: Frame, frame_b: Frame) -> PairResult:
        """``first``, or the pose of a second rigid motion among its correspondences (``procrustes.second_motion``)
        where the depth agrees with that one on ``model.second_motion_gain`` more of the surface b sees
        (``recon.check``'s ``area_overlap``, its default tolerances). A person walking through can hold most of the
        correspondences (their texture, near the camera) but not most of the surface: under the pose that follows
        them the room disagrees. By pixels, a walker 1-2 m away holds a quarter of the view, and where the camera
        slides along a table under that pose, more pixels agreed with it than with the room's (RedKitchen's walker
        copy, 18 cm off against 1-2); a pixel's footprint grows with the square of its depth, so by area the room's
        pose holds 0.1-0.2 more of b's surface there. Measured in pipelines/pairwise/README.md ("A second motion",
        "by the surface")."""
        if not first.success:
            return first
        c = self.config
        pa, pb, w = (torch.from_numpy(x) for x in (first.points_a, first.points_b, first.weights))
        fit = (c.inlier_threshold, c.ransac_hypotheses, c.refit_threshold_test, torch.Generator().manual_seed(c.seed))
        T = second_motion(pa, pb, w, torch.from_numpy(first.T_a_b), *fit)
        if T is None:
            return first
        other = T.numpy()
        if self.check.overlap_gain(frame_a, frame_b, other, first.T_a_b, by_area=True) < c.second_motion_gain:
            return first
        return self._from_arrays(other, first.points_a, first.points_b, first.weights)

    def _features(self, views: list[tuple[Frame, tuple]]) -> torch.Tensor:
        """(N, F, H, W) encoder features of the views' frames, each frame encoded once while it is cached.

        A keyframe takes part in several edges and loop candidates. At inference its features do not depend on the
        pair (eval-mode BatchNorm), so they are kept per frame with its resized arrays (by identity of its colour
        image: a frame decoded again is prepared and encoded again) for the ``feature_cache`` most recently used
        frames.
        """
        found: list[torch.Tensor | None] = []
        todo: dict[int, list[int]] = {}
        for k, (frame, _) in enumerate(views):
            cached = self._cached(frame)
            found.append(cached.features if cached is not None else None)
            if found[k] is None:
                todo.setdefault(id(frame.color), []).append(k)
        if todo:
            first = [ks[0] for ks in todo.values()]
            rgb, _, _ = to_batch(*zip(*(views[k][1] for k in first), strict=True), device=self.device)
            for ks, feat in zip(todo.values(), self.encoder(rgb), strict=True):
                self._remember(*views[ks[0]], feat)
                for k in ks:
                    found[k] = feat
        return torch.stack(found)  # type: ignore[arg-type]

    def _cached(self, frame: Frame) -> _CachedFrame | None:
        entry = self._frames.get(id(frame.color))
        if entry is None or entry.color is not frame.color:
            return None
        self._frames.move_to_end(id(frame.color))
        return entry

    def _remember(self, frame: Frame, prepared: tuple, features: torch.Tensor | None = None) -> None:
        depth = weakref.ref(frame.depth) if isinstance(frame.depth, np.ndarray) else None
        entry = _CachedFrame(frame.color, depth, frame.intrinsics, prepared, features)
        self._frames[id(frame.color)] = entry
        self._frames.move_to_end(id(frame.color))
        while len(self._frames) > self.feature_cache:
            self._frames.popitem(last=False)

    def _result(self, out: Any, i: int, T_b_rolled: np.ndarray | None = None) -> PairResult:
        """Pair i of ``out``; ``T_b_rolled``: b was rolled (``roll_pose``), composed out of pose and points."""
        T = out.T_a_b[i].cpu().numpy().astype(np.float64)
        w = out.corr.weight[i].float().cpu().numpy().astype(np.float64)
        pa = out.points_a[i].float().cpu().numpy().astype(np.float64)
        pb = out.points_b[i].float().cpu().numpy().astype(np.float64)
        if T_b_rolled is not None:
            T, pb = T @ np.linalg.inv(T_b_rolled), pb @ T_b_rolled[:3, :3].T
        return self._from_arrays(T, pa, pb, w)

    def _from_arrays(self, T: np.ndarray, pa: np.ndarray, pb: np.ndarray, w: np.ndarray) -> PairResult:
        """The result of pose ``T`` (4, 4) over correspondences ``pa``, ``pb`` (K, 3) metres with weights ``w`` (K,):
        failed with too few weighted ones or a non-finite pose; confidence: the weight share within
        ``model.inlier_threshold``."""
        c = self.config
        keep = w > 0
        if int(keep.sum()) < c.min_correspondences:
            return PairResult.failed(f"too few correspondences ({int(keep.sum())} < {c.min_correspondences})")
        if not np.all(np.isfinite(T)):
            return PairResult.failed("alignment did not converge (non-finite pose)")
        pa, pb, w = pa[keep], pb[keep], w[keep]
        residual = np.linalg.norm(pa - transform(torch.from_numpy(T), torch.from_numpy(pb)).numpy(), axis=1)
        confidence = float(np.sum(w * (residual < c.inlier_threshold)) / np.sum(w))
        information, _ = correspondence_information(pa, pb, T, weights=w)
        return PairResult(
            T_a_b=T,
            success=True,
            confidence=confidence,
            information=information,
            points_a=pa,
            points_b=pb,
            weights=w,
        )


def make_learned(**options: Any) -> LearnedRegistration:
    """Factory of the "learned" method: ``checkpoint=PATH`` (default: shipped weights), or
    ``random_init=True`` (with ``seed``) for the untrained baseline; other options as LearnedRegistration."""
    if options.pop("random_init", False):
        return LearnedRegistration.from_random_init(**options)
    return LearnedRegistration(**options)


register_method("learned", make_learned)


LearnedMethod = make_learned
"""The name ``recon.pairwise`` registers lazily ("recon.pairwise.learned:LearnedMethod")."""
