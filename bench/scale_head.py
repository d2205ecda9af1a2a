"""The cell head at scale: held-out accuracy against training steps, and step cost and size
against the number of cells, for each head layout. Feeds the choices in docs/scale.md.

    python bench/scale_head.py accuracy --scene data/synth/town      # variants x steps on one scene
    python bench/scale_head.py cost                                  # step time and size vs cells

`accuracy` extracts the build's rows (training frames, clean + one augmented pass) and the
held-out frames' rows (every 10th frame: the ones a build keeps for calibration) once, then
trains each variant from the same seed and reports top-1 / top-3 of the true cell on the
held-out rows. `cost` times training steps on random rows for growing cell counts (no
accuracy: the per-step arithmetic is what grows). Results go to bench/results/scale.json
under "head" (the rest of the file is kept). Takes: about 6,000 steps per variant, 6-25 min
each on 2 cores depending on the machine's load; `cost` a few minutes.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results" / "scale.json"

# name -> (HeadConfig overrides, HeadTraining overrides)
VARIANTS: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {
    "rows": (
        {},
        {},
    ),  # today's layout: a classifier row and an embedding of the width per cell, every cell per step
    "codes128-sampled2048": ({"cell_dim": 128}, {"sampled_cells": 2048}),
    "codes128": ({"cell_dim": 128}, {}),
}


def _load() -> dict[str, Any]:
    return json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}


def _save(results: dict[str, Any]) -> None:
    from soar.mappkg import json_safe

    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(json_safe(results), indent=2, sort_keys=True) + "\n")


def _rows(scene: Path, holdout_every: int = 10) -> tuple[Any, Any]:
    from soar.cellmap.build import CellBuildOptions, _frames
    from soar.cellmap.dataset import extract_rows

    opts = CellBuildOptions()
    paths = [scene / s for s in ("01", "02")]
    train = extract_rows(_frames(paths, holdout_every, held_out=False), opts.descriptors, copies=2, seed=0)
    held = extract_rows(_frames(paths, holdout_every, held_out=True), opts.descriptors, copies=1, seed=0)
    return train, held


def _head(rows: Any, head_over: dict[str, Any], seed: int = 0) -> tuple[Any, Any, np.ndarray, np.ndarray]:
    import torch

    from soar.cellmap.cells import CellGrid
    from soar.cellmap.head import CellHead, HeadConfig

    centre = rows.world.mean(axis=0)
    grid = CellGrid.fit(rows.world - centre, 12.0)
    classes = grid.classify(rows.world - centre)
    offsets = grid.offsets(rows.world - centre, classes)
    torch.manual_seed(seed)
    f = rows.features
    head = CellHead(
        f.shape[1], grid.num_classes, grid.ref, grid.size, f.mean(0), f.std(0) + 1e-3, HeadConfig(**head_over)
    )
    return head, grid, classes, offsets


def head_bytes(head: Any) -> dict[str, int]:
    """fp32 bytes of the per-cell weights and of the rest."""
    per_cell = {"classify.weight", "classify.bias", "embed.weight", "codes", "code_bias"}
    cells = sum(p.numel() for n, p in head.named_parameters() if n in per_cell)
    rest = sum(p.numel() for n, p in head.named_parameters() if n not in per_cell)
    return {"per_cell_bytes": 4 * cells, "shared_bytes": 4 * rest}


def accuracy(args: argparse.Namespace) -> None:
    from soar.cellmap.head import HeadTraining, topk_hit_rate, train_head

    t0 = time.perf_counter()
    train, held = _rows(Path(args.scene))
    print(f"rows: {len(train)} training, {len(held)} held out ({time.perf_counter() - t0:.0f} s)", flush=True)
    results = _load()
    out = results.setdefault("head", {}).setdefault("accuracy", {})
    out["scene"] = str(args.scene)
    out["rows"] = {"train": len(train), "held_out": len(held)}
    runs = out.setdefault("runs", {})
    for name in args.variants.split(","):
        head_over, train_over = VARIANTS[name]
        for steps in [int(s) for s in args.steps.split(",")]:
            key = f"{name}@{steps}"
            if key in runs and not args.force:
                continue
            head, grid, classes, offsets = _head(train, head_over)
            held_classes = grid.classify(held.world - train.world.mean(axis=0))
            keep = held_classes >= 0  # held-out anchors in a cell no training anchor reached: no class
            opts = HeadTraining(steps=steps, max_minutes=args.max_minutes, **train_over)
            log = train_head(train.features, classes, offsets, head, opts, progress=False)
            hit = topk_hit_rate(head, held.features[keep], held_classes[keep])
            fit = topk_hit_rate(head, train.features[::20], classes[::20])
            runs[key] = {
                "cells": grid.num_classes,
                "steps": log["steps"],
                "cut_short": log["cut_short"],
                "seconds": log["seconds"],
                "steps_per_s": log["steps_per_s"],
                "held_out": hit,
                "train": fit,
                **head_bytes(head),
            }
            print(key, json.dumps(runs[key]), flush=True)
            out["command"] = "python bench/scale_head.py accuracy " + " ".join(sys.argv[2:])
            out["machine"] = "2 cores shared with other work: times are not idle-machine times"
            _save(results)


def cost(args: argparse.Namespace) -> None:
    """Step time against cells on random rows (the arithmetic only: accuracy is `accuracy`'s)."""
    from types import SimpleNamespace

    from soar.cellmap.head import HeadTraining, train_head

    rng = np.random.default_rng(0)
    results = _load()
    # A fresh record per run: entries of an earlier run on another load would read as this one's.
    out = results.setdefault("head", {})["cost"] = {}
    out["command"] = "python bench/scale_head.py cost " + " ".join(sys.argv[2:])
    # The step times are only comparable at the same load: the 1-minute load average before.
    out["load_average_before"] = os.getloadavg()[0]
    rows_n = 40_000
    for cells in [int(c) for c in args.cells.split(",")]:
        side = int(np.ceil(np.sqrt(cells)))
        ij = rng.integers(0, side, (rows_n, 2))
        world = np.column_stack([ij * 12.0 + 6.0, rng.normal(0, 3, rows_n)])
        rows = SimpleNamespace(features=rng.random((rows_n, 110), dtype=np.float32), world=world)
        for name in args.variants.split(","):
            head_over, train_over = VARIANTS[name]
            head, grid, classes, offsets = _head(rows, head_over)
            opts = HeadTraining(steps=args.steps, warmup=5, **train_over)
            train_head(
                rows.features,
                classes,
                offsets,
                head,
                HeadTraining(steps=3, warmup=1, **train_over),
                progress=False,
            )
            log = train_head(rows.features, classes, offsets, head, opts, progress=False)
            key = f"{name}@{grid.num_classes}"
            out[key] = {
                "cells": grid.num_classes,
                "ms_per_step": 1e3 * log["seconds"] / log["steps"],
                **head_bytes(head),
            }
            print(key, json.dumps(out[key]), flush=True)
            _save(results)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("accuracy")
    a.add_argument("--scene", default=str(ROOT / "data" / "synth" / "town"))
    a.add_argument("--variants", default="codes128-sampled2048,rows")
    a.add_argument("--steps", default="6000,3000")
    a.add_argument("--max-minutes", type=float, default=60.0)
    a.add_argument("--force", action="store_true")
    c = sub.add_parser("cost")
    c.add_argument("--cells", default="1300,5000,20000")
    c.add_argument("--variants", default="rows,codes128,codes128-sampled2048")
    c.add_argument("--steps", type=int, default=30)
    args = ap.parse_args()
    accuracy(args) if args.cmd == "accuracy" else cost(args)


if __name__ == "__main__":
    main()
