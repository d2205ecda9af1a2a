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

Cost: every (anchor, neighbour) pair within the radius is binned once, in one compiled pass
(``soar.jit``): anchors and neighbours are sorted along the scan's long axis, so an anchor
meets only the contiguous window of neighbours within ``radius`` along that axis (an exact
prune: a neighbour within r in the plane is within r along any axis), and each pair's bin
comes from two small lookups on the (r^2, dz) grids. The anchor and neighbour counts are
capped, which bounds time and memory per scan whatever its size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from soar.geometry.gravity import levelling_rotation
from soar.jit import njit
from soar.manifest_params import ManifestParams
from soar_client.voxels import voxel_means

DZ_EDGES = (0.5, 1.5, 3.0, 5.0, 8.0, 12.0)  # positive edges; mirrored: 11 bins over +-12 m
DZ_STEP = 0.125  # lookup-table resolution of dz (m)
R2_STEP = 0.25  # lookup-table resolution of r^2 (m^2)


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


def _capped(items: np.ndarray, cap: int) -> np.ndarray:
    """A deterministic, spatially even subset of at most ``cap`` of the key-ordered ``items``."""
    if len(items) <= cap:
        return items
    return items[np.unique(np.linspace(0, len(items) - 1, cap).round().astype(np.int64))]


@lru_cache(maxsize=8)
def _bin_tables(radius: float, rings: int) -> tuple[np.ndarray, np.ndarray]:
    """(ring of each r^2 grid cell, -1 beyond the radius and past the table's end; dz bin of each
    dz grid cell). A pair's bin is ring * dz_bins + dz_bin: two small lookups (48 kB and 193
    entries, in cache) rather than one in their 9 MB product, whose misses cost more than the
    rest of the pair's arithmetic."""
    n_r2 = math.ceil(radius * radius / R2_STEP) + 1
    r = np.sqrt(np.arange(n_r2) * R2_STEP)
    ring = np.where(r <= radius, np.minimum((r / radius * rings).astype(np.int64), rings - 1), -1)
    top = DZ_EDGES[-1]
    n_dz = round(2 * top / DZ_STEP) + 1
    dz = np.arange(n_dz) * DZ_STEP - top
    edges = np.concatenate([-np.array(DZ_EDGES[::-1]), np.array(DZ_EDGES)])
    dz_bin = np.clip(np.searchsorted(edges, dz, side="right") - 1, 0, len(edges) - 2)
    out = np.append(ring, -1).astype(np.int32), dz_bin.astype(np.int32)
    for t in out:
        t.setflags(write=False)
    return out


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
    """(per-anchor pair counts (A, rings * dz_bins) by bin; height of each anchor above its lowest
    neighbour within ``low_radius``)."""
    ring_of, dz_of = _bin_tables(float(cfg.radius), int(cfg.rings))
    a_key, _, n_key, nbr = _long_axis_order(anchors, neighbours)
    # Each anchor's window of the sorted neighbours along the axis: every pair the table counts
    # (r^2 is rounded to its R2_STEP grid, so r up to sqrt(radius^2 + R2_STEP / 2)), none it drops.
    reach = math.sqrt(cfg.radius**2 + R2_STEP / 2) + 1e-3
    lo = np.searchsorted(n_key, a_key - reach, side="left")
    hi = np.searchsorted(n_key, a_key + reach, side="right")
    f32 = np.float32
    scales = np.array(
        [cfg.low_radius**2, DZ_EDGES[-1], 1.0 / DZ_STEP, len(dz_of) // 2 + 0.5, 1.0 / R2_STEP], f32
    )
    return _pair_kernel(
        anchors.astype(f32), np.ascontiguousarray(nbr, dtype=f32), lo, hi, ring_of, dz_of, scales
    )


@njit
def _pair_kernel(a, nbr, lo, hi, ring_of, dz_of, scales):
    """Every (anchor, neighbour) pair in the anchor's window binned by (r^2, dz) grid cell.

    float32 throughout, each operation as the grids define it (r^2 and dz scaled, offset by half a
    cell and truncated), so the bins do not depend on the CPU's vector width."""
    low2, top, dz_scale, dz_off, r2_scale = scales[0], scales[1], scales[2], scales[3], scales[4]
    nb = dz_of[-1] + 1
    n_r2 = ring_of.shape[0] - 1
    r2_top = np.float32(n_r2)
    half = np.float32(0.5)
    hist = np.zeros((a.shape[0], (ring_of.max() + 1) * nb), dtype=np.float64)
    low = np.empty(a.shape[0], dtype=np.float64)
    for i in range(a.shape[0]):
        ax, ay, az = a[i, 0], a[i, 1], a[i, 2]
        lowest = np.float32(np.inf)
        for j in range(lo[i], hi[i]):
            dx = nbr[j, 0] - ax
            dy = nbr[j, 1] - ay
            r2 = dx * dx + dy * dy
            dz = nbr[j, 2] - az
            if r2 < low2 and dz < lowest:
                lowest = dz
            ring = ring_of[np.int32(min(r2 * r2_scale + half, r2_top))]
            if ring >= 0:
                hist[i, ring * nb + dz_of[np.int32(min(max(dz, -top), top) * dz_scale + dz_off)]] += 1.0
        low[i] = -np.float64(lowest)
    return hist, low


def _features(hist: np.ndarray, low: np.ndarray, cfg: DescriptorConfig) -> np.ndarray:
    """Pair counts -> the descriptor: per-ring dz shape, ring occupancy, height, share below."""
    a_n, nb = len(hist), cfg.dz_bins
    hist = hist.reshape(a_n, cfg.rings, nb)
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
    nbr = _capped(voxel_centroids(levelled, cfg.neighbour_voxel)[0], cfg.max_neighbours)
    anchors = _capped(voxel_centroids(nbr, cfg.anchor_voxel)[0], cfg.max_anchors)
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
