"""The recent fixes of every map for the fleet view (``routers.ui``): a fixed-size ring per
map, fed by ``Localizer._record``, where every call of either front end ends (the service's one
Localizer holds it).

A fix's ``client``: ``stream-N`` for the scans of one stream (by its ``StreamTrack``, which
lives as long as the stream); a unary ``Call`` carries no peer, so its request id, which a
client may set (X-Request-Id, ``request_id``) to name itself. Nothing of the scan is kept."""

from __future__ import annotations

import itertools
import threading
import time
import weakref
from collections import OrderedDict, deque
from typing import Any

from soar_client.names import is_map_id

PER_MAP = 200  # fixes kept per map
MAX_MAPS = 64  # maps kept (least recently fixed dropped): calls naming unknown maps cannot grow it


class FleetRecorder:
    def __init__(self, per_map: int = PER_MAP, max_maps: int = MAX_MAPS) -> None:
        self.per_map, self.max_maps = per_map, max_maps
        self._lock = threading.Lock()
        self._maps: OrderedDict[str, deque[dict[str, Any]]] = OrderedDict()
        self._streams: weakref.WeakKeyDictionary[object, str] = weakref.WeakKeyDictionary()
        self._seq = itertools.count(1)
        self._stream_ids = itertools.count(1)

    def client_key(self, call: Any) -> str:
        if call.track is None:
            return f"{call.transport}:{call.request_id[:64]}"
        with self._lock:
            key = self._streams.get(call.track)
            if key is None:
                key = self._streams[call.track] = f"stream-{next(self._stream_ids)}"
        return key

    def record(self, call: Any, code: str, outcome: Any, latency_ms: float) -> None:
        """One ended call (``outcome`` None when it ended in an error ``code``); none of a bad map id."""
        if not is_map_id(call.map_id):
            return
        ok = outcome is not None
        xyz = [round(float(v), 2) for v in outcome.pose[:3, 3]] if ok and outcome.success else None
        fix = {
            "t": round(time.time(), 3),
            "client": self.client_key(call),
            "transport": call.transport,
            "request_id": call.request_id[:64],
            "code": code,
            "status": str(outcome.status).upper() if ok else code,
            "confidence": round(float(outcome.confidence), 3) if ok else None,
            "latency_ms": round(latency_ms, 1),
            "mode": str(outcome.mode) if ok and outcome.mode else None,
            "xyz": xyz,
        }
        with self._lock:
            fix["seq"] = next(self._seq)
            ring = self._maps.get(call.map_id)
            if ring is None:
                ring = self._maps[call.map_id] = deque(maxlen=self.per_map)
                while len(self._maps) > self.max_maps:
                    self._maps.popitem(last=False)
            self._maps.move_to_end(call.map_id)
            ring.append(fix)

    def snapshot(self) -> dict[str, list[dict[str, Any]]]:
        """map id -> its recent fixes, oldest first (copies)."""
        with self._lock:
            return {m: [dict(f) for f in ring] for m, ring in self._maps.items()}
