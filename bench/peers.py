"""Peers of the cell route on the same frames, for bench/mapping.py.

- ``fpfh``: Open3D FPFH features of the scan against the training flights' cloud (the explicit
  map a registration-based relocalizer stores), RANSAC on feature matches: 6-DoF with
  Open3D's own solver, and 4-DoF with gravity through ``soar.pose.solve_pose_4dof``.
- ``l1``: the same descriptors and 4-DoF solver with a per-point L1 regression head (scene
  coordinates directly, no cells), trained for the same time as the cell head.

Takes: run by bench/mapping.py (about 8 minutes per scene: FPFH queries take 4-10 s each).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from soar import metrics
from soar.cellmap.dataset import extract_rows, frame_gravity
from soar.geometry.descriptors import DescriptorConfig, describe, level
from soar.pose.ransac4 import Ransac4Params, solve_pose_4dof


def _record(gt: np.ndarray, pose: np.ndarray | None, seconds: float) -> dict[str, Any]:
    if pose is None:
        return {"t": float("inf"), "r": float("inf"), "ok": False, "ms": seconds * 1e3}
    t, r = float(metrics.translation_error(gt, pose)), float(metrics.rotation_error(gt, pose))
    return {"t": t, "r": r, "ok": bool(metrics.is_success(t, r)), "ms": seconds * 1e3}


def summarize(recs: list[dict[str, Any]]) -> dict[str, Any]:
    t = np.array([r["t"] for r in recs])
    rr = np.array([r["r"] for r in recs])
    return {
        "frames": len(recs),
        "sr": float(np.mean([r["ok"] for r in recs])) if recs else None,
        "median_t_m": float(np.median(t)) if recs else None,
        "median_r_deg": float(np.median(rr)) if recs else None,
        "query_p50_ms": float(np.median([r["ms"] for r in recs])) if recs else None,
    }


# -- FPFH + RANSAC against the training cloud -------------------------------------------------------


class FpfhMap:
    def __init__(self, train_frames: list[Any], voxel: float = 1.0) -> None:
        import open3d as o3d

        self.o3d, self.voxel = o3d, voxel
        pts = np.concatenate([f.points @ f.pose[:3, :3].T + f.pose[:3, 3] for f in train_frames])
        self.origin = pts.mean(axis=0)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts - self.origin)).voxel_down_sample(
            voxel
        )
        self.cloud, self.feat = self._features(cloud)
        n = len(self.cloud.points)
        self.map_mb = n * (3 * 4 + 33 * 4) / 1e6  # xyz + FPFH as float32: what such a map stores

    def _features(self, cloud):
        reg = self.o3d.pipelines.registration
        cloud.estimate_normals(self.o3d.geometry.KDTreeSearchParamHybrid(radius=3 * self.voxel, max_nn=30))
        feat = reg.compute_fpfh_feature(
            cloud, self.o3d.geometry.KDTreeSearchParamHybrid(radius=6 * self.voxel, max_nn=100)
        )
        return cloud, feat

    def localize(self, frame: Any, four_dof: bool) -> np.ndarray | None:
        o3d = self.o3d
        reg = o3d.pipelines.registration
        down = frame_gravity(frame)
        pts, r_level = level(frame.points, down) if four_dof else (np.asarray(frame.points, float), np.eye(3))
        scan, feat = self._features(
            o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(self.voxel)
        )
        thr = 2.0 * self.voxel
        if not four_dof:
            res = reg.registration_ransac_based_on_feature_matching(
                scan,
                self.cloud,
                feat,
                self.feat,
                True,
                thr,
                reg.TransformationEstimationPointToPoint(False),
                3,
                [
                    reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                    reg.CorrespondenceCheckerBasedOnDistance(thr),
                ],
                reg.RANSACConvergenceCriteria(100_000, 0.999),
            )
            if len(res.correspondence_set) < 6:
                return None
            pose = np.asarray(res.transformation).copy()
            pose[:3, 3] += self.origin
            return pose
        # Mutual nearest neighbours in feature space, then the product's 4-DoF RANSAC.
        tree = o3d.geometry.KDTreeFlann(self.feat)
        fs, fm = np.asarray(feat.data).T, np.asarray(self.feat.data).T
        nn = np.array([tree.search_knn_vector_xd(f, 1)[1][0] for f in fs])
        back = o3d.geometry.KDTreeFlann(feat)
        mutual = np.array([back.search_knn_vector_xd(fm[j], 1)[1][0] == i for i, j in enumerate(nn)])
        if mutual.sum() < 6:
            return None
        src = np.asarray(scan.points)[mutual]
        dst = np.asarray(self.cloud.points)[nn[mutual]]
        res = solve_pose_4dof(src, dst, None, Ransac4Params(inlier_threshold=thr, max_rounds=16))
        if not res.success:
            return None
        pose = np.eye(4)
        pose[:3, :3] = res.pose[:3, :3] @ r_level
        pose[:3, 3] = res.pose[:3, 3] + self.origin
        return pose


def run_fpfh(train_frames: list[Any], test: dict[str, list[Any]]) -> dict[str, Any]:
    t0 = time.perf_counter()
    fmap = FpfhMap(train_frames)
    out: dict[str, Any] = {"map_mb": fmap.map_mb, "build_s": time.perf_counter() - t0, "sequences": {}}
    for variant, four in (("6dof", False), ("4dof_gravity", True)):
        seqs = {}
        for name, frames in test.items():
            recs = []
            for f in frames:
                t1 = time.perf_counter()
                pose = fmap.localize(f, four)
                recs.append(_record(f.pose, pose, time.perf_counter() - t1))
            seqs[name] = summarize(recs)
        out["sequences"][variant] = seqs
    return out


# -- L1 regression head on the same descriptors --------------------------------------------------------


def run_l1(
    train_frames: list[Any], test: dict[str, list[Any]], cfg: DescriptorConfig, minutes: float
) -> dict:
    import torch
    from torch import nn

    t0 = time.perf_counter()
    rows = extract_rows(train_frames, cfg, copies=2, progress=False)
    centre = rows.world.mean(axis=0)
    y = torch.from_numpy((rows.world - centre).astype(np.float32))
    mu, sd = rows.features.mean(0), rows.features.std(0) + 1e-3
    x = torch.from_numpy(((rows.features - mu) / sd).astype(np.float32))
    torch.manual_seed(0)
    layers: list[nn.Module] = []
    d = cfg.dim
    for _ in range(4):
        layers += [nn.Linear(d, 512), nn.LayerNorm(512), nn.ReLU()]
        d = 512
    net = nn.Sequential(*layers, nn.Linear(512, 3))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    steps, deadline = 0, time.perf_counter() + minutes * 60
    while time.perf_counter() < deadline:
        idx = torch.randint(0, len(x), (1024,))
        loss = (net(x[idx]) - y[idx]).abs().sum(1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        steps += 1
    net.eval()
    out: dict[str, Any] = {"build_s": time.perf_counter() - t0, "steps": steps, "sequences": {}}
    for name, frames in test.items():
        recs = []
        for f in frames:
            t1 = time.perf_counter()
            desc = describe(f.points, frame_gravity(f), cfg)
            with torch.no_grad():
                xyz = net(torch.from_numpy((desc.features - mu) / sd)).numpy().astype(np.float64) + centre
            res = solve_pose_4dof(desc.anchors, xyz, None, Ransac4Params())
            pose = None
            if res.success:
                pose = np.eye(4)
                pose[:3, :3], pose[:3, 3] = res.pose[:3, :3] @ desc.levelling, res.pose[:3, 3]
            recs.append(_record(f.pose, pose, time.perf_counter() - t1))
        out["sequences"][name] = summarize(recs)
    return out
