"""Bytes on the wire per scan for each encoding, encode time on one core, and the demo map's
success rate with each encoding (decode, then localize).

    .venv/bin/python bench/client.py [--frames 6] [--sr-frames 12]

Scans: the simulator's os1-128 (128 x 1024) flying over a generated scene, as organized
range images (the simulator returns each point's beam and column). Every ratio is against
raw float32 of the same full scan. "prepared" rows first crop to the useful range and
voxel-average at the map's voxel size (0.3 m), as the client does before sending. Writes
bench/results/client.json.

Its "real" section (``--real-only`` runs just that one): one frame of each vendored Ouster
recording (tests/data/ouster: OS-0/1/2-128, read with ouster-sdk), each encoding's bytes,
ratio against raw float32 of the points it returns (and of the full scan), encode ms on
one core and the largest distance of a decoded point from the SDK's nearest point.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, as on a companion computer
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from soar_client import codec
from soar_client.ouster import OusterRecording
from soar_client.prepare import Prepared, prepare_query
from soar_client.results import MapInfo

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "results" / "client.json"


def simulate_os1_128(frames: int, seed: int) -> tuple[list[np.ndarray], object]:
    """Organized (128, 1024, 3) scans, empty cells zero, from a generated scene and flight."""
    from soar.data.flights import default_plans, fly
    from soar.data.lidar import LidarSimulator
    from soar.data.scenes import KINDS, build_scene
    from soar.data.sensor import preset
    from soar.data.synth import ground_datum

    scene = build_scene(KINDS[0], seed, 320.0)
    sensor = preset("os1-128")
    sim = LidarSimulator(scene.vertices, scene.faces, sensor)
    plan = default_plans(np.random.default_rng([seed, 0, 1]))["03"]
    body, _ = fly(plan, np.random.default_rng([seed, 7]), scene.extent / 2, ground_datum(scene), frames, 0.2)
    poses = body @ sensor.mount_transform
    rngs = [np.random.default_rng([seed, 9, k]) for k in range(frames)]
    grids = []
    for pts, bc in sim.scan_batch(poses, rngs, return_index=True):
        g = np.zeros((sensor.beams, sensor.columns, 3), np.float32)
        g[bc[:, 0], bc[:, 1]] = pts
        grids.append(g)
    return grids, sensor


def organize(points: np.ndarray, sensor: object) -> np.ndarray | None:
    """Put an unorganized scan of a known spinning sensor back on its (beam, column) grid."""
    p = points.astype(np.float64) @ sensor.mount_rotation  # sensor -> LiDAR frame
    r = np.linalg.norm(p, axis=1)
    el = np.degrees(np.arcsin(p[:, 2] / r))
    els = sensor.elevations_deg
    beam = np.clip(
        np.rint((el - els[0]) / ((els[-1] - els[0]) / max(sensor.beams - 1, 1))), 0, sensor.beams - 1
    )
    col = np.rint(np.arctan2(p[:, 1], p[:, 0]) / (2 * np.pi / sensor.columns)).astype(int) % sensor.columns
    g = np.zeros((sensor.beams, sensor.columns, 3), np.float32)
    flat = beam.astype(int) * sensor.columns + col
    if len(np.unique(flat)) != len(flat):
        return None
    g.reshape(-1, 3)[flat] = points
    return g


def timed_cpu(fn: Callable[[], Prepared], repeats: int = 5) -> tuple[Prepared, float, float]:
    """Best wall ms and best CPU ms (this process, one thread) of ``repeats`` runs: on a
    shared machine the CPU time leaves out the waits for a core that others hold."""
    wall = cpu = float("inf")
    out = None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall = min(wall, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    assert out is not None
    return out, wall * 1000.0, cpu * 1000.0


# Variants: (name, encoding for prepare_query or None for automatic, prepared?, bandwidth hint)
VARIANTS = [
    ("raw-f32", "raw-f32", False, None),
    ("zstd-q", "zstd-q", False, None),
    ("range-image", "range-image", False, None),
    ("prepared+raw-f32", "raw-f32", True, None),
    ("prepared+zstd-q", "zstd-q", True, None),
    ("prepared+range-image", "range-image", True, None),
    ("prepared+auto", None, True, None),
    ("prepared+auto@500kbps", None, True, 500.0),
]


def bytes_bench(grids: list[np.ndarray], info: MapInfo) -> dict[str, dict]:
    rows: dict[str, dict] = {}
    for name, enc, prep, bw in VARIANTS:
        sizes, ms, ratios, points, chosen = [], [], [], [], set()
        for g in grids:
            raw_bytes = codec.HEADER_BYTES + 12 * int((np.abs(g).sum(axis=2) > 0).sum())
            q, t, _ = timed_cpu(
                lambda g=g, enc=enc, prep=prep, bw=bw: prepare_query(
                    g, info if prep else None, encoding=enc, prepare=prep, bandwidth_kbps=bw
                ),
                3,
            )
            sizes.append(len(q.payload))
            ms.append(t)
            ratios.append(raw_bytes / len(q.payload))
            points.append(q.num_points)
            chosen.add(q.encoding)
        rows[name] = {
            "bytes": float(np.mean(sizes)),
            "ratio": float(np.mean(ratios)),
            "encode_ms": float(np.median(ms)),
            "points": float(np.mean(points)),
            "prepared": prep,
            "encodings_chosen": sorted(chosen),
            "sr": None,
        }
    return rows


def sr_bench(rows: dict[str, dict], n_frames: int) -> dict | None:
    """The demo map's SR on its bundled scans, each scan sent through each variant."""
    from soar.assets import demo_map_dir, demo_scans_dir
    from soar.data.sensor import SensorConfig
    from soar.data.sequence import open_sequence
    from soar.mappkg import list_versions, load_map
    from soar.metrics import is_success, rotation_error, translation_error

    store = demo_map_dir()
    versions = list_versions(store.parent, store.name) if store.is_dir() else []
    scans_dir = demo_scans_dir()
    if not versions or not scans_dir.exists():
        return None
    model = load_map(store / versions[-1])
    m = model.manifest
    lo, hi = float(m["sensor"].get("min_range", 0.0)), float(m["sensor"].get("max_range", 0.0))
    voxel = float(m["geometry"]["voxel_size"])
    info = MapInfo(
        m["map_id"], m["version"], tuple(versions), True, True, voxel, lo, hi, m["model"]["config"], 0
    )
    if (scans_dir / "poses.txt").exists():  # one sequence, or a folder of them
        seq_dirs = [scans_dir]
    else:
        seq_dirs = sorted(p for p in scans_dir.iterdir() if (p / "poses.txt").exists())
    frames = []
    for sd in seq_dirs:
        seq = open_sequence(sd)
        sensor = SensorConfig.from_dict(seq.sensor) if seq.sensor else None
        step = max(1, len(seq) // max(1, n_frames // max(1, len(seq_dirs))))
        frames += [(seq[i], sensor) for i in range(0, len(seq), step)]
    frames = frames[:n_frames]
    out = {"map": f"{info.map_id}@{info.version}", "frames": len(frames), "voxel_size_m": info.voxel_size_m}
    for name, enc, prep, bw in VARIANTS:
        ok = []
        for fr, sensor in frames:
            pts = fr.points
            if enc == "range-image" or (enc is None and sensor is not None):
                g = organize(pts, sensor) if sensor is not None else None
                if g is None and enc == "range-image":
                    ok = None
                    break
                pts = g if g is not None else pts
            q = prepare_query(pts, info if prep else None, encoding=enc, prepare=prep, bandwidth_kbps=bw)
            loc = model.localize(codec.decode(q.payload))
            t = translation_error(fr.pose[None], loc.pose[None])
            r = rotation_error(fr.pose[None], loc.pose[None])
            ok.append(bool(is_success(t, r)[0]))
        rows[name]["sr"] = float(np.mean(ok)) if ok else None
    return out


REAL_DIR = ROOT / "tests" / "data" / "ouster"
REAL_RECORDINGS = {
    "OS-1-128": "OS-1-128_v2.3.0_1024x10_lb_n1.pcap",
    "OS-0-128": "OS-0-128-U1_v2.3.0_1024x10.pcap",
    "OS-2-128": "OS-2-128-U1_v2.3.0_1024x10.pcap",
}
# The map a real query is prepared for: the demo map's voxel; a 1-120 m useful range.
REAL_INFO = MapInfo("real", "", (), True, True, 0.3, 1.0, 120.0, "", 0)


def _max_error(decoded: np.ndarray, reference: np.ndarray) -> float:
    """The largest distance from a decoded point to the nearest reference point (order-free)."""
    from scipy.spatial import cKDTree

    if len(decoded) == 0:
        return 0.0
    return float(cKDTree(reference.astype(np.float64)).query(decoded.astype(np.float64))[0].max())


def real_bench(repeats: int = 7) -> dict:
    """Each encoding on one frame of each vendored Ouster recording (ouster-sdk reads them)."""
    try:
        import ouster.sdk  # noqa: F401  (the optional extra that reads pcaps)
    except ImportError as exc:
        return {"skipped": f"ouster-sdk not installed ({exc})"}
    return {
        label: _real_recording(OusterRecording(REAL_DIR / name), name, repeats)
        for label, name in REAL_RECORDINGS.items()
    }


def _real_recording(rec: OusterRecording, name: str, repeats: int) -> dict:
    f = next(rec.frames())
    intr = f.intrinsics
    grid = f.organized_points()
    points = f.points()  # the SDK's points (XYZLut), row-major
    full_raw = 12 * len(points)

    def sensor_payload(step: float, send: bool = False, **kw: object) -> Prepared:
        payload = codec.encode_sensor_range(f.ranges, intr, step=step, send_intrinsics=send, **kw)
        return Prepared(payload, "sensor-range", codec.peek_header(payload, max_points=2**32).num_points)

    step = codec.DEFAULT_SENSOR_STEP  # 1.99 cm: every point within 1 cm
    warm = codec.SensorEncoder(intr)
    warm.encode(f.ranges)
    variants: dict[str, Callable[[], Prepared]] = {
        "raw-f32": lambda: prepare_query(points, None, encoding="raw-f32", prepare=False),
        "zstd-q": lambda: prepare_query(points, None, encoding="zstd-q", prepare=False),
        "range-image (fixed angles)": lambda: prepare_query(
            grid, None, encoding="range-image", prepare=False
        ),
        "sensor-range": lambda: sensor_payload(step),
        "sensor-range, with intrinsics": lambda: sensor_payload(step, send=True),
        "sensor-range + column times": lambda: sensor_payload(step, column_times=f.column_times),
        "sensor-range + reflectivity": lambda: sensor_payload(step, reflectivity=f.reflectivity),
        "sensor-range 1 cm": lambda: sensor_payload(0.01),
        "prepared+zstd-q": lambda: prepare_query(points, REAL_INFO, encoding="zstd-q"),
        "prepared+auto (no intrinsics)": lambda: prepare_query(grid, REAL_INFO),
        # A stream's steady state: the encoder has sent the intrinsics already.
        "prepared+auto (sensor)": lambda: prepare_query(grid, REAL_INFO, sensor=warm, ranges=f.ranges),
    }
    codec.SENSORS.put(intr)  # as the first payload would: the id-only rows decode
    rows: dict[str, dict] = {}
    for vname, fn in variants.items():
        try:
            q, ms, cpu_ms = timed_cpu(fn, repeats)
        except codec.CodecError as exc:
            rows[vname] = {"refused": str(exc)}
            continue
        t0 = time.perf_counter()
        decoded = codec.decode_scan(q.payload, max_points=10**6)
        dec_ms = 1000.0 * (time.perf_counter() - t0)
        voxelled = vname.startswith("prepared") and q.encoding not in ("sensor-range", "range-image")
        rows[vname] = {
            "encoding": q.encoding,
            "bytes": len(q.payload),
            "points": q.num_points,
            "ratio": 12 * q.num_points / len(q.payload),  # against raw float32 of these points
            "ratio_full_scan": full_raw / len(q.payload),
            "encode_ms": ms,
            "encode_cpu_ms": cpu_ms,
            "decode_ms": dec_ms,
            # Voxel means are not points of the scan: no point error to speak of.
            "max_point_error_m": None if voxelled else _max_error(decoded.points, points),
        }
    return {
        "file": f"tests/data/ouster/{name}",
        "beams": intr.beams,
        "columns": intr.columns,
        "returns": len(points),
        "raw_f32_bytes": full_raw,
        "intrinsics_bytes": len(intr.block),
        "encodings": rows,
    }


def print_real(real: dict) -> None:
    if "skipped" in real:
        print(f"real recordings: {real['skipped']}")
        return
    for label, r in real.items():
        print(f"{label}: {r['returns']} returns, raw float32 {r['raw_f32_bytes']} B ({r['file']})")
        heads = ("bytes", "ratio", "full", "enc ms", "cpu ms", "err mm")
        print(f"  {'encoding':36s} " + " ".join(f"{h:>{8 if h == 'bytes' else 6}s}" for h in heads))
        for name, e in r["encodings"].items():
            if "refused" in e:
                print(f"  {name:36s} refused: {e['refused'][:70]}")
                continue
            err = "-" if e["max_point_error_m"] is None else f"{1000 * e['max_point_error_m']:.1f}"
            print(
                f"  {name:36s} {e['bytes']:8d} {e['ratio']:6.1f} {e['ratio_full_scan']:6.1f} "
                f"{e['encode_ms']:6.1f} {e['encode_cpu_ms']:6.1f} {err:>6s}"
            )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=6, help="os1-128 scans for bytes and timing")
    ap.add_argument("--sr-frames", type=int, default=12, help="demo scans for the SR check")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--real-only", action="store_true", help="only the real recordings: update the 'real' section"
    )
    args = ap.parse_args()
    if args.real_only:
        real = real_bench()
        print_real(real)
        result = json.loads(OUT.read_text()) if OUT.exists() else {}
        result["real"] = real
        result["real_command"] = "python bench/client.py " + " ".join(sys.argv[1:])
        OUT.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote the real section of {OUT.relative_to(ROOT)}")
        return

    t0 = time.perf_counter()
    grids, sensor = simulate_os1_128(args.frames, args.seed)
    print(f"simulated {len(grids)} os1-128 scans in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    # The map the queries are prepared for: the demo map's voxel size and range when it exists.
    info = MapInfo("os1-128", "", (), True, True, 0.3, sensor.min_range, sensor.max_range, "", 0)
    rows = bytes_bench(grids, info)
    sr = sr_bench(rows, args.sr_frames)
    real = real_bench()

    raw_points = float(np.mean([(np.abs(g).sum(axis=2) > 0).sum() for g in grids]))
    raw_bytes = codec.HEADER_BYTES + 12 * raw_points
    print(f"os1-128: {raw_points:.0f} returns per scan, raw float32 {raw_bytes:.0f} B")
    print(f"{'encoding':24s} {'bytes':>9s} {'ratio':>7s} {'encode ms':>10s} {'points':>8s} {'SR':>6s}")
    for name, r in rows.items():
        sr_txt = f"{r['sr']:.3f}" if r["sr"] is not None else "-"
        cols = f"{r['bytes']:9.0f} {r['ratio']:7.2f} {r['encode_ms']:10.1f} {r['points']:8.0f}"
        print(f"{name:24s} {cols} {sr_txt:>6s}")
    print_real(real)
    if sr is None:
        print("SR: no demo map at model/soar/assets/maps/demo (sr left null)")
    else:
        print(f"SR on {sr['frames']} demo scans of {sr['map']}")
    result = {
        "scans": {
            "sensor": "os1-128",
            "frames": len(grids),
            "returns_per_scan": raw_points,
            "seed": args.seed,
        },
        "voxel_size_m": info.voxel_size_m,
        "step_m": 0.01,
        "sr_check": sr,
        "encodings": rows,
        "real": real,
        "machine": {
            "python": platform.python_version(),
            "cpu": platform.processor() or platform.machine(),
            "threads": 1,
        },
        "command": "python bench/client.py " + " ".join(sys.argv[1:]),
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {OUT.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
