"""The client's decisions without I/O: stream resumption and retries (sans-IO, as h11).

``StreamCore`` keeps the books of one resumable localization stream: which scans are
unanswered, which go (again) on the next stream, what an answer or the end of a stream
means, and when a broken stream is reopened or given up. ``Retries`` decides how long a
unary call or a broken stream waits before its next try, within one time budget. Neither
sleeps, reads a clock nor touches a socket: the drivers (``stream.ResumableStream`` with
threads, ``aio._AsyncResumableStream`` with tasks, and the two clients' ``_call``) pass in
events and the time, and act on the answer.
The core is not thread-safe; the threaded driver holds its lock around every call.
"""

from __future__ import annotations

from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Any

import grpc

from soar_client.errors import BadScanError, SoarError, UnavailableError, from_rpc_error, from_status_number
from soar_client.link import is_retryable, is_stream_break
from soar_client.options import ClientOptions
from soar_client.results import StreamItem, result_from_proto

# ---- what the driver does next ------------------------------------------------------------


@dataclass(frozen=True)
class Continue:
    """Nothing to do: wait for the next event."""


@dataclass(frozen=True)
class Reconnect:
    """Wait ``delay_s``, then ``reopen()`` and open a new stream."""

    delay_s: float


@dataclass(frozen=True)
class Fail:
    """End the stream by raising ``error``."""

    error: SoarError


Action = Continue | Reconnect | Fail
CONTINUE = Continue()


class Retries:
    """Tries again after failures, bounded by count (``retries``) and by time
    (``retry_budget_s`` from the first failure): a unary call's, and a stream's reconnects
    since its last answer, so both ride out the same outage."""

    def __init__(self, options: ClientOptions, started: float) -> None:
        self._options = options
        self._started = started
        self.attempt = 0

    def wait(self, now: float) -> float | None:
        """Seconds to wait before trying again, or None: give up. The wait never ends past
        the budget, but the last try is made inside it; the budget, not the count, is what
        spans an outage."""
        o = self._options
        remaining = o.retry_budget_s - (now - self._started)
        if (o.retries is not None and self.attempt >= o.retries) or remaining <= 0:
            return None
        self.attempt += 1
        return min(o.backoff.delay(self.attempt - 1), remaining)

    def after(self, code: grpc.StatusCode | None, now: float) -> float | None:
        """A unary call's wait after a failure with ``code`` (UNAVAILABLE only), or None."""
        return self.wait(now) if is_retryable(code) else None


class StreamCore:
    """The books of a resumable stream. Every scan is unanswered until a response with its
    request_id arrives; a reopened stream sends every unanswered scan first, in order; a
    response for a scan already answered is dropped, so each scan gets one answer."""

    def __init__(self, options: ClientOptions, *, window: int, answer_timeout: float) -> None:
        if window < 1:
            raise ValueError("window must be >= 1")
        self.options = options
        self.window = window
        self.answer_timeout = answer_timeout
        self.attempt = 0  # the stream now open; events of older ones are stale
        self.input_done = False
        self._unanswered: OrderedDict[str, tuple[Any, int]] = OrderedDict()  # rid -> (request, bytes)
        self._answered: set[str] = set()
        self._outbox: deque[str] = deque()
        self._sent_at: dict[str, float] = {}
        self._local: deque[StreamItem] = deque()  # answered on this side, not yet yielded
        self._retries: Retries | None = None  # reconnects since the first break after an answer

    # ---- the caller's scans ---------------------------------------------------------------

    def has_room(self) -> bool:
        return len(self._unanswered) < self.window

    def admit(self, rid: str) -> bool:
        """True if ``rid`` may be built and sent; a duplicate is answered here with an error."""
        if rid in self._unanswered or rid in self._answered:
            self._local.append(StreamItem(rid, error=BadScanError(f"duplicate request_id {rid!r}")))
            return False
        return True

    def queue(self, rid: str, request: Any, nbytes: int) -> None:
        self._unanswered[rid] = (request, nbytes)
        self._outbox.append(rid)

    def refuse(self, rid: str, message: str) -> None:
        """The scan could not be encoded: it is answered here with BadScanError."""
        self._answered.add(rid)
        self._local.append(StreamItem(rid, error=BadScanError(message)))

    def end_input(self) -> None:
        self.input_done = True

    # ---- the request side -----------------------------------------------------------------

    def next_request(self, now: float) -> Any | None:
        """The next request to write on the open stream, or None when none is queued."""
        while self._outbox:
            rid = self._outbox.popleft()
            entry = self._unanswered.get(rid)
            if entry is not None:  # else answered meanwhile (a late answer from the last stream)
                self._sent_at[rid] = now
                return entry[0]
        return None

    def writing_done(self) -> bool:
        """The request side may half-close: no more input and nothing left to write."""
        return self.input_done and not self._outbox

    # ---- the response side ----------------------------------------------------------------

    def receive(self, resp: Any, now: float) -> StreamItem | None:
        """A response -> the item to yield, or None for a duplicate (or a stranger's)."""
        rid = resp.request_id
        entry = self._unanswered.pop(rid, None)
        if entry is None:
            return None
        self._answered.add(rid)
        self._retries = None
        latency = (now - self._sent_at.pop(rid, now)) * 1000.0
        nbytes = entry[1]
        if resp.WhichOneof("outcome") == "error":
            err = from_status_number(resp.error.code, resp.error.message)
            return StreamItem(rid, error=err, bytes_sent=nbytes, latency_ms=latency)
        result = result_from_proto(resp.result, bytes_sent=nbytes, latency_ms=latency)
        return StreamItem(rid, result=result, bytes_sent=nbytes, latency_ms=latency)

    def take_local(self) -> StreamItem | None:
        """An item answered on this side (duplicate id, unencodable scan), in order."""
        return self._local.popleft() if self._local else None

    def stream_ended(self, attempt: int, error: grpc.RpcError | None, now: float) -> Action:
        """Stream ``attempt`` ended, cleanly (``error`` None) or with an RPC error."""
        if attempt != self.attempt:
            return CONTINUE  # an older stream, already replaced
        if error is None:
            if self.input_done and not self._unanswered:
                return CONTINUE  # done; what is left to yield is local
            return self._broken(UnavailableError("UNAVAILABLE: stream ended with scans unanswered"), now)
        if is_stream_break(error):
            # Resending is safe: answers are paired by request id and the unanswered ones resent.
            return self._broken(from_rpc_error(error), now)
        return Fail(from_rpc_error(error))

    def cancelled_here(self, attempt: int) -> Action:
        """Stream ``attempt`` was cancelled by this process (the caller closed the channel):
        never resumed. grpc.aio reports it so, not as an RpcError."""
        if attempt != self.attempt:
            return CONTINUE  # the driver cancelled a stream it replaced
        return Fail(SoarError("CANCELLED: the stream was cancelled here", grpc.StatusCode.CANCELLED))

    def tick(self, now: float) -> Action:
        """Time passed without an event: a scan waiting past the answer timeout breaks the stream."""
        oldest = min(self._sent_at.values(), default=None)
        if oldest is not None and now - oldest > self.answer_timeout:
            stalled = f"UNAVAILABLE: no answer within {self.answer_timeout:.1f} s"
            return self._broken(UnavailableError(stalled), now)
        return CONTINUE

    def event(
        self, kind: str, attempt: int, value: Any, now: float
    ) -> tuple[StreamItem | None, Action | None]:
        """A driver's event (a response, a stream's end or cancel, a tick) -> what to yield, what to do."""
        if kind == "resp":
            return self.receive(value, now), None
        if kind == "end":
            return None, self.stream_ended(attempt, value, now)
        if kind == "cancelled":
            return None, self.cancelled_here(attempt)
        if kind == "tick":
            return None, self.tick(now)
        return None, None  # a wake-up

    def _broken(self, error: SoarError, now: float) -> Action:
        """Reconnect after a backoff while the retries and their budget last, counted from
        the first break since the last answer (an outage), as a unary call's from its first try."""
        if self._retries is None:
            self._retries = Retries(self.options, now)
        wait = self._retries.wait(now)
        return Fail(error) if wait is None else Reconnect(wait)

    def reopen(self) -> int:
        """A new stream: every unanswered scan is queued again, oldest first. Returns its attempt."""
        self.attempt += 1
        self._outbox = deque(self._unanswered.keys())
        self._sent_at.clear()
        return self.attempt

    def finished(self) -> bool:
        """Every scan answered and yielded, and no more input."""
        return self.input_done and not self._unanswered and not self._local
