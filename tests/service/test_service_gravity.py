"""The gravity prior on the wire: gRPC (unary and stream) and REST (JSON body, query, header)
hand the same checked prior to MapModel.localize, bad priors are INVALID_ARGUMENT / 400
with a message, and every answer says where its gravity came from."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import grpc
import httpx
import pytest
from support import maps as testing
from support.service import running_service, synthetic_points

from soar_client.codec import encode
from soar_client.proto import localization_pb2 as pb
from soar_client.proto import localization_pb2_grpc as pb_grpc

POINTS = synthetic_points(2000)
SCAN = encode(POINTS)


class Spy:
    """Wraps the served model's localize: records each prior and reports it as the source,
    so the wire is tested whatever the model does with the prior."""

    def __init__(self, model: Any) -> None:
        self.seen: list[Any] = []
        self.inner = model.localize
        model.localize = self

    def __call__(self, points: Any, **kwargs: Any) -> Any:
        prior = kwargs.get("gravity")
        self.seen.append(prior)
        loc = self.inner(points, **kwargs)
        loc.gravity_source = "request" if prior is not None else "scan"
        return loc

    def last(self) -> Any:
        return self.seen[-1]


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


def _close(a: Any, b: Any) -> bool:
    return all(math.isclose(x, y, abs_tol=1e-9) for x, y in zip(a, b, strict=True))


def test_grpc_prior_reaches_the_model_normalised(service: Any, stub: Any) -> None:
    g = pb.Gravity(down_x=0.0, down_y=0.0, down_z=-2.0, sigma_deg=2.5)
    r = stub.Localize(pb.LocalizeRequest(map_id="tiny", scan=pb.Scan(payload=SCAN), gravity=g), timeout=30)
    prior = service.spy.last()
    assert _close(prior.down, (0.0, 0.0, -1.0)) and prior.sigma_deg == 2.5
    assert r.result.gravity_source == pb.GRAVITY_SOURCE_REQUEST


def test_grpc_without_prior_and_default_sigma(service: Any, stub: Any) -> None:
    r = stub.Localize(pb.LocalizeRequest(map_id="tiny", scan=pb.Scan(payload=SCAN)), timeout=30)
    assert service.spy.last() is None and r.result.gravity_source == pb.GRAVITY_SOURCE_SCAN
    g = pb.Gravity(down_x=0.1, down_y=0.0, down_z=-1.0)  # no sigma: 1 degree
    stub.Localize(pb.LocalizeRequest(map_id="tiny", scan=pb.Scan(payload=SCAN), gravity=g), timeout=30)
    assert service.spy.last().sigma_deg == 1.0


@pytest.mark.parametrize(
    "gravity, needle",
    [
        (pb.Gravity(), "zero vector"),
        (pb.Gravity(down_x=math.nan, down_z=-1.0), "finite"),
        (pb.Gravity(down_z=-math.inf), "finite"),
        (pb.Gravity(down_z=-1.0, sigma_deg=-1.0), "sigma_deg"),
        (pb.Gravity(down_z=-1.0, sigma_deg=math.nan), "sigma_deg"),
    ],
)
def test_grpc_bad_prior_is_invalid_argument(stub: Any, gravity: pb.Gravity, needle: str) -> None:
    req = pb.LocalizeRequest(map_id="tiny", scan=pb.Scan(payload=SCAN), gravity=gravity)
    with pytest.raises(grpc.RpcError) as info:
        stub.Localize(req, timeout=30)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert needle in info.value.details() and "gravity" in info.value.details()


def test_stream_carries_a_prior_per_request(service: Any, stub: Any) -> None:
    reqs = [
        pb.LocalizeStreamRequest(
            map_id="tiny", request_id="g", scan=pb.Scan(payload=SCAN), gravity=pb.Gravity(down_y=1.0)
        ),
        pb.LocalizeStreamRequest(
            map_id="tiny", request_id="bad", scan=pb.Scan(payload=SCAN), gravity=pb.Gravity()
        ),
        pb.LocalizeStreamRequest(map_id="tiny", request_id="none", scan=pb.Scan(payload=SCAN)),
    ]
    answers = {r.request_id: r for r in stub.LocalizeStream(iter(reqs), timeout=60)}
    assert answers["g"].result.gravity_source == pb.GRAVITY_SOURCE_REQUEST
    assert answers["none"].result.gravity_source == pb.GRAVITY_SOURCE_SCAN
    assert answers["bad"].error.code == grpc.StatusCode.INVALID_ARGUMENT.value[0]
    assert "zero vector" in answers["bad"].error.message


def test_rest_json_body_prior(service: Any, http: httpx.Client) -> None:
    body = {"points": POINTS.tolist(), "gravity": {"down": [0.0, 0.5, -0.5], "sigma_deg": 3}}
    r = http.post("/v1/maps/tiny/localize", json=body)
    assert r.status_code == 200, r.text
    assert r.json()["gravity_source"] == "request"
    prior = service.spy.last()
    assert _close(prior.down, (0.0, math.sqrt(0.5), -math.sqrt(0.5))) and prior.sigma_deg == 3.0
    r = http.post("/v1/maps/tiny/localize", json={"points": POINTS.tolist()})
    assert r.json()["gravity_source"] == "scan" and service.spy.last() is None


def test_rest_binary_body_prior_by_query_or_header(service: Any, http: httpx.Client) -> None:
    headers = {"Content-Type": "application/x-soar-scan"}
    r = http.post("/v1/maps/tiny/localize?gravity=1,0,0&gravity_sigma_deg=4", content=SCAN, headers=headers)
    assert r.status_code == 200 and r.json()["gravity_source"] == "request"
    assert _close(service.spy.last().down, (1.0, 0.0, 0.0)) and service.spy.last().sigma_deg == 4.0
    r = http.post("/v1/maps/tiny/localize", content=SCAN, headers={**headers, "X-Gravity": "0,-3,0;0.5"})
    assert r.status_code == 200 and r.json()["gravity_source"] == "request"
    assert _close(service.spy.last().down, (0.0, -1.0, 0.0)) and service.spy.last().sigma_deg == 0.5
    r = http.post("/v1/maps/tiny/localize", content=SCAN, headers={**headers, "X-Gravity": "0,0,-1"})
    assert service.spy.last().sigma_deg == 1.0


@pytest.mark.parametrize(
    "query, headers, json_gravity, needle",
    [
        ("gravity=0,0,0", {}, None, "zero vector"),
        ("gravity=0,0", {}, None, "three numbers"),
        ("gravity=1,2,3,4", {}, None, "three numbers"),
        ("gravity=nan,0,-1", {}, None, "finite"),
        ("gravity=a,b,c", {}, None, "numbers"),
        ("gravity=0,0,-1&gravity_sigma_deg=95", {}, None, "sigma_deg"),
        ("gravity_sigma_deg=1", {}, None, "gravity=x,y,z"),
        ("", {"X-Gravity": "0,0,-1;x"}, None, "sigma_deg"),
        ("gravity=0,0,-1", {"X-Gravity": "0,0,-1"}, None, "twice"),
        ("", {}, {"down": [0, 0, 0]}, "zero vector"),
        ("", {}, {"down": [0, True, -1]}, "number"),
        ("", {}, {"down": [0, "0", -1]}, "number"),
        ("", {}, {"down": [0, -1]}, "three numbers"),
        ("", {}, {"down": [0, 0, -1], "sigma_deg": "1"}, "number"),
        ("", {}, {"down": [0, 0, -1], "sigma": 1}, "unknown"),
        ("", {}, [0, 0, -1], "object"),
        ("gravity=0,0,-1", {}, {"down": [0, 0, -1]}, "twice"),
    ],
)
def test_rest_bad_prior_is_400(
    http: httpx.Client, query: str, headers: dict, json_gravity: Any, needle: str
) -> None:
    url = "/v1/maps/tiny/localize" + (f"?{query}" if query else "")
    if json_gravity is not None:
        r = http.post(url, json={"points": POINTS[:500].tolist(), "gravity": json_gravity}, headers=headers)
    else:
        r = http.post(url, content=SCAN, headers={"Content-Type": "application/x-soar-scan", **headers})
    assert r.status_code == 400, r.text
    err = r.json()["error"]
    assert err["code"] == "INVALID_ARGUMENT" and needle in err["message"], err


def test_openapi_documents_the_prior(http: httpx.Client) -> None:
    spec = http.get("/openapi.json").json()
    op = spec["paths"]["/v1/maps/{map_id}/localize"]["post"]
    names = {p["name"].lower() for p in op["parameters"]}
    assert {"gravity", "gravity_sigma_deg", "x-gravity"} <= names
    schema = spec["components"]["schemas"]["LocalizeResponseModel"]
    assert "gravity_source" in schema["properties"]
