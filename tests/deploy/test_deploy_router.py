"""The router config: it loads on the HAProxy we ship, both protocols share one ring, and
its slots are the ones the router Deployment and the HPA assume."""

from __future__ import annotations

import contextlib
import http.server
import json
import os
import re
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from deploy_files import DEPLOY, HAPROXY, LOOPBACK, haproxy_version, one, running_router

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


needs_haproxy = pytest.mark.skipif(HAPROXY is None, reason="haproxy is not installed")


@needs_haproxy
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


class _Replica(http.server.BaseHTTPRequestHandler):
    """A stand-in replica: ready, answers /v1/maps/slow/<s> after s seconds, and something
    that is not HTTP for /v1/maps/garbage/..."""

    protocol_version = "HTTP/1.1"

    def do_GET(self) -> None:
        if self.path.startswith("/v1/maps/garbage/"):
            self.wfile.write(b"NOT HTTP\r\n\r\n")
            self.close_connection = True
            return
        if self.path.startswith("/v1/maps/slow/"):
            time.sleep(float(self.path.rsplit("/", 1)[1]))
        body = b'{"ok": true}'
        self.send_response(200)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    do_POST = do_GET

    def log_message(self, *args: Any) -> None:
        pass


@pytest.fixture
def replica() -> Iterator[str]:
    server = http.server.ThreadingHTTPServer((LOOPBACK, 0), _Replica)
    server.handle_error = lambda *a: None  # type: ignore[method-assign]  # cut connections are the point
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield f"{LOOPBACK}:{server.server_address[1]}"
    server.shutdown()


def raw(port: int, data: bytes, wait_s: float = 15.0) -> tuple[int, dict[str, str], bytes]:
    """Send bytes as they are; (status, headers, body) of the answer."""
    with socket.create_connection((LOOPBACK, port)) as s:
        s.sendall(data)
        s.settimeout(wait_s)
        got = b""
        with contextlib.suppress(TimeoutError):
            while chunk := s.recv(65536):
                got += chunk
    head, _, body = got.partition(b"\r\n\r\n")
    lines = head.decode().split("\r\n")
    headers = dict(line.lower().split(": ", 1) for line in lines[1:])
    return int(lines[0].split()[1]), headers, body


def error_of(status: int, headers: dict[str, str], body: bytes | str) -> dict[str, Any]:
    """The one JSON error body, and nothing else in it."""
    assert headers["content-type"] == "application/json", (status, body)
    doc = json.loads(body)
    assert list(doc) == ["error"] and set(doc["error"]) == {"code", "http_status", "message", "request_id"}
    assert doc["error"]["http_status"] == status
    return doc["error"]


# Ids that break JSON pasted in raw: a quote, an injected key, a backslash, non-ASCII, a comma.
TRICKY_IDS = ['a"b', 'x"}, "evil": {"a": "1', "back\\slash", "caf\u00e9 \u00fc", "a,b"]


@needs_haproxy
def test_router_errors_are_the_json_error_body_with_the_request_id_escaped(tmp_path):
    """413 from the router itself and 503 with no replica up: the service's error body, and
    the client's X-Request-Id in it as a JSON string whatever it holds."""
    with running_router(tmp_path) as router:
        url = f"{router.http}/v1/maps/demo/localize"
        r = httpx.post(url, content=b"x" * (4194304 + 1), timeout=5)
        assert r.status_code == 413
        err = error_of(413, dict(r.headers), r.text)
        assert err["code"] == "PAYLOAD_TOO_LARGE" and len(err["request_id"]) == 36  # made by the router
        for rid in TRICKY_IDS:
            for body in (b"x", b"x" * (4194304 + 1)):
                r = httpx.post(url, content=body, headers={"X-Request-Id": rid.encode()}, timeout=10)
                assert r.status_code in (413, 503)
                err = error_of(r.status_code, dict(r.headers), r.content)
                assert err["request_id"] == rid and err["code"] in ("PAYLOAD_TOO_LARGE", "UNAVAILABLE")


@needs_haproxy
def test_router_errors_after_the_request_or_before_its_body_name_it_too(tmp_path, replica):
    """A replica's garbage (502: the request's headers are gone by then) and a body that comes
    too slowly (408, raised before the frontend's rules): JSON with the escaped id."""
    slow_body = {"timeout http-request 10s": "timeout http-request 1s"}
    with running_router(tmp_path, [(replica, replica)] * 6, changes=slow_body) as router:
        rid = b'a"b'
        get = b"GET /v1/maps/garbage/x HTTP/1.1\r\nHost: x\r\nX-Request-Id: " + rid + b"\r\n\r\n"
        status, headers, body = raw(router.http_port, get)
        assert status == 502 and error_of(502, headers, body)["request_id"] == 'a"b'
        post = b"POST /v1/maps/m/localize HTTP/1.1\r\nHost: x\r\nX-Request-Id: " + rid
        status, headers, body = raw(router.http_port, post + b"\r\nContent-Length: 10\r\n\r\n12345")
        assert status == 408 and error_of(408, headers, body)["request_id"] == 'a"b'


@needs_haproxy
@pytest.mark.xfail(
    haproxy_version() < (3, 3),
    strict=True,
    reason="HAProxy 2.6's HTTP/1 layer answers a request it cannot parse, or whose headers come "
    "too slowly, with its built-in HTML: src/mux_h1.c h1_send_error ignores custom errors. "
    "3.3 (d252ec2be) uses errorfile ones there, which this config would then need",
)
def test_errors_of_haproxys_http1_layer_are_json_too(tmp_path):
    post = b"POST /v1/maps/m/localize HTTP/1.1\r\nHost: x\r\n"
    with running_router(tmp_path, changes={"timeout http-request 10s": "timeout http-request 1s"}) as router:
        bad = raw(router.http_port, post + b"Content-Length: abc\r\n\r\n")
        slow = raw(router.http_port, post)
    assert (bad[0], slow[0]) == (400, 408)
    error_of(*bad)
    error_of(*slow)


def _router_pod(rendered: list[dict[str, Any]]) -> dict[str, Any]:
    return one(rendered, "Deployment", "soar-router")["spec"]["template"]["spec"]


def test_the_pods_grace_covers_the_soft_stop(rendered):
    """preStop: leave the endpoints, SIGUSR1, wait for HAProxy; hard-stop-after bounds that,
    and the grace period covers both with room for HAProxy to exit."""
    pod = _router_pod(rendered)
    hook = " ".join(pod["containers"][0]["lifecycle"]["preStop"]["exec"]["command"])
    assert "kill -USR1" in hook and "$SOAR_ROUTER_PIDFILE" in hook
    delay = int(re.search(r"sleep (\d+);", hook).group(1))
    hard = int(re.search(r"^\s+hard-stop-after (\d+)s$", CFG, re.M).group(1))
    assert pod["terminationGracePeriodSeconds"] >= delay + hard + 5


@needs_haproxy
def test_the_pods_stop_lets_calls_in_flight_finish(tmp_path, replica, rendered):
    """The router's container command and its preStop hook, as the kubelet runs them before
    SIGTERM: a call in flight at SIGUSR1 is answered, one that outlasts hard-stop-after is cut
    then, no new connection is taken meanwhile, and HAProxy has exited when the hook ends."""
    container = _router_pod(rendered)["containers"][0]
    command = container["command"][: container["command"].index("-f")]
    hook = container["lifecycle"]["preStop"]["exec"]["command"]
    hook = [part.replace("sleep 5;", "sleep 1;") for part in hook]  # a shorter wait for endpoints
    changes = {"hard-stop-after 25s": "hard-stop-after 3s"}
    with running_router(tmp_path, [(replica, replica)] * 6, changes=changes, command=command) as router:
        answers: dict[str, Any] = {}

        def call(name: str, seconds: float) -> None:
            try:
                answers[name] = httpx.get(f"{router.http}/v1/maps/slow/{seconds}", timeout=30).status_code
            except httpx.HTTPError as exc:
                answers[name] = type(exc).__name__
            answers[name + "_s"] = time.monotonic() - t0

        t0 = time.monotonic()
        calls = [threading.Thread(target=call, args=a) for a in (("short", 2.5), ("long", 60))]
        for t in calls:
            t.start()
        time.sleep(0.3)
        stop = subprocess.Popen(hook, env=router.env)
        time.sleep(1.5)  # SIGUSR1 went at about 1.3 s
        with pytest.raises(httpx.ConnectError):
            httpx.get(f"{router.http}/v1/maps/slow/0", timeout=2)
        # HAProxy exits by itself before the hook ends, so the kubelet's SIGTERM finds nobody.
        # It is reaped here as a container's PID 1 would vanish, and the hook's kill -0 fails.
        assert router.proc.wait(15) == 0
        assert stop.wait(5) == 0
        t_hook = time.monotonic() - t0
        for t in calls:
            t.join(30)
    assert answers["short"] == 200, answers
    assert answers["long"] != 200 and 4.0 < answers["long_s"] < 6.5, answers  # cut at hard-stop-after
    assert t_hook < 7.0, answers


def _states(router: Any) -> dict[str, str]:
    lines = router.command("show stat").splitlines()
    head = lines[0].lstrip("# ").split(",")
    rows = [dict(zip(head, line.split(","), strict=False)) for line in lines[1:] if line]
    return {r["svname"]: r["status"] for r in rows if r["pxname"] == "soar_http" and r["svname"][:1] == "r"}


@needs_haproxy
def test_a_stream_through_the_router_survives_its_replica(tmp_path):
    """The replica serving a LocalizeStream dies mid-way (its links cut and refused, as after
    kill -9): the router resets the stream (CANCELLED, RST_STREAM), and the client, with its
    default options, resumes it through the router on the other replica; every scan answered
    once, in order."""
    from support.maps import make_tiny_map
    from support.service import running_service, synthetic_points

    from soar_client import Client
    from soar_client.proto import localization_pb2 as pb
    from soar_client.testing import LinkProxy

    def port(target: str) -> int:
        return int(target.rsplit(":", 1)[1])

    store = tmp_path / "store"
    make_tiny_map(store, "tiny")
    opts = {"preload": ["tiny"], "stream_concurrency": 1}  # one scan at a time: answers in order
    with contextlib.ExitStack() as stack:
        links = {}  # slot name -> (REST link, gRPC link)
        for name in ("r1", "r2"):
            svc = stack.enter_context(running_service(store, **opts))
            links[name] = (
                stack.enter_context(LinkProxy(port(svc.http_url))),
                stack.enter_context(LinkProxy(port(svc.grpc_target))),
            )
        slots = [(rest.target, rpc.target) for rest, rpc in links.values()]
        router = stack.enter_context(running_router(tmp_path, slots))
        client = stack.enter_context(Client(router.grpc, timeout=30))
        deadline = time.monotonic() + 20
        while _states(router) != {"r1": "UP", "r2": "UP", **{f"r{n}": "DOWN" for n in range(3, 7)}}:
            assert time.monotonic() < deadline, _states(router)
            time.sleep(0.2)
        get_map = client._stub.GetMap.with_call  # its metadata name the replica
        _, call = get_map(pb.GetMapRequest(map_id="tiny"), metadata=client._routed("tiny"))
        owner = links[dict(call.initial_metadata())["x-soar-replica"]]
        ids = [f"s{i}" for i in range(8)]
        scans = [(r, synthetic_points(2000, i)) for i, r in enumerate(ids)]
        items = []
        for it in client.localize_stream("tiny", scans):
            items.append(it)
            if len(items) == 3:
                for link in owner:
                    link.down()
    assert [it.request_id for it in items] == ids
    assert all(it.ok for it in items), [str(it.error) for it in items if not it.ok]
