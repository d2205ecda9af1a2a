"""Copy a handful of held-out test scans into the bundled demo assets (native layout).

    python scripts/bundle_demo_scans.py data/demo/town/03 --count 8

Frames are spread evenly over the sequence; the sensor metadata travels with them.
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
    args = ap.parse_args()
    seq = open_sequence(args.sequence)
    picks = np.linspace(0, len(seq) - 1, args.count).round().astype(int)
    if args.out.exists():
        shutil.rmtree(args.out)
    sensor = json.loads((args.sequence / "sensor.json").read_text())
    with SequenceWriter(args.out, sensor) as writer:
        for i in picks:
            frame = seq[int(i)]
            writer.add(frame.points, frame.pose, frame.timestamp)
    (args.out / "SOURCE.txt").write_text(
        f"frames {picks.tolist()} of sequence {args.sequence.parent.name}/{args.sequence.name}\n"
    )
    print(f"wrote {len(picks)} scans to {args.out}")


if __name__ == "__main__":
    main()
