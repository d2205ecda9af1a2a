"""REST content types of real sensors against a real uvicorn on loopback serving the demo
map: a ROS PointCloud2 buffer (one forwarded from an MCAP bag the test writes) and a sensor
range image (intrinsics once, then the id alone)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from soar.assets import demo_scans_dir, maps_store_dir
from soar.data.sequence import open_sequence
from soar_client import codec, pointcloud2
from soar_client.sensor_image import SensorIntrinsics
from soar_service.testing import running_service

pytestmark = pytest.mark.slow  # a real service on the demo map
OUSTER = Path(__file__).resolve().parents[1] / "data" / "ouster"
URL = "/v1/maps/demo/localize"


@pytest.fixture(scope="module")
def http() -> Iterator[httpx.Client]:
    with running_service(maps_store_dir(), preload=["demo"]) as svc:
        assert svc.registry.wait_ready(60)
        with httpx.Client(base_url=svc.http_url, timeout=60) as client:
            yield client


def test_a_bag_frame_forwarded_as_it_is_localizes(http: httpx.Client, tmp_path: Path) -> None:
    pytest.importorskip("mcap_ros2")
    from soar_client import rosbag

    demo = open_sequence(demo_scans_dir())
    frames = [demo[i] for i in range(3)]
    bag = rosbag.write_bag(
        tmp_path / "demo.mcap",
        [(10.0 + 0.1 * i, f.points, np.linspace(0, 0.1, len(f.points))) for i, f in enumerate(frames)],
        body_poses=[f.pose for f in frames],
        imu=[(10.0 + 0.1 * i, f.gravity) for i, f in enumerate(frames)],
    )
    rec = rosbag.BagRecording(bag)
    payload = pointcloud2.from_message(rec.message(2))  # what a ROS 2 node would forward
    down = ",".join(f"{v:.6f}" for v in rec.gravity_at(rec.timestamps[2]))
    resp = http.post(
        URL, content=payload, headers={"Content-Type": codec.ROS_CONTENT_TYPE, "X-Gravity": down}
    )
    assert resp.status_code == 200, resp.text
    body = resp.json()
    assert body["success"] and body["num_points"] == len(frames[2].points)
    assert np.linalg.norm(np.asarray(body["pose"]["translation"]) - frames[2].pose[:3, 3]) < 5.0


def _error(resp: httpx.Response) -> dict:
    assert resp.status_code == 400, resp.text
    err = resp.json()["error"]
    assert err["code"] == "INVALID_ARGUMENT"
    return err


def test_pointcloud2_payload(http: httpx.Client) -> None:
    pts = open_sequence(demo_scans_dir())[0].points
    payload = pointcloud2.encode(pts, np.linspace(0.0, 0.1, len(pts)))
    resp = http.post(URL, content=payload, headers={"Content-Type": codec.ROS_CONTENT_TYPE})
    assert resp.status_code == 200, resp.text
    assert resp.json()["num_points"] == len(pts)
    bad = http.post(URL, content=payload[:40], headers={"Content-Type": codec.ROS_CONTENT_TYPE})
    assert "PointCloud2" in _error(bad)["message"]


def test_sensor_range_intrinsics_once_then_by_id(http: httpx.Client) -> None:
    intr = SensorIntrinsics.from_ouster(json.loads((OUSTER / "OS-1-128_v2.3.0_1024x10.json").read_text()))
    ranges = np.load(OUSTER / "os1-128_frame0.npz")["range_mm"] / 1000.0
    enc = codec.SensorEncoder(intr)
    first, second = enc.encode(ranges), enc.encode(ranges)
    head = {"Content-Type": codec.SCAN_CONTENT_TYPE}
    # This sensor may be cached from an earlier test in the same process: use a fresh id.
    stranger = codec.SensorEncoder(
        SensorIntrinsics(
            intr.directions, intr.origins, intr.columns, intr.encoder0_rad + 1e-3, intr.encoder_step_rad,
            intr.pixel_shift, intr.lidar_to_sensor,
        )
    )  # fmt: skip
    stranger.encode(ranges)
    unknown = http.post(URL, content=stranger.encode(ranges), headers=head)
    assert codec.is_unknown_sensor(_error(unknown)["message"])
    for payload in (first, second):
        resp = http.post(URL, content=payload, headers=head)
        assert resp.status_code == 200, resp.text
        assert resp.json()["num_points"] == int((ranges > 0).sum())
