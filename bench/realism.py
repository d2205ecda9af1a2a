"""Realism benchmark: maps built on the plain mapping flights, queried by test flights that hurt.

Per scene (generated with a seed used for no tuning) one map is built with the product command
(`soar map build`); its confidence is then calibrated in process with this tree's calibration
(``soar.cellmap.build.calibrate_cells``: held-out frames, mirrored decoys and perturbed copies),
so a map built before a calibration change is scored with the current one. The test flights
03 and 04 are flown again per axis level (`soar data synth --realism PRESET --sequences 03,04`,
docs/realism.md) and localized through the whole served route (``MapModel.localize``) with the
frame's IMU gravity, its per-point time and sweep motion where the level has them. Real survey
tiles (LAS/LAZ) are built with `soar map build --survey` and queried by their own test flights.

Per level: SR (5 m, 5 deg), median errors over solved frames, ECE (10 bins) and AUROC of the
served confidence, frames, query p50. Resumable: a row already in bench/results/realism.json is
skipped unless --force; the file is rewritten after every row. Reliability plots per axis go to
docs/realism_reliability_<axis>.png.

    python bench/realism.py --scenes campus,road --surveys data/tiles/bcts_1.laz,data/tiles/Megaplot.las
    python bench/realism.py --table          # the results as a Markdown table (and the plots)

Takes: a map build per scene (about 10 min on 2 busy cores with --build-minutes 4), about 1-2
minutes per level. The maps measured in bench/results/realism.json were built with a 4-minute
head (the time-capped build of the time), the survey maps with --build-minutes 4.
"""

from __future__ import annotations

import argparse
import hashlib
import inspect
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
RESULTS = ROOT / "bench" / "results" / "realism.json"
FRAMES_FILE = ROOT / "bench" / "results" / "realism_frames.json"
SOAR = [sys.executable, "-m", "soar.cli"]
SEED = 4242  # scenes generated with a seed used for no tuning

# (axis, level, realism preset, gravity mode, deskew)
LEVELS: list[tuple[str, str, str, str, bool]] = [
    # The most telling levels first, so a run cut short still covers every axis.
    ("imu_bias", "simulated IMU (0.2 deg)", "plain", "imu", True),
    ("imu_bias", "2 deg, sigma 0.3", "imu-bias-2", "imu", True),
    ("imu_bias", "5 deg, sigma 0.3", "imu-bias-5", "imu", True),
    ("no_gravity", "6-DoF, no gravity", "plain", "none", True),
    # A request without an IMU prior as served by default: levelled with the scan's own estimate,
    # then with the map's vertical (pipeline._level_from_map).
    ("no_gravity", "no IMU, the scan's own gravity (served default)", "plain", "scan", True),
    ("motion", "strong (15 m/s, 60 deg/s, 10 Hz), deskewed", "motion-strong", "imu", True),
    ("motion", "strong, not deskewed", "motion-strong", "imu", False),
    ("scene_change", "strong", "change-strong", "imu", True),
    ("sensor", "livox-avia on an os1-32-512 map", "sensor-livox-avia", "imu", True),
    ("sensor", "spin-16 on an os1-32-512 map", "sensor-spin-16", "imu", True),
    ("scene_change", "mild", "change-mild", "imu", True),
    ("imu_bias", "1 deg, sigma 0.3", "imu-bias-1", "imu", True),
    ("imu_bias", "3 deg, sigma 0.3", "imu-bias-3", "imu", True),
    ("imu_bias", "5 deg, honest sigma", "imu-bias-5-honest", "imu", True),
    ("imu_bias", "spikes to 4 deg", "imu-spikes", "imu", True),
    ("motion", "mild (5 m/s, 20 deg/s, 20 Hz), deskewed", "motion-mild", "imu", True),
    ("sensor", "os1-128 on an os1-32-512 map", "sensor-os1-128", "imu", True),
    ("altitude", "30-50 m", "altitude-low", "imu", True),
    ("altitude", "100-150 m", "altitude-high", "imu", True),
]


def run(cmd: list[str]) -> None:
    subprocess.run(cmd, check=True, cwd=ROOT)


def scene_map(kind: str, args: argparse.Namespace) -> tuple[Path, Path]:
    """(map directory, scene directory with the mapping flights) of a generated scene."""
    data = Path(args.data_root) / f"{kind}-{SEED}"
    scene = data / kind
    if not (scene / "04").is_dir():
        run([*SOAR, "data", "synth", "--out", str(data), "--scenes", kind, "--seed", str(SEED)])
    store = Path(args.store) / f"{kind}-{SEED}"
    if not store.is_dir():
        cap = ["--minutes", str(args.build_minutes)] if args.build_minutes else []
        run([*SOAR, "map", "build", "--scene", str(scene), "--out", str(store), *cap])
    return store, scene


def survey_map(tile: Path, args: argparse.Namespace) -> tuple[Path, Path]:
    map_id = "survey-" + tile.stem.lower().replace("_", "-")
    store = Path(args.store) / map_id
    work = Path(args.work) / map_id
    if not store.is_dir():
        cap = ["--minutes", str(args.build_minutes)] if args.build_minutes else []
        run([*SOAR, "map", "build", "--survey", str(tile), "--out", str(store), "--work", str(work), *cap])
    return store, work / "survey" / tile.stem


def level_data(kind: str, preset: str, args: argparse.Namespace) -> Path:
    out = Path(args.axes_root) / f"{kind}-{SEED}" / preset
    if not (out / kind / "04").is_dir():
        run([*SOAR, "data", "synth", "--out", str(out), "--scenes", kind, "--seed", str(SEED),
             "--frames", str(args.frames), "--sequences", "03,04", "--realism", preset,
             "--change-seed", "77"])  # fmt: skip
    return out / kind


def load_calibrated(store: Path, scene: Path, recalibrate: bool) -> tuple[Any, dict[str, Any]]:
    """The map, its confidence calibrated with this tree's calibration (in memory)."""
    from soar.cellmap.build import CellBuildOptions, calibrate_cells
    from soar.data import perturb
    from soar.mappkg import open_map
    from soar.pose import Confidence

    model = open_map(store)
    info: dict[str, Any] = {"version": model.version, "recalibrated": False}
    # the same map and calibration (its source): no need to redo it
    source = inspect.getsource(sys.modules[calibrate_cells.__module__]) + inspect.getsource(perturb)
    key = hashlib.sha256(source.encode()).hexdigest()[:12]
    cache = Path(store) / f"realism-calibration-{model.version}-{key}.json"
    if recalibrate and cache.is_file():
        saved = json.loads(cache.read_text())
        conf = [Confidence.from_dict(saved[k]) for k in ("confidence", "confidence_6dof")]
        model.use_confidence(*conf, float(saved["threshold"]))
        info.update(saved["info"])
        return model, info
    if recalibrate:
        t0 = time.perf_counter()
        opts = CellBuildOptions(
            holdout_every=int(model.manifest.get("training", {}).get("holdout_every", 10))
        )
        conf4, conf6, report, threshold = calibrate_cells(model, [scene / "01", scene / "02"], opts)
        model.use_confidence(conf4, conf6, threshold)  # what the pipeline serves
        info.update(recalibrated=True, threshold=threshold, calibration=report,
                    seconds=round(time.perf_counter() - t0, 1))  # fmt: skip
        cache.write_text(json.dumps({"confidence": conf4.to_dict(), "confidence_6dof": conf6.to_dict(),
                                     "threshold": threshold, "info": info}))  # fmt: skip
    info["threshold"] = model.confidence_threshold
    return model, info


def evaluate_level(model: Any, seq_dirs: list[Path], gravity: str, deskew: bool, every: int):
    from soar.data.sequence import open_sequence
    from soar.evaluate import evaluate_sequence

    frames: list[dict[str, Any]] = []
    for d in seq_dirs:
        _, recs = evaluate_sequence(
            model, open_sequence(d), every=every, gravity=gravity, deskew=deskew, progress=False
        )
        frames += recs
    return frames


def row_of(frames: list[dict[str, Any]], axis: str, level: str, scene: str) -> dict[str, Any]:
    from soar import metrics

    t = [math.nan if f["t_err"] is None else f["t_err"] for f in frames]
    r = [math.nan if f["r_err"] is None else f["r_err"] for f in frames]
    s = metrics.sequence_summary(t, r)
    conf = [float(f["pipeline_confidence"]) for f in frames]
    ok = [bool(f["success"]) for f in frames]
    cal = metrics.calibration_summary(conf, ok)
    total = [f["timings_ms"]["total"] for f in frames]
    localized = [f for f in frames if f["status"] == "localized"]
    corrected = sum(f.get("gravity_source") == "request_corrected" for f in frames)
    return {
        "axis": axis,
        "level": level,
        "scene": scene,
        "sr": s["sr"],
        "median_t_m": s["median_t_m"],
        "median_r_deg": s["median_r_deg"],
        "ece": cal["ece"],
        "auroc": cal["auroc"],
        "frames": len(frames),
        "query_p50_ms": float(np.median(total)),
        "localized": len(localized) / max(len(frames), 1),
        "localized_right": (sum(f["success"] for f in localized) / len(localized)) if localized else None,
        "corrected_gravity": corrected / max(len(frames), 1),
    }  # fmt: skip


def load_results() -> dict[str, Any]:
    if RESULTS.is_file():
        return json.loads(RESULTS.read_text())
    return {"axes": {}, "maps": {}, "meta": {}}


def save(results: dict[str, Any], frames: dict[str, Any]) -> None:
    from soar.package import json_safe

    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(json_safe(results), indent=1) + "\n")
    FRAMES_FILE.write_text(json.dumps(frames) + "\n")


def put_row(
    results: dict[str, Any], frames_store: dict[str, Any], frames: list[dict[str, Any]], *key: str
) -> dict[str, Any]:
    """The row of one (axis, level, scene) put into the results, its frames' confidence and
    outcome into the stored frames, both files saved; the row."""
    row = row_of(frames, *key)
    rows = results["axes"].setdefault(row["axis"], [])
    rows[:] = [r for r in rows if not (r["level"] == row["level"] and r["scene"] == row["scene"])]
    rows.append({k: v for k, v in row.items() if k != "axis"})
    frames_store["|".join(key)] = (
        [float(f["pipeline_confidence"]) for f in frames],
        [bool(f["success"]) for f in frames],
    )
    save(results, frames_store)
    return row


def has_row(results: dict[str, Any], axis: str, level: str, scene: str) -> bool:
    return any(r["level"] == level and r["scene"] == scene for r in results["axes"].get(axis, []))


def plots(frames: dict[str, Any]) -> None:
    from soar import metrics

    by_axis: dict[str, tuple[list[float], list[bool]]] = {}
    for key, (conf, ok) in frames.items():
        axis = key.split("|")[0]
        c, o = by_axis.setdefault(axis, ([], []))
        c += conf
        o += ok
    for axis, (conf, ok) in by_axis.items():
        if conf:
            metrics.plot_reliability(
                conf, ok, ROOT / "docs" / f"realism_reliability_{axis}.png", title=f"Confidence on {axis}"
            )


def table(results: dict[str, Any]) -> str:
    def f(v: Any, pct: bool = False, digits: int = 2) -> str:
        if v is None:
            return "-"
        return f"{100 * v:.1f} %" if pct else f"{v:.{digits}f}"

    lines = [
        "| axis | level | scene | SR | median t / r | ECE | AUROC | localized (right) | frames | query p50 |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for axis, rows in results["axes"].items():
        for r in rows:
            loc = f"{f(r.get('localized'), True)} ({f(r.get('localized_right'), True)})"
            lines.append(
                f"| {axis} | {r['level']} | {r['scene']} | {f(r['sr'], True)} | "
                f"{f(r['median_t_m'], digits=3)} m / {f(r['median_r_deg'])}° | {f(r['ece'], digits=3)} | "
                f"{f(r['auroc'], digits=3)} | {loc} | {r['frames']} | {f(r['query_p50_ms'], digits=0)} ms |"
            )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="campus,road")
    ap.add_argument("--surveys", default="", help="Comma-separated LAS/LAZ/PLY/PCD tiles.")
    ap.add_argument("--axes", default="", help="Only these axes (comma-separated).")
    ap.add_argument("--frames", type=int, default=60, help="Frames per test flight and level.")
    ap.add_argument("--levels", type=int, default=len(LEVELS), help="Only the first N levels of LEVELS.")
    ap.add_argument("--every", type=int, default=2, help="Evaluate every n-th test frame of a level.")
    ap.add_argument("--survey-every", type=int, default=4, help="Evaluate every n-th survey test frame.")
    ap.add_argument("--data-root", default=str(ROOT / "data" / "realism"))
    ap.add_argument("--axes-root", default=str(ROOT / "data" / "realism" / "axes"))
    ap.add_argument("--store", default=str(ROOT / "maps" / "realism"))
    ap.add_argument("--work", default=str(ROOT / "runs" / "realism"))
    ap.add_argument(
        "--build-minutes", type=float, default=None, help="Cap the head training of a map build (minutes)."
    )
    ap.add_argument("--no-recalibrate", action="store_true")
    ap.add_argument("--force", action="store_true")
    ap.add_argument("--table", action="store_true")
    args = ap.parse_args()
    results = load_results()
    frames_store: dict[str, Any] = json.loads(FRAMES_FILE.read_text()) if FRAMES_FILE.is_file() else {}
    if args.table:  # the table, and the reliability plots redrawn from the stored frames
        plots(frames_store)
        print(table(results))
        return
    commands = results.get("meta", {}).get("commands", [])
    results["meta"] = {
        "commands": [*commands, "python " + " ".join(sys.argv)],  # every run that added rows
        # The load average at the start says whether other work shared the cores with this run.
        "machine": f"{os.cpu_count()} CPU cores, load {os.getloadavg()[0]:.2f} at the start of the last run",
        "seed": SEED,
        "frames_per_flight": args.frames,
        "every": args.every,
        "survey_every": args.survey_every,
    }
    only = {a for a in args.axes.split(",") if a}
    for kind in [k for k in args.scenes.split(",") if k]:
        todo = [lv for lv in LEVELS[: args.levels] if (not only or lv[0] in only)]
        todo = [lv for lv in todo if args.force or not has_row(results, lv[0], lv[1], kind)]
        if not todo:
            continue
        store, scene = scene_map(kind, args)
        model, info = load_calibrated(store, scene, not args.no_recalibrate)
        results["maps"][kind] = info
        for axis, level, preset, gravity, deskew in todo:
            t0 = time.perf_counter()
            data = level_data(kind, preset, args)
            frames = evaluate_level(model, [data / "03", data / "04"], gravity, deskew, args.every)
            row = put_row(results, frames_store, frames, axis, level, kind)
            print(f"{kind:>8} {axis:>12} {level:<45} SR {row['sr']:.3f} ECE {row['ece']:.3f} "
                  f"AUROC {row['auroc'] if row['auroc'] == row['auroc'] else float('nan'):.3f} "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)  # fmt: skip
    for tile in [Path(t) for t in args.surveys.split(",") if t]:
        name = tile.stem
        if not args.force and has_row(results, "survey", "IMU gravity", name):
            continue
        store, scene = survey_map(tile, args)
        model, info = load_calibrated(store, scene, not args.no_recalibrate)
        results["maps"][name] = info
        for axis, level, gravity in (
            ("survey", "IMU gravity", "imu"),
            ("no_gravity", "6-DoF, no gravity", "none"),
        ):
            frames = evaluate_level(model, [scene / "03", scene / "04"], gravity, True, args.survey_every)
            row = put_row(results, frames_store, frames, axis, level, name)
            print(f"{name:>8} {axis:>12} {level:<45} SR {row['sr']:.3f} ECE {row['ece']:.3f}", flush=True)
    plots(frames_store)
    print(table(results))


if __name__ == "__main__":
    main()
