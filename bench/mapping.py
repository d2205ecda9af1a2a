"""Fast map building benchmark: per scene the build time by phase and the accuracy table.

Each run goes through the product command (`soar map build`), so the timings and metrics are
those a user gets; they are read back from the package's manifest. Runs:
  fast      the shipped encoder + a head on the feature buffer, per benchmark scene
  full      the paper protocol (the whole network) with the fast build's training time
  random    the fast pipeline on an untrained encoder (does pretraining help?)
  xyz       the fast pipeline with the xyz-input ablation encoder (untrained, as `random`)
Resumable: a run already in bench/results/mapping.json is skipped; the file is rewritten
after every run. The generalisation scene (a seed used nowhere else) is generated on demand.

    python bench/mapping.py                               # all scenes, fast + baselines
    python bench/mapping.py --scenes town --runs fast     # one scene, one run
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from soar.mappkg import json_safe

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results" / "mapping.json"
SOAR = [sys.executable, "-m", "soar.cli"]
GEN_DIR = ROOT / "data" / "synth-gen"
GEN_SEED = 7777  # soar.fastmap.synthframes.GENERALISATION_SEED: neither benchmark nor pretraining
ACCURACY = ("sr", "recall_5m", "rte_m", "rre_deg", "mean_t_m", "mean_r_deg", "median_t_m", "median_r_deg")


def scene_dir(scene: str) -> Path:
    if scene == "gen":
        d = GEN_DIR / "town"
        if not (d / "04").is_dir():
            cmd = [*SOAR, "data", "synth", "--out", str(GEN_DIR), "--scenes", "town", "--seed", str(GEN_SEED)]
            subprocess.run(cmd, check=True, cwd=ROOT)
        return d
    return ROOT / "data" / "synth" / scene


def run_build(scene: str, run: str, args: argparse.Namespace, budget_min: float | None) -> dict:
    map_id = f"bench-{scene}-{run}"
    out = Path(args.store) / map_id
    cmd = [*SOAR, "map", "build", "--scene", str(scene_dir(scene)), "--out", str(out)]
    cmd += ["--eval-every", str(args.eval_every), "--work", str(Path(args.work) / map_id)]
    if run == "full":
        cmd += ["--method", "full", "--minutes", f"{budget_min:.2f}"]
    else:
        cmd += ["--method", "fast", "--copies", str(args.copies), "--head-steps", str(args.head_steps)]
        cmd += {"fast": [], "random": ["--encoder", "random"], "xyz": ["--encoder", "random-xyz"]}[run]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    version = sorted(p for p in out.iterdir() if (p / "manifest.json").is_file())[-1]
    manifest = json.loads((version / "manifest.json").read_text())
    per_seq = manifest["evaluation"]["per_sequence"]
    return {
        "command": " ".join(cmd[2:]).replace(str(ROOT) + "/", ""),
        "wall_seconds": wall,
        "build_seconds": manifest["build_seconds"],
        "training": manifest.get("training", {}),
        "accuracy": {s: {k: v.get(k) for k in (*ACCURACY, "frames")} for s, v in per_seq.items()},
        "metrics": manifest["metrics"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="town,lab,campus,road,gen")
    ap.add_argument("--runs", default="fast,full,random,xyz")
    ap.add_argument("--xyz-scene", default="gen", help="The one scene of the xyz ablation.")
    ap.add_argument("--eval-every", type=int, default=4)
    ap.add_argument("--copies", type=int, default=1)
    ap.add_argument("--head-steps", type=int, default=3000)
    ap.add_argument("--store", default="/tmp/soar-bench-maps")
    ap.add_argument("--work", default="/tmp/soar-bench-runs")
    args = ap.parse_args()
    results = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {"scenes": {}}
    results["settings"] = {k: getattr(args, k) for k in ("eval_every", "copies", "head_steps")}
    for scene in args.scenes.split(","):
        done = results["scenes"].setdefault(scene, {})
        for run in args.runs.split(","):
            if run in done or (run == "xyz" and scene != args.xyz_scene):
                continue
            budget = None
            if run == "full":
                if "fast" not in done:
                    continue  # equal budget needs the fast build's time
                b = done["fast"]["build_seconds"]
                budget = (b.get("features", 0) + b.get("head", 0)) / 60.0
            print(f"== {scene} {run}", flush=True)
            done[run] = run_build(scene, run, args, budget)
            RESULTS.parent.mkdir(parents=True, exist_ok=True)
            RESULTS.write_text(json.dumps(json_safe(results), indent=2) + "\n")
            acc = done[run]["accuracy"]
            print(
                json.dumps(
                    {s: {k: a[k] for k in ("sr", "median_t_m", "median_r_deg")} for s, a in acc.items()}
                )
            )


if __name__ == "__main__":
    main()
