"""Measure what sizes a replica's memory: the process alone, each loaded map, each request.

Starts one `soar serve` on loopback over copies of the demo map, reads the kernel's RSS
and peak RSS (VmHWM) of that process, and prints JSON. The Kubernetes requests and limits
in deploy/statefulset.yaml come from these numbers (docs/deploy.md).

    python deploy/measure_memory.py [--maps 4] [--points 110000]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent / "smoke"))

from fleet import Replica, add_map
from probe import scan

from soar_client import codec


def status_mb(pid: int, key: str) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024.0  # kB
    raise KeyError(key)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--maps", type=int, default=4)
    parser.add_argument(
        "--points", type=int, default=110000, help="points of the large scan (just under the voxel limit)"
    )
    parser.add_argument("--pool", type=int, default=2, help="worker threads = requests at once")
    args = parser.parse_args()

    import httpx

    work = Path(tempfile.mkdtemp(prefix="soar-mem-"))
    store = work / "store"
    ids = [f"m{i}" for i in range(args.maps)]
    for m in ids:
        add_map(store, m)
    r = Replica("mem", store, work)
    r.pool_size, r.memory_budget_mb = args.pool, 100_000  # keep every map loaded
    r.start()
    try:
        r.wait_ready()
        pid = r.proc.pid
        http = httpx.Client(base_url=f"http://{r.http}", timeout=120)
        small = codec.encode(scan(1500))
        headers = {"content-type": "application/x-soar-scan"}
        out: dict[str, object] = {"base_rss_mb": round(status_mb(pid, "VmRSS"), 1)}
        rss = [status_mb(pid, "VmRSS")]
        for m in ids:
            http.post(f"/v1/maps/{m}/localize", content=small, headers=headers).raise_for_status()
            time.sleep(0.5)
            rss.append(status_mb(pid, "VmRSS"))
        steps = [round(b - a, 1) for a, b in itertools.pairwise(rss)]
        out["rss_after_each_map_mb"] = [round(x, 1) for x in rss[1:]]
        out["per_map_mb"] = steps
        big = codec.encode(scan(args.points, seed=1))
        out["large_scan"] = {"points": args.points, "encoded_bytes": len(big), "raw_bytes": args.points * 12}
        out["small_scan"] = {"points": 1500, "encoded_bytes": len(small)}
        before = status_mb(pid, "VmRSS")
        hwm_before = status_mb(pid, "VmHWM")
        with ThreadPoolExecutor(args.pool) as pool:
            codes = list(
                pool.map(
                    lambda _: (
                        http.post(f"/v1/maps/{ids[0]}/localize", content=big, headers=headers).status_code
                    ),
                    range(args.pool),
                )
            )
        peak = status_mb(pid, "VmHWM")
        out["burst"] = {
            "concurrent": args.pool,
            "codes": codes,
            "rss_before_mb": round(before, 1),
            "peak_rss_mb": round(peak, 1),
            "peak_was_already_mb": round(hwm_before, 1),
            "per_request_mb": round((peak - before) / args.pool, 1),
        }
        print(json.dumps(out, indent=2))
    finally:
        r.stop()


if __name__ == "__main__":
    main()
