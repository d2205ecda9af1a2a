"""Preprocessing time per scan: one os1-128 scan and one reduced os1-32-512 scan.

The scans are simulated against the town mesh (data/synth/town/mesh.ply) from the pose of
its first training frame; without the benchmark data, 131k / 16k points on the procedural
scene stand in. Times the `cpu` and `paper` geometry configs (they differ in windows and
orders). Writes bench/results/preprocess.json.

    .venv/bin/python bench/preprocess_time.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

import numpy as np
from soar_paper.geometry import preprocess
from soar_paper.geometry.procedural import ProceduralScene
from soar_paper.nn.config import named_config


def simulated_scans() -> tuple[dict[str, np.ndarray], str]:
    mesh, seq = Path("data/synth/town/mesh.ply"), Path("data/synth/town/01")
    if mesh.exists() and seq.is_dir():
        import open3d as o3d

        from soar.data.lidar import LidarSimulator
        from soar.data.sensor import preset
        from soar.data.sequence import open_sequence

        m = o3d.io.read_triangle_mesh(str(mesh))
        pose = open_sequence(seq).poses[0]
        rng = np.random.default_rng(0)
        scans = {
            name: LidarSimulator(np.asarray(m.vertices), np.asarray(m.triangles), preset(name)).scan(
                pose, rng
            )
            for name in ("os1-128", "os1-32-512")
        }
        return scans, "simulated against data/synth/town/mesh.ply at the pose of town/01 frame 0"
    sc = ProceduralScene.make(seed=0, extent=300, spacing=0.3)
    rng = np.random.default_rng(0)
    big, _ = sc.scan(rng, 131072, radius=120)
    small, _ = sc.scan(rng, 16384, radius=120)
    return {"os1-128": big, "os1-32-512": small}, "procedural scene stand-in"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    scans, source = simulated_scans()
    results = {}
    for cfg_name in ("cpu", "paper"):
        _, geom = named_config(cfg_name)
        for scan_name, pts in scans.items():
            preprocess(pts, geom)  # warm caches
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                geo = preprocess(pts, geom)
                times.append(time.perf_counter() - t0)
            mb = sum(a.nbytes for a in geo.as_arrays().values()) / 1e6
            results[f"{cfg_name}/{scan_name}"] = {
                "points": len(pts),
                "tokens_per_level": geo.tokens_per_level,
                "median_ms": round(1e3 * float(np.median(times)), 1),
                "min_ms": round(1e3 * min(times), 1),
                "input_mb": round(mb, 1),
            }
            print(f"{cfg_name:6s} {scan_name:11s} {len(pts):7d} pts  tokens {geo.tokens_per_level}  "
                  f"median {1e3 * np.median(times):7.1f} ms  inputs {mb:.1f} MB")  # fmt: skip
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    out = {"command": f"python bench/preprocess_time.py --repeats {args.repeats}", "commit": commit,
           "scans": source, "machine": "2 shared CPU cores", "results": results}  # fmt: skip
    Path("bench/results").mkdir(parents=True, exist_ok=True)
    Path("bench/results/preprocess.json").write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
