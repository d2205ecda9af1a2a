"""The maps in memory: loads (one per map however many requests wait, warmed before they serve),
leases, the memory budget (the least recently used map without leases goes), atomic swaps on
reload (the old version serves on when the new one fails), listeners. soar_service.registry
runs it: discovery, preload, the poll for new versions and the reload fan-out."""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from soar.mappkg import ServedMap, load_map
from soar_service import batching
from soar_service.errors import ServiceError, not_found
from soar_service.store import MapStore, check_map_id, check_package, check_version, check_version_name

log = logging.getLogger("soar_service.registry")
Listener = Callable[[str, str], None]  # hears (map_id, "serving" | "not_serving" | "removed")
Reply = tuple[dict[str, Any], bool, str]  # a reload's answer: the map's info, swapped, message


@dataclass
class _Entry:
    map_id: str
    load_lock: threading.Lock = field(default_factory=threading.Lock)
    model: ServedMap | None = None
    leases: int = 0
    last_used: float = 0.0
    error: str | None = None  # why the map cannot serve: its last load or validation failed
    marker: tuple[int, ...] | None = None  # the store's reload marker as the model loaded


class MapCache:
    def __init__(
        self,
        store: MapStore | Path,
        *,
        pinned: dict[str, str] | None = None,
        memory_budget_bytes: int = 2 << 30,
        head_batch_wait_ms: float = 0.0,
        head_batch_callers: int = 0,
        ort_threads: int | None = None,
    ) -> None:
        self.store = store if isinstance(store, MapStore) else MapStore(store)
        # > 0: micro-batch the head (soar_service.batching); the callers: the worker pool's size.
        self._wrap_session = batching.session_wrapper(head_batch_wait_ms, head_batch_callers)
        self._ort_threads = ort_threads  # None: SOAR_ORT_THREADS, else onnxruntime's own choice
        self.memory_budget_bytes = memory_budget_bytes
        self._pins = dict(pinned or {})
        self._lock = threading.RLock()  # guards entries, models and leases (never held while loading)
        self._entries: dict[str, _Entry] = {}
        self._listeners: list[Listener] = []
        self.evictions = 0
        self.loads = 0

    def map_ids(self) -> list[str]:  # every map with a version directory, loaded or not
        return self.store.map_ids()

    def public(self, message: str) -> str:
        return self.store.public(message)

    def _entry(self, map_id: str) -> _Entry:
        check_map_id(map_id)
        with self._lock:
            entry = self._entries.get(map_id)
        if (entry is None or entry.model is None) and not self.store.versions(map_id):
            raise not_found(f"map {map_id!r} is not in the store")
        with self._lock:
            return self._entries.setdefault(map_id, _Entry(map_id))

    def require(self, map_id: str) -> None:
        """INVALID_ARGUMENT for a bad id, NOT_FOUND for a map the store does not hold."""
        self._entry(map_id)

    def _require_version(self, map_id: str, version: str) -> None:
        if check_version(version) not in self.store.versions(map_id):
            raise not_found(f"map {map_id!r} has no version {version!r}")

    def pinned_version(self, map_id: str) -> str | None:
        with self._lock:
            return self._pins.get(map_id)

    def _target_version(self, map_id: str) -> str | None:
        versions = self.store.versions(map_id)
        return self.pinned_version(map_id) or (versions[-1] if versions else None)

    def validate(self, map_id: str) -> bool:
        """Check the version that would serve (manifest, names, checksum, graph) without loading
        it. Failures are remembered, so health is NOT_SERVING before traffic arrives."""
        try:
            entry = self._entry(map_id)
            if entry.model is None:
                self.store.pick(map_id, check_package, pin=self.pinned_version(map_id))
            entry.error = None
            return True
        except ServiceError as exc:
            if (known := self._entries.get(map_id)) is not None:
                known.error = exc.message
            return False

    def info(self, map_id: str) -> dict[str, Any]:
        """What a client needs to know about a map, read from the manifest when not loaded."""
        check_map_id(map_id)
        with self._lock:
            entry = self._entries.get(map_id) or _Entry(map_id)
        return self.store.describe(map_id, entry.model, self.pinned_version(map_id), entry.error)

    def infos(self) -> list[dict[str, Any]]:
        """``info`` of every map in the store; a map removed while listing is left out."""
        out = []
        for map_id in self.map_ids():
            with contextlib.suppress(ServiceError):
                out.append(self.info(map_id))
        return out

    @contextmanager
    def lease(self, map_id: str, version: str | None = None) -> Iterator[ServedMap]:
        """Hold the serving model of `map_id` for one request; loads it on first use."""
        entry = self._entry(map_id)
        model = self._take(entry)
        if model is None:
            with entry.load_lock:  # one load per map: later requests wait here, then find it loaded
                model = self._take(entry) or self._load(entry, take=True)
            self._enforce_budget(keep=map_id)
        try:
            if version and model.version != version:
                self._require_version(map_id, version)
                msg = f"map {map_id!r} serves version {model.version!r}, not {version!r}"
                raise ServiceError("FAILED_PRECONDITION", msg + "; pin it with the admin LoadMap call")
            yield model
        finally:
            with self._lock:
                entry.leases -= 1

    def _take(self, entry: _Entry) -> ServedMap | None:
        with self._lock:
            if entry.model is not None:
                entry.leases += 1
                entry.last_used = time.monotonic()
            return entry.model

    def _load(self, entry: _Entry, newer_than: str | None = None, take: bool = False) -> ServedMap:
        """Load and warm the version that should serve (the pinned one, else the newest valid
        one), then swap it in: atomic for readers, leases taken after see it. Holds load_lock."""
        marker, pin = self.store.reload_marker(entry.map_id), self.pinned_version(entry.map_id)
        try:
            model = self.store.pick(entry.map_id, self._open, pin=pin, newer_than=newer_than)
        except ServiceError as exc:
            entry.error = exc.message if entry.model is None else None  # else the old one serves
            if entry.model is None:
                self._notify(entry.map_id, "not_serving")
            raise
        with self._lock:
            entry.model, entry.error, entry.marker = model, None, marker
            self.loads += 1
            if take:
                self._take(entry)
        self._notify(entry.map_id, "serving")
        return model

    def _open(self, path: Path) -> ServedMap:
        started = time.monotonic()
        model = load_map(path, wrap_session=self._wrap_session, threads=self._ort_threads)
        check_version_name(model.manifest, path.name)
        model.warmup()
        ms, mb = 1000 * (time.monotonic() - started), model.memory_bytes() / 1e6
        log.info("loaded map %s version %s in %.0f ms (%.1f MB)", path.parent.name, path.name, ms, mb)
        return model

    def memory_bytes(self) -> int:
        with self._lock:
            return sum(e.model.memory_bytes() for e in self._entries.values() if e.model is not None)

    def _loaded(self) -> list[_Entry]:
        with self._lock:
            return [e for e in self._entries.values() if e.model is not None]

    def loaded_ids(self) -> list[str]:
        return [e.map_id for e in self._loaded()]

    def _enforce_budget(self, keep: str) -> None:
        with self._lock:
            while (used := self.memory_bytes()) > self.memory_budget_bytes:
                idle = [e for e in self._loaded() if e.leases == 0 and e.map_id != keep]
                if not idle:
                    mb = self.memory_budget_bytes / 1e6
                    log.warning("memory budget %.0f MB exceeded (%.0f MB), every map in use", mb, used / 1e6)
                    break
                victim = min(idle, key=lambda e: e.last_used)
                victim.model = None
                self.evictions += 1
                log.info("evicted map %s (least recently used, memory budget)", victim.map_id)

    def load(self, map_id: str, version: str | None = None) -> dict[str, Any]:
        """Load (and pin, when `version` is given) a map now; swaps if another version serves."""
        entry = self._entry(map_id)
        with entry.load_lock:
            if version:
                self._require_version(map_id, version)
                with self._lock:
                    self._pins[map_id] = version
            if entry.model is None or (version and entry.model.version != version):
                self._load(entry)
        self._enforce_budget(keep=map_id)
        return self.info(map_id)

    def unload(self, map_id: str) -> bool:
        """Drop a map; requests holding a lease finish on the model they hold."""
        with self._lock:
            entry = self._entries.get(check_map_id(map_id)) or _Entry(map_id)
            was_loaded, entry.model = entry.model is not None, None
        if was_loaded:
            log.info("unloaded map %s", map_id)
        return was_loaded

    def _reload(self, entry: _Entry) -> Reply:
        """Swap to the version that should serve now; the old one keeps serving if the new fails."""
        with entry.load_lock:
            old = entry.model
            if old is not None and self._target_version(entry.map_id) == old.version:
                return self.info(entry.map_id), False, f"version {old.version} is already the newest"
            try:
                new = self._load(entry, newer_than=old.version if old else None)
            except ServiceError as exc:
                if old is None:
                    raise
                msg = f"kept version {old.version}: {exc.message}"
                log.warning("reload of map %s: %s", entry.map_id, msg)
                return self.info(entry.map_id), False, msg
        self._enforce_budget(keep=entry.map_id)
        done = f"swapped {old.version} -> {new.version}" if old else f"loaded version {new.version}"
        return self.info(entry.map_id), True, done

    def add_listener(self, listener: Listener) -> None:
        self._listeners.append(listener)

    def _notify(self, map_id: str, state: str) -> None:
        for listener in self._listeners:
            try:
                listener(map_id, state)
            except Exception:
                log.exception("registry listener failed")
