"""``soar-client``: query a SOAR server from a shell (argparse, so the client stays light).

soar-client [--target HOST:PORT] [--token T] maps
soar-client localize --map ID SCAN [--gravity X,Y,Z] [--pose-prior X,Y,Z --pose-sigma-m S] [--json]
soar-client stream --map ID DIR [--json]
soar-client replay RECORDING --map ID [--rate 1|max] [--plot PNG]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TextIO

import numpy as np

from soar_client.calls import QueryKeywords
from soar_client.client import Client
from soar_client.codec import ENCODINGS, CodecError
from soar_client.errors import SoarError
from soar_client.gravity import parse_numbers
from soar_client.jsontext import json_text
from soar_client.results import LocalizeResult, MapInfo, StreamItem

SCAN_SUFFIXES = (".pcd", ".ply", ".bin", ".npy")


def _client(args: argparse.Namespace) -> Client:
    root = Path(args.root_cert).read_bytes() if args.root_cert else None
    return Client(
        args.target,
        timeout=args.timeout,
        retries=args.retries,
        retry_budget_s=args.retry_budget_s,
        token=args.token,
        tls=args.tls,
        root_certificates=root,
    )


def _query_args(args: argparse.Namespace) -> QueryKeywords:
    """--encoding, --bandwidth-kbps, --no-prepare, --gravity x,y,z | --roll-pitch r,p
    [--gravity-sigma-deg s], --pose-prior x,y,z --pose-sigma-m s [--pose-yaw-deg a
    [--pose-yaw-sigma-deg b]] -> the keywords of localize and localize_stream."""
    return QueryKeywords(
        encoding=args.encoding,
        bandwidth_kbps=args.bandwidth_kbps,
        prepare=not args.no_prepare,
        gravity=parse_numbers(args.gravity, 3, "--gravity") if args.gravity else None,
        roll_pitch_deg=parse_numbers(args.roll_pitch, 2, "--roll-pitch") if args.roll_pitch else None,
        gravity_sigma_deg=args.gravity_sigma_deg,
        pose_prior=parse_numbers(args.pose_prior, 3, "--pose-prior") if args.pose_prior else None,
        pose_sigma_m=args.pose_sigma_m if args.pose_prior else None,
        pose_yaw_deg=args.pose_yaw_deg,
        pose_yaw_sigma_deg=args.pose_yaw_sigma_deg,
    )


# Flags whose value is a comma-separated list that may start with a minus sign.
LIST_FLAGS = ("--gravity", "--roll-pitch", "--pose-prior", "--pose-yaw-deg")


def glue_negative_values(argv: Sequence[str]) -> list[str]:
    """`--gravity -0.07,0.00,-1.00` -> `--gravity=-0.07,0.00,-1.00`.

    argparse reads a separate value that starts with "-" and is not a plain number as the
    next option, so a down vector or roll with a negative first component was refused."""
    out: list[str] = []
    for arg in argv:
        if (
            out
            and out[-1] in LIST_FLAGS
            and len(arg) > 1
            and arg[0] == "-"
            and (arg[1].isdigit() or arg[1] == ".")
        ):
            out[-1] = f"{out[-1]}={arg}"
        else:
            out.append(arg)
    return out


def _read_scan(path: Path) -> np.ndarray:
    """A scan file as (N, 3) points, or (beams, columns, 3) for an organized ``.npy`` (which
    the client may send as a range image, far smaller)."""
    from soar_client.pointfiles import read_points

    if path.suffix.lower() == ".npy" and path.is_file():
        try:
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise ValueError(f"cannot read {path}: {exc}") from exc
        if arr.ndim == 3 and arr.shape[2] >= 3 and arr.dtype.kind in "fiu":
            return np.array(arr[..., :3], dtype=np.float32)
    return read_points(path)


# ---------------------------------------------------------------- printing


def _table(rows: Sequence[Sequence[object]], out: TextIO) -> None:
    cells = [[str(c) for c in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(cells[0]))]
    for r in cells:
        out.write("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() + "\n")


def _map_row(m: MapInfo) -> list[object]:
    return [
        m.map_id,
        m.version,
        "yes" if m.loaded else "no",
        "yes" if m.ready else "no",
        f"{m.voxel_size_m:g}",
        f"{m.min_range_m:g}-{m.max_range_m:g}",
        m.model_config,
        f"{m.metrics.get('sr', float('nan')):.3f}" if "sr" in m.metrics else "-",
    ]


def _print_result(res: LocalizeResult, out: TextIO) -> None:
    t, q = res.translation, res.quaternion
    rows = [
        ["map", f"{res.map_id} @ {res.map_version}"],
        ["request", res.request_id],
        ["status", res.status or ("localized" if res.success else "failed")],
        ["mode", res.mode or "-"],
        ["translation (m)", f"{t[0]:.3f} {t[1]:.3f} {t[2]:.3f}"],
        ["quaternion (w x y z)", f"{q[0]:.5f} {q[1]:.5f} {q[2]:.5f} {q[3]:.5f}"],
        ["confidence", f"{res.confidence:.3f}"],
        ["inliers", f"{res.num_inliers} / {res.num_correspondences} ({res.inlier_ratio:.3f})"],
        ["gravity from", res.gravity_source or "-"],
        ["points sent", str(res.num_points)],
        ["bytes sent", f"{res.bytes_sent} ({res.encoding})"],
        ["latency (ms)", f"{res.latency_ms:.1f} (server {res.timings.total_ms:.1f})"],
    ]
    _table(rows, out)


class ProgressBar:
    """A one-line text bar on stderr (no tqdm: it is not a client dependency)."""

    def __init__(self, total: int, out: TextIO | None = None, width: int = 30, enabled: bool = True) -> None:
        self.total, self.width, self.enabled = max(total, 1), width, enabled
        self.out = out if out is not None else sys.stderr
        self.t0 = time.monotonic()

    def update(self, done: int, note: str = "") -> None:
        if not self.enabled:
            return
        frac = min(done / self.total, 1.0)
        fill = round(frac * self.width)
        rate = done / max(time.monotonic() - self.t0, 1e-9)
        bar = "#" * fill + "." * (self.width - fill)
        self.out.write(f"\r[{bar}] {done}/{self.total} {rate:5.1f} scans/s {note}")
        self.out.flush()

    def close(self) -> None:
        if self.enabled:
            self.out.write("\n")
            self.out.flush()


def summarize(items: Sequence[StreamItem], elapsed_s: float) -> dict[str, object]:
    ok = [it for it in items if it.ok]
    succeeded = [it for it in ok if it.result is not None and it.result.success]
    lat = np.array([it.latency_ms for it in ok]) if ok else np.zeros(0)
    conf = [it.result.confidence for it in ok if it.result is not None]
    sent = int(sum(it.bytes_sent for it in items))
    results = [it.result for it in ok if it.result is not None]
    return {
        "answered": len(items),
        "errors": len(items) - len(ok),
        "succeeded": len(succeeded),
        "localized": sum(1 for r in results if r.localized),
        "tracking": sum(1 for r in results if r.mode == "tracking"),
        "mean_confidence": float(np.mean(conf)) if conf else 0.0,
        "latency_p50_ms": float(np.percentile(lat, 50)) if lat.size else 0.0,
        "latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else 0.0,
        "bytes_sent": sent,
        "bytes_per_scan": sent / len(items) if items else 0.0,
        "elapsed_s": elapsed_s,
    }


# ---------------------------------------------------------------- commands


def cmd_maps(args: argparse.Namespace) -> int:
    with _client(args) as c:
        maps = c.list_maps()
    if args.json:
        print(json_text([m.__dict__ | {"versions": list(m.versions)} for m in maps], indent=2))
        return 0
    if not maps:
        print("no maps")
        return 0
    _table(
        [["MAP", "VERSION", "LOADED", "READY", "VOXEL", "RANGE (m)", "MODEL", "SR"]]
        + [_map_row(m) for m in maps],
        sys.stdout,
    )
    return 0


def cmd_health(args: argparse.Namespace) -> int:
    with _client(args) as c:
        status = c.health(args.service)
    print(status)
    return 0 if status == "SERVING" else 1


def cmd_localize(args: argparse.Namespace) -> int:
    kw = _query_args(args)  # a bad prior fails before the scan is read
    points = _read_scan(Path(args.scan))
    with _client(args) as c:
        res = c.localize(args.map, points, **kw)
    if args.json:
        print(json_text(res.to_dict(), indent=2))
    else:
        _print_result(res, sys.stdout)
    # Exit 0 only for a pose one may act on: UNCERTAIN (a pose below the map's threshold) is 4,
    # FAILED (no pose) 3, so a script's `&&` never flies on a doubtful answer.
    status = res.status or ("localized" if res.success else "failed")
    return {"localized": 0, "uncertain": 4}.get(status, 3)


def _scan_files(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise SoarError(f"{folder} is not a folder of scans")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in SCAN_SUFFIXES and p.is_file())
    if not files:
        raise SoarError(f"no scans ({', '.join(SCAN_SUFFIXES)}) in {folder}")
    return files


def cmd_stream(args: argparse.Namespace) -> int:
    kw = _query_args(args)
    files = _scan_files(Path(args.dir))
    period = 1.0 / args.rate if args.rate > 0 else 0.0

    def scans() -> Iterator[tuple[str, np.ndarray]]:
        # Read lazily, paced like a sensor when --rate is given: a live stream, not a batch.
        next_at = time.monotonic()
        for f in files:
            if period:
                time.sleep(max(0.0, next_at - time.monotonic()))
                next_at += period
            yield f.stem, _read_scan(f)

    bar = ProgressBar(len(files), enabled=not args.quiet)
    items: list[StreamItem] = []
    t0 = time.monotonic()
    with _client(args) as c:
        stream = c.localize_stream(args.map, scans(), window=args.window, **kw)
        try:
            for it in stream:
                items.append(it)
                if args.json:
                    line = {"request_id": it.request_id, "ok": it.ok, "bytes_sent": it.bytes_sent}
                    line |= it.result.to_dict() if it.result else {"error": str(it.error)}
                    sys.stdout.write(json_text(line) + "\n")
                ok = sum(1 for x in items if x.result is not None and x.result.success)
                bar.update(len(items), f"ok {ok}")
        finally:
            bar.close()
    summary = summarize(items, time.monotonic() - t0)
    if args.json:
        sys.stdout.write(json_text({"summary": summary}) + "\n")
    else:
        _table([[k, f"{v:.3f}" if isinstance(v, float) else v] for k, v in summary.items()], sys.stdout)
    return 0 if summary["errors"] == 0 else 3


def cmd_replay(args: argparse.Namespace) -> int:
    from soar_client import replay
    from soar_client.stream import SensorScan

    scans = replay.read_recording(Path(args.recording), topic=args.topic, metadata=args.metadata)
    rate = None if args.rate == "max" else float(args.rate)
    if rate is not None and rate <= 0:
        raise SoarError("--rate must be a positive speed-up or 'max'")
    truth = {s.name: s.pose for s in scans}
    items: dict[str, StreamItem] = {}
    rows = []
    names = {s.name for s in scans}

    def source() -> Iterator[tuple[str, object, object]]:
        # Paced by the recording's timestamps; each scan with its own IMU gravity; a known
        # sensor's scan (an Ouster recording, an ouster-ros bag) as its range image.
        for _, s in zip(replay.paced(scans, rate), scans, strict=True):
            points, kw = s.query()
            scan = SensorScan(points, **kw) if kw else points
            yield s.name, scan, (s.gravity, s.gravity_sigma_deg) if s.gravity else None

    out = sys.stdout
    if not args.json:
        out.write(f"{'scan':>12}  {'status':<10} {'mode':<8} {'error':>8}    {'latency':>8}\n")
    t0 = time.monotonic()
    with _client(args) as c:
        for it in c.localize_stream(args.map, source(), window=args.window):
            if it.request_id not in names:
                continue
            items[it.request_id] = it
            row = replay.row_for(it, truth.get(it.request_id))
            rows.append(row)
            if args.json:
                out.write(json_text(row.__dict__) + "\n")
            else:
                replay.print_row(row, out)
    summary = replay.summary(rows, time.monotonic() - t0)
    summary["raw_bytes"] = sum(12 * len(s.points) for s in scans)  # float32 x, y, z of every return
    plot = Path(args.plot) if args.plot else Path(args.recording).resolve().name + "-replay.png"
    drawn = replay.plot_trajectory(scans, items, Path(plot))
    summary["plot"] = str(plot) if drawn else "not drawn (matplotlib is not installed)"
    if args.json:
        out.write(json_text({"summary": summary}) + "\n")
    else:
        _table([[k, f"{v:.3f}" if isinstance(v, float) else v] for k, v in summary.items()], out)
    return 0 if all(r.status != "error" for r in rows) else 3


# ---------------------------------------------------------------- parser


# The subcommands' registry argparse hands out (its type is private to argparse).
_Commands = argparse._SubParsersAction


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="soar-client", description="Query a SOAR relocalization server.")
    _link_options(p)
    sub = p.add_subparsers(dest="command", required=True)

    m = sub.add_parser("maps", help="list the server's maps")
    m.add_argument("--json", action="store_true")
    m.set_defaults(fn=cmd_maps)

    h = sub.add_parser("health", help="health of the server or of one service name")
    h.add_argument("service", nargs="?", default="")
    h.set_defaults(fn=cmd_health)

    lo = sub.add_parser("localize", help="localize one scan file (.pcd, .ply, KITTI .bin, .npy)")
    _query_options(lo)
    lo.add_argument("scan", help="scan file")
    lo.set_defaults(fn=cmd_localize)

    _stream_command(sub)
    _replay_command(sub)
    return p


def _link_options(p: argparse.ArgumentParser) -> None:
    """How to reach the server: every command's options, before the command."""
    p.add_argument(
        "--target",
        default=os.environ.get("SOAR_TARGET", "127.0.0.1:50051"),
        help="host:port (env SOAR_TARGET)",
    )
    p.add_argument("--token", default=os.environ.get("SOAR_TOKEN"), help="bearer token (env SOAR_TOKEN)")
    p.add_argument("--timeout", type=float, default=10.0, help="deadline of each call, seconds")
    p.add_argument(
        "--retries", type=int, default=None, help="most retries on UNAVAILABLE (default: the budget decides)"
    )
    p.add_argument(
        "--retry-budget-s", type=float, default=10.0, help="seconds a call keeps retrying UNAVAILABLE"
    )
    p.add_argument("--tls", action="store_true", help="use TLS")
    p.add_argument("--root-cert", help="PEM root certificates for TLS")


def _query_options(q: argparse.ArgumentParser) -> None:
    """What localize and stream share: the map, the encoding and the priors."""
    q.add_argument("--map", required=True, help="map id")
    q.add_argument("--encoding", choices=ENCODINGS, help="force an encoding (default: by bandwidth)")
    q.add_argument("--bandwidth-kbps", type=float, help="link speed hint that picks the encoding")
    q.add_argument("--no-prepare", action="store_true", help="send every point (no crop, no voxel mean)")
    g = q.add_mutually_exclusive_group()
    g.add_argument("--gravity", metavar="X,Y,Z", help="IMU gravity prior: down vector, sensor frame")
    g.add_argument(
        "--roll-pitch", metavar="R,P", help="IMU gravity prior as roll,pitch in degrees (Z-Y-X attitude)"
    )
    q.add_argument("--gravity-sigma-deg", type=float, default=1.0, help="1-sigma of the prior, degrees")
    q.add_argument(
        "--pose-prior", metavar="X,Y,Z", help="rough sensor position in the map frame: track near it"
    )
    q.add_argument("--pose-sigma-m", type=float, default=20.0, help="1-sigma of --pose-prior, metres")
    q.add_argument("--pose-yaw-deg", type=float, help="heading prior, degrees (with --pose-prior)")
    q.add_argument("--pose-yaw-sigma-deg", type=float, help="1-sigma of the heading prior, degrees")
    q.add_argument("--json", action="store_true")


def _stream_command(sub: _Commands) -> None:
    st = sub.add_parser("stream", help="stream a folder of scans, in name order, as a live stream")
    _query_options(st)
    st.add_argument("dir", help="folder of scan files")
    st.add_argument("--window", type=int, default=8, help="scans in flight")
    st.add_argument("--rate", type=float, default=0.0, help="pace the scans at this many per second")
    st.add_argument("--quiet", action="store_true", help="no progress bar")
    st.set_defaults(fn=cmd_stream)


def _replay_command(sub: _Commands) -> None:
    rp = sub.add_parser(
        "replay", help="stream a recorded flight with its IMU gravity: live table, plot, summary"
    )
    rp.add_argument(
        "recording",
        help="native recording folder (scans/, poses.txt, imu.txt), ROS bag (.bag, .db3, .mcap, "
        "ROS 2 bag folder) or Ouster .pcap/.osf",
    )
    rp.add_argument("--map", required=True, help="map id")
    rp.add_argument("--topic", help="a bag's PointCloud2 topic (needed where it has several)")
    rp.add_argument("--metadata", type=Path, help="an Ouster pcap's metadata JSON (default: beside it)")
    rp.add_argument("--rate", default="1", help="1 = the recording's own pace, 2 = twice as fast, max")
    rp.add_argument("--window", type=int, default=2, help="scans in flight")
    rp.add_argument("--plot", help="trajectory PNG (default: <recording>-replay.png here)")
    rp.add_argument("--json", action="store_true", help="one JSON line per scan, then the summary")
    rp.set_defaults(fn=cmd_replay)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The command line as main() reads it (negative list values glued to their flags)."""
    return build_parser().parse_args(glue_negative_values(sys.argv[1:] if argv is None else argv))


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        return int(args.fn(args))
    except (SoarError, CodecError, OSError, ValueError) as exc:
        # PointFileError is a ValueError: every bad input is one line, never a traceback.
        print(f"soar-client: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
