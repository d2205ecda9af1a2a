"""The registry of map packages: a ``MapCache`` (soar_service.cache) over a ``MapStore``
(soar_service.store), run: maps validated when discovered (a corrupt one is NOT_SERVING before
any request fails on it), preloaded, and polled every ``reload_interval_s`` for new versions.

Reload fan-out, decided: an admin reload asked of any replica (REST, gRPC) reaches every replica
through the store they share. That one reloads, rewrites ``<store>/.reload/<map_id>`` (renamed
into place) and answers with its own result; every replica stats the markers of its loaded maps
each ``watch_interval_s`` (1 s) and reloads a map whose marker changed since it loaded. The watch
runs even with ``reload_interval_s`` = 0 (no unasked pick-ups; an admin reload is an operator
asking the fleet). A replica that cannot write the store logs it; the others then poll.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

from soar_service.cache import Listener, MapCache, Reply
from soar_service.errors import ServiceError
from soar_service.store import MapStore, check_map_id, check_version

__all__ = ["Listener", "MapCache", "MapRegistry", "MapStore", "check_map_id", "check_version"]
log = logging.getLogger("soar_service.registry")


class MapRegistry(MapCache):
    def __init__(
        self,
        store: MapStore | Path,
        *,
        reload_interval_s: float = 0.0,
        watch_interval_s: float = 1.0,
        **cache: Any,
    ) -> None:
        super().__init__(store, **cache)  # pinned, memory_budget_bytes, head batching, ort_threads
        self.reload_interval_s = reload_interval_s  # the poll for new versions; 0: none
        self.watch_interval_s = watch_interval_s  # the stat of the reload markers; 0: none
        self._stop, self._preload_done = threading.Event(), threading.Event()
        self._poller: threading.Thread | None = None
        self._preload_ids: list[str] = []
        self.preload_failures: dict[str, str] = {}  # map id -> why its preload failed

    def reload(self, map_id: str) -> Reply:
        """Reload here, then ask every replica over this store to (the reload marker)."""
        entry = self._entry(map_id)
        reply = self._reload(entry)
        if (marker := self.store.request_reload(map_id)) is not None:
            entry.marker = marker  # done here: this replica's own watch skips the request
        return reply

    def _discover(self, map_id: str) -> None:
        self._notify(map_id, "serving" if self.validate(map_id) else "not_serving")

    def start(self, preload: list[str]) -> None:
        """Report every map (serving: loadable on demand), preload, poll and watch in the background."""
        for map_id in self.map_ids():
            self._discover(map_id)
        self._preload_ids = list(preload)
        threading.Thread(target=self._preload, name="soar-preload", daemon=True).start()
        if self.reload_interval_s > 0 or self.watch_interval_s > 0:
            self._poller = threading.Thread(target=self._poll, name="soar-reload", daemon=True)
            self._poller.start()

    def _preload(self) -> None:
        # A map that cannot load must not keep the replica unready forever (nor its maps that work
        # unserved): it is reported (readiness, per-map health, logs) and retried on demand.
        for map_id in self._preload_ids:
            try:
                with self.lease(map_id):
                    pass
            except ServiceError as exc:
                self.preload_failures[map_id] = exc.message
                log.error("preload of map %s failed (serving without it): %s", map_id, exc.message)
        self._preload_done.set()

    def wait_ready(self, timeout: float | None = None) -> bool:
        return self._preload_done.wait(timeout)

    @property
    def ready(self) -> bool:
        """Started, and every map to preload loaded and warmed (or reported as failed)."""
        return self._preload_done.is_set()

    def _poll(self) -> None:
        known, next_poll = set(self.map_ids()), time.monotonic() + self.reload_interval_s
        while not self._stop.wait(min(t for t in (self.reload_interval_s, self.watch_interval_s) if t > 0)):
            try:
                if self.watch_interval_s > 0:
                    self.watch_once()
                if self.reload_interval_s > 0 and next_poll <= time.monotonic():
                    next_poll = time.monotonic() + self.reload_interval_s
                    self.poll_once(known)
            except Exception:
                log.exception("map store poll failed")

    def watch_once(self) -> None:
        """Reload each loaded map whose reload marker changed since it loaded: one stat per map."""
        for entry in self._loaded():
            if (marker := self.store.reload_marker(entry.map_id)) != entry.marker:
                entry.marker = marker
                log.info("reload asked through the store: map %s: %s", entry.map_id, self._reload(entry)[2])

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
        for entry in self._loaded():
            target = self._target_version(entry.map_id)
            current = entry.model.version if entry.model is not None else target
            if target and target != current and not self.store.known_bad(entry.map_id, target):
                log.info("poll: map %s: %s", entry.map_id, self._reload(entry)[2])

    def stop(self) -> None:
        self._stop.set()
        if self._poller is not None:
            self._poller.join(timeout=5)
