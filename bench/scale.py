"""Maps against area: build time, package size, training steps and query accuracy and time for
scenes of growing extent, single maps and tiled ones.

    python bench/scale.py --extents 320,640                 # generate (if missing), build, evaluate
    python bench/scale.py --extents 1000 --tile-size 500    # a tiled map: 2 x 2 tiles, 2 at a time
    python bench/scale.py --plot                            # docs/scale.png from the results

Each scene is `soar data synth --scenes town --extent E --seed 4242` (a seed no part of the
route was tuned on; frames and speed from `soar.data.flights.coverage`), built with the
product command (`soar map build`, with `--tile-size` for a tiled map), so build time, size
and the no-prior figures are those a user gets; they are read back from the manifest. A tiled
map is then evaluated again in process with a position prior (the frame's true position
plus noise of the prior's sigma, 100 m by default). Results: bench/results/scale.json,
"scenes" (other keys, e.g. "head" from the former bench/scale_head.py, are kept).

Takes: on 2 cores, roughly 10 min at 320 m, 15-25 min at 640 m, an hour or more at 1 km
(per tile about as long as a 320 m map, tiles two at a time).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results" / "scale.json"
PLOT = ROOT / "docs" / "scale.png"
SOAR = [sys.executable, "-m", "soar.cli"]
SEED = 4242


def _load() -> dict[str, Any]:
    return json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}


def _save(results: dict[str, Any]) -> None:
    from soar.mappkg import json_safe

    RESULTS.write_text(json.dumps(json_safe(results), indent=2, sort_keys=True) + "\n")


def scene_dir(kind: str, extent: float, seed: int) -> Path:
    root = ROOT / "data" / f"scale-{kind}-{extent:g}-{seed}"
    if not (root / kind / "04").is_dir():
        cmd = [*SOAR, "data", "synth", "--out", str(root), "--scenes", kind, "--extent", f"{extent:g}"]
        subprocess.run([*cmd, "--seed", str(seed)], check=True, cwd=ROOT)
    return root / kind


def package_mb(version: Path) -> float:
    return sum(p.stat().st_size for p in version.rglob("*") if p.is_file()) / 1e6


def _seq_rows(per_sequence: dict[str, Any]) -> dict[str, Any]:
    keys = ("sr", "median_t_m", "median_r_deg", "frames")
    return {
        name: {**{k: s.get(k) for k in keys}, "query_p50_ms": s.get("query_ms_p50")}
        for name, s in per_sequence.items()
    }


def with_prior(version: Path, scene: Path, seqs: list[str], every: int, sigma: float) -> dict[str, Any]:
    """Test frames through the tiled map with a position prior of ``sigma`` metres around the truth."""
    from soar.data.sequence import open_sequence
    from soar.evaluate import frame_prior
    from soar.mappkg import load_map
    from soar.metrics import is_success, rotation_error, translation_error
    from soar.pose.tracking import PosePrior

    model = load_map(version)
    rng = np.random.default_rng(0)
    out = {}
    for name in seqs:
        seq = open_sequence(scene / name)
        t_err, r_err, ms, tiles = [], [], [], []
        for i in range(0, len(seq), every):
            frame = seq[i]
            gravity, mode = frame_prior(frame, "imu")
            dx, dy = rng.normal(0, sigma, 2)
            prior = PosePrior((frame.pose[0, 3] + dx, frame.pose[1, 3] + dy, frame.pose[2, 3]), sigma)
            t0 = time.perf_counter()
            loc = model.localize(frame.points, gravity=gravity, gravity_mode=mode, pose_prior=prior)
            ms.append((time.perf_counter() - t0) * 1e3)
            tiles.append(len(loc.tiles))
            ok = loc.success
            t_err.append(float(translation_error(frame.pose, loc.pose)) if ok else math.inf)
            r_err.append(float(rotation_error(frame.pose, loc.pose)) if ok else math.inf)
        t, r = np.array(t_err), np.array(r_err)
        good = np.isfinite(t)
        out[name] = {
            "sr": float(is_success(t, r).mean()),
            "median_t_m": float(np.median(t[good])) if good.any() else None,
            "median_r_deg": float(np.median(r[good])) if good.any() else None,
            "frames": len(t),
            "query_p50_ms": float(np.median(ms)),
            "tiles_searched_mean": float(np.mean(tiles)),
        }
        print(f"  {name} prior {sigma:g} m: {json.dumps(out[name])}", flush=True)
    return out


def run_scene(extent: float, args: argparse.Namespace) -> dict[str, Any]:
    from soar.mappkg import list_versions, read_manifest

    scene = scene_dir(args.kind, extent, args.seed)
    map_id = f"scale-{args.kind}-{extent:g}"
    store = Path(args.store)
    tiled = args.tile_size > 0 and extent > args.tile_size
    cmd = [*SOAR, "map", "build", "--scene", str(scene), "--out", str(store / map_id)]
    cmd += ["--eval-every", str(args.eval_every), "--work", str(Path(args.work) / map_id)]
    if args.steps:
        cmd += ["--steps", str(args.steps)]
    if args.cell_dim:
        cmd += ["--cell-dim", str(args.cell_dim), "--sampled-cells", str(args.sampled_cells)]
    if tiled:
        cmd += ["--tile-size", f"{args.tile_size:g}", "--tile-overlap", f"{args.overlap:g}"]
        cmd += ["--workers", str(args.workers), "--staging", str(Path(args.work) / map_id / "tiles")]
    print(" ".join(cmd[2:]), flush=True)
    load_before = os.getloadavg()[0]  # timings compare only at the same load
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    version = store / map_id / list_versions(store, map_id)[-1]
    manifest = read_manifest(version)
    frames = len(list((scene / "01" / "scans").iterdir()))
    row: dict[str, Any] = {
        # Repo-relative, so the record names no machine's paths.
        "command": "soar " + " ".join(cmd[3:]).replace(str(ROOT) + "/", ""),
        "extent_m": extent,
        "area_km2": (extent / 1000) ** 2,
        "frames_per_sequence": frames,
        "tiles": len(manifest.get("tiles", [])) or 1,
        "build_s": wall,
        "build_phases_s": manifest.get("build_seconds"),
        "load_average_before": load_before,
        "model_mb": package_mb(version),
        "head": manifest.get("training", {}).get("head")
        or read_manifest(version / "tiles" / manifest["tiles"][0]["name"])["training"]["head"],
        "sequences": _seq_rows(manifest["evaluation"]["per_sequence"]),
    }
    if tiled:
        row["steps"] = [t["steps"] for t in manifest["tiles"]]
        row["cut_short"] = any(t["cut_short"] for t in manifest["tiles"])
        row["cells"] = [t["cells"] for t in manifest["tiles"]]
        row["workers"] = args.workers
        row["sequences_prior"] = with_prior(version, scene, ["03", "04"], args.eval_every, args.prior_sigma)
        row["prior_sigma_m"] = args.prior_sigma
    else:
        fit = manifest["training"]["fit"]
        row.update(steps=fit["steps"], cut_short=fit["cut_short"], cells=manifest["training"]["cells"])
        row["head_s"] = fit["seconds"]
    return row


def _full(r: dict[str, Any]) -> bool:
    """A map of the build's default training (6,000 steps a head), not a short test head."""
    steps = r["steps"] if isinstance(r["steps"], list) else [r["steps"]]
    return min(steps) >= 6000


def _groups(rows: list[dict[str, Any]]) -> list[tuple[str, str, list[dict[str, Any]]]]:
    """(label, style, rows) per kind of point: full or short heads, one map or tiles."""
    out = []
    for full in (True, False):
        for tiled in (False, True):
            part = [r for r in rows if _full(r) == full and (r["tiles"] > 1) == tiled]
            what = ("tiled" if tiled else "one map") + (
                ", 6,000-step heads" if full else ", 100-150-step heads"
            )
            style = ("s" if tiled else "o") + ("-" if full else ":")
            if part:
                out.append((what, style, part))
    return out


def plot(results: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted(results["scenes"].values(), key=lambda r: r["extent_m"])
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.8))

    def query_ms(r: dict[str, Any], runs: str = "sequences") -> float:
        return float(np.mean([s["query_p50_ms"] for s in r[runs].values()]))

    def worst_sr(r: dict[str, Any]) -> float:
        return 100 * min(s["sr"] for s in r.get("sequences_prior", r["sequences"]).values())

    metrics = [("build time (s)", lambda r: r["build_s"]), ("package (MB)", lambda r: r["model_mb"])]
    metrics += [("query p50 (ms)", query_ms), ("SR, worst test flight (%)", worst_sr)]
    for ax, (label, value) in zip(axes, metrics, strict=True):
        for name, style, part in _groups(rows):
            line = ax.plot([r["area_km2"] for r in part], [value(r) for r in part], style, label=name)[0]
            if label.startswith("query"):
                tiled = [r for r in part if "sequences_prior" in r]
                if tiled:
                    x = [r["area_km2"] for r in tiled]
                    ax.plot(
                        x,
                        [query_ms(r, "sequences_prior") for r in tiled],
                        "^",
                        color=line.get_color(),
                        label=name + ", 100 m prior",
                    )
            for r in part:
                ax.annotate(
                    f"{r['extent_m']:g} m" + (f", {r['tiles']} tiles" if r["tiles"] > 1 else ""),
                    (r["area_km2"], value(r)),
                )
        ax.set_xlabel("area (km²)")
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[2].legend(fontsize=7, loc="upper left")
    axes[3].set_ylim(0, 105)
    fig.suptitle(
        "town scenes, seed 4242, 2 CPU cores (python bench/scale.py; 6,000-step maps idle, short heads on a "
        "loaded machine; tiled SR with the 100 m prior)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(PLOT, dpi=110)
    print(f"wrote {PLOT}")


def table(results: dict[str, Any]) -> str:
    """The results as a Markdown table (docs/scale.md)."""
    head = "| scene | tiles | head | steps | build s | MB | flight | prior | SR | median (m / deg) | p50 ms |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    rows = sorted(results.get("scenes", {}).items(), key=lambda kv: (kv[1]["extent_m"], kv[1]["tiles"]))
    for _, r in rows:
        steps = r["steps"] if isinstance(r["steps"], int) else f"{min(r['steps'])}-{max(r['steps'])} per tile"
        layout = f"codes {r['head']['cell_dim']}" if r["head"].get("cell_dim") else "rows"
        runs = [("none", r["sequences"])]
        if "sequences_prior" in r:
            runs.append((f"{r['prior_sigma_m']:g} m", r["sequences_prior"]))
        for prior, seqs in runs:
            for name, s in sorted(seqs.items()):
                med = "-" if s["median_t_m"] is None else f"{s['median_t_m']:.3f} / {s['median_r_deg']:.3f}"
                lines.append(
                    f"| {r['extent_m']:g} m | {r['tiles']} | {layout} | {steps} | {r['build_s']:.0f} | "
                    f"{r['model_mb']:.1f} | {name} | {prior} | {100 * s['sr']:.0f} % | {med} | "
                    f"{s['query_p50_ms']:.0f} |"
                )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--extents", default="320,640")
    ap.add_argument("--kind", default="town")
    ap.add_argument("--seed", type=int, default=SEED)
    ap.add_argument("--tile-size", type=float, default=0.0, help="0: single maps")
    ap.add_argument("--overlap", type=float, default=100.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--steps", type=int, default=0, help="0: the build's default")
    ap.add_argument("--cell-dim", type=int, default=0, help="the head's cell codes (0: the build's default)")
    ap.add_argument("--sampled-cells", type=int, default=2048, help="with --cell-dim: sampled softmax")
    ap.add_argument("--eval-every", type=int, default=8)
    ap.add_argument("--prior-sigma", type=float, default=100.0)
    ap.add_argument("--store", default="/tmp/soar-scale-maps")
    ap.add_argument("--work", default="/tmp/soar-scale-runs")
    ap.add_argument("--force", action="store_true")
    ap.add_argument("--plot", action="store_true", help="only draw docs/scale.png from the results")
    ap.add_argument("--table", action="store_true", help="only print the results as Markdown")
    args = ap.parse_args()
    results = _load()
    if args.plot:
        plot(results)
        return
    if args.table:
        print(table(results))
        return
    scenes = results.setdefault("scenes", {})
    for extent in [float(e) for e in args.extents.split(",")]:
        key = f"{args.kind}-{extent:g}" + (f"-tiles{args.tile_size:g}" if 0 < args.tile_size < extent else "")
        key += f"-codes{args.cell_dim}" if args.cell_dim else ""
        key += f"-steps{args.steps}" if args.steps else ""
        if key in scenes and not args.force:
            continue
        scenes[key] = run_scene(extent, args)
        results["machine"] = (
            "2 CPU cores shared with other work while measured: times are not idle-machine times"
        )
        _save(results)
        print(key, json.dumps({k: v for k, v in scenes[key].items() if k != "build_phases_s"}), flush=True)


if __name__ == "__main__":
    main()
