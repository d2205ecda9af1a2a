"""The router config: it loads on the HAProxy we ship, both protocols share one ring, and
its slots are the ones the router Deployment and the HPA assume."""

from __future__ import annotations

import os
import re
import shutil
import subprocess

import pytest
from deploy_files import DEPLOY, one

CFG = (DEPLOY / "haproxy.cfg").read_text()


def servers(backend: str) -> list[tuple[str, str]]:
    """(name, id) of every server line in one backend section."""
    section = re.search(rf"^backend {backend}\n(.*?)(?=^\S|\Z)", CFG, re.M | re.S)
    assert section, backend
    return re.findall(r"^\s+server (\S+) \S+ id (\d+)", section.group(1), re.M)


def env_vars() -> set[str]:
    return set(re.findall(r"\$\{(\w+)\}", CFG))


def test_rest_and_grpc_share_one_ring():
    rest, grpc = servers("soar_http"), servers("soar_grpc")
    assert rest and rest == grpc
    # The ring is keyed on ids; gRPC slots follow the REST slots' health.
    for name, _ in grpc:
        assert re.search(rf"server {name} .* track soar_http/{name}\b", CFG)
    assert CFG.count("hash-type consistent") == 2


def test_slots_match_the_router_deployment_and_the_hpa(rendered):
    slots = len(servers("soar_http"))
    hpa = one(rendered, "HorizontalPodAutoscaler", "soar")
    assert hpa["spec"]["maxReplicas"] == slots
    router = one(rendered, "Deployment", "soar-router")
    env = {e["name"]: e.get("value", "") for e in router["spec"]["template"]["spec"]["containers"][0]["env"]}
    assert env_vars() <= env.keys()
    for n in range(1, slots + 1):
        # Slot n is pod soar-(n-1) of the StatefulSet behind the headless Service "soar".
        assert env[f"SOAR_R{n}_HTTP"].startswith(f"soar-{n - 1}.soar.$(POD_NAMESPACE).svc.")
        assert env[f"SOAR_R{n}_GRPC"].endswith(":50051") and env[f"SOAR_R{n}_HTTP"].endswith(":8080")


@pytest.mark.skipif(shutil.which("haproxy") is None, reason="haproxy is not installed")
def test_config_loads(tmp_path):
    env = dict(
        os.environ, SOAR_ROUTER_STATS_SOCKET=str(tmp_path / "s.sock"), SOAR_ROUTER_PIDFILE=str(tmp_path / "p")
    )
    for name in env_vars():
        env.setdefault(name, "127.0.0.1:1")
    out = subprocess.run(
        ["haproxy", "-c", "-f", str(DEPLOY / "haproxy.cfg")], env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert "WARNING" not in out.stdout + out.stderr


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.skipif(shutil.which("haproxy") is None, reason="haproxy is not installed")
def test_router_errors_are_the_json_error_body(tmp_path):
    """413 from the router itself and 503 with no replica up: the service's error body."""
    import json
    import time

    import httpx

    http = _free_port()
    env = dict(
        os.environ,
        SOAR_ROUTER_STATS_SOCKET=str(tmp_path / "s.sock"),
        SOAR_ROUTER_PIDFILE=str(tmp_path / "p"),
        SOAR_ROUTER_HEALTH_BIND=f"127.0.0.1:{_free_port()}",
        SOAR_ROUTER_HTTP_BIND=f"127.0.0.1:{http}",
        SOAR_ROUTER_GRPC_BIND=f"127.0.0.1:{_free_port()}",
    )
    for name in env_vars():
        env.setdefault(name, f"127.0.0.1:{_free_port()}")  # replicas that are not there
    proc = subprocess.Popen(["haproxy", "-db", "-f", str(DEPLOY / "haproxy.cfg")], env=env)
    try:
        url = f"http://127.0.0.1:{http}/v1/maps/demo/localize"
        for _ in range(100):
            try:
                r = httpx.post(url, content=b"x" * (4194304 + 1), timeout=5)
                break
            except httpx.TransportError:
                time.sleep(0.05)
        assert r.status_code == 413
        err = json.loads(r.text)["error"]
        assert err["code"] == "PAYLOAD_TOO_LARGE" and err["http_status"] == 413 and err["request_id"]
        r = httpx.post(url, content=b"x", headers={"X-Request-Id": "abc"}, timeout=10)
        assert r.status_code == 503 and r.headers["content-type"] == "application/json"
        err = r.json()["error"]
        assert err == {**err, "code": "UNAVAILABLE", "http_status": 503, "request_id": "abc"}
    finally:
        proc.terminate()
        proc.wait(10)
