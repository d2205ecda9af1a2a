"""What the first voxel size costs: tokens and per-stage latency of the `cpu` network on os1-128 scans.

    python bench/latency_tokens.py [--voxels 0.3,0.6,1.2] [--scans 6] [--threads 2]

The network's cost grows with the tokens at its finest level, and a 0.3 m grid merges
almost none of an os1-128 scan's ~44k returns at flight altitude. This measures, with
random weights (speed does not depend on training), how p50/p99 of preprocessing,
inference and the solver move as the first level coarsens: the lever a faster `cpu`
configuration would pull. Writes bench/results/latency_tokens.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "latency_tokens.json"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--voxels", default="0.3,0.6,1.2")
    ap.add_argument("--scans", type=int, default=6)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()

    from latency import random_map, stage_stats  # the sibling benchmark: same map and timing code

    from soar.data.samples import simulate_scans
    from soar.geometry import preprocess
    from soar.mappkg import load_map

    scans, _ = simulate_scans(args.scans, sensor_preset="os1-128", seed=3)
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for voxel in (float(v) for v in args.voxels.split(",")):
            model = load_map(random_map("cpu", Path(tmp), voxel_size=voxel), threads=args.threads)
            stages = stage_stats(model, scans)
            tokens = [preprocess(s, model.geometry).tokens_per_level for s in scans[:2]]
            rows[str(voxel)] = {
                "tokens_per_level": np.mean(tokens, axis=0).round().astype(int).tolist(),
                **{k: stages[k] for k in ("preprocess", "inference", "solver")},
            }
            print(voxel, json.dumps(rows[str(voxel)]), file=sys.stderr)
    out = {
        "command": "python bench/latency_tokens.py " + " ".join(sys.argv[1:]),
        "commit": subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        ).stdout.strip(),
        "scans": {
            "sensor": "os1-128",
            "count": len(scans),
            "points_mean": float(np.mean([len(s) for s in scans])),
        },
        "threads": args.threads,
        "weights": "random (speed only)",
        "by_voxel_size_m": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
