"""The registration network: encoder, correspondences, randomized Procrustes (Sec. 3.1-3.3).

Inputs are batches at the model's resolution: rgb (B, 3, H, W) float in [0, 1], depth (B, H, W)
float32 metres (0 = invalid), K (B, 3, 3) intrinsics at (H, W). The output ``T_a_b`` maps points of
view b into view a.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass

import torch
from torch import nn

from recon.config import ModelConfig
from recon.errors import CheckpointError
from recon.model.correspondence import Correspondences, find_correspondences
from recon.model.encoder import Encoder
from recon.model.precision import compute_dtype
from recon.model.procrustes import randomized_procrustes, ransac_procrustes, refit_inliers, weighted_residual

logger = logging.getLogger(__name__)

MODEL_VERSION = 1
"""Bump when the parameters' meaning changes; checkpoints of another version are refused."""

ARCHITECTURE_FIELDS = ("feature_dim", "encoder_width", "encoder_shared_blocks")
"""ModelConfig fields that change the parameters (a checkpoint must match them to load)."""


def backproject(depth: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera-frame points of every pixel: depth (B, H, W) metres, K (B, 3, 3).

    Returns xyz (B, H * W, 3) metres (row-major pixels; zeros where invalid) and valid (B, H * W) bool.
    """
    B, H, W = depth.shape
    v, u = torch.meshgrid(
        torch.arange(H, dtype=depth.dtype, device=depth.device),
        torch.arange(W, dtype=depth.dtype, device=depth.device),
        indexing="ij",
    )
    z = depth.flatten(1)
    x = (u.flatten() - K[:, None, 0, 2]) * z / K[:, None, 0, 0]
    y = (v.flatten() - K[:, None, 1, 2]) * z / K[:, None, 1, 1]
    return torch.stack([x, y, z], -1), z > 0


@dataclass
class RegistrationOutput:
    """What the network estimates for a batch of pairs (a, b).

    T_a_b: (B, 4, 4) float64, maps points of b into a, metres. corr: the k correspondences (pixel
    indices, weights (B, k)). points_a, points_b: (B, k, 3) float32 corresponding points in their own
    cameras. xyz_a, xyz_b: (B, N, 3) every pixel's point; valid_a, valid_b: (B, N) bool.
    corr_residual: (B,) float64 weighted residual of Eq. 4 at T_a_b (m^2).
    """

    T_a_b: torch.Tensor
    corr: Correspondences
    points_a: torch.Tensor
    points_b: torch.Tensor
    xyz_a: torch.Tensor
    xyz_b: torch.Tensor
    valid_a: torch.Tensor
    valid_b: torch.Tensor
    corr_residual: torch.Tensor


class RegistrationModel(nn.Module):
    """Encoder + matching + alignment; settings from a ``ModelConfig`` (train and test variants)."""

    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__()
        self.config = config if config is not None else ModelConfig()
        c = self.config
        self.encoder = Encoder(c.feature_dim, c.encoder_width, c.encoder_shared_blocks, c.precision)

    def architecture(self) -> dict[str, object]:
        """The config fields a checkpoint must match."""
        return {k: asdict(self.config)[k] for k in ARCHITECTURE_FIELDS}

    def forward(
        self,
        rgb_a: torch.Tensor,
        depth_a: torch.Tensor,
        K_a: torch.Tensor,
        rgb_b: torch.Tensor,
        depth_b: torch.Tensor,
        K_b: torch.Tensor,
        stage: str = "train",
        generator: torch.Generator | None = None,
    ) -> RegistrationOutput:
        """Register each b to its a; ``stage`` ('train' or 'test') picks the ablation switches.

        Both views go through the encoder as one batch (BatchNorm sees both, as in the original code).
        """
        B = rgb_a.shape[0]
        feats = self.encoder(torch.cat([rgb_a, rgb_b], 0))
        return self.align(feats[:B], depth_a, K_a, feats[B:], depth_b, K_b, stage, generator)

    def align(
        self,
        feat_a: torch.Tensor,
        depth_a: torch.Tensor,
        K_a: torch.Tensor,
        feat_b: torch.Tensor,
        depth_b: torch.Tensor,
        K_b: torch.Tensor,
        stage: str = "train",
        generator: torch.Generator | None = None,
    ) -> RegistrationOutput:
        """``forward`` from the views' encoder features (B, F, H, W): matching, alignment, refit.

        At inference a frame's features do not depend on the other view (BatchNorm uses its running statistics),
        so a caller may encode each frame once and align it in every pair it takes part in.
        """
        c = self.config
        test = stage == "test"
        B, _, H, W = feat_a.shape
        xyz_a, valid_a = backproject(depth_a, K_a)
        xyz_b, valid_b = backproject(depth_b, K_b)
        corr = find_correspondences(
            feat_a,
            valid_a.view(B, H, W),
            feat_b,
            valid_b.view(B, H, W),
            k=c.num_correspondences,
            mode=c.matching_test if test else c.matching_train,
            ratio_test=c.ratio_test_test if test else c.ratio_test_train,
            coarse_factor=c.coarse_factor,
            coarse_candidates=c.coarse_candidates,
            generator=generator,
            shortlist_dtype=compute_dtype(c.precision, feat_a.device),
        )
        pa = torch.gather(xyz_a, 1, corr.idx_a.unsqueeze(-1).expand(-1, -1, 3))
        pb = torch.gather(xyz_b, 1, corr.idx_b.unsqueeze(-1).expand(-1, -1, 3))
        if test and c.estimator_test == "ransac":
            T_a_b = ransac_procrustes(pa, pb, corr.weight, c.ransac_hypotheses, c.inlier_threshold, generator)
        else:
            T_a_b = randomized_procrustes(
                pa,
                pb,
                corr.weight,
                subsets=c.subsets_test if test else c.subsets_train,
                subset_size=c.subset_size_test if test else c.subset_size_train,
                randomized=c.randomized_test if test else c.randomized_train,
                generator=generator,
                selection=c.subset_selection,
            )
        refit_threshold = c.refit_threshold_test if test else c.refit_threshold_train
        if refit_threshold > 0:
            T_a_b = refit_inliers(T_a_b, pa, pb, corr.weight, refit_threshold)
        residual = weighted_residual(T_a_b, pa, pb, corr.weight)
        return RegistrationOutput(T_a_b, corr, pa, pb, xyz_a, xyz_b, valid_a, valid_b, residual)


def stored_model_config(data: dict) -> dict[str, object]:
    """A loaded checkpoint's model config in this version's fields.

    Checkpoints before ``precision`` carry ``autocast_bf16``: the training machine's speed habit, not part
    of the model, so it is dropped and the stored config takes today's default (``auto``).
    """
    stored = dict(data.get("model_config") or {})
    if "autocast_bf16" in stored:
        del stored["autocast_bf16"]
        stored.setdefault("precision", ModelConfig.precision)
    return stored


def model_from_checkpoint(data: dict, overrides: dict[str, object] | None = None) -> RegistrationModel:
    """Rebuild a model from a loaded checkpoint dict (see ``recon.io.formats.checkpoint``).

    The architecture comes from the checkpoint's model config; ``overrides`` may change only the
    non-architecture fields (matching, subsets, thresholds). CheckpointError when the stored config
    or weights do not fit this version's network.
    """
    stored = stored_model_config(data)
    known = set(ModelConfig.__dataclass_fields__)
    unknown = sorted(set(stored) - known)
    if unknown:
        raise CheckpointError(f"checkpoint's model config has unknown field(s) {', '.join(unknown)}")
    for key in overrides or {}:
        if key not in known:
            raise CheckpointError(f"unknown model option {key!r}")
        if key in ARCHITECTURE_FIELDS:
            raise CheckpointError(f"model option {key!r} is part of the architecture and comes from the checkpoint")
    config = ModelConfig(**{**stored, **(overrides or {})})
    model = RegistrationModel(config)
    try:
        model.load_state_dict(data["model"])
    except (RuntimeError, KeyError, TypeError) as exc:
        raise CheckpointError(f"checkpoint weights do not fit the network: {str(exc).splitlines()[0]}") from None
    return model
