"""A bidirectional localization stream that survives link drops (blocking, threads).

Every scan the caller hands in is *unanswered* until a response with its request_id
arrives. When the stream breaks with UNAVAILABLE (or stalls past the answer timeout), a new
stream is opened and every unanswered scan is sent again, in order, before new ones. A
response whose request_id has already been answered is dropped, so each scan gets exactly
one answer however many times the link was cut.
"""

from __future__ import annotations

import itertools
import queue
import threading
import time
import uuid
from collections import OrderedDict, deque
from collections.abc import Callable, Iterable, Iterator
from typing import Any

import grpc
import numpy as np

from soar_client.codec import CodecError
from soar_client.errors import BadScanError, SoarError, UnavailableError, from_rpc_error, from_status_number
from soar_client.link import Backoff, is_retryable
from soar_client.results import StreamItem, result_from_proto

ScanInput = np.ndarray | tuple[str, np.ndarray]
_POLL_S = 0.05


def split_scan(item: ScanInput, counter: Iterator[int], prefix: str) -> tuple[str, np.ndarray]:
    """A scan as given -> (request_id, points); bare arrays get ``<prefix>-<n>``."""
    if isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], str):
        return item[0], item[1]
    return f"{prefix}-{next(counter)}", item  # type: ignore[return-value]


class ResumableStream:
    def __init__(
        self,
        *,
        open_call: Callable[[Iterator[Any]], Any],
        build: Callable[[str, np.ndarray], tuple[Any, int]],
        scans: Iterable[ScanInput],
        window: int,
        answer_timeout: float,
        retries: int,
        backoff: Backoff,
    ) -> None:
        if window < 1:
            raise ValueError("window must be >= 1")
        self._open_call = open_call
        self._build = build
        self._scans = scans
        self._window = window
        self._answer_timeout = answer_timeout
        self._retries = retries
        self._backoff = backoff
        self._cond = threading.Condition()
        self._unanswered: OrderedDict[str, tuple[Any, int]] = OrderedDict()  # rid -> (request, bytes)
        self._answered: set[str] = set()
        self._outbox: deque[str] = deque()
        self._sent_at: dict[str, float] = {}
        self._feeder_done = False
        self._local_unyielded = 0  # scans refused on this side, answered but not yet yielded
        self._closing = False
        self._events: queue.Queue[tuple[str, int, Any]] = queue.Queue()
        self._attempt = 0
        self._stop = threading.Event()
        self._call: Any = None

    # ------------------------------------------------------------ threads

    def _feed(self) -> None:
        """Pull the caller's scans, encode them and queue them, at most ``window`` in flight."""
        counter = itertools.count()
        prefix = uuid.uuid4().hex[:12]
        try:
            for item in self._scans:
                rid, points = split_scan(item, counter, prefix)
                with self._cond:
                    while len(self._unanswered) >= self._window and not self._closing:
                        self._cond.wait(_POLL_S)
                    if self._closing:
                        return
                    duplicate = rid in self._unanswered or rid in self._answered
                if duplicate:
                    self._count_local()
                    self._events.put(
                        ("local", -1, StreamItem(rid, error=BadScanError(f"duplicate request_id {rid!r}")))
                    )
                    continue
                try:
                    req, nbytes = self._build(rid, points)
                except (CodecError, ValueError, TypeError) as exc:
                    with self._cond:
                        self._answered.add(rid)
                    self._count_local()
                    self._events.put(("local", -1, StreamItem(rid, error=BadScanError(str(exc)))))
                    continue
                with self._cond:
                    self._unanswered[rid] = (req, nbytes)
                    self._outbox.append(rid)
                    self._cond.notify_all()
        except Exception as exc:  # the caller's iterator failed: end the stream with its error
            self._events.put(("fail", -1, exc))
        finally:
            with self._cond:
                self._feeder_done = True
                self._cond.notify_all()
            self._events.put(("wake", -1, None))

    def _count_local(self) -> None:
        with self._cond:
            self._local_unyielded += 1

    def _requests(self, stop: threading.Event) -> Iterator[Any]:
        """The request side of one stream attempt; ends (half-closes) when the input is done."""
        while True:
            with self._cond:
                while not self._outbox and not self._feeder_done and not stop.is_set():
                    self._cond.wait(_POLL_S)
                if stop.is_set():
                    return
                if not self._outbox:
                    return
                rid = self._outbox.popleft()
                entry = self._unanswered.get(rid)
                if entry is None:
                    continue  # answered meanwhile (a late response from the previous stream)
                self._sent_at[rid] = time.monotonic()
            yield entry[0]

    def _read(self, call: Any, attempt: int) -> None:
        try:
            for resp in call:
                self._events.put(("resp", attempt, resp))
            self._events.put(("end", attempt, None))
        except grpc.RpcError as err:
            self._events.put(("end", attempt, err))

    # ------------------------------------------------------------ attempts

    def _open(self) -> None:
        self._attempt += 1
        self._stop = threading.Event()
        call = self._open_call(self._requests(self._stop))
        self._call = call
        threading.Thread(
            target=self._read, args=(call, self._attempt), daemon=True, name="soar-stream-read"
        ).start()

    def _reopen(self) -> None:
        """Drop the current stream; every unanswered scan goes first on the next one."""
        with self._cond:
            self._stop.set()
            self._outbox = deque(self._unanswered.keys())
            self._sent_at.clear()
            self._cond.notify_all()
        if self._call is not None:
            self._call.cancel()
        self._open()

    def _answer(self, resp: Any) -> StreamItem | None:
        rid = resp.request_id
        now = time.monotonic()
        with self._cond:
            entry = self._unanswered.pop(rid, None)
            if entry is None:
                return None  # a duplicate (answered before the cut) or not ours
            self._answered.add(rid)
            sent = self._sent_at.pop(rid, now)
            self._cond.notify_all()
        latency = (now - sent) * 1000.0
        nbytes = entry[1]
        if resp.WhichOneof("outcome") == "error":
            err = from_status_number(resp.error.code, resp.error.message)
            return StreamItem(rid, error=err, bytes_sent=nbytes, latency_ms=latency)
        result = result_from_proto(resp.result, bytes_sent=nbytes, latency_ms=latency)
        return StreamItem(rid, result=result, bytes_sent=nbytes, latency_ms=latency)

    def _finished(self) -> bool:
        with self._cond:
            return self._feeder_done and not self._unanswered and not self._local_unyielded

    def _stalled(self) -> bool:
        with self._cond:
            oldest = min(self._sent_at.values(), default=None)
        return oldest is not None and time.monotonic() - oldest > self._answer_timeout

    def run(self) -> Iterator[StreamItem]:
        feeder = threading.Thread(target=self._feed, daemon=True, name="soar-stream-feed")
        feeder.start()
        failures = 0  # consecutive broken streams without an answer in between
        try:
            self._open()
            while not self._finished():
                try:
                    kind, attempt, value = self._events.get(timeout=_POLL_S)
                except queue.Empty:
                    kind, attempt, value = "tick", -1, None
                if kind == "resp":
                    item = self._answer(value)
                    if item is not None:
                        failures = 0
                        yield item
                    continue
                if kind == "local":
                    with self._cond:
                        self._local_unyielded -= 1
                    yield value
                    continue
                if kind == "fail":
                    raise value
                broken: SoarError | None = None
                if kind == "end" and attempt == self._attempt:
                    if value is None:
                        if self._finished():
                            break
                        broken = UnavailableError("UNAVAILABLE: stream ended with scans unanswered")
                    elif is_retryable(value.code()):
                        broken = from_rpc_error(value)
                    else:
                        raise from_rpc_error(value)
                elif kind == "tick" and self._stalled():
                    broken = UnavailableError(f"UNAVAILABLE: no answer within {self._answer_timeout:.1f} s")
                if broken is None:
                    continue
                if failures >= self._retries:
                    raise broken
                time.sleep(self._backoff.delay(failures))
                failures += 1
                self._reopen()
        finally:
            with self._cond:
                self._closing = True
                self._stop.set()
                self._cond.notify_all()
            if self._call is not None:
                self._call.cancel()
