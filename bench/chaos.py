"""What drones streaming through the router lose while a replica dies and the router restarts.

Starts the loopback fleet of deploy/smoke/fleet.py (three `soar serve` replicas of the demo map
behind HAProxy on deploy/haproxy.cfg unchanged); N drones, each hovering over one of the bundled
demo scans, stream it at 2 Hz (their clocks spread over the period) with soar_client's resumable
`localize_stream` while a prober calls gRPC Health/Check through the router every 100 ms. Mid-run
the replica that owns `demo` is killed -9 and restarted a few seconds later; then the router is
stopped softly (SIGUSR1) and started again. Reports scans sent, fixes answered, lost, duplicated,
the longest gap between answers per drone, the replica's restart time and health latency /
failures. Writes bench/results/chaos.json.

    .venv/bin/python bench/chaos.py                  # 16 drones, 60 s
    .venv/bin/python bench/chaos.py --drones 8 --seconds 40

Takes the run's --seconds plus about 20 s to start and stop the fleet.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from soar.assets import demo_scans_dir
from soar.data.sequence import open_sequence
from soar_client import Client, codec
from soar_client.prepare import prepare_query

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "deploy" / "smoke"))
from fleet import Fleet  # deploy/smoke is a directory of scripts, not a package

RESULTS = Path(__file__).resolve().parent / "results" / "chaos.json"
LOAD_BEFORE = os.getloadavg()


def scans(target: str) -> list[tuple[np.ndarray, tuple[Any, float]]]:
    """The demo scans prepared once for the map (cropped, voxel-downsampled) and decoded back to
    points: drones then stream with prepare=False, so the 2 cores go to the replicas, not to
    downsampling the same 8 scans over and over."""
    with Client(target) as c:
        info = c.get_map("demo")
    seq = open_sequence(demo_scans_dir())
    out = []
    for i in range(len(seq)):
        f = seq[i]
        pts = codec.decode(prepare_query(f.points, info).payload)
        out.append((pts, (tuple(f.gravity), f.gravity_sigma_deg)))
    return out


class Drone(threading.Thread):
    def __init__(self, n: int, target: str, data: list[Any], end: float, phase: float) -> None:
        super().__init__(daemon=True, name=f"drone-{n}")
        self.n, self.target, self.data, self.end = n, target, data, end
        self.phase = phase  # seconds into the 0.5 s period: drones' clocks are not in step
        self.sent: dict[str, float] = {}
        self.answers: list[tuple[str, float, bool]] = []  # request id, when, ok
        self.failures: list[str] = []  # streams that gave up (retry budget spent)
        self.errors: Counter[str] = Counter()  # scans answered with an error, by kind

    def feed(self, start: int) -> Any:
        # A fixed 2 Hz schedule: a scan the client could not take in time goes late, not skipped.
        t0 = time.monotonic() + (self.phase if start == 0 else 0.0)
        for k in range(start, 10**9):
            wait = t0 + (k - start) * 0.5 - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            if time.monotonic() >= self.end:
                return
            rid = f"d{self.n}-{k}"
            self.sent[rid] = time.monotonic()
            # Each drone holds its position over one demo scan: the 8 scans are 14 s of flight
            # apart, too far for a stream's own prior, so cycling them would make every fix a
            # global search, as no drone flying at 2 Hz needs.
            pts, gravity = self.data[self.n % len(self.data)]
            yield rid, pts, gravity

    def run(self) -> None:
        with Client(self.target) as client:
            while time.monotonic() < self.end:  # a stream that gives up is opened again
                try:
                    for item in client.localize_stream("demo", self.feed(len(self.sent)), prepare=False):
                        self.answers.append((item.request_id, time.monotonic(), item.ok))
                        if item.error is not None:
                            self.errors[f"{type(item.error).__name__} {item.error.code}"] += 1
                    return
                except Exception as exc:  # counted, then the drone carries on
                    self.failures.append(repr(exc)[:200])


def probe_health(target: str, end: float, out: list[float | None]) -> None:
    """Health/Check through the router every 100 ms: its latency in ms, None for a failure."""
    with Client(target, timeout=1.0, retries=0) as c:
        tick = time.monotonic()
        while tick < end:
            t = time.perf_counter()
            try:
                c.health()
                out.append((time.perf_counter() - t) * 1000.0)
            except Exception:  # any failure is what we count
                out.append(None)
            tick += 0.1
            time.sleep(max(0.0, tick - time.monotonic()))


def chaos(fleet: Fleet, seconds: float, events: dict[str, float]) -> None:
    """The faults, at fixed shares of the run so that drones stream before, between and after."""
    t0 = time.monotonic()
    router = fleet.router
    owner = httpx.get(f"{router.http}/v1/maps/demo", timeout=10).headers["x-soar-replica"]
    victim = fleet.replica(owner)
    time.sleep(seconds * 0.2)
    victim.kill()
    events["replica_killed_at_s"] = time.monotonic() - t0
    time.sleep(3.0)
    t = time.monotonic()
    victim.start()
    victim.wait_ready()
    events["replica_restart_s"] = time.monotonic() - t  # process start -> /readyz 200
    router.wait_states({owner: "UP"})
    events["replica_back_in_ring_s"] = time.monotonic() - t
    time.sleep(max(0.0, t0 + seconds * 0.6 - time.monotonic()))
    old = router.proc
    assert old is not None
    old.send_signal(signal.SIGUSR1)  # soft stop: listeners close, streams in flight go on
    events["router_stopped_at_s"] = time.monotonic() - t0
    time.sleep(1.0)
    t = time.monotonic()
    router.start()
    router.wait_states({r.name: "UP" for r in fleet.replicas})
    events["router_restart_s"] = time.monotonic() - t
    old.wait(30)  # the old one exits once its streams end, hard-stop-after (25 s) at most
    events["old_router_exit_s"] = time.monotonic() - t


def pct(xs: list[float], q: float) -> float:
    return float(np.percentile(xs, q)) if xs else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drones", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=60.0)
    args = ap.parse_args()
    fleet = Fleet(Path(tempfile.mkdtemp(prefix="soar-chaos-")), ["demo"], {})
    events: dict[str, float] = {}
    health: list[float | None] = []
    try:
        fleet.start()
        data = scans(fleet.router.grpc)
        end = time.monotonic() + args.seconds
        drones = [Drone(n, fleet.router.grpc, data, end, 0.5 * n / args.drones) for n in range(args.drones)]
        prober = threading.Thread(target=probe_health, args=(fleet.router.grpc, end, health), daemon=True)
        for th in [*drones, prober]:
            th.start()
        chaos(fleet, args.seconds, events)
        for d in drones:  # answers still owed after the end: the stream's 10 s budget, and some
            d.join(args.seconds + 30)
    except BaseException:
        fleet.dump_logs()
        raise
    finally:
        fleet.stop()
        fleet.remove()
    gaps = []
    for d in drones:
        times = sorted(t for _, t, ok in d.answers if ok)
        # A drone with fewer than two fixes went the whole run without one.
        gaps.append(float(max(np.diff(times))) if len(times) > 1 else args.seconds)
    counts = Counter(rid for d in drones for rid, _, _ in d.answers)
    ok_ms = [h for h in health if h is not None]
    report = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "load_avg_before": LOAD_BEFORE,
        "drones": args.drones,
        "seconds": args.seconds,
        "scans_sent": sum(len(d.sent) for d in drones),
        "fixes_answered": sum(ok for d in drones for _, _, ok in d.answers),
        "errors_answered": sum(not ok for d in drones for _, _, ok in d.answers),
        "error_kinds": dict(sum((d.errors for d in drones), Counter())),
        "lost": sum(rid not in counts for d in drones for rid in d.sent),
        "duplicated": sum(1 for c in counts.values() if c > 1),
        "streams_given_up": sum(len(d.failures) for d in drones),
        "stream_failures": sorted({f for d in drones for f in d.failures})[:5],
        "max_gap_s": max(gaps),
        "median_max_gap_s": statistics.median(gaps),
        **events,
        "health_checks": len(health),
        "health_failures": len(health) - len(ok_ms),
        "health_p50_ms": pct(ok_ms, 50),
        "health_p99_ms": pct(ok_ms, 99),
        "health_max_ms": max(ok_ms, default=float("nan")),
    }
    RESULTS.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
