"""Which topics of an MCAP recording hold the colour images, the depth images and the calibration.

Topics are chosen by message type: exactly one colour and one depth topic (mono8 colour only where no
true-colour topic exists), and the calibration topic beside the colour topic (same namespace) when there
are several; anything ambiguous is an InputError listing the candidates and naming the option that picks.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from recon.errors import InputError
from recon.io.readers.intrinsics import INTRINSICS_HINT, PRESETS, intrinsics_from_matrix
from recon.types import Intrinsics

if TYPE_CHECKING:
    from recon.io.mcap.index import McapIndex, TopicInfo

logger = logging.getLogger(__name__)

_DISTORTION_MODELS = ("plumb_bob", "rational_polynomial", "")


def choose_image_topic(index: McapIndex, role: str, requested: str, path: Path) -> TopicInfo:
    """The ``TopicInfo`` of the colour or depth (``role``) topic: ``requested``, or the only candidate."""
    from recon.io.mcap.messages import COMPRESSED, RAW

    what = "colour" if role == "color" else "depth"
    option = f"{role}_topic"
    images = [t for t in index.topics if t.kind in (RAW, COMPRESSED)]
    if requested:
        return _requested_image(index, images, role, requested, path)
    if not images:
        listed = ", ".join(t.describe() for t in index.topics) or "none"
        raise InputError(path, f"no image topics (Image, CompressedImage, RawImage messages); topics: {listed}")
    candidates = [t for t in images if t.usable and t.role == role]
    if role == "color" and len(candidates) > 1:
        candidates = [t for t in candidates if t.detail.lower() != "mono8"] or candidates
    if len(candidates) == 1:
        return candidates[0]
    if not candidates:
        unusable = [f"{t.name}: {t.problem or 'no messages'}" for t in images if not t.usable]
        found = "; ".join(unusable) if unusable else ", ".join(t.describe() for t in images)
        raise InputError(path, f"no {what} image topic that recon can read ({found})")
    listed = ", ".join(t.describe() for t in candidates)
    raise InputError(path, f"several {what} image topics: {listed}; choose one with --set input.{option}=TOPIC")


def _requested_image(index: McapIndex, images: list[TopicInfo], role: str, requested: str, path: Path) -> TopicInfo:
    topic = index.topic(requested)
    if topic is None:
        listed = ", ".join(t.name for t in images) or "none"
        raise InputError(path, f"no topic {requested!r} (image topics: {listed})")
    if topic not in images:
        raise InputError(path, f"topic {requested} holds {topic.schema_name or 'schemaless'} messages, not images")
    if not topic.usable:
        raise InputError(path, f"topic {requested}: no readable image ({topic.problem or 'no messages'})")
    if topic.role != role:
        other = "depth" if topic.role == "depth" else "colour"
        raise InputError(path, f"topic {requested} holds {other} images ({topic.detail}), not {role}")
    return topic


def choose_calibration_topic(index: McapIndex, requested: str, color: TopicInfo, path: Path) -> TopicInfo | None:
    """The calibration ``TopicInfo`` for the colour topic, or None when the recording has none."""
    from recon.io.mcap.messages import CALIBRATION

    calibrations = [t for t in index.topics if t.kind == CALIBRATION]
    if requested:
        topic = index.topic(requested)
        if topic is None or topic.kind != CALIBRATION:
            listed = ", ".join(t.name for t in calibrations) or "none"
            raise InputError(path, f"{requested!r} is not a camera info topic (camera info topics: {listed})")
        if topic.calibration is None:
            raise InputError(path, f"camera info topic {requested}: no readable message ({topic.problem or 'empty'})")
        return topic
    usable = [t for t in calibrations if t.calibration is not None]
    if len(usable) <= 1:
        return usable[0] if usable else None
    beside = [t for t in usable if _namespace(t.name) == _namespace(color.name)]
    if len(beside) == 1:
        return beside[0]
    listed = ", ".join(t.name for t in usable)
    raise InputError(path, f"several camera info topics: {listed}; choose one with --set input.camera_info_topic=TOPIC")


def _namespace(topic: str) -> str:
    """``/camera/color`` for ``/camera/color/image_raw``, ``.../image_raw/compressed`` and ``.../camera_info``."""
    parts = [p for p in topic.split("/") if p]
    while parts and parts[-1] in ("compressed", "compressedDepth", "theora", "zstd"):
        parts.pop()
    return "/".join(parts[:-1])


def recorded_intrinsics(topic: TopicInfo | None, size: tuple[int, int], path: Path) -> Intrinsics | None:
    """Intrinsics from a calibration topic's first message; None without a topic."""
    if topic is None:
        return None
    calibration = topic.calibration
    K = np.asarray(calibration["K"], dtype=np.float64).reshape(3, 3)
    if not K.any():
        hint = INTRINSICS_HINT.format(presets=", ".join(PRESETS))
        raise InputError(path, f"{topic.name}: the camera matrix K is all zeros (an uncalibrated camera); {hint}")
    width, height = calibration["width"] or size[0], calibration["height"] or size[1]
    pinhole = intrinsics_from_matrix(K, (width, height), path)
    D = tuple(float(d) for d in calibration["D"])
    if not any(D):
        return pinhole
    if calibration["model"] not in _DISTORTION_MODELS:
        logger.warning("%s: distortion model %r is not OpenCV's; ignored", topic.name, calibration["model"])
        return pinhole
    return Intrinsics(pinhole.fx, pinhole.fy, pinhole.cx, pinhole.cy, pinhole.width, pinhole.height, D)
