"""Levelled relative-geometry descriptors: what the map's head sees of a scan.

The scan is levelled with gravity (z up, the sensor's heading kept), reduced to voxel
centroids (the *neighbours*) and to coarser voxel centroids (the *anchors*). Each anchor is
described by the relative geometry of its neighbours within ``radius``: a histogram of the
height difference dz in each ring of horizontal distance r, normalised per ring, the
per-ring occupancy, the anchor's height above the lowest neighbour nearby and the share of
neighbours below it. Only r and dz enter, so the descriptor does not change with yaw or
with the scan's position: this is the paper's constant-input first layer with its (r,
pitch) positional bias, summed over a metric neighbourhood with fixed kernels instead of a
curve window with learned ones (docs/model.md).

Cost: every (anchor, neighbour) pair within the radius is binned once. The pairs are
formed in dense blocks: anchors and neighbours are sorted along the scan's long axis, so a
block of anchors meets only the contiguous range of neighbours within ``radius`` along
that axis (an exact prune: a neighbour within r in the plane is within r along any axis),
and each pair's bin comes from one lookup in a (r^2, dz) table. The anchor and neighbour
counts are capped, which bounds time and memory per scan whatever its size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from soar.geometry.gravity import levelling_rotation
from soar.manifest_params import ManifestParams
from soar_client.voxels import voxel_means

DZ_EDGES = (0.5, 1.5, 3.0, 5.0, 8.0, 12.0)  # positive edges; mirrored: 11 bins over +-12 m
DZ_STEP = 0.125  # lookup-table resolution of dz (m)
R2_STEP = 0.25  # lookup-table resolution of r^2 (m^2)
BLOCK_PAIRS = 1 << 16  # pairs per dense block (256 kB per float32 array: stays in cache)


@dataclass(frozen=True)
class DescriptorConfig(ManifestParams):
    """How a levelled scan becomes anchors and their descriptors (stored in every manifest)."""

    KIND = "descriptor config keys"

    neighbour_voxel: float = 2.0
    anchor_voxel: float = 4.0
    radius: float = 55.0
    rings: int = 9
    low_radius: float = 30.0  # "height above the lowest neighbour" looks this far
    # The caps every map is built and served with (a manifest records its own).
    max_anchors: int = 768
    max_neighbours: int = 3072
    min_anchors: int = 8

    def __post_init__(self) -> None:
        for name in ("neighbour_voxel", "anchor_voxel", "radius", "low_radius"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v}")
        if self.rings < 1 or self.max_anchors < 1 or self.max_neighbours < 1 or self.min_anchors < 1:
            raise ValueError("rings, max_anchors, max_neighbours and min_anchors must be >= 1")

    @property
    def dz_bins(self) -> int:
        return 2 * len(DZ_EDGES) - 1

    @property
    def dim(self) -> int:
        return self.rings * self.dz_bins + self.rings + 2


@dataclass
class ScanDescriptors:
    """One scan's anchors (levelled sensor frame) and descriptors, with the levelling used."""

    anchors: np.ndarray  # (A, 3) float64, levelled frame (z up, sensor heading, sensor origin)
    features: np.ndarray  # (A, dim) float32
    levelling: np.ndarray  # (3, 3): levelled = R @ sensor
    num_neighbours: int


def voxel_centroids(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """(centroids (V, 3) float64, member counts (V,)) of the occupied voxels, in key order.

    The one guarded voxelizer (``soar_client.voxels``), which the client's preparation, scan
    gravity and refinement use too.
    """
    means, counts, _ = voxel_means(points, voxel)
    return means, counts


def _subsample(n: int, cap: int) -> np.ndarray | None:
    """A deterministic, spatially even subset of ``cap`` of ``n`` key-ordered items (None: keep all)."""
    if n <= cap:
        return None
    return np.unique(np.linspace(0, n - 1, cap).round().astype(np.int64))


@lru_cache(maxsize=8)
def _bin_table(radius: float, rings: int) -> tuple[np.ndarray, int, int]:
    """(flat table of bin = ring * dz_bins + dz_bin per (r^2, dz) cell, n_r2, n_dz).

    Pairs beyond the radius land in the trash bin ``rings * dz_bins``; one extra last entry
    catches r^2 past the table, so a pair's bin is one gather with no mask.
    """
    n_r2 = math.ceil(radius * radius / R2_STEP) + 1
    r = np.sqrt(np.arange(n_r2) * R2_STEP)
    ring = np.minimum((r / radius * rings).astype(np.int64), rings - 1)
    top = DZ_EDGES[-1]
    n_dz = round(2 * top / DZ_STEP) + 1
    dz = np.arange(n_dz) * DZ_STEP - top
    edges = np.concatenate([-np.array(DZ_EDGES[::-1]), np.array(DZ_EDGES)])
    dz_bin = np.clip(np.searchsorted(edges, dz, side="right") - 1, 0, len(edges) - 2)
    nb = len(edges) - 1
    trash = rings * nb
    table = np.where((r <= radius)[:, None], ring[:, None] * nb + dz_bin[None, :], trash)
    flat = np.append(table.reshape(-1), trash).astype(np.int32)
    flat.setflags(write=False)
    return flat, n_r2, n_dz


def ring_descriptors(anchors: np.ndarray, neighbours: np.ndarray, cfg: DescriptorConfig) -> np.ndarray:
    """(A, cfg.dim) float32 descriptors of ``anchors`` over ``neighbours`` (both levelled, (., 3)).

    Invariant to any rotation about z and any translation applied to both sets.
    """
    # Relative to the neighbours' mean in float64 first: the pair maths runs in float32, which
    # would quantise coordinates far from the origin (UTM values) to decimetres.
    origin = np.asarray(neighbours, dtype=np.float64).mean(axis=0)
    anchors = np.asarray(anchors, dtype=np.float64) - origin
    neighbours = np.asarray(neighbours, dtype=np.float64) - origin
    hist, low = _pair_histograms(anchors, neighbours, cfg)
    return _features(hist, low, cfg)


def _long_axis_order(anchors: np.ndarray, neighbours: np.ndarray):
    """Both sets sorted along the neighbours' long horizontal axis (rotation-covariant, so the exact
    prune by the radius along it does not break the invariance): (anchor keys, anchor order,
    sorted neighbour keys, sorted neighbours)."""
    centre = neighbours[:, :2].mean(axis=0)
    xy = neighbours[:, :2] - centre
    _, vecs = np.linalg.eigh(xy.T @ xy)
    axis = vecs[:, -1]
    n_key = xy @ axis
    n_order = np.argsort(n_key, kind="stable")
    a_key = (anchors[:, :2] - centre) @ axis
    return a_key, np.argsort(a_key, kind="stable"), n_key[n_order], neighbours[n_order]


def _pair_histograms(
    anchors: np.ndarray, neighbours: np.ndarray, cfg: DescriptorConfig
) -> tuple[np.ndarray, np.ndarray]:
    """(per-anchor counts (A, rings * dz_bins + 1) by table bin, the last the trash bin; height of
    each anchor above its lowest neighbour within ``low_radius``), pairs formed in dense blocks."""
    a_n, nb = len(anchors), cfg.dz_bins
    flat_table, n_r2, n_dz = _bin_table(float(cfg.radius), int(cfg.rings))
    last = len(flat_table) - 1
    width_bins = cfg.rings * nb + 1  # + the trash bin
    a_key, a_order, n_key, nbr = _long_axis_order(anchors, neighbours)
    hist = np.zeros((a_n, width_bins), dtype=np.float64)
    low = np.zeros(a_n)
    low2 = np.float32(cfg.low_radius**2)
    nx, ny, nz = (np.ascontiguousarray(nbr[:, k], dtype=np.float32) for k in range(3))
    dz_scale, dz_off, top = np.float32(1.0 / DZ_STEP), np.float32(n_dz // 2 + 0.5), np.float32(DZ_EDGES[-1])
    r2_scale = np.float32(1.0 / R2_STEP)
    i = 0
    while i < a_n:
        lo = int(np.searchsorted(n_key, a_key[a_order[i]] - cfg.radius, side="left"))
        width = max(1, int(np.searchsorted(n_key, a_key[a_order[i]] + cfg.radius, side="right")) - lo)
        step = max(1, min(a_n - i, BLOCK_PAIRS // width))
        rows = a_order[i : i + step]
        hi = max(int(np.searchsorted(n_key, a_key[rows[-1]] + cfg.radius, side="right")), lo + 1)
        a = anchors[rows].astype(np.float32)
        dx = nx[None, lo:hi] - a[:, 0:1]
        r2 = np.multiply(dx, dx, out=dx)
        dy = ny[None, lo:hi] - a[:, 1:2]
        r2 += np.multiply(dy, dy, out=dy)
        dz = nz[None, lo:hi] - a[:, 2:3]
        # Lowest neighbour within low_radius, before dz is turned into its table index.
        low[rows] = -np.where(r2 < low2, dz, np.float32(np.inf)).min(axis=1)
        np.clip(dz, -top, top, out=dz)
        dz *= dz_scale
        dz += dz_off
        r2 *= r2_scale
        r2 += np.float32(0.5)
        np.minimum(r2, np.float32(n_r2), out=r2)
        idx = r2.astype(np.int32)
        idx *= n_dz
        idx += dz.astype(np.int32)
        np.minimum(idx, last, out=idx)
        b = flat_table[idx]
        b += (np.arange(len(rows), dtype=np.int32) * width_bins)[:, None]
        hist[rows] = np.bincount(b.reshape(-1), minlength=len(rows) * width_bins).reshape(len(rows), -1)
        i += step
    return hist, low


def _features(hist: np.ndarray, low: np.ndarray, cfg: DescriptorConfig) -> np.ndarray:
    """Pair counts -> the descriptor: per-ring dz shape, ring occupancy, height, share below."""
    a_n, nb = len(hist), cfg.dz_bins
    hist = hist[:, : cfg.rings * nb].reshape(a_n, cfg.rings, nb)
    ring_counts = hist.sum(axis=2)
    shape = hist / np.maximum(ring_counts, 1.0)[:, :, None]
    # Occupancy per ring relative to the ring's area in neighbour voxels, log-compressed.
    edges = np.linspace(0, cfg.radius, cfg.rings + 1)
    area = math.pi * (edges[1:] ** 2 - edges[:-1] ** 2) / cfg.neighbour_voxel**2
    occupancy = np.log1p(ring_counts / area[None, :] * 4.0)
    height = np.log1p(np.clip(np.nan_to_num(low, posinf=0.0, neginf=0.0), 0.0, None) / 2.0)
    near = np.maximum(ring_counts.sum(axis=1), 1.0)
    share_below = hist[:, :, : nb // 2].sum(axis=(1, 2)) / near
    out = np.concatenate([shape.reshape(a_n, -1), occupancy, height[:, None], share_below[:, None]], axis=1)
    return out.astype(np.float32)


def level(points: np.ndarray, down: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(levelled points float64, R) with levelled = R @ sensor; no gravity: the sensor's own axes."""
    r = np.eye(3) if down is None else levelling_rotation(down)
    return np.asarray(points, dtype=np.float64) @ r.T, r


def describe_levelled(levelled: np.ndarray, cfg: DescriptorConfig) -> tuple[np.ndarray, np.ndarray, int]:
    """Levelled points -> (anchors (A, 3), descriptors (A, dim), neighbour count)."""
    nbr, _ = voxel_centroids(levelled, cfg.neighbour_voxel)
    keep = _subsample(len(nbr), cfg.max_neighbours)
    if keep is not None:
        nbr = nbr[keep]
    anchors, _ = voxel_centroids(nbr, cfg.anchor_voxel)
    keep = _subsample(len(anchors), cfg.max_anchors)
    if keep is not None:
        anchors = anchors[keep]
    if len(anchors) < cfg.min_anchors:
        raise ValueError(
            f"the scan gives {len(anchors)} anchors at {cfg.anchor_voxel} m; "
            f"at least {cfg.min_anchors} needed"
        )
    return anchors, ring_descriptors(anchors, nbr, cfg), len(nbr)


def describe(points: np.ndarray, down: np.ndarray | None, cfg: DescriptorConfig) -> ScanDescriptors:
    """Scan (sensor frame) + gravity direction -> anchors and their descriptors.

    The one descriptor step of training, evaluation and serving. Raises ValueError when the scan
    leaves fewer than ``cfg.min_anchors`` anchors.
    """
    levelled, r = level(points, down)
    anchors, features, n_nbr = describe_levelled(levelled, cfg)
    return ScanDescriptors(anchors, features, r, n_nbr)
