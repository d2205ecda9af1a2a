"""REST front end against a real uvicorn on loopback: every upload form, map listing,
health/readiness/metrics, admin auth, and each error status with the one error body."""

from __future__ import annotations

import io
import json
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from support import maps as testing
from support.service import corrupt_copy, running_service, synthetic_points

from soar_client.codec import encode
from soar_client.pointfiles import write_pcd, write_ply

TOKEN = "s3cret"


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[object]:
    store = tmp_path_factory.mktemp("store")
    good = testing.make_tiny_map(store, "tiny")
    corrupt_copy(Path(good), store, "broken")
    with running_service(store, admin_token=TOKEN, max_message_mb=1.0, preload=["tiny"]) as svc:
        assert svc.registry.wait_ready(60)
        yield svc


@pytest.fixture(scope="module")
def http(service: object) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=service.http_url, timeout=30) as client:
        yield client


def _files(tmp: Path, pts: np.ndarray) -> dict[str, bytes]:
    write_pcd(tmp / "s.pcd", pts)
    write_ply(tmp / "s.ply", pts)
    kitti = np.hstack([pts, np.ones((len(pts), 1), np.float32)]).astype("<f4")  # x, y, z, intensity
    buf = io.BytesIO()
    np.save(buf, pts)
    return {
        "pcd": (tmp / "s.pcd").read_bytes(),
        "ply": (tmp / "s.ply").read_bytes(),
        "bin": kitti.tobytes(),
        "npy": buf.getvalue(),
    }


def _ok(resp: httpx.Response, n: int = 3000) -> dict:
    assert resp.status_code == 200, resp.text
    body = resp.json()
    assert body["map_id"] == "tiny" and body["num_points"] == n
    assert len(body["pose"]["translation"]) == 3 and len(body["pose"]["matrix"]) == 4
    assert abs(np.linalg.norm(body["pose"]["quaternion_wxyz"]) - 1) < 1e-6
    assert set(body["timings"]) >= {"preprocess_ms", "inference_ms", "solver_ms", "total_ms"}
    return body


def _err(resp: httpx.Response, status: int, code: str) -> dict:
    assert resp.status_code == status, resp.text
    err = resp.json()["error"]
    assert err["code"] == code and err["http_status"] == status and err["message"] and err["request_id"]
    return err


def test_codec_payload_and_request_id(http: httpx.Client) -> None:
    body = encode(synthetic_points())
    resp = http.post(
        "/v1/maps/tiny/localize",
        content=body,
        headers={"Content-Type": "application/x-soar-scan", "X-Request-Id": "req-42"},
    )
    assert _ok(resp)["request_id"] == "req-42"
    assert resp.headers["x-request-id"] == "req-42"


@pytest.mark.parametrize("fmt", ["pcd", "ply", "bin", "npy"])
def test_point_files_by_content_type_and_query(http: httpx.Client, tmp_path: Path, fmt: str) -> None:
    data = _files(tmp_path, synthetic_points())[fmt]
    ctype = {"pcd": "x-pcd", "ply": "x-ply", "bin": "x-kitti-bin", "npy": "x-npy"}[fmt]
    _ok(http.post("/v1/maps/tiny/localize", content=data, headers={"Content-Type": f"application/{ctype}"}))
    url = f"/v1/maps/tiny/localize?format={fmt}"
    _ok(http.post(url, content=data, headers={"Content-Type": "application/octet-stream"}))


def test_multipart_and_json(http: httpx.Client, tmp_path: Path) -> None:
    pts = synthetic_points()
    data = _files(tmp_path, pts)["ply"]
    _ok(http.post("/v1/maps/tiny/localize", files={"scan": ("scan.ply", data, "application/octet-stream")}))
    codec = encode(pts)
    _ok(http.post("/v1/maps/tiny/localize", files={"scan": ("scan.soar", codec, "application/x-soar-scan")}))
    _ok(http.post("/v1/maps/tiny/localize", json={"points": pts.tolist()}))


def test_maps_health_ready_metrics(http: httpx.Client) -> None:
    maps = {m["map_id"]: m for m in http.get("/v1/maps").json()["maps"]}
    assert {"tiny", "broken"} <= set(maps)
    info = http.get("/v1/maps/tiny").json()
    assert info["voxel_size_m"] > 0 and info["loaded"] and info["version"] in info["versions"]
    assert http.get("/healthz").json() == {"status": "ok"}
    assert http.get("/readyz").status_code == 200
    text = http.get("/metrics").text
    for name in (
        "soar_requests_total",
        "soar_stage_seconds",
        "soar_inlier_ratio",
        "soar_loaded_maps",
        "process_resident_memory_bytes",
        "soar_worker_load",
        "soar_refused_total",
        "soar_open_streams",
    ):
        assert name in text
    assert 'soar_requests_total{code="OK",map_id="tiny",transport="rest"}' in text
    assert "/v1/maps/{map_id}/localize" in http.get("/openapi.json").json()["paths"]


@pytest.mark.parametrize(
    ("ctype", "body", "query"),
    [
        ("application/json", b'{"points": [[0, NaN, 1]]}', ""),
        ("application/json", b'{"points": "nope"}', ""),
        ("application/json", b"{not json", ""),
        ("application/x-soar-scan", b"", ""),
        ("application/x-soar-scan", b"SOAR\x01\x09broken", ""),
        ("application/octet-stream", b"\0" * 24, "?format=xyz2"),
        ("text/plain", b"1 2 3", ""),
        ("application/x-pcd", b"not a pcd file", ""),
    ],
)
def test_bad_scans_are_400(http: httpx.Client, ctype: str, body: bytes, query: str) -> None:
    resp = http.post(f"/v1/maps/tiny/localize{query}", content=body, headers={"Content-Type": ctype})
    _err(resp, 400, "INVALID_ARGUMENT")


def test_too_few_points_and_nan_scan(http: httpx.Client) -> None:
    _err(
        http.post("/v1/maps/tiny/localize", json={"points": synthetic_points(5).tolist()}),
        400,
        "INVALID_ARGUMENT",
    )
    # JSON has no Infinity: refused by the parser, with the reason.
    pts = synthetic_points().tolist()
    pts[7][1] = float("inf")
    resp = http.post(
        "/v1/maps/tiny/localize",
        content=json.dumps({"points": pts}),  # Python's json writes Infinity, as JavaScript does
        headers={"Content-Type": "application/json"},
    )
    _err(resp, 400, "INVALID_ARGUMENT")
    assert "Infinity" in resp.json()["error"]["message"]
    # A stray return at 1e20 m is dropped and counted by the map's Scan stage, not refused.
    pts[7] = [1e20, 0.0, 0.0]
    resp = http.post("/v1/maps/tiny/localize", json={"points": pts})
    assert resp.status_code == 200, resp.text
    assert resp.json()["points_dropped"] == 1


def test_unknown_invalid_and_corrupt_maps(http: httpx.Client) -> None:
    scan = {"content": encode(synthetic_points()), "headers": {"Content-Type": "application/x-soar-scan"}}
    _err(http.post("/v1/maps/nope/localize", **scan), 404, "NOT_FOUND")
    _err(http.get("/v1/maps/nope"), 404, "NOT_FOUND")
    for bad in ("Tiny", "..x", "a..b", "-x", "a%5C..%5Cb", "x" * 65):
        _err(http.post(f"/v1/maps/{bad}/localize", **scan), 400, "INVALID_ARGUMENT")
    for bad_version in ("v" * 65, "a..b"):  # the map packages' rule: 64 characters, no '..'
        _err(http.post(f"/v1/maps/tiny/localize?version={bad_version}", **scan), 400, "INVALID_ARGUMENT")
    # An encoded slash makes other path segments: no route, never a file-system lookup.
    assert http.post("/v1/maps/a%2F..%2Ftiny/localize", **scan).status_code in (400, 404)
    err = _err(http.post("/v1/maps/broken/localize", **scan), 503, "UNAVAILABLE")
    assert "checksum" in err["message"]
    _ok(http.post("/v1/maps/tiny/localize", **scan))


def test_body_limit_413(service: object, http: httpx.Client) -> None:
    big = b"\0" * (service.settings.max_message_bytes + 10)
    resp = http.post(
        "/v1/maps/tiny/localize", content=big, headers={"Content-Type": "application/x-soar-scan"}
    )
    _err(resp, 413, "PAYLOAD_TOO_LARGE")

    def chunks() -> Iterator[bytes]:  # no Content-Length: the server counts while streaming
        for _ in range(40):
            yield b"\0" * 65536

    resp = http.post(
        "/v1/maps/tiny/localize", content=chunks(), headers={"Content-Type": "application/x-soar-scan"}
    )
    _err(resp, 413, "PAYLOAD_TOO_LARGE")


def test_admin_endpoints(http: httpx.Client) -> None:
    _err(http.post("/v1/admin/maps/tiny/unload"), 401, "UNAUTHENTICATED")
    _err(
        http.post("/v1/admin/maps/tiny/unload", headers={"Authorization": "Bearer wrong"}),
        401,
        "UNAUTHENTICATED",
    )
    auth = {"Authorization": f"Bearer {TOKEN}"}
    assert http.post("/v1/admin/maps/tiny/unload", headers=auth).json() == {"was_loaded": True}
    assert http.get("/v1/maps/tiny").json()["loaded"] is False
    assert http.post("/v1/admin/maps/tiny/load", headers=auth).json()["loaded"] is True
    body = http.post("/v1/admin/maps/tiny/reload", headers=auth).json()
    assert body["swapped"] is False and body["map"]["loaded"]
    _err(http.post("/v1/admin/maps/nope/load", headers=auth), 404, "NOT_FOUND")
