"""The sans-IO core of the client: stream resumption and retry decisions, with no sockets,
threads or clocks (events and times are passed in)."""

from __future__ import annotations

import dataclasses

import grpc
import pytest

from soar_client.core import CONTINUE, Fail, Reconnect, Retries, StreamCore
from soar_client.errors import BadScanError, SoarError, UnavailableError, UnknownMapError
from soar_client.link import Backoff
from soar_client.options import ClientOptions
from soar_client.proto import localization_pb2 as pb

NO_WAIT = Backoff(base_s=0.0, cap_s=0.0)


class RpcError(grpc.RpcError):
    def __init__(self, code: grpc.StatusCode, details: str | None = None) -> None:
        self._code = code
        self._details = code.name if details is None else details

    def code(self) -> grpc.StatusCode:
        return self._code

    def details(self) -> str:
        return self._details


def answer(rid: str) -> pb.LocalizeStreamResponse:
    return pb.LocalizeStreamResponse(request_id=rid, result=pb.LocalizeResult(map_id="m"))


def core_with(*rids: str, window: int = 8, retries: int | None = 3, budget_s: float = 10.0) -> StreamCore:
    opts = ClientOptions(retries=retries, retry_budget_s=budget_s, backoff=NO_WAIT)
    core = StreamCore(opts, window=window, answer_timeout=1.0)
    core.reopen()
    for rid in rids:
        assert core.admit(rid)
        core.queue(rid, f"req-{rid}", 10)
    return core


def drain(core: StreamCore, now: float = 0.0) -> list[str]:
    sent = []
    while (req := core.next_request(now)) is not None:
        sent.append(req)
    return sent


def test_a_reopened_stream_resends_the_unanswered_in_order_and_drops_duplicates() -> None:
    core = core_with("a", "b", "c")
    assert drain(core) == ["req-a", "req-b", "req-c"]
    item = core.receive(answer("b"), now=0.25)
    assert item is not None and item.request_id == "b" and item.latency_ms == pytest.approx(250.0)
    action = core.stream_ended(core.attempt, RpcError(grpc.StatusCode.UNAVAILABLE), 0.0)
    assert isinstance(action, Reconnect) and action.delay_s == 0.0
    core.reopen()
    assert drain(core) == ["req-a", "req-c"]
    assert core.receive(answer("b"), now=1.0) is None  # the late duplicate of an answered scan
    assert core.receive(answer("a"), now=1.0) is not None
    assert core.receive(answer("c"), now=1.0) is not None
    core.end_input()
    assert core.finished()


def test_stale_ends_are_ignored_and_a_clean_end_with_nothing_left_is_not_a_failure() -> None:
    core = core_with("a")
    drain(core)
    old = core.attempt
    core.reopen()
    assert core.stream_ended(old, RpcError(grpc.StatusCode.UNAVAILABLE), 0.0) == CONTINUE
    core.receive(answer("a"), now=0.0)
    core.end_input()
    assert core.stream_ended(core.attempt, None, 0.0) == CONTINUE
    assert core.finished()


def test_a_clean_end_with_scans_unanswered_breaks_the_stream() -> None:
    core = core_with("a")
    drain(core)
    assert isinstance(core.stream_ended(core.attempt, None, 0.0), Reconnect)


def test_retries_count_consecutive_failures_and_an_answer_resets_them() -> None:
    core = core_with("a", "b", retries=2)
    unavailable = RpcError(grpc.StatusCode.UNAVAILABLE)
    for _ in range(2):
        assert isinstance(core.stream_ended(core.attempt, unavailable, 0.0), Reconnect)
        core.reopen()
    core.receive(answer("a"), now=0.0)
    assert isinstance(core.stream_ended(core.attempt, unavailable, 0.0), Reconnect)
    core.reopen()
    assert isinstance(core.stream_ended(core.attempt, unavailable, 0.0), Reconnect)
    core.reopen()
    failed = core.stream_ended(core.attempt, unavailable, 0.0)
    assert isinstance(failed, Fail) and isinstance(failed.error, UnavailableError)


def test_errors_other_than_unavailable_end_the_stream_at_once() -> None:
    core = core_with("a")
    failed = core.stream_ended(core.attempt, RpcError(grpc.StatusCode.NOT_FOUND), 0.0)
    assert isinstance(failed, Fail) and isinstance(failed.error, UnknownMapError)


# What grpc reports: a router whose replica died resets the stream (HAProxy: RST_STREAM(CANCEL)).
ROUTER_RESET = "Stream removed (RST_STREAM (Received RST_STREAM with error code 8))"


def test_a_stream_cancelled_by_its_router_or_server_resumes_one_cancelled_here_does_not() -> None:
    core = core_with("a", "b")
    drain(core)
    core.receive(answer("a"), now=0.0)
    for peer in (ROUTER_RESET, "the server is shutting down"):
        assert isinstance(
            core.stream_ended(core.attempt, RpcError(grpc.StatusCode.CANCELLED, peer), 0.0), Reconnect
        )
        core.reopen()
        assert drain(core) == ["req-b"]  # only the unanswered scan goes again
    for here in ("Locally cancelled by application!", "Channel closed!"):
        failed = core.stream_ended(core.attempt, RpcError(grpc.StatusCode.CANCELLED, here), 0.0)
        assert isinstance(failed, Fail) and failed.error.code == grpc.StatusCode.CANCELLED
    assert core.cancelled_here(core.attempt - 1) == CONTINUE  # a stream the driver replaced
    failed = core.cancelled_here(core.attempt)
    assert isinstance(failed, Fail) and type(failed.error) is SoarError
    assert failed.error.code == grpc.StatusCode.CANCELLED


def test_stream_reconnects_are_bounded_by_the_unary_budget_from_the_first_break() -> None:
    """retries=None (the default): a replica back 2.3 s after a kill -9 is waited for, however
    many quick refusals come in between; past the budget the stream gives up."""
    core = core_with("a", "b", retries=None, budget_s=10.0)
    unavailable = RpcError(grpc.StatusCode.UNAVAILABLE, "failed to connect to all addresses")
    for k in range(50):  # refused every 0.05 s for 2.5 s
        assert isinstance(core.stream_ended(core.attempt, unavailable, 100.0 + 0.05 * k), Reconnect)
        core.reopen()
    core.receive(answer("a"), now=102.6)  # the replica is back
    for t in (200.0, 205.0, 209.9):  # the budget counts from the first break after that answer
        assert isinstance(core.stream_ended(core.attempt, unavailable, t), Reconnect)
        core.reopen()
    failed = core.stream_ended(core.attempt, unavailable, 210.0)
    assert isinstance(failed, Fail) and isinstance(failed.error, UnavailableError)
    stalled = core_with("x", retries=None, budget_s=1.0)  # a stall counts as a break too
    drain(stalled, now=0.0)
    assert isinstance(stalled.tick(1.5), Reconnect)
    stalled.reopen()
    drain(stalled, now=1.5)
    assert isinstance(stalled.tick(2.6), Fail)


def test_a_scan_waiting_past_the_answer_timeout_breaks_the_stream() -> None:
    core = core_with("a")
    drain(core, now=10.0)
    assert core.tick(10.9) == CONTINUE
    assert isinstance(core.tick(11.1), Reconnect)


def test_window_duplicates_and_refusals_are_answered_locally_in_order() -> None:
    core = core_with("a", window=2)
    assert core.has_room()
    assert not core.admit("a")
    core.refuse("bad", "not a scan")
    core.queue("b", "req-b", 1)
    assert not core.has_room()
    core.end_input()
    first, second = core.take_local(), core.take_local()
    assert first is not None and first.request_id == "a" and isinstance(first.error, BadScanError)
    assert second is not None and second.request_id == "bad" and "not a scan" in str(second.error)
    assert core.take_local() is None
    assert not core.admit("bad")  # a refused id counts as answered
    core.take_local()
    drain(core)
    core.receive(answer("a"), 0.0)
    assert not core.finished()
    core.receive(answer("b"), 0.0)
    assert core.finished()


def test_unary_retry_is_bounded_by_count_and_by_budget() -> None:
    opts = ClientOptions(retries=2, retry_budget_s=10.0, backoff=NO_WAIT)
    retry = Retries(opts, started=0.0)
    assert retry.after(grpc.StatusCode.NOT_FOUND, 0.0) is None
    assert retry.after(grpc.StatusCode.UNAVAILABLE, 0.0) == 0.0
    assert retry.after(grpc.StatusCode.UNAVAILABLE, 0.0) == 0.0
    assert retry.after(grpc.StatusCode.UNAVAILABLE, 0.0) is None
    budget = Retries(dataclasses.replace(opts, retries=None), started=0.0)
    assert budget.after(grpc.StatusCode.UNAVAILABLE, 9.0) == 0.0
    assert budget.after(grpc.StatusCode.UNAVAILABLE, 10.0) is None


def test_options_are_frozen_and_checked_once() -> None:
    opts = ClientOptions.of(timeout=2.0, options={"grpc.x": 1}, backoff=None)
    assert opts.timeout == 2.0 and opts.channel_options == {"grpc.x": 1} and opts.backoff == Backoff()
    with pytest.raises(dataclasses.FrozenInstanceError):
        opts.timeout = 1.0  # type: ignore[misc]
    for bad in ({"timeout": 0}, {"retries": -1}, {"retry_budget_s": -1}, {"keepalive_time_ms": 5000}):
        with pytest.raises(ValueError):
            ClientOptions(**bad)
    assert ClientOptions.of(opts, retries=1).timeout == 2.0


def test_a_stream_cut_by_its_transport_resumes_a_server_internal_error_fails() -> None:
    """grpc-core ends a stream whose link resets with INTERNAL; that is a broken link, not a verdict."""
    import grpc

    from soar_client.link import is_transport_reset

    class _Err(grpc.RpcError):
        def __init__(self, code, details):
            self._c, self._d = code, details

        def code(self):
            return self._c

        def details(self):
            return self._d

    assert is_transport_reset(_Err(grpc.StatusCode.INTERNAL, "Internal error from Core"))
    assert is_transport_reset(_Err(grpc.StatusCode.INTERNAL, "Received RST_STREAM with error code 2"))
    assert not is_transport_reset(_Err(grpc.StatusCode.INTERNAL, "the map's graph failed"))
    assert not is_transport_reset(_Err(grpc.StatusCode.INVALID_ARGUMENT, "Internal error from Core"))
    # HAProxy ending the stream of a replica whose connection dropped, with no status at all.
    assert is_transport_reset(
        _Err(grpc.StatusCode.UNKNOWN, "Stream removed (Data frame with END_STREAM flag received)")
    )
    assert not is_transport_reset(_Err(grpc.StatusCode.UNKNOWN, "Unexpected <class 'KeyError'>: 'x'"))
