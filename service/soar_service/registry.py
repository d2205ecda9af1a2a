"""The registry of map packages: which maps exist, which are loaded, and which version serves.

- Map ids are validated before they touch the file system (no path traversal).
- A map loads lazily on its first request, once however many requests wait (a per-map lock),
  and is warmed up before it serves.
- Loaded maps share a memory budget; the least recently used map without leases is evicted.
  `with registry.lease(map_id) as m:` holds a map in memory for the length of a request.
- Hot reload (polling thread or admin call) loads the new version beside the old one and
  swaps atomically; a version that fails validation is remembered (until its files change)
  and the old one keeps serving. A map with no valid version is UNAVAILABLE on its own.
- A version directory must hold the version its manifest names: a copy under another name
  would serve as the old version and look "newer" on every poll, forever.
- Maps are validated when they are discovered (manifest, checksum), so per-map health is
  NOT_SERVING for a corrupt map before any request fails on it.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from soar.mappkg import MapError, ServedMap, list_versions, load_map, read_manifest, sha256_file
from soar.tiles import METHOD as TILED_METHOD
from soar_client import names
from soar_service import batching
from soar_service.errors import ServiceError, invalid, not_found, unavailable

log = logging.getLogger("soar_service.registry")


# Listeners hear (map_id, state) with state "serving", "not_serving" or "removed".
Listener = Callable[[str, str], None]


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


def _known_bad(entry: _Entry, version: str, signature: tuple[int, ...]) -> str | None:
    """Why ``version`` failed before, while its files are unchanged since; None otherwise."""
    known = entry.bad_versions.get(version)
    if known is not None and known[0] == signature:
        return known[1]
    return None


def _version_signature(path: Path) -> tuple[int, ...]:
    """Changes whenever any file of a version changes: a failed version is retried then.

    Every file the manifest lists counts (the model, a cell map's surface layer, a tiled map's
    tiles index), not only the manifest and the model: a repaired surface.npz must be retried.
    """
    names = ["manifest.json", "model.onnx"]
    try:
        manifest = json.loads((path / "manifest.json").read_text())
        listed = sorted(map(str, manifest.get("files", {})))
        names += [str(manifest.get("model", {}).get("file", "")), *listed]
    except (OSError, ValueError, AttributeError, TypeError):
        pass  # an unreadable manifest: its own stat (below) is the signature
    sig: list[int] = []
    for name in dict.fromkeys(n for n in names if n):
        try:
            st = (path / name).stat()
            sig += [st.st_mtime_ns, st.st_size]
        except OSError:
            sig += [-1, -1]
    return tuple(sig)


@dataclass
class _Entry:
    map_id: str
    load_lock: threading.Lock = field(default_factory=threading.Lock)
    model: ServedMap | None = None
    leases: int = 0
    last_used: float = 0.0
    error: str | None = None  # why the last load failed
    ever_loaded: bool = False
    # version -> (file signature, why it failed): skipped until its files change
    bad_versions: dict[str, tuple[tuple[int, ...], str]] = field(default_factory=dict)


class MapRegistry:
    def __init__(
        self,
        store: Path,
        *,
        pinned: dict[str, str] | None = None,
        memory_budget_bytes: int = 2 << 30,
        reload_interval_s: float = 0.0,
        head_batch_wait_ms: float = 0.0,
        head_batch_callers: int = 0,
        ort_threads: int | None = None,
    ) -> None:
        self.store = Path(store)
        # > 0: micro-batch the head (soar_service.batching); the callers: the worker pool's size.
        self._wrap_session = batching.session_wrapper(head_batch_wait_ms, head_batch_callers)
        self._ort_threads = ort_threads  # None: SOAR_ORT_THREADS, else onnxruntime's own choice
        self.memory_budget_bytes = memory_budget_bytes
        self.reload_interval_s = reload_interval_s
        self._pins = dict(pinned or {})
        self._lock = threading.RLock()  # guards entries, models and leases (never held while loading)
        self._entries: dict[str, _Entry] = {}
        self._listeners: list[Listener] = []
        self._stop = threading.Event()
        self._poller: threading.Thread | None = None
        self._preload_ids: list[str] = []
        self._preload_done = threading.Event()
        self._preload_ok = False
        self.preload_failures: dict[str, str] = {}  # map id -> why its preload failed
        self._started = False
        self.evictions = 0
        self.loads = 0

    # ---- discovery -------------------------------------------------------------------------
    def map_ids(self) -> list[str]:
        """Every map in the store with at least one version directory (loaded or not)."""
        if not self.store.is_dir():
            return []
        ids = []
        for child in sorted(self.store.iterdir()):
            if child.is_dir() and names.is_map_id(child.name) and self._versions(child.name):
                ids.append(child.name)
        return ids

    def _versions(self, map_id: str) -> list[str]:
        try:
            return list_versions(self.store, map_id)
        except (MapError, OSError, ValueError):
            return []

    def _entry(self, map_id: str) -> _Entry:
        check_map_id(map_id)
        with self._lock:
            entry = self._entries.get(map_id)
            if entry is not None and (entry.model is not None or self._versions(map_id)):
                return entry
        if not self._versions(map_id):
            raise not_found(f"map {map_id!r} is not in the store")
        with self._lock:
            return self._entries.setdefault(map_id, _Entry(map_id))

    def require(self, map_id: str) -> None:
        """INVALID_ARGUMENT for a bad id, NOT_FOUND for a map the store does not hold."""
        self._entry(map_id)

    def pinned_version(self, map_id: str) -> str | None:
        with self._lock:
            return self._pins.get(map_id)

    # ---- leases ----------------------------------------------------------------------------
    @contextmanager
    def lease(self, map_id: str, version: str | None = None) -> Iterator[ServedMap]:
        """Hold the serving model of `map_id` for one request; loads it on first use."""
        entry = self._entry(map_id)
        model = self._acquire(entry)
        try:
            if version and model.version != version:
                check_version(version)
                if version not in self._versions(map_id):
                    raise not_found(f"map {map_id!r} has no version {version!r}")
                raise ServiceError(
                    "FAILED_PRECONDITION",
                    f"map {map_id!r} serves version {model.version!r}, not {version!r}; "
                    "pin it with the admin LoadMap call",
                )
            yield model
        finally:
            with self._lock:
                entry.leases -= 1

    def _acquire(self, entry: _Entry) -> ServedMap:
        with self._lock:
            if entry.model is not None:
                return self._take(entry)
        with entry.load_lock:  # one load per map: later requests wait here, then find it loaded
            with self._lock:
                if entry.model is not None:
                    return self._take(entry)
            model = self._load(entry)
            with self._lock:
                entry.model = model
                model = self._take(entry)
        self._notify(entry.map_id, "serving")
        self._enforce_budget(keep=entry.map_id)
        return model

    def _take(self, entry: _Entry) -> ServedMap:
        assert entry.model is not None
        entry.leases += 1
        entry.last_used = time.monotonic()
        return entry.model

    # ---- loading ---------------------------------------------------------------------------
    def _load(self, entry: _Entry, only_newer_than: str | None = None) -> ServedMap:
        """Load and warm the version that should serve: the pinned one or the newest valid one."""
        map_id = entry.map_id
        versions = self._versions(map_id)
        pin = self.pinned_version(map_id)
        if pin is not None:
            if pin not in versions:
                raise self._fail(entry, f"map {map_id!r}: pinned version {pin!r} is not in the store")
            candidates = [pin]
        else:
            candidates = list(reversed(versions))
            if only_newer_than is not None:
                candidates = [v for v in candidates if v > only_newer_than]
        reasons = []
        for version in candidates:
            path = self.store / map_id / version
            sig = _version_signature(path)
            known = _known_bad(entry, version, sig)
            if known is not None:
                reasons.append(f"{version}: {known}")
                continue
            try:
                started = time.monotonic()
                model = load_map(path, wrap_session=self._wrap_session, threads=self._ort_threads)
                check_version_name(model.manifest, version)
                model.warmup()
            except Exception as exc:  # any broken package must fail this map only
                reason = str(exc) or type(exc).__name__
                entry.bad_versions[version] = (sig, reason)
                reasons.append(f"{version}: {reason}")
                log.warning("map %s version %s failed validation, skipped: %s", map_id, version, reason)
                continue
            entry.bad_versions.pop(version, None)
            entry.error = None
            entry.ever_loaded = True
            self.loads += 1
            log.info(
                "loaded map %s version %s in %.0f ms (%.1f MB)",
                map_id,
                version,
                1000 * (time.monotonic() - started),
                model.memory_bytes() / 1e6,
            )
            return model
        if only_newer_than is not None and not reasons:
            raise ServiceError("OK", "no newer version")
        raise self._fail(entry, f"map {map_id!r} has no loadable version: " + "; ".join(reasons))

    def public(self, message: str) -> str:
        """A message with the store's absolute path taken out: callers (unauthenticated, on
        GET /v1/maps) learn which file of which version is wrong, not the server's layout."""
        for root in {str(self.store.resolve()), str(self.store)}:
            message = message.replace(root.rstrip(os.sep) + os.sep, "")
        return message

    def _fail(self, entry: _Entry, message: str) -> ServiceError:
        message = self.public(message)
        entry.error = message
        if entry.model is None:
            self._notify(entry.map_id, "not_serving")
        return unavailable(message)

    # ---- validation at discovery ---------------------------------------------------------
    def validate(self, map_id: str) -> bool:
        """Check the version that would serve (manifest, names, checksum) without loading it.

        Versions that fail are remembered as bad (until their files change), so health is
        NOT_SERVING before traffic arrives when no version is valid. True: one is valid."""
        try:
            entry = self._entry(map_id)
        except ServiceError:
            return False
        if entry.model is not None:
            return True
        pin = self.pinned_version(map_id)
        versions = self._versions(map_id)
        candidates = [pin] if pin is not None else list(reversed(versions))
        reasons = []
        for version in candidates:
            path = self.store / map_id / version
            sig = _version_signature(path)
            known = _known_bad(entry, version, sig)
            if known is not None:
                reasons.append(f"{version}: {known}")
                continue
            reason = _package_problem(path, map_id, version)
            if reason is None:
                entry.error = None
                return True
            entry.bad_versions[version] = (sig, reason)
            reasons.append(f"{version}: {reason}")
            log.warning("map %s version %s failed validation, skipped: %s", map_id, version, reason)
        why = "; ".join(reasons) or "none in the store"
        entry.error = self.public(f"map {map_id!r} has no valid version: {why}")
        return False

    def _discover(self, map_id: str) -> None:
        self._notify(map_id, "serving" if self.validate(map_id) else "not_serving")

    # ---- memory budget ---------------------------------------------------------------------
    def memory_bytes(self) -> int:
        with self._lock:
            return sum(e.model.memory_bytes() for e in self._entries.values() if e.model is not None)

    def loaded_ids(self) -> list[str]:
        with self._lock:
            return [m for m, e in self._entries.items() if e.model is not None]

    def _enforce_budget(self, keep: str) -> None:
        evicted = []
        with self._lock:
            while self.memory_bytes() > self.memory_budget_bytes:
                idle = [
                    e
                    for e in self._entries.values()
                    if e.model is not None and e.leases == 0 and e.map_id != keep
                ]
                if not idle:
                    log.warning(
                        "memory budget %.0f MB exceeded (%.0f MB) but every loaded map is in use",
                        self.memory_budget_bytes / 1e6,
                        self.memory_bytes() / 1e6,
                    )
                    break
                victim = min(idle, key=lambda e: e.last_used)
                victim.model = None
                self.evictions += 1
                evicted.append(victim.map_id)
        for map_id in evicted:
            log.info("evicted map %s (least recently used, memory budget)", map_id)

    # ---- admin -----------------------------------------------------------------------------
    def load(self, map_id: str, version: str | None = None) -> dict[str, Any]:
        """Load (and pin, when `version` is given) a map now; swaps if another version serves."""
        entry = self._entry(map_id)
        with entry.load_lock:
            if version:
                check_version(version)
                if version not in self._versions(map_id):
                    raise not_found(f"map {map_id!r} has no version {version!r}")
                with self._lock:
                    self._pins[map_id] = version
                if entry.model is None or entry.model.version != version:
                    self._swap(entry, self._load(entry))
            elif entry.model is None:
                self._swap(entry, self._load(entry))
        self._enforce_budget(keep=map_id)
        return self.info(map_id)

    def unload(self, map_id: str) -> bool:
        """Drop a map; requests holding a lease finish on the model they hold."""
        check_map_id(map_id)
        with self._lock:
            entry = self._entries.get(map_id)
            was_loaded = entry is not None and entry.model is not None
            if entry is not None:
                entry.model = None
        if was_loaded:
            log.info("unloaded map %s", map_id)
        return was_loaded

    def reload(self, map_id: str) -> tuple[dict[str, Any], bool, str]:
        """Swap to the version that should serve now; keep the old one when the new one fails."""
        entry = self._entry(map_id)
        with entry.load_lock:
            current = entry.model
            if current is None:
                model = self._load(entry)
                self._swap(entry, model)
                return self.info(map_id), True, f"loaded version {model.version}"
            target = self._target_version(map_id)
            if target == current.version:
                return self.info(map_id), False, f"version {current.version} is already the newest"
            try:
                pin = self.pinned_version(map_id)
                new = self._load(entry, only_newer_than=None if pin else current.version)
            except ServiceError as exc:
                entry.error = None  # the old version still serves
                msg = f"kept version {current.version}: {exc.message}"
                log.warning("reload of map %s: %s", map_id, msg)
                return self.info(map_id), False, msg
            self._swap(entry, new)
        self._enforce_budget(keep=map_id)
        return self.info(map_id), True, f"swapped {current.version} -> {new.version}"

    def _swap(self, entry: _Entry, model: ServedMap) -> None:
        with self._lock:
            entry.model = model  # atomic for readers: leases taken after this see the new model
        self._notify(entry.map_id, "serving")

    def _target_version(self, map_id: str) -> str | None:
        pin = self.pinned_version(map_id)
        if pin is not None:
            return pin
        versions = self._versions(map_id)
        return versions[-1] if versions else None

    # ---- description -----------------------------------------------------------------------
    def info(self, map_id: str) -> dict[str, Any]:
        """What a client needs to know about a map, read from the manifest when not loaded."""
        check_map_id(map_id)
        versions = self._versions(map_id)
        with self._lock:
            entry = self._entries.get(map_id)
            model = entry.model if entry is not None else None
            error = entry.error if entry is not None else None
            bad = dict(entry.bad_versions) if entry is not None else {}
        if model is None and not versions:
            raise not_found(f"map {map_id!r} is not in the store")
        if model is not None:
            manifest, version = model.manifest, model.version
        else:
            pin = self.pinned_version(map_id)
            good = [v for v in versions if v not in bad]
            version = pin or (good[-1] if good else versions[-1])
            manifest = _read_manifest(self.store / map_id / version)
        sensor = manifest.get("sensor") or {}
        limits = manifest.get("limits") or {}
        model_meta = manifest.get("model") or {}
        metrics = {k: float(v) for k, v in (manifest.get("metrics") or {}).items() if _is_number(v)}
        return {
            "map_id": map_id,
            "version": version,
            "versions": versions,
            "loaded": model is not None,
            "ready": model is not None,  # maps are warmed before they are installed
            "voxel_size_m": float((manifest.get("geometry") or {}).get("voxel_size", 0.0)),
            "min_range_m": float(sensor.get("min_range", 0.0)),
            "max_range_m": float(sensor.get("max_range", 0.0)),
            "model_config": str(model_meta.get("config", "")),
            "model_bytes": int(model_meta.get("bytes", 0)),
            "metrics": metrics,
            "min_points": int(limits.get("min_points", 0)),
            "max_points": int(limits.get("max_points", 0)),
            "confidence_threshold": _threshold(manifest),
            "tiles": max(1, len(manifest.get("tiles") or ())),
            "error": error,
        }

    # ---- lifecycle -------------------------------------------------------------------------
    def add_listener(self, listener: Listener) -> None:
        self._listeners.append(listener)

    def _notify(self, map_id: str, state: str) -> None:
        for listener in self._listeners:
            try:
                listener(map_id, state)
            except Exception:
                log.exception("registry listener failed")

    def start(self, preload: list[str]) -> None:
        """Preload (in the background) and start polling for new versions."""
        self._preload_ids = list(preload)
        self._started = True
        for map_id in self.map_ids():
            self._discover(map_id)  # serving: loadable on demand
        threading.Thread(target=self._preload, name="soar-preload", daemon=True).start()
        if self.reload_interval_s > 0:
            self._poller = threading.Thread(target=self._poll, name="soar-reload", daemon=True)
            self._poller.start()

    def _preload(self) -> None:
        # A map that cannot load must not keep the replica unready forever (its pod would never
        # serve the maps that work): it is reported (readiness body, per-map health, logs) and
        # retried on demand; the replica goes ready with the others.
        for map_id in self._preload_ids:
            try:
                with self.lease(map_id):
                    pass
            except ServiceError as exc:
                self.preload_failures[map_id] = exc.message
                log.error("preload of map %s failed (serving without it): %s", map_id, exc.message)
        self._preload_ok = True
        self._preload_done.set()

    def wait_ready(self, timeout: float | None = None) -> bool:
        return self._preload_done.wait(timeout) and self._preload_ok

    @property
    def ready(self) -> bool:
        """Started, and every map that should be preloaded loaded and warmed."""
        return self._started and self._preload_done.is_set() and self._preload_ok

    def _poll(self) -> None:
        known: set[str] = set(self.map_ids())
        while not self._stop.wait(self.reload_interval_s):
            try:
                self.poll_once(known)
            except Exception:
                log.exception("map store poll failed")

    def poll_once(self, known: set[str] | None = None) -> None:
        """One polling round: reload loaded maps with a newer version; report new/removed maps."""
        ids = set(self.map_ids())
        if known is not None:
            for map_id in ids - known:
                self._discover(map_id)
            for map_id in known - ids:
                self._notify(map_id, "removed")
            known.clear()
            known.update(ids)
        for map_id in self.loaded_ids():
            with self._lock:
                entry = self._entries[map_id]
                current = entry.model.version if entry.model is not None else None
            target = self._target_version(map_id)
            if current is None or target is None or target == current:
                continue
            known_bad = entry.bad_versions.get(target)
            if known_bad is not None and known_bad[0] == _version_signature(self.store / map_id / target):
                continue
            _, _swapped, message = self.reload(map_id)
            log.info("poll: map %s: %s", map_id, message)

    def stop(self) -> None:
        self._stop.set()
        if self._poller is not None:
            self._poller.join(timeout=5)


def check_version_name(manifest: dict[str, Any], version: str) -> None:
    named = manifest.get("version")
    if named != version:
        raise MapError(
            f"manifest names version {named!r} but its directory is {version!r}: "
            "refused (rename the directory or rewrite the manifest)"
        )


def _package_problem(path: Path, map_id: str, version: str) -> str | None:
    """Why a version directory cannot serve (manifest, names, model checksum), or None."""
    try:
        manifest = read_manifest(path)
        if manifest["map_id"] != map_id:
            raise MapError(f"manifest names map {manifest['map_id']!r} but it is stored as {map_id!r}")
        check_version_name(manifest, version)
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
    except (MapError, OSError, KeyError, TypeError) as exc:
        return str(exc) or type(exc).__name__
    return None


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


def _read_manifest(path: Path) -> dict[str, Any]:
    try:
        data = json.loads((path / "manifest.json").read_text())
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def _threshold(manifest: dict[str, Any]) -> float:
    """The map's confidence threshold for LOCALIZED (as MapModel reads it)."""
    from soar.pose.confidence import DEFAULT_THRESHOLD

    value = manifest.get("confidence_threshold", DEFAULT_THRESHOLD)
    return float(value) if _is_number(value) else DEFAULT_THRESHOLD


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)
