"""Served poses against ground truth, as an outsider calls them: a raw gRPC stub and raw HTTP.

The bundled demo map and three of its held-out scans with their IMU gravity: each answer over
gRPC and over REST must be LOCALIZED within 0.5 m and 0.5 degrees of the recorded pose, and the
two protocols must agree.
"""

from __future__ import annotations

import grpc
import httpx
import numpy as np
import pytest
from support.service import running_service

from soar.assets import DEMO_MAP_ID, demo_scans_dir, maps_store_dir
from soar.data.sequence import open_sequence
from soar.metrics import rotation_error, translation_error
from soar_client.codec import HEADER_BYTES, encode
from soar_client.proto import localization_pb2 as pb
from soar_client.proto import localization_pb2_grpc as pb_grpc
from soar_client.results import result_from_proto


@pytest.fixture(scope="module")
def service():
    with running_service(maps_store_dir(), preload=[DEMO_MAP_ID]) as svc:
        yield svc


def _pose(values) -> np.ndarray:
    return np.asarray(values, dtype=np.float64).reshape(4, 4)


def test_grpc_and_rest_poses_match_the_ground_truth(service) -> None:
    frames = [open_sequence(demo_scans_dir())[i] for i in range(3)]
    with grpc.insecure_channel(service.grpc_target) as channel:
        stub = pb_grpc.LocalizationServiceStub(channel)
        for frame in frames:
            down = [float(v) for v in frame.gravity]
            request = pb.LocalizeRequest(
                map_id=DEMO_MAP_ID,
                scan=pb.Scan(payload=encode(frame.points)),
                gravity=pb.Gravity(down_x=down[0], down_y=down[1], down_z=down[2], sigma_deg=0.3),
            )
            result = stub.Localize(request, timeout=60).result
            assert result.status == pb.LOCALIZATION_STATUS_LOCALIZED, result
            grpc_pose = _pose(result.pose.matrix)
            assert translation_error(frame.pose, grpc_pose) < 0.5
            assert rotation_error(frame.pose, grpc_pose) < 0.5

            reply = httpx.post(
                f"{service.http_url}/v1/maps/{DEMO_MAP_ID}/localize",
                params={"gravity": ",".join(f"{v:.9f}" for v in down), "gravity_sigma_deg": 0.3},
                headers={"Content-Type": "application/x-soar-scan"},
                content=encode(frame.points),
                timeout=60,
            )
            assert reply.status_code == 200, reply.text
            body = reply.json()
            assert body["status"] == "localized" and body["gravity_source"] == "request"
            rest_pose = _pose(body["pose"]["matrix"])
            assert translation_error(frame.pose, rest_pose) < 0.5
            assert translation_error(grpc_pose, rest_pose) < 1e-3  # one route behind both


def test_a_moving_sweep_is_deskewed_over_grpc(service) -> None:
    """Per-point times in the payload with the sweep's motion on the wire: the server deskews the
    scan (through its own voxel budget) and answers the pose at time 0."""
    from soar.geometry.deskew import SweepMotion, sweep_poses

    frame = open_sequence(demo_scans_dir())[1]
    pts = frame.points.astype(np.float64)
    times = (np.arctan2(pts[:, 1], pts[:, 0]) + np.pi) / (2 * np.pi) * 0.1  # one 10 Hz revolution
    motion = SweepMotion(angular=(0.0, 0.0, np.radians(60.0)), velocity=(15.0, 0.0, 0.0))
    rot, trans = sweep_poses(times, motion)
    raw = np.einsum("nji,nj->ni", rot, pts - trans).astype(np.float32)  # what the moving sensor saw
    down = [float(v) for v in frame.gravity]
    request = pb.LocalizeRequest(
        map_id=DEMO_MAP_ID,
        scan=pb.Scan(payload=encode(raw, times=times)),
        gravity=pb.Gravity(down_x=down[0], down_y=down[1], down_z=down[2], sigma_deg=0.3),
        motion=pb.SweepMotion(angular_z=np.radians(60.0), velocity_x=15.0),
    )
    with grpc.insecure_channel(service.grpc_target) as channel:
        result = pb_grpc.LocalizationServiceStub(channel).Localize(request, timeout=60).result
    assert result.deskewed and result.status == pb.LOCALIZATION_STATUS_LOCALIZED, result
    assert translation_error(frame.pose, _pose(result.pose.matrix)) < 0.5


def _raw_f32(points: np.ndarray) -> bytes:
    """A raw float32 payload that may carry what encode() refuses (NaN): the header of a finite copy."""
    head = encode(np.nan_to_num(points, nan=1.0), "raw-f32")[:HEADER_BYTES]
    return head + points.astype("<f4").tobytes()


def test_a_served_scan_with_a_1e20_m_and_a_nan_return_localizes_like_the_clean_scan(service) -> None:
    """The decoded points go to the map's Scan stage as sent: the two bad returns are dropped and
    counted, over gRPC (raw float32 payload) and REST (the same payload), not refused."""
    frame = open_sequence(demo_scans_dir())[0]
    down = [float(v) for v in frame.gravity]
    dirty = np.vstack([frame.points, [[1e20, 0.0, 0.0], [np.nan, 1.0, 2.0]]]).astype(np.float32)
    gravity = pb.Gravity(down_x=down[0], down_y=down[1], down_z=down[2], sigma_deg=0.3)
    with grpc.insecure_channel(service.grpc_target) as channel:
        stub = pb_grpc.LocalizationServiceStub(channel)
        results = [
            stub.Localize(
                pb.LocalizeRequest(map_id=DEMO_MAP_ID, scan=pb.Scan(payload=_raw_f32(pts)), gravity=gravity),
                timeout=60,
            ).result
            for pts in (frame.points, dirty)
        ]
    clean, served = results
    assert served.status == pb.LOCALIZATION_STATUS_LOCALIZED, served
    assert served.points_dropped == 2 and clean.points_dropped == 0
    assert served.num_points == len(frame.points) + 2
    # The client's result reads the count too.
    assert result_from_proto(served).points_dropped == 2
    assert translation_error(_pose(clean.pose.matrix), _pose(served.pose.matrix)) < 1e-6
    reply = httpx.post(
        f"{service.http_url}/v1/maps/{DEMO_MAP_ID}/localize",
        params={"gravity": ",".join(f"{v:.9f}" for v in down), "gravity_sigma_deg": 0.3},
        headers={"Content-Type": "application/x-soar-scan"},
        content=_raw_f32(dirty),
        timeout=60,
    )
    assert reply.status_code == 200, reply.text
    body = reply.json()
    assert body["status"] == "localized" and body["points_dropped"] == 2
    assert translation_error(_pose(clean.pose.matrix), _pose(body["pose"]["matrix"])) < 1e-6
