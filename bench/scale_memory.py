"""A large map served by one replica: its resident memory, and its answers, over the real service.

    python bench/scale_memory.py --store /tmp/soar-scale-maps --map-id scale-town-2000 \\
        --scene data/scale-town-2000-4242/town

Starts the server in its own process (`soar_service.server.serve`, one worker, the map
preloaded), reads its VmRSS when ready, then sends test frames of the scene over gRPC with the
Python client (IMU gravity, and a position prior of the truth plus ``--prior-sigma`` noise
unless ``--no-prior``), frames spread over the whole flights so the queries reach every part
of the map, and reads VmRSS and VmHWM (the peak) again. The surface cache is a fresh temporary
directory, so its pages count as they are first touched. Success is the product's 5 m / 5 deg.
Results: bench/results/scale.json, "memory" (keyed by map id and prior), the rest kept.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH))

from scale import _load, _save  # noqa: E402  (the scale benchmark's result file)

from service import free_port, proc_kb, start_server  # noqa: E402  (the server in its own process)


def frames(scene: Path, seqs: list[str], count: int) -> list[Any]:
    """``count`` frames spread evenly over the test flights."""
    from soar.data.sequence import open_sequence

    opened = [open_sequence(scene / s) for s in seqs]
    per = max(1, count // len(opened))
    out = []
    for seq in opened:
        out += [seq[int(i)] for i in np.linspace(0, len(seq) - 1, per).round()]
    return out


def query(client: Any, map_id: str, frame: Any, sigma: float | None, rng: np.random.Generator) -> dict:
    """One served localization of a frame: success, error and the client's wall time."""
    from soar.metrics import is_success, rotation_error, translation_error

    prior = {}
    if sigma is not None:
        dx, dy = rng.normal(0, sigma, 2)
        prior = {"pose_prior": (frame.pose[0, 3] + dx, frame.pose[1, 3] + dy, frame.pose[2, 3])}
        prior["pose_sigma_m"] = sigma
    g = frame.gravity
    t0 = time.perf_counter()
    res = client.localize(
        map_id, frame.points, gravity=tuple(g), gravity_sigma_deg=frame.gravity_sigma_deg, **prior
    )
    ms = (time.perf_counter() - t0) * 1e3
    pose = np.asarray(res.pose, dtype=np.float64) if res.pose is not None else None
    ok = pose is not None and res.status == "localized"
    t = float(translation_error(frame.pose, pose)) if ok else math.inf
    r = float(rotation_error(frame.pose, pose)) if ok else math.inf
    return {"ok": bool(is_success(np.array([t]), np.array([r]))[0]), "t": t, "ms": ms}


def measure(args: argparse.Namespace) -> dict[str, Any]:
    from soar_client import Client

    sigma = None if args.no_prior else args.prior_sigma
    with tempfile.TemporaryDirectory() as cache:
        os.environ["SOAR_CACHE_DIR"] = cache
        port = free_port()
        proc, _ = start_server(Path(args.store), args.map_id, grpc_port=port)
        try:
            time.sleep(1.0)
            ready_kb = proc_kb(proc.pid, "VmRSS")
            rng = np.random.default_rng(0)
            with Client(f"127.0.0.1:{port}", timeout=120.0) as client:
                rows = [
                    query(client, args.map_id, f, sigma, rng)
                    for f in frames(Path(args.scene), ["03", "04"], args.frames)
                ]
            after_kb, peak_kb = proc_kb(proc.pid, "VmRSS"), proc_kb(proc.pid, "VmHWM")
        finally:
            proc.terminate()
            proc.wait(timeout=60)
    t = np.array([r["t"] for r in rows])
    return {
        "command": "python bench/scale_memory.py " + " ".join(sys.argv[1:]),
        "prior_sigma_m": sigma,
        "frames": len(rows),
        "rss_ready_mb": ready_kb / 1024,
        "rss_after_mb": after_kb / 1024,
        "rss_peak_mb": peak_kb / 1024,
        "sr": float(np.mean([r["ok"] for r in rows])),
        "median_t_m": float(np.median(t[np.isfinite(t)])) if np.isfinite(t).any() else None,
        "served_p50_ms": float(np.median([r["ms"] for r in rows])),
        "tile_cache": int(os.environ.get("SOAR_TILE_CACHE", 4)),
        "load_average_before": args.load_before,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", required=True)
    ap.add_argument("--map-id", required=True)
    ap.add_argument("--scene", required=True, help="the scene directory (test flights 03 and 04)")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--prior-sigma", type=float, default=100.0)
    ap.add_argument("--no-prior", action="store_true")
    args = ap.parse_args()
    args.load_before = os.getloadavg()[0]
    row = measure(args)
    print(json.dumps(row, indent=2))
    results = _load()
    key = f"{args.map_id}/{'none' if args.no_prior else f'prior {args.prior_sigma:g} m'}"
    results.setdefault("memory", {})[key] = row
    _save(results)


if __name__ == "__main__":
    main()
