"""Tracking answers (a pose prior) with and without IMU gravity: are the right ones LOCALIZED,
and does a wrong heading fall back to the global search?

    python bench/tracking.py                                   # the demo map and its scans
    python bench/tracking.py --map maps/realism/campus-4242 \\
        --frames data/realism/axes/campus-4242/plain/campus/03 data/realism/axes/campus-4242/plain/campus/04

Every ``--every``-th frame is localized in process (``soar.mappkg.open_map``) with gravity from
the IMU and from the scan, under three priors a drone sends: ``near`` (3 m off, heading 3 deg
off, sigma 3 m), ``position`` (1 m off, no heading, sigma 5 m) and ``flipped`` (0.5 m off,
heading 180 deg off, sigma 5 deg: the answer must not count as tracking). Right: the product's
5 m / 5 deg. Per row: answers, right, right and LOCALIZED, wrong and LOCALIZED, answers in
tracking mode, query p50. Writes bench/results/tracking.json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "tracking.json"
# name -> (position offset m, heading offset deg or None, sigma m, heading sigma deg)
PRIORS = {
    "near": (3.0, 3.0, 3.0, 10.0),
    "position": (1.0, None, 5.0, 10.0),
    "flipped": (0.5, 180.0, 5.0, 5.0),
}


def main() -> None:
    from soar import metrics
    from soar.assets import demo_map_dir, demo_scans_dir
    from soar.data.sequence import open_sequence
    from soar.geometry.gravity import GravityPrior
    from soar.mappkg import open_map
    from soar.pose.tracking import PosePrior

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", type=Path, default=demo_map_dir())
    ap.add_argument("--frames", type=Path, nargs="+", default=[demo_scans_dir()])
    ap.add_argument("--every", type=int, default=2)
    args = ap.parse_args()
    model, rng, load = open_map(args.map), np.random.default_rng(7), os.getloadavg()
    rows: dict[str, dict[str, float]] = {}
    for seq in map(open_sequence, args.frames):
        for f in (seq[i] for i in range(0, len(seq), args.every)):
            heading = math.degrees(math.atan2(f.pose[1, 0], f.pose[0, 0]))
            for name, (dist, yaw_off, sigma, yaw_sigma) in PRIORS.items():
                ang = rng.uniform(0, 2 * np.pi)
                xyz = f.pose[:3, 3] + dist * np.array([math.cos(ang), math.sin(ang), 0.0])
                yaw = None if yaw_off is None else heading + yaw_off
                prior = PosePrior(tuple(xyz), sigma, yaw, yaw_sigma)
                for source, gravity in (("imu", GravityPrior(tuple(f.gravity))), ("scan", None)):
                    t0 = time.perf_counter()
                    loc = model.localize(f.points, gravity=gravity, pose_prior=prior)
                    ms = 1000.0 * (time.perf_counter() - t0)
                    err = (
                        metrics.translation_error(f.pose, loc.pose),
                        metrics.rotation_error(f.pose, loc.pose),
                    )
                    right, localized = (
                        bool(loc.success and metrics.is_success(*err)),
                        loc.status == "localized",
                    )
                    row = rows.setdefault(
                        f"{name}/{source}",
                        {
                            "answers": 0,
                            "right": 0,
                            "right_localized": 0,
                            "wrong_localized": 0,
                            "tracking": 0,
                            "ms": [],
                        },
                    )
                    row["answers"] += 1
                    row["right"] += right
                    row["right_localized"] += right and localized
                    row["wrong_localized"] += localized and not right
                    row["tracking"] += loc.mode == "tracking"
                    row["ms"].append(ms)
    for key, row in rows.items():
        row["query_p50_ms"] = round(float(np.median(row.pop("ms"))), 1)
        row["right_localized_pct"] = round(100.0 * row["right_localized"] / max(1, row["right"]), 1)
        print(f"{key:18s} " + "  ".join(f"{k} {v}" for k, v in row.items()))
    RESULTS.write_text(
        json.dumps(
            {
                "map": str(args.map),
                "frames": [str(p) for p in args.frames],
                "load_avg_before": load,
                "rows": rows,
            },
            indent=2,
        )
        + "\n"
    )


if __name__ == "__main__":
    main()
