"""Accuracy with the paper's protocol: train end to end per scene, evaluate the test flights.

    python bench/accuracy.py --minutes 60 [--scenes town,road] [--ablation-scene town]

For each (method, scene): `soar_paper.train` on sequences 01 and 02 within the stated wall-clock
budget, then `soar.evaluate` on 03 and 04 with the paper's RANSAC. Methods: `soar` (the
default network), and on one scene the ablations `xyz` (raw xyz input) and `softmax`
(softmax in the first layer). Resumable: a finished (method, scene) in the results file is
skipped, so rerunning continues where it stopped. Results go to
bench/results/accuracy.json after each run: method -> scene -> sequence -> metrics.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

from soar.buildsteps import SUMMARY_KEYS
from soar.mappkg import json_safe

RESULTS = Path(__file__).resolve().parent / "results" / "accuracy.json"
FIELDS = (*SUMMARY_KEYS, "frames")
ABLATIONS = {"soar": {}, "xyz": {"xyz_input": True}, "softmax": {"first_softmax": True}}


def run_one(method: str, scene: Path, args: argparse.Namespace, work: Path) -> dict:
    from soar_paper.evaluate import correspondence_frame
    from soar_paper.nn.config import named_config
    from soar_paper.nn.predict import TorchPredictor
    from soar_paper.train import SequenceFrames, TrainOptions, train

    from soar.data.sequence import open_sequence
    from soar.evaluate import evaluate_sequence

    model_cfg, geom_cfg = named_config(args.config, **ABLATIONS[method])
    source = SequenceFrames([scene / "01", scene / "02"])
    opts = TrainOptions(minutes=args.minutes, seed=0, threads=args.threads, cache_dir=str(work / "cache"))
    t0 = time.perf_counter()
    summary = train(source, model_cfg, geom_cfg, opts, work, resume=True)
    train_s = time.perf_counter() - t0
    predictor = TorchPredictor(work / "last.pt")
    out = {"_train_s": train_s, "_steps": predictor.ckpt.step, "_train_summary": summary}
    for seq in ("03", "04"):
        s, _ = evaluate_sequence(
            predictor, open_sequence(scene / seq), frame_fn=correspondence_frame(), every=args.every
        )
        out[seq] = {k: s.get(k) for k in FIELDS}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("data/synth"))
    ap.add_argument("--scenes", default="town,road")
    ap.add_argument("--ablation-scene", default="town")
    ap.add_argument("--minutes", type=float, default=60.0, help="training budget per (method, scene)")
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--every", type=int, default=1, help="evaluate every n-th test frame")
    ap.add_argument("--work", type=Path, default=Path("runs/accuracy"))
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()

    results = json.loads(args.out.read_text()) if args.out.is_file() else {}
    results.update(
        command="python bench/accuracy.py " + " ".join(sys.argv[1:]),
        commit=subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        ).stdout.strip(),
        protocol=(
            "paper protocol: end-to-end training per scene on 01+02, evaluation on 03+04 with "
            "RANSAC 0.6 m / edge 0.9 / 100k iterations / confidence 0.999"
        ),
        budget={
            "minutes_per_run": args.minutes,
            "config": args.config,
            "threads": args.threads,
            "eval_every": args.every,
            "machine": f"{platform.machine()}, CPU only",
        },
    )
    runs = [("soar", s) for s in args.scenes.split(",")]
    runs += [(m, args.ablation_scene) for m in ("xyz", "softmax")]
    for method, scene in runs:
        if scene in results.get(method, {}):
            print(f"skip {method}/{scene}: already in {args.out}", file=sys.stderr)
            continue
        print(f"== {method} on {scene}", file=sys.stderr)
        res = run_one(method, args.data / scene, args, args.work / f"{method}-{scene}")
        results.setdefault(method, {})[scene] = res
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(json_safe(results), indent=2, default=float) + "\n")
        print(
            json.dumps({method: {scene: {k: v for k, v in res.items() if k != "_train_summary"}}}, indent=2)
        )


if __name__ == "__main__":
    main()
