"""Writes sdk_points.npz: ouster-sdk's own XYZLut points for the firmware 1.12-1.14 metadata
files here that the SDK reads, so the SDK-free parser is checked against them without it.

Run once with ouster-sdk installed (1.0.1 made the vendored file): python make_sdk_points.py
"""

from pathlib import Path

import numpy as np
from ouster.sdk import core

HERE = Path(__file__).resolve().parent


def main() -> None:
    out = {}
    rng = np.random.default_rng(0)
    for path in sorted(HERE.glob("*.json")):
        try:
            info = core.SensorInfo(path.read_text())
        except Exception:  # one the SDK refuses (the tests check that ours refuses it too)
            continue
        h, w = info.format.pixels_per_column, info.format.columns_per_frame
        staggered = rng.integers(500, 60_000, (h, w)).astype(np.uint32)  # millimetres
        xyz = core.destagger(info, core.XYZLut(info, use_extrinsics=False)(staggered)).reshape(-1, 3)
        cells = np.sort(rng.choice(h * w, 256, replace=False))
        out[f"{path.stem}_cells"] = cells.astype(np.int32)
        out[f"{path.stem}_range_mm"] = core.destagger(info, staggered).reshape(-1)[cells]
        out[f"{path.stem}_xyz"] = xyz[cells]
    np.savez_compressed(HERE / "sdk_points.npz", **out)


if __name__ == "__main__":
    main()
