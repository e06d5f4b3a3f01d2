"""Configuration: the schema (``schema.py``, one dataclass per section) and how it is loaded (``load.py``).

config = load_config([Path("configs/cpu.yaml")], ["register.keyframes.every=3"])
"""

from recon.config.load import REMOVED, RENAMED, config_dict, load_config, refine_stages, to_yaml, uses_color, validate
from recon.config.schema import (
    PRECISIONS,
    REFINE_STAGES,
    CheckConfig,
    Config,
    ExportConfig,
    FuseConfig,
    IcpConfig,
    InputConfig,
    KeyframeConfig,
    LoopConfig,
    ModelConfig,
    NoiseConfig,
    PoseGraphConfig,
    RefineConfig,
    RegisterConfig,
    RunConfig,
    TrackingConfig,
    TrainConfig,
)

__all__ = [
    "PRECISIONS",
    "REFINE_STAGES",
    "REMOVED",
    "RENAMED",
    "CheckConfig",
    "Config",
    "ExportConfig",
    "FuseConfig",
    "IcpConfig",
    "InputConfig",
    "KeyframeConfig",
    "LoopConfig",
    "ModelConfig",
    "NoiseConfig",
    "PoseGraphConfig",
    "RefineConfig",
    "RegisterConfig",
    "RunConfig",
    "TrackingConfig",
    "TrainConfig",
    "config_dict",
    "load_config",
    "refine_stages",
    "to_yaml",
    "uses_color",
    "validate",
]
