"""Defects found from outside, each pinned by a test that failed before its fix: a broken
preloaded map, server paths in public errors, min_points after voxel reduction, and a
garbage model whose checksum matches its manifest."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from support import maps as testing
from support.service import corrupt_copy, running_service

from soar.mappkg import sha256_file
from soar_client.codec import encode

BINARY = {"Content-Type": "application/x-soar-scan"}


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    store = tmp_path_factory.mktemp("store")
    good = Path(testing.make_tiny_map(store, "tiny"))
    corrupt_copy(good, store, "broken")
    _garbage_copy(good, store, "garbage")
    return store


def _garbage_copy(version_dir: Path, store: Path, map_id: str) -> Path:
    """A package whose model.onnx is garbage with its sha256 written into the manifest."""
    dest = store / map_id / version_dir.name
    shutil.copytree(version_dir, dest)
    (dest / "model.onnx").write_bytes(np.random.default_rng(0).bytes(4096))
    manifest = json.loads((dest / "manifest.json").read_text())
    manifest["map_id"] = map_id
    manifest["model"]["sha256"] = sha256_file(dest / "model.onnx")
    manifest["model"]["bytes"] = 4096
    (dest / "manifest.json").write_text(json.dumps(manifest))
    return dest


def _health(target: str, name: str) -> int:
    with grpc.insecure_channel(target) as ch:
        req = health_pb2.HealthCheckRequest(service=name)
        return health_pb2_grpc.HealthStub(ch).Check(req, timeout=10).status


def test_a_broken_preloaded_map_does_not_keep_the_replica_unready(store: Path) -> None:
    with running_service(store, preload=["tiny", "broken"]) as svc:
        assert svc.registry.wait_ready(60)  # was False forever: /readyz stayed 503
        r = httpx.get(f"{svc.http_url}/readyz", timeout=5)
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["loaded_maps"] == ["tiny"] and "checksum" in body["failed_maps"]["broken"]
        serving = health_pb2.HealthCheckResponse.SERVING
        assert _health(svc.grpc_target, "") == serving
        assert _health(svc.grpc_target, "soar.map.broken") == health_pb2.HealthCheckResponse.NOT_SERVING


def test_public_errors_name_no_server_paths(store: Path) -> None:
    with running_service(store, preload=["broken"]) as svc:
        assert svc.registry.wait_ready(60)
        text = httpx.get(f"{svc.http_url}/v1/maps", timeout=10).text
        assert "checksum" in text
        assert str(store) not in text and str(store.resolve()) not in text
        r = httpx.post(f"{svc.http_url}/v1/maps/broken/localize", content=b"x", headers=BINARY, timeout=10)
        assert str(store) not in r.text


def test_min_points_counts_the_voxels_and_says_so(store: Path) -> None:
    with running_service(store, preload=["tiny"], max_points=500_000) as svc:
        assert svc.registry.wait_ready(60)
        same = np.tile(np.array([[3.0, 4.0, -40.0]], np.float32), (400_000, 1))
        r = httpx.post(
            f"{svc.http_url}/v1/maps/tiny/localize",
            content=encode(same),
            headers=BINARY,
            timeout=60,
        )
        assert r.status_code == 400, r.text
        message = r.json()["error"]["message"]
        # Was "the scan has 1 points; this map needs at least 50" for 400,000 points sent.
        assert "400000 points" in message and "1 voxel" in message and "at least 50" in message


def test_a_garbage_model_with_a_matching_checksum_is_not_serving_at_discovery(store: Path) -> None:
    with running_service(store) as svc:
        # Not loaded yet: was SERVING until the first request failed.
        assert _health(svc.grpc_target, "soar.map.garbage") == health_pb2.HealthCheckResponse.NOT_SERVING
        info = httpx.get(f"{svc.http_url}/v1/maps/garbage", timeout=10).json()
        assert "onnxruntime cannot load" in info["error"]
        assert _health(svc.grpc_target, "soar.map.tiny") == health_pb2.HealthCheckResponse.SERVING


@pytest.mark.slow
def test_the_process_exits_right_after_it_logs_stopped(store: Path) -> None:
    """With a client's idle stream open at SIGTERM, `soar serve` took 2-7 s after "stopped"
    to exit (interpreter teardown waiting on gRPC core and thread pools)."""
    import os
    import signal
    import socket
    import subprocess
    import sys
    import time

    import grpc

    from soar_client.proto import localization_pb2_grpc as pb_grpc

    def free() -> int:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    gport, hport = free(), free()
    env = dict(os.environ, SOAR_DRAIN_DELAY_S="0.5", SOAR_SHUTDOWN_GRACE_S="10", SOAR_MAP_STORE=str(store))
    cmd = [sys.executable, "-m", "soar.cli", "serve", "--grpc-port", str(gport), "--http-port", str(hport)]
    proc = subprocess.Popen(
        [*cmd, "--log-format", "text"], env=env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True
    )
    try:
        for _ in range(300):
            try:
                if httpx.get(f"http://127.0.0.1:{hport}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.2)
        with grpc.insecure_channel(f"127.0.0.1:{gport}") as ch:
            idle = pb_grpc.LocalizationServiceStub(ch).LocalizeStream(iter(lambda: time.sleep(60), 1))
            time.sleep(1.0)
            proc.send_signal(signal.SIGTERM)
            stopped = None
            assert proc.stderr is not None
            for line in proc.stderr:
                if "stopped" in line:
                    stopped = time.monotonic()
                    break
            assert stopped is not None
            proc.wait(30)
            gap = time.monotonic() - stopped
            idle.cancel()
        assert proc.returncode == 0 and gap < 1.5, gap
    finally:
        if proc.poll() is None:
            proc.kill()
