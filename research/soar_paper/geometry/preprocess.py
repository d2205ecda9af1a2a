"""One scan -> network inputs: voxelize, pool, serialize each level, window tokens."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from soar_paper.geometry.config import GeometryConfig
from soar_paper.geometry.curves import order_code, sort_order
from soar_paper.geometry.pooling import pool
from soar_paper.geometry.voxelize import voxelize
from soar_paper.geometry.windows import window_tokens


@dataclass
class SerializedOrder:
    name: str
    perm: np.ndarray  # (N,) int64: sorted sequence = items[perm]
    inverse: np.ndarray  # (N,) int64: items = sorted[inverse]
    tokens: np.ndarray  # (N, 2k+1, 3) float32, in sorted order
    mask: np.ndarray  # (N, 2k+1) float32


@dataclass
class Level:
    xyz: np.ndarray  # (N, 3) float64 member means, sensor frame
    grid: np.ndarray  # (N, 3) int64
    point_count: np.ndarray  # (N,) raw points per cell
    parent: np.ndarray | None  # (N_prev,) cell of each finer item; None at level 0
    child_count: np.ndarray | None  # (N,) finer items per cell; None at level 0
    orders: list[SerializedOrder] = field(default_factory=list)


@dataclass
class FrameGeometry:
    config: GeometryConfig
    levels: list[Level]
    num_points: int

    @property
    def coarse_xyz(self) -> np.ndarray:
        """(M, 3) float64: the points the network predicts world coordinates for."""
        return self.levels[-1].xyz

    @property
    def tokens_per_level(self) -> list[int]:
        return [len(lv.xyz) for lv in self.levels]

    def as_arrays(self) -> dict[str, np.ndarray]:
        """The network inputs with fixed names (the ONNX graph's inputs)."""
        out: dict[str, np.ndarray] = {"xyz": self.levels[0].xyz.astype(np.float32)}
        for li, lv in enumerate(self.levels):
            if lv.parent is not None:
                out[f"l{li}_parent"] = lv.parent
                out[f"l{li}_count"] = lv.child_count.astype(np.float32)
            for oi, o in enumerate(lv.orders):
                out[f"l{li}_o{oi}_perm"] = o.perm
                out[f"l{li}_o{oi}_inv"] = o.inverse
                out[f"l{li}_o{oi}_tok"] = o.tokens
                out[f"l{li}_o{oi}_mask"] = o.mask
        return out

    def save(self, path: str | Path) -> None:
        """Cache the inputs and the coarse points (np.savez, uncompressed for speed)."""
        np.savez(path, coarse_xyz=self.coarse_xyz, **self.as_arrays())


def load_cached(path: str | Path) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """(network inputs, coarse_xyz float64) as written by ``FrameGeometry.save``."""
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    return arrays, arrays.pop("coarse_xyz")


def input_names(cfg: GeometryConfig, xyz: bool = False) -> list[str]:
    """Names of the arrays a network built for ``cfg`` consumes, in a fixed order."""
    names = ["xyz"] if xyz else []
    for li in range(cfg.num_levels):
        if li > 0:
            names += [f"l{li}_parent", f"l{li}_count"]
        for oi in range(cfg.orders_per_level[li]):
            names += [f"l{li}_o{oi}_{s}" for s in ("perm", "inv", "tok", "mask")]
    return names


def validate_points(points: np.ndarray, cfg: GeometryConfig) -> np.ndarray:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be an (N, 3) array, got shape {pts.shape}")
    if not np.issubdtype(pts.dtype, np.number):
        raise ValueError(f"points must be numeric, got dtype {pts.dtype}")
    if not cfg.min_points <= len(pts) <= cfg.max_points:
        raise ValueError(f"need {cfg.min_points}..{cfg.max_points} points, got {len(pts)}")
    pts = pts.astype(np.float64)
    if not np.isfinite(pts).all():
        raise ValueError("points contain NaN or infinite values")
    return pts


def preprocess(points: np.ndarray, cfg: GeometryConfig) -> FrameGeometry:
    """The single preprocessing used by training, evaluation and serving."""
    pts = validate_points(points, cfg)
    xyz, grid, count, _ = voxelize(pts, cfg.voxel_size, cfg.grid_bits)
    levels = [Level(xyz=xyz, grid=grid, point_count=count, parent=None, child_count=None)]
    for _ in range(1, cfg.num_levels):
        p = pool(levels[-1].xyz, levels[-1].grid, levels[-1].point_count, cfg.grid_bits)
        levels.append(Level(p.xyz, p.grid, p.point_count, p.parent, p.child_count))
    for li, lv in enumerate(levels):
        bits = cfg.grid_bits - li  # pooled coordinates lose one bit per level
        for oi in range(cfg.orders_per_level[li]):
            name = cfg.orders[oi % len(cfg.orders)]
            perm, inverse = sort_order(order_code(lv.grid, bits, name))
            tokens, mask = window_tokens(lv.xyz[perm], cfg.half_windows[li])
            lv.orders.append(SerializedOrder(name, perm, inverse, tokens, mask))
    return FrameGeometry(config=cfg, levels=levels, num_points=len(pts))
