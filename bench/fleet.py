"""A fleet against one replica: global throughput and p99 at 16 concurrent clients, served
tracking latency with a pose prior, and Health/Check + ListMaps with 1,000 idle streams open.
Core splits (worker threads x onnxruntime threads, head micro-batching on/off, one process
or two sharing the cores) are measured side by side; the best is reported as the replica's.
Writes bench/results/fleet.json.

    .venv/bin/python bench/fleet.py                       # bundled demo map and scans
    .venv/bin/python bench/fleet.py --seconds 20 --splits 2x1,1x2,2x1-nobatch,2*1x1

The load generator runs on the same machine (its own CPU use is reported beside the figures:
on a 2-core machine it takes cores from the replica). Takes: about 1 minute per split with the
defaults, plus 1 minute for the idle streams and tracking.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import resource
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import AsyncIterator
from pathlib import Path

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from soar.assets import demo_scans_dir, maps_store_dir
from soar.data.sequence import open_sequence
from soar_client.prepare import prepare_query
from soar_client.proto import localization_pb2 as pb
from soar_client.proto import localization_pb2_grpc as pb_grpc

RESULTS = Path(__file__).resolve().parent / "results" / "fleet.json"
LOAD_BEFORE = os.getloadavg()[0]
OWN_CONNECTION = [("grpc.use_local_subchannel_pool", 1)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_s(pid: int | None = None) -> float:
    """User + system CPU seconds of a process (this one when pid is None)."""
    if pid is None:
        r = resource.getrusage(resource.RUSAGE_SELF)
        return r.ru_utime + r.ru_stime
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Replica:
    """`soar serve` as its own process on free loopback ports."""

    def __init__(self, pool: int, ort_threads: int, batch_ms: float, log: Path, **env: str) -> None:
        self.grpc_port, self.http_port = _free_port(), _free_port()
        environ = dict(
            os.environ,
            SOAR_POOL_SIZE=str(pool),
            SOAR_QUEUE_SIZE=str(4 * pool),
            SOAR_ORT_THREADS=str(ort_threads),
            SOAR_HEAD_BATCH_WAIT_MS=str(batch_ms),
            SOAR_MAX_STREAMS_PER_CONNECTION="1024",
            SOAR_DRAIN_DELAY_S="0",
            **env,
        )
        cmd = [sys.executable, "-m", "soar.cli", "serve", "--grpc-port", str(self.grpc_port)]
        cmd += ["--http-port", str(self.http_port), "--log-format", "text"]
        self.log = open(log, "w")  # noqa: SIM115 - lives as long as the process
        self.proc = subprocess.Popen(cmd, env=environ, stdout=self.log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the replica exited with {self.proc.returncode}; see {log}")
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.http_port}/readyz", timeout=2) as r:
                    if r.status == 200:
                        return
            except OSError:
                time.sleep(0.3)
        raise RuntimeError("the replica was not ready in 300 s")

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.log.close()


def _requests(
    prior_offset_m: float | None = None, heading_off_deg: float | None = None
) -> list[tuple[pb.LocalizeRequest, np.ndarray]]:
    """The bundled scans prepared as the client sends them, with their IMU gravity; with a
    pose prior `prior_offset_m` from the truth (sigma the same, at least 5 m) when given, and
    a heading `heading_off_deg` off the truth (sigma 5 degrees) when given: a stream's last fix."""
    from soar.mappkg import load_newest

    model = load_newest(maps_store_dir(), "demo")
    from soar_client.results import MapInfo

    info = MapInfo(
        "demo", model.version, (model.version,), True, True, model.voxel_size,
        float(model.sensor.get("min_range", 0)), float(model.sensor.get("max_range", 0)), "cells", 0,
    )  # fmt: skip
    seq = open_sequence(demo_scans_dir())
    out = []
    for i in range(len(seq)):
        f = seq[i]
        q = prepare_query(f.points, info)
        g = f.gravity
        req = pb.LocalizeRequest(
            map_id="demo",
            scan=pb.Scan(payload=q.payload),
            gravity=pb.Gravity(down_x=g[0], down_y=g[1], down_z=g[2], sigma_deg=f.gravity_sigma_deg),
        )
        if prior_offset_m is not None:
            t = f.pose[:3, 3]
            prior = pb.PosePrior(x=t[0] + prior_offset_m, y=t[1], z=t[2], sigma_m=max(prior_offset_m, 5.0))
            if heading_off_deg is not None:
                heading = float(np.degrees(np.arctan2(f.pose[1, 0], f.pose[0, 0])))
                prior.yaw_deg, prior.yaw_sigma_deg = heading + heading_off_deg, 5.0
            req.pose_prior.CopyFrom(prior)
        out.append((req, f.pose))
    return out


async def _load(targets: list[str], reqs: list, clients: int, seconds: float) -> dict:
    """`clients` closed-loop callers for `seconds`; a refused call waits its retry hint."""
    lat: list[float] = []
    modes: dict[int, int] = {}
    refused = errors = 0
    stop_at = time.monotonic() + seconds

    async def one(k: int) -> None:
        nonlocal refused, errors
        async with grpc.aio.insecure_channel(targets[k % len(targets)], options=OWN_CONNECTION) as ch:
            stub = pb_grpc.LocalizationServiceStub(ch)
            i = k
            while time.monotonic() < stop_at:
                req, _ = reqs[i % len(reqs)]
                i += 1
                t0 = time.perf_counter()
                try:
                    resp = await stub.Localize(req, timeout=30)
                    lat.append(1000 * (time.perf_counter() - t0))
                    modes[resp.result.mode] = modes.get(resp.result.mode, 0) + 1
                except grpc.aio.AioRpcError as err:
                    if err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED:
                        refused += 1
                        hint = dict(err.trailing_metadata() or ()).get("retry-after-ms", "50")
                        await asyncio.sleep(int(hint) / 1000)
                    else:
                        errors += 1

    await asyncio.gather(*(one(k) for k in range(clients)))
    arr = np.array(lat) if lat else np.zeros(1)
    return {
        "clients": clients,
        "seconds": seconds,
        "answered": len(lat),
        "loc_per_s": len(lat) / seconds,
        "p50_ms": float(np.percentile(arr, 50)),
        "p99_ms": float(np.percentile(arr, 99)),
        "refused": refused,
        "errors": errors,
        "tracking_share": modes.get(pb.LOCALIZATION_MODE_TRACKING, 0) / max(1, len(lat)),
    }


def measure(replica: Replica | list[Replica], reqs: list, clients: int, seconds: float) -> dict:
    """Closed-loop load on one replica, or on several processes sharing the cores (clients
    spread over them, as SO_REUSEPORT or a local balancer would)."""
    reps = replica if isinstance(replica, list) else [replica]

    def served_cpu() -> float:
        return sum(_cpu_s(r.proc.pid) for r in reps)

    cpu0, srv0, t0 = _cpu_s(), served_cpu(), time.monotonic()
    out = asyncio.run(_load([r.target for r in reps], reqs, clients, seconds))
    wall = time.monotonic() - t0
    out["load_generator_cpu_cores"] = (_cpu_s() - cpu0) / wall
    out["replica_cpu_cores"] = (served_cpu() - srv0) / wall
    # On a shared machine the replica gets what the others leave: per core it got, too.
    out["loc_per_replica_core"] = out["loc_per_s"] / max(out["replica_cpu_cores"], 1e-9)
    return out


@contextlib.asynccontextmanager
async def _streams_open(target: str, n: int) -> AsyncIterator[None]:
    """``n`` idle LocalizeStream calls over 4 connections, open on the server when the block starts."""
    channels = [grpc.aio.insecure_channel(target, options=OWN_CONNECTION) for _ in range(4)]
    calls = [pb_grpc.LocalizationServiceStub(channels[i % 4]).LocalizeStream() for i in range(n)]
    await asyncio.sleep(3.0)  # every stream open on the server (its metric says so too)
    yield
    for c in calls:
        c.cancel()
    for ch in channels:
        await ch.close()


async def _idle_streams(target: str, n: int, probes: int) -> dict:
    health_ms, list_ms = [], []
    async with _streams_open(target, n), grpc.aio.insecure_channel(target, options=OWN_CONNECTION) as probe:
        health = health_pb2_grpc.HealthStub(probe)
        stub = pb_grpc.LocalizationServiceStub(probe)
        for _ in range(probes):
            t0 = time.perf_counter()
            await health.Check(health_pb2.HealthCheckRequest(), timeout=5)
            t1 = time.perf_counter()
            await stub.ListMaps(pb.ListMapsRequest(), timeout=5)
            health_ms.append(1000 * (t1 - t0))
            list_ms.append(1000 * (time.perf_counter() - t1))
            await asyncio.sleep(0.05)
    return {
        "idle_streams": n,
        "health_p50_ms": float(np.median(health_ms)),
        "health_max_ms": float(np.max(health_ms)),
        "list_maps_p50_ms": float(np.median(list_ms)),
        "list_maps_max_ms": float(np.max(list_ms)),
    }


def _open_streams_metric(replica: Replica) -> float:
    text = urllib.request.urlopen(f"http://127.0.0.1:{replica.http_port}/metrics", timeout=5).read().decode()
    for line in text.splitlines():
        if line.startswith("soar_open_streams "):
            return float(line.split()[1])
    return float("nan")


def in_process(repeats: int = 3) -> dict:
    """MapModel.localize in this process on the bundled scans: global; tracking with a stream's
    prior (2 m and 2 degrees off, sigma 5 m and 5 degrees: registration) and with a coarse one
    (10 m off, sigma 10 m, no heading: the head's search near it); the median over scans and
    repeats (first call per scan not timed)."""
    from soar.geometry.gravity import GravityPrior
    from soar.mappkg import load_newest
    from soar.pose.tracking import PosePrior

    model = load_newest(maps_store_dir(), "demo")
    seq = open_sequence(demo_scans_dir())
    times: dict[str, list[float]] = {"global": [], "tracking": [], "tracking_coarse": []}
    modes = []
    for i in range(len(seq)):
        f = seq[i]
        g = GravityPrior(tuple(f.gravity), f.gravity_sigma_deg)
        t = f.pose[:3, 3]
        heading = float(np.degrees(np.arctan2(f.pose[1, 0], f.pose[0, 0])))
        stream = PosePrior((t[0] + 2.0, t[1], t[2]), 5.0, heading + 2.0, 5.0)
        coarse = PosePrior((t[0] + 10.0, t[1], t[2]), 10.0)  # no heading: the head's search near it
        runs = (
            ("global", {}),
            ("tracking", {"pose_prior": stream}),
            ("tracking_coarse", {"pose_prior": coarse}),
        )
        for name, kwargs in runs:
            model.localize(f.points, gravity=g, **kwargs)
            for _ in range(repeats):
                t0 = time.perf_counter()
                loc = model.localize(f.points, gravity=g, **kwargs)
                times[name].append(1000 * (time.perf_counter() - t0))
                if name == "tracking":
                    modes.append(loc.mode)
    return {
        "global_p50_ms_in_process": float(np.median(times["global"])),
        "tracking_p50_ms_in_process": float(np.median(times["tracking"])),
        "tracking_share_in_process": modes.count("tracking") / max(1, len(modes)),
        "tracking_coarse_p50_ms_in_process": float(np.median(times["tracking_coarse"])),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="load per measurement")
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument(
        "--splits",
        default="2x1,1x2,2x1-nobatch,2*1x1",
        help="[PROCESSES*]WORKERSxORT_THREADS[-nobatch], comma-separated",
    )
    ap.add_argument("--idle-streams", type=int, default=1000)
    ap.add_argument(
        "--in-process-only", action="store_true", help="only the in-process timings, added to the JSON"
    )
    args = ap.parse_args()
    if args.in_process_only:
        result = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
        result.update(in_process())
        result["command_in_process"] = "python bench/fleet.py --in-process-only"
        RESULTS.write_text(json.dumps(result, indent=2) + "\n")
        print(json.dumps({k: v for k, v in result.items() if "in_process" in k}, indent=2))
        return
    logs = Path(tempfile.mkdtemp(prefix="soar-fleet-"))
    global_reqs, tracking_reqs = _requests(None), _requests(2.0, 2.0)
    splits = []
    for spec in args.splits.split(","):
        procs, _, rest = spec.rpartition("*")  # "2*1x1": two processes of 1 worker x 1 thread
        workers, _, rest = rest.partition("x")
        ort, _, flag = rest.partition("-")
        batch_ms = 0.0 if flag == "nobatch" else 2.0
        n = int(procs or 1)
        reps = [Replica(int(workers), int(ort), batch_ms, logs / f"{spec}-{i}.log") for i in range(n)]
        try:
            row = {"split": spec, "processes": n, "workers": int(workers), "ort_threads": int(ort)}
            row["head_batch_ms"] = batch_ms
            row["global"] = measure(reps, global_reqs, args.clients, args.seconds)
            row["tracking"] = measure(reps, tracking_reqs, args.clients, args.seconds)
            print(json.dumps(row), flush=True)
            splits.append(row)
        finally:
            for rep in reps:
                rep.stop()
    best = max(splits, key=lambda r: r["global"]["loc_per_s"])
    single_process = [r for r in splits if r["processes"] == 1] or splits
    best_one = max(single_process, key=lambda r: r["global"]["loc_per_s"])
    w, o = best_one["workers"], best_one["ort_threads"]
    rep = Replica(w, o, best_one["head_batch_ms"], logs / "served.log")
    try:
        single = measure(rep, tracking_reqs, 1, args.seconds / 2)
        single_global = measure(rep, global_reqs, 1, args.seconds / 2)
        idle = asyncio.run(_idle_streams(rep.target, args.idle_streams, 20))
    finally:
        rep.stop()
    rep2 = Replica(w, o, best_one["head_batch_ms"], logs / "streams.log")
    try:

        async def held() -> float:
            async with _streams_open(rep2.target, args.idle_streams):
                return await asyncio.to_thread(_open_streams_metric, rep2)

        open_seen = asyncio.run(held())
    finally:
        rep2.stop()
    result = {
        **in_process(),
        "throughput_per_replica": best["global"]["loc_per_s"],
        "p99_ms_at_16": best["global"]["p99_ms"],
        "tracking_throughput_at_16": best["tracking"]["loc_per_s"],
        "tracking_p50_ms": single["p50_ms"],
        "global_p50_ms_one_client": single_global["p50_ms"],
        "idle_streams_tested": args.idle_streams,
        "idle_streams_seen_open": open_seen,
        "health_ms_with_idle_streams": idle["health_p50_ms"],
        "idle": idle,
        "best_split": best["split"],
        "splits": splits,
        "tracking_one_client": single,
        "global_one_client": single_global,
        "load_generator_cpu_cores": best["global"]["load_generator_cpu_cores"],
        "goals": {"throughput_per_replica": 45.0, "p99_ms_at_16": 300.0, "tracking_p50_ms_served": 15.0},
        # The load average before the run says whether other work shared the cores.
        "machine": (
            f"{os.cpu_count()} cores, load average {LOAD_BEFORE:.2f} before the run; the load generator "
            "runs on the same cores"
        ),
        "command": "python bench/fleet.py " + " ".join(sys.argv[1:]),
        "scans": (
            "bundled demo scans (os1-32-512, town/03), IMU gravity; tracking prior 2 m and 2 deg off, "
            "sigma 5 m and 5 deg (a stream's last fix)"
        ),
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if not isinstance(v, dict | list)}, indent=2))


if __name__ == "__main__":
    main()
