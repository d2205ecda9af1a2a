"""A ``sensor-range`` scan naming a sensor id the server holds no intrinsics for is a
precondition the client can fix (resend the intrinsics), not a bad scan: FAILED_PRECONDITION
on gRPC (unary and as a stream's inline error), 409 on REST, with the id in the message."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import grpc
import httpx
import numpy as np
import pytest
from support.sensors import spinner

from soar_client import codec
from soar_client.proto import localization_pb2 as pb
from soar_client.proto import localization_pb2_grpc as pb_grpc
from soar_client.sensor_image import SensorIntrinsics, sensor_id_hex

URL = "/v1/maps/tiny/localize"


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    from support.maps import make_tiny_map
    from support.service import running_service

    store = tmp_path_factory.mktemp("store")
    make_tiny_map(store, "tiny")
    with running_service(store) as svc:
        yield svc


def _stranger(seed: float) -> tuple[SensorIntrinsics, np.ndarray]:
    """A 16-beam spinner no other test sends (``seed`` shifts its encoder, so its id)."""
    intr, ranges = spinner(seed)
    assert intr.sensor_id not in codec.SENSORS
    return intr, ranges


def _id_only(intr: SensorIntrinsics, ranges: np.ndarray) -> bytes:
    enc = codec.SensorEncoder(intr)
    enc.encode(ranges)  # the payload with the intrinsics, never sent
    return enc.encode(ranges)


def _says_resend(message: str, intr: SensorIntrinsics) -> None:
    assert sensor_id_hex(intr.sensor_id) in message
    assert "resend" in message and "intrinsics" in message
    assert codec.is_unknown_sensor(message)


def test_unknown_sensor_over_grpc_is_failed_precondition(service: Any) -> None:
    intr, ranges = _stranger(1.0)
    payload = _id_only(intr, ranges)
    with grpc.insecure_channel(service.grpc_target) as channel:
        stub = pb_grpc.LocalizationServiceStub(channel)
        req = pb.LocalizeRequest(map_id="tiny", scan=pb.Scan(payload=payload))
        with pytest.raises(grpc.RpcError) as err:
            stub.Localize(req, timeout=30)
        assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        _says_resend(err.value.details(), intr)

        # On a stream the same answer is that scan's inline error; the stream goes on.
        answers = list(
            stub.LocalizeStream(
                iter([pb.LocalizeStreamRequest(map_id="tiny", request_id="s-1", scan=req.scan)]),
                timeout=30,
            )
        )
        assert [a.request_id for a in answers] == ["s-1"]
        assert answers[0].error.code == grpc.StatusCode.FAILED_PRECONDITION.value[0]
        _says_resend(answers[0].error.message, intr)


def test_unknown_sensor_over_rest_is_409(service: Any) -> None:
    intr, ranges = _stranger(2.0)
    head = {"Content-Type": codec.SCAN_CONTENT_TYPE, "X-Request-Id": "rest-sensor-1"}
    with httpx.Client(base_url=service.http_url, timeout=30) as http:
        resp = http.post(URL, content=_id_only(intr, ranges), headers=head)
    assert resp.status_code == 409, resp.text
    err = resp.json()["error"]
    assert err["code"] == "FAILED_PRECONDITION" and err["http_status"] == 409
    assert err["request_id"] == "rest-sensor-1"
    _says_resend(err["message"], intr)


def test_the_intrinsics_then_the_id_alone(service: Any) -> None:
    intr, ranges = _stranger(3.0)
    enc = codec.SensorEncoder(intr)
    first, second = enc.encode(ranges), enc.encode(ranges)
    with grpc.insecure_channel(service.grpc_target) as channel:
        stub = pb_grpc.LocalizationServiceStub(channel)
        for payload in (first, second):  # the id alone decodes once the intrinsics came
            req = pb.LocalizeRequest(map_id="tiny", scan=pb.Scan(payload=payload))
            assert stub.Localize(req, timeout=30).result.num_points == 8 * 360
