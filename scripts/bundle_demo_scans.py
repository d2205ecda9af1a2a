"""Copy a handful of held-out test scans into the bundled demo assets (native layout).

    python scripts/bundle_demo_scans.py data/demo/town/03 --count 8

Frames are spread evenly over the sequence; the sensor metadata travels with them. With
``--map`` the scans are localized once with that map and the outcome is recorded in
``expected.json``, which the bundled-map test holds the map to.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np

from soar.assets import demo_scans_dir
from soar.data.native import SequenceWriter
from soar.data.sequence import open_sequence


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sequence", type=Path, help="A test sequence the demo map was not trained on.")
    ap.add_argument("--count", type=int, default=8)
    ap.add_argument("--out", type=Path, default=demo_scans_dir())
    ap.add_argument(
        "--map", type=Path, default=None, help="Map (version dir or map dir) to record results with."
    )
    args = ap.parse_args()
    seq = open_sequence(args.sequence)
    picks = np.linspace(0, len(seq) - 1, args.count).round().astype(int)
    if args.out.exists():
        shutil.rmtree(args.out)
    sensor = json.loads((args.sequence / "sensor.json").read_text())
    with SequenceWriter(args.out, sensor) as writer:
        for i in picks:
            frame = seq[int(i)]
            imu = None if frame.gravity is None else (frame.gravity, frame.gravity_sigma_deg)
            writer.add(frame.points, frame.pose, frame.timestamp, imu)
    (args.out / "SOURCE.txt").write_text(
        f"frames {picks.tolist()} of sequence {args.sequence.parent.name}/{args.sequence.name}\n"
    )
    if args.map is not None:
        record_expected(args.out, args.map)
    print(f"wrote {len(picks)} scans to {args.out}")


def record_expected(scans_dir: Path, map_dir: Path) -> None:
    """Localize each bundled scan once and write the outcome to expected.json."""
    from soar.geometry.gravity import GravityPrior
    from soar.mappkg import open_map
    from soar.metrics import rotation_error, translation_error

    model = open_map(map_dir)
    seq = open_sequence(scans_dir)
    rows = []
    for i in range(len(seq)):
        frame = seq[i]
        prior = None if frame.gravity is None else GravityPrior(tuple(frame.gravity), frame.gravity_sigma_deg)
        res = model.localize(frame.points, gravity=prior)
        t = float(translation_error(frame.pose, res.pose))
        r = float(rotation_error(frame.pose, res.pose))
        rows.append(
            {
                "index": i,
                "solved": res.success,
                "t_err_m": t,
                "r_err_deg": r,
                "success": bool(t <= 5.0 and r <= 5.0),
                "inlier_ratio": res.inlier_ratio,
                "gravity_source": res.gravity_source,
            }
        )
    out = {"map_id": model.map_id, "map_version": model.version, "scans": rows}
    (scans_dir / "expected.json").write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
