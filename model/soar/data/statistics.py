"""Data-set statistics of the paper's Fig. 4: how far test flights are from the training flights.

Per test frame, against the nearest training frame of the same scene by ground-truth position:
- overlap ratio |V(P_q) ∩ V(P_r)| / |V(P_q)| of the 1 m voxels occupied by both scans in world
  coordinates;
- position offset: distance between the two sensor positions (m);
- yaw offset: yaw of the test frame minus yaw of the training frame, wrapped to [-180, 180);
- revisit: whether the nearest training frame lies within `revisit_radius` (default 10 m);
  the revisit rate of a sequence is the fraction of its frames that are revisits;
- curvature of the horizontal path at each frame from three consecutive positions,
  kappa = 2 |a x b| / (|a| |b| |a + b|), a = p_i - p_(i-1), b = p_(i+1) - p_i (1/m); frames that
  barely move (|a| or |b| < 0.2 m) have no defined curvature and are left out.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from soar.data.sequence import DatasetError, Sequence, open_scene

_OFFSET = 1 << 20  # voxel indices are packed into 21 bits each


def voxel_keys(points_world: np.ndarray, voxel: float = 1.0) -> np.ndarray:
    """Sorted unique int64 keys of the voxels occupied by world points."""
    idx = np.floor(np.asarray(points_world, dtype=np.float64) / voxel).astype(np.int64) + _OFFSET
    if len(idx) and (idx.min() < 0 or idx.max() >= 2 * _OFFSET):
        raise ValueError("points too far from the origin for 21-bit voxel keys")
    return np.unique((idx[:, 0] << 42) | (idx[:, 1] << 21) | idx[:, 2])


def overlap_ratio(query_keys: np.ndarray, ref_keys: np.ndarray) -> float:
    """|A ∩ B| / |A| for sorted unique key arrays (0 for an empty query)."""
    if len(query_keys) == 0:
        return 0.0
    return float(np.intersect1d(query_keys, ref_keys, assume_unique=True).size / query_keys.size)


def yaw_deg(poses: np.ndarray) -> np.ndarray:
    """Heading of the sensor's x axis in the world xy plane (degrees)."""
    return np.degrees(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))


def wrap_deg(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def curvature(xy: np.ndarray, min_step: float = 0.2) -> np.ndarray:
    """Curvature (1/m) per interior frame of a horizontal path; NaN where the path barely moves."""
    if len(xy) < 3:
        return np.zeros(0)
    a = xy[1:-1] - xy[:-2]
    b = xy[2:] - xy[1:-1]
    na, nb, nab = (np.linalg.norm(v, axis=1) for v in (a, b, a + b))
    cross = np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    with np.errstate(invalid="ignore", divide="ignore"):
        k = 2 * cross / (na * nb * nab)
    k[(na < min_step) | (nb < min_step)] = np.nan
    return k


def world_points(seq: Sequence, i: int) -> np.ndarray:
    f = seq[i]
    return f.points.astype(np.float64) @ f.pose[:3, :3].T + f.pose[:3, 3]


def compare(test: Sequence, trains: list[Sequence], revisit_radius: float = 10.0, voxel: float = 1.0) -> dict:
    """Per-frame arrays of one test sequence against its training sequences."""
    if not trains or len(test) == 0:
        raise DatasetError("need a non-empty test sequence and at least one training sequence")
    train_pos = np.concatenate([s.poses[:, :3, 3] for s in trains])
    train_yaw = np.concatenate([yaw_deg(s.poses) for s in trains])
    owner = np.concatenate([[(k, i) for i in range(len(s))] for k, s in enumerate(trains)])
    test_pos = test.poses[:, :3, 3]
    d = np.linalg.norm(test_pos[:, None, :] - train_pos[None, :, :], axis=-1)
    nearest = d.argmin(axis=1)
    offsets = d[np.arange(len(test)), nearest]
    cache: dict[int, np.ndarray] = {}
    overlap = np.empty(len(test))
    for i, j in enumerate(nearest):
        if j not in cache:
            k, fi = owner[j]
            cache[j] = voxel_keys(world_points(trains[k], fi), voxel)
        overlap[i] = overlap_ratio(voxel_keys(world_points(test, i), voxel), cache[j])
    return {
        "overlap": overlap,
        "position_offset_m": offsets,
        "yaw_offset_deg": wrap_deg(yaw_deg(test.poses) - train_yaw[nearest]),
        "revisit": offsets <= revisit_radius,
        "curvature": curvature(test_pos[:, :2]),
        "altitude_m": test_pos[:, 2],
    }


def summarize(per_frame: dict, revisit_radius: float) -> dict:
    k = per_frame["curvature"]
    k = k[np.isfinite(k)]
    yaw = per_frame["yaw_offset_deg"]
    # Share of the twelve 30-degree sectors that hold at least 2 % of the yaw offsets.
    sectors = np.histogram(yaw, bins=12, range=(-180, 180))[0] / max(len(yaw), 1)
    return {
        "frames": len(per_frame["overlap"]),
        "overlap_median": float(np.median(per_frame["overlap"])),
        "overlap_mean": float(np.mean(per_frame["overlap"])),
        "position_offset_median_m": float(np.median(per_frame["position_offset_m"])),
        "position_offset_mean_m": float(np.mean(per_frame["position_offset_m"])),
        "abs_yaw_offset_median_deg": float(np.median(np.abs(yaw))),
        "abs_yaw_offset_mean_deg": float(np.mean(np.abs(yaw))),
        "yaw_offset_sectors_covered": float((sectors >= 0.02).mean()),
        "revisit_radius_m": revisit_radius,
        "revisit_rate": float(np.mean(per_frame["revisit"])),
        "curvature_median": float(np.median(k)) if len(k) else float("nan"),
        "curvature_mean": float(np.mean(k)) if len(k) else float("nan"),
        "altitude_min_m": float(per_frame["altitude_m"].min()),
        "altitude_max_m": float(per_frame["altitude_m"].max()),
    }


def scene_dirs(data: Path, scenes: list[str]) -> list[Path]:
    if (data / "scene.json").exists() or any((data / s / "poses.txt").exists() for s in ("01", "03")):
        dirs = [data]
    else:
        dirs = sorted(p for p in data.iterdir() if p.is_dir() and (p / "scene.json").exists())
    if scenes:
        dirs = [d for d in dirs if d.name in scenes]
        missing = set(scenes) - {d.name for d in dirs}
        if missing:
            raise DatasetError(f"{data}: no scenes {sorted(missing)}")
    if not dirs:
        raise DatasetError(f"{data}: no scene folders (with scene.json) found")
    return dirs


def run_stats(data: Path, scenes: list[str], out: Path | None, revisit_radius: float = 10.0) -> dict:
    """Compute, print (rich table), write stats.json and plots; returns the summary dict."""
    from rich.console import Console
    from rich.table import Table
    from tqdm import tqdm

    data = Path(data)
    if not data.is_dir():
        raise DatasetError(f"{data} is not a directory")
    out = Path(out) if out else data / "stats"
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {"revisit_radius_m": revisit_radius, "voxel_m": 1.0, "scenes": {}}
    per_frame_all: dict = {}
    trajectories: dict = {}
    for sdir in scene_dirs(data, scenes):
        scene = open_scene(sdir)
        split = scene.meta.get("sequences", {"train": ["01", "02"], "test": ["03", "04"]})
        trains, tests = scene.split(split["train"]), scene.split(split["test"])
        trajectories[sdir.name] = {s.name: s.poses[:, :3, 3] for s in trains + tests}
        results["scenes"][sdir.name] = {}
        for test in tqdm(tests, desc=f"stats {sdir.name}", leave=False):
            pf = compare(test, trains, revisit_radius)
            per_frame_all[f"{sdir.name}/{test.name}"] = pf
            results["scenes"][sdir.name][test.name] = summarize(pf, revisit_radius)
    pooled = {
        k: np.concatenate([pf[k] for pf in per_frame_all.values()])
        for k in next(iter(per_frame_all.values()))
    }
    results["all"] = summarize(pooled, revisit_radius)

    table = Table(
        title="test vs training frames (overlap: 1 m voxels; "
        f"revisit: nearest training frame <= {revisit_radius:g} m)"
    )
    for col in ("sequence", "frames", "overlap med/mean", "Δpos m med/mean", "|Δyaw| ° med/mean",
                "yaw sectors", "revisit", "curv 1/m med/mean", "alt m"):  # fmt: skip
        table.add_column(col, justify="right")
    rows = [(f"{sc}/{sq}", r) for sc, seqs in results["scenes"].items() for sq, r in seqs.items()]
    for name, r in [*rows, ("all", results["all"])]:
        table.add_row(
            name,
            str(r["frames"]),
            f"{r['overlap_median']:.2f} / {r['overlap_mean']:.2f}",
            f"{r['position_offset_median_m']:.1f} / {r['position_offset_mean_m']:.1f}",
            f"{r['abs_yaw_offset_median_deg']:.0f} / {r['abs_yaw_offset_mean_deg']:.0f}",
            f"{r['yaw_offset_sectors_covered'] * 12:.0f}/12",
            f"{r['revisit_rate']:.2f}",
            f"{r['curvature_median']:.3f} / {r['curvature_mean']:.3f}",
            f"{r['altitude_min_m']:.0f}-{r['altitude_max_m']:.0f}",
        )
    Console(width=160).print(table)
    (out / "stats.json").write_text(json.dumps(results, indent=2) + "\n")
    from soar.data.plots import plot_histograms, plot_trajectories

    plot_trajectories(data, trajectories, out / "trajectories.png")
    plot_histograms(pooled, out / "histograms.png")
    print(f"wrote {out / 'stats.json'}, {out / 'trajectories.png'}, {out / 'histograms.png'}")
    return results
