"""Point-to-plane refinement of a solved pose against a map's surface layer (hot loops: numba).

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
from soar.geometry.surface import FACES, SurfaceLayer, hash_slot, voxel_keys
from soar.jit import njit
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


# Compiled for the matching kernel; each axis has its own bit field, so a face neighbour's key is a step away.
_voxel_keys, _FACE_STEP = njit(voxel_keys), voxel_keys(FACES) - voxel_keys(np.zeros_like(FACES))


@njit
def _find(slot_key: np.ndarray, slot_idx: np.ndarray, shift: int, key: int) -> int:
    """The voxel index of ``key`` in the layer's hash table (SurfaceLayer.key_table), -1 where absent."""
    j, mask = hash_slot(key, shift), len(slot_key) - 1
    while slot_key[j] != -1:
        if slot_key[j] == key:
            return slot_idx[j]
        j = (j + 1) & mask
    return -1


@njit
def _match(
    p: np.ndarray, voxel: float, table: tuple, faces: np.ndarray, centroid: np.ndarray, max_d2: float
) -> tuple[np.ndarray, np.ndarray]:
    """(point indices, voxel indices): each point's nearest centroid among the voxel it falls in and
    that voxel's six face neighbours (``faces``), where one lies within sqrt(max_d2). One pass."""
    sk, si, shift = table
    k0, vox = _voxel_keys(np.floor(p / voxel).astype(np.int64)), np.full(len(p), -1, dtype=np.int64)
    for i in range(len(p)):
        pos, best, x, y, z = _find(sk, si, shift, k0[i]), max_d2, p[i, 0], p[i, 1], p[i, 2]
        for f in range(7):  # the voxel, then its faces: from the table where the voxel is occupied
            v = (
                pos
                if f == 0
                else faces[pos, f - 1]
                if pos >= 0
                else _find(sk, si, shift, k0[i] + _FACE_STEP[f - 1])
            )
            if v >= 0:
                d2 = (x - centroid[v, 0]) ** 2 + (y - centroid[v, 1]) ** 2 + (z - centroid[v, 2]) ** 2
                if d2 < best:  # strict: the first of equal distances, as argmin took
                    best, vox[i] = d2, v
    return np.flatnonzero(vox >= 0), vox[vox >= 0]


@njit
def _normal_equations(
    q: np.ndarray,
    vox: np.ndarray,
    normal: np.ndarray,
    centroid: np.ndarray,
    planarity: np.ndarray,
    cauchy: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(J^T W J, J^T W r, the weighted centroid m) of the point-to-plane residuals r = n . (q - c),
    J = [(q - m) x n, n], W = planarity x Cauchy weight: two passes, no per-point arrays."""
    n_pts = len(q)
    res, w = np.empty(n_pts), np.empty(n_pts)
    m, ws = np.zeros(3), 0.0
    for i in range(n_pts):
        v = vox[i]
        r = 0.0
        for a in range(3):
            r += np.float64(normal[v, a]) * (q[i, a] - np.float64(centroid[v, a]))
        res[i], w[i] = r, planarity[v] / (1.0 + (r / cauchy) ** 2)
        ws += w[i]
        for a in range(3):
            m[a] += w[i] * q[i, a]
    m /= max(ws, 1e-9)
    h, g = np.zeros((6, 6)), np.zeros(6)
    for i in range(n_pts):
        v = vox[i]
        ax, ay, az = q[i, 0] - m[0], q[i, 1] - m[1], q[i, 2] - m[2]
        nx, ny, nz = np.float64(normal[v, 0]), np.float64(normal[v, 1]), np.float64(normal[v, 2])
        row = (ay * nz - az * ny, az * nx - ax * nz, ax * ny - ay * nx, nx, ny, nz)  # (arm x n, n)
        for a in range(6):
            g[a] += row[a] * (w[i] * res[i])
            for b in range(6):
                h[a, b] += row[a] * (w[i] * row[b])
    return h, g, m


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
    h, g, m = _normal_equations(q, vox, layer.normal, layer.centroid, layer.planarity, cauchy)
    s = 2 if four_dof else 0  # 4-DoF: of the rotation only the yaw column
    delta = -np.linalg.solve(h[s:, s:] + 1e-6 * np.eye(6 - s), g[s:])
    omega = np.array([0.0, 0.0, delta[0]]) if four_dof else delta[:3]
    dt = delta[-3:]
    dr = _skew_apply(omega)
    # p' = m + dR (p - m) + dt  =>  R' = dR R, t' = dR (t - m) + m + dt
    return dr @ r, dr @ (t - m) + m + dt, omega, dt


def _constraint(normals: np.ndarray) -> float:
    """How well the matched planes pin a translation down: the smallest eigenvalue of the normals'
    mean outer product (1/3 for normals in every direction alike, 0 when one direction is free)."""
    if len(normals) == 0:
        return 0.0
    n = np.asarray(normals, dtype=np.float64)
    return float(np.linalg.eigvalsh(n.T @ n / len(n))[0])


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
        matched, vox = _match(
            p, layer.voxel, layer.key_table, layer.face_neighbours, layer.centroid, d_max**2
        )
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
    matched, vox = _match(p, layer.voxel, layer.key_table, layer.face_neighbours, layer.centroid, max_d2)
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
            "refine_constraint": _constraint(layer.normal[vox]),
        }
    )
    if moved > params.max_correction_m:
        stats["refine_reason"] = 2.0
        return np.asarray(pose, dtype=np.float64), stats
    return out, stats
