"""Configuration: dataclasses with defaults in code, partial YAML overrides, ``--set`` dotlist overrides.

OmegaConf's structured configs do the merging and the checks: an unknown key or a value of the
wrong type is a ``ConfigError`` naming the key.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import MISSING, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from recon.errors import ConfigError

__all__ = ["MISSING", "Config", "InputConfig", "load_config", "to_yaml", "config_dict"]


@dataclass
class InputConfig:
    """How a sequence is read. Empty values mean: take what the recording says."""

    intrinsics: str = ""
    """``fx,fy,cx,cy`` or a sensor preset name; required where the recording carries none."""
    depth_scale: float = 0.0
    """Raw depth units per metre (1000 for mm, 5000 for TUM); 0 = the format's own default."""
    depth_max: float = 0.0
    """Depth beyond this many metres is treated as invalid; 0 = keep all."""
    start: int = 0
    stop: int = -1
    """First frame and one past the last frame to use; -1 = to the end."""
    step: int = 1


@dataclass
class Config:
    """The whole configuration; each section belongs to one stage."""

    input: InputConfig = field(default_factory=InputConfig)


def _schema() -> Any:
    return OmegaConf.structured(Config)


def load_config(files: list[Path] | tuple[Path, ...] = (), overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Defaults, then each YAML file in order, then ``section.key=value`` overrides.

    Raises ConfigError (naming the file or key) on unknown keys, bad types or unreadable files.
    """
    merged = _schema()
    for path in files:
        path = Path(path)
        try:
            loaded = OmegaConf.load(path)
        except FileNotFoundError:
            raise ConfigError(f"{path}: config file not found") from None
        except Exception as exc:  # yaml parse errors come in several types
            raise ConfigError(f"{path}: not valid YAML ({exc.__class__.__name__})") from None
        try:
            merged = OmegaConf.merge(merged, loaded)
        except OmegaConfBaseException as exc:
            raise ConfigError(f"{path}: {_short(exc)}") from None
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item}: expected section.key=value")
        try:
            merged = OmegaConf.merge(merged, OmegaConf.from_dotlist([item]))
        except OmegaConfBaseException as exc:
            raise ConfigError(f"--set {item}: {_short(exc)}") from None
    return OmegaConf.to_object(merged)  # type: ignore[return-value]


def _short(exc: OmegaConfBaseException) -> str:
    return str(exc).splitlines()[0]


def config_dict(config: Config) -> dict[str, Any]:
    """Plain nested dict of a config (for reports and hashing)."""
    return OmegaConf.to_container(OmegaConf.structured(config), resolve=True)  # type: ignore[return-value]


def to_yaml(config: Config | None = None) -> str:
    """YAML text of a config (the defaults when None); what ``recon config dump`` prints."""
    return OmegaConf.to_yaml(OmegaConf.structured(config if config is not None else Config()))
