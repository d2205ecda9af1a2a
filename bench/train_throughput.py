"""Training throughput: frames/s of forward + backward + Adam step, `cpu` and `paper` configs.

Reduced os1-32-512 scans of data/synth/town/01 (procedural scans without the data), inputs
preprocessed beforehand as in training with the cache. Reports tokens per level and
parameters. Writes bench/results/train_throughput.json.

    .venv/bin/python bench/train_throughput.py [--threads 2] [--steps 8] [--paper-steps 3]
"""

from __future__ import annotations

import argparse
import json
import os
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
from soar_paper.train import l1_loss


def frames(count: int) -> tuple[list[np.ndarray], str]:
    path = Path("data/synth/town/01")
    if path.is_dir():
        from soar.data.sequence import open_sequence

        seq = open_sequence(path)
        return [seq[i].points for i in range(0, len(seq), max(1, len(seq) // count))][:count], str(path)
    sc = ProceduralScene.make(seed=0)
    rng = np.random.default_rng(0)
    return [sc.scan(rng)[0] for _ in range(count)], "procedural scene"


def measure(name: str, scans: list[np.ndarray], steps: int) -> dict:
    model_cfg, geom = named_config(name)
    torch.manual_seed(0)
    net = SoarNet(model_cfg, geom, 50.0)
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    geos = [preprocess(p, geom) for p in scans]
    inputs = [to_tensors(g.as_arrays(), net.input_names) for g in geos]
    targets = [torch.zeros(len(g.coarse_xyz), 3) for g in geos]
    fwd_times, step_times = [], []
    for s in range(steps + 1):  # the first step warms up allocators and is not counted
        x, t = inputs[s % len(inputs)], targets[s % len(inputs)]
        t0 = time.perf_counter()
        loss = l1_loss(net(x), t)
        t1 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if s:
            fwd_times.append(t1 - t0)
            step_times.append(time.perf_counter() - t0)
    with torch.no_grad():
        t0 = time.perf_counter()
        for x in inputs[:3]:
            net(x)
        infer = (time.perf_counter() - t0) / min(3, len(inputs))
    return {
        "parameters": sum(p.numel() for p in net.parameters()),
        "tokens_per_level": np.mean([g.tokens_per_level for g in geos], axis=0).round().astype(int).tolist(),
        "frames_per_s": round(1.0 / float(np.mean(step_times)), 3),
        "forward_s": round(float(np.mean(fwd_times)), 3),
        "inference_s": round(infer, 3),
        "steps": steps,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--paper-steps", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    scans, source = frames(8)
    results = {}
    for name, steps in (("cpu", args.steps), ("paper", args.paper_steps)):
        results[name] = r = measure(name, scans, steps)
        print(f"{name:6s} {r['parameters']:>10,d} params  tokens {r['tokens_per_level']}  "
              f"{r['frames_per_s']:.2f} frames/s  forward {r['forward_s']:.2f} s  "
              f"inference {r['inference_s']:.2f} s")  # fmt: skip
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    out = {
        "command": f"python bench/train_throughput.py --threads {args.threads} --steps {args.steps} "
        f"--paper-steps {args.paper_steps}",
        "commit": commit,
        "data": source,
        "threads": args.threads,
        "load_average_1m": round(os.getloadavg()[0], 2),
        "results": results,
    }
    Path("bench/results").mkdir(parents=True, exist_ok=True)
    Path("bench/results/train_throughput.json").write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
