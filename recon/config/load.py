"""Loading a configuration: defaults, YAML files, ``--set`` overrides, renamed keys, and every check, once.

OmegaConf's structured configs do the merging and the type checks (``Literal`` choices included): an unknown key
or a value of the wrong type is a ``ConfigError`` naming the key. ``validate`` checks ranges and formats; the
stages trust a loaded configuration.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from recon.config.register import REFINE_STAGES
from recon.config.schema import Config
from recon.errors import ConfigError

logger = logging.getLogger(__name__)


def _same(value: Any) -> Any:
    return value


_REGISTER_MOVES = {
    "keyframes": {f"keyframe_{k}": k for k in ("policy", "every", "translation", "rotation_deg", "min_overlap")}
    | {"keyframe_max_gap": "max_gap", "min_depth_pixels": "min_depth_pixels"},
    "refine": {"refine": "enabled"}
    | {
        f"refine_{k}": k
        for k in (
            "method",
            "width",
            "iterations",
            "depth_max",
            "depth_keep",
            "depth_max_far",
            "depth_outlier",
            "depth_huber",
            "min_fitness",
            "max_translation",
            "max_rotation_deg",
            "guess_max_translation",
            "guess_max_rotation_deg",
        )
    },
    "refine.icp": {f"refine_icp_{k}": k for k in ("width", "voxels", "iterations", "distance", "lambda_geometric")},
    "tracking": {"track_model": "enabled"}
    | {
        f"model_{k}": k
        for k in (
            "min_sequence_frames",
            "method",
            "depth_outlier",
            "min_frames",
            "voxel_size",
            "trunc_voxel_multiplier",
            "weight_threshold",
        )
    },
    "check": {"min_overlap": "min_overlap", "max_residual": "max_residual", "overlap_stride": "stride"},
    "noise": {
        "sigma_translation": "translation",
        "sigma_translation_unrefined": "translation_unrefined",
        "bridge_sigma_translation": "bridge_translation",
        "bridge_sigma_rotation_deg": "bridge_rotation_deg",
    },
}

RENAMED: dict[str, tuple[str, Callable[[Any], Any]]] = {
    **{
        f"register.{old}": (f"register.{section}.{new}", _same)
        for section, moves in _REGISTER_MOVES.items()
        for old, new in moves.items()
    },
    "loops.depth_tolerance": ("register.check.depth_tolerance", _same),
    "loops.depth_tolerance_rel": ("register.check.depth_tolerance_rel", _same),
    "model.autocast_bf16": ("model.precision", lambda on: "auto" if on else "float32"),
}
"""Keys renamed in this release: old dotted key -> (new key, old value -> new value). They are read under the new
name with a deprecation warning, for one release."""

REMOVED: dict[str, str] = {
    "loops.method": "it was never read: loops are registered by register.method",
    "loops.min_overlap": "loops pass the one geometric check, register.check",
    "loops.max_residual": "loops pass the one geometric check, register.check",
    "loops.overlap_stride": "loops pass the one geometric check, register.check",
}
"""Keys no longer read: old dotted key -> why. Ignored with a warning, for one release."""


def load_config(files: list[Path] | tuple[Path, ...] = (), overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Defaults, then each YAML file in order, then ``section.key=value`` overrides; then ``validate``.

    Raises ConfigError (naming the file or key) on unknown keys, bad types or values, or unreadable files.
    A key of ``RENAMED`` is read as its new key, one of ``REMOVED`` ignored, each source warning once.
    """
    merged = OmegaConf.structured(Config)
    for path in files:
        path = Path(path)
        try:
            loaded = OmegaConf.load(path)
        except FileNotFoundError:
            raise ConfigError(f"{path}: config file not found") from None
        except Exception as exc:  # yaml parse errors come in several types
            raise ConfigError(f"{path}: not valid YAML ({exc.__class__.__name__})") from None
        merged = _merge(merged, loaded, str(path))
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item}: expected section.key=value")
        merged = _merge(merged, OmegaConf.from_dotlist([item]), f"--set {item}")
    config: Config = OmegaConf.to_object(merged)  # type: ignore[assignment]
    if config.input.color_registration in ("False", "false"):  # YAML 1.1 reads a bare `off` as a boolean
        config.input.color_registration = "off"
    validate(config)
    return config


def _merge(merged: Any, loaded: Any, source: str) -> Any:
    try:
        return OmegaConf.merge(merged, _upgrade(loaded, source))
    except OmegaConfBaseException as exc:
        raise ConfigError(f"{source}: {str(exc).splitlines()[0]}") from None


def _upgrade(loaded: Any, source: str) -> Any:
    """``loaded`` (a DictConfig) with renamed keys moved to their new names and removed ones dropped.

    An old key applies only where it holds a value, not a section (``register.refine`` was a flag and is now
    the refinement's section).
    """
    tree = OmegaConf.to_container(loaded)
    renamed, removed = [], []
    for old, (new, convert) in RENAMED.items():
        value = _pop_leaf(tree, old)
        if value is not _MISSING:
            renamed.append(f"{old} -> {new}")
            *path, key = new.split(".")
            _subtree(tree, path).setdefault(key, convert(value))
    for old, why in REMOVED.items():
        if _pop_leaf(tree, old) is not _MISSING:
            removed.append(f"{old} ({why})")
    if renamed:
        logger.warning("%s: renamed keys read under their new names (rename them): %s", source, ", ".join(renamed))
    if removed:
        logger.warning("%s: keys no longer read, ignored: %s", source, "; ".join(removed))
    return OmegaConf.create(tree) if renamed or removed else loaded


_MISSING = object()


def _pop_leaf(tree: dict, dotted: str) -> Any:
    """Remove and return the non-section value at ``dotted`` in ``tree``; ``_MISSING`` where there is none."""
    node: Any = tree
    *path, key = dotted.split(".")
    for name in path:
        node = node.get(name) if isinstance(node, dict) else None
    if not isinstance(node, dict) or key not in node or isinstance(node[key], dict):
        return _MISSING
    return node.pop(key)


def _subtree(tree: dict, path: list[str]) -> dict:
    """The dict at ``path`` in ``tree``, created where missing."""
    for name in path:
        if not isinstance(tree.get(name), dict):
            tree[name] = {}
        tree = tree[name]
    return tree


def refine_stages(method: str) -> list[str]:
    """The stages of a refinement method such as ``point-to-plane+icp``, in order; ConfigError when one is unknown."""
    stages = [m.strip() for m in str(method).split("+") if m.strip()]
    if not stages or any(m not in REFINE_STAGES for m in stages):
        raise ConfigError(f"{method!r} must be one or more of {', '.join(REFINE_STAGES)} joined by '+'")
    return stages


def uses_color(method: str) -> bool:
    """Whether a refinement method (``refine_stages``) reads colour: ``hybrid`` (photometric term) and
    ``colored-icp`` do; ``point-to-plane`` and ``icp`` use geometry only."""
    return any(stage in ("hybrid", "colored-icp") for stage in refine_stages(method))


def validate(config: Config) -> None:
    """ConfigError naming the first key whose value is out of range or malformed."""
    for key, ok, expected in _checks(config):
        if not ok:
            value = OmegaConf.select(OmegaConf.structured(config), key)
            raise ConfigError(f"{key}={value!r}: expected {expected}")
    for section in ("refine", "tracking"):
        method = getattr(config.register, section).method
        try:
            refine_stages(method)
        except ConfigError as exc:
            raise ConfigError(f"register.{section}.method: {exc}") from None


def _checks(c: Config) -> Iterator[tuple[str, bool, str]]:
    """(key, whether its value is fine, what is expected) for every range check."""
    reg, fuse, opt = c.register, c.fuse, c.optimize
    yield "input.step", c.input.step >= 1, ">= 1"
    yield "register.keyframes.every", reg.keyframes.every >= 1, ">= 1"
    yield "register.keyframes.max_gap", reg.keyframes.max_gap >= 1, ">= 1"
    yield "register.refine.width", reg.refine.width >= 16, ">= 16"
    for key, levels in (("refine", reg.refine.iterations), ("tracking", reg.tracking.iterations)):
        yield f"register.{key}.iterations", len(levels) > 0 and min(levels) >= 1, "one entry >= 1 per pyramid level"
    icp = reg.refine.icp
    yield "register.refine.icp.voxels", len(icp.voxels) > 0 and min(icp.voxels) > 0, "positive sizes, metres"
    yield "register.refine.icp.distance", icp.distance > 0, "> 0"
    yield "register.refine.surface_margin", 0 <= reg.refine.surface_margin <= 1, "in [0, 1] (a share; 0 = off)"
    yield "register.check.stride", reg.check.stride >= 1, ">= 1"
    yield "register.tracking.every", reg.tracking.every >= 1, ">= 1"
    yield "register.tracking.fuse_every", reg.tracking.fuse_every >= 1, ">= 1"
    yield "register.tracking.width", reg.tracking.width >= 16, ">= 16"
    noise = reg.noise
    for name in ("translation", "translation_unrefined", "bridge_translation", "bridge_rotation_deg"):
        yield f"register.noise.{name}", getattr(noise, name) > 0, "> 0"
    yield "loops.candidates_per_keyframe", c.loops.candidates_per_keyframe >= 0, ">= 0 (0 = off)"
    yield "fuse.voxel_size", fuse.voxel_size > 0, "> 0 metres"
    yield "fuse.block_resolution", fuse.block_resolution >= 2, ">= 2"
    yield "fuse.block_count", fuse.block_count >= 1, ">= 1"
    yield "fuse.every_kth", fuse.every_kth >= 1, ">= 1"
    yield "fuse.still_motion", fuse.still_motion >= 0, ">= 0 metres (0 = off)"
    yield "fuse.width", fuse.width == 0 or fuse.width >= 16, "0 (the images' own) or >= 16 pixels"
    yield "fuse.depth_min", 0 <= fuse.depth_min < fuse.depth_max, "0 <= fuse.depth_min < fuse.depth_max"
    yield "fuse.trunc_voxel_multiplier", fuse.trunc_voxel_multiplier > 0, "> 0"
    yield "fuse.moving_neighbours", all(d >= 1 for d in fuse.moving_neighbours), "frame distances >= 1 (empty = off)"
    yield "fuse.moving_tolerance", fuse.moving_tolerance > 0, "> 0 metres"
    yield "optimize.inlier_probability", 0.0 < opt.inlier_probability < 1.0, "in (0, 1)"
    yield "optimize.prior_sigma", opt.prior_sigma > 0, "> 0"
    yield "optimize.cauchy_scale", opt.cauchy_scale > 0, "> 0"
    yield "model.roll_search_below", c.model.roll_search_below >= 0, ">= 0 (a confidence; above 1: every pair)"
    yield "model.roll_search_accept", c.model.roll_search_accept >= 0, ">= 0 (a confidence)"
    yield "model.second_motion_gain", 0 <= c.model.second_motion_gain <= 1, "in [0, 1] (a share of the view; 0 = off)"
    yield "train.budget", c.train.budget >= 0, ">= 0 (0 = no time limit)"
    yield "train.min_steps", c.train.min_steps >= 0, ">= 0"
    yield "train.roll_deg", 0 <= c.train.roll_deg <= 180, "in [0, 180] degrees"
    yield "train.photometric", 0 <= c.train.photometric < 1, "in [0, 1)"
    yield "train.blur_probability", 0 <= c.train.blur_probability <= 1, "in [0, 1]"
    yield "train.min_agreement", 0 <= c.train.min_agreement <= 1, "in [0, 1] (0 = every pair counts)"


def config_dict(config: Config) -> dict[str, Any]:
    """Plain nested dict of a config (for reports and hashing)."""
    return OmegaConf.to_container(OmegaConf.structured(config), resolve=True)  # type: ignore[return-value]


def to_yaml(config: Config | None = None) -> str:
    """YAML text of a config (the defaults when None); what ``recon config dump`` prints."""
    return OmegaConf.to_yaml(OmegaConf.structured(config if config is not None else Config()))
