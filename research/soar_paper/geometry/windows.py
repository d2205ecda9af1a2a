"""Sliding windows along a serialization order and their local geometric tokens.

Window i holds the items at sorted positions i-k .. i+k. Near the ends of the sequence the
window is truncated (paper, Algorithm 1): the missing slots get a zero mask and zero tokens,
so the network sees exactly the same padded layout it builds from shifted slices.
"""

from __future__ import annotations

import numpy as np

TOKEN_NAMES = ("r", "theta", "dz")


def window_mask(n: int, k: int) -> np.ndarray:
    """(n, 2k+1) float32: 1 where slot d (offset d-k) falls inside the sequence."""
    pos = np.arange(n)[:, None] + np.arange(-k, k + 1)[None, :]
    return ((pos >= 0) & (pos < n)).astype(np.float32)


def window_tokens(sorted_xyz: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Tokens of each window slot seen from the window's centre, in sorted order.

    Returns (tokens (n, 2k+1, 3) float32 with r = horizontal distance, theta = pitch angle
    atan2(dz, r) (paper, Definition 1) and dz = height difference; mask (n, 2k+1) float32).
    All three depend only on differences of positions and not on yaw (r, theta, dz) or
    altitude, the invariance the encoder relies on.
    """
    n = len(sorted_xyz)
    mask = window_mask(n, k)
    j = np.clip(np.arange(n)[:, None] + np.arange(-k, k + 1)[None, :], 0, max(n - 1, 0))
    d = sorted_xyz[j] - sorted_xyz[:, None, :]  # (n, W, 3)
    r = np.hypot(d[..., 0], d[..., 1])
    theta = np.arctan2(d[..., 2], r)
    tokens = np.stack([r, theta, d[..., 2]], axis=-1).astype(np.float32)
    tokens *= mask[..., None]
    return tokens, mask
