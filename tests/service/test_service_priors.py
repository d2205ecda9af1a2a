"""The pose prior, the sweep motion and the response's status / mode on the wire: gRPC and REST
hand the same checked values to MapModel.localize, bad priors are INVALID_ARGUMENT / 400,
a stream supplies its last fix by itself, and every answer says its status and mode."""

from __future__ import annotations

import math
import threading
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

POINTS = synthetic_points(2000)
SCAN = encode(POINTS)
BINARY = {"Content-Type": "application/x-soar-scan"}


class Spy:
    """Wraps the served model's localize: records its keyword arguments, and answers with a
    fixed LOCALIZED pose (tracking when a prior came), so the wire is tested alone."""

    POSE = np.array([[0.0, -1.0, 0.0, 12.0], [1.0, 0.0, 0.0, -3.0], [0.0, 0.0, 1.0, 40.0], [0, 0, 0, 1]])

    def __init__(self, model: Any) -> None:
        self.seen: list[dict[str, Any]] = []
        self.inner = model.localize
        model.localize = self

    def __call__(self, points: Any, **kwargs: Any) -> Any:
        self.seen.append(kwargs)
        loc = self.inner(points, **{k: v for k, v in kwargs.items() if k in ("deadline", "gravity")})
        loc.success, loc.status, loc.pose = True, "localized", self.POSE.copy()
        loc.mode = "tracking" if kwargs.get("pose_prior") is not None else "global"
        return loc

    def last(self, key: str) -> Any:
        return self.seen[-1].get(key)


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    store = tmp_path_factory.mktemp("store")
    testing.make_tiny_map(store, "tiny")
    with running_service(store, preload=["tiny"]) as svc:
        assert svc.registry.wait_ready(60)
        with svc.registry.lease("tiny") as model:
            svc.spy = Spy(model)
        yield svc


@pytest.fixture(scope="module")
def stub(service: Any) -> Iterator[pb_grpc.LocalizationServiceStub]:
    with grpc.insecure_channel(service.grpc_target) as ch:
        yield pb_grpc.LocalizationServiceStub(ch)


@pytest.fixture(scope="module")
def http(service: Any) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=service.http_url, timeout=30) as c:
        yield c


def _req(**fields: Any) -> pb.LocalizeRequest:
    return pb.LocalizeRequest(map_id="tiny", scan=pb.Scan(payload=SCAN), **fields)


def test_grpc_pose_prior_and_motion_reach_the_model(service: Any, stub: Any) -> None:
    prior = pb.PosePrior(x=10.0, y=-2.0, z=41.0, sigma_m=15.0, yaw_deg=80.0)
    motion = pb.SweepMotion(angular_z=0.5, velocity_x=12.0)
    r = stub.Localize(_req(pose_prior=prior, motion=motion), timeout=30).result
    seen = service.spy.last("pose_prior")
    assert seen.position == (10.0, -2.0, 41.0) and seen.sigma_m == 15.0
    assert seen.yaw_deg == 80.0 and math.isclose(seen.yaw_sigma_deg, 10.0)  # the default heading sigma
    m = service.spy.last("motion")
    assert m.angular == (0.0, 0.0, 0.5) and m.velocity == (12.0, 0.0, 0.0)
    assert r.mode == pb.LOCALIZATION_MODE_TRACKING and r.status == pb.LOCALIZATION_STATUS_LOCALIZED
    r = stub.Localize(_req(), timeout=30).result
    assert service.spy.last("pose_prior") is None and service.spy.last("motion") is None
    assert r.mode == pb.LOCALIZATION_MODE_GLOBAL


@pytest.mark.parametrize(
    "prior, needle",
    [
        (pb.PosePrior(x=0, y=0, z=0, sigma_m=0), "sigma_m"),
        (pb.PosePrior(x=0, y=0, z=0, sigma_m=-3), "sigma_m"),
        (pb.PosePrior(x=math.nan, y=0, z=0, sigma_m=5), "finite"),
        (pb.PosePrior(x=0, y=math.inf, z=0, sigma_m=5), "finite"),
        (pb.PosePrior(x=1e300, y=0, z=0, sigma_m=5), "map origin"),
        (pb.PosePrior(x=0, y=0, z=0, sigma_m=5, yaw_deg=math.nan), "finite"),
        (pb.PosePrior(x=0, y=0, z=0, sigma_m=5, yaw_deg=0, yaw_sigma_deg=0), "yaw_sigma_deg"),
        (pb.PosePrior(x=0, y=0, z=0, sigma_m=5, yaw_sigma_deg=3), "needs yaw_deg"),
    ],
)
def test_grpc_bad_pose_prior_is_invalid_argument(stub: Any, prior: pb.PosePrior, needle: str) -> None:
    with pytest.raises(grpc.RpcError) as info:
        stub.Localize(_req(pose_prior=prior), timeout=30)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT and needle in info.value.details()


def test_grpc_bad_motion_and_unknown_content_type(stub: Any) -> None:
    with pytest.raises(grpc.RpcError) as info:
        stub.Localize(_req(motion=pb.SweepMotion(angular_x=math.nan)), timeout=30)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "motion" in info.value.details()
    req = pb.LocalizeRequest(map_id="tiny", scan=pb.Scan(payload=SCAN, content_type="image/png"))
    with pytest.raises(grpc.RpcError) as info:
        stub.Localize(req, timeout=30)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "content type" in info.value.details()
    # The codec's own type, named, is the same as none.
    req = pb.LocalizeRequest(
        map_id="tiny", scan=pb.Scan(payload=SCAN, content_type="application/x-soar-scan")
    )
    assert stub.Localize(req, timeout=30).result.map_id == "tiny"


def test_huge_gravity_components_normalise_to_their_direction(service: Any, stub: Any, http: Any) -> None:
    # 1e308 squared overflows: the norm was inf, the down vector 0/inf = (0, 0, 0).
    g = pb.Gravity(down_x=1e308, down_y=1e308, down_z=1e308)
    stub.Localize(_req(gravity=g), timeout=30)
    down = service.spy.last("gravity").down
    assert all(math.isclose(v, 1 / math.sqrt(3), rel_tol=1e-9) for v in down)
    r = http.post("/v1/maps/tiny/localize?gravity=1e308,1e308,-1e308", content=SCAN, headers=BINARY)
    assert r.status_code == 200, r.text
    assert math.isclose(service.spy.last("gravity").down[2], -1 / math.sqrt(3), rel_tol=1e-9)


def test_stream_uses_its_last_fix_as_the_prior(service: Any, stub: Any) -> None:
    reqs = [
        pb.LocalizeStreamRequest(map_id="tiny", request_id=f"s{i}", scan=pb.Scan(payload=SCAN))
        for i in range(3)
    ]
    service.spy.seen.clear()
    # One at a time, so that each scan's prior is the fix of the one before.
    answers = []
    for req in reqs:
        answers += list(stub.LocalizeStream(iter([req]), timeout=60))
    assert service.spy.seen[0].get("pose_prior") is None  # a new stream knows nothing yet
    service.spy.seen.clear()
    answered = [threading.Event() for _ in reqs]

    def paced() -> Iterator[Any]:
        for i, req in enumerate(reqs):
            if i:
                assert answered[i - 1].wait(60)  # the answer (so the fix) comes before the next scan
            yield req

    answers = []
    for a in stub.LocalizeStream(paced(), timeout=120):
        answered[len(answers)].set()
        answers.append(a)
    assert [a.request_id for a in answers] == ["s0", "s1", "s2"]
    priors = [seen.get("pose_prior") for seen in service.spy.seen]
    assert priors[0] is None
    for p in priors[1:]:
        assert p is not None and p.position == (12.0, -3.0, 40.0)
        assert p.sigma_m >= service.settings.track_sigma_m
        assert p.yaw_deg is not None and math.isclose(p.yaw_deg, 90.0, abs_tol=1e-9)
    assert answers[1].result.mode == pb.LOCALIZATION_MODE_TRACKING


def test_rest_pose_prior_by_query_header_and_json(service: Any, http: httpx.Client) -> None:
    r = http.post(
        "/v1/maps/tiny/localize?pose_prior=1,2,3&pose_sigma_m=7&pose_yaw_deg=-20",
        content=SCAN,
        headers=BINARY,
    )
    assert r.status_code == 200, r.text
    p = service.spy.last("pose_prior")
    assert p.position == (1.0, 2.0, 3.0) and p.sigma_m == 7.0 and p.yaw_deg == -20.0
    body = r.json()
    assert body["mode"] == "tracking" and body["status"] == "localized" and body["deskewed"] is False
    assert "refine_ms" in body["timings"] and "deskew_ms" in body["timings"]
    r = http.post(
        "/v1/maps/tiny/localize",
        content=SCAN,
        headers={**BINARY, "X-Pose-Prior": "-4,5,6;9;30;15", "X-Sweep-Motion": "0,0,0.2;5,0,0"},
    )
    assert r.status_code == 200, r.text
    p = service.spy.last("pose_prior")
    assert p.position == (-4.0, 5.0, 6.0) and p.sigma_m == 9.0 and p.yaw_sigma_deg == 15.0
    assert service.spy.last("motion").velocity == (5.0, 0.0, 0.0)
    doc = {
        "points": POINTS[:500].tolist(),
        "pose_prior": {"position": [7, 8, 9], "sigma_m": 3.5},
        "motion": {"angular": [0, 0, 1], "velocity": [0, 0, 0]},
    }
    r = http.post("/v1/maps/tiny/localize", json=doc)
    assert r.status_code == 200, r.text
    assert service.spy.last("pose_prior").position == (7.0, 8.0, 9.0)
    assert service.spy.last("motion").angular == (0.0, 0.0, 1.0)


@pytest.mark.parametrize(
    "query, headers, json_prior, needle",
    [
        ("pose_prior=1,2,3", {}, None, "sigma_m"),
        ("pose_prior=1,2,3&pose_sigma_m=0", {}, None, "sigma_m"),
        ("pose_prior=1,2,3&pose_sigma_m=nan", {}, None, "finite"),
        ("pose_prior=1,2&pose_sigma_m=5", {}, None, "three numbers"),
        ("pose_prior=a,b,c&pose_sigma_m=5", {}, None, "number"),
        ("pose_prior=inf,0,0&pose_sigma_m=5", {}, None, "finite"),
        ("pose_sigma_m=5", {}, None, "pose_prior=x,y,z"),
        ("pose_prior=1,2,3&pose_sigma_m=5", {"X-Pose-Prior": "1,2,3;5"}, None, "twice"),
        ("", {"X-Pose-Prior": "1,2,3"}, None, "X-Pose-Prior"),
        ("", {"X-Sweep-Motion": "0,0,1"}, None, "X-Sweep-Motion"),
        ("", {}, {"position": [0, 0, 0], "sigma_m": -1}, "sigma_m"),
        ("", {}, {"position": [0, 0], "sigma_m": 1}, "three numbers"),
        ("", {}, {"position": [0, 0, 0], "sigma": 1}, "unknown"),
        ("", {}, {"position": [0, True, 0], "sigma_m": 1}, "number"),
        ("pose_prior=1,2,3&pose_sigma_m=5", {}, {"position": [0, 0, 0], "sigma_m": 1}, "twice"),
    ],
)
def test_rest_bad_pose_prior_is_400(
    http: httpx.Client, query: str, headers: dict, json_prior: Any, needle: str
) -> None:
    url = "/v1/maps/tiny/localize" + (f"?{query}" if query else "")
    if json_prior is not None:
        r = http.post(url, json={"points": POINTS[:500].tolist(), "pose_prior": json_prior}, headers=headers)
    else:
        r = http.post(url, content=SCAN, headers={**BINARY, **headers})
    assert r.status_code == 400, r.text
    err = r.json()["error"]
    assert err["code"] == "INVALID_ARGUMENT" and needle in err["message"], err


def test_map_info_and_openapi_carry_the_new_fields(stub: Any, http: httpx.Client) -> None:
    info = stub.GetMap(pb.GetMapRequest(map_id="tiny"), timeout=10).map
    assert math.isclose(info.confidence_threshold, 0.5) and info.tiles == 1
    assert math.isclose(http.get("/v1/maps/tiny").json()["confidence_threshold"], 0.5)
    spec = http.get("/openapi.json").json()
    op = spec["paths"]["/v1/maps/{map_id}/localize"]["post"]
    names = {p["name"].lower() for p in op["parameters"]}
    assert {"pose_prior", "pose_sigma_m", "x-pose-prior", "x-sweep-motion"} <= names
    props = spec["components"]["schemas"]["LocalizeResponseModel"]["properties"]
    assert {"status", "mode", "deskewed"} <= set(props)
    assert "Act on status" in props["success"]["description"]
