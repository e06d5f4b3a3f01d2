"""The batch spec: which sequences a batch runs, their result folder names and their config.

A YAML file listing sequences (``load_spec``), or a glob of sequence paths; each sequence's config is the
batch's config files and overrides, then its own.
"""

from __future__ import annotations

import glob
import json
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from recon.batch.summary import SUMMARY_NAMES
from recon.errors import ConfigError, InputError

__all__ = ["BatchSpec", "SequenceSpec", "load_spec"]

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_SPEC_KEYS = {"config", "overrides", "sequences"}
_SEQUENCE_KEYS = {"path", "name", "config", "overrides"}


@dataclass(frozen=True)
class SequenceSpec:
    """One sequence of a batch: where it is, its result folder's name, and its own config on top of the batch's."""

    path: Path
    name: str
    config_files: tuple[Path, ...] = ()
    """YAML config files applied after the batch's files."""
    overrides: tuple[str, ...] = ()
    """``section.key=value`` overrides applied after the batch's overrides."""


@dataclass(frozen=True)
class BatchSpec:
    """The sequences of a batch and the config every one of them starts from."""

    sequences: tuple[SequenceSpec, ...]
    config_files: tuple[Path, ...] = ()
    overrides: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        names = [s.name for s in self.sequences]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ConfigError(f"batch spec: sequence names must be unique, repeated: {', '.join(duplicates)}")
        for name in names:
            _check_name(name)

    @classmethod
    def from_paths(
        cls, paths: list[str | Path], config_files: tuple[Path, ...] = (), overrides: tuple[str, ...] = ()
    ) -> BatchSpec:
        """Sequences named after their folders (or files, without suffix), made unique with parent folders."""
        paths = [Path(p) for p in paths]
        names = _unique_names(paths)
        return cls(tuple(SequenceSpec(p, n) for p, n in zip(paths, names, strict=True)), config_files, overrides)

    def sequence_config(self, sequence: SequenceSpec) -> tuple[tuple[Path, ...], tuple[str, ...]]:
        """Config files and overrides of one sequence: the batch's, then the sequence's own."""
        return self.config_files + sequence.config_files, self.overrides + sequence.overrides


def load_spec(path_or_glob: str | Path) -> BatchSpec:
    """A ``BatchSpec`` from a YAML file (``.yaml`` / ``.yml``) or a glob of sequence paths.

    YAML layout (paths relative to the YAML file's folder; unknown keys are an error)::

        config: [cpu.yaml]              # optional: config files for every sequence
        overrides: {train.steps: 0}     # optional: overrides for every sequence (mapping or list of k=v)
        sequences:
          - data/fr1_desk               # a bare path: named after its folder
          - path: data/fr2_xyz
            name: xyz                   # optional: the result folder OUT/<name>/
            overrides: [fuse.voxel_size=0.02]

    A glob (``data/*/``, ``runs/**/*.mcap``) gives one sequence per match, sorted, named after the match.
    Raises ConfigError for a malformed spec, InputError for a missing file or a glob matching nothing.
    """
    text = str(path_or_glob)
    path = Path(path_or_glob)
    if path.suffix.lower() in (".yaml", ".yml"):
        if not path.is_file():
            raise InputError(path, "batch spec not found")
        return _spec_from_yaml(path)
    if glob.has_magic(text):
        matches = sorted(glob.glob(text, recursive=True))
        if not matches:
            raise InputError(text, "no sequence matches this glob")
        return BatchSpec.from_paths([Path(m) for m in matches])
    raise InputError(path, "not a batch spec: give a .yaml file listing sequences or a glob such as 'DIR/*'")


def _spec_from_yaml(path: Path) -> BatchSpec:
    import yaml

    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc.__class__.__name__})") from None
    if not isinstance(data, Mapping) or not isinstance(data.get("sequences"), list) or not data["sequences"]:
        raise ConfigError(f"{path}: expected a mapping with a non-empty 'sequences' list")
    _check_keys(data, _SPEC_KEYS, str(path))
    base = path.parent
    entries = [_sequence_entry(item, base, f"{path}: sequences[{i}]") for i, item in enumerate(data["sequences"])]
    names = _unique_names([p for p, _, _, _ in entries])
    sequences = tuple(
        SequenceSpec(p, name or default, files, overrides)
        for (p, name, files, overrides), default in zip(entries, names, strict=True)
    )
    return BatchSpec(
        sequences,
        _config_files(data.get("config"), base, f"{path}: config"),
        _overrides(data.get("overrides"), f"{path}: overrides"),
    )


def _sequence_entry(item: Any, base: Path, where: str) -> tuple[Path, str | None, tuple[Path, ...], tuple[str, ...]]:
    if isinstance(item, str):
        item = {"path": item}
    if not isinstance(item, Mapping) or not isinstance(item.get("path"), str):
        raise ConfigError(f"{where}: expected a path or a mapping with 'path'")
    _check_keys(item, _SEQUENCE_KEYS, where)
    name = item.get("name")
    if name is not None and not isinstance(name, str):
        raise ConfigError(f"{where}: name must be a string")
    return (
        _resolve(item["path"], base),
        name,
        _config_files(item.get("config"), base, f"{where}: config"),
        _overrides(item.get("overrides"), f"{where}: overrides"),
    )


def _check_keys(data: Mapping, allowed: set[str], where: str) -> None:
    unknown = sorted(set(map(str, data)) - allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)} (allowed: {', '.join(sorted(allowed))})")


def _config_files(value: Any, base: Path, where: str) -> tuple[Path, ...]:
    if value is None:
        return ()
    items = [value] if isinstance(value, str) else value
    if not isinstance(items, list) or not all(isinstance(v, str) for v in items):
        raise ConfigError(f"{where}: expected a file name or a list of them")
    return tuple(_resolve(v, base) for v in items)


def _overrides(value: Any, where: str) -> tuple[str, ...]:
    """``section.key=value`` strings from a list of them or a (nested) mapping."""
    if value is None:
        return ()
    if isinstance(value, Mapping):
        return tuple(f"{key}={_yaml_value(v)}" for key, v in _flatten(value))
    if isinstance(value, list) and all(isinstance(v, str) and "=" in v for v in value):
        return tuple(value)
    raise ConfigError(f"{where}: expected a mapping or a list of section.key=value")


def _flatten(mapping: Mapping, prefix: str = "") -> Iterator[tuple[str, Any]]:
    for key, value in mapping.items():
        if isinstance(value, Mapping):
            yield from _flatten(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def _yaml_value(value: Any) -> str:
    """A scalar as it reads in a dotlist (``True`` -> ``true``, lists as flow YAML)."""
    return json.dumps(value) if isinstance(value, bool | list | type(None)) else str(value)


def _resolve(text: str, base: Path) -> Path:
    path = Path(text).expanduser()
    return path if path.is_absolute() else base / path


def _check_name(name: str) -> None:
    if not _NAME_RE.match(name) or name in SUMMARY_NAMES:
        raise ConfigError(f"batch spec: {name!r} is not a usable result folder name (letters, digits, . _ -)")


def _unique_names(paths: list[Path]) -> list[str]:
    """Folder (or file stem) names, with parent folders prefixed where two would clash."""
    parts = [_safe_parts(p) for p in paths]
    depth = [1] * len(paths)
    while True:
        names = ["-".join(p[-d:]) for p, d in zip(parts, depth, strict=True)]
        clashes = {n for n in names if names.count(n) > 1}
        grow = [i for i, n in enumerate(names) if n in clashes and depth[i] < len(parts[i])]
        if not grow:
            return names
        for i in grow:
            depth[i] += 1


def _safe_parts(path: Path) -> list[str]:
    resolved = path.expanduser().resolve()
    parts = [*resolved.parent.parts[1:], resolved.stem if resolved.is_file() else resolved.name]
    return [re.sub(r"[^A-Za-z0-9._-]+", "_", p).lstrip("._-") or "seq" for p in parts]
