"""Point-to-plane refinement of a solved pose against a map's surface layer (numpy only).

Gauss-Newton on r = n . (p - c) over the scan's voxel centroids, each matched to the
surface voxel it falls in (or the nearest of its six face neighbours), weighted by that voxel's
planarity times a Cauchy weight of the residual, so that points on what the map never saw (new
cars, the far side of a roof) and on no clear plane count little. The match distance shrinks
stage by stage (``RefineParams.stages``), a few iterations each.
With gravity known the update is 4-DoF (yaw about the vertical + translation), otherwise
6-DoF. Rotations are linearised about the matched points' centroid for conditioning.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from soar.geometry.descriptors import voxel_centroids
from soar.geometry.surface import FACES, SurfaceLayer, voxel_keys
from soar.manifest_params import ManifestParams


@dataclass(frozen=True)
class RefineParams(ManifestParams):
    """Refinement settings (the keys of ``manifest["refine"]``)."""

    KIND = "refinement parameters"

    scan_voxel: float = 1.0
    iterations: int = 6  # per stage
    # Coarse to fine: metres from a point to its matched centroid at each stage. The first stage
    # captures the few metres by which a scan levelled with its own gravity estimate may be off.
    stages: tuple[float, ...] = (4.0, 2.0, 1.0)
    cauchy: float = 0.3  # metres: the scale of the robust weight
    max_points: int = 1200
    min_matches: int = 50
    max_correction_m: float = 10.0  # a refinement that moves further than this is refused


def _skew_apply(omega: np.ndarray) -> np.ndarray:
    """Rotation matrix of a small rotation vector (Rodrigues)."""
    theta = float(np.linalg.norm(omega))
    if theta < 1e-12:
        return np.eye(3)
    k = omega / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * kx + (1 - math.cos(theta)) * (kx @ kx)


def _match(layer: SurfaceLayer, p: np.ndarray, max_d2: float) -> tuple[np.ndarray, np.ndarray]:
    """(point indices, voxel indices): each point's nearest centroid among the voxel it falls in
    and that voxel's six face neighbours, where one lies within sqrt(max_d2).

    A point in an occupied voxel takes the neighbours from the layer's precomputed table; only
    points in empty voxels search their six neighbours' keys.
    """
    base = np.floor(p / layer.voxel).astype(np.int64)
    k0 = voxel_keys(base)
    pos = np.minimum(np.searchsorted(layer.keys, k0), len(layer.keys) - 1)
    hit = layer.keys[pos] == k0
    cand = np.full((len(p), 7), -1, dtype=np.int64)
    cand[hit, 0] = pos[hit]
    cand[hit, 1:] = layer.face_neighbours[pos[hit]]
    miss = np.flatnonzero(~hit)
    for j, off in enumerate(FACES):
        k = voxel_keys(base[miss] + off)
        q = np.minimum(np.searchsorted(layer.keys, k), len(layer.keys) - 1)
        cand[miss, j + 1] = np.where(layer.keys[q] == k, q, -1)
    valid = cand >= 0
    d = p[:, None, :] - layer.centroid[np.maximum(cand, 0)]
    d2 = np.where(valid, np.einsum("nkj,nkj->nk", d, d), np.inf)
    j = d2.argmin(axis=1)
    rows = np.arange(len(p))
    ok = np.flatnonzero(d2[rows, j] < max_d2)
    return ok, cand[ok, j[ok]]


def _step(
    layer: SurfaceLayer,
    q: np.ndarray,
    vox: np.ndarray,
    r: np.ndarray,
    t: np.ndarray,
    cauchy: float,
    four_dof: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One weighted Gauss-Newton step on the matched points q (world, relative to the centre):
    (R', t', the rotation vector and the translation it applied)."""
    n, c = layer.normal[vox].astype(np.float64), layer.centroid[vox].astype(np.float64)
    res = np.einsum("ij,ij->i", n, q - c)
    w = layer.planarity[vox] / (1.0 + (res / cauchy) ** 2)
    m = (w[:, None] * q).sum(0) / max(w.sum(), 1e-9)
    arm = q - m
    jr = np.cross(arm, n)  # d r / d omega
    jac = np.column_stack([jr[:, 2], n]) if four_dof else np.column_stack([jr, n])
    h = jac.T @ (w[:, None] * jac) + 1e-6 * np.eye(jac.shape[1])
    delta = -np.linalg.solve(h, jac.T @ (w * res))
    omega = np.array([0.0, 0.0, delta[0]]) if four_dof else delta[:3]
    dt = delta[-3:]
    dr = _skew_apply(omega)
    # p' = m + dR (p - m) + dt  =>  R' = dR R, t' = dR (t - m) + m + dt
    return dr @ r, dr @ (t - m) + m + dt, omega, dt


def refine_pose(
    src: np.ndarray,
    pose: np.ndarray,
    layer: SurfaceLayer,
    centre: np.ndarray,
    params: RefineParams = RefineParams(),
    four_dof: bool = True,
) -> tuple[np.ndarray, dict[str, float]]:
    """Refine ``pose`` (src frame -> world, float64) of points ``src`` (N, 3) against ``layer``.

    ``four_dof``: src is levelled (z up) and only yaw and translation change. Returns the refined
    pose (the input pose when the refinement fails or runs away) and its statistics.
    """
    pts, _ = voxel_centroids(np.asarray(src, dtype=np.float64), params.scan_voxel)
    if len(pts) > params.max_points:
        pts = pts[np.linspace(0, len(pts) - 1, params.max_points).round().astype(np.int64)]
    r = np.asarray(pose, dtype=np.float64)[:3, :3].copy()
    t = np.asarray(pose, dtype=np.float64)[:3, 3] - centre
    stats: dict[str, float] = {"refine_iterations": 0.0}
    schedule = [d for d in params.stages for _ in range(params.iterations)]
    max_d2 = schedule[-1] ** 2
    matched = np.zeros(0, dtype=np.int64)
    it = 0
    while it < len(schedule):
        d_max = schedule[it]
        p = pts @ r.T + t
        matched, vox = _match(layer, p, d_max * d_max)
        if len(matched) < params.min_matches:
            stats["refine_reason"] = 1.0
            return np.asarray(pose, dtype=np.float64), stats | {"refine_matches": float(len(matched))}
        r, t, omega, dt = _step(layer, p[matched], vox, r, t, params.cauchy, four_dof)
        stats["refine_iterations"] += 1.0
        it += 1
        # Coarse stages only need to hand over within the next stage's reach; the last converges.
        last = d_max == schedule[-1]
        tol_t, tol_r = (1e-3, 1e-5) if last else (2e-2, 2e-4)
        if np.linalg.norm(dt) < tol_t and np.linalg.norm(omega) < tol_r:
            # Converged at this distance: go on with the next, tighter stage.
            while it < len(schedule) and schedule[it] == d_max:
                it += 1
    p = pts @ r.T + t
    matched, vox = _match(layer, p, max_d2)
    res = np.abs(np.einsum("ij,ij->i", layer.normal[vox], p[matched] - layer.centroid[vox]))
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = r, t + centre
    moved = float(np.linalg.norm(out[:3, 3] - np.asarray(pose)[:3, 3]))
    stats.update(
        {
            "refine_matches": float(len(matched)),
            "refine_fitness": float(len(matched) / max(len(pts), 1)),
            "refine_residual_median": float(np.median(res)) if len(res) else float("nan"),
            "refine_moved_m": moved,
        }
    )
    if moved > params.max_correction_m:
        stats["refine_reason"] = 2.0
        return np.asarray(pose, dtype=np.float64), stats
    return out, stats
