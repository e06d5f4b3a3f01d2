"""Loading a configuration: nested sections, renamed and removed keys, and every check at load time."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from recon.config import REMOVED, RENAMED, Config, load_config, to_yaml
from recon.errors import ConfigError

# A config.yaml as an older recon wrote it (flat register keys, the loop check's own thresholds).
OLD_CONFIG = """
model:
  autocast_bf16: false
loops:
  method: sift-refit
  min_overlap: 0.5
  depth_tolerance: 0.05
register:
  keyframe_policy: motion
  keyframe_every: 3
  min_depth_pixels: 500
  refine: false
  refine_method: point-to-plane
  refine_icp_voxels: [0.04, 0.02]
  track_model: false
  model_min_frames: 4
  overlap_stride: 4
  bridge_sigma_rotation_deg: 12.0
"""


def test_an_old_config_file_is_read_under_the_new_names(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "config.yaml"
    path.write_text(OLD_CONFIG)
    with caplog.at_level(logging.WARNING):
        config = load_config([path])
    reg = config.register
    assert (reg.keyframes.policy, reg.keyframes.every, reg.keyframes.min_depth_pixels) == ("motion", 3, 500)
    assert reg.refine.enabled is False and reg.refine.method == "point-to-plane"
    assert reg.refine.icp.voxels == [0.04, 0.02]
    assert reg.tracking.enabled is False and reg.tracking.min_frames == 4
    assert reg.check.stride == 4 and reg.check.depth_tolerance == 0.05
    assert reg.noise.bridge_rotation_deg == 12.0
    assert config.model.precision == "float32"
    assert reg.check.min_overlap == 0.3  # loops.min_overlap is no longer read: the one check's threshold holds
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 2 and all(str(path) in w for w in warnings)  # one line per kind, naming the file
    assert "register.keyframe_every -> register.keyframes.every" in warnings[0]
    assert "loops.min_overlap" in warnings[1] and "loops.method" in warnings[1]


def test_a_new_config_reads_without_warnings(caplog: pytest.LogCaptureFixture, tmp_path: Path) -> None:
    path = tmp_path / "config.yaml"
    path.write_text(to_yaml(load_config(overrides=["register.refine.enabled=false", "register.keyframes.every=2"])))
    with caplog.at_level(logging.WARNING):
        config = load_config([path])
    assert not caplog.records
    assert config.register.refine.enabled is False and config.register.keyframes.every == 2


def test_every_renamed_key_has_a_home_and_no_removed_key_is_read() -> None:
    schema = OmegaConf.structured(Config)
    for old, (new, _) in RENAMED.items():
        assert OmegaConf.select(schema, new, default="missing") != "missing", f"{old} -> {new}"
        still = OmegaConf.select(schema, old, default=None)
        assert still is None or OmegaConf.is_config(still), f"{old} is still a key"  # register.refine: now a section
    for old in REMOVED:
        assert OmegaConf.select(schema, old, default="missing") == "missing", old


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("input.step=0", "input.step"),
        ("register.keyframes.policy=sometimes", "register.keyframes.policy"),
        ("register.keyframes.every=0", "register.keyframes.every"),
        ("register.refine.method=hybrid+nope", "register.refine.method"),
        ("register.tracking.method=", "register.tracking.method"),
        ("register.refine.icp.voxels=[]", "register.refine.icp.voxels"),
        ("register.noise.bridge_translation=0", "register.noise.bridge_translation"),
        ("fuse.voxel_size=-0.01", "fuse.voxel_size"),
        ("fuse.depth_min=4", "fuse.depth_min"),
        ("optimize.disconnected=ignore", "optimize.disconnected"),
        ("model.matching_test=nearest", "model.matching_test"),
    ],
)
def test_bad_values_are_refused_at_load_time_naming_the_key(override: str, key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config(overrides=[override])
