"""gRPC front end against a real server on loopback: unary, stream, health, reflection,
map listing, admin auth and every bad input."""

from __future__ import annotations

import struct
from collections.abc import Iterator
from pathlib import Path

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from support import maps as testing
from support.service import corrupt_copy, running_service, synthetic_points

from soar_client.codec import encode
from soar_client.proto import admin_pb2, admin_pb2_grpc
from soar_client.proto import localization_pb2 as pb
from soar_client.proto import localization_pb2_grpc as pb_grpc

TOKEN = "s3cret"


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[object]:
    store = tmp_path_factory.mktemp("store")
    good = testing.make_tiny_map(store, "tiny")
    corrupt_copy(Path(good), store, "broken")
    with running_service(store, admin_token=TOKEN, max_points=20_000, preload=["tiny"]) as svc:
        assert svc.registry.wait_ready(60)
        yield svc


@pytest.fixture(scope="module")
def channel(service: object) -> Iterator[grpc.Channel]:
    with grpc.insecure_channel(service.grpc_target) as ch:
        yield ch


def _req(map_id: str = "tiny", payload: bytes | None = None, rid: str = "") -> pb.LocalizeRequest:
    payload = encode(synthetic_points()) if payload is None else payload
    return pb.LocalizeRequest(map_id=map_id, request_id=rid, scan=pb.Scan(payload=payload))


def _raw(points: np.ndarray, encoding_id: int = 0) -> bytes:
    # A raw-f32 payload written by hand, so it can carry what encode() refuses (NaN, bad ids).
    head = struct.pack("<4sBBHIdII", b"SOAR", 1, encoding_id, 0, len(points), 0.0, 0, 12 * len(points))
    return head + points.astype("<f4").tobytes()


def _code(fn, *args, **kwargs) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as info:
        fn(*args, timeout=30, **kwargs)
    return info.value


def test_unary_localize(channel: grpc.Channel) -> None:
    stub = pb_grpc.LocalizationServiceStub(channel)
    resp, call = stub.Localize.with_call(_req(rid="abc-1"), timeout=30)
    r = resp.result
    assert r.request_id == "abc-1" and r.map_id == "tiny" and r.map_version
    assert len(r.pose.matrix) == 16
    q = np.array([r.pose.qw, r.pose.qx, r.pose.qy, r.pose.qz])
    assert abs(np.linalg.norm(q) - 1.0) < 1e-6
    assert r.num_points == 3000 and 0.0 <= r.inlier_ratio <= 1.0 and 0.0 <= r.confidence <= 1.0
    assert r.timings.total_ms >= r.timings.inference_ms > 0.0
    assert ("x-request-id", "abc-1") in call.trailing_metadata()


def test_an_error_carries_its_request_id_and_the_served_result_parses_back(channel: grpc.Channel) -> None:
    # Errors become statuses in one interceptor; the request id the handler set travels with them.
    err = _code(pb_grpc.LocalizationServiceStub(channel).Localize, _req("nope", rid="abc-2"))
    assert err.code() == grpc.StatusCode.NOT_FOUND
    assert ("x-request-id", "abc-2") in err.trailing_metadata()
    # The client reads the served answer with the type the server wrote it with.
    from soar_client.results import result_from_proto

    resp = pb_grpc.LocalizationServiceStub(channel).Localize(_req(rid="abc-3"), timeout=30)
    back = result_from_proto(resp.result)
    assert back.to_proto() == resp.result and back.request_id == "abc-3"
    assert back.to_json()["pose"]["matrix"] == back.pose.tolist()


def test_stream_one_answer_per_request_with_inline_errors(channel: grpc.Channel) -> None:
    stub = pb_grpc.LocalizationServiceStub(channel)
    good = encode(synthetic_points())
    reqs = [
        pb.LocalizeStreamRequest(map_id="tiny", request_id="s0", scan=pb.Scan(payload=good)),
        pb.LocalizeStreamRequest(map_id="tiny", request_id="s1", scan=pb.Scan(payload=b"garbage")),
        pb.LocalizeStreamRequest(map_id="nope", request_id="s2", scan=pb.Scan(payload=good)),
        pb.LocalizeStreamRequest(map_id="tiny", request_id="s3", scan=pb.Scan(payload=good)),
        pb.LocalizeStreamRequest(map_id="Bad/Id", request_id="s4", scan=pb.Scan(payload=good)),
    ]
    answers = {r.request_id: r for r in stub.LocalizeStream(iter(reqs), timeout=60)}
    assert sorted(answers) == ["s0", "s1", "s2", "s3", "s4"]
    assert answers["s0"].WhichOneof("outcome") == "result" and answers["s0"].result.request_id == "s0"
    assert answers["s3"].WhichOneof("outcome") == "result"
    assert answers["s1"].error.code == grpc.StatusCode.INVALID_ARGUMENT.value[0]
    assert answers["s2"].error.code == grpc.StatusCode.NOT_FOUND.value[0]
    assert answers["s4"].error.code == grpc.StatusCode.INVALID_ARGUMENT.value[0]


def test_health_overall_and_per_map(channel: grpc.Channel) -> None:
    health = health_pb2_grpc.HealthStub(channel)
    serving = health_pb2.HealthCheckResponse.SERVING
    for name in ("", "soar.v1.LocalizationService", "soar.map.tiny"):
        assert health.Check(health_pb2.HealthCheckRequest(service=name), timeout=10).status == serving
    # A corrupt map reports NOT_SERVING once a load has failed; unknown names are NOT_FOUND.
    stub = pb_grpc.LocalizationServiceStub(channel)
    assert _code(stub.Localize, _req("broken")).code() == grpc.StatusCode.UNAVAILABLE
    broken = health.Check(health_pb2.HealthCheckRequest(service="soar.map.broken"), timeout=10)
    assert broken.status == health_pb2.HealthCheckResponse.NOT_SERVING
    err = _code(health.Check, health_pb2.HealthCheckRequest(service="soar.map.nope"))
    assert err.code() == grpc.StatusCode.NOT_FOUND


def test_reflection_lists_services(channel: grpc.Channel) -> None:
    stub = reflection_pb2_grpc.ServerReflectionStub(channel)
    req = reflection_pb2.ServerReflectionRequest(list_services="")
    (resp,) = list(stub.ServerReflectionInfo(iter([req]), timeout=10))
    names = {s.name for s in resp.list_services_response.service}
    assert {"soar.v1.LocalizationService", "soar.v1.AdminService", "grpc.health.v1.Health"} <= names


def test_list_and_get_map(channel: grpc.Channel) -> None:
    stub = pb_grpc.LocalizationServiceStub(channel)
    maps = {m.map_id: m for m in stub.ListMaps(pb.ListMapsRequest(), timeout=10).maps}
    assert {"tiny", "broken"} <= set(maps)
    info = stub.GetMap(pb.GetMapRequest(map_id="tiny"), timeout=10).map
    assert info.voxel_size_m > 0 and info.max_range_m > info.min_range_m and info.loaded and info.ready
    assert info.version in info.versions and info.model_bytes > 0
    assert _code(stub.GetMap, pb.GetMapRequest(map_id="nope")).code() == grpc.StatusCode.NOT_FOUND
    assert _code(stub.GetMap, pb.GetMapRequest(map_id="../etc")).code() == grpc.StatusCode.INVALID_ARGUMENT


@pytest.mark.parametrize(
    "payload",
    [
        pytest.param(b"", id="empty"),
        pytest.param(b"SOAR\x01garbage-bytes-that-are-not-a-header", id="corrupt"),
        pytest.param(_raw(np.array([[0.0, np.nan, 1.0]] * 500)), id="nan"),
        pytest.param(_raw(np.array([[0.0, np.inf, 1.0]] * 500)), id="inf"),
        pytest.param(_raw(synthetic_points(500), encoding_id=9), id="unknown-encoding"),
        pytest.param(encode(synthetic_points(5)), id="too-few"),
        pytest.param(encode(synthetic_points(20_001)), id="too-many"),
        pytest.param(_raw(np.zeros((0, 3))), id="no-points"),
    ],
)
def test_bad_scans_are_invalid_argument(channel: grpc.Channel, payload: bytes) -> None:
    stub = pb_grpc.LocalizationServiceStub(channel)
    err = _code(stub.Localize, _req(payload=payload))
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT, err.details()
    assert err.details()


def test_unknown_invalid_and_corrupt_maps(channel: grpc.Channel) -> None:
    stub = pb_grpc.LocalizationServiceStub(channel)
    assert _code(stub.Localize, _req("nope")).code() == grpc.StatusCode.NOT_FOUND
    for bad in ("../tiny", "Tiny", "", "a" * 65, "tiny/../x"):
        assert _code(stub.Localize, _req(bad)).code() == grpc.StatusCode.INVALID_ARGUMENT
    err = _code(stub.Localize, _req("broken"))
    assert err.code() == grpc.StatusCode.UNAVAILABLE and "checksum" in err.details()
    # The other map still serves.
    assert stub.Localize(_req("tiny"), timeout=30).result.map_id == "tiny"


def test_message_over_the_limit_is_refused(service: object, channel: grpc.Channel) -> None:
    stub = pb_grpc.LocalizationServiceStub(channel)
    big = b"\0" * (service.settings.max_message_bytes + 1024)
    assert _code(stub.Localize, _req(payload=big)).code() == grpc.StatusCode.RESOURCE_EXHAUSTED


def test_raw_os1_128_scan_fits_the_message_limit(service: object) -> None:
    # 128 x 1024 points of raw float32 with the protobuf framing must fit the default limit.
    payload = encode(np.ones((131_072, 3), np.float32), "raw-f32")
    assert len(_req(payload=payload).SerializeToString()) < service.settings.max_message_bytes


def test_admin_needs_the_bearer_token(channel: grpc.Channel) -> None:
    admin = admin_pb2_grpc.AdminServiceStub(channel)
    req = admin_pb2.UnloadMapRequest(map_id="tiny")
    assert _code(admin.UnloadMap, req).code() == grpc.StatusCode.UNAUTHENTICATED
    wrong = [("authorization", "Bearer nope")]
    assert _code(admin.UnloadMap, req, metadata=wrong).code() == grpc.StatusCode.UNAUTHENTICATED
    auth = [("authorization", f"Bearer {TOKEN}")]
    assert admin.UnloadMap(req, metadata=auth, timeout=10).was_loaded
    loaded = admin.LoadMap(admin_pb2.LoadMapRequest(map_id="tiny"), metadata=auth, timeout=60).map
    assert loaded.loaded and loaded.map_id == "tiny"
    reloaded = admin.ReloadMap(admin_pb2.ReloadMapRequest(map_id="tiny"), metadata=auth, timeout=60)
    assert not reloaded.swapped and reloaded.map.version == loaded.version
    err = _code(admin.LoadMap, admin_pb2.LoadMapRequest(map_id="nope"), metadata=auth)
    assert err.code() == grpc.StatusCode.NOT_FOUND
