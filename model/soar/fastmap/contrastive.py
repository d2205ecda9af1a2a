"""Encoder pretraining by correspondence: features of one place must match across scans.

The regression objective (one head per pretraining scene) did not move the encoder in a CPU
budget: an L1 on scene coordinates first learns each scene's mean, and the features' only
gradient is through heads that are themselves still near it. A contrastive objective gives
every coarse point of a pair of overlapping scans a direct signal: its feature must be
nearest to the feature of the same world place in the other scan (InfoNCE over all the
other scan's points), which is exactly the property a per-map head needs to tell places
apart. Both scans are augmented independently (yaw, dropout, jitter), so the features
also learn to ignore heading and sampling.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class PairOptions:
    max_pair_distance: float = 25.0  # sensor positions of a pair at most this far apart (m)
    # a positive: coarse points whose world positions lie this close (m). Coarse points are
    # voxel means, which two scans of one voxel sample differently: a fraction of the voxel
    match_radius: float = 2.0
    exclusion_radius: float = 6.0  # points this close to the anchor but not its match are no negatives
    anchors: int = 1024  # positives sampled per pair
    temperature: float = 0.07


def pair_table(poses: np.ndarray, max_distance: float) -> list[np.ndarray]:
    """For each frame, the other frames whose sensor lies within ``max_distance``."""
    p = poses[:, :3, 3]
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    return [np.flatnonzero(row <= max_distance) for row in d]


def match_points(wa: np.ndarray, wb: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """(indices in a, indices in b) of mutual nearest neighbours in world space within ``radius``."""
    d = torch.cdist(torch.from_numpy(wa), torch.from_numpy(wb))  # a few thousand squared: cheap
    nearest_b, ib = d.min(1)
    ia = d.argmin(0).numpy()
    a = np.flatnonzero(nearest_b.numpy() <= radius)
    b = ib.numpy()[a]
    mutual = ia[b] == a
    return a[mutual], b[mutual]


def info_nce(
    fa: torch.Tensor,
    fb: torch.Tensor,
    wa: np.ndarray,
    wb: np.ndarray,
    opts: PairOptions,
    rng: np.random.Generator,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Symmetric InfoNCE of matched coarse points; returns (loss, stats) or a zero loss without matches."""
    a, b = match_points(wa, wb, opts.match_radius)
    if len(a) < 8:
        return fa.sum() * 0.0, {"matches": float(len(a)), "top1": float("nan")}
    if len(a) > opts.anchors:
        pick = rng.choice(len(a), opts.anchors, replace=False)
        a, b = a[pick], b[pick]
    za, zb = F.normalize(fa, dim=-1), F.normalize(fb, dim=-1)
    ta, tb = torch.from_numpy(a), torch.from_numpy(b)
    # near neighbours of the true match are the same place at the coarse voxel's scale:
    # pushing them away would teach the features noise, so they are masked out
    near_ab = torch.from_numpy(np.linalg.norm(wa[a][:, None] - wb[None], axis=-1) < opts.exclusion_radius)
    near_ba = torch.from_numpy(np.linalg.norm(wb[b][:, None] - wa[None], axis=-1) < opts.exclusion_radius)
    rows = torch.arange(len(a))
    near_ab[rows, tb] = False
    near_ba[rows, ta] = False
    logits_ab = (za[ta] @ zb.T / opts.temperature).masked_fill(near_ab, float("-inf"))
    logits_ba = (zb[tb] @ za.T / opts.temperature).masked_fill(near_ba, float("-inf"))
    loss = 0.5 * (F.cross_entropy(logits_ab, tb) + F.cross_entropy(logits_ba, ta))
    top1 = float((logits_ab.argmax(1) == tb).float().mean())
    return loss, {"matches": float(len(a)), "top1": top1}
