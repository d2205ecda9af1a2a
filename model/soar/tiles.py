"""Tiled maps: one map id and version made of overlapping cell-map tiles, each built alone.

A tiled package (``MAP_STORE/<map_id>/<version>/``) holds

    manifest.json        method "tiles"; ``tiles``: every tile's name, bounds and checksums
    tiles.json           the same tile list (the manifest's ``model.file``: its checksum is
                         what the store checks before serving, as for a single map's ONNX)
    tiles/<name>/        a complete cell-map package per tile (manifest, model.onnx, surface)

A tile's ``bounds`` ([xmin, ymin, xmax, ymax], world metres) is the area it answers for; it
was trained on the flights within ``margin`` metres around it, so neighbours overlap and a
scan near a border finds its geometry in either tile. Tiles load lazily and leave a bounded
cache by least-recent use. A query with a pose prior (``soar.pose.tracking.PosePrior``)
tries the tiles within 3 sigma of its position (the nearest one if none); without one, every
tile, keeping the best answer.

numpy only: the tile geometry, the plan and the package format. ``soar.mappkg.TiledMap``
serves such a package.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from soar.package import (
    MANIFEST_FILE,
    json_safe,
    read_manifest,
    sha256_file,
    staged_version,
    write_manifest,
)

METHOD = "tiles"
INDEX_FILE = "tiles.json"
TILES_DIR = "tiles"
PRIOR_SIGMAS = 3.0  # a tile is searched when its bounds come within this many sigma of the prior
DEFAULT_CACHE = 4  # tiles held loaded at once (SOAR_TILE_CACHE)


@dataclass(frozen=True)
class Tile:
    """One tile: the area it answers for, the margin its training reached beyond it, its files."""

    name: str
    bounds: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax (world metres)
    margin: float = 0.0

    def __post_init__(self) -> None:
        if not self.name or Path(self.name).name != self.name or self.name.startswith("."):
            raise ValueError(f"tile name {self.name!r} must be a plain file name")
        b = self.bounds
        if len(b) != 4 or not all(math.isfinite(v) for v in b) or not (b[0] < b[2] and b[1] < b[3]):
            raise ValueError(f"tile {self.name}: bounds {b} must be finite xmin < xmax, ymin < ymax")

    @property
    def trained_bounds(self) -> tuple[float, float, float, float]:
        m = self.margin
        return (self.bounds[0] - m, self.bounds[1] - m, self.bounds[2] + m, self.bounds[3] + m)

    def distance(self, x: float, y: float) -> float:
        """Horizontal distance from (x, y) to the tile's bounds (0 inside)."""
        dx = max(self.bounds[0] - x, 0.0, x - self.bounds[2])
        dy = max(self.bounds[1] - y, 0.0, y - self.bounds[3])
        return math.hypot(dx, dy)

    def contains(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Which of the points (N, 2) lie within the bounds grown by ``margin``."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        b = self.bounds
        return (
            (xy[:, 0] >= b[0] - margin)
            & (xy[:, 0] < b[2] + margin)
            & (xy[:, 1] >= b[1] - margin)
            & (xy[:, 1] < b[3] + margin)
        )

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "bounds": [float(v) for v in self.bounds], "margin": float(self.margin)}


def plan_tiles(xy: np.ndarray, size: float, overlap: float, prefix: str = "t") -> list[Tile]:
    """A grid of ``size``-metre tiles over the positions ``xy`` (N, 2), each trained ``overlap``
    metres beyond its bounds. The grid is centred on the positions' box, so a scene that fits
    one tile gets one tile; tiles with no position inside are left out."""
    if size <= 0 or overlap < 0:
        raise ValueError(f"tile size must be > 0 and overlap >= 0, got {size}, {overlap}")
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if not len(xy):
        raise ValueError("no positions to plan tiles over")
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    counts = np.maximum(1, np.ceil((hi - lo) / size - 1e-9)).astype(int)
    start = (lo + hi) / 2 - counts * size / 2
    tiles = []
    for i in range(counts[0]):
        for j in range(counts[1]):
            x0, y0 = start[0] + i * size, start[1] + j * size
            # The outer edges reach past the positions so every position falls in a tile.
            x1 = x0 + size + (1e-6 if i == counts[0] - 1 else 0.0)
            y1 = y0 + size + (1e-6 if j == counts[1] - 1 else 0.0)
            tile = Tile(f"{prefix}{i}-{j}", (x0, y0, x1, y1), overlap)
            if tile.contains(xy).any():
                tiles.append(tile)
    return tiles


# --- the package ------------------------------------------------------------------------------


def tile_entry(tile: Tile, package: Path) -> dict[str, Any]:
    """A tile's record in the tiled manifest: bounds, and the checksums of its package's files."""
    manifest = read_manifest(package)
    files = {MANIFEST_FILE: sha256_file(package / MANIFEST_FILE)}
    files[manifest["model"]["file"]] = manifest["model"]["sha256"]
    files.update({name: meta["sha256"] for name, meta in manifest.get("files", {}).items()})
    size = sum((package / name).stat().st_size for name in files)
    training = manifest.get("training", {})
    fit = training.get("fit", {})
    return {
        **tile.to_dict(),
        "dir": f"{TILES_DIR}/{tile.name}",
        "sha256": files,
        "bytes": int(size),
        "cells": training.get("cells"),
        "frames": training.get("frames"),
        "steps": fit.get("steps"),
        "cut_short": fit.get("cut_short"),
        "version": manifest["version"],
    }


def write_tiled_package(
    store: Path,
    manifest: dict[str, Any],
    tiles: Iterable[tuple[Tile, Path]],
    *,
    version: str | None = None,
) -> Path:
    """Write a tiled version atomically (built hidden, then renamed, as ``write_map_package``).

    ``manifest`` holds what the whole map shares (map id, sensor, limits, metrics ...); the tile
    list, the index file and the checksums are filled in here from each tile's package."""
    with staged_version(store, manifest, version) as (version, tmp, final):
        entries = []
        for tile, package in tiles:
            dst = tmp / TILES_DIR / tile.name
            if dst.exists():
                raise ValueError(f"tile {tile.name!r} is listed twice")
            shutil.copytree(package, dst)
            entries.append(tile_entry(tile, dst))
        if not entries:
            raise ValueError("a tiled map needs at least one tile")
        index = json.dumps(json_safe(entries), indent=2, sort_keys=True) + "\n"
        (tmp / INDEX_FILE).write_text(index)
        manifest = dict(manifest, version=version, method=METHOD, tiles=entries)
        manifest["model"] = {
            "file": INDEX_FILE,
            "sha256": sha256_file(tmp / INDEX_FILE),
            "bytes": sum(e["bytes"] for e in entries),
            "config": METHOD,
            "inputs": [],
            "outputs": [],
        }
        manifest["scene_centre"] = _centre(entries)
        write_manifest(tmp, manifest)
        for path in tmp.rglob("*"):
            if path.is_file():
                with open(path, "rb") as f:
                    os.fsync(f.fileno())
        for d in [tmp, *(p for p in tmp.rglob("*") if p.is_dir())]:
            os.chmod(d, 0o755)
    return final


def _centre(entries: list[dict[str, Any]]) -> list[float]:
    b = np.array([e["bounds"] for e in entries], dtype=np.float64)
    return [float((b[:, 0].min() + b[:, 2].max()) / 2), float((b[:, 1].min() + b[:, 3].max()) / 2), 0.0]
