"""Loop-closure candidates between keyframes: by appearance and by proximity in the current pose estimate.

- appearance: cosine similarity of one global descriptor per keyframe (``recon.descriptors``), its top-k beyond a
  minimum gap in keyframes (``loops.min_keyframe_gap``). Any (N, D) descriptor array works (e.g. pooled learned
  features).
- proximity in the current pose estimate: camera centres within a radius and optical axes within an angle, beyond
  the same gap, ranked by distance or by distance over the square root of the frame gap (``loops.proximity_rank``).

The two ranked lists are merged alternately up to ``loops.max_candidates``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from recon.config import LoopConfig
from recon.descriptors import normalize_descriptors

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class LoopCandidate:
    """A candidate loop between keyframes with frame indices i < j, and why it was proposed.

    source: ``"appearance"``, ``"proximity"`` or ``"both"``. similarity: cosine similarity of the two
    descriptors (NaN without descriptors). distance: metres between the camera centres and angle: degrees
    between the optical axes, in the current estimate (NaN without poses).
    """

    i: int
    j: int
    source: str
    similarity: float = float("nan")
    distance: float = float("nan")
    angle: float = float("nan")


def find_candidates(
    descriptors: np.ndarray | None,
    poses: np.ndarray | None,
    keyframe_ids: np.ndarray | list[int] | None,
    config: LoopConfig,
) -> list[tuple[int, int]]:
    """Loop-closure candidate pairs (i, j), i < j, as frame indices from ``keyframe_ids``.

    descriptors: (N, D) one global descriptor per keyframe (any kind; rows are L2-normalised here) or
    None to skip appearance. poses: (N, 4, 4) current ``T_world_cam`` estimate per keyframe
    (camera-to-world, metres) or None to skip proximity. keyframe_ids: (N,) frame index of each keyframe
    (None: 0 .. N-1). Pairs fewer than ``config.min_keyframe_gap`` keyframes apart are never proposed.
    Deduplicated and capped at ``candidate_budget``; see ``score_candidates`` for the details.
    """
    return [(c.i, c.j) for c in score_candidates(descriptors, poses, keyframe_ids, config)]


def score_candidates(
    descriptors: np.ndarray | None,
    poses: np.ndarray | None,
    keyframe_ids: np.ndarray | list[int] | None,
    config: LoopConfig,
) -> list[LoopCandidate]:
    """``find_candidates`` with each pair's source and scores (``LoopCandidate``), in order of rank.

    Appearance: for each keyframe, its ``appearance_top_k`` most similar keyframes beyond the gap with a
    cosine similarity of at least ``appearance_min_similarity``, ranked by similarity. Proximity: camera
    centres within ``proximity_radius`` metres and optical axes within ``proximity_max_angle_deg``,
    ranked by ``proximity_rank``. The cap takes the two ranked lists alternately, so neither source starves the other.
    """
    n = _count(descriptors, poses, keyframe_ids)
    ids = np.arange(n, dtype=np.int64) if keyframe_ids is None else np.asarray(keyframe_ids, dtype=np.int64)
    desc = normalize_descriptors(descriptors) if descriptors is not None else None
    appearance = _appearance_pairs(desc, config) if desc is not None else []
    proximity = _proximity_pairs(np.asarray(poses, dtype=np.float64), ids, config) if poses is not None else []
    ranked = _merge_alternately(appearance, proximity, candidate_budget(n, config))
    out = [_describe(a, b, source, desc, poses, ids) for a, b, source in ranked]
    logger.info(
        "loop candidates: %d (%d by appearance, %d by proximity before merging) among %d keyframes",
        len(out),
        len(appearance),
        len(proximity),
        n,
    )
    return out


def candidate_budget(n_keyframes: int, config: LoopConfig) -> int:
    """How many candidates ``n_keyframes`` keyframes get: at most ``max_candidates`` (0: no cap at all) and at most
    ``candidates_per_keyframe`` per keyframe (at least one)."""
    per = config.candidates_per_keyframe
    if config.max_candidates <= 0 or per <= 0:
        return config.max_candidates
    return min(config.max_candidates, max(1, int(np.ceil(per * n_keyframes))))


def _count(descriptors: np.ndarray | None, poses: np.ndarray | None, keyframe_ids: Any) -> int:
    """The number of keyframes N, checking that the inputs given agree on it."""
    given = {"descriptors": descriptors, "poses": poses, "keyframe_ids": keyframe_ids}
    sizes = {name: len(value) for name, value in given.items() if value is not None}
    if len(set(sizes.values())) > 1:
        raise ValueError(f"inputs disagree on the number of keyframes: {sizes}")
    return next(iter(sizes.values()), 0)


def _appearance_pairs(desc: np.ndarray, config: LoopConfig) -> list[tuple[int, int, float]]:
    """(a, b, similarity) with a < b positions into the keyframe arrays, best first.

    desc: (N, D) L2-normalised rows. Each row's top ``appearance_top_k`` similarities beyond the gap
    and above the threshold; similarity rows are computed in chunks so that memory stays O(chunk * N).
    """
    n, k = len(desc), config.appearance_top_k
    if n < 2 or k <= 0:
        return []
    best: dict[tuple[int, int], float] = {}
    chunk = max(1, 2**22 // max(n, 1))
    for start in range(0, n, chunk):
        rows = np.arange(start, min(start + chunk, n))
        sim = desc[rows] @ desc.T  # (R, N)
        sim[np.abs(rows[:, None] - np.arange(n)) < max(config.min_keyframe_gap, 1)] = -np.inf
        top = np.argpartition(-sim, k - 1, axis=1)[:, :k] if k < n else np.argsort(-sim, axis=1)
        for r, cols in zip(rows, top, strict=True):
            for c in cols:
                s = float(sim[r - start, c])
                if s >= config.appearance_min_similarity:
                    key = (min(r, c), max(r, c))
                    best[key] = max(best.get(key, -np.inf), s)
    return sorted(((a, b, s) for (a, b), s in best.items()), key=lambda t: (-t[2], t[0], t[1]))


def _proximity_pairs(poses: np.ndarray, ids: np.ndarray, config: LoopConfig) -> list[tuple[int, int, float]]:
    """(a, b, distance) with a < b positions, centres within the radius and axes within the angle, best first
    by ``config.proximity_rank`` (distance, or distance / sqrt(frame gap)).

    poses: (N, 4, 4) ``T_world_cam``; the optical axis of a camera is its rotation's third column.
    """
    if len(poses) < 2 or config.proximity_radius <= 0:
        return []
    centres, axes = poses[:, :3, 3], poses[:, :3, 2]
    pairs = cKDTree(centres).query_pairs(config.proximity_radius, output_type="ndarray")
    if len(pairs) == 0:
        return []
    a, b = pairs[:, 0], pairs[:, 1]
    cos = np.einsum("ij,ij->i", axes[a], axes[b])
    keep = (np.abs(a - b) >= config.min_keyframe_gap) & (cos >= np.cos(np.radians(config.proximity_max_angle_deg)))
    a, b = a[keep], b[keep]
    dist = np.linalg.norm(centres[a] - centres[b], axis=1)
    rank = dist if config.proximity_rank == "distance" else dist / np.sqrt(np.abs(ids[a] - ids[b]).astype(float))
    order = np.lexsort((b, a, rank))
    return [(int(a[o]), int(b[o]), float(dist[o])) for o in order]


def _merge_alternately(
    appearance: list[tuple[int, int, float]], proximity: list[tuple[int, int, float]], cap: int
) -> list[tuple[int, int, str]]:
    """Interleave two ranked pair lists without duplicates, up to ``cap`` pairs (cap <= 0: no cap)."""
    in_app = {(a, b) for a, b, _ in appearance}
    in_prox = {(a, b) for a, b, _ in proximity}
    limit = cap if cap > 0 else len(in_app | in_prox)
    out: list[tuple[int, int, str]] = []
    seen: set[tuple[int, int]] = set()
    for k in range(max(len(appearance), len(proximity))):
        for ranked in (appearance, proximity):
            if k < len(ranked) and len(out) < limit:
                key = ranked[k][:2]
                if key not in seen:
                    seen.add(key)
                    both = key in in_app and key in in_prox
                    out.append((*key, "both" if both else ("appearance" if key in in_app else "proximity")))
    return out


def _describe(
    a: int, b: int, source: str, desc: np.ndarray | None, poses: np.ndarray | None, ids: np.ndarray
) -> LoopCandidate:
    """A ``LoopCandidate`` for positions a, b: frame indices ordered i < j, with its scores."""
    if ids[a] > ids[b]:
        a, b = b, a
    similarity = float(desc[a] @ desc[b]) if desc is not None else float("nan")
    distance = angle = float("nan")
    if poses is not None:
        pa, pb = np.asarray(poses[a], dtype=np.float64), np.asarray(poses[b], dtype=np.float64)
        distance = float(np.linalg.norm(pa[:3, 3] - pb[:3, 3]))
        angle = float(np.degrees(np.arccos(np.clip(pa[:3, 2] @ pb[:3, 2], -1.0, 1.0))))
    return LoopCandidate(int(ids[a]), int(ids[b]), source, similarity, distance, angle)
