"""The batch spec: YAML files and globs, names, overrides, and the errors of a bad spec."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from recon.batch.spec import load_spec
from recon.errors import ConfigError, InputError


def test_load_spec_yaml_paths_names_and_overrides(tmp_path: Path) -> None:
    (tmp_path / "cpu.yaml").write_text("train:\n  steps: 0\n")
    (tmp_path / "spec.yaml").write_text(
        yaml.safe_dump(
            {
                "config": "cpu.yaml",
                "overrides": {"register": {"method": "sift"}, "export": {"plot": False}},
                "sequences": [
                    "data/fr1_desk",
                    {"path": "/abs/fr2_xyz", "name": "xyz", "overrides": ["fuse.voxel_size=0.02"]},
                ],
            },
            sort_keys=False,
        )
    )
    spec = load_spec(tmp_path / "spec.yaml")
    assert [s.name for s in spec.sequences] == ["fr1_desk", "xyz"]
    assert spec.sequences[0].path == tmp_path / "data" / "fr1_desk"
    assert spec.sequences[1].path == Path("/abs/fr2_xyz")
    assert spec.config_files == (tmp_path / "cpu.yaml",)
    assert spec.overrides == ("register.method=sift", "export.plot=false")
    files, overrides = spec.sequence_config(spec.sequences[1])
    assert files == (tmp_path / "cpu.yaml",)
    assert overrides == ("register.method=sift", "export.plot=false", "fuse.voxel_size=0.02")


def test_load_spec_glob_sorted_with_unique_names(tmp_path: Path) -> None:
    for folder in ("b/seq", "a/seq", "c/other"):
        (tmp_path / folder).mkdir(parents=True)
    spec = load_spec(str(tmp_path / "*" / "*"))
    assert [s.path for s in spec.sequences] == [tmp_path / "a/seq", tmp_path / "b/seq", tmp_path / "c/other"]
    assert [s.name for s in spec.sequences] == ["a-seq", "b-seq", "other"]


@pytest.mark.parametrize(
    ("content", "error", "match"),
    [
        ({"sequences": ["x"], "sets": {}}, ConfigError, "unknown key"),
        ({"sequences": [{"path": "x", "nmae": "y"}]}, ConfigError, "unknown key"),
        ({"sequences": []}, ConfigError, "non-empty 'sequences'"),
        ({"sequences": [{"path": "x", "name": "s"}, {"path": "y", "name": "s"}]}, ConfigError, "unique"),
        ({"sequences": [{"path": "x", "name": "../up"}]}, ConfigError, "result folder name"),
        ({"sequences": ["x"], "overrides": ["no-equals-sign"]}, ConfigError, "section.key=value"),
    ],
)
def test_load_spec_rejects_bad_specs(tmp_path: Path, content: dict, error: type, match: str) -> None:
    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump(content))
    with pytest.raises(error, match=match):
        load_spec(path)


def test_load_spec_missing_inputs(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found"):
        load_spec(tmp_path / "missing.yaml")
    with pytest.raises(InputError, match="no sequence matches"):
        load_spec(str(tmp_path / "nothing-*"))
    with pytest.raises(InputError, match="not a batch spec"):
        load_spec(tmp_path)
