"""Map building and localization benchmark: per scene the build and its accuracy.

Each map is built with the product command (`soar map build`, the default cell route), so the
build time and the IMU-gravity figures are those a user gets; they are read back from the
package's manifest. The built map is then evaluated in process on the same test frames with
gravity from the scan, without gravity (6-DoF), and without the surface refinement (the
head + RANSAC alone). The peers measured on the same frames (Open3D FPFH + RANSAC against the
training flights' cloud, an L1 regression head on the same descriptors) stay in the results
and the table; their study left the tree (`git show c7dd963:bench/peers.py`, run by
`git show c7dd963:bench/mapping.py`) and a rebuild keeps them. Resumable: a scene already in
bench/results/mapping.json is skipped unless --force; the file is rewritten after every scene.

    python bench/mapping.py                                  # all scenes
    python bench/mapping.py --scenes town                    # one scene
    python bench/mapping.py --table                          # the results as Markdown tables

Takes: about 8 minutes per scene on 2 cores.
(A scene: the 4-minute head, the build's own evaluation and three more evaluations.)

Scenes: lab, campus, town, road of `soar data synth` (seed 0), and the generalisation scenes
`gen-town` (town, seed 7777) and `gen-campus` (campus, seed 9001), used for no tuning.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results" / "mapping.json"
SOAR = [sys.executable, "-m", "soar.cli"]
GEN = {"gen-town": ("town", 7777), "gen-campus": ("campus", 9001)}
PER_SEQ = ("sr", "median_t_m", "median_r_deg", "frames", "query_ms_p50", "recall_5m", "mean_t_m")


def scene_dir(scene: str) -> Path:
    if scene in GEN:
        kind, seed = GEN[scene]
        root = ROOT / "data" / f"synth-{scene}"
        if not (root / kind / "04").is_dir():
            cmd = [*SOAR, "data", "synth", "--out", str(root), "--scenes", kind, "--seed", str(seed)]
            subprocess.run(cmd, check=True, cwd=ROOT)
        return root / kind
    return ROOT / "data" / "synth" / scene


def _seq_row(s: dict[str, Any]) -> dict[str, Any]:
    row = {k: s.get(k) for k in PER_SEQ}
    row["query_p50_ms"] = row.pop("query_ms_p50")
    return row


def build(scene: str, args: argparse.Namespace) -> tuple[dict[str, Any], Path]:
    map_id = f"bench-{scene}"
    out = Path(args.store) / map_id
    cmd = [*SOAR, "map", "build", "--scene", str(scene_dir(scene)), "--out", str(out)]
    cmd += ["--eval-every", str(args.eval_every), "--work", str(Path(args.work) / map_id)]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    version = sorted(p for p in out.iterdir() if (p / "manifest.json").is_file())[-1]
    manifest = json.loads((version / "manifest.json").read_text())
    files = manifest.get("files", {})
    row = {
        "command": " ".join(["soar", *cmd[3:]]).replace(str(ROOT) + "/", ""),
        "build_s": wall,
        "build_phases_s": manifest["build_seconds"],
        "model_mb": (manifest["model"]["bytes"] + sum(f["bytes"] for f in files.values())) / 1e6,
        "model_onnx_mb": manifest["model"]["bytes"] / 1e6,
        "surface_mb": sum(f["bytes"] for f in files.values()) / 1e6,
        "cells": manifest["training"].get("cells"),
        "head_fit": manifest["training"].get("fit"),
        "sequences": {s: _seq_row(v) for s, v in manifest["evaluation"]["per_sequence"].items()},
    }
    return row, version


def variants(version: Path, scene: str, args: argparse.Namespace) -> dict[str, Any]:
    """The built map on the same frames: gravity from the scan, none (6-DoF), and no refinement."""
    from soar.data.sequence import open_sequence
    from soar.evaluate import evaluate_sequence
    from soar.mappkg import load_map

    model = load_map(version)
    seqs = [open_sequence(scene_dir(scene) / s) for s in ("03", "04")]
    out: dict[str, Any] = {}
    for name, gravity, refine in (
        ("gravity_scan", "scan", True),
        ("no_gravity_6dof", "none", True),
        ("imu_no_refine", "imu", False),
    ):
        surface = model.pipeline.surface
        if not refine:
            model.pipeline.surface = None
        every = args.eval_every if gravity != "none" else 2 * args.eval_every
        out[name] = {
            s.name: _seq_row(evaluate_sequence(model, s, every=every, gravity=gravity, progress=False)[0])
            for s in seqs
        }
        model.pipeline.surface = surface
        print(f"   {name}: " + json.dumps({k: (v["sr"], v["median_t_m"]) for k, v in out[name].items()}))
    return out


def _f(v: Any, pct: bool = False, nd: int = 2) -> str:
    if v is None:
        return "-"
    return f"{100 * v:.0f} %" if pct else f"{v:.{nd}f}"


def table(results: dict[str, Any]) -> str:
    """Markdown: per scene and test flight the map's figures, its variants and the peers."""
    out = [
        "| scene | flight | build s | MB | SR imu | median imu (m / °) | query p50 ms | SR scan "
        "| SR no gravity | SR imu, no refine | median no refine (m / °) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for scene, row in results["scenes"].items():
        v = row.get("variants", {})
        for seq, s in row["sequences"].items():
            nr = v.get("imu_no_refine", {}).get(seq, {})
            out.append(
                f"| {scene} | {seq} | {row['build_s']:.0f} | {row['model_mb']:.1f} | {_f(s['sr'], True)} "
                f"| {_f(s['median_t_m'], nd=3)} / {_f(s['median_r_deg'], nd=3)} "
                f"| {_f(s['query_p50_ms'], nd=0)} "
                f"| {_f(v.get('gravity_scan', {}).get(seq, {}).get('sr'), True)} "
                f"| {_f(v.get('no_gravity_6dof', {}).get(seq, {}).get('sr'), True)} "
                f"| {_f(nr.get('sr'), True)} | {_f(nr.get('median_t_m'))} / {_f(nr.get('median_r_deg'))} |"
            )
    peers = [(k, r["peers"]) for k, r in results["scenes"].items() if "peers" in r]
    if peers:
        out += [
            "",
            "| scene | flight | peer | frames | SR | median (m / °) | query p50 ms | map MB |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for scene, p in peers:
            rows = [("L1 regression head, 4-DoF", p["l1_regression_head"]["sequences"], None)]
            fp = p["open3d_fpfh"]
            rows += [("FPFH + RANSAC, 6-DoF", fp["sequences"]["6dof"], fp["map_mb"])]
            rows += [("FPFH + 4-DoF RANSAC, gravity", fp["sequences"]["4dof_gravity"], fp["map_mb"])]
            for name, seqs, mb in rows:
                for seq, s in seqs.items():
                    out.append(
                        f"| {scene} | {seq} | {name} | {s['frames']} | {_f(s['sr'], True)} "
                        f"| {_f(s['median_t_m'])} / {_f(s['median_r_deg'])} | {_f(s['query_p50_ms'], nd=0)} "
                        f"| {_f(mb, nd=1)} |"
                    )
    return "\n".join(out)


def main() -> None:
    from soar.mappkg import json_safe

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="lab,campus,town,road,gen-town,gen-campus")
    ap.add_argument("--eval-every", type=int, default=4, help="every n-th test frame (200 per sequence)")
    ap.add_argument(
        "--variants-only", action="store_true", help="re-measure the variants of the maps already built"
    )
    ap.add_argument("--force", action="store_true")
    ap.add_argument("--table", action="store_true", help="print the results as Markdown and stop")
    ap.add_argument("--store", default="/tmp/soar-bench-maps")
    ap.add_argument("--work", default="/tmp/soar-bench-runs")
    args = ap.parse_args()
    results = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    if args.table:
        print(table(results))
        return
    if "method" not in results or results.get("method") != "cells":
        results = {"method": "cells", "previous": results, "scenes": {}}
    results["settings"] = {**results.get("settings", {}), "eval_every": args.eval_every}
    results["command"] = "python bench/mapping.py"
    for scene in args.scenes.split(","):
        if args.variants_only:
            if scene in results["scenes"]:
                print(f"== {scene} variants", flush=True)
                out = Path(args.store) / f"bench-{scene}"
                version = sorted(p for p in out.iterdir() if (p / "manifest.json").is_file())[-1]
                fresh = json.loads(RESULTS.read_text())  # another run may have added peers meanwhile
                fresh["scenes"][scene]["variants"] = variants(version, scene, args)
                RESULTS.write_text(json.dumps(json_safe(fresh), indent=1) + "\n")
            continue
        if scene in results["scenes"] and not args.force:
            continue
        print(f"== {scene}", flush=True)
        row, version = build(scene, args)
        print(
            "   imu: "
            + json.dumps(
                {k: (v["sr"], v["median_t_m"], v["median_r_deg"]) for k, v in row["sequences"].items()}
            )
        )
        row["variants"] = variants(version, scene, args)
        if "peers" in results["scenes"].get(scene, {}):
            row["peers"] = results["scenes"][scene]["peers"]  # a rebuild keeps the peers measured before
        results["scenes"][scene] = row
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.write_text(json.dumps(json_safe(results), indent=1) + "\n")


if __name__ == "__main__":
    main()
