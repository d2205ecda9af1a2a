"""Loading a cell map and localizing a scan in it: what the service and `soar localize` run.

``MapModel`` is one map version (``soar.package`` is the format): its ONNX head and surface
layer behind ``soar.pipeline.CellPipeline``, the steps that map building and evaluation run
too. It serves cell maps (manifest schema 2; schema 1 cell maps still load). A package of the
paper's network is refused with a message naming the optional ``soar_paper`` route that
evaluates it. The format's names are re-exported here for the service's convenience.
"""

from __future__ import annotations

import json
import os
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from soar.mapconfig import CellMapConfig
from soar.package import (
    DEFAULT_LIMITS,
    MANIFEST_FILE,
    MODEL_FILE,
    READABLE_SCHEMAS,
    SCHEMA_VERSION,
    MapError,
    json_safe,
    list_map_ids,
    list_versions,
    new_version,
    open_session,
    read_manifest,
    sha256_file,
    validate_manifest,
    validate_map_id,
    write_map_package,
)
from soar.pipeline import CellPipeline, DeadlineExceeded, check_deadline
from soar.pose.confidence import DEFAULT_THRESHOLD, status_for
from soar.pose.tracking import PosePrior
from soar.scan import PreparedScan, ScanLimits, prepare_scan
from soar.tiles import DEFAULT_CACHE, INDEX_FILE, METHOD, PRIOR_SIGMAS, TILES_DIR, Tile

if TYPE_CHECKING:
    from soar.geometry.gravity import GravityPrior

__all__ = [
    "DEFAULT_LIMITS",
    "MANIFEST_FILE",
    "MODEL_FILE",
    "READABLE_SCHEMAS",
    "SCHEMA_VERSION",
    "DeadlineExceeded",
    "Localization",
    "MapError",
    "MapModel",
    "ServedMap",
    "TiledMap",
    "json_safe",
    "list_map_ids",
    "list_versions",
    "load_map",
    "load_newest",
    "new_version",
    "open_map",
    "open_session",
    "read_manifest",
    "sha256_file",
    "validate_manifest",
    "validate_map_id",
    "write_map_package",
]


# --- loading and localizing ---------------------------------------------------------------

# The share of a map's anchors a query's first pass describes (``MapModel._localize_cells``).
EARLY_ANCHOR_SHARE = 0.5


@dataclass
class Localization:
    """The answer to one scan: pose (sensor -> map), support and confidence, stage timings."""

    success: bool
    pose: np.ndarray
    num_points: int
    num_correspondences: int
    num_inliers: int
    inlier_ratio: float
    confidence: float
    timings: dict[str, float] = field(default_factory=dict)
    stats: dict[str, float] = field(default_factory=dict)
    # Where the levelling gravity came from: "request" (the client's IMU), "scan" (estimated
    # from the points), "request_corrected" (the prior disagreed with the map and the scan was
    # re-levelled) or "none" (a 6-DoF solve without levelling).
    gravity_source: str = "none"
    # soar.pose.confidence.STATUSES: "localized" | "uncertain" | "failed".
    status: str = "failed"
    # "global" (searched the whole map) or "tracking" (near a pose prior).
    mode: str = "global"
    deskewed: bool = False
    points_dropped: int = 0  # returns not used: NaN, infinite or beyond the sensor's range
    # A tiled map's tiles searched, the one that answered first (empty for a single map).
    tiles: tuple[str, ...] = ()


class ManifestFacts:
    """What the service and clients read of a loaded map, from its manifest (single or tiled)."""

    manifest: dict[str, Any]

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


class MapModel(ManifestFacts):
    """A loaded map: ONNX session + manifest. ``localize`` is the whole query pipeline."""

    def __init__(
        self,
        version_dir: Path,
        *,
        threads: int | None = None,
        verify: bool = True,
        optimize: bool = True,
        wrap_session: Callable[[Any], Any] | None = None,
    ) -> None:
        """``wrap_session`` stands between the pipeline and its onnxruntime session (the service's
        head micro-batching); a tiled map gives it to every tile it loads."""
        self.path = Path(version_dir)
        self.manifest = read_manifest(self.path)
        method = str(self.manifest.get("method", "network"))
        if method != "cells":
            raise MapError(
                f"{self.path}: a map of the paper's network (method {method!r}); the served route "
                "takes cell maps only. Evaluate it with `soar paper eval --map ...` "
                "(pip install 'soar[paper]'), or build a cell map with `soar map build`"
            )
        self.session = open_session(
            self.path, self.manifest, threads=threads, verify=verify, optimize=optimize
        )
        if wrap_session is not None:
            self.session = wrap_session(self.session)
        self.files = self._check_files(verify)
        try:
            self.config = CellMapConfig.from_manifest(self.manifest)
            self.pipeline = CellPipeline(self.session, self.config, self.files)
        except (TypeError, ValueError, KeyError, OSError) as exc:
            raise MapError(f"{self.path}: bad cell-map parameters ({exc})") from None
        # Confidence at or above which a pose is "localized" (the map build writes it).
        self.confidence_threshold = self.config.confidence_threshold

    def use_confidence(self, conf4: Any, conf6: Any, threshold: float, track: Any = None) -> None:
        """Serve these confidence models and threshold: a build's calibration before its package is
        written, or a benchmark's recalibration. The pipeline reads them from its config."""
        extra = {"confidence4": conf4, "confidence6": conf6, "confidence_threshold": threshold}
        extra |= {} if track is None else {"confidence_track": track}
        self.config = replace(self.config, **extra)
        self.pipeline.config, self.confidence_threshold = self.config, threshold

    def _check_files(self, verify: bool) -> dict[str, Path]:
        """The package's extra files (name -> path), present and, with ``verify``, matching their sha256."""
        out: dict[str, Path] = {}
        listed = self.manifest.get("files", {})
        if not isinstance(listed, dict):
            raise MapError(f"{self.path}: manifest field 'files' must be an object")
        for name, meta in listed.items():
            path = self.path / str(name)
            if Path(str(name)).name != name or not path.is_file():
                raise MapError(f"{self.path}: package file {name!r} is missing")
            if verify and (not isinstance(meta, dict) or sha256_file(path) != meta.get("sha256")):
                raise MapError(f"{path}: checksum mismatch: the file is corrupt")
            out[str(name)] = path
        return out

    @property
    def method(self) -> str:
        """Always ``cells``: descriptors + cell head (the loader refuses anything else)."""
        return "cells"

    @property
    def model_bytes(self) -> int:
        """Bytes of the package's model and its extra files (what loading it costs)."""
        extra = sum(
            int(m.get("bytes", 0)) for m in self.manifest.get("files", {}).values() if isinstance(m, dict)
        )
        return int(self.manifest["model"].get("bytes", (self.path / MODEL_FILE).stat().st_size)) + extra

    @property
    def config_name(self) -> str:
        return str(self.manifest["model"].get("config", ""))

    def memory_bytes(self) -> int:
        """Estimate of resident memory: weights (held twice by onnxruntime while optimising) + arenas."""
        return 3 * self.model_bytes + 64 * 1024 * 1024

    def scan_limits(self, max_voxels: int | None = None) -> ScanLimits:
        """What this map takes of a scan (``max_voxels``: the server's budget, None in process)."""
        return replace(self.config.scan, max_voxels=max_voxels)

    def localize(
        self,
        points: np.ndarray | PreparedScan,
        *,
        deadline: float | None = None,
        seed: int = 0,
        gravity: GravityPrior | None = None,
        gravity_mode: str = "auto",
        pose_prior: PosePrior | None = None,
        times: np.ndarray | None = None,
        motion: Any = None,
        max_voxels: int | None = None,
    ) -> Localization:
        """Scan (sensor frame) -> pose in the map, with inlier ratio, confidence and timings.

        ``points`` as sent (prepared here: ``soar.scan``) or already a ``PreparedScan``. ``gravity``
        is the client's prior (IMU). ``gravity_mode``: ``auto`` uses the prior, else the scan's own
        estimate; ``scan`` ignores the prior; ``none`` solves 6-DoF on the sensor's axes.
        ``pose_prior`` (levelled scans) searches near it first and the whole map when that fails;
        ``Localization.mode`` says which. ``times`` (per-point seconds from the sweep's start) with
        ``motion`` (a soar.geometry.deskew.SweepMotion) deskew the scan before anything else; the
        pose is then the sensor's at per-point time 0 and ``Localization.deskewed`` is set.
        """
        scan = points
        if not isinstance(scan, PreparedScan):
            scan = prepare_scan(points, self.scan_limits(max_voxels), times=times, motion=motion)
        loc = self._localize_cells(scan, deadline, seed, gravity, gravity_mode, pose_prior)
        loc.deskewed = scan.deskewed
        loc.num_points = scan.sent
        loc.points_dropped = scan.dropped
        loc.timings["prepare_ms"] = scan.prepare_ms
        loc.timings["deskew_ms"] = scan.deskew_ms
        loc.timings["preprocess_ms"] += scan.prepare_ms
        return loc

    def _localize_cells(
        self,
        pts: PreparedScan,
        deadline: float | None,
        seed: int,
        gravity: GravityPrior | None,
        mode: str,
        pose_prior: PosePrior | None = None,
    ) -> Localization:
        """Half the anchors first; the whole scan only when that answer is not LOCALIZED.

        An anchor's descriptor depends on the neighbours, not on the other anchors, so the first
        pass's anchors (an even subset) are described exactly as in the full pass, at half the cost
        of the descriptors, the head and the scoring. Fewer anchors give fewer inliers, which lower
        the calibrated confidence (``log_inliers``), never raise it: a first answer that reaches
        the map's threshold anyway stands; any other is solved again with every anchor, and the
        request pays for both passes."""
        check_deadline(deadline, "localization")
        cfg = self.pipeline.descriptors
        early = max(cfg.min_anchors, int(cfg.max_anchors * EARLY_ANCHOR_SHARE))
        kwargs: dict[str, Any] = {"mode": mode, "seed": seed, "deadline": deadline, "pose_prior": pose_prior}
        first = self.pipeline.localize(pts, gravity, max_anchors=early, **kwargs)
        loc = self._answer(first, pts)
        described = len(first.descriptors.anchors) if first.descriptors is not None else early
        if loc.status != "localized" and described >= early:
            # The registration from a prior, if any, was tried by the first pass.
            full = self._answer(self.pipeline.localize(pts, gravity, register=False, **kwargs), pts)
            full.timings = {k: v + loc.timings.get(k, 0.0) for k, v in full.timings.items()}
            loc = full
        check_deadline(deadline, "the response")
        return loc

    def _answer(self, solved: Any, pts: PreparedScan) -> Localization:
        res = solved.result
        anchors = len(solved.descriptors.anchors) if solved.descriptors is not None else 0
        confidence = self.pipeline.confidence(solved)
        return Localization(
            success=bool(res.success),
            pose=np.asarray(solved.pose if res.success else np.eye(4), dtype=np.float64),
            num_points=len(pts),
            num_correspondences=int(res.num_correspondences),
            num_inliers=int(res.num_inliers),
            inlier_ratio=float(res.inlier_ratio),
            confidence=confidence,
            status=status_for(bool(res.success), confidence, self.confidence_threshold),
            timings={
                "preprocess_ms": solved.timings.get("gravity_ms", 0.0)
                + solved.timings.get("describe_ms", 0.0),
                "inference_ms": solved.timings.get("inference_ms", 0.0),
                "solver_ms": sum(
                    solved.timings.get(k, 0.0) for k in ("solver_ms", "refine_ms", "register_ms")
                ),
                "refine_ms": solved.timings.get("refine_ms", 0.0),
                "register_ms": solved.timings.get("register_ms", 0.0),
            },
            stats=dict(res.stats) | {"anchors": float(anchors)},
            gravity_source=solved.gravity_source,
            mode=solved.mode,
        )

    def warmup(self) -> None:
        """One full query on a synthetic scan, so the first real request pays no start-up cost."""
        from soar.warmup import synthetic_scan

        self.localize(synthetic_scan(max(self.config.scan.min_points, 4000), seed=0))


def load_map(version_dir: Path, **kwargs: Any) -> ServedMap:
    """Load and validate one map version; raises MapError with a clear message.

    A tiled map (manifest method ``tiles``) gives a ``TiledMap``, which loads its
    tiles on demand and answers like a ``MapModel``."""
    version_dir = Path(version_dir)
    if not version_dir.is_dir():
        raise MapError(f"{version_dir}: no such map version")
    if read_manifest(version_dir).get("method") == "tiles":
        return TiledMap(version_dir, **kwargs)
    return MapModel(version_dir, **kwargs)


def load_newest(store: Path, map_id: str, **kwargs: Any) -> ServedMap:
    """The newest version of a map that validates (older ones are tried in turn)."""
    errors = []
    for version in reversed(list_versions(store, map_id)):
        try:
            return load_map(Path(store) / map_id / version, **kwargs)
        except MapError as exc:
            errors.append(str(exc))
    if not errors:
        raise MapError(f"map {map_id!r} has no versions in {store}")
    raise MapError(f"no valid version of map {map_id!r}: " + "; ".join(errors))


def open_map(path: Path, **kwargs: Any) -> ServedMap:
    """A map version directory, or a map directory (its newest valid version, as the service picks)."""
    path = Path(path)
    if (path / MANIFEST_FILE).is_file():
        return load_map(path, **kwargs)
    try:
        return load_newest(path.parent, path.name, **kwargs)
    except ValueError as exc:  # a directory name that is no map id
        raise MapError(f"{path}: neither a map version (no {MANIFEST_FILE}) nor a map ({exc})") from None


# --- tiled maps --------------------------------------------------------------------------


class TiledMap(ManifestFacts):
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
        self.confidence_threshold = float(self.manifest.get("confidence_threshold", DEFAULT_THRESHOLD))

    # -- what the service reads (map id, version, voxel, sensor, metrics: ManifestFacts) ----------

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
        model = MapModel(tile_dir, verify=self.verify, **self.tile_kwargs)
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

    def localize(
        self, points: np.ndarray | PreparedScan, *, pose_prior: PosePrior | None = None, **kwargs: Any
    ) -> Localization:
        """The best answer of the tiles searched (success, then confidence, then inliers).

        With a prior the selected tiles are searched nearest first and the search stops at the
        first "localized" answer: the tile under the prior almost always holds the scan, so a
        query costs one tile's search however many tiles 3 sigma reaches. Without a prior every
        tile is searched. The scan is prepared once; the prior also goes to each tile (it searches
        near it first), with ``kwargs`` (deadline, seed, gravity ...). ``tiles`` names the tiles
        searched, the answering one first."""
        t0 = time.perf_counter()
        names = self.select(pose_prior)
        best, best_key, searched = None, None, []
        first = self.tile(names[0])
        # Prepared once with the first tile's limits (a tiled build gives every tile the same).
        times, motion, max_voxels = (kwargs.pop(k, None) for k in ("times", "motion", "max_voxels"))
        scan = points
        if not isinstance(scan, PreparedScan):
            scan = prepare_scan(points, first.scan_limits(max_voxels), times=times, motion=motion)
        for name in names:
            loc = self.tile(name).localize(scan, pose_prior=pose_prior, **kwargs)
            searched.append(name)
            key = (bool(loc.success), float(loc.confidence), int(loc.num_inliers))
            if best_key is None or key > best_key:
                best, best_key, answered = loc, key, name
            if pose_prior is not None and loc.status == "localized":
                break
        assert best is not None
        best.tiles = (answered, *(n for n in searched if n != answered))
        best.timings = dict(best.timings, tiles_ms=(time.perf_counter() - t0) * 1e3)
        return best

    def predict(self, points: np.ndarray) -> Any:
        raise MapError("a tiled map answers whole queries (localize), not raw correspondences")

    def warmup(self) -> None:
        self.tile(self.tiles[0].name).warmup()


# What the service, evaluation and the CLI hold of a loaded map: single or tiled, one interface.
ServedMap = MapModel | TiledMap
