"""Pose solver benchmark: the own RANSAC against Open3D's reference, same correspondences, one run.

Correspondences come from real network predictions when a model is given (``--checkpoint`` with
``--data``, or ``--map``); otherwise they are simulated from real scans: the ground-truth world
positions of each scan's coarse points plus Gaussian noise (0.3 m per axis) and 50-70 % outliers
(displaced 1-50 m, log-uniform, in a random direction, like a network's wrong guesses). The JSON says
which (``source``). Both solvers run with the same thread limit (OMP/OpenBLAS), 2 by default.

    .venv/bin/python bench/solver.py                      # simulated from data/synth/town/03
    .venv/bin/python bench/solver.py --checkpoint runs/town/last.ckpt --data data/synth/town --seqs 03
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time
from pathlib import Path


def _args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, help="training checkpoint (real predictions)")
    ap.add_argument("--map", type=Path, help="exported map version folder (real predictions)")
    ap.add_argument("--data", type=Path, default=Path("data/synth/town"), help="scene folder")
    ap.add_argument("--seqs", default="03", help="comma-separated sequences")
    ap.add_argument("--frames", type=int, default=40, help="frames (spread over the sequences)")
    ap.add_argument("--threads", type=int, default=2, help="OMP/OpenBLAS threads for both solvers")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("bench/results/solver.json"))
    return ap.parse_args()


ARGS = _args()
# Thread limits must be set before numpy / open3d load their thread pools.
for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = str(ARGS.threads)

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from soar.evaluate import write_json  # noqa: E402
from soar.metrics import is_success, rotation_error, translation_error  # noqa: E402
from soar.pose import RansacParams, solve_pose  # noqa: E402
from soar.pose.reference import solve_pose_open3d  # noqa: E402


def _frames(seqs: list, n: int) -> list:
    per = max(1, int(np.ceil(n / len(seqs))))
    out = []
    for seq in seqs:
        idx = np.linspace(0, len(seq) - 1, min(per, len(seq))).round().astype(int)
        out += [seq[int(i)] for i in idx]
    return out[:n]


def _simulate(frame, geometry_cfg, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    from soar_paper.geometry import preprocess

    src = np.asarray(preprocess(frame.points, geometry_cfg).coarse_xyz, dtype=np.float64)
    pose = frame.pose
    dst = src @ pose[:3, :3].T + pose[:3, 3] + rng.normal(0.0, 0.3, src.shape)
    share = rng.uniform(0.5, 0.7)
    out = rng.random(len(src)) < share
    direction = rng.normal(size=(int(out.sum()), 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    dst[out] += direction * np.exp(rng.uniform(np.log(1.0), np.log(50.0), (len(direction), 1)))
    return src, dst, float(out.mean())


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return ""


def main() -> None:
    from soar.data.sequence import open_sequence

    load_start = os.getloadavg()[0]
    names = [s.strip() for s in ARGS.seqs.split(",") if s.strip()]
    seqs = [open_sequence(ARGS.data / name) for name in names]
    frames = _frames(seqs, ARGS.frames)
    rng = np.random.default_rng(ARGS.seed)
    predictor = None
    if ARGS.checkpoint is not None:
        import torch
        from soar_paper.nn.predict import TorchPredictor

        torch.set_num_threads(ARGS.threads)
        predictor, source = TorchPredictor(ARGS.checkpoint), f"network ({ARGS.checkpoint})"
    elif ARGS.map is not None:
        from soar_paper.maps import open_network_map

        predictor, source = open_network_map(ARGS.map), f"network ({ARGS.map})"
    else:
        from soar_paper.geometry import GeometryConfig

        geometry_cfg, source = GeometryConfig(), "simulated"

    params = RansacParams()
    solvers = {"own": solve_pose, "open3d": solve_pose_open3d}
    rows: dict[str, dict[str, list[float]]] = {k: {"ms": [], "t": [], "r": [], "ok": []} for k in solvers}
    outlier_share, sizes = [], []
    # Warm both up (open3d import, numpy code paths) outside the timings.
    warm = np.random.default_rng(0).normal(size=(2, 100, 3))
    for solve in solvers.values():
        solve(warm[0], warm[1])
    for i, frame in enumerate(tqdm(frames, desc="solver bench", unit="frame")):
        if predictor is None:
            src, dst, share = _simulate(frame, geometry_cfg, rng)
            outlier_share.append(share)
        else:
            corr = predictor.predict(frame.points)
            src, dst = corr.src, corr.dst
        sizes.append(len(src))
        order = list(solvers) if i % 2 == 0 else list(solvers)[::-1]  # alternate: neither always runs first
        for name in order:
            t0 = time.perf_counter()
            res = solvers[name](src, dst, params, seed=ARGS.seed + i)
            rows[name]["ms"].append((time.perf_counter() - t0) * 1e3)
            t_err = float(translation_error(frame.pose, res.pose)) if res.success else float("inf")
            r_err = float(rotation_error(frame.pose, res.pose)) if res.success else float("inf")
            rows[name]["t"].append(t_err)
            rows[name]["r"].append(r_err)
            rows[name]["ok"].append(bool(is_success(t_err, r_err)))

    results: dict = {}
    for name, r in rows.items():
        ms, t, rot = np.array(r["ms"]), np.array(r["t"]), np.array(r["r"])
        ok = np.array(r["ok"])
        results[name] = {
            "ms_p50": float(np.median(ms)),
            "ms_p90": float(np.percentile(ms, 90)),
            "ms_mean": float(ms.mean()),
            "t_err_m": float(np.median(t)),  # median over frames (failures count as infinite)
            "r_err_deg": float(np.median(rot)),
            "t_err_mean_m": float(t[ok].mean()) if ok.any() else None,
            "r_err_mean_deg": float(rot[ok].mean()) if ok.any() else None,
            "sr": float(ok.mean()),
        }
    own, ref = np.array(rows["own"]["ms"]), np.array(rows["open3d"]["ms"])
    summary = {
        "source": source,
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "commit": _commit(),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
        "threads": ARGS.threads,
        # Other work on the machine skews timings (OpenMP spin-waits suffer most): recorded, not hidden.
        "load_average_1min": {"start": load_start, "end": os.getloadavg()[0]},
        "frames": len(frames),
        "data": f"{ARGS.data} {names}",
        "correspondences_median": float(np.median(sizes)),
        "outlier_share_mean": float(np.mean(outlier_share)) if outlier_share else None,
        "ransac": params.to_dict(),
        "speedup": float(np.median(ref) / np.median(own)),
        "speedup_per_frame_median": float(np.median(ref / own)),
        **results,
    }
    write_json(summary, ARGS.out)
    m = summary["correspondences_median"]
    print(f"source: {source}; {len(frames)} frames, median {m:.0f} correspondences")
    for name, r in results.items():
        print(
            f"{name:7s} p50 {r['ms_p50']:7.2f} ms  p90 {r['ms_p90']:7.2f} ms  "
            f"median t_err {r['t_err_m']:.3f} m  r_err {r['r_err_deg']:.3f} deg  SR {r['sr']:.3f}"
        )
    print(
        f"speedup (open3d p50 / own p50) with {ARGS.threads} threads: {summary['speedup']:.2f}x -> {ARGS.out}"
    )


if __name__ == "__main__":
    main()
