"""The map store on disk: its maps, their versions, which of them are fit to serve (manifest,
names, checksum, graph; a directory not named as its manifest's version would look "newer" on
every poll), known-bad versions (skipped until their files change) and the reload markers."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from soar.mappkg import MapError, ServedMap, list_versions, read_manifest, sha256_file
from soar.tiles import METHOD as TILED_METHOD
from soar_client import names
from soar_service.errors import ServiceError, invalid, not_found, unavailable

log = logging.getLogger("soar_service.registry")
T = TypeVar("T")
# The reload markers: <store>/.reload/<map_id>, a directory of its own (no map id starts with a
# dot), so a deployment can mount the store read-only and this one directory read-write.
RELOAD_DIR = ".reload"


def check_map_id(map_id: str) -> str:
    """``map_id``, or INVALID_ARGUMENT (400) under the one rule of ``soar_client.names``."""
    try:
        return names.check_map_id(map_id)
    except ValueError as exc:
        raise invalid(str(exc)) from None


def check_version(version: str) -> str:
    try:
        return names.check_version(version)
    except ValueError as exc:
        raise invalid(str(exc)) from None


class MapStore:
    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        # map id -> version -> (file signature, why it failed). Single dict operations: atomic.
        self._bad: dict[str, dict[str, tuple[tuple[int, ...], str]]] = {}

    def map_ids(self) -> list[str]:
        """Every map in the store with at least one version directory."""
        found = sorted(self.root.iterdir()) if self.root.is_dir() else []
        return [p.name for p in found if names.is_map_id(p.name) and self.versions(p.name)]

    def versions(self, map_id: str) -> list[str]:
        try:
            return list_versions(self.root, map_id)
        except (MapError, OSError, ValueError):
            return []

    def known_bad(self, map_id: str, version: str, sig: tuple[int, ...] | None = None) -> str | None:
        """Why ``version`` failed before, while its files are unchanged since; None otherwise."""
        known = self._bad.get(map_id, {}).get(version)
        if known is None or known[0] != (sig or version_signature(self.root / map_id / version)):
            return None
        return known[1]

    def pick(
        self, map_id: str, attempt: Callable[[Path], T], *, pin: str | None, newer_than: str | None = None
    ) -> T:
        """``attempt`` on the version that should serve: the pinned one, else the newest (newer
        than ``newer_than``) that passes, skipping known-bad ones. UNAVAILABLE with each
        version's reason when none passes; code OK when none is newer."""
        versions = self.versions(map_id)
        if pin is not None and pin not in versions:
            raise unavailable(f"map {map_id!r}: pinned version {pin!r} is not in the store")
        candidates = [pin] if pin is not None else [v for v in reversed(versions) if v > (newer_than or "")]
        reasons = []
        for version in candidates:
            path = self.root / map_id / version
            sig = version_signature(path)
            if (reason := self.known_bad(map_id, version, sig)) is None:
                try:
                    result = attempt(path)
                except Exception as exc:  # any broken package must fail this map only
                    reason = str(exc) or type(exc).__name__
                    self._bad.setdefault(map_id, {})[version] = (sig, reason)
                    log.warning("map %s version %s failed validation, skipped: %s", map_id, version, reason)
                else:
                    self._bad.get(map_id, {}).pop(version, None)
                    return result
            reasons.append(f"{version}: {reason}")
        if newer_than is not None and not reasons:
            raise ServiceError("OK", "no newer version")
        why = "; ".join(reasons) or "none in the store"
        raise unavailable(self.public(f"map {map_id!r} has no loadable version: {why}"))

    def public(self, message: str) -> str:
        """A message with the store's absolute path taken out: callers (unauthenticated, on
        GET /v1/maps) learn which file of which version is wrong, not the server's layout."""
        for root in {str(self.root.resolve()), str(self.root)}:
            message = message.replace(root.rstrip(os.sep) + os.sep, "")
        return message

    def request_reload(self, map_id: str) -> tuple[int, ...] | None:
        """Rewrite the map's reload marker (time, host) atomically; its new stat, or None when
        this replica cannot write the store (the others then find new versions by polling)."""
        marker = self.root / RELOAD_DIR / check_map_id(map_id)
        tmp = marker.with_name(f".{map_id}.{os.getpid()}.{threading.get_ident()}.tmp")
        try:
            marker.parent.mkdir(exist_ok=True)
            tmp.write_text(
                json.dumps({"time": time.time(), "host": socket.gethostname(), "pid": os.getpid()})
            )
            os.replace(tmp, marker)
        except OSError as exc:
            with contextlib.suppress(OSError):
                tmp.unlink(missing_ok=True)
            log.warning("map %s: reload marker not written, other replicas will poll: %s", map_id, exc)
            return None
        return self.reload_marker(map_id)

    def reload_marker(self, map_id: str) -> tuple[int, ...] | None:
        """The marker's stat (one call, cheap to watch); None while no reload was asked."""
        try:
            st = (self.root / RELOAD_DIR / map_id).stat()
        except OSError:
            return None
        return (st.st_ino, st.st_mtime_ns, st.st_size)

    def describe(
        self, map_id: str, model: ServedMap | None, pin: str | None, error: str | None
    ) -> dict[str, Any]:
        """What a client needs to know about a map, read from the manifest when not loaded."""
        from soar.pose.confidence import DEFAULT_THRESHOLD

        versions = self.versions(map_id)
        if model is None and not versions:
            raise not_found(f"map {map_id!r} is not in the store")
        if model is not None:
            manifest, version = model.manifest, model.version
        else:
            version = pin or ([v for v in versions if v not in self._bad.get(map_id, {})] or versions)[-1]
            try:
                manifest = json.loads((self.root / map_id / version / "manifest.json").read_text())
            except (OSError, ValueError):
                manifest = {}
        manifest = manifest if isinstance(manifest, dict) else {}
        sensor, limits, meta = (manifest.get(key) or {} for key in ("sensor", "limits", "model"))
        threshold = manifest.get("confidence_threshold", DEFAULT_THRESHOLD)  # as MapModel reads it
        return {
            "map_id": map_id,
            "version": version,
            "versions": versions,
            "loaded": model is not None,
            "ready": model is not None,  # maps are warmed before they are installed
            "voxel_size_m": float((manifest.get("geometry") or {}).get("voxel_size", 0.0)),
            "min_range_m": float(sensor.get("min_range", 0.0)),
            "max_range_m": float(sensor.get("max_range", 0.0)),
            "model_config": str(meta.get("config", "")),
            "model_bytes": int(meta.get("bytes", 0)),
            "metrics": {k: float(v) for k, v in (manifest.get("metrics") or {}).items() if _is_number(v)},
            "min_points": int(limits.get("min_points", 0)),
            "max_points": int(limits.get("max_points", 0)),
            "confidence_threshold": float(threshold) if _is_number(threshold) else DEFAULT_THRESHOLD,
            "tiles": max(1, len(manifest.get("tiles") or ())),
            "error": error,
        }


def version_signature(path: Path) -> tuple[int, ...]:
    """Changes whenever any file of a version changes: a failed version is retried then. Every
    file the manifest lists counts (a repaired surface.npz must be retried), not only the model.
    """
    files = ["manifest.json", "model.onnx"]
    try:
        manifest = json.loads((path / "manifest.json").read_text())
        listed = sorted(map(str, manifest.get("files", {})))
        files += [str(manifest.get("model", {}).get("file", "")), *listed]
    except (OSError, ValueError, AttributeError, TypeError):
        pass  # an unreadable manifest: its own stat (below) is the signature
    sig: list[int] = []
    for name in dict.fromkeys(n for n in files if n):
        try:
            st = (path / name).stat()
            sig += [st.st_mtime_ns, st.st_size]
        except OSError:
            sig += [-1, -1]
    return tuple(sig)


def check_version_name(manifest: dict[str, Any], version: str) -> None:
    named = manifest.get("version")
    if named != version:
        raise MapError(
            f"manifest names version {named!r} but its directory is {version!r}: "
            "refused (rename the directory or rewrite the manifest)"
        )


def check_package(path: Path) -> None:
    """Raises why a version directory cannot serve (manifest, names, checksum, graph) unloaded."""
    manifest = read_manifest(path)
    if manifest["map_id"] != path.parent.name:
        raise MapError(f"manifest names map {manifest['map_id']!r} but it is stored as {path.parent.name!r}")
    check_version_name(manifest, path.name)
    model = path / str(manifest["model"]["file"])
    if not model.is_file():
        raise MapError(f"model file {model.name} is missing")
    digest = sha256_file(model)
    if digest != manifest["model"]["sha256"]:
        raise MapError(f"{model}: checksum mismatch (sha256 {digest[:12]}...): the model file is corrupt")
    # A tiled map's model file is its tile index (JSON): each tile's graph is checked when
    # the tile loads (soar.mappkg.TiledMap.tile), not here.
    if manifest.get("method") != TILED_METHOD:
        _check_graph(model)


def _check_graph(model: Path) -> None:
    """MapError unless onnxruntime can build a session from the file.

    A checksum only says the file is the one the manifest names; a package written from a
    broken export has a matching checksum and a file no runtime can load. Building a session
    (unoptimised, one thread, then dropped) before saying SERVING costs a fraction of a load."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    opts.intra_op_num_threads = 1
    opts.log_severity_level = 4
    try:
        ort.InferenceSession(str(model), opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own types for unreadable graphs
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise MapError(f"{model}: onnxruntime cannot load the model ({first[:200]})") from None


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)
