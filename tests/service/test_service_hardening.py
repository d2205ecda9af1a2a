"""What hostile or careless clients found: per-request work bounded by scan size, calls
without a deadline, every REST error in one JSON body, keep-alive latency, slow sockets,
unparsable protobuf, reflection v1 and the readiness drain."""

from __future__ import annotations

import http.client as httplib
import json
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import grpc
import httpx
import numpy as np
import pytest
from support import maps as testing
from support.service import running_service, synthetic_points

from soar_client.codec import encode
from soar_client.proto import localization_pb2 as pb
from soar_client.proto import localization_pb2_grpc as pb_grpc

SCAN = encode(synthetic_points(2000))
BINARY = {"Content-Type": "application/x-soar-scan"}


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Any:
    store = tmp_path_factory.mktemp("store")
    testing.make_tiny_map(store, "tiny")
    return store


@pytest.fixture(scope="module")
def service(store: Any) -> Iterator[Any]:
    with running_service(store, preload=["tiny"], max_scan_voxels=5000) as svc:
        assert svc.registry.wait_ready(60)
        with svc.registry.lease("tiny") as model:
            inner = model.pipeline.localize  # what the map's steps get, after its Scan stage
            svc.seen = []

            def recording(points: Any, *args: Any, **kwargs: Any) -> Any:
                svc.seen.append(len(points))
                return inner(points, *args, **kwargs)

            model.pipeline.localize = recording
        yield svc


@pytest.fixture(scope="module")
def http(service: Any) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=service.http_url, timeout=30) as c:
        yield c


def _stub(service: Any) -> Any:
    return pb_grpc.LocalizationServiceStub(grpc.insecure_channel(service.grpc_target))


# ---- 1. work per request follows the voxels the map can use --------------------------------
def test_dense_scan_is_voxel_reduced_before_the_model(service: Any, http: httpx.Client) -> None:
    # 40,000 points in a 3 m cube: at the tiny map's voxel size a few thousand voxels at most.
    rng = np.random.default_rng(0)
    dense = rng.uniform(-1.5, 1.5, size=(40_000, 3)).astype(np.float32) + np.float32([0, 0, -40])
    voxel = service.registry.info("tiny")["voxel_size_m"]
    cells = len(np.unique(np.floor(dense / voxel).astype(np.int64), axis=0))
    r = http.post("/v1/maps/tiny/localize", content=encode(dense, "raw-f32"), headers=BINARY)
    assert r.status_code == 200, r.text
    assert r.json()["num_points"] == 40_000  # as sent
    assert service.seen[-1] == cells < 5000  # what the map worked on


def test_scan_over_the_voxel_limit_is_refused_naming_it(service: Any, http: httpx.Client) -> None:
    spread = synthetic_points(12_000, seed=3)  # 80 m x 80 m: nearly every point its own voxel
    r = http.post("/v1/maps/tiny/localize", content=encode(spread, "raw-f32"), headers=BINARY)
    assert r.status_code == 413, r.text
    err = r.json()["error"]
    assert err["code"] == "PAYLOAD_TOO_LARGE"
    assert "max_scan_voxels" in err["message"] and "5000" in err["message"]
    with pytest.raises(grpc.RpcError) as info:
        req = pb.LocalizeRequest(map_id="tiny", scan=pb.Scan(payload=encode(spread, "raw-f32")))
        _stub(service).Localize(req, timeout=30)
    assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert "max_scan_voxels" in info.value.details()


def test_malloc_is_tuned_to_give_memory_back() -> None:
    from soar_service import memory

    assert memory.tune_malloc()  # glibc: big arrays get their own mappings, freed on release


# ---- 2. a call without a deadline gets the server's default --------------------------------
def test_grpc_call_without_deadline(service: Any) -> None:
    req = pb.LocalizeRequest(map_id="tiny", scan=pb.Scan(payload=SCAN))
    assert _stub(service).Localize(req, timeout=None).result.map_id == "tiny"
    # A huge client deadline is capped, never overflowing a wait.
    assert _stub(service).Localize(req, timeout=1e9).result.map_id == "tiny"
    loc = service.app  # noqa: F841  (the REST app shares the same rule)
    r = httpx.post(
        f"{service.http_url}/v1/maps/tiny/localize",
        content=SCAN,
        headers={**BINARY, "X-Request-Timeout-Ms": str(10**30)},
        timeout=30,
    )
    assert r.status_code == 200, r.text


def test_deadline_rule(service: Any) -> None:
    from soar_service.localizer import Localizer

    loc = Localizer(service.settings, service.registry, service.executor, service.metrics)
    now = time.monotonic()
    s = service.settings
    for remaining in (None, 1e9, float("inf")):
        assert loc.deadline_at(remaining) - now == pytest.approx(s.default_deadline_s, abs=0.5)
    assert loc.deadline_at(3600.0) - now == pytest.approx(s.max_deadline_s, abs=0.5)


# ---- 3. every error is the one JSON body ----------------------------------------------------
BOOLEANS = '{"points": [' + ", ".join(["[true, false, true]"] * 300) + "]}"


@pytest.mark.parametrize(
    "body, needle",
    [
        pytest.param('{"points": [["a", "b", "c"]]}', "three numbers", id="strings"),
        pytest.param('{"points": [[[1, 2, 3], 2, 3]]}', "three numbers", id="nested"),
        pytest.param('{"points": [[1, 2, ' + "7" * 4000 + "]]}", "out of range", id="4000-digits"),
        pytest.param(
            '{"points": ' + "[" * 10_000 + "]" * 10_000 + "}", "nested too deeply", id="deep-arrays"
        ),
        pytest.param('{"a": ' * 50_000 + "1" + "}" * 50_000, "nested too deeply", id="deep-objects"),
        pytest.param(BOOLEANS, "[true, false, true]", id="booleans"),
        pytest.param('{"points": [[1, 2, NaN]]}', "NaN", id="nan"),
        pytest.param('{"points": [[1, 2, 3]', "bad JSON", id="truncated"),
        pytest.param('{"points": {"x": 1}}', "list", id="object"),
    ],
)
def test_malformed_json_is_a_json_400(http: httpx.Client, body: str, needle: str) -> None:
    r = http.post("/v1/maps/tiny/localize", content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 400, r.text
    assert r.headers["content-type"].startswith("application/json")
    err = r.json()["error"]
    assert err["code"] == "INVALID_ARGUMENT" and err["http_status"] == 400 and needle in err["message"], err


def test_405_says_405(http: httpx.Client) -> None:
    r = http.get("/v1/maps/tiny/localize")
    assert r.status_code == 405 and r.json()["error"]["http_status"] == 405
    assert r.json()["error"]["code"] != "INVALID_ARGUMENT" and "POST" in r.headers["allow"]


def test_unhandled_error_is_a_json_500(service: Any, http: httpx.Client, monkeypatch: Any) -> None:
    def broken(map_id: str) -> dict:
        raise RuntimeError("boom")

    monkeypatch.setattr(service.registry, "info", broken)
    r = http.get("/v1/maps/tiny")
    assert r.status_code == 500 and r.headers["content-type"].startswith("application/json")
    assert r.json()["error"] == {
        "code": "INTERNAL",
        "http_status": 500,
        "message": "internal error: RuntimeError",
        "request_id": r.headers["x-request-id"],
    }


def _raw_http(service: Any, data: bytes, timeout: float = 10.0) -> bytes:
    with socket.create_connection(("127.0.0.1", service.http_port), timeout=timeout) as s:
        s.sendall(data)
        out = b""
        while chunk := s.recv(65536):
            out += chunk
        return out


def _split(raw: bytes) -> tuple[int, dict, dict]:
    head, _, body = raw.partition(b"\r\n\r\n")
    lines = head.decode().split("\r\n")
    headers = dict(line.lower().split(": ", 1) for line in lines[1:])
    return int(lines[0].split()[1]), headers, json.loads(body)


def test_errors_before_the_route_are_json(service: Any) -> None:
    status, headers, body = _split(
        _raw_http(service, b"POST /v1/maps/tiny/localize HTTP/1.1\r\nHost: x\r\nContent-Length: abc\r\n\r\n")
    )
    assert status == 400 and headers["content-type"] == "application/json"
    assert body["error"]["code"] == "INVALID_ARGUMENT" and body["error"]["http_status"] == 400
    huge = b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Pad: " + b"a" * 70_000 + b"\r\n\r\n"
    status, headers, body = _split(_raw_http(service, huge))
    assert status == 431 and body["error"]["http_status"] == 431
    assert headers["content-type"] == "application/json"


# ---- 4. keep-alive responses are not held back by Nagle --------------------------------------
def test_rest_listener_sets_tcp_nodelay(service: Any) -> None:
    sock = service.http_socket
    assert sock.proto == socket.IPPROTO_TCP
    assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)
    conn = httplib.HTTPConnection("127.0.0.1", service.http_port, timeout=10)
    times = []
    for _ in range(15):
        t0 = time.perf_counter()
        conn.request("GET", "/healthz")
        assert conn.getresponse().read() == b'{"status":"ok"}'
        times.append(time.perf_counter() - t0)
    conn.close()
    # Without TCP_NODELAY each keep-alive response waited ~40 ms for a delayed ACK.
    assert float(np.median(times[1:])) < 0.02, times


# ---- 5. slow clients are cut off ----------------------------------------------------------------
def test_slow_and_idle_connections_are_closed(store: Any) -> None:
    limits = {"header_timeout_s": 0.4, "body_timeout_s": 0.4, "keepalive_timeout_s": 0.4}
    limits["max_connections"] = 3
    with running_service(store, **limits) as svc:
        addr = ("127.0.0.1", svc.http_port)

        def closed_within(sock: socket.socket, seconds: float, trickle: bytes = b"") -> tuple[float, bytes]:
            t0, got = time.monotonic(), b""
            sock.settimeout(0.05)
            while time.monotonic() - t0 < seconds:
                if trickle:
                    try:
                        sock.send(trickle)
                    except OSError:  # the server closed: read what it said
                        trickle = b""
                try:
                    chunk = sock.recv(65536)
                except TimeoutError:
                    continue
                except ConnectionResetError:  # closed with our unread bytes: an RST
                    return time.monotonic() - t0, got
                if not chunk:
                    return time.monotonic() - t0, got
                got += chunk
            return float("inf"), got

        # Idle from the start: closed without an answer.
        with socket.create_connection(addr) as s:
            took, got = closed_within(s, 3.0)
            assert took < 2.0 and got == b""
        # Slow headers: a byte at a time, never finishing.
        with socket.create_connection(addr) as s:
            s.send(b"GET /healthz HTTP/1.1\r\n")
            took, got = closed_within(s, 3.0, trickle=b"X")
            assert took < 2.0 and b" 408 " in got.split(b"\r\n")[0] and b'"http_status": 408' in got
        # A slow body: headers done, the body trickles.
        with socket.create_connection(addr) as s:
            s.send(b"POST /v1/maps/tiny/localize HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n")
            s.send(b"Content-Length: 100000\r\n\r\n")
            took, got = closed_within(s, 3.0, trickle=b" ")
            assert took < 2.0 and b" 408 " in got.split(b"\r\n")[0]
        # Idle after a keep-alive response.
        with socket.create_connection(addr) as s:
            s.send(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
            took, got = closed_within(s, 3.0)
            assert took < 2.0 and got.startswith(b"HTTP/1.1 200")
        # Past max_connections a new connection gets a 503 at once.
        held = [socket.create_connection(addr) for _ in range(3)]
        try:
            time.sleep(0.05)
            with socket.create_connection(addr) as s:
                took, got = closed_within(s, 1.0)
                assert b" 503 " in got.split(b"\r\n")[0] and b"max_connections" in got
        finally:
            for h in held:
                h.close()


# ---- 8. unparsable protobuf, reflection v1, the readiness drain ------------------------------
def test_unparsable_protobuf_is_invalid_argument(service: Any) -> None:
    with grpc.insecure_channel(service.grpc_target) as ch:
        raw = ch.unary_unary(
            "/soar.v1.LocalizationService/Localize",
            request_serializer=lambda b: b,
            response_deserializer=lambda b: b,
        )
        with pytest.raises(grpc.RpcError) as info:
            raw(b"\xff\xff\xff\xff", timeout=10)
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "LocalizeRequest" in info.value.details()
        stream = ch.stream_stream(
            "/soar.v1.LocalizationService/LocalizeStream",
            request_serializer=lambda b: b,
            response_deserializer=lambda b: b,
        )
        with pytest.raises(grpc.RpcError) as info:
            list(stream(iter([b"\xff\xff\xff\xff"]), timeout=10))
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT


def test_reflection_v1_and_v1alpha(service: Any) -> None:
    from google.protobuf import descriptor_pb2
    from grpc_reflection.v1alpha import reflection_pb2

    with grpc.insecure_channel(service.grpc_target) as ch:
        for path in (
            "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
            "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
        ):
            call = ch.stream_stream(
                path,
                request_serializer=reflection_pb2.ServerReflectionRequest.SerializeToString,
                response_deserializer=reflection_pb2.ServerReflectionResponse.FromString,
            )
            reqs = [
                reflection_pb2.ServerReflectionRequest(list_services=""),
                reflection_pb2.ServerReflectionRequest(
                    file_containing_symbol="grpc.reflection.v1.ServerReflection"
                ),
            ]
            listing, described = list(call(iter(reqs), timeout=10))
            names = {s.name for s in listing.list_services_response.service}
            assert {"soar.v1.LocalizationService", "grpc.reflection.v1.ServerReflection"} <= names, path
            fd = descriptor_pb2.FileDescriptorProto.FromString(
                described.file_descriptor_response.file_descriptor_proto[0]
            )
            assert fd.package == "grpc.reflection.v1"


def test_readyz_says_draining_while_the_listener_still_accepts(store: Any) -> None:
    with running_service(store, preload=["tiny"], drain_delay_s=1.5) as svc:
        assert svc.registry.wait_ready(60)
        url = f"{svc.http_url}/readyz"
        assert httpx.get(url, timeout=5).status_code == 200
        stopper = threading.Thread(target=svc.stop)
        stopper.start()
        time.sleep(0.4)
        r = httpx.get(url, timeout=5)  # a new connection: the listener is still open
        assert r.status_code == 503 and r.json()["status"] == "draining"
        from grpc_health.v1 import health_pb2, health_pb2_grpc

        with grpc.insecure_channel(svc.grpc_target) as ch:
            status = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(), timeout=5).status
            assert status == health_pb2.HealthCheckResponse.NOT_SERVING
        stopper.join(15)
        with pytest.raises(httpx.HTTPError):
            httpx.get(url, timeout=2)
