"""recon.stages.records: every stage result through one (arrays, JSON meta) record and back, exactly.

Each real result class is written the way the pipeline writes it (``stages/<name>.npz`` + ``stages/<name>.json``
through ``RunDir``) and read back: the same field values, the same array dtypes and shapes, NaN kept.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from recon.rundir import RunDir
from recon.stages import records
from recon.stages.loops import LoopEdge, LoopsResult
from recon.stages.optimize import OptimizeResult
from recon.stages.register import RegisterResult
from recon.train.adapt import AdaptResult
from recon.types import Edge, Mesh


def round_trip(tmp_path: Path, result: Any) -> Any:
    """``result`` saved into a run directory as the pipeline saves a stage, and loaded back."""
    arrays, meta = records.to_record(result)
    with RunDir(tmp_path / "run") as run:
        if records.stores_arrays(type(result)):
            run.save_arrays("stage", arrays)
        run.save_json("stage", meta)
        loaded = run.load_arrays("stage") if records.stores_arrays(type(result)) else {}
        return records.from_record(type(result), loaded, run.load_json("stage"))


def assert_same(a: Any, b: Any, where: str = "") -> None:
    """Equal values of the same type; arrays also of the same dtype and shape; NaN equal to NaN."""
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape, where
        np.testing.assert_array_equal(a, b, err_msg=where)
    elif dataclasses.is_dataclass(a):
        assert type(a) is type(b), where
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), where
        for k in a:
            assert_same(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, list | tuple):
        assert type(a) is type(b) and len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{k}]")
    elif isinstance(a, float) and math.isnan(a):
        assert isinstance(b, float) and math.isnan(b), where
    else:
        assert type(a) is type(b) and a == b, f"{where}: {a!r} != {b!r}"


def pose(k: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [k, 0.5 * k, -k]
    return T


def register_result(edges: int = 3) -> RegisterResult:
    rng = np.random.default_rng(0)
    kinds = ["odometry", "skip", "bridge"]
    return RegisterResult(
        keyframes=np.array([0, 5, 10, 15], dtype=np.int64),
        segment=np.array([0, 0, 0, 1], dtype=np.int64),
        initial_poses=np.stack([pose(k) for k in range(4)]),
        edges=[
            Edge(
                5 * k,
                5 * k + 5,
                pose(k),
                np.diag(rng.uniform(1, 9, size=6)),
                kinds[k % 3],
                refined=k % 2 == 0,
                confidence=0.25 * k,
                overlap=0.0 if kinds[k % 3] == "bridge" else 0.9,
                residual=float("nan") if kinds[k % 3] == "bridge" else 0.004,
            )
            for k in range(edges)
        ],
        descriptors=rng.normal(size=(4, 8)).astype(np.float32),
        frame_status=np.array([1, -1, -1, -1, -1, 1, 0, 1], dtype=np.int8),
        tracked_frames=np.array([6, 7], dtype=np.int64),
        tracked_anchor=np.array([5, 5], dtype=np.int64),
        tracked_relative=np.stack([pose(0.1), pose(0.2)]),
        failures=[{"kind": "no_depth", "frames": [6, 6], "count": 1, "reason": "too few valid depth pixels"}],
        counts={"odometry": 2, "odometry_failed": 0, "bridge": 1},
        seconds={"keyframes_and_edges": 0.5, "total": 0.75, "decodes": 12},  # decodes: an int among the floats
    )


def test_register_result_round_trips_exactly(tmp_path: Path) -> None:
    result = register_result()
    arrays, meta = records.to_record(result)
    assert arrays["edges_kind"].dtype.kind == "U" and arrays["edges_T_i_j"].shape == (3, 4, 4)
    assert arrays["edges_information"].shape == (3, 6, 6) and arrays["edges_refined"].dtype == bool
    assert set(meta) == {"failures", "counts", "seconds"}
    assert not any(a.dtype.hasobject for a in arrays.values())  # no pickles
    assert_same(result, round_trip(tmp_path, result))


def test_a_result_without_edges_round_trips(tmp_path: Path) -> None:
    result = register_result(edges=0)
    assert_same(result, round_trip(tmp_path, result))


def test_loops_result_keeps_long_reasons_and_nan(tmp_path: Path) -> None:
    reason = "overlap 0.12 < loops.min_overlap 0.30; from the motion guess: refinement rejected (fitness 0.05)"
    edges = [
        LoopEdge(0, 40, pose(1), np.eye(6) * 3, accepted=True, confidence=0.8, overlap=0.7, residual=0.01, seconds=1.5),
        LoopEdge(5, 45, np.eye(4), np.zeros((6, 6)), accepted=False, reason=reason, source="appearance"),
    ]
    result = LoopsResult(edges, candidates=7, seconds=3.25)
    loaded = round_trip(tmp_path, result)
    assert_same(result, loaded)
    assert loaded.edges[1].reason == reason and math.isnan(loaded.edges[1].overlap)
    assert_same(LoopsResult(), round_trip(tmp_path, LoopsResult()))


def test_optimize_result_round_trips(tmp_path: Path) -> None:
    frame_poses = np.stack([pose(k) for k in range(6)])
    frame_poses[5] = np.nan  # outside every segment
    result = OptimizeResult(
        keyframe_poses=frame_poses[[0, 3]],
        frame_poses=frame_poses,
        frame_segment=np.array([0, 0, 0, 0, 0, -1], dtype=np.int64),
        main_segment=0,
        loops=[{"i": 0, "j": 3, "accepted": True, "stage": "optimize", "reason": ""}],
        skip=[],
        segments=[{"segment": 0, "frames": [0, 4], "keyframes": 2, "error_final": 1.5e-3}],
        seconds=0.125,
    )
    assert_same(result, round_trip(tmp_path, result))


def test_adapt_result_is_meta_only_and_keeps_its_pairs_as_tuples(tmp_path: Path) -> None:
    result = AdaptResult(
        model_path="stages/train/model.pt",
        init="random-init",
        steps=2,
        pairs=[(0, 5), (10, 15)],
        before={"total": 1.5, "rot_err_deg_median": 2.0},
        after={"total": 1.25, "rot_err_deg_median": float("nan")},
        final_losses={"total": 1.0},
        seconds=4.0,
        adopted=False,
    )
    assert not records.stores_arrays(AdaptResult)
    arrays, meta = records.to_record(result)
    assert arrays == {} and meta == dataclasses.asdict(result)  # train.json as before
    assert_same(result, round_trip(tmp_path, result))


def test_mesh_round_trips_under_the_fuse_stage_names(tmp_path: Path) -> None:
    mesh = Mesh(np.random.default_rng(1).normal(size=(5, 3)), np.array([[0, 1, 2], [2, 3, 4]]), np.full((5, 3), 0.5))
    arrays, meta = records.to_record(mesh)
    assert sorted(arrays) == ["colors", "triangles", "vertices"] and meta == {}
    loaded = round_trip(tmp_path, mesh)
    assert isinstance(loaded, Mesh)
    for a, b in zip(mesh, loaded, strict=True):
        assert_same(a, b)
    no_colors = mesh._replace(colors=None)
    assert "colors" not in records.to_record(no_colors)[0] and round_trip(tmp_path, no_colors).colors is None


def test_what_cannot_be_stored_is_refused() -> None:
    @dataclasses.dataclass
    class Bad:
        values: np.ndarray

    with pytest.raises(TypeError, match="pickling"):
        records.to_record(Bad(np.array([{"a": 1}], dtype=object)))
    with pytest.raises(TypeError, match="not a dataclass"):
        records.to_record({"a": 1})
    with pytest.raises(KeyError, match="frame_poses"):
        records.from_record(OptimizeResult, {"keyframe_poses": np.eye(4)[None]}, {})
