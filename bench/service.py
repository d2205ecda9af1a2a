"""Service overhead on loopback: p50/p99 latency and throughput for 1, 4 and 16 concurrent
clients over gRPC and REST, against MapModel.localize called directly in the same run, and
the memory of one loaded map (RSS delta). Writes bench/results/service.json.

    .venv/bin/python bench/service.py                      # bundled demo map, else a tiny map
    .venv/bin/python bench/service.py --store DIR --map-id ID
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

os.environ.setdefault("SOAR_ORT_THREADS", "1")  # one core per worker, the same for every arm

RESULTS = Path(__file__).resolve().parent / "results" / "service.json"


def rss_bytes() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


def pick_map(store: Path | None, map_id: str | None, tmp: Path) -> tuple[Path, str, str]:
    if store is not None:
        return store, map_id or "demo", f"store given on the command line (map {map_id or 'demo'})"
    from soar.assets import __file__ as assets_init

    bundled = Path(assets_init).parent / "maps"
    if (bundled / "demo").is_dir() and any((bundled / "demo").iterdir()):
        return bundled, "demo", "bundled demo map"
    from soar.testing import make_tiny_map

    make_tiny_map(tmp / "store", "tiny")
    return tmp / "store", "tiny", "tiny map from soar.testing.make_tiny_map (no bundled demo map)"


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
    args = ap.parse_args()

    import grpc
    import httpx
    from tqdm import tqdm

    from soar.mappkg import list_versions, load_map
    from soar_client.codec import encode
    from soar_client.proto import localization_pb2 as pb
    from soar_client.proto import localization_pb2_grpc as pb_grpc
    from soar_service.testing import running_service, synthetic_points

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
        out = {
            "map": {
                "source": source,
                "map_id": map_id,
                "version": version,
                "model_config": model.config_name,
                "model_bytes": model.model_bytes,
                "parameters": model.manifest["model"].get("parameters"),
            },
            "scan": {"points": args.points, "payload_bytes": len(payload), "encoding": "zstd-q"},
            "pool_size": args.pool_size,
            "ort_threads": int(os.environ["SOAR_ORT_THREADS"]),
            "cpu_count": os.cpu_count(),
            "latency": results,
            "overhead_ratio_p50": overhead,
            "goal_overhead_p50": 0.10,
            "memory_per_loaded_map_bytes": map_rss,
            "memory_estimate_bytes": model.memory_bytes(),
        }
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.write_text(json.dumps(out, indent=2) + "\n")
        print(f"map: {source}; scan {args.points} points, payload {len(payload)} B; pool {args.pool_size}")
        print(f"{'arm':<11}{'clients':>8}{'p50 ms':>10}{'p99 ms':>10}{'req/s':>9}{'overhead p50':>14}")
        for c in results["in_process"]:
            for arm in ("in_process", "grpc", "rest"):
                r = results[arm][c]
                ov = f"{100 * overhead[arm][c]:+.1f} %" if arm in overhead else ""
                print(
                    f"{arm:<11}{c:>8}{r['p50_ms']:>10.1f}{r['p99_ms']:>10.1f}{r['throughput_rps']:>9.2f}{ov:>14}"
                )
        print(
            f"memory per loaded map (RSS delta): {map_rss / 1e6:.1f} MB"
            f" (estimate {model.memory_bytes() / 1e6:.1f} MB)"
        )
        print(
            f"wrote {RESULTS.relative_to(Path.cwd()) if RESULTS.is_relative_to(Path.cwd()) else RESULTS.name}"
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
