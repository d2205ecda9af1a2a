"""Least-squares rigid fits (Kabsch / Umeyama without scale), single and batched, in float64."""

from __future__ import annotations

import numpy as np


def kabsch_batch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid fits of B point sets: src, dst (B, K, 3) -> R (B, 3, 3), t (B, 3) with dst ~ R src + t."""
    mu_s = src.mean(axis=1)  # (B, 3)
    mu_d = dst.mean(axis=1)
    h = np.einsum("bki,bkj->bij", src - mu_s[:, None], dst - mu_d[:, None])  # (B, 3, 3) cross-covariance
    u, _, vt = np.linalg.svd(h)
    # Reflection guard: flip the axis of the smallest singular value when det(V U^T) < 0.
    d = np.sign(np.linalg.det(np.einsum("bji,bkj->bik", vt, u)))
    d[d == 0] = 1.0
    vt = vt.copy()
    vt[:, 2, :] *= d[:, None]
    r = np.einsum("bji,bkj->bik", vt, u)  # V diag(1, 1, d) U^T
    t = mu_d - np.einsum("bij,bj->bi", r, mu_s)
    return r, t


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Least-squares rigid transform (4, 4) mapping src (K, 3) onto dst (K, 3), optional weights (K,)."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    mu_s = w @ src
    mu_d = w @ dst
    h = (src - mu_s).T @ ((dst - mu_d) * w[:, None])
    u, _, vt = np.linalg.svd(h)
    d = 1.0 if np.linalg.det(vt.T @ u.T) >= 0 else -1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    pose = np.eye(4)
    pose[:3, :3] = r
    pose[:3, 3] = mu_d - r @ mu_s
    return pose
