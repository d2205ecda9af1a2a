"""Fit ladder: how fast each layer form memorizes 1 frame, then 20 frames.

For the soar form, the paper's literal form and the xyz-input ablation, train on fixed
frames (no augmentation, constant lr after warm-up) until the median scene-coordinate
error falls under 0.5 m or the per-run time cap runs out; report steps and seconds to the
goal, the error curve and the per-layer feature spread (std across tokens / mean norm)
before and after. Frames come from data/synth/<scene>/01 when present, else from the
procedural scene. Writes bench/results/fit_ladder.json.

    .venv/bin/python bench/fit_ladder.py [--cap-s 140] [--scene town] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

import numpy as np
import torch
from soar_paper.geometry import preprocess
from soar_paper.geometry.procedural import ProceduralScene
from soar_paper.nn.config import named_config
from soar_paper.nn.model import SoarNet
from soar_paper.nn.predict import to_tensors
from soar_paper.train import l1_loss, world_targets

GOAL_M = 0.5
METHODS = {
    "soar": {"form": "soar"},
    "literal": {"form": "literal"},
    "xyz": {"form": "soar", "xyz_input": True},
}


def load_frames(scene: str, count: int) -> tuple[list[tuple[np.ndarray, np.ndarray]], str]:
    path = Path("data/synth") / scene / "01"
    if path.is_dir():
        from soar.data.sequence import open_sequence

        seq = open_sequence(path)
        idx = np.linspace(0, len(seq) - 1, count).round().astype(int)
        return [(seq[int(i)].points, seq[int(i)].pose) for i in idx], str(path)
    sc = ProceduralScene.make(seed=0)
    rng = np.random.default_rng(0)
    return [sc.scan(rng) for _ in range(count)], "procedural scene (seed 0)"


def spread(net: SoarNet, inputs: dict[str, torch.Tensor]) -> list[float]:
    with torch.no_grad():
        feats = net.encode(inputs)
    return [round(float(f.std(dim=0).norm() / f.norm(dim=1).mean()), 3) for f in feats]


def fit(method: str, frames: list, cap_s: float, lr: float, seed: int) -> dict:
    model_cfg, geom = named_config("cpu", **METHODS[method])
    data = []
    for pts, pose in frames:
        geo = preprocess(pts, geom)
        data.append(
            (to_tensors(geo.as_arrays(), list(geo.as_arrays())), world_targets(geo.coarse_xyz, pose, 0))
        )
    centre = np.concatenate([t for _, t in data]).mean(axis=0)
    allw = np.concatenate([t for _, t in data])
    scale = float((np.percentile(allw, 99, axis=0) - np.percentile(allw, 1, axis=0)).max() / 2)
    samples = [(x, torch.from_numpy((t - centre).astype(np.float32))) for x, t in data]
    torch.manual_seed(seed)
    net = SoarNet(model_cfg, geom, scale)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    const = float(np.mean([float(l1_loss(torch.zeros_like(t), t)) for _, t in samples]))
    before = spread(net, samples[0][0])
    rng = np.random.default_rng(seed)
    last_err: dict[int, np.ndarray] = {}
    curve, reached, step, t0, best = [], None, 0, time.monotonic(), float("inf")
    order: list[int] = []
    while time.monotonic() - t0 < cap_s:
        if not order:
            order = list(rng.permutation(len(samples)))
        i = order.pop()
        x, t = samples[i]
        for g in opt.param_groups:
            g["lr"] = lr * min(1.0, (step + 1) / 10)
        pred = net(x)
        loss = l1_loss(pred, t)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        # errors of the forward just taken (before this step's update), the latest per frame
        last_err[i] = (pred.detach() - t).norm(dim=1).numpy()
        if len(last_err) == len(samples):
            med = float(np.median(np.concatenate(list(last_err.values()))))
            best = min(best, med)
            if step % max(10, len(samples)) == 0:
                curve.append({"step": step, "s": round(time.monotonic() - t0, 1), "median_m": round(med, 3),
                              "l1_m": round(float(loss), 3)})  # fmt: skip
                print(
                    f"  {method} {len(samples)}f step {step} median {med:.2f} m  L1 {float(loss):.2f} m",
                    flush=True,
                )
            if med < GOAL_M and reached is None:
                reached = {"steps": step, "seconds": round(time.monotonic() - t0, 1)}
                break
    return {
        "frames": len(samples),
        "coarse_points_per_frame": int(np.mean([len(t) for _, t in samples])),
        "constant_prediction_l1_m": round(const, 3),
        "reached_goal": reached,
        "steps_run": step,
        "seconds_run": round(time.monotonic() - t0, 1),
        "best_median_m": round(best, 3) if np.isfinite(best) else None,
        "seconds_per_step": round((time.monotonic() - t0) / max(step, 1), 3),
        "spread_before": before,
        "spread_after": spread(net, samples[0][0]),
        "curve": curve,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cap-s", type=float, default=140.0, help="time cap per run (6 runs)")
    ap.add_argument("--scene", default="town")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--methods", default=",".join(METHODS))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    frames, source = load_frames(args.scene, 20)
    results: dict = {}
    for rung in (1, 20):
        for method in args.methods.split(","):
            print(f"{method}: fitting {rung} frame(s), cap {args.cap_s:.0f} s", flush=True)
            r = fit(method, frames[:rung], args.cap_s, args.lr, args.seed)
            results.setdefault(method, {})[f"{rung}_frames"] = r
            print(f"  -> reached {r['reached_goal']}, best median {r['best_median_m']} m, "
                  f"spread before {r['spread_before']} after {r['spread_after']}", flush=True)  # fmt: skip
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    out = {
        "command": "python bench/fit_ladder.py "
        + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items()),
        "commit": commit,
        "config": "cpu",
        "goal_median_m": GOAL_M,
        "data": source,
        "threads": args.threads,
        "note": "median over the latest forward of every fitted frame; other processes share the 2 cores",
        "results": results,
    }
    Path("bench/results").mkdir(parents=True, exist_ok=True)
    Path("bench/results/fit_ladder.json").write_text(json.dumps(out, indent=2))
    print(
        json.dumps(
            {
                m: {k: (v["reached_goal"], v["best_median_m"]) for k, v in r.items()}
                for m, r in results.items()
            }
        )
    )


if __name__ == "__main__":
    main()
