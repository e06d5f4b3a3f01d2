"""The register stage: relative poses between consecutive frames, chained into a trajectory."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from recon.pairwise.base import PairwiseMethod
from recon.types import PairResult, Sequence, Trajectory

logger = logging.getLogger(__name__)


@dataclass
class ChainResult:
    """Odometry chained from consecutive pairwise registrations.

    trajectory: ``T_world_cam`` per frame, the first frame at the identity.
    edges: the PairResult of (i, i+1) for every i, ``T_a_b`` = T_i_{i+1}.
    bridged: indices i whose pair failed and was bridged with the previous relative motion.
    """

    trajectory: Trajectory
    edges: list[PairResult]
    bridged: list[int] = field(default_factory=list)


def chain_consecutive(
    sequence: Sequence, method: PairwiseMethod, progress: Callable[[int, int], None] | None = None
) -> ChainResult:
    """Register every frame to the next and chain: ``T_world_{i+1} = T_world_i @ T_i_{i+1}``.

    A failed pair is bridged with the last successful relative motion (constant velocity) and listed
    in ``bridged``, so one bad frame never stops the sequence.
    """
    n = len(sequence)
    poses = np.repeat(np.eye(4)[None], n, axis=0)
    edges: list[PairResult] = []
    bridged: list[int] = []
    last_motion = np.eye(4)
    previous = sequence[0] if n else None
    for i in range(n - 1):
        current = sequence[i + 1]
        result = method.register(previous, current)
        if result.success:
            last_motion = result.T_a_b
        else:
            logger.warning("pair %d-%d failed (%s): bridged with constant velocity", i, i + 1, result.reason)
            bridged.append(i)
        edges.append(result)
        poses[i + 1] = poses[i] @ last_motion
        previous = current
        if progress is not None:
            progress(i + 1, n - 1)
    return ChainResult(Trajectory(sequence.timestamps, poses), edges, bridged)
