"""The on-disk cache of MCAP indexes: where an index is kept, and whether a kept one still holds.

Cache: ``<recording>.parent/.recon-index/<name>.index.npz``, else (not writable) ``~/.cache/recon`` (or
``$XDG_CACHE_HOME/recon``), or the ``index_dir`` the caller names. A cached index is used only while every
file of the recording has the size and modification time it had when indexed (``fingerprint``).
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import logging
import os
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from recon.io.formats.atomic import atomic_write_bytes
from recon.io.mcap.index import McapIndex, TopicInfo, build_index, fingerprint

logger = logging.getLogger(__name__)

INDEX_VERSION = 1


def index_locations(recording: Path, index_dir: str | os.PathLike | None = None) -> list[Path]:
    """Where the index of ``recording`` is looked for, in order (and written, first writable one)."""
    recording = Path(recording).resolve()
    digest = hashlib.sha1(str(recording).encode()).hexdigest()[:12]
    hashed = f"{recording.name}-{digest}.index.npz"
    if index_dir:
        return [Path(index_dir).expanduser() / hashed]
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "recon"
    return [recording.parent / ".recon-index" / f"{recording.name}.index.npz", cache / hashed]


def load_or_build(
    recording: Path, files: list[Path], index_dir: str | os.PathLike | None = None
) -> tuple[McapIndex, Path | None]:
    """The index of ``files`` (one recording): from the cache when still valid, else built and cached.

    Returns (index, the cache file used or written; None when none could be written).
    """
    current = fingerprint(files)
    locations = index_locations(recording, index_dir)
    for location in locations:
        cached = load_index(location, current)
        if cached is not None:
            logger.debug("%s: using the index %s", recording, location)
            return cached, location
    logger.info("%s: indexing (once; cached for the next open)", recording)
    index = build_index(files, current)
    for location in locations:
        try:
            location.parent.mkdir(parents=True, exist_ok=True)
            save_index(index, location)
        except OSError as exc:
            logger.debug("cannot write the index to %s: %s", location, exc)
            continue
        return index, location
    logger.warning("%s: could not cache the index (tried %s)", recording, ", ".join(map(str, locations)))
    return index, None


def save_index(index: McapIndex, path: Path) -> None:
    """Write ``index`` to ``path`` (.npz) atomically."""
    meta = {
        "version": INDEX_VERSION,
        "files": index.files,
        "topics": [_topic_json(t) for t in index.topics],
        "frames": index.frames,
        "metadata": index.metadata,
    }
    arrays = {f"msg_{k}": v for k, v in index.messages.items()}
    arrays.update({f"tf_{k}": v for k, v in index.transforms.items()})
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode("utf-8"), dtype=np.uint8)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write_bytes(path, buffer.getvalue())


def load_index(path: Path, current: list[dict[str, Any]]) -> McapIndex | None:
    """The index cached at ``path`` if it exists, is readable, of this version and matches ``current``."""
    if not Path(path).is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(bytes(data["meta"]).decode("utf-8"))
            if meta.get("version") != INDEX_VERSION or meta.get("files") != current:
                logger.debug("%s: stale index (the recording changed)", path)
                return None
            messages = {k[4:]: data[k] for k in data.files if k.startswith("msg_")}
            transforms = {k[3:]: data[k] for k in data.files if k.startswith("tf_")}
    except Exception as exc:  # a damaged cache file of any kind: rebuild it
        logger.debug("%s: unreadable index (%s); rebuilding", path, exc)
        return None
    topics = [_topic_from_json(t) for t in meta["topics"]]
    return McapIndex(meta["files"], topics, messages, meta["frames"], transforms, meta["metadata"])


def _topic_json(topic: TopicInfo) -> dict[str, Any]:
    out = asdict(topic)
    out["schema_data"] = base64.b64encode(topic.schema_data).decode("ascii")
    return out


def _topic_from_json(values: dict[str, Any]) -> TopicInfo:
    values = dict(values)
    values["schema_data"] = base64.b64decode(values["schema_data"])
    return TopicInfo(**values)
