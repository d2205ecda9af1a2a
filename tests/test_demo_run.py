"""`make demo` end to end: `soar serve` as a real process, every bundled scan over gRPC and over
REST (curl), the summary, and a clean stop on SIGTERM."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

from soar.assets import demo_scans_dir
from soar.data.sequence import open_sequence

# Starts a server process and localizes 2 x 8 scans (seconds): `make test-fast` leaves it out.
pytestmark = pytest.mark.slow


def test_the_demo_localizes_every_bundled_scan_both_ways_and_stops_cleanly() -> None:
    if shutil.which("curl") is None:
        pytest.skip("the demo's REST route sends its scans with curl")
    run = subprocess.run(
        [sys.executable, "-m", "soar.demo"], capture_output=True, text=True, timeout=300, check=False
    )
    assert run.returncode == 0, run.stdout + run.stderr
    out = run.stdout
    scans = len(open_sequence(demo_scans_dir()))
    assert out.count("│ gRPC │") == scans and out.count("│ curl │") == scans
    # The bundled scans are held-out frames the demo map localizes (tests/test_demo_map.py).
    assert "grpc: SR(5 m, 5 deg) 100%" in out and "rest: SR(5 m, 5 deg) 100%" in out
    assert "raw float32 scan:" in out and "server stopped (exit code 0)" in out
