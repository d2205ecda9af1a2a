"""`make demo`: serve the bundled demo map, localize the bundled scans over gRPC and REST, stop.

Starts `soar serve` as a real process on free loopback ports, waits for /readyz, sends each
bundled held-out scan once through the Python client (gRPC) and once through curl (REST,
the codec payload), prints the errors against ground truth, latency and payload sizes,
then stops the server with SIGTERM (graceful drain) and checks that it exited cleanly.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_ready(url: str, proc: subprocess.Popen, timeout: float = 180.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited early with code {proc.returncode}")
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            pass
        time.sleep(0.3)
    raise RuntimeError(f"the server was not ready within {timeout:.0f} s")


def _gravity_query(frame) -> str:
    """The IMU's gravity as the REST query parameters curl sends."""
    if frame.gravity is None:
        return ""
    g = ",".join(f"{v:.6f}" for v in frame.gravity)
    return f"?gravity={g}&gravity_sigma_deg={frame.gravity_sigma_deg:g}"


def _start_server(grpc_port: int, http_port: int, log_path: Path) -> subprocess.Popen:
    """`soar serve` as a real process on the bundled map store, its output in ``log_path``."""
    env = dict(os.environ, SOAR_LOG_FORMAT="text")
    cmd = [
        sys.executable,
        "-m",
        "soar.cli",
        "serve",
        "--grpc-port",
        str(grpc_port),
        "--http-port",
        str(http_port),
    ]
    with open(log_path, "w") as log:
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)


def _via_grpc(client, map_id: str, frame) -> tuple[np.ndarray, bool, float, float, float, int, str]:
    """(pose, success, inlier ratio, confidence, latency ms, bytes sent, gravity source) via the client."""
    # The drone's IMU gives gravity (roll and pitch); the bundled scans carry it in imu.txt.
    gravity = None if frame.gravity is None else [float(g) for g in frame.gravity]
    res = client.localize(map_id, frame.points, gravity=gravity, gravity_sigma_deg=frame.gravity_sigma_deg)
    return (
        res.pose,
        res.success,
        res.inlier_ratio,
        res.confidence,
        res.latency_ms,
        res.bytes_sent,
        str(getattr(res, "gravity_source", "")),
    )


def _via_curl(
    http: str, map_id: str, frame, payload: Path
) -> tuple[np.ndarray, bool, float, float, float, int, str]:
    """The same through curl: the codec payload as the body, the IMU's gravity as query parameters."""
    from soar_client import encode

    payload.write_bytes(encode(frame.points))
    t_start = time.perf_counter()
    cmd = ["curl", "-sS", "--fail-with-body", "-X", "POST", "-H", "Content-Type: application/x-soar-scan"]
    cmd += ["--data-binary", f"@{payload}", f"{http}/v1/maps/{map_id}/localize{_gravity_query(frame)}"]
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    latency = (time.perf_counter() - t_start) * 1e3
    if out.returncode != 0:
        raise RuntimeError(f"curl failed: {out.stdout or out.stderr}")
    body = json.loads(out.stdout)
    est = np.asarray(body["pose"]["matrix"], dtype=np.float64).reshape(4, 4)
    return (
        est,
        body["success"],
        body["inlier_ratio"],
        body["confidence"],
        latency,
        payload.stat().st_size,
        str(body.get("gravity_source", "")),
    )


def _stop(proc: subprocess.Popen) -> int:
    """SIGTERM (graceful drain), then the exit code; killed after 30 s."""
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def main() -> None:
    from rich.console import Console

    from soar.assets import demo_scans_dir
    from soar.data.sequence import open_sequence

    console = Console()
    seq = open_sequence(demo_scans_dir())
    grpc_port, http_port = _free_port(), _free_port()
    http = f"http://127.0.0.1:{http_port}"
    log_path = Path(tempfile.gettempdir()) / "soar-demo-server.log"
    console.print(f"[bold]SOAR demo[/]: serving the bundled map on gRPC :{grpc_port}, REST :{http_port}")
    console.print(f"server log: {log_path}")
    proc = _start_server(grpc_port, http_port, log_path)
    try:
        t0 = time.perf_counter()
        _wait_ready(f"{http}/readyz", proc)
        console.print(f"ready in {time.perf_counter() - t0:.1f} s")
        table, rows = _localize_scans(seq, grpc_port, http)
        console.print(table)
        _print_summary(console, seq, rows)
    finally:
        code = _stop(proc)
        console.print(f"server stopped (exit code {code})")
    if code not in (0, -signal.SIGTERM):
        sys.exit(f"the server did not stop cleanly (exit code {code}); see {log_path}")


def _localize_scans(seq: Any, grpc_port: int, http: str) -> tuple[Any, list[tuple[str, float, float, bool]]]:
    """Every bundled scan once over gRPC (the client) and once over REST (curl): the table of
    answers, and (via, translation error, rotation error, success) per answer."""
    from rich.table import Table

    from soar.assets import DEMO_MAP_ID
    from soar_client import Client

    table = Table(title=f"{len(seq)} held-out scans, map '{DEMO_MAP_ID}'")
    cols = ("scan", "via", "ok", "t err m", "r err °", "inliers", "conf", "gravity", "ms", "bytes")
    for col in cols:
        table.add_column(col, justify="right")
    rows = []
    with Client(f"127.0.0.1:{grpc_port}", timeout=30.0) as client, tempfile.TemporaryDirectory() as tmp:
        for i in range(len(seq)):
            frame = seq[i]
            for via, name in (("grpc", "gRPC"), ("rest", "curl")):
                if via == "grpc":
                    answer = _via_grpc(client, DEMO_MAP_ID, frame)
                else:
                    answer = _via_curl(http, DEMO_MAP_ID, frame, Path(tmp) / f"{i:06d}.soar")
                t, r = _add_row(table, i, name, frame, answer)
                rows.append((via, t, r, answer[1]))
    return table, rows


def _add_row(
    table: Any, i: int, name: str, frame: Any, answer: tuple[np.ndarray, bool, float, float, float, int, str]
) -> tuple[float, float]:
    """One answer's row (``_via_grpc`` / ``_via_curl``); its translation and rotation errors."""
    from soar.metrics import rotation_error, translation_error

    pose, ok, ratio, conf, ms, size, source = answer
    t, r = float(translation_error(frame.pose, pose)), float(rotation_error(frame.pose, pose))
    table.add_row(
        str(i),
        name,
        "yes" if ok else "no",
        f"{t:.2f}",
        f"{r:.2f}",
        f"{ratio:.0%}",
        f"{conf:.2f}",
        {"request": "IMU"}.get(source, source),
        f"{ms:.0f}",
        str(size),
    )
    return t, r


def _print_summary(console: Any, seq: Any, rows: list[tuple[str, float, float, bool]]) -> None:
    """Per route the success rate (5 m, 5 degrees) and median errors; the raw scans' size."""
    raw = sum(seq[i].points.nbytes for i in range(len(seq))) / len(seq)
    for via in ("grpc", "rest"):
        sel = [row for row in rows if row[0] == via]
        ok = [row[1] <= 5.0 and row[2] <= 5.0 for row in sel]
        console.print(
            f"{via}: SR(5 m, 5 deg) {np.mean(ok):.0%}, median error "
            f"{np.median([row[1] for row in sel]):.2f} m / {np.median([row[2] for row in sel]):.2f} deg"
        )
    console.print(f"raw float32 scan: {raw / 1024:.0f} KiB on average")


if __name__ == "__main__":
    main()
