"""Readers of the deployment files shared by the tests (a module of its own, not conftest,
so that `import` finds it whatever other conftest files exist)."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def render_kustomization() -> list[dict[str, Any]]:
    """`kubectl kustomize deploy/` when kubectl is installed; otherwise the resources the
    kustomization lists plus its generated ConfigMap, which is all this one uses."""
    if shutil.which("kubectl"):
        out = subprocess.run(
            ["kubectl", "kustomize", str(DEPLOY)], check=True, capture_output=True, text=True
        ).stdout
        return [d for d in yaml.safe_load_all(out) if d]
    kust = yaml.safe_load((DEPLOY / "kustomization.yaml").read_text())
    docs = [d for f in kust["resources"] for d in yaml.safe_load_all((DEPLOY / f).read_text()) if d]
    for gen in kust.get("configMapGenerator", []):
        data = {Path(f).name: (DEPLOY / f).read_text() for f in gen["files"]}
        docs.append(
            {"apiVersion": "v1", "kind": "ConfigMap", "metadata": {"name": gen["name"]}, "data": data}
        )
    return docs


def one(docs: list[dict[str, Any]], kind: str, name: str) -> dict[str, Any]:
    found = [d for d in docs if d["kind"] == kind and d["metadata"]["name"] == name]
    assert len(found) == 1, f"{kind}/{name}: {len(found)} found"
    return found[0]


# ---- the router (deploy/haproxy.cfg) run by the real HAProxy on loopback ---------------------

HAPROXY = shutil.which("haproxy")
# The loopback ports are deploy/smoke/fleet.py's (a directory of scripts, not a package).
sys.path.insert(0, str(DEPLOY / "smoke"))
from fleet import LOOPBACK, free_port  # noqa: E402


def haproxy_version() -> tuple[int, ...]:
    if HAPROXY is None:
        return (0, 0)
    out = subprocess.run([HAPROXY, "-v"], capture_output=True, text=True).stdout
    m = re.search(r"version (\d+)\.(\d+)", out)
    return (int(m.group(1)), int(m.group(2))) if m else (0, 0)


@dataclass
class Router:
    proc: subprocess.Popen[bytes]
    env: dict[str, str]
    http_port: int
    grpc_port: int

    @property
    def http(self) -> str:
        return f"http://{LOOPBACK}:{self.http_port}"

    @property
    def grpc(self) -> str:
        return f"{LOOPBACK}:{self.grpc_port}"

    def command(self, line: str) -> str:
        """A line to the stats socket (``show stat``), its answer."""
        with socket.socket(socket.AF_UNIX) as s:
            s.settimeout(5)
            s.connect(self.env["SOAR_ROUTER_STATS_SOCKET"])
            s.sendall(line.encode() + b"\n")
            return b"".join(iter(lambda: s.recv(65536), b"")).decode()


@contextmanager
def running_router(
    work: Path,
    replicas: Sequence[tuple[str, str]] = (),
    *,
    changes: dict[str, str] | None = None,
    command: Sequence[str] = ("haproxy", "-db"),
) -> Iterator[Router]:
    """HAProxy on deploy/haproxy.cfg with loopback binds: slot n is ``replicas[n - 1]`` (its
    REST and gRPC host:port), the other slots a closed port. ``changes`` replace text in a
    copy of the config (each text must be there); ``command`` is HAProxy's, without -f."""
    cfg = (DEPLOY / "haproxy.cfg").read_text()
    for old, new in (changes or {}).items():
        assert old in cfg, f"haproxy.cfg has no {old!r}"
        cfg = cfg.replace(old, new)
    # The hops' abstract sockets are one per host: names of this run's own, so that another
    # router on the machine (deploy/smoke.sh, a parallel test) cannot hold them.
    cfg = cfg.replace("abns@soar-r", f"abns@soar-{os.getpid()}-{free_port()}-r")
    path = work / "haproxy.cfg"
    path.write_text(cfg)
    http, grpc = free_port(), free_port()
    env = dict(
        os.environ,
        SOAR_ROUTER_STATS_SOCKET=str(work / "haproxy.sock"),
        SOAR_ROUTER_PIDFILE=str(work / "haproxy.pid"),
        SOAR_ROUTER_HEALTH_BIND=f"{LOOPBACK}:{free_port()}",
        SOAR_ROUTER_HTTP_BIND=f"{LOOPBACK}:{http}",
        SOAR_ROUTER_GRPC_BIND=f"{LOOPBACK}:{grpc}",
    )
    closed = f"{LOOPBACK}:{free_port()}"
    for n in range(1, 7):
        rest, rpc = replicas[n - 1] if n <= len(replicas) else (closed, closed)
        env[f"SOAR_R{n}_HTTP"], env[f"SOAR_R{n}_GRPC"] = rest, rpc
    proc = subprocess.Popen([*command, "-f", str(path)], env=env, stdout=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 10
        while True:
            assert proc.poll() is None, "haproxy exited"
            with contextlib.suppress(OSError), socket.create_connection((LOOPBACK, http), timeout=1):
                break
            assert time.monotonic() < deadline, "haproxy did not listen"
            time.sleep(0.05)
        yield Router(proc, env, http, grpc)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)
