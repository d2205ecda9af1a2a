"""Map packages on disk: the format, its manifest, writer, reader and listing (no loader).

A map package is ``MAP_STORE/<map_id>/<version>/`` holding ``model.onnx``, ``surface.npz`` and
``manifest.json`` (see docs/design.md); versions are written atomically. This module needs
numpy and onnxruntime only and imports nothing of the route: map building, evaluation and
the paper network's packages use it, and ``soar.mappkg`` loads cell maps on top of it.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from soar_client.jsontext import json_safe  # re-exported: manifests, reports, benchmarks
from soar_client.names import check_map_id, check_version, is_map_id, is_version

SCHEMA_VERSION = 2
# Schema 1 is the same layout with the paper network's packages still allowed beside cell maps.
READABLE_SCHEMAS = (1, 2)
MODEL_FILE = "model.onnx"
MANIFEST_FILE = "manifest.json"
DEFAULT_LIMITS = {"min_points": 100, "max_points": 400_000}


class MapError(Exception):
    """A map package that cannot be served: missing, malformed or corrupt."""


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
    if manifest["schema_version"] not in READABLE_SCHEMAS:
        got = manifest["schema_version"]
        raise MapError(f"{where}: schema_version {got} is not one of {READABLE_SCHEMAS}")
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


@contextmanager
def staged_version(
    store: Path, manifest: dict[str, Any], version: str | None
) -> Iterator[tuple[str, Path, Path]]:
    """(version name, hidden directory to fill, final directory) of a new map version.

    The hidden directory is renamed into place when the block ends cleanly and removed when it
    raises, so a reader never sees a half-written version (``list_versions`` skips hidden
    directories; ``rename`` within one file system is atomic)."""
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
        yield version, tmp, final
        os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_manifest(version_dir: Path, manifest: dict[str, Any]) -> None:
    """Validate ``manifest`` and write it as strict JSON into ``version_dir``."""
    validate_manifest(manifest)
    text = json.dumps(json_safe(manifest), indent=2, sort_keys=True, allow_nan=False)
    (Path(version_dir) / MANIFEST_FILE).write_text(text + "\n")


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
    with staged_version(store, manifest, version) as (version, tmp, final):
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
        write_manifest(tmp, manifest)
        for name in (MODEL_FILE, MANIFEST_FILE, *files):
            with open(tmp / name, "rb") as f:
                os.fsync(f.fileno())
        os.chmod(tmp, 0o755)
    return final


def open_session(
    version_dir: Path, manifest: dict[str, Any], *, threads: int | None, verify: bool, optimize: bool
) -> Any:
    """The package's ONNX graph as an onnxruntime session, its file checked against the manifest."""
    import onnxruntime as ort

    model = manifest["model"]
    model_path = Path(version_dir) / model["file"]
    if not model_path.is_file():
        raise MapError(f"{version_dir}: model file {model['file']} is missing")
    if verify:
        digest = sha256_file(model_path)
        if digest != model["sha256"]:
            raise MapError(
                f"{model_path}: checksum mismatch (sha256 {digest[:12]}..., manifest says "
                f"{model['sha256'][:12]}...): the model file is corrupt"
            )
    opts = ort.SessionOptions()
    opts.graph_optimization_level = (
        ort.GraphOptimizationLevel.ORT_ENABLE_ALL if optimize else ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    )
    threads = threads if threads is not None else int(os.environ.get("SOAR_ORT_THREADS", "0"))
    if threads > 0:
        opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    try:
        session = ort.InferenceSession(str(model_path), opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types for bad graphs
        raise MapError(f"{model_path}: onnxruntime cannot load the model ({exc})") from None
    names = [i.name for i in session.get_inputs()]
    missing = set(model["inputs"]) ^ set(names)
    if missing:
        raise MapError(f"{model_path}: graph inputs do not match the manifest ({sorted(missing)})")
    return session
