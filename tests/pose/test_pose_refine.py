"""Surface layer (build, save/load, lookup) and point-to-plane refinement against it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from soar.geometry.gravity import GravityPrior, levelling_rotation
from soar.geometry.surface import SurfaceLayer, build_surface
from soar.pose.refine import RefineParams, refine_pose

pytest.importorskip("open3d")

from soar.data.lidar import LidarSimulator
from soar.data.scenes import build_scene
from soar.data.sensor import preset, rot_x, rot_y, rot_z

UTM = np.array([5.0e5, 5.7e6, 200.0])  # the map's world is far from the origin


def _rotvec(v: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(v))
    k = v / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * kx + (1 - math.cos(theta)) * (kx @ kx)


def _errors(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    t = float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
    c = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2
    return t, math.degrees(math.acos(max(-1.0, min(1.0, c))))


@pytest.fixture(scope="module")
def world():
    """A small park scanned from a 3 x 3 grid of poses (the map) and 12 other poses (the queries)."""
    scene = build_scene("lab", 0, 120.0)
    sim = LidarSimulator(scene.vertices, scene.faces, preset("os1-32-512"))

    def pose_at(x: float, y: float, yaw: float, roll: float = 3.0, pitch: float = -2.0) -> np.ndarray:
        p = np.eye(4)
        p[:3, :3] = rot_z(yaw) @ rot_y(math.radians(pitch)) @ rot_x(math.radians(roll))
        p[:3, 3] = [x, y, float(scene.ground_height(np.array([[x, y]]))[0]) + 60.0]
        return p

    rng = np.random.default_rng(5)
    maps = [pose_at(x, y, rng.uniform(-3, 3)) for x in (-40, 0, 40) for y in (-40, 0, 40)]
    scans = sim.scan_batch(np.array(maps), [np.random.default_rng(i) for i in range(len(maps))])
    cloud = np.concatenate([s @ p[:3, :3].T + p[:3, 3] for s, p in zip(scans, maps, strict=True)]) + UTM
    centre = cloud.mean(axis=0)
    layer = build_surface(cloud - centre, 1.0)
    rng = np.random.default_rng(7)
    queries = [
        pose_at(*rng.uniform(-35, 35, 2), rng.uniform(-3, 3), rng.uniform(-6, 6), rng.uniform(-6, 6))
        for _ in range(12)
    ]
    q_scans = sim.scan_batch(np.array(queries), [np.random.default_rng(200 + i) for i in range(len(queries))])
    for q in queries:
        q[:3, 3] += UTM
    return {
        "layer": layer,
        "centre": centre,
        "cloud": cloud,
        "queries": list(zip(queries, q_scans, strict=True)),
    }


# --- the surface layer ----------------------------------------------------------------------------


def test_surface_layer_is_sorted_unit_and_mostly_planar(world) -> None:
    layer = world["layer"]
    assert len(layer) > 5000
    assert (np.diff(layer.keys) > 0).all()
    np.testing.assert_allclose(np.linalg.norm(layer.normal, axis=1), 1.0, atol=1e-5)
    assert ((layer.planarity >= 0) & (layer.planarity <= 1)).all()
    assert np.median(layer.planarity) > 0.8  # ground, roofs and facades are planes
    # Every centroid lies in its own voxel, and the lookup finds it there.
    np.testing.assert_array_equal(np.floor(layer.centroid / layer.voxel).astype(np.int32), layer.ijk)
    np.testing.assert_array_equal(layer.lookup(layer.centroid.astype(np.float64)), np.arange(len(layer)))
    # Empty space (high above the scene) is not found.
    assert (layer.lookup(np.array([[0.0, 0.0, 500.0], [1e4, 0.0, 0.0]])) == -1).all()
    # Each voxel's centroid is the mean of the cloud points inside it (spot check).
    rel = world["cloud"] - world["centre"]
    i = len(layer) // 2
    inside = (np.floor(rel / layer.voxel).astype(np.int64) == layer.ijk[i]).all(axis=1)
    np.testing.assert_allclose(layer.centroid[i], rel[inside].mean(axis=0), atol=1e-4)


def test_surface_save_load_round_trip_within_quantisation(world, tmp_path) -> None:
    layer = world["layer"]
    path = layer.save(tmp_path / "surface.npz")
    assert path.stat().st_size == layer.nbytes()
    assert layer.nbytes() < 16 * len(layer)  # about 12 B a voxel, compressed
    back = SurfaceLayer.load(path)
    assert back.voxel == layer.voxel and len(back) == len(layer)
    np.testing.assert_array_equal(back.keys, layer.keys)
    np.testing.assert_array_equal(back.ijk, layer.ijk)
    # Centroids: 8 bits per axis inside the voxel -> half a step of voxel / 255.
    assert np.abs(back.centroid - layer.centroid).max() <= 0.5 / 255 * layer.voxel + 1e-4
    # Normals: 8 bits per component -> well under a degree (sign kept).
    cos = np.einsum("ij,ij->i", back.normal, layer.normal)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 1.0
    assert np.abs(back.planarity - layer.planarity).max() <= 0.5 / 255 + 1e-6


def test_surface_load_rejects_unsorted_or_malformed_files(world, tmp_path) -> None:
    layer = world["layer"]
    with np.load(layer.save(tmp_path / "ok.npz")) as z:
        parts = {k: z[k] for k in z.files}
    np.savez(tmp_path / "unsorted.npz", **(parts | {"ijk": parts["ijk"][::-1].copy()}))
    with pytest.raises(ValueError, match="sorted"):
        SurfaceLayer.load(tmp_path / "unsorted.npz")
    np.savez(tmp_path / "short.npz", **(parts | {"normal": parts["normal"][:-3]}))
    with pytest.raises(ValueError, match="malformed"):
        SurfaceLayer.load(tmp_path / "short.npz")
    np.savez(tmp_path / "partial.npz", **{k: v for k, v in parts.items() if k != "planarity"})
    (tmp_path / "truncated.npz").write_bytes((tmp_path / "ok.npz").read_bytes()[:500])
    (tmp_path / "foreign.npz").write_bytes(b"not a surface layer" * 10)
    for name in ("partial", "truncated", "foreign"):
        with pytest.raises(ValueError):
            SurfaceLayer.load(tmp_path / f"{name}.npz")


# --- refinement -----------------------------------------------------------------------------------


def _perturb(pose: np.ndarray, rng: np.random.Generator, metres: float, degrees: float) -> np.ndarray:
    axis = rng.normal(size=3)
    step = rng.normal(size=3)
    out = pose.copy()
    out[:3, :3] = _rotvec(axis / np.linalg.norm(axis) * math.radians(degrees)) @ pose[:3, :3]
    out[:3, 3] += step / np.linalg.norm(step) * metres
    return out


def _levelled(pose: np.ndarray, scan: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The scan levelled with its true gravity and the levelled -> world pose (a yaw only)."""
    r = levelling_rotation(GravityPrior.from_pose(pose).vector)
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = pose[:3, :3] @ r.T, pose[:3, 3]
    return scan @ r.T, out


# Converged within 20 iterations on every query (the defaults' 6 stop short on some, see below).
CONVERGED = RefineParams(iterations=20)


def test_refine_6dof_brings_one_metre_one_degree_back_to_a_decimetre(world) -> None:
    rng = np.random.default_rng(11)
    t_err, r_err = [], []
    for truth, scan in world["queries"]:
        start = _perturb(truth, rng, 1.0, 1.0)
        out, st = refine_pose(scan, start, world["layer"], world["centre"], CONVERGED, four_dof=False)
        assert "refine_reason" not in st and st["refine_matches"] >= 50
        assert out.dtype == np.float64
        np.testing.assert_allclose(out[:3, :3].T @ out[:3, :3], np.eye(3), atol=1e-9)
        t, r = _errors(out, truth)
        t_err.append(t)
        r_err.append(r)
    # Measured: at most 0.08 m and 0.12 degrees (median 0.02 m, 0.02 degrees).
    assert max(t_err) < 0.1, t_err
    assert max(r_err) < 0.2 and np.median(r_err) < 0.1, r_err


def test_refine_4dof_brings_one_metre_one_degree_back_to_a_decimetre(world) -> None:
    rng = np.random.default_rng(12)
    t_err, r_err = [], []
    for truth, scan in world["queries"]:
        lev, pose = _levelled(truth, scan)
        start = pose.copy()
        start[:3, :3] = rot_z(math.radians(1.0)) @ pose[:3, :3]
        step = rng.normal(size=3)
        start[:3, 3] += step / np.linalg.norm(step)
        out, st = refine_pose(lev, start, world["layer"], world["centre"], CONVERGED, four_dof=True)
        assert "refine_reason" not in st
        np.testing.assert_allclose(out[2, :3], [0, 0, 1], atol=1e-9)  # still a yaw only
        t, r = _errors(out, pose)
        t_err.append(t)
        r_err.append(r)
    # Measured: at most 0.08 m and 0.11 degrees (median 0.04 m, 0.05 degrees).
    assert max(t_err) < 0.1, t_err
    assert max(r_err) < 0.2 and np.median(r_err) < 0.1, r_err


def test_refine_with_the_default_iterations_always_improves(world) -> None:
    rng = np.random.default_rng(13)
    for truth, scan in world["queries"][:6]:
        start = _perturb(truth, rng, 1.0, 1.0)
        out, _ = refine_pose(scan, start, world["layer"], world["centre"], four_dof=False)
        t, r = _errors(out, truth)
        assert t < 0.5 and r < 1.0, (t, r)


def test_refine_refuses_to_move_further_than_max_correction(world) -> None:
    truth, scan = world["queries"][0]
    lev, pose = _levelled(truth, scan)
    start = pose.copy()
    start[:3, 3] += [1.5, 1.0, 0.3]
    params = RefineParams(iterations=20, max_correction_m=0.5)
    out, st = refine_pose(lev, start, world["layer"], world["centre"], params, four_dof=True)
    assert st["refine_reason"] == 2.0 and st["refine_moved_m"] > 0.5
    np.testing.assert_array_equal(out, start)
    # With room to move, the same start converges.
    out, st = refine_pose(lev, start, world["layer"], world["centre"], CONVERGED, four_dof=True)
    assert "refine_reason" not in st and _errors(out, pose)[0] < 0.1


def test_refine_without_matches_returns_the_input_pose(world) -> None:
    truth, scan = world["queries"][1]
    start = truth.copy()
    start[:3, 3] += [500.0, 0.0, 0.0]  # off the map
    out, st = refine_pose(scan, start, world["layer"], world["centre"], four_dof=False)
    assert st["refine_reason"] == 1.0 and st["refine_matches"] < 50
    np.testing.assert_array_equal(out, start)


def test_refine_params_round_trip() -> None:
    p = RefineParams(iterations=9, max_correction_m=2.0)
    assert RefineParams.from_dict(p.to_dict()) == p
    with pytest.raises(ValueError, match="unknown"):
        RefineParams.from_dict({"bogus": 1})
