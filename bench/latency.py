"""End-to-end latency in process, one os1-128 scan at a time, split by stage.

    python bench/latency.py [--scans 12] [--threads 2]

For the `cpu` configuration (the bundled demo map when present, else random weights) and,
with random weights, the `paper` configuration: preprocess, inference and solver p50/p99
through the same loader the service uses (`soar.mappkg`). For `cpu` also what
onnxruntime's graph optimisations, thread counts and dynamic int8 quantisation buy, and
what int8 costs in accuracy (scene-coordinate drift against fp32, and SR on the demo scans
when the demo map is trained). Map size on disk for both. Writes bench/results/latency.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "latency.json"


def random_map(config: str, store: Path, voxel_size: float | None = None) -> Path:
    """Export a randomly initialised network of a named configuration as a map package."""
    from dataclasses import replace

    import torch

    from soar.export import export_map
    from soar.nn.config import named_config
    from soar.nn.model import SoarNet

    model_cfg, geom = named_config(config)
    if voxel_size is not None:
        geom = replace(geom, voxel_size=voxel_size)
    torch.manual_seed(0)
    net = SoarNet(model_cfg, geom, target_scale=150.0).eval()
    map_id = f"random-{config}" + (f"-v{round(voxel_size * 100)}" if voxel_size is not None else "")
    path, _ = export_map(net, geom, np.zeros(3), store, map_id, config_name=config)
    return path


def quantized_copy(src: Path, store: Path) -> Path:
    """The same map with its weights quantised to int8 (onnxruntime dynamic quantisation)."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    from soar.mappkg import read_manifest, write_map_package

    manifest = read_manifest(src)
    manifest["map_id"] = manifest["map_id"] + "-int8"
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "model.onnx"
        quantize_dynamic(str(src / "model.onnx"), str(out), weight_type=QuantType.QInt8)
        return write_map_package(store, manifest, out, version="int8")


def stage_stats(model, scans: list[np.ndarray]) -> dict:
    model.localize(scans[0])  # warm-up: first call pays allocation and optimisation
    rows = []
    for pts in scans:
        t0 = time.perf_counter()
        res = model.localize(pts)
        total = (time.perf_counter() - t0) * 1e3
        rows.append({**res.timings, "total_ms": total})
    out = {}
    for key in ("preprocess_ms", "inference_ms", "solver_ms", "total_ms"):
        vals = np.array([r[key] for r in rows])
        out[key.removesuffix("_ms")] = {
            "p50_ms": float(np.median(vals)),
            "p99_ms": float(np.percentile(vals, 99)),
        }
    return out


def coordinate_drift(a, b, scans: list[np.ndarray]) -> float:
    """Median distance between two maps' predicted scene coordinates on the same scans."""
    d = [np.linalg.norm(a.predict(p).dst - b.predict(p).dst, axis=1) for p in scans]
    return float(np.median(np.concatenate(d)))


def demo_sr(model) -> float | None:
    from soar.assets import demo_scans_dir
    from soar.data.sequence import open_sequence
    from soar.metrics import is_success, rotation_error, translation_error

    if not demo_scans_dir().is_dir():
        return None
    seq = open_sequence(demo_scans_dir())
    ok = []
    for i in range(len(seq)):
        f = seq[i]
        res = model.localize(f.points)
        ok.append(bool(is_success(translation_error(f.pose, res.pose), rotation_error(f.pose, res.pose))))
    return float(np.mean(ok))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scans", type=int, default=12)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()

    from soar.assets import demo_map_dir
    from soar.data.samples import simulate_scans
    from soar.mappkg import list_versions, load_map

    scans, _ = simulate_scans(args.scans, sensor_preset="os1-128", seed=3)
    print(
        f"{len(scans)} os1-128 scans, {np.mean([len(s) for s in scans]):.0f} points on average",
        file=sys.stderr,
    )
    tmp = Path(tempfile.mkdtemp(prefix="soar-latency-"))
    try:
        versions = list_versions(demo_map_dir().parent, demo_map_dir().name)
        if versions:
            cpu_dir, cpu_source = demo_map_dir() / versions[-1], "bundled demo map (trained)"
        else:
            cpu_dir, cpu_source = random_map("cpu", tmp), "random weights (no demo map yet)"
        paper_dir = random_map("paper", tmp)
        results: dict = {
            "command": "python bench/latency.py " + " ".join(sys.argv[1:]),
            "commit": subprocess.run(
                ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
            ).stdout.strip(),
            "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
            "scans": {
                "sensor": "os1-128",
                "count": len(scans),
                "points_mean": float(np.mean([len(s) for s in scans])),
            },
            "configs": {},
        }
        for name, path, source in (("cpu", cpu_dir, cpu_source), ("paper", paper_dir, "random weights")):
            model = load_map(path, threads=args.threads)
            stages = stage_stats(model, scans)
            results["configs"][name] = {
                "source": source,
                "parameters": model.manifest["model"].get("parameters"),
                "map_bytes": sum(p.stat().st_size for p in Path(path).iterdir()),
                "coarse_points_mean": float(np.mean([len(model.predict(s).src) for s in scans[:3]])),
                "stages": stages,
            }
            print(f"{name}: {json.dumps(stages)}", file=sys.stderr)
        # What onnxruntime's knobs buy on the cpu configuration.
        variants = {}
        for label, kwargs in (
            ("opt-all-2-threads", {"threads": 2, "optimize": True}),
            ("opt-all-1-thread", {"threads": 1, "optimize": True}),
            ("no-graph-opt-2-threads", {"threads": 2, "optimize": False}),
        ):
            variants[label] = stage_stats(load_map(cpu_dir, **kwargs), scans)["inference"]
        fp32 = load_map(cpu_dir, threads=args.threads)
        int8 = load_map(quantized_copy(cpu_dir, tmp), threads=args.threads)
        variants["int8-dynamic-2-threads"] = stage_stats(int8, scans)["inference"]
        results["cpu_inference_variants"] = variants
        results["int8"] = {
            "map_bytes": (int8.path / "model.onnx").stat().st_size,
            "fp32_map_bytes": (fp32.path / "model.onnx").stat().st_size,
            "median_coordinate_drift_m": coordinate_drift(fp32, int8, scans[:4]),
            "demo_sr_fp32": demo_sr(fp32) if versions else None,
            "demo_sr_int8": demo_sr(int8) if versions else None,
        }
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2) + "\n")
        print(json.dumps(results, indent=2))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
