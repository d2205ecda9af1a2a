"""Encoder features: do they tell places apart? Nearest-neighbour matching across flights.

A per-map head can only regress scene coordinates from features that differ between places.
This measures that directly, without training a head: features of the coarse points of a
benchmark scene's training flights (01, 02) form a database; each coarse point of test
frames (03) is matched to its nearest database feature (standardised, PCA-whitened to 99 %
of the variance), and the world distance between the two points is the match error. The
coverage line is the ceiling: the share of test points with any database point that close.
Encoders: the shipped one, an untrained one of the same config, files given with --encoder.

    .venv/bin/python bench/encoder_match.py [--scene town] [--encoder runs/encoder-ctx/encoder.pt]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from soar.fastmap.encoder import load_encoder, random_encoder
from soar.geometry import preprocess
from soar.nn.predict import to_tensors
from soar.train import SequenceFrames, world_targets

RESULTS = Path(__file__).resolve().parent / "results" / "encoder_match.json"
RADII = (1.0, 2.0, 5.0)


def features(net: torch.nn.Module, paths: list[Path], stride: int) -> tuple[np.ndarray, np.ndarray]:
    src = SequenceFrames(paths, stride)
    feats, world = [], []
    for i in range(len(src)):
        pts, pose = src.load(i)
        geo = preprocess(pts, net.geom)
        with torch.no_grad():
            feats.append(net.encode(to_tensors(geo.as_arrays(), net.input_names))[-1].numpy())
        world.append(world_targets(geo.coarse_xyz, pose, np.zeros(3)))
    return np.concatenate(feats), np.concatenate(world)


def match(db: np.ndarray, q: np.ndarray) -> np.ndarray:
    mu, sd = db.mean(0), db.std(0) + 1e-6
    dbn, qn = (db - mu) / sd, (q - mu) / sd
    sample = dbn[:: max(1, len(dbn) // 40000)]
    _, s, vt = np.linalg.svd(sample, full_matrices=False)
    k = int(np.searchsorted(np.cumsum(s**2) / (s**2).sum(), 0.99)) + 1
    proj = vt[:k].T / (s[:k] / np.sqrt(len(sample)))
    dbw, qw = torch.from_numpy(dbn @ proj).float(), torch.from_numpy(qn @ proj).float()
    return torch.cat([torch.cdist(qw[s : s + 1024], dbw).argmin(1) for s in range(0, len(qw), 1024)]).numpy()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="town")
    ap.add_argument("--data", default="data/synth")
    ap.add_argument("--db-stride", type=int, default=8, help="every Nth frame of 01 and 02")
    ap.add_argument("--query-stride", type=int, default=20, help="every Nth frame of 03")
    ap.add_argument("--encoder", action="append", default=[], help="more encoder files to measure")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from scipy.spatial import cKDTree

    scene = Path(args.data) / args.scene
    shipped = load_encoder()
    untrained = random_encoder(shipped.model_config, shipped.geometry_config)
    encoders = {"shipped": shipped, "untrained": untrained}
    encoders |= {p: load_encoder(p) for p in args.encoder}
    # earlier encoders' rows stay (keyed by name and checksum), so one file compares them all
    old = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    same = old.get("scene") == args.scene and old.get("db_stride") == args.db_stride
    results: dict[str, dict] = dict(old.get("encoders", {})) if same else {}
    for name, enc in encoders.items():
        t0 = time.perf_counter()
        net = enc.build()
        db, dbw = features(net, [scene / "01", scene / "02"], args.db_stride)
        q, qw = features(net, [scene / "03"], args.query_stride)
        err = np.linalg.norm(dbw[match(db, q)] - qw, axis=1)
        cover, _ = cKDTree(dbw).query(qw)
        row = {f"match_within_{r:g}m": float(np.mean(err < r)) for r in RADII}
        row |= {f"coverage_within_{r:g}m": float(np.mean(cover < r)) for r in RADII}
        row |= {"median_match_error_m": float(np.median(err)), "database_points": len(db)}
        row |= {"query_points": len(q), "sha256": enc.sha256, "encoder_steps": enc.extra.get("steps")}
        row["seconds"] = time.perf_counter() - t0
        results[f"{name} {enc.sha256[:8] or '(config of the shipped encoder)'}"] = row
        print(
            f"{name:>10}: match within 1/2/5 m {row['match_within_1m']:.3f} / {row['match_within_2m']:.3f} / "
            f"{row['match_within_5m']:.3f}  (coverage {row['coverage_within_1m']:.2f} / "
            f"{row['coverage_within_2m']:.2f} / {row['coverage_within_5m']:.2f}), "
            f"median {row['median_match_error_m']:.1f} m"
        )
    out = {
        "command": "python bench/encoder_match.py [--encoder FILE]",
        "scene": args.scene, "db_stride": args.db_stride, "query_stride": args.query_stride,
        "encoders": results,
    }  # fmt: skip
    RESULTS.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
