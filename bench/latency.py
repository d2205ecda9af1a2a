"""End-to-end query latency in process, one scan at a time, split by stage.

    python bench/latency.py [--scans 20] [--map model/soar/assets/maps/demo]

Through the loader the service uses (``soar.mappkg.open_map`` -> ``MapModel.localize``), on
the bundled demo map (a cell map), for os1-32-512 and os1-128 scans simulated over the demo
map's own scene (town, seed 11, 160 m; a flight of its own), with gravity from the IMU
(truth plus 0.3 degrees) and from the scan. Stages: gravity + descriptors (preprocess),
the ONNX head (inference), RANSAC + refinement (solver), total. Map size on disk.
Writes bench/results/latency.json (the paper-network figures measured before the cell
route stay under ``previous``).

Takes: about 1 minute on 2 cores (80 simulated scans).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "latency.json"


def measure(model, scans, poses, gravity: str) -> dict:
    from soar import metrics
    from soar.geometry.gravity import GravityPrior

    rng = np.random.default_rng(0)
    stages: dict[str, list[float]] = {"preprocess": [], "inference": [], "solver": [], "total": []}
    ok = 0
    model.localize(scans[0])  # warm-up
    for pts, pose in zip(scans, poses, strict=True):
        prior = None
        if gravity == "imu":
            down = GravityPrior.from_pose(pose).vector + rng.normal(0, np.radians(0.3), 3)
            prior = GravityPrior(tuple(down), 0.3)
        loc = model.localize(pts, gravity=prior, gravity_mode="auto" if prior else "scan")
        t = loc.timings
        stages["preprocess"].append(t["preprocess_ms"])
        stages["inference"].append(t["inference_ms"])
        stages["solver"].append(t["solver_ms"])
        stages["total"].append(t["preprocess_ms"] + t["inference_ms"] + t["solver_ms"])
        ok += bool(
            loc.success
            and metrics.is_success(
                metrics.translation_error(pose, loc.pose), metrics.rotation_error(pose, loc.pose)
            )
        )
    out = {
        k: {"p50_ms": float(np.median(v)), "p99_ms": float(np.percentile(v, 99))} for k, v in stages.items()
    }
    return {
        "stages": out,
        "total": out["total"],
        "sr": ok / len(scans),
        "points_mean": float(np.mean([len(s) for s in scans])),
    }


def main() -> None:
    from soar.assets import demo_map_dir
    from soar.data.samples import simulate_scans
    from soar.mappkg import json_safe, open_map

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scans", type=int, default=20)
    ap.add_argument("--map", type=Path, default=demo_map_dir())
    args = ap.parse_args()
    model = open_map(args.map)  # a cell map (the loader refuses any other)
    size = model.model_bytes
    old = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    previous = old.get("previous", old if "configs" in old else {})
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    out = {
        "command": f"python bench/latency.py --scans {args.scans}",
        "commit": commit,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        # Timings mean something only on an idle machine: what it was doing just before.
        "load_average_before": [round(v, 2) for v in os.getloadavg()],
        "map": {"version": model.version, "bytes": size, "mb": size / 1e6},
        "configs": {},
        "previous": previous,
    }
    for preset in ("os1-32-512", "os1-128"):
        scans, poses = simulate_scans(args.scans, kind="town", seed=11, sensor_preset=preset, extent=160.0)
        for gravity in ("imu", "scan"):
            key = f"cells-{preset}-{gravity}"
            out["configs"][key] = measure(model, scans, poses, gravity)
            print(key, json.dumps(out["configs"][key]["total"]), "SR", out["configs"][key]["sr"], flush=True)
    # The headline key: the cell route on os1-128 with IMU gravity.
    out["configs"]["cpu"] = out["configs"]["cells-os1-128-imu"]
    RESULTS.write_text(json.dumps(json_safe(out), indent=1) + "\n")


if __name__ == "__main__":
    main()
