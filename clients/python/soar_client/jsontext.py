"""Strict JSON of results: the one conversion the client's --json output and the model's
manifests, reports and benchmarks share."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np


def json_safe(obj: Any) -> Any:
    """NaN and infinity (e.g. the median error of a sequence with no solved frame) -> null,
    recursively, so the JSON is strict. numpy scalars become Python numbers and numpy arrays
    nested lists first, so ``np.float32("nan")`` is caught too (it is no ``float``)."""
    if isinstance(obj, np.ndarray):
        obj = obj.tolist()
    elif isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


def json_text(obj: Any, indent: int | None = None) -> str:
    """JSON that any parser reads: a value that is not a finite number is null, not Python's
    bare NaN, which JSON has no word for (Node's JSON.parse refuses it)."""
    return json.dumps(json_safe(obj), indent=indent, allow_nan=False)
