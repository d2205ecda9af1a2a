"""The RoboSense reader against RoboSense's own decoder: rs_driver (BSD-3, github.com/RoboSense-LiDAR/
rs_driver, header-only) built here from its source around tests/support/rs_driver_decode.cpp, fed the
captures test_robosense_reader writes, every model, single and dual return, a non-nominal beam table
and far returns. Runs where ``RS_DRIVER_SRC`` names rs_driver's ``src`` folder and g++ is installed:

    RS_DRIVER_SRC=/path/to/rs_driver/src .venv/bin/pytest -q tests/client/test_robosense_rs_driver.py

rs_driver cuts each channel's azimuth and RS16/RS32 angles to whole 0.01 deg, which the reader does not:
up to about 2.4 mm at 10-12 m, 0.01 deg of arc further out; it keeps a dual return's repeated second
return and the partial first turn, which the reader drops."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from soar_client.robosense import RoboSenseRecording

sys.path.insert(0, str(Path(__file__).parent))
from test_robosense_reader import LASERS, _beams, _capture

SRC = os.environ.get("RS_DRIVER_SRC")
pytestmark = pytest.mark.skipif(
    not SRC or not shutil.which("g++"), reason="needs RS_DRIVER_SRC (rs_driver's src folder) and g++"
)
TYPES = {"RS16": "RS16", "RS32": "RS32", "Bpearl": "RSBP", "Bpearl V4": "RSBP", "Helios": "RSHELIOS"}
TYPES["Helios-16P"] = "RSHELIOS_16P"
POINT = np.dtype([("f", "<u4"), ("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("t", "<f8"), ("ring", "<u2")])


@pytest.fixture(scope="module")
def rs_driver(tmp_path_factory: pytest.TempPathFactory) -> Path:
    exe = tmp_path_factory.mktemp("rs_driver") / "decode"
    harness = Path(__file__).parents[1] / "support" / "rs_driver_decode.cpp"
    subprocess.run(["g++", "-O2", "-std=c++14", f"-I{SRC}", "-o", str(exe), str(harness)], check=True)
    return exe


@pytest.mark.parametrize("model", list(LASERS))
@pytest.mark.parametrize("case", ["single", "dual", "odd-beams", "far"])
def test_the_reader_gives_rs_drivers_points_and_times(
    tmp_path: Path, rs_driver: Path, model: str, case: str
) -> None:
    n = LASERS[model]
    kw: dict = {"dual": case == "dual", "range_m": 100.0 if case == "far" else 10.0}
    if case == "odd-beams":
        kw["vert"] = _beams(model, 0.37) if n == 16 else _beams(model) + np.linspace(-0.5, 0.5, 32)
    pcap = _capture(tmp_path / "rs.pcap", model, **kw)
    ours = [scan for _, scan in RoboSenseRecording(pcap).frames()]
    out = tmp_path / "rs.bin"
    subprocess.run([str(rs_driver), TYPES[model], str(pcap), str(out)], env={"TZ": "UTC"}, check=True)
    theirs = np.fromfile(out, POINT)
    whole = theirs[theirs["f"] == 1]  # its frame 0 is the partial turn from 90 deg, which the reader drops
    xyz = np.stack([whole["x"], whole["y"], whole["z"]], -1).astype(np.float64)
    keep = ~np.isnan(xyz).any(1)
    if case == "dual":  # the reader drops a second return that repeats the first
        pairs = xyz.reshape(-1, 2, n, 3)
        keep.reshape(-1, 2, n)[:, 1] &= ~(pairs[:, 1] == pairs[:, 0]).all(-1)
    assert len(ours) == 1 and keep.sum() == len(ours[0].points)
    off_mm = np.linalg.norm(xyz[keep] - ours[0].points, axis=1) * 1000
    assert off_mm.max() < (30.0 if case == "far" else 3.0)  # 0.01 deg of arc: 1.7 mm at 10 m, 17 at 100
    t = whole["t"][keep] - whole["t"][keep].min()
    assert ours[0].times is not None and np.abs(t - ours[0].times).max() < 1e-6
    print(
        f"{model} {case}: {len(off_mm)} points, max {off_mm.max():.2f} mm, median {np.median(off_mm):.2f} mm"
    )
