"""A small fleet on loopback: map stores, three `soar serve` replicas and the HAProxy router
running deploy/haproxy.cfg unchanged. Everything started here is stopped by `Fleet.stop()`.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

DEPLOY = Path(__file__).resolve().parents[1]
DEMO_MAPS = DEPLOY.parent / "model" / "soar" / "assets" / "maps" / "demo"
SLOTS = 6  # server slots in deploy/haproxy.cfg
LOOPBACK = "127.0.0.1"


def free_port() -> int:
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


def demo_version() -> Path:
    return sorted(p for p in DEMO_MAPS.iterdir() if (p / "manifest.json").exists())[-1]


def add_map(store: Path, map_id: str, corrupt: bool = False) -> None:
    """The demo map under another id: the manifest's map_id must match its directory; the
    model is linked, or copied with one byte flipped so its sha256 no longer matches. The
    package's other files (a cell map's surface layer) are linked as they are."""
    src = demo_version()
    dest = store / map_id / src.name
    dest.mkdir(parents=True)
    manifest = json.loads((src / "manifest.json").read_text())
    manifest["map_id"] = map_id
    (dest / "manifest.json").write_text(json.dumps(manifest))
    if corrupt:
        data = bytearray((src / "model.onnx").read_bytes())
        data[len(data) // 2] ^= 0xFF
        (dest / "model.onnx").write_bytes(bytes(data))
    else:
        (dest / "model.onnx").symlink_to(src / "model.onnx")
    for name in manifest.get("files", {}):
        (dest / name).symlink_to(src / name)


class Replica:
    def __init__(self, name: str, store: Path, logs: Path) -> None:
        self.name, self.store = name, store
        self.http_port, self.grpc_port = free_port(), free_port()
        self.log = logs / f"{name}.log"
        self.proc: subprocess.Popen[bytes] | None = None
        # One worker each and a small budget: three replicas share two cores with the tests.
        self.pool_size, self.queue_size, self.memory_budget_mb = 1, 4, 64

    @property
    def http(self) -> str:
        return f"{LOOPBACK}:{self.http_port}"

    @property
    def grpc(self) -> str:
        return f"{LOOPBACK}:{self.grpc_port}"

    def start(self) -> None:
        soar = Path(sys.executable).with_name("soar")
        cmd = [str(soar), "serve", "--host", LOOPBACK, "--map-store", str(self.store)]
        cmd += ["--grpc-port", str(self.grpc_port), "--http-port", str(self.http_port)]
        cmd += ["--pool-size", str(self.pool_size), "--queue-size", str(self.queue_size)]
        cmd += ["--memory-budget-mb", str(self.memory_budget_mb), "--log-format", "text"]
        env = dict(os.environ, SOAR_RELOAD_INTERVAL_S="0", SOAR_ORT_THREADS="1", SOAR_SHUTDOWN_GRACE_S="2")
        with self.log.open("wb") as out:
            self.proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)

    def wait_ready(self, timeout: float = 60.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.proc is not None and self.proc.poll() is not None:
                raise RuntimeError(f"{self.name} exited: {self.log.read_text()[-2000:]}")
            try:
                if httpx.get(f"http://{self.http}/readyz", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise TimeoutError(f"{self.name} not ready after {timeout} s")

    def kill(self) -> None:
        """SIGKILL: a replica that dies, not one that drains."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.kill()

    def metrics(self) -> str:
        return httpx.get(f"http://{self.http}/metrics", timeout=5).text


class Router:
    def __init__(self, replicas: list[Replica], work: Path) -> None:
        self.http_port, self.grpc_port, self.health_port = free_port(), free_port(), free_port()
        self.sock = work / "haproxy.sock"
        self.log = work / "haproxy.log"
        self.env = dict(
            os.environ,
            SOAR_ROUTER_HTTP_BIND=f"{LOOPBACK}:{self.http_port}",
            SOAR_ROUTER_GRPC_BIND=f"{LOOPBACK}:{self.grpc_port}",
            SOAR_ROUTER_HEALTH_BIND=f"{LOOPBACK}:{self.health_port}",
            SOAR_ROUTER_STATS_SOCKET=str(self.sock),
            SOAR_ROUTER_PIDFILE=str(work / "haproxy.pid"),
        )
        # Slots without a replica point at a closed loopback port: their checks fail.
        closed = free_port()
        for n in range(1, SLOTS + 1):
            r = replicas[n - 1] if n <= len(replicas) else None
            self.env[f"SOAR_R{n}_HTTP"] = r.http if r else f"{LOOPBACK}:{closed}"
            self.env[f"SOAR_R{n}_GRPC"] = r.grpc if r else f"{LOOPBACK}:{closed}"
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def http(self) -> str:
        return f"http://{LOOPBACK}:{self.http_port}"

    @property
    def grpc(self) -> str:
        return f"{LOOPBACK}:{self.grpc_port}"

    @property
    def health(self) -> str:
        return f"http://{LOOPBACK}:{self.health_port}/healthz"

    def start(self) -> None:
        cmd = ["haproxy", "-db", "-f", str(DEPLOY / "haproxy.cfg")]
        with self.log.open("wb") as out:
            self.proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=self.env)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()

    def command(self, line: str) -> str:
        with socket.socket(socket.AF_UNIX) as s:
            s.settimeout(5)
            s.connect(str(self.sock))
            s.sendall(line.encode() + b"\n")
            chunks = []
            while chunk := s.recv(65536):
                chunks.append(chunk)
        return b"".join(chunks).decode()

    def states(self, backend: str) -> dict[str, str]:
        """Server name -> UP / DOWN / MAINT ... as the router sees it."""
        lines = self.command("show stat").splitlines()
        head = lines[0].lstrip("# ").split(",")
        rows = [dict(zip(head, line.split(","), strict=False)) for line in lines[1:] if line]
        return {r["svname"]: r["status"] for r in rows if r["pxname"] == backend and r["svname"][:1] == "r"}

    def wait_states(self, want: dict[str, str], timeout: float = 20.0) -> None:
        end = time.monotonic() + timeout
        seen: dict[str, str] = {}
        while time.monotonic() < end:
            try:
                seen = self.states("soar_http")
                if all(seen.get(k, "").startswith(v) for k, v in want.items()):
                    return
            except OSError:
                pass
            time.sleep(0.2)
        raise TimeoutError(f"router servers {seen}, wanted {want}")


class Fleet:
    """Three replicas behind the router. Each replica has its own store directory of
    symlinks, so one replica can be given a broken copy of a map the others serve."""

    def __init__(self, work: Path, map_ids: list[str], broken: dict[str, list[str]], n: int = 3) -> None:
        self.work = work
        self.replicas = []
        for k in range(1, n + 1):
            store = work / f"store-r{k}"
            store.mkdir(parents=True)
            bad = set(broken.get(f"r{k}", []))
            for map_id in map_ids:
                add_map(store, map_id, corrupt=map_id in bad)
            self.replicas.append(Replica(f"r{k}", store, work))
        self.router = Router(self.replicas, work)

    def start(self) -> None:
        for r in self.replicas:
            r.start()
        for r in self.replicas:
            r.wait_ready()
        self.router.start()
        want = {f"r{k}": "UP" if k <= len(self.replicas) else "DOWN" for k in range(1, SLOTS + 1)}
        self.router.wait_states(want)

    def stop(self) -> None:
        self.router.stop()
        for r in self.replicas:
            r.stop()

    def replica(self, name: str) -> Replica:
        return next(r for r in self.replicas if r.name == name)

    def dump_logs(self, tail: int = 3000) -> None:
        for log in sorted(self.work.glob("*.log")):
            print(f"--- {log.name}", file=sys.stderr)
            print(log.read_text(errors="replace")[-tail:], file=sys.stderr)

    def remove(self) -> None:
        shutil.rmtree(self.work, ignore_errors=True)
