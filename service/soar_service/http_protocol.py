"""uvicorn's h11 protocol with the limits a public listener needs, answering in our JSON.

uvicorn has a keep-alive timeout but no header or body timeout and no connection cap, and
what h11 refuses before the app runs (a bad Content-Length, a header block over the limit)
it answers as text/plain. Here, per connection:

- headers must arrive within `header_timeout_s` of the connection opening or of the first
  byte of the next request; a body within `body_timeout_s` of its headers (408);
- an idle keep-alive connection closes after `keepalive_timeout_s` (uvicorn's own timer);
- past `max_connections` open connections a new one gets 503 and is closed;
- a header block over `MAX_HEADER_BYTES` is refused with 431 (h11 only limits a block that
  arrives in pieces, so one big send would pass);
- protocol errors answer the service's JSON error body with h11's status (400, 431).
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from soar_service.errors import ServiceError, error_bytes
from soar_service.localizer import new_request_id
from soar_service.settings import Settings

log = logging.getLogger("soar_service.http")

MAX_HEADER_BYTES = 16 * 1024  # h11's and uvicorn's default for a block in pieces

REASONS = {
    400: b"Bad Request",
    408: b"Request Timeout",
    431: b"Request Header Fields Too Large",
    503: b"Service Unavailable",
}


def raw_error(err: ServiceError) -> bytes:
    """A whole HTTP/1.1 error response, for answers outside any request cycle."""
    body = error_bytes(err, new_request_id())
    status = err.http_status
    head = (
        f"HTTP/1.1 {status} ".encode()
        + REASONS.get(status, b"Error")
        + b"\r\ncontent-type: application/json\r\nconnection: close\r\n"
        + f"content-length: {len(body)}\r\n\r\n".encode()
    )
    return head + body


class LimitedH11Protocol(H11Protocol):
    settings: Settings  # set on the subclass `protocol_for` makes

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._timer: asyncio.TimerHandle | None = None
        self._timer_phase = ""
        self._got_bytes = False  # of the request now being read
        self._protocol_error: h11.RemoteProtocolError | None = None
        next_event = self.conn.next_event

        def recording_next_event() -> Any:
            # uvicorn drops the exception before send_400_response; keep its status hint.
            try:
                return next_event()
            except h11.RemoteProtocolError as exc:
                self._protocol_error = exc
                raise

        self.conn.next_event = recording_next_event  # type: ignore[method-assign]

    # ---- timers ------------------------------------------------------------------------
    def _arm(self, phase: str, seconds: float) -> None:
        if self._timer_phase == phase:
            return
        self._disarm()
        self._timer_phase = phase
        self._timer = self.loop.call_later(seconds, self._expired, phase)

    def _disarm(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
        self._timer, self._timer_phase = None, ""

    def _expired(self, phase: str) -> None:
        self._timer, self._timer_phase = None, ""
        if self.transport.is_closing():
            return
        if phase == "headers" and not self._got_bytes:
            self.transport.close()  # a connection that never sent a byte: nothing to answer
            return
        limit = self.settings.header_timeout_s if phase == "headers" else self.settings.body_timeout_s
        message = f"request {phase} not received within {limit:g} s"
        err = ServiceError("DEADLINE_EXCEEDED", message, status=408)
        if self.cycle is not None and not self.cycle.response_complete:
            if self.cycle.response_started:
                self.transport.close()
                return
            # The app is waiting for body bytes: it sees a disconnect and answers nothing.
            self.cycle.disconnected = True
            self.cycle.message_event.set()
        log.info("closing a slow HTTP connection: %s", err.message)
        self._refuse(err)

    def _follow_state(self) -> None:
        """Arm the timer that matches where the request stands."""
        state = self.conn.their_state
        if state is h11.SEND_BODY:
            self._arm("body", self.settings.body_timeout_s)
        elif state is h11.IDLE and self._got_bytes:
            self._arm("headers", self.settings.header_timeout_s)
        elif state is not h11.IDLE:
            self._disarm()

    # ---- protocol events -----------------------------------------------------------------
    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        if len(self.connections) > self.settings.max_connections:
            err = ServiceError(
                "UNAVAILABLE",
                f"too many open connections (max_connections {self.settings.max_connections})",
                status=503,
            )
            self._refuse(err)
            return
        self._arm("headers", self.settings.header_timeout_s)

    def data_received(self, data: bytes) -> None:
        if data and self.conn.their_state is h11.IDLE:
            self._got_bytes = True
            head = self.conn.trailing_data[0] + data  # the request line and headers so far
            end = head.find(b"\r\n\r\n")
            if (end if end >= 0 else len(head)) > MAX_HEADER_BYTES:
                self._refuse(
                    ServiceError(
                        "INVALID_ARGUMENT", f"request headers over {MAX_HEADER_BYTES} bytes", status=431
                    )
                )
                return
        super().data_received(data)
        if not self.transport.is_closing():
            self._follow_state()

    def on_response_complete(self) -> None:
        self._disarm()
        self._got_bytes = False
        super().on_response_complete()  # arms uvicorn's keep-alive timer
        if not self.transport.is_closing() and self.conn.their_state is not h11.IDLE:
            self._follow_state()  # a pipelined request already started

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def send_400_response(self, msg: str) -> None:
        hint = getattr(self._protocol_error, "error_status_hint", 400) or 400
        detail = str(self._protocol_error) if self._protocol_error is not None else msg
        self._refuse(ServiceError("INVALID_ARGUMENT", f"malformed HTTP request: {detail}", status=int(hint)))

    def _refuse(self, err: ServiceError) -> None:
        self._disarm()
        if not self.transport.is_closing():
            self.transport.write(raw_error(err))
            self.transport.close()


def protocol_for(settings: Settings) -> type[LimitedH11Protocol]:
    """A protocol class bound to these settings (uvicorn builds one instance per connection)."""
    return type("SoarH11Protocol", (LimitedH11Protocol,), {"settings": settings})
