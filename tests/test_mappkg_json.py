"""json_safe: strict JSON for manifests and reports, numpy values included."""

from __future__ import annotations

import json
import math

import numpy as np

from soar.mappkg import json_safe


def test_numpy_nan_and_inf_become_null() -> None:
    obj = {
        "f32": np.float32("nan"),
        "f64": np.float64("inf"),
        "py": -math.inf,
        "ok32": np.float32(0.5),
        "int": np.int64(3),
        "flag": np.bool_(True),
        "arr": np.array([1.0, np.nan, np.inf], dtype=np.float32),
        "nested": [(np.float32("-inf"), {"m": np.ones((2, 2))})],
    }
    out = json.loads(json.dumps(json_safe(obj), allow_nan=False))
    assert out == {
        "f32": None,
        "f64": None,
        "py": None,
        "ok32": 0.5,
        "int": 3,
        "flag": True,
        "arr": [1.0, None, None],
        "nested": [[None, {"m": [[1.0, 1.0], [1.0, 1.0]]}]],
    }


def test_plain_values_pass_unchanged() -> None:
    obj = {"a": 1, "b": "x", "c": None, "d": [1.5, 2]}
    assert json_safe(obj) == obj
