"""Execution limits on real servers: a full queue answers at once with a retry hint,
deadlines give DEADLINE_EXCEEDED / 504 and drop queued work, shutdown drains requests."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import grpc
import httpx
import pytest
from support import maps as testing
from support.service import running_service, synthetic_points

from soar_client.codec import encode
from soar_client.proto import localization_pb2 as pb
from soar_client.proto import localization_pb2_grpc as pb_grpc

SCAN = encode(synthetic_points())
REST_SCAN = {"content": SCAN, "headers": {"Content-Type": "application/x-soar-scan"}}


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    store = tmp_path_factory.mktemp("store")
    testing.make_tiny_map(store, "tiny")
    return store


class Blocker:
    """Occupies one worker of the service's pool until released."""

    def __init__(self, service: object) -> None:
        self.release = threading.Event()
        self.started = threading.Event()

        def job() -> None:
            self.started.set()
            self.release.wait(30)

        self.future = service.executor.submit(job)
        assert self.started.wait(10)

    def done(self) -> None:
        self.release.set()
        self.future.result(10)


def _localize(target: str, timeout: float = 30) -> tuple[object, object]:
    with grpc.insecure_channel(target) as ch:
        stub = pb_grpc.LocalizationServiceStub(ch)
        req = pb.LocalizeRequest(map_id="tiny", scan=pb.Scan(payload=SCAN))
        return stub.Localize.with_call(req, timeout=timeout)


def test_full_queue_is_refused_at_once_with_retry_hint(store: Path) -> None:
    with running_service(store, pool_size=1, queue_size=0, preload=["tiny"]) as svc:
        assert svc.registry.wait_ready(60)
        blocker = Blocker(svc)
        try:
            t0 = time.monotonic()
            with pytest.raises(grpc.RpcError) as info:
                _localize(svc.grpc_target)
            err = info.value
            assert err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert int(dict(err.trailing_metadata())["retry-after-ms"]) > 0
            resp = httpx.post(f"{svc.http_url}/v1/maps/tiny/localize", timeout=30, **REST_SCAN)
            assert resp.status_code == 429 and resp.json()["error"]["code"] == "RESOURCE_EXHAUSTED"
            assert int(resp.headers["retry-after"]) >= 1 and int(resp.headers["retry-after-ms"]) > 0
            assert time.monotonic() - t0 < 2.0  # refused, not left to time out
        finally:
            blocker.done()
        resp, _ = _localize(svc.grpc_target)  # a free worker serves again
        assert resp.result.map_id == "tiny"


def test_deadlines_are_honoured_and_queued_work_dropped(store: Path) -> None:
    with running_service(store, pool_size=1, queue_size=4, preload=["tiny"]) as svc:
        assert svc.registry.wait_ready(60)
        blocker = Blocker(svc)
        try:
            t0 = time.monotonic()
            resp = httpx.post(
                f"{svc.http_url}/v1/maps/tiny/localize",
                timeout=30,
                content=SCAN,
                headers={"Content-Type": "application/x-soar-scan", "X-Request-Timeout-Ms": "200"},
            )
            assert resp.status_code == 504 and resp.json()["error"]["code"] == "DEADLINE_EXCEEDED"
            assert time.monotonic() - t0 < 2.0
            with pytest.raises(grpc.RpcError) as info:
                _localize(svc.grpc_target, timeout=0.3)
            assert info.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        finally:
            blocker.done()
        # Both queued jobs were dropped unstarted (the gRPC one may be cancelled first).
        deadline = time.monotonic() + 5
        while svc.executor.in_flight and time.monotonic() < deadline:
            time.sleep(0.02)
        assert svc.executor.dropped_unstarted >= 1 and svc.executor.in_flight == 0
        bad = httpx.post(
            f"{svc.http_url}/v1/maps/tiny/localize",
            timeout=30,
            content=SCAN,
            headers={"Content-Type": "application/x-soar-scan", "X-Request-Timeout-Ms": "-5"},
        )
        assert bad.status_code == 400


def test_graceful_shutdown_drains_in_flight(store: Path) -> None:
    with running_service(store, preload=["tiny"]) as svc:
        assert svc.registry.wait_ready(60)
        with svc.registry.lease("tiny") as model:
            slow = model.localize

            def slow_localize(points, **kwargs):
                time.sleep(0.8)
                return slow(points, **kwargs)

            model.localize = slow_localize  # this instance only: the next load is unaffected
        results: dict[str, object] = {}

        def call_grpc() -> None:
            results["grpc"] = _localize(svc.grpc_target)[0].result.map_id

        def call_rest() -> None:
            r = httpx.post(f"{svc.http_url}/v1/maps/tiny/localize", timeout=30, **REST_SCAN)
            results["rest"] = r.status_code

        threads = [threading.Thread(target=call_grpc), threading.Thread(target=call_rest)]
        for t in threads:
            t.start()
        time.sleep(0.3)  # both in flight
        svc.stop()
        for t in threads:
            t.join(10)
        assert results == {"grpc": "tiny", "rest": 200}
        with pytest.raises(grpc.RpcError):
            _localize(svc.grpc_target, timeout=2)
        with pytest.raises(httpx.HTTPError):
            httpx.get(f"{svc.http_url}/healthz", timeout=2)


def test_service_health_is_draining_on_stop(store: Path) -> None:
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    with running_service(store, preload=["tiny"]) as svc:
        assert svc.registry.wait_ready(60)
        with grpc.insecure_channel(svc.grpc_target) as ch:
            h = health_pb2_grpc.HealthStub(ch)
            # Health follows readiness from its own thread through the server's loop: moments
            # after wait_ready returns (on a busy machine the first Check could come first).
            deadline = time.monotonic() + 5
            status = h.Check(health_pb2.HealthCheckRequest(), timeout=5).status
            while status != health_pb2.HealthCheckResponse.SERVING and time.monotonic() < deadline:
                time.sleep(0.05)
                status = h.Check(health_pb2.HealthCheckRequest(), timeout=5).status
            assert status == health_pb2.HealthCheckResponse.SERVING
        assert httpx.get(f"{svc.http_url}/readyz", timeout=5).status_code == 200
        svc.app.state.draining = True
        assert httpx.get(f"{svc.http_url}/readyz", timeout=5).status_code == 503
