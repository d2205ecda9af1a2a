"""The non-I/O half of a unary localization (``soar_client.calls``), without a socket: the
request it makes, when a refusal is answered by sending the scan again with the sensor's
intrinsics, and what bytes_sent counts."""

from __future__ import annotations

import grpc
import numpy as np
import pytest

from soar_client import codec
from soar_client.calls import LocalizeCall, Query, StreamRequests
from soar_client.errors import PreconditionError
from soar_client.prepare import prepare_query
from soar_client.proto import localization_pb2 as pb
from soar_client.sensor_image import SensorIntrinsics

UNKNOWN = PreconditionError(
    "FAILED_PRECONDITION: unknown sensor id 00000000000000aa: this server holds no intrinsics",
    grpc.StatusCode.FAILED_PRECONDITION,
)
PINNED = PreconditionError(
    "FAILED_PRECONDITION: map m serves v2, not v1", grpc.StatusCode.FAILED_PRECONDITION
)


def _query(encoding: str | None = None) -> Query:
    return Query("m", encoding, None, False, "", None, pb.PosePrior(x=1.0, sigma_m=5.0), None)


def _sensor_scan() -> tuple[codec.SensorEncoder, np.ndarray]:
    intr = SensorIntrinsics.from_beam_table(np.linspace(-20, 20, 8), np.zeros(8), 90)
    ranges = np.full((8, 90), 12.0)
    return codec.SensorEncoder(intr), intr.points(ranges).astype(np.float32).reshape(8, 90, 3)


def _prepare(points: np.ndarray, sensor: codec.SensorEncoder | None, ranges: np.ndarray | None) -> object:
    return prepare_query(points, None, prepare=False, sensor=sensor, ranges=ranges)


def test_an_id_only_scan_is_resent_once_with_the_intrinsics() -> None:
    enc, grid = _sensor_scan()
    enc.encode(np.zeros((8, 90)))  # this client already sent them once
    call = LocalizeCall(_query(), grid, "r1", _prepare, enc)
    first = call.request()
    assert first.request_id == "r1" and first.pose_prior.sigma_m == 5.0
    assert not codec.peek_header(first.scan.payload).flags & codec.FLAG_INTRINSICS
    assert not call.resend(PINNED)  # another precondition: the caller's to fix
    assert call.resend(UNKNOWN)
    again = call.request()
    assert codec.peek_header(again.scan.payload).flags & codec.FLAG_INTRINSICS
    assert call.bytes_sent == first.ByteSize() + again.ByteSize()
    assert not call.resend(UNKNOWN)  # once per call
    res = call.result(pb.LocalizeResponse(result=pb.LocalizeResult(request_id="r1")), 3.0)
    assert res.encoding == "sensor-range" and res.bytes_sent == call.bytes_sent


@pytest.mark.parametrize("with_sensor", [False, True])
def test_no_resend_for_a_cloud_or_a_scan_that_carried_the_intrinsics(with_sensor: bool) -> None:
    enc, grid = _sensor_scan()
    call = LocalizeCall(_query(), grid, "r2", _prepare, enc if with_sensor else None)
    call.request()  # with a sensor: its first scan, the intrinsics included
    assert not call.resend(UNKNOWN)
    assert not call.resend(PINNED)


def test_a_stream_sends_the_pose_prior_with_its_first_scan_only() -> None:
    build = StreamRequests(_query("zstd-q"), _prepare)
    pts = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32) * 10
    (first, n1), (second, _n2) = build("a", pts), build("b", pts)
    assert first.HasField("pose_prior") and not second.HasField("pose_prior")
    assert n1 == first.ByteSize() and build("a", pts)[0].HasField("pose_prior")  # a resend of the first


def test_the_shared_keywords_make_the_query_and_nothing_else_passes() -> None:
    """``Query.of`` is the one place the four localize methods' keywords are read."""
    q = Query.of("m", {})
    assert (q.encoding, q.prepare, q.map_version, q.gravity, q.pose_prior, q.timeout) == (
        None,
        True,
        "",
        None,
        None,
        None,
    )
    q = Query.of(
        "m",
        {"roll_pitch_deg": (0.0, 0.0), "pose_prior": (1.0, 2.0, 3.0), "pose_sigma_m": 5.0, "timeout": 2.0},
    )
    assert q.gravity is not None and q.pose_prior.sigma_m == 5.0 and q.timeout == 2.0
    with pytest.raises(TypeError, match="gravty"):
        Query.of("m", {"gravty": (0.0, 0.0, -1.0)})  # type: ignore[typeddict-unknown-key]
    with pytest.raises(ValueError):
        Query.of("m", {"pose_prior": (1.0, 2.0, 3.0)})  # a prior without its sigma
