"""JSON files with numpy values (recon.io.formats.json): conversion, non-finite floats, atomic writes."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from recon.io.formats.json import read_json, write_json


def test_json_round_trip_with_numpy_values(tmp_path: Path) -> None:
    data = {
        "int": np.int64(3),
        "float": np.float32(1.5),
        "bool": np.bool_(True),
        "matrix": np.arange(6, dtype=np.float64).reshape(2, 3),
        "ids": np.array([1, 2, 3], dtype=np.int32),
        "nested": [{"path": Path("a/b.png"), "pair": (1, 2)}],
        "nan": float("nan"),
        "inf": np.float64(np.inf),
        "text": "ünïcode <ok>",
        5: "int key",
    }
    path = write_json(tmp_path / "report.json", data)
    loaded = read_json(path)
    assert loaded == json.loads(path.read_text())
    assert loaded["int"] == 3 and isinstance(loaded["int"], int)
    assert loaded["float"] == 1.5 and loaded["bool"] is True
    assert loaded["matrix"] == [[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]]
    assert loaded["ids"] == [1, 2, 3]
    assert loaded["nested"] == [{"path": "a/b.png", "pair": [1, 2]}]
    assert loaded["nan"] is None and loaded["inf"] is None
    assert loaded["text"] == "ünïcode <ok>" and loaded["5"] == "int key"
    assert not any(math.isnan(v) for v in loaded["matrix"][0])
    with pytest.raises(TypeError):
        write_json(tmp_path / "bad.json", {"x": object()})
    assert sorted(os.listdir(tmp_path)) == ["report.json"]
