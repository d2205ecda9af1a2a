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

numpy only (onnxruntime through ``soar.mappkg``): the service imports this.
"""

from __future__ import annotations

import inspect
import json
import math
import os
import shutil
import tempfile
import time
from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from soar.mappkg import (
    MANIFEST_FILE,
    MapError,
    MapModel,
    json_safe,
    load_map,
    new_version,
    read_manifest,
    sha256_file,
    validate_manifest,
    validate_map_id,
)
from soar.pose.tracking import PosePrior
from soar_client.names import check_version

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
    map_id = validate_map_id(manifest["map_id"])
    version = version or manifest.get("version") or new_version()
    check_version(version)
    root = Path(store) / map_id
    root.mkdir(parents=True, exist_ok=True)
    final = root / version
    if final.exists():
        raise FileExistsError(f"{final} already exists")
    tmp = Path(tempfile.mkdtemp(prefix=f".{version}.", dir=root))
    try:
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
        validate_manifest(manifest)
        text = json.dumps(json_safe(manifest), indent=2, sort_keys=True, allow_nan=False)
        (tmp / MANIFEST_FILE).write_text(text + "\n")
        for path in tmp.rglob("*"):
            if path.is_file():
                with open(path, "rb") as f:
                    os.fsync(f.fileno())
        for d in [tmp, *(p for p in tmp.rglob("*") if p.is_dir())]:
            os.chmod(d, 0o755)
        os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def _centre(entries: list[dict[str, Any]]) -> list[float]:
    b = np.array([e["bounds"] for e in entries], dtype=np.float64)
    return [float((b[:, 0].min() + b[:, 2].max()) / 2), float((b[:, 1].min() + b[:, 3].max()) / 2), 0.0]


# --- serving ------------------------------------------------------------------------------------


class TiledMap:
    """A loaded tiled map: the tile index, and tiles loaded on demand into an LRU cache.

    Offers what the service and evaluation read of a ``MapModel`` (map id, version, sensor,
    limits, metrics, memory, ``localize``), so a store serves it under one map id."""

    method = METHOD

    def __init__(
        self, version_dir: Path, *, cache_size: int | None = None, verify: bool = True, **tile_kwargs: Any
    ) -> None:
        self.path = Path(version_dir)
        self.manifest = read_manifest(self.path)
        if self.manifest.get("method") != METHOD:
            raise MapError(f"{self.path}: not a tiled map")
        index = self.path / INDEX_FILE
        if not index.is_file():
            raise MapError(f"{self.path}: the tile index {INDEX_FILE} is missing")
        if verify and sha256_file(index) != self.manifest["model"]["sha256"]:
            raise MapError(f"{index}: checksum mismatch: the tile index is corrupt")
        try:
            listed = json.loads(index.read_text())
            self.tiles = [Tile(e["name"], tuple(e["bounds"]), float(e.get("margin", 0.0))) for e in listed]
        except (ValueError, KeyError, TypeError) as exc:
            raise MapError(f"{index}: bad tile index ({exc})") from None
        if listed != self.manifest.get("tiles"):
            raise MapError(f"{self.path}: the manifest's tiles differ from {INDEX_FILE}")
        if not self.tiles:
            raise MapError(f"{self.path}: a tiled map without tiles")
        self.entries = {e["name"]: e for e in listed}
        for e in listed:
            if Path(e["dir"]).parts != (TILES_DIR, e["name"]):
                raise MapError(f"{self.path}: tile {e['name']!r} has a bad directory {e['dir']!r}")
        env = int(os.environ.get("SOAR_TILE_CACHE", DEFAULT_CACHE))
        self.cache_size = max(1, cache_size if cache_size is not None else env)
        self.verify = verify
        self.tile_kwargs = tile_kwargs
        self._cache: OrderedDict[str, MapModel] = OrderedDict()
        self.loads = 0  # tiles loaded so far (evictions make a tile load again)
        self.limits = dict(self.manifest["limits"])
        self.centre = np.asarray(self.manifest["scene_centre"], dtype=np.float64)
        self.confidence_threshold = float(self.manifest.get("confidence_threshold", 0.5))

    # -- what the service reads ---------------------------------------------------------------------
    @property
    def map_id(self) -> str:
        return self.manifest["map_id"]

    @property
    def version(self) -> str:
        return self.manifest["version"]

    @property
    def voxel_size(self) -> float:
        return float(self.manifest["geometry"]["voxel_size"])

    @property
    def sensor(self) -> dict[str, Any]:
        return self.manifest["sensor"]

    @property
    def metrics(self) -> dict[str, float]:
        return {k: float(v) for k, v in self.manifest["metrics"].items() if isinstance(v, int | float)}

    @property
    def config_name(self) -> str:
        return METHOD

    @property
    def model_bytes(self) -> int:
        return int(sum(e["bytes"] for e in self.entries.values()))

    def memory_bytes(self) -> int:
        """Resident estimate: the largest tiles the cache can hold at once, as ``MapModel`` counts one."""
        sizes = sorted((int(e["bytes"]) for e in self.entries.values()), reverse=True)
        return int(sum(3 * s + 64 * 1024 * 1024 for s in sizes[: self.cache_size]))

    @property
    def loaded(self) -> list[str]:
        """Names of the tiles in the cache, least recently used first."""
        return list(self._cache)

    @property
    def pipeline(self) -> Any:
        """A cell pipeline (evaluation asks whether this is a cell map): the newest tile's."""
        name = next(reversed(self._cache)) if self._cache else self.tiles[0].name
        return self.tile(name).pipeline

    # -- tiles -----------------------------------------------------------------------------------
    def tile(self, name: str) -> MapModel:
        """The tile's loaded map, loading it (and evicting the least recently used) if needed."""
        if name in self._cache:
            self._cache.move_to_end(name)
            return self._cache[name]
        entry = self.entries.get(name)
        if entry is None:
            raise KeyError(f"map {self.map_id!r} has no tile {name!r}")
        tile_dir = self.path / entry["dir"]
        if self.verify:
            digest = sha256_file(tile_dir / MANIFEST_FILE) if (tile_dir / MANIFEST_FILE).is_file() else None
            if digest != entry["sha256"].get(MANIFEST_FILE):
                raise MapError(f"{tile_dir}: tile manifest missing or its checksum differs from the index")
        model = load_map(tile_dir, verify=self.verify, **self.tile_kwargs)
        self.loads += 1
        self._cache[name] = model
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return model

    def select(self, pose_prior: PosePrior | None = None) -> list[str]:
        """The tiles a query searches: near the prior (nearest first), else all of them."""
        if pose_prior is None:
            return [t.name for t in self.tiles]
        x, y = (float(v) for v in pose_prior.position[:2])  # PosePrior checks them finite
        sigma = float(pose_prior.sigma_m)
        dist = sorted((t.distance(x, y), t.name) for t in self.tiles)
        near = [name for d, name in dist if d <= PRIOR_SIGMAS * sigma]
        return near or [dist[0][1]]

    def localize(self, points: np.ndarray, *, pose_prior: PosePrior | None = None, **kwargs: Any) -> Any:
        """The best answer of the selected tiles (success, then confidence, then inliers).

        The prior also goes to each tile (it searches near it first); ``kwargs`` too (deadline,
        seed, gravity ...)."""
        t0 = time.perf_counter()
        names = self.select(pose_prior)
        best, best_key = None, None
        for name in names:
            model = self.tile(name)
            # The service hands over what it has (motion, ...) to a model that takes **kwargs;
            # a tile gets the arguments its own localize takes, as the service would give it.
            accepted = inspect.signature(model.localize).parameters
            args = {k: v for k, v in kwargs.items() if k in accepted}
            loc = model.localize(points, pose_prior=pose_prior, **args)
            key = (bool(loc.success), float(loc.confidence), int(loc.num_inliers))
            if best_key is None or key > best_key:
                best, best_key, answered = loc, key, name
        assert best is not None
        best.tiles = (answered, *(n for n in names if n != answered))
        best.timings = dict(best.timings, tiles_ms=(time.perf_counter() - t0) * 1e3)
        return best

    def predict(self, points: np.ndarray) -> Any:
        raise MapError("a tiled map answers whole queries (localize), not raw correspondences")

    def warmup(self) -> None:
        self.tile(self.tiles[0].name).warmup()
