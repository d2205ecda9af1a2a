"""Service overhead on loopback: p50/p99 latency and throughput for 1, 4 and 16 concurrent
clients over gRPC and REST, against MapModel.localize called directly in the same run, and
the memory of one loaded map (RSS delta); the server's peak RSS above idle for one scan of
10k, 100k and 400k points (goal: <= 300 MB for the largest accepted scan, and memory back
after the request); /healthz p50 on one keep-alive connection (goal: <= 3 ms).
Writes bench/results/service.json.

    .venv/bin/python bench/service.py                      # bundled demo map, else a tiny map
    .venv/bin/python bench/service.py --store DIR --map-id ID
    .venv/bin/python bench/service.py --sections memory,keepalive

Takes: about 2 minutes on 2 cores with the bundled demo map (latency 40 s with --requests 40).
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

# The tests' support code (a real service in this process, map packages): not in any package.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

os.environ.setdefault("SOAR_ORT_THREADS", "1")  # one core per worker, the same for every arm

RESULTS = Path(__file__).resolve().parent / "results" / "service.json"


def rss_bytes() -> int:
    return proc_kb(os.getpid(), "VmRSS") * 1024


def proc_kb(pid: int, key: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    return 0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(store: Path, map_id: str, **settings: object) -> tuple[subprocess.Popen, str]:
    """`soar_service.server.serve` in its own process (its RSS is the server's alone)."""
    port = free_port()
    env = dict(os.environ, SOAR_MAP_STORE=str(store), SOAR_PRELOAD=map_id, SOAR_HTTP_PORT=str(port))
    env |= {"SOAR_GRPC_PORT": str(free_port()), "SOAR_RELOAD_INTERVAL_S": "0", "SOAR_LOG_LEVEL": "WARNING"}
    env |= {"SOAR_DRAIN_DELAY_S": "0", "SOAR_POOL_SIZE": "1"}
    env |= {f"SOAR_{k.upper()}": str(v) for k, v in settings.items()}
    code = "import soar_service.server as s, soar_service.settings as c; s.serve(c.Settings())"
    proc = subprocess.Popen([sys.executable, "-c", code], env=env)
    url = f"http://127.0.0.1:{port}"
    import httpx

    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError("server did not become ready")


def scan_kinds(n: int, seed: int) -> dict[str, np.ndarray]:
    """Three scans of n points: the issue's random points, a scan-like 80 m ground with walls,
    and the same squeezed to 40 m (many points per voxel, as a dense near scan)."""
    from support.service import synthetic_points

    rng = np.random.default_rng(seed)
    ground = synthetic_points(n, seed=seed)
    dense = ground.copy()
    dense[:, :2] *= 0.5
    return {
        "random_100m": rng.uniform(-50.0, 50.0, size=(n, 3)).astype(np.float32),
        "ground_80m": ground,
        "ground_40m": dense,
    }


def at_limit_scan(voxels: int, voxel: float) -> np.ndarray:
    """Exactly `voxels` occupied voxels on a level grid 45 m down: the largest accepted scan."""
    side = int(np.ceil(np.sqrt(voxels)))
    i = np.arange(voxels)
    # Centres of whole voxels (an offset of whole voxels keeps them off the voxel borders).
    xy = (np.column_stack([i % side, i // side]) - side // 2 + 0.5) * voxel
    return np.column_stack([xy, np.full(voxels, -45.0 + voxel / 2)]).astype(np.float32)


def measure_memory(store: Path, map_id: str, sizes: list[int], limit: int) -> dict[str, object]:
    """Peak and after-request RSS of the server process above its idle RSS, per scan."""
    import httpx

    from soar_client.codec import encode
    from soar_client.prepare import voxel_mean

    proc, url = start_server(store, map_id, max_points=max(sizes), max_scan_voxels=limit)
    try:
        info = httpx.get(f"{url}/v1/maps/{map_id}", timeout=30).json()
        voxel = float(info["voxel_size_m"])
        cases: list[tuple[str, int, np.ndarray]] = []
        for n in sizes:
            cases += [(kind, n, pts) for kind, pts in scan_kinds(n, seed=n).items()]
        cases.append(("at_limit", limit, at_limit_scan(limit, voxel)))
        post = f"{url}/v1/maps/{map_id}/localize"
        headers = {"Content-Type": "application/x-soar-scan", "X-Request-Timeout-Ms": "120000"}
        httpx.post(post, content=encode(cases[0][2]), headers=headers, timeout=120)  # warm
        rows = []
        for kind, n, pts in cases:
            payload = encode(pts)
            time.sleep(0.3)
            idle = proc_kb(proc.pid, "VmRSS")
            Path(f"/proc/{proc.pid}/clear_refs").write_text("5")  # reset VmHWM to the current RSS
            t0 = time.perf_counter()
            r = httpx.post(post, content=payload, headers=headers, timeout=180)
            took = time.perf_counter() - t0
            time.sleep(0.3)
            peak, after = proc_kb(proc.pid, "VmHWM"), proc_kb(proc.pid, "VmRSS")
            row = {
                "kind": kind,
                "points": n,
                "voxels": len(voxel_mean(pts, voxel)),
                "payload_bytes": len(payload),
                "status": r.status_code,
                "idle_mb": idle / 1024,
                "peak_above_idle_mb": (peak - idle) / 1024,
                "after_above_idle_mb": (after - idle) / 1024,
                "seconds": took,
            }
            if r.status_code != 200:
                row["error"] = r.json()["error"]["message"]
            rows.append(row)
            print(
                f"{kind:<12}{n:>8} pts {row['voxels']:>7} vox  HTTP {r.status_code}"
                f"  peak +{row['peak_above_idle_mb']:.0f} MB"
                f"  after +{row['after_above_idle_mb']:.0f} MB  {took:.1f} s",
                flush=True,
            )
        accepted = [r for r in rows if r["status"] == 200]
        largest = max(accepted, key=lambda r: r["voxels"]) if accepted else None
        return {
            "method": "server in its own process, pool 1; VmHWM reset through /proc/PID/clear_refs "
            "before each request; idle = VmRSS just before it",
            "voxel_size_m": voxel,
            "max_scan_voxels": limit,
            "scans": rows,
            "largest_accepted": largest,
            "goal_peak_above_idle_mb": 300,
        }
    finally:
        proc.terminate()
        proc.wait(30)


def measure_keepalive(url: str, requests: int = 300) -> dict[str, float]:
    """/healthz over one keep-alive connection (a fresh connection per request beside it)."""
    from urllib.parse import urlsplit

    host, port = urlsplit(url).hostname, urlsplit(url).port
    conn = http.client.HTTPConnection(host, port, timeout=10)
    times = []
    for _ in range(requests):
        t0 = time.perf_counter()
        conn.request("GET", "/healthz")
        conn.getresponse().read()
        times.append(time.perf_counter() - t0)
    conn.close()
    fresh = []
    for _ in range(50):
        t0 = time.perf_counter()
        c = http.client.HTTPConnection(host, port, timeout=10)
        c.request("GET", "/healthz")
        c.getresponse().read()
        c.close()
        fresh.append(time.perf_counter() - t0)
    ms, fresh_ms = np.asarray(times[10:]) * 1e3, np.asarray(fresh) * 1e3
    return {
        "requests": len(ms),
        "keepalive_p50_ms": float(np.percentile(ms, 50)),
        "keepalive_p99_ms": float(np.percentile(ms, 99)),
        "keepalive_rps": float(1e3 / ms.mean()),
        "fresh_connection_p50_ms": float(np.percentile(fresh_ms, 50)),
        "goal_keepalive_p50_ms": 3.0,
    }


def pick_map(store: Path | None, map_id: str | None, tmp: Path) -> tuple[Path, str, str]:
    if store is not None:
        return store, map_id or "demo", f"store given on the command line (map {map_id or 'demo'})"
    from soar.assets import __file__ as assets_init

    bundled = Path(assets_init).parent / "maps"
    if (bundled / "demo").is_dir() and any((bundled / "demo").iterdir()):
        return bundled, "demo", "bundled demo map"
    from support.maps import make_tiny_map

    make_tiny_map(tmp / "store", "tiny")
    return tmp / "store", "tiny", "tiny map from support.maps.make_tiny_map (no bundled demo map)"


def run_level(call: Callable[[], None], clients: int, requests: int) -> dict[str, float]:
    lat: list[float] = []
    lock = threading.Lock()
    per_client = max(1, requests // clients)

    def client() -> None:
        for _ in range(per_client):
            t0 = time.perf_counter()
            call()
            dt = time.perf_counter() - t0
            with lock:
                lat.append(dt)

    t0 = time.perf_counter()
    with ThreadPoolExecutor(clients) as pool:
        for f in [pool.submit(client) for _ in range(clients)]:
            f.result()
    wall = time.perf_counter() - t0
    ms = np.asarray(lat) * 1000.0
    return {
        "requests": len(lat),
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "throughput_rps": len(lat) / wall,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--store", type=Path)
    ap.add_argument("--map-id")
    ap.add_argument("--points", type=int, default=3000)
    ap.add_argument("--requests", type=int, default=32, help="requests per level (at least one per client)")
    ap.add_argument("--pool-size", type=int, default=2)
    ap.add_argument("--sections", default="latency,memory,keepalive", help="comma-separated subset")
    ap.add_argument("--memory-sizes", default="10000,100000,400000", help="scan sizes for the memory section")
    ap.add_argument("--max-scan-voxels", type=int, default=None, help="server limit (default: its setting)")
    args = ap.parse_args()
    sections = set(args.sections.split(","))

    import grpc
    import httpx
    from support.service import running_service, synthetic_points
    from tqdm import tqdm

    from soar.mappkg import list_versions, load_map
    from soar_client.codec import encode
    from soar_client.proto import localization_pb2 as pb
    from soar_client.proto import localization_pb2_grpc as pb_grpc
    from soar_service.settings import Settings

    # A run of some sections keeps the figures of the others from the last full run.
    out: dict = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    tmp = Path(tempfile.mkdtemp(prefix="soar-bench-"))
    try:
        store, map_id, source = pick_map(args.store, args.map_id, tmp)
        version = list_versions(store, map_id)[-1]
        points = synthetic_points(args.points, seed=1)
        payload = encode(points)

        # Memory of one loaded map: RSS before and after loading (and warming) it.
        before = rss_bytes()
        model = load_map(store / map_id / version)
        model.warmup()
        map_rss = rss_bytes() - before
        out["map"] = {
            "source": source,
            "map_id": map_id,
            "version": version,
            "model_config": model.config_name,
            "model_bytes": model.model_bytes,
            "parameters": model.manifest["model"].get("parameters"),
        }
        out["cpu_count"] = os.cpu_count()
        out["ort_threads"] = int(os.environ["SOAR_ORT_THREADS"])

        if "latency" in sections:
            levels = (1, 4, 16)
            results: dict[str, dict[str, dict[str, float]]] = {"in_process": {}, "grpc": {}, "rest": {}}
            # The in-process arm runs behind the same number of workers as the service.
            gate = threading.Semaphore(args.pool_size)

            def direct() -> None:
                with gate:
                    model.localize(points)

            with running_service(store, pool_size=args.pool_size, queue_size=64, preload=[map_id]) as svc:
                assert svc.registry.wait_ready(300), "map did not load"
                channel = grpc.insecure_channel(svc.grpc_target)
                stub = pb_grpc.LocalizationServiceStub(channel)
                req = pb.LocalizeRequest(map_id=map_id, scan=pb.Scan(payload=payload))
                local = threading.local()

                def via_grpc() -> None:
                    stub.Localize(req, timeout=60)

                def via_rest() -> None:
                    if not hasattr(local, "client"):
                        local.client = httpx.Client(base_url=svc.http_url, timeout=60)
                    r = local.client.post(
                        f"/v1/maps/{map_id}/localize",
                        content=payload,
                        headers={"Content-Type": "application/x-soar-scan"},
                    )
                    r.raise_for_status()

                arms = {"in_process": direct, "grpc": via_grpc, "rest": via_rest}
                for fn in arms.values():  # warm connections and caches
                    fn()
                steps = [(c, arm) for c in levels for arm in arms]
                for clients, arm in tqdm(steps, desc="bench"):
                    n = max(args.requests, clients) if clients > 1 else max(8, args.requests // 2)
                    results[arm][str(clients)] = run_level(arms[arm], clients, n)
                channel.close()

            overhead = {
                arm: {
                    c: results[arm][c]["p50_ms"] / results["in_process"][c]["p50_ms"] - 1.0
                    for c in results["in_process"]
                }
                for arm in ("grpc", "rest")
            }
            out |= {
                "scan": {"points": args.points, "payload_bytes": len(payload), "encoding": "zstd-q"},
                "pool_size": args.pool_size,
                "latency": results,
                "overhead_ratio_p50": overhead,
                "goal_overhead_p50": 0.10,
                "memory_per_loaded_map_bytes": map_rss,
                "memory_estimate_bytes": model.memory_bytes(),
            }
            print(f"map: {source}; scan {args.points} points, {len(payload)} B; pool {args.pool_size}")
            print(f"{'arm':<11}{'clients':>8}{'p50 ms':>10}{'p99 ms':>10}{'req/s':>9}{'overhead p50':>14}")
            for c in results["in_process"]:
                for arm in ("in_process", "grpc", "rest"):
                    r = results[arm][c]
                    ov = f"{100 * overhead[arm][c]:+.1f} %" if arm in overhead else ""
                    print(
                        f"{arm:<11}{c:>8}{r['p50_ms']:>10.1f}{r['p99_ms']:>10.1f}"
                        f"{r['throughput_rps']:>9.2f}{ov:>14}"
                    )
            print(
                f"memory per loaded map (RSS delta): {map_rss / 1e6:.1f} MB"
                f" (estimate {model.memory_bytes() / 1e6:.1f} MB)"
            )

        if "keepalive" in sections:
            with running_service(store, preload=[]) as svc:
                out["keepalive"] = ka = measure_keepalive(svc.http_url)
            print(
                f"/healthz on one keep-alive connection: p50 {ka['keepalive_p50_ms']:.2f} ms, "
                f"p99 {ka['keepalive_p99_ms']:.2f} ms ({ka['keepalive_rps']:.0f} req/s); "
                f"fresh connection p50 {ka['fresh_connection_p50_ms']:.2f} ms"
            )

        if "memory" in sections:
            sizes = [int(x) for x in args.memory_sizes.split(",")]
            limit = args.max_scan_voxels or Settings().max_scan_voxels
            out["memory_per_scan"] = mem = measure_memory(store, map_id, sizes, limit)
            big = mem["largest_accepted"]
            if big:
                print(
                    f"largest accepted scan: {big['kind']} {big['points']} points / {big['voxels']} voxels, "
                    f"peak +{big['peak_above_idle_mb']:.0f} MB above idle (goal <= 300 MB), "
                    f"+{big['after_above_idle_mb']:.0f} MB after"
                )

        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.write_text(json.dumps(out, indent=2) + "\n")
        print(
            f"wrote {RESULTS.relative_to(Path.cwd()) if RESULTS.is_relative_to(Path.cwd()) else RESULTS.name}"
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
