"""A bidirectional localization stream that survives link drops (blocking, threads).

Every scan the caller hands in is *unanswered* until a response with its request_id
arrives. When the stream breaks (UNAVAILABLE, a reset link, CANCELLED by a router or a
server, or a stall past the answer timeout), a new stream is opened and every unanswered
scan is sent again, in order, before new ones. A response whose request_id has already been
answered is dropped, so each scan gets exactly one answer however many times the link was
cut. The bookkeeping and every decision are ``core.StreamCore``'s; this module is the
threads around it.
"""

from __future__ import annotations

import itertools
import queue
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import grpc
import numpy as np

from soar_client.codec import CodecError
from soar_client.core import Fail, Reconnect, StreamCore
from soar_client.results import StreamItem
from soar_client.sensor_image import SensorIntrinsics


@dataclass(frozen=True)
class SensorScan:
    """A known sensor's organized scan (beams, columns, 3) and its range image (m), in place of
    points: it goes as ``sensor-range`` with the intrinsics in every payload (~5 % more bytes), so
    a stream resumed on a restarted server needs no resend of them."""

    points: np.ndarray
    sensor: SensorIntrinsics
    ranges: np.ndarray | None = None


# A scan: its points (or a SensorScan), (request_id, points), or (request_id, points, gravity)
# where gravity is this scan's own IMU down vector (or (down, sigma_deg)), replacing the
# stream's one prior.
ScanInput = np.ndarray | SensorScan | tuple[str, Any] | tuple[str, Any, Any]
_POLL_S = 0.05


def split_scan(item: ScanInput, counter: Iterator[int], prefix: str) -> tuple[str, Any]:
    """A scan as given -> (request_id, points or (points, gravity)); bare arrays get ``<prefix>-<n>``."""
    if isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], str):
        return item[0], item[1]
    if isinstance(item, tuple) and len(item) == 3 and isinstance(item[0], str):
        return item[0], (item[1], item[2])
    return f"{prefix}-{next(counter)}", item


def scan_gravity(scan: Any, default: Any) -> tuple[np.ndarray, Any]:
    """(points, the Gravity message for this scan): its own when it brings one, else `default`."""
    from soar_client.gravity import gravity_message

    if isinstance(scan, tuple):
        points, g = scan
        if g is None:
            return points, default
        if len(g) == 2 and not isinstance(g[0], int | float):
            return points, gravity_message(g[0], None, g[1])
        return points, gravity_message(g)
    return scan, default


class ResumableStream:
    def __init__(
        self,
        *,
        open_call: Callable[[Iterator[Any]], Any],
        build: Callable[[str, np.ndarray], tuple[Any, int]],
        scans: Iterable[ScanInput],
        core: StreamCore,
    ) -> None:
        self._open_call = open_call
        self._build = build
        self._scans = scans
        self._core = core
        self._cond = threading.Condition()  # guards the core
        self._closing = False
        self._events: queue.Queue[tuple[str, int, Any]] = queue.Queue()
        self._stop = threading.Event()
        self._call: Any = None

    # ------------------------------------------------------------ threads

    def _feed(self) -> None:
        """Pull the caller's scans, encode them and queue them, at most ``window`` in flight."""
        counter = itertools.count()
        prefix = uuid.uuid4().hex[:12]
        core = self._core
        try:
            for item in self._scans:
                rid, points = split_scan(item, counter, prefix)
                with self._cond:
                    while not core.has_room() and not self._closing:
                        self._cond.wait(_POLL_S)
                    if self._closing:
                        return
                    admitted = core.admit(rid)
                if not admitted:
                    self._events.put(("wake", -1, None))
                    continue
                try:
                    req, nbytes = self._build(rid, points)
                except (CodecError, ValueError, TypeError) as exc:
                    with self._cond:
                        core.refuse(rid, str(exc))
                    self._events.put(("wake", -1, None))
                    continue
                with self._cond:
                    core.queue(rid, req, nbytes)
                    self._cond.notify_all()
        except Exception as exc:  # the caller's iterator failed: end the stream with its error
            self._events.put(("fail", -1, exc))
        finally:
            with self._cond:
                core.end_input()
                self._cond.notify_all()
            self._events.put(("wake", -1, None))

    def _requests(self, stop: threading.Event) -> Iterator[Any]:
        """The request side of one stream attempt; ends (half-closes) when the input is done."""
        while True:
            with self._cond:
                req = None
                while not stop.is_set():
                    req = self._core.next_request(time.monotonic())
                    if req is not None or self._core.writing_done():
                        break
                    self._cond.wait(_POLL_S)
            if req is None:
                return
            yield req

    def _read(self, call: Any, attempt: int) -> None:
        try:
            for resp in call:
                self._events.put(("resp", attempt, resp))
            self._events.put(("end", attempt, None))
        except grpc.RpcError as err:
            self._events.put(("end", attempt, err))

    # ------------------------------------------------------------ attempts

    def _open(self) -> None:
        """Drop the current stream (if any) and open the next; unanswered scans go first."""
        with self._cond:
            self._stop.set()
            attempt = self._core.reopen()
            self._stop = stop = threading.Event()
            self._cond.notify_all()
        if self._call is not None:
            self._call.cancel()
        self._call = call = self._open_call(self._requests(stop))
        name = f"soar-stream-read-{attempt}"
        threading.Thread(target=self._read, args=(call, attempt), daemon=True, name=name).start()

    def _finished(self) -> bool:
        with self._cond:
            return self._core.finished()

    def run(self) -> Iterator[StreamItem]:
        feeder = threading.Thread(target=self._feed, daemon=True, name="soar-stream-feed")
        feeder.start()
        core = self._core
        try:
            self._open()
            while not self._finished():
                with self._cond:
                    local = core.take_local()
                if local is not None:
                    yield local
                    continue
                try:
                    kind, attempt, value = self._events.get(timeout=_POLL_S)
                except queue.Empty:
                    kind, attempt, value = "tick", -1, None
                if kind == "fail":
                    raise value
                with self._cond:
                    item, action = core.event(kind, attempt, value, time.monotonic())
                    if kind == "resp":
                        self._cond.notify_all()  # room for the feeder
                if item is not None:
                    yield item
                if isinstance(action, Fail):
                    raise action.error
                if isinstance(action, Reconnect):
                    time.sleep(action.delay_s)
                    self._open()
        finally:
            with self._cond:
                self._closing = True
                self._stop.set()
                self._cond.notify_all()
            if self._call is not None:
                self._call.cancel()
