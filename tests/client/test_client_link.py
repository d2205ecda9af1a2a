"""The client against a gRPC server on loopback, through a TCP proxy that delays, cuts and
restores the link: typed results, errors by meaning, retries, and streams that resume with
exactly one answer per scan.

The server here is a small LocalizationService that decodes each scan with the real codec
and answers with the scan's centroid as the pose, so every answer can be checked against
its request.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections import Counter
from collections.abc import Callable
from concurrent import futures

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from soar_client import (
    AsyncClient,
    AuthError,
    BadScanError,
    Client,
    DeadlineError,
    OverloadedError,
    UnavailableError,
    UnknownMapError,
    codec,
)
from soar_client.link import Backoff
from soar_client.proto import localization_pb2 as pb
from soar_client.proto import localization_pb2_grpc as pb_grpc
from soar_client.testing import LinkProxy

FAST = Backoff(base_s=0.05, cap_s=0.3)
MAPS = {"tiny": 0.3, "slow": 0.3, "busy": 0.3, "secret": 0.3}


class Servicer(pb_grpc.LocalizationServiceServicer):
    def __init__(self) -> None:
        self.calls: Counter[str] = Counter()  # request_id -> times received
        self.points_seen: list[int] = []
        self.answer_delay_s = 0.0
        self.hold_once: dict[str, float] = {}  # request_id -> seconds to sit on its first receipt
        self.on_hold: Callable[[], None] = lambda: None  # called as a held request arrives
        self.lock = threading.Lock()

    def _info(self, map_id: str) -> pb.MapInfo:
        return pb.MapInfo(
            map_id=map_id, version="v1", versions=["v1"], loaded=True, ready=True,
            voxel_size_m=MAPS[map_id], min_range_m=1.0, max_range_m=100.0, min_points=10, max_points=400_000,
        )  # fmt: skip

    def _solve(self, req: pb.LocalizeRequest, context: grpc.ServicerContext | None) -> pb.LocalizeResult:
        with self.lock:
            self.calls[req.request_id] += 1
            hold = self.hold_once.pop(req.request_id, 0.0)
        if hold:
            self.on_hold()
            time.sleep(hold)
        if req.map_id not in MAPS:
            raise _Fail(grpc.StatusCode.NOT_FOUND, f"unknown map {req.map_id!r}")
        if req.map_id == "secret" and context is not None:
            md = dict(context.invocation_metadata())
            if md.get("authorization") != "Bearer s3cret":
                raise _Fail(grpc.StatusCode.UNAUTHENTICATED, "bad token")
        if req.map_id == "busy":
            raise _Fail(grpc.StatusCode.RESOURCE_EXHAUSTED, "queue full", retry_after_ms=250)
        if req.map_id == "slow":
            time.sleep(0.5)
        try:
            pts = codec.decode(req.scan.payload)
        except codec.CodecError as exc:
            raise _Fail(grpc.StatusCode.INVALID_ARGUMENT, str(exc)) from None
        if len(pts) < 10:
            raise _Fail(grpc.StatusCode.INVALID_ARGUMENT, f"{len(pts)} points, the map needs 10")
        with self.lock:
            self.points_seen.append(len(pts))
        if self.answer_delay_s:
            time.sleep(self.answer_delay_s)
        c = pts.astype(np.float64).mean(axis=0)
        m = np.eye(4)
        m[:3, 3] = c
        return pb.LocalizeResult(
            request_id=req.request_id, map_id=req.map_id, map_version="v1", success=True,
            pose=pb.Pose(tx=c[0], ty=c[1], tz=c[2], qw=1.0, matrix=m.reshape(-1).tolist()),
            num_points=len(pts), num_correspondences=len(pts), num_inliers=len(pts) // 2,
            inlier_ratio=0.5, confidence=0.9, timings=pb.Timings(total_ms=1.0),
        )  # fmt: skip

    def Localize(self, request, context):
        try:
            return pb.LocalizeResponse(result=self._solve(request, context))
        except _Fail as f:
            f.abort(context)

    def LocalizeStream(self, request_iterator, context):
        for req in request_iterator:
            try:
                yield pb.LocalizeStreamResponse(request_id=req.request_id, result=self._solve(req, context))
            except _Fail as f:
                yield pb.LocalizeStreamResponse(
                    request_id=req.request_id, error=pb.Error(code=f.code.value[0], message=f.message)
                )

    def ListMaps(self, request, context):
        return pb.ListMapsResponse(maps=[self._info(m) for m in MAPS])

    def GetMap(self, request, context):
        if request.map_id not in MAPS:
            context.abort(grpc.StatusCode.NOT_FOUND, f"unknown map {request.map_id!r}")
        return pb.GetMapResponse(map=self._info(request.map_id))


class _Fail(Exception):
    def __init__(self, code: grpc.StatusCode, message: str, retry_after_ms: int | None = None) -> None:
        self.code, self.message, self.retry_after_ms = code, message, retry_after_ms

    def abort(self, context: grpc.ServicerContext) -> None:
        if self.retry_after_ms is not None:
            context.set_trailing_metadata((("retry-after-ms", str(self.retry_after_ms)),))
        context.abort(self.code, self.message)


@pytest.fixture(scope="module")
def server():
    servicer = Servicer()
    srv = grpc.server(
        futures.ThreadPoolExecutor(max_workers=8),
        options=[
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.http2.min_ping_interval_without_data_ms", 10_000),
        ],
    )
    pb_grpc.add_LocalizationServiceServicer_to_server(servicer, srv)
    hs = health.HealthServicer()
    hs.set("", health_pb2.HealthCheckResponse.SERVING)
    hs.set("soar.map.tiny", health_pb2.HealthCheckResponse.SERVING)
    health_pb2_grpc.add_HealthServicer_to_server(hs, srv)
    port = srv.add_insecure_port("127.0.0.1:0")
    srv.start()
    yield servicer, port
    srv.stop(0)


@pytest.fixture
def proxy(server):
    servicer, port = server
    servicer.answer_delay_s = 0.0
    with LinkProxy(port) as p:
        yield p


@pytest.fixture
def client(proxy):
    with Client(proxy.target, timeout=3.0, retries=4, backoff=FAST) as c:
        yield c


def scan(n: int = 5000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-50, 50, (n, 3))
    pts[:, 2] = rng.normal(-20, 1, n)
    return pts.astype(np.float32)


# ---------------------------------------------------------------- unary calls


def test_localize_typed_result_and_bytes(client, proxy) -> None:
    pts = scan()
    res = client.localize("tiny", pts, request_id="r-typed")
    assert res.request_id == "r-typed" and res.success and res.map_version == "v1"
    assert res.pose.shape == (4, 4) and res.pose.dtype == np.float64
    assert res.quaternion.tolist() == [1.0, 0.0, 0.0, 0.0]
    assert res.encoding == "zstd-q" and 0 < res.bytes_sent < len(pts) * 12 / 3
    assert proxy.bytes_up >= res.bytes_sent  # the bytes reported are the bytes that went out
    # Prepared: cropped to 1..100 m and voxel-averaged at 0.3 m before sending.
    kept = pts[(np.linalg.norm(pts, axis=1) >= 1.0) & (np.linalg.norm(pts, axis=1) <= 100.0)]
    assert res.num_points <= len(kept)
    np.testing.assert_allclose(res.translation, kept.mean(axis=0), atol=0.5)
    raw = client.localize("tiny", pts, encoding="raw-f32", prepare=False)
    # The request message: the payload plus a few bytes of map id, request id and framing.
    assert raw.num_points == len(pts) and 0 < raw.bytes_sent - (28 + 12 * len(pts)) < 100


def test_list_get_and_health(client) -> None:
    maps = {m.map_id: m for m in client.list_maps()}
    assert set(maps) == set(MAPS)
    info = client.get_map("tiny")
    assert (info.voxel_size_m, info.min_range_m, info.max_range_m) == (0.3, 1.0, 100.0)
    assert client.get_map("tiny") is info  # cached: GetMap is read once per map
    assert client.health() == "SERVING" and client.health("soar.map.tiny") == "SERVING"


def test_errors_by_meaning(client, proxy) -> None:
    with pytest.raises(UnknownMapError):
        client.localize("nope", scan())
    with pytest.raises(BadScanError, match="needs 10"):
        client.localize("tiny", scan(3), prepare=False)
    with pytest.raises(OverloadedError) as over:
        client.localize("busy", scan())
    assert over.value.retry_after == pytest.approx(0.25)
    with pytest.raises(DeadlineError):
        client.localize("slow", scan(), timeout=0.2)
    with pytest.raises(AuthError):
        client.localize("secret", scan())
    with Client(proxy.target, token="s3cret") as authed:
        assert authed.localize("secret", scan()).success
    with pytest.raises(codec.CodecError):  # unprepared, a NaN is refused before sending
        client.localize("tiny", np.full((20, 3), np.nan, np.float32), prepare=False)
    with pytest.raises(BadScanError):  # prepared, no-return NaNs are dropped: nothing is left
        client.localize("tiny", np.full((20, 3), np.nan, np.float32))


def test_only_unavailable_is_retried(client, server) -> None:
    servicer, _ = server
    with pytest.raises(OverloadedError):
        client.localize("busy", scan(), request_id="r-busy-once")
    assert servicer.calls["r-busy-once"] == 1


def test_retries_ride_out_a_drop(proxy, server) -> None:
    servicer, _ = server
    client = Client(proxy.target, timeout=3.0, retries=30, backoff=FAST)
    client.localize("tiny", scan())  # warm: map info cached, channel connected
    proxy.down()
    threading.Timer(0.4, proxy.restore).start()
    t0 = time.monotonic()
    res = client.localize("tiny", scan(), request_id="r-drop")
    client.close()
    assert res.success and time.monotonic() - t0 >= 0.3
    assert servicer.calls["r-drop"] == 1  # attempts during the drop never reached the server


def test_gives_up_after_the_retries(proxy) -> None:
    with Client(proxy.target, timeout=1.0, retries=1, backoff=FAST) as c:
        c.get_map("tiny")
        proxy.down()
        with pytest.raises(UnavailableError):
            c.localize("tiny", scan())


def test_delay_is_not_a_failure(client, proxy) -> None:
    proxy.set_delay(0.05)
    res = client.localize("tiny", scan())
    assert res.success and res.latency_ms >= 50


# ---------------------------------------------------------------- streams


def _check_exactly_once(items, ids) -> None:
    got = Counter(it.request_id for it in items)
    assert set(got) == set(ids), f"missing {set(ids) - set(got)}"
    assert max(got.values()) == 1, "duplicate answers"


def test_stream_resumes_after_cuts_exactly_once(client, proxy, server) -> None:
    servicer, _ = server
    servicer.answer_delay_s = 0.01
    ids = [f"s{i}" for i in range(40)]
    scans = [(rid, scan(800, i)) for i, rid in enumerate(ids)]
    items = []
    for item in client.localize_stream("tiny", scans, window=6):
        items.append(item)
        if len(items) in (8, 20, 30):
            proxy.cut()  # mid-stream: requests in flight lose their answers
    _check_exactly_once(items, ids)
    assert all(it.ok and it.result.success for it in items)
    assert proxy.connections_total >= 4  # three cuts: three reconnections
    assert all(servicer.calls[r] >= 1 for r in ids)
    for it in items:  # each answer belongs to its own scan
        pts = dict(scans)[it.request_id]
        assert it.bytes_sent > 0 and np.isfinite(it.latency_ms)
        assert np.abs(it.result.translation - pts.mean(axis=0)).max() < 3.0


def test_stream_resends_the_scan_in_flight_at_a_cut(client, proxy, server) -> None:
    servicer, _ = server
    ids = [f"h{i}" for i in range(10)]
    servicer.hold_once["h3"] = 0.4  # the server sits on h3 when the link is cut
    servicer.on_hold = lambda: threading.Timer(0.1, proxy.cut).start()
    items = list(client.localize_stream("tiny", [(r, scan(500, i)) for i, r in enumerate(ids)], window=4))
    _check_exactly_once(items, ids)
    assert servicer.calls["h3"] == 2  # received, answer lost with the link, sent again, answered once
    assert all(servicer.calls[r] == 1 for r in ids[:3])  # answered before the cut: never resent
    servicer.on_hold = lambda: None


def test_stream_reconnects_when_an_answer_stalls(proxy, server) -> None:
    """A link that stays up but stops delivering (a half-dead radio): past the answer timeout
    the stream counts as stalled, reconnects and resends; still one answer per scan."""
    servicer, _ = server
    ids = [f"st{i}" for i in range(6)]
    servicer.hold_once["st2"] = 1.5
    with Client(proxy.target, timeout=0.4, retries=5, backoff=FAST) as c:
        items = list(c.localize_stream("tiny", [(r, scan(500, i)) for i, r in enumerate(ids)], window=3))
    _check_exactly_once(items, ids)
    assert servicer.calls["st2"] == 2  # resent on a new stream (the TCP connection was fine)


def test_stream_survives_a_link_down_period(proxy, server) -> None:
    servicer, _ = server
    servicer.answer_delay_s = 0.01
    ids = [f"d{i}" for i in range(20)]
    items = []
    client = Client(proxy.target, timeout=3.0, retries=30, backoff=FAST)
    for item in client.localize_stream("tiny", ((r, scan(500, i)) for i, r in enumerate(ids)), window=4):
        items.append(item)
        if len(items) == 5:
            proxy.down()
            threading.Timer(0.5, proxy.restore).start()
    client.close()
    _check_exactly_once(items, ids)


def test_stream_per_scan_errors_do_not_end_it(client) -> None:
    scans = [("ok-1", scan(500)), ("nan", np.full((50, 3), np.nan)), ("few", scan(3)), ("ok-2", scan(500, 1))]
    items = {it.request_id: it for it in client.localize_stream("tiny", scans, prepare=False)}
    assert items["ok-1"].ok and items["ok-2"].ok
    assert isinstance(items["nan"].error, BadScanError)  # refused by the codec, never sent
    assert isinstance(items["few"].error, BadScanError)  # refused by the server in its own answer
    dup = list(client.localize_stream("tiny", [("x", scan(500)), ("x", scan(500))]))
    assert sorted(it.ok for it in dup) == [False, True]  # the second "x" is refused, not sent


def test_stream_bare_arrays_get_ids(client) -> None:
    items = list(client.localize_stream("tiny", [scan(500, i) for i in range(5)]))
    assert len({it.request_id for it in items}) == 5 and all(it.ok for it in items)


def test_stream_gives_up_when_the_link_stays_down(proxy) -> None:
    with Client(proxy.target, timeout=0.5, retries=2, backoff=FAST) as c:
        c.get_map("tiny")
        proxy.down()
        with pytest.raises(UnavailableError):
            list(c.localize_stream("tiny", [scan(500, i) for i in range(3)]))


# ---------------------------------------------------------------- asyncio


def test_async_client_localize_errors_and_stream(proxy, server) -> None:
    servicer, _ = server
    servicer.answer_delay_s = 0.01

    async def main() -> None:
        async with AsyncClient(proxy.target, timeout=3.0, retries=30, backoff=FAST) as c:
            res = await c.localize("tiny", scan(), request_id="a1")
            assert res.success and res.request_id == "a1" and res.bytes_sent > 0
            assert (await c.get_map("tiny")).voxel_size_m == 0.3
            assert len(await c.list_maps()) == len(MAPS)
            assert await c.health() == "SERVING"
            with pytest.raises(UnknownMapError):
                await c.localize("nope", scan())
            with pytest.raises(OverloadedError):
                await c.localize("busy", scan())
            ids = [f"a{i}" for i in range(30)]
            items = []
            async for item in c.localize_stream(
                "tiny", [(r, scan(500, i)) for i, r in enumerate(ids)], window=5
            ):
                items.append(item)
                if len(items) in (6, 18):
                    proxy.cut()
            _check_exactly_once(items, ids)
            assert all(it.ok for it in items)
            proxy.down()
            threading.Timer(0.4, proxy.restore).start()
            assert (await c.localize("tiny", scan())).success

    asyncio.run(main())
