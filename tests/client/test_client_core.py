"""The sans-IO core of the client: stream resumption and retry decisions, with no sockets,
threads or clocks (events and times are passed in)."""

from __future__ import annotations

import dataclasses

import grpc
import pytest

from soar_client.core import CONTINUE, Fail, Reconnect, StreamCore, UnaryRetry
from soar_client.errors import BadScanError, UnavailableError, UnknownMapError
from soar_client.link import Backoff
from soar_client.options import ClientOptions
from soar_client.proto import localization_pb2 as pb

NO_WAIT = Backoff(base_s=0.0, cap_s=0.0)


class RpcError(grpc.RpcError):
    def __init__(self, code: grpc.StatusCode) -> None:
        self._code = code

    def code(self) -> grpc.StatusCode:
        return self._code

    def details(self) -> str:
        return self._code.name


def answer(rid: str) -> pb.LocalizeStreamResponse:
    return pb.LocalizeStreamResponse(request_id=rid, result=pb.LocalizeResult(map_id="m"))


def core_with(*rids: str, window: int = 8, retries: int = 3) -> StreamCore:
    core = StreamCore(window=window, answer_timeout=1.0, retries=retries, backoff=NO_WAIT)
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
    action = core.stream_ended(core.attempt, RpcError(grpc.StatusCode.UNAVAILABLE))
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
    assert core.stream_ended(old, RpcError(grpc.StatusCode.UNAVAILABLE)) == CONTINUE
    core.receive(answer("a"), now=0.0)
    core.end_input()
    assert core.stream_ended(core.attempt, None) == CONTINUE
    assert core.finished()


def test_a_clean_end_with_scans_unanswered_breaks_the_stream() -> None:
    core = core_with("a")
    drain(core)
    assert isinstance(core.stream_ended(core.attempt, None), Reconnect)


def test_retries_count_consecutive_failures_and_an_answer_resets_them() -> None:
    core = core_with("a", "b", retries=2)
    unavailable = RpcError(grpc.StatusCode.UNAVAILABLE)
    for _ in range(2):
        assert isinstance(core.stream_ended(core.attempt, unavailable), Reconnect)
        core.reopen()
    core.receive(answer("a"), now=0.0)
    assert isinstance(core.stream_ended(core.attempt, unavailable), Reconnect)
    core.reopen()
    assert isinstance(core.stream_ended(core.attempt, unavailable), Reconnect)
    core.reopen()
    failed = core.stream_ended(core.attempt, unavailable)
    assert isinstance(failed, Fail) and isinstance(failed.error, UnavailableError)


def test_errors_other_than_unavailable_end_the_stream_at_once() -> None:
    core = core_with("a")
    failed = core.stream_ended(core.attempt, RpcError(grpc.StatusCode.NOT_FOUND))
    assert isinstance(failed, Fail) and isinstance(failed.error, UnknownMapError)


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
    retry = UnaryRetry(opts, started=0.0)
    assert retry.after(grpc.StatusCode.NOT_FOUND, 0.0) is None
    assert retry.after(grpc.StatusCode.UNAVAILABLE, 0.0) == 0.0
    assert retry.after(grpc.StatusCode.UNAVAILABLE, 0.0) == 0.0
    assert retry.after(grpc.StatusCode.UNAVAILABLE, 0.0) is None
    budget = UnaryRetry(dataclasses.replace(opts, retries=None), started=0.0)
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
    assert ClientOptions(retries=None).stream_retries == 3 and ClientOptions(retries=0).stream_retries == 0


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
