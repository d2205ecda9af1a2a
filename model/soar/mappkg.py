"""Map packages: the on-disk unit the service serves, and its loader.

A map package is ``MAP_STORE/<map_id>/<version>/`` holding ``model.onnx`` and
``manifest.json`` (see docs/design.md). This module needs only numpy and onnxruntime: it
is the engine of the service and of ``soar localize``. It runs exactly the steps of
training and evaluation: ``soar.geometry.preprocess`` -> network -> ``soar.pose.solve_pose``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from soar.pose.confidence import DEFAULT_THRESHOLD, status_for
from soar_client.names import check_map_id, check_version, is_map_id, is_version

if TYPE_CHECKING:
    from soar.geometry.gravity import GravityPrior

SCHEMA_VERSION = 1
MODEL_FILE = "model.onnx"
MANIFEST_FILE = "manifest.json"
DEFAULT_LIMITS = {"min_points": 100, "max_points": 400_000}


class MapError(Exception):
    """A map package that cannot be served: missing, malformed or corrupt."""


class DeadlineExceeded(TimeoutError):
    """The request's deadline passed; the remaining stages were not run."""


def validate_map_id(map_id: str) -> str:
    """Return ``map_id`` if it is a safe store key (no path traversal), else raise ValueError.

    The rule is ``soar_client.names``, the one the service and the client apply."""
    return check_map_id(map_id)


def new_version() -> str:
    """A version name that sorts by creation time (UTC, microseconds)."""
    return datetime.now(UTC).strftime("%Y%m%dT%H%M%S%fZ")


def list_versions(store: Path, map_id: str) -> list[str]:
    """Version directories of a map, oldest first. Hidden (in-progress) directories are skipped."""
    root = Path(store) / validate_map_id(map_id)
    if not root.is_dir():
        return []
    names = [p.name for p in root.iterdir() if p.is_dir() and is_version(p.name)]
    return sorted(names)


def list_map_ids(store: Path) -> list[str]:
    """Map ids present in a store (directories with a valid id)."""
    store = Path(store)
    if not store.is_dir():
        return []
    return sorted(p.name for p in store.iterdir() if p.is_dir() and is_map_id(p.name))


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# --- manifest ---------------------------------------------------------------------------

_REQUIRED: dict[str, type | tuple[type, ...]] = {
    "schema_version": int,
    "map_id": str,
    "version": str,
    "model": dict,
    "geometry": dict,
    "scene_centre": list,
    "ransac": dict,
    "confidence": dict,
    "sensor": dict,
    "limits": dict,
    "metrics": dict,
}


def validate_manifest(manifest: Any, *, where: str = "manifest") -> dict[str, Any]:
    """Check the manifest's schema; raise MapError naming the first problem."""
    if not isinstance(manifest, dict):
        raise MapError(f"{where}: not a JSON object")
    for key, kind in _REQUIRED.items():
        if key not in manifest:
            raise MapError(f"{where}: missing field {key!r}")
        if not isinstance(manifest[key], kind):
            raise MapError(f"{where}: field {key!r} has the wrong type")
    if manifest["schema_version"] != SCHEMA_VERSION:
        raise MapError(f"{where}: schema_version {manifest['schema_version']} is not {SCHEMA_VERSION}")
    try:
        validate_map_id(manifest["map_id"])
    except ValueError as exc:
        raise MapError(f"{where}: {exc}") from None
    model = manifest["model"]
    for key in ("file", "sha256", "inputs", "outputs"):
        if key not in model:
            raise MapError(f"{where}: model.{key} is missing")
    if Path(model["file"]).name != model["file"]:
        raise MapError(f"{where}: model.file must be a plain file name")
    centre = manifest["scene_centre"]
    if len(centre) != 3 or not all(isinstance(c, int | float) and math.isfinite(c) for c in centre):
        raise MapError(f"{where}: scene_centre must be three finite numbers")
    limits = manifest["limits"]
    if not (0 < int(limits.get("min_points", 1)) <= int(limits.get("max_points", 1))):
        raise MapError(f"{where}: limits must satisfy 0 < min_points <= max_points")
    if "voxel_size" not in manifest["geometry"]:
        raise MapError(f"{where}: geometry.voxel_size is missing")
    return manifest


def read_manifest(version_dir: Path) -> dict[str, Any]:
    path = Path(version_dir) / MANIFEST_FILE
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise MapError(f"{version_dir}: no {MANIFEST_FILE}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MapError(f"{path}: unreadable manifest ({exc})") from None
    return validate_manifest(manifest, where=str(path))


# --- writing ----------------------------------------------------------------------------


def json_safe(obj: Any) -> Any:
    """NaN and infinity (e.g. the median error of a sequence with no solved frame) -> null,
    recursively, so the JSON is strict. numpy scalars become Python numbers and numpy arrays
    nested lists first, so ``np.float32("nan")`` is caught too (it is no ``float``).
    Used for manifests, evaluation reports and benchmarks."""
    if isinstance(obj, np.ndarray):
        obj = obj.tolist()
    elif isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


def write_map_package(
    store: Path,
    manifest: dict[str, Any],
    model_path: Path,
    *,
    version: str | None = None,
    extra_files: dict[str, Path] | None = None,
) -> Path:
    """Write a version atomically: build it in a hidden directory, then rename into place.

    ``extra_files`` (name -> source) are copied beside the model and listed with their sha256
    in ``manifest["files"]`` (a cell map's ``surface.npz``).

    A reader never sees a half-written version: ``list_versions`` skips hidden directories
    and ``rename`` within one file system is atomic.
    """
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
        shutil.copyfile(model_path, tmp / MODEL_FILE)
        manifest = dict(manifest)
        manifest["version"] = version
        manifest["model"] = dict(manifest["model"], file=MODEL_FILE, sha256=sha256_file(tmp / MODEL_FILE))
        manifest["model"]["bytes"] = (tmp / MODEL_FILE).stat().st_size
        files = dict(manifest.get("files", {}))
        for name, src in (extra_files or {}).items():
            if Path(name).name != name or name in (MODEL_FILE, MANIFEST_FILE):
                raise ValueError(f"invalid package file name {name!r}")
            shutil.copyfile(src, tmp / name)
            files[name] = {"sha256": sha256_file(tmp / name), "bytes": (tmp / name).stat().st_size}
        if files:
            manifest["files"] = files
        validate_manifest(manifest)
        text = json.dumps(json_safe(manifest), indent=2, sort_keys=True, allow_nan=False)
        (tmp / MANIFEST_FILE).write_text(text + "\n")
        for name in (MODEL_FILE, MANIFEST_FILE, *files):
            with open(tmp / name, "rb") as f:
                os.fsync(f.fileno())
        os.chmod(tmp, 0o755)
        os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


# --- loading and localizing ---------------------------------------------------------------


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


def check_points(points: Any, limits: dict[str, int]) -> np.ndarray:
    """Validate a scan: (N, 3) finite numbers within the map's point limits -> float32."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"points must be numbers, got dtype {arr.dtype}")
    n = arr.shape[0]
    if n == 0:
        raise ValueError("the scan is empty")
    if n < limits["min_points"]:
        raise ValueError(f"the scan has {n} points; this map needs at least {limits['min_points']}")
    if n > limits["max_points"]:
        raise ValueError(f"the scan has {n} points; this map accepts at most {limits['max_points']}")
    arr = arr.astype(np.float32, copy=False)
    if not np.isfinite(arr).all():
        raise ValueError("the scan contains NaN or infinite coordinates")
    return arr


def _check_deadline(deadline: float | None, stage: str) -> None:
    if deadline is not None and time.monotonic() > deadline:
        raise DeadlineExceeded(f"deadline exceeded before {stage}")


class MapModel:
    """A loaded map: ONNX session + manifest. ``localize`` is the whole query pipeline."""

    def __init__(
        self, version_dir: Path, *, threads: int | None = None, verify: bool = True, optimize: bool = True
    ) -> None:
        import onnxruntime as ort

        from soar.geometry import GeometryConfig
        from soar.pose import Confidence, RansacParams

        self.path = Path(version_dir)
        self.manifest = read_manifest(self.path)
        model = self.manifest["model"]
        model_path = self.path / model["file"]
        if not model_path.is_file():
            raise MapError(f"{self.path}: model file {model['file']} is missing")
        if verify:
            digest = sha256_file(model_path)
            if digest != model["sha256"]:
                raise MapError(
                    f"{model_path}: checksum mismatch (sha256 {digest[:12]}..., manifest says "
                    f"{model['sha256'][:12]}...): the model file is corrupt"
                )
        self.files = self._check_files(verify)
        try:
            self.geometry = GeometryConfig.from_dict(self.manifest["geometry"])
            self.ransac = RansacParams.from_dict(self.manifest["ransac"])
            self.confidence = Confidence.from_dict(self.manifest["confidence"])
        except (TypeError, ValueError, KeyError) as exc:
            raise MapError(f"{self.path}: bad manifest parameters ({exc})") from None
        opts = ort.SessionOptions()
        opts.graph_optimization_level = (
            ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            if optimize
            else ort.GraphOptimizationLevel.ORT_DISABLE_ALL
        )
        threads = threads if threads is not None else int(os.environ.get("SOAR_ORT_THREADS", "0"))
        if threads > 0:
            opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(str(model_path), opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types for bad graphs
            raise MapError(f"{model_path}: onnxruntime cannot load the model ({exc})") from None
        self.input_names = [i.name for i in self.session.get_inputs()]
        missing = set(model["inputs"]) ^ set(self.input_names)
        if missing:
            raise MapError(f"{model_path}: graph inputs do not match the manifest ({sorted(missing)})")
        self.centre = np.asarray(self.manifest["scene_centre"], dtype=np.float64)
        self.limits = {**DEFAULT_LIMITS, **self.manifest["limits"]}
        # Confidence at or above which a pose is "localized" (the map build writes it).
        self.confidence_threshold = float(self.manifest.get("confidence_threshold", DEFAULT_THRESHOLD))
        self.pipeline = None
        if self.method == "cells":
            from soar.pipeline import CellPipeline

            try:
                self.pipeline = CellPipeline(self.session, self.manifest, self.files)
            except (TypeError, ValueError, KeyError, OSError) as exc:
                raise MapError(f"{self.path}: bad cell-map parameters ({exc})") from None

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
        """``cells`` (descriptors + cell head, the default build) or ``network`` (the paper's network)."""
        return str(self.manifest.get("method", "network"))

    # Descriptive attributes the service and clients need.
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

    def predict(self, points: np.ndarray):
        """Network only: scene-coordinate correspondences for a scan (used by evaluation).

        A cell map gives its top-1 candidates, levelled with the scan's own gravity estimate.
        """
        from soar.geometry import Correspondences, preprocess

        if self.pipeline is not None:
            pts = check_points(points, self.limits)
            down, _ = self.pipeline.gravity(pts, None, "scan")
            from soar.geometry.descriptors import describe

            desc = describe(pts, down, self.pipeline.descriptors)
            xyz, _ = self.pipeline.predict(desc)
            return Correspondences(src=desc.anchors @ desc.levelling, dst=xyz[:, 0])
        geo = preprocess(check_points(points, self.limits), self.geometry)
        return self._correspondences(geo)

    def _correspondences(self, geo):
        from soar.geometry import Correspondences

        arrays = geo.as_arrays()
        feeds = {name: arrays[name] for name in self.input_names}
        (offsets,) = self.session.run(["offsets"], feeds)
        dst = offsets.astype(np.float64) + self.centre
        return Correspondences(src=np.asarray(geo.coarse_xyz, dtype=np.float64), dst=dst)

    def localize(
        self,
        points: np.ndarray,
        *,
        deadline: float | None = None,
        seed: int = 0,
        gravity: GravityPrior | None = None,
        gravity_mode: str = "auto",
        times: np.ndarray | None = None,
        motion: Any = None,
    ) -> Localization:
        """Scan (sensor frame) -> pose in the map, with inlier ratio, confidence and timings.

        ``gravity`` is the client's prior (IMU). ``gravity_mode``: ``auto`` uses the prior, else the
        scan's own estimate; ``scan`` ignores the prior; ``none`` solves 6-DoF on the sensor's axes.
        ``times`` (per-point seconds from the sweep's start) with ``motion`` (a
        soar.geometry.deskew.SweepMotion) deskew the scan before anything else; the pose is then
        the sensor's at per-point time 0 and ``Localization.deskewed`` is set.
        """
        from soar.geometry import preprocess
        from soar.pose import solve_pose

        pts = check_points(points, self.limits)
        t_d = time.perf_counter()
        deskewed = False
        if times is not None or motion is not None:
            from soar.geometry.deskew import check_times, deskew

            t = check_times(times, len(pts)) if times is not None else None
            if t is not None and motion is not None:
                pts = deskew(pts, t, motion)
                deskewed = True
        deskew_ms = (time.perf_counter() - t_d) * 1e3
        if self.pipeline is not None:
            loc = self._localize_cells(pts, deadline, seed, gravity, gravity_mode)
            loc.deskewed = deskewed
            loc.timings["deskew_ms"] = deskew_ms
            return loc
        _check_deadline(deadline, "preprocessing")
        t0 = time.perf_counter()
        geo = preprocess(pts, self.geometry)
        t1 = time.perf_counter()
        _check_deadline(deadline, "inference")
        corr = self._correspondences(geo)
        t2 = time.perf_counter()
        _check_deadline(deadline, "pose solving")
        result = solve_pose(corr.src, corr.dst, self.ransac, seed=seed)
        t3 = time.perf_counter()
        confidence = float(self.confidence.predict(result.stats)) if result.success else 0.0
        return Localization(
            success=bool(result.success),
            pose=np.asarray(result.pose, dtype=np.float64),
            num_points=int(pts.shape[0]),
            num_correspondences=int(result.num_correspondences),
            num_inliers=int(result.num_inliers),
            inlier_ratio=float(result.inlier_ratio),
            confidence=confidence,
            status=status_for(bool(result.success), confidence, self.confidence_threshold),
            timings={
                "preprocess_ms": (t1 - t0) * 1e3,
                "inference_ms": (t2 - t1) * 1e3,
                "solver_ms": (t3 - t2) * 1e3,
                "deskew_ms": deskew_ms,
            },
            stats=dict(result.stats),
            deskewed=deskewed,
        )

    def _localize_cells(
        self, pts: np.ndarray, deadline: float | None, seed: int, gravity: GravityPrior | None, mode: str
    ) -> Localization:
        _check_deadline(deadline, "localization")
        assert self.pipeline is not None
        solved = self.pipeline.localize(pts, gravity, mode=mode, seed=seed)
        _check_deadline(deadline, "the response")
        res = solved.result
        confidence = self.pipeline.confidence(solved)
        return Localization(
            success=bool(res.success),
            pose=np.asarray(solved.pose if res.success else np.eye(4), dtype=np.float64),
            num_points=int(pts.shape[0]),
            num_correspondences=int(res.num_correspondences),
            num_inliers=int(res.num_inliers),
            inlier_ratio=float(res.inlier_ratio),
            confidence=confidence,
            status=status_for(bool(res.success), confidence, self.confidence_threshold),
            timings={
                "preprocess_ms": solved.timings.get("gravity_ms", 0.0)
                + solved.timings.get("describe_ms", 0.0),
                "inference_ms": solved.timings.get("inference_ms", 0.0),
                "solver_ms": solved.timings.get("solver_ms", 0.0) + solved.timings.get("refine_ms", 0.0),
            },
            stats=dict(res.stats),
            gravity_source=solved.gravity_source,
        )

    def warmup(self) -> None:
        """One full query on a synthetic scan, so the first real request pays no start-up cost."""
        from soar.warmup import synthetic_scan

        self.localize(synthetic_scan(max(self.limits["min_points"], 4000), seed=0))


def load_map(version_dir: Path, **kwargs: Any) -> MapModel:
    """Load and validate one map version; raises MapError with a clear message."""
    version_dir = Path(version_dir)
    if not version_dir.is_dir():
        raise MapError(f"{version_dir}: no such map version")
    return MapModel(version_dir, **kwargs)


def load_newest(store: Path, map_id: str, **kwargs: Any) -> MapModel:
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


def open_map(path: Path, **kwargs: Any) -> MapModel:
    """A map version directory, or a map directory (its newest valid version, as the service picks)."""
    path = Path(path)
    if (path / MANIFEST_FILE).is_file():
        return load_map(path, **kwargs)
    try:
        return load_newest(path.parent, path.name, **kwargs)
    except ValueError as exc:  # a directory name that is no map id
        raise MapError(f"{path}: neither a map version (no {MANIFEST_FILE}) nor a map ({exc})") from None
