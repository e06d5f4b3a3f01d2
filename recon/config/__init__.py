"""Configuration: the schema (``schema.py``, one dataclass per section; ``register.py`` the register section's)
and how it is loaded (``load.py``).

config = load_config([Path("configs/cpu.yaml")], ["register.keyframes.every=3"])
"""

from recon.config.load import REMOVED, RENAMED, config_dict, load_config, refine_stages, to_yaml, uses_color, validate
from recon.config.register import (
    REFINE_STAGES,
    CheckConfig,
    IcpConfig,
    KeyframeConfig,
    NoiseConfig,
    RefineConfig,
    RegisterConfig,
    TrackingConfig,
)
from recon.config.schema import (
    PRECISIONS,
    Config,
    ExportConfig,
    FuseConfig,
    InputConfig,
    LoopConfig,
    ModelConfig,
    PoseGraphConfig,
    RunConfig,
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
