"""The fleet view (/ui): the ring buffer of recent fixes, its JSON over a real service fed by
REST, gRPC and a gRPC stream, and the page itself in headless Chromium watching a fix arrive.

The browser is driven through the DevTools protocol over ``--remote-debugging-pipe`` (JSON
messages ended by NUL on fds 3 and 4), so no websocket library is needed. The screenshot goes
to ``$SOAR_FLEET_SCREENSHOT`` when set, else the test's tmp dir; its path is printed."""

from __future__ import annotations

import base64
import contextlib
import fcntl
import json
import os
import select
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import grpc
import httpx
import numpy as np
import pytest
from support.service import running_service

from soar.assets import demo_scans_dir, maps_store_dir
from soar.data.sequence import open_sequence
from soar_client import codec
from soar_client.proto import localization_pb2 as pb
from soar_client.proto import localization_pb2_grpc as pb_grpc
from soar_service.fleet import FleetRecorder
from soar_service.routers.ui import png_bytes, surface_layers, top_view

TOKEN = "fleet-admin-s3cret"
STREAMED = ("json-stream-1", "json-stream-2")  # two scans of one stream
CHROMIUM_FLAGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-dev-shm-usage",
    "--no-first-run",
    "--disable-extensions",
    "--remote-debugging-pipe",
    "--window-size=1280,900",
]
# The demo card's newest dot: its fix's request id and the RGBA of the canvas at its centre.
NEWEST_DOT = """(() => {
    const c = fleet.demo.canvas, d = fleet.demo.dots.at(-1);
    const px = c.getContext("2d").getImageData(Math.floor(d.x), Math.floor(d.y), 1, 1).data;
    return [d.fix.request_id, ...px]; })()"""
CHROMIUM = next(filter(None, map(shutil.which, ("chromium", "chromium-browser", "google-chrome"))), None)


@pytest.fixture(scope="module")
def service() -> Iterator[Any]:
    with running_service(maps_store_dir(), preload=["demo"], admin_token=TOKEN) as svc:
        assert svc.registry.wait_ready(60)
        yield svc


@pytest.fixture(scope="module")
def payloads() -> list[bytes]:
    return [codec.encode(frame.points) for frame in list(open_sequence(demo_scans_dir()))[:3]]


def _rest_localize(svc: Any, payload: bytes, rid: str) -> dict[str, Any]:
    headers = {"Content-Type": "application/x-soar-scan", "X-Request-Id": rid}
    resp = httpx.post(f"{svc.http_url}/v1/maps/demo/localize", content=payload, headers=headers, timeout=60)
    assert resp.status_code == 200, resp.text
    return resp.json()


def _call(map_id: str, rid: str, transport: str = "rest", track: object = None) -> SimpleNamespace:
    return SimpleNamespace(transport=transport, map_id=map_id, request_id=rid, track=track)


def _outcome(status: str = "localized") -> SimpleNamespace:
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 2.0, 3.0]
    return SimpleNamespace(success=True, pose=pose, status=status, confidence=0.9, mode="global")


def test_ring_buffer_is_bounded_per_map_and_thread_safe() -> None:
    rec = FleetRecorder(per_map=50, max_maps=3)
    track = threading.Event()  # any object a weak reference can hold, as a stream's StreamTrack

    def feed(n: int) -> None:
        for i in range(200):
            rec.record(_call("a", f"{n}-{i}"), "OK", _outcome(), 1.0)

    threads = [threading.Thread(target=feed, args=(n,)) for n in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    fixes = rec.snapshot()["a"]
    assert len(fixes) == 50 and [f["seq"] for f in fixes] == sorted(f["seq"] for f in fixes)
    assert fixes[-1]["seq"] == 800 and fixes[-1]["xyz"] == [1.0, 2.0, 3.0]
    assert fixes[-1]["status"] == "LOCALIZED" and fixes[-1]["client"] == f"rest:{fixes[-1]['request_id']}"
    stream = _call("b", "s1", "grpc-stream", track)
    rec.record(stream, "OK", _outcome("uncertain"), 2.0)
    rec.record(stream, "DEADLINE_EXCEEDED", None, 3.0)
    b = rec.snapshot()["b"]
    assert [f["client"] for f in b] == ["stream-1", "stream-1"]  # one stream, one client
    assert b[1]["status"] == "DEADLINE_EXCEEDED" and b[1]["xyz"] is None and b[1]["confidence"] is None
    for m in ("c", "d"):  # a fourth map drops the least recently fixed one
        rec.record(_call(m, "x", "grpc"), "OK", _outcome(), 1.0)
    rec.record(_call("../bad id", "y"), "INVALID_ARGUMENT", None, 0.1)  # not a map id: not kept
    assert sorted(rec.snapshot()) == ["b", "c", "d"]


def test_png_is_well_formed() -> None:
    data = png_bytes(np.zeros((3, 5, 4), np.uint8))
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    assert int.from_bytes(data[16:20], "big") == 5 and int.from_bytes(data[20:24], "big") == 3


def test_a_tiled_map_is_drawn_from_every_tile_without_loading_one(tmp_path: Path) -> None:
    from test_tiles import _demo, _write  # two tiles, each a copy of the demo map

    tiled = _write(tmp_path / "store")
    assert len(surface_layers(tiled)) == 2
    whole, one = top_view(tiled), top_view(_demo())
    assert whole is not None and one is not None and whole["extent"] == pytest.approx(one["extent"])


def test_fixes_of_rest_grpc_and_streams_appear_in_the_json(service: Any, payloads: list[bytes]) -> None:
    _rest_localize(service, payloads[0], "json-rest-1")
    with grpc.insecure_channel(service.grpc_target) as channel:
        stub = pb_grpc.LocalizationServiceStub(channel)
        scan = pb.Scan(payload=payloads[1])
        stub.Localize(pb.LocalizeRequest(map_id="demo", request_id="json-grpc-1", scan=scan), timeout=60)
        reqs = [pb.LocalizeStreamRequest(map_id="demo", request_id=rid, scan=scan) for rid in STREAMED]
        assert len(list(stub.LocalizeStream(iter(reqs), timeout=60))) == 2
    http = httpx.Client(base_url=service.http_url, timeout=30)
    fixes = {f["request_id"]: f for f in http.get("/ui/fixes").json()["maps"]["demo"]}
    assert fixes["json-rest-1"]["transport"] == "rest" and fixes["json-rest-1"]["status"] == "LOCALIZED"
    assert fixes["json-grpc-1"]["transport"] == "grpc"
    assert fixes["json-grpc-1"]["client"] == "grpc:json-grpc-1"
    streamed = [fixes[rid] for rid in STREAMED]
    assert streamed[0]["client"] == streamed[1]["client"] and streamed[0]["client"].startswith("stream-")
    f = fixes["json-rest-1"]
    assert 0 <= f["confidence"] <= 1 and f["latency_ms"] > 0 and f["mode"] and len(f["xyz"]) == 3
    maps = http.get("/ui/maps").json()["maps"]
    assert [m["map_id"] for m in maps] == ["demo"] and maps[0]["loaded"]
    top = http.get("/ui/maps/demo/top").json()
    x0, y0, x1, y1 = top["extent"]
    assert x0 < f["xyz"][0] < x1 and y0 < f["xyz"][1] < y1
    assert base64.b64decode(top["png"])[:4] == b"\x89PNG"
    assert http.get("/ui/maps/nope/top").status_code == 404
    bodies = [http.get(p).text for p in ("/ui", "/ui/maps", "/ui/fixes", "/ui/maps/demo/top")]
    assert all(TOKEN not in b and '"points"' not in b for b in bodies)  # no secret, no scan
    assert "/ui" not in http.get("/openapi.json").json()["paths"]


class DevTools:
    """Chromium headless, driven over --remote-debugging-pipe: commands to its fd 3, answers
    and events from its fd 4, each a JSON message ended by NUL."""

    def __init__(self, exe: str, profile: Path) -> None:
        to_chrome, self._out = os.pipe()
        self._in, from_chrome = os.pipe()
        # The child's fds 3 and 4, set by bash: moved above 9 first so no dup clobbers another.
        r, w = (fcntl.fcntl(fd, fcntl.F_DUPFD, 10) for fd in (to_chrome, from_chrome))
        for fd in (to_chrome, from_chrome):
            os.close(fd)
        args = [*CHROMIUM_FLAGS, f"--user-data-dir={profile}", "about:blank"]
        self.proc = subprocess.Popen(
            ["bash", "-c", f'exec "$0" "$@" 3<&{r} 4>&{w} {r}<&- {w}>&-', exe, *args],
            pass_fds=(r, w),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        os.close(r)
        os.close(w)
        self._buf, self._id = b"", 0

    def send(self, method: str, session: str | None = None, timeout: float = 10, **params: Any) -> Any:
        self._id += 1
        msg: dict[str, Any] = {"id": self._id, "method": method, "params": params}
        if session:
            msg["sessionId"] = session
        os.write(self._out, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            while b"\0" in self._buf:
                raw, self._buf = self._buf.split(b"\0", 1)
                answer = json.loads(raw)
                if answer.get("id") == self._id:
                    assert "error" not in answer, answer
                    return answer["result"]
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._in], [], [], left)[0]:
                raise TimeoutError(f"no answer to {method}")
            chunk = os.read(self._in, 1 << 20)
            if not chunk:
                raise RuntimeError("chromium closed its DevTools pipe")
            self._buf += chunk

    def evaluate(self, session: str, expression: str) -> Any:
        answer = self.send("Runtime.evaluate", session, expression=expression, returnByValue=True)
        return answer["result"].get("value")

    def wait_for(self, session: str, expression: str, timeout: float = 10) -> Any:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = self.evaluate(session, expression)
            if value:
                return value
            time.sleep(0.1)
        raise AssertionError(f"page never showed {expression}")

    def close(self) -> None:
        with contextlib.suppress(OSError, TimeoutError, RuntimeError, AssertionError):
            self.send("Browser.close", timeout=3)
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self._in)
        os.close(self._out)


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium binary (apt-get install chromium): no browser test")
def test_page_shows_a_fix_sent_after_it_loaded(service: Any, payloads: list[bytes], tmp_path: Path) -> None:
    assert CHROMIUM is not None
    started = time.monotonic()
    browser = DevTools(CHROMIUM, tmp_path / "profile")
    try:
        target = browser.send("Target.createTarget", url=f"{service.http_url}/ui", timeout=15)["targetId"]
        session = browser.send("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        # Loaded: the map's card with its top view drawn, and the page polling.
        browser.wait_for(session, "document.querySelector('[data-map=demo] canvas')?.width > 0 && "
                                  "Number(document.body.dataset.polls) >= 1")  # fmt: skip
        rid = f"browser-{time.time_ns()}"
        assert browser.evaluate(session, f"document.body.textContent.includes('{rid}')") is False
        answer = _rest_localize(service, payloads[2], rid)
        row = f"document.querySelector('#fixes tr[data-request=\"{rid}\"]')"
        status = browser.wait_for(session, f"{row}?.dataset.status", timeout=5)
        assert status == answer["status"].upper() == "LOCALIZED"
        cells = browser.evaluate(session, f"[...{row}.children].map(td => td.textContent)")
        assert "demo" in cells and f"rest:{rid}" in cells and answer["mode"] in cells
        # The fix's dot is drawn: its pixel on the canvas is the LOCALIZED green.
        pixel = browser.evaluate(session, NEWEST_DOT)
        assert pixel[:4] == [rid, 0x2E, 0xCC, 0x71], pixel
        assert TOKEN not in browser.evaluate(session, "document.documentElement.outerHTML")
        shot = browser.send("Page.captureScreenshot", session, format="png")["data"]
    finally:
        browser.close()
    out = Path(os.environ.get("SOAR_FLEET_SCREENSHOT") or tmp_path / "fleet_view.png")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(base64.b64decode(shot))
    print(f"fleet view screenshot: {out}")
    assert time.monotonic() - started < 20
