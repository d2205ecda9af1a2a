"""REST content types of real sensors: a ROS PointCloud2 buffer and a sensor range image
(intrinsics once, then the id alone), against a real uvicorn on loopback."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from soar_client import codec, pointcloud2
from soar_client.sensor_image import SensorIntrinsics
from soar_service.testing import running_service, synthetic_points

testing = pytest.importorskip("soar.testing")
pytestmark = pytest.mark.slow  # a real service and a tiny map: about 30 s
OUSTER = Path(__file__).resolve().parents[1] / "data" / "ouster"
URL = "/v1/maps/tiny/localize"


@pytest.fixture(scope="module")
def http(tmp_path_factory: pytest.TempPathFactory) -> Iterator[httpx.Client]:
    store = tmp_path_factory.mktemp("store")
    testing.make_tiny_map(store, "tiny")
    with running_service(store, preload=["tiny"]) as svc:
        assert svc.registry.wait_ready(60)
        with httpx.Client(base_url=svc.http_url, timeout=30) as client:
            yield client


def _error(resp: httpx.Response) -> dict:
    assert resp.status_code == 400, resp.text
    err = resp.json()["error"]
    assert err["code"] == "INVALID_ARGUMENT"
    return err


def test_pointcloud2_payload(http: httpx.Client) -> None:
    pts = synthetic_points()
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
