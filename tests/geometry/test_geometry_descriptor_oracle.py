"""The blocked, pruned, table-driven descriptor code against a naive all-pairs oracle.

The oracle is the definition written out pair by pair in float64: dz is first rounded to the
table's 0.125 m grid and r^2 to its 0.25 m^2 grid (so the middle dz bin is [-0.5625, 0.4375)
in raw metres), then binned by ring of r and by the dz edges; histograms are normalised per
ring; occupancy, height above the lowest neighbour within ``low_radius`` and the share below
follow. The fast code sorts along the scan's long axis, forms pairs in dense blocks and
prunes by the radius: any slip there shows here.
"""

from __future__ import annotations

import math

import numpy as np

from soar.data.samples import synthetic_scan
from soar.geometry.descriptors import (
    DZ_EDGES,
    DZ_STEP,
    R2_STEP,
    DescriptorConfig,
    ring_descriptors,
    voxel_centroids,
)


def naive_descriptors(anchors: np.ndarray, neighbours: np.ndarray, cfg: DescriptorConfig) -> np.ndarray:
    edges = np.concatenate([-np.array(DZ_EDGES[::-1]), np.array(DZ_EDGES)])
    nb, top = len(edges) - 1, DZ_EDGES[-1]
    out = []
    for a in anchors:
        d = neighbours - a
        r2 = d[:, 0] ** 2 + d[:, 1] ** 2
        r2_q = np.floor(r2 / R2_STEP + 0.5) * R2_STEP
        dz_q = np.floor(np.clip(d[:, 2], -top, top) / DZ_STEP + 0.5) * DZ_STEP
        r_q = np.sqrt(r2_q)
        inside = r_q <= cfg.radius
        ring = np.minimum((r_q / cfg.radius * cfg.rings).astype(int), cfg.rings - 1)
        dz_bin = np.clip(np.searchsorted(edges, dz_q, side="right") - 1, 0, nb - 1)
        hist = np.zeros((cfg.rings, nb))
        np.add.at(hist, (ring[inside], dz_bin[inside]), 1.0)
        counts = hist.sum(axis=1)
        shape = hist / np.maximum(counts, 1.0)[:, None]
        ring_edges = np.linspace(0, cfg.radius, cfg.rings + 1)
        area = math.pi * (ring_edges[1:] ** 2 - ring_edges[:-1] ** 2) / cfg.neighbour_voxel**2
        occupancy = np.log1p(counts / area * 4.0)
        near = d[r2 < cfg.low_radius**2, 2]
        height = math.log1p(max(-near.min(), 0.0) / 2.0) if len(near) else 0.0
        below = hist[:, : nb // 2].sum() / max(counts.sum(), 1.0)
        out.append(np.concatenate([shape.reshape(-1), occupancy, [height, below]]))
    return np.array(out)


def test_blocked_descriptors_match_the_naive_all_pairs_definition() -> None:
    cfg = DescriptorConfig()
    pts = synthetic_scan(6000, 4).astype(np.float64)
    nbr, _ = voxel_centroids(pts, cfg.neighbour_voxel)
    anchors, _ = voxel_centroids(nbr, cfg.anchor_voxel)
    fast = ring_descriptors(anchors, nbr, cfg).astype(np.float64)
    slow = naive_descriptors(anchors, nbr, cfg)
    assert fast.shape == slow.shape == (len(anchors), cfg.dim)
    # The fast code does the pair maths in float32: a pair on a bin edge may fall the other way.
    # Each such pair moves 1/ring-count of a histogram entry; whole rows must otherwise agree.
    close = np.isclose(fast, slow, atol=1e-4)
    assert close.mean() > 0.995, f"{(~close).sum()} of {close.size} entries differ"
    rows = np.abs(fast - slow).max(axis=1)
    assert np.median(rows) < 1e-5 and rows.max() < 0.05
