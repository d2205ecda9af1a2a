"""A cheap scan-like cloud (numpy only, no simulator): the warm-up query of a loaded map,
and the tracing and parity input of the network's ONNX export."""

from __future__ import annotations

import numpy as np


def synthetic_scan(n: int, seed: int) -> np.ndarray:
    """A scan-like cloud (rolling ground below the sensor plus a few boxes) for tracing and parity."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-45.0, 45.0, size=(n, 2))
    z = -55.0 + 3.0 * np.sin(xy[:, 0] / 9.0) * np.cos(xy[:, 1] / 13.0)
    boxes = rng.uniform(-35, 35, size=(6, 2))
    for bx, by in boxes:
        inside = (np.abs(xy[:, 0] - bx) < 6) & (np.abs(xy[:, 1] - by) < 4)
        z[inside] += 12.0
    z += rng.normal(0.0, 0.03, size=n)
    return np.column_stack([xy, z]).astype(np.float32)
