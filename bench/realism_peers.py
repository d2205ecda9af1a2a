"""Peers on the realism frames: KISS-Matcher (6-DoF and Quatro) and MapClosures, per level.

The same frames as bench/realism.py: the scene's mapping flights (01, 02) and, per level, the test
flights 03 and 04 flown again with that realism preset (``realism.level_data``: the same
`soar data synth` command, the same seed and change seed). Every ``--every``-th frame of each
test flight is localized by each peer; success is the product's rule (``soar.metrics.is_success``:
5 m and 5 deg). Per peer and level: SR, median errors over the frames the peer answered, the share
answered (``solved``), frames and query p50; per peer the stored map's size and its build time.

- ``kiss_matcher_6dof``: KISS-Matcher (``kiss-matcher`` on PyPI) registers the scan, as the sensor
  gives it, against the training flights' cloud: every mapping frame's points put into the world
  with their pose (``f.points @ R.T + t``, as bench/peers.py's FPFH peer), reduced to one centroid
  per voxel of the matcher's resolution. That cloud is the explicit map a registration method
  stores (float32 xyz; KISS-Matcher keeps no features, it computes Faster-PFH on both clouds at
  every query). No gravity is read.
- ``kiss_matcher_quatro``: the same with ``use_quatro=True`` (yaw and translation only) on the scan
  levelled with the frame's IMU gravity (``soar.geometry.descriptors.level``); the pose is Quatro's
  rotation times the levelling. Not run on levels without gravity.
- ``map_closures``: MapClosures (``map-closures`` on PyPI) with a database of the mapping frames:
  each frame's points (sensor frame) are one local map under the index of its position in the
  list, with its known world pose. A query frame is inserted under the next index; its best closure
  (most RANSAC inliers) to a reference entry (index < number of references) that passes the
  pipeline's own gate (``number_of_inliers > inliers_threshold``) gives the pose. MapClosures levels
  each local map on its own ground estimate, so it reads no gravity either. The database is built
  again for each level, so a level's queries never see another level's.

Parameters (and why):

- KISS-Matcher: ``KISSMatcherConfig(voxel_size=1.0)``, every other field at its default (normal
  radius 3x and FPFH radius 5x the voxel, noise bounds clamped to 1.0 m, which the library's own
  warning calls empirically better for large-scale maps). The authors' map-to-map examples use a
  2.0 m resolution and their scan-level ones 0.2-0.3 m: the resolution should follow the point
  spacing, and our scans from 40-85 m are sparse (nearest-neighbour spacing 0.7 m median, 0.5-1.7 m
  for 10-90 %). On 12 queries of the plain level's test flights that are not among the evaluated
  frames (indices 1, 22, 40 of 03 and 10, 31, 55 of 04; 6 a mode) 1.0 m got 2 of 12 right (one
  6-DoF, one Quatro) and 2.0 m 1 of 12 (Quatro), at about 25 s and 11 s a query on 2 busy cores: 1.0 m is
  kept. The 1.0 m cloud has 279,280 points.
- MapClosures: the authors' configuration (``config/basic_config.yaml``, which their Livox config
  repeats): density map resolution 0.5 m, density threshold 0.05, Hamming distance threshold 50,
  inliers threshold 5; their repository has no other setting for large maps. On 12 unevaluated
  queries of the plain level neither 0.5 m nor 1.0 m found a right closure (0.5 m no closure at
  all, 1.0 m one wrong); 0.5 m is kept as the authors' choice. As a control, mapping frames
  queried unchanged find themselves (9 of 10, 6-39 inliers) but hardly ever a neighbouring frame:
  the density map of one sparse scan is its own and matches no other viewpoint's.

The closure's pose, found on a mapping frame queried with itself moved by a known transform T
(query points q = T p, 25 deg of yaw and 6.7 m): ``closure.pose`` came back as T, i.e. it maps
the reference local map's coordinates into the query's (``source_id`` is the reference,
``target_id`` the query). So the query sensor's world pose is
``reference_pose @ inv(closure.pose)``. With 2 and 3 deg of pitch and roll in T as well, the
closure's rotation was off by 3.6 deg, the whole tilt: on one sparse scan MapClosures' ground
alignment did not take it out, and the pose is then right in yaw (and x, y on the ground) only.

Gravity-free peers (6-DoF KISS-Matcher, MapClosures) on a level whose evaluated scans are byte for
byte those of a level already measured (the IMU-bias levels and the no-gravity level fly the
plain level's scans; only the reported gravity differs) are not run again: the row copies that
level's figures and names it in ``same_scans_as``.

Resumable: a row already under bench/results/realism.json's "peers" key is kept unless --force;
only that key is rewritten, after every row. ``--table`` prints the Markdown table of
docs/realism.md (the product's SR beside each peer, from the "axes" rows).

    pip install kiss-matcher==1.0.2 map-closures==2.2.0   # not product dependencies; see below
    python bench/realism_peers.py --scenes campus
    python bench/realism_peers.py --table

The peers are installed by hand, not by an extra: map-closures declares numpy < 2.3 (the
product runs numpy 2.4), and pip would move numpy down; install them in a separate environment,
or reinstall numpy 2.4 afterwards and accept pip's warning (the runs above did the latter).

Takes (2 CPU cores shared with other jobs): KISS-Matcher 11-23 s a query (p50 per level; most of
it Faster-PFH on the whole map cloud, recomputed at every query), MapClosures about 50 s to build
its database and 0.02-0.06 s a query. With every 6th frame (10 a test flight, 20 a level) the six
default levels took 48 minutes (MapClosures 4, KISS-Matcher 6-DoF 21, Quatro 21); every 3rd frame
would take about 1.5 hours, hence the default of 6.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import peers as peer_helpers  # bench/peers.py: _record, summarize
import realism  # bench/realism.py: LEVELS, level_data, the scene command

RESULTS = realism.RESULTS
PEERS = ("kiss_matcher_6dof", "kiss_matcher_quatro", "map_closures")
RUN_ORDER = ("map_closures", "kiss_matcher_6dof", "kiss_matcher_quatro")
GRAVITY_FREE = {"kiss_matcher_6dof", "map_closures"}
# axis:preset of realism.LEVELS; the no-gravity level flies the plain preset without gravity.
DEFAULT_LEVELS = (
    "imu_bias:plain",
    "imu_bias:imu-bias-5",
    "scene_change:change-strong",
    "sensor:sensor-livox-avia",
    "sensor:sensor-spin-16",
    "no_gravity:plain",
)
KISS_VOXEL = 1.0
MC_PARAMS = {
    "density_map_resolution": 0.5,
    "density_threshold": 0.05,
    "hamming_distance_threshold": 50,
    "inliers_threshold": 5,
}
SUMMARY_KEYS = ("sr", "median_t_m", "median_r_deg", "solved", "frames", "query_p50_ms")


def scene_dir(kind: str, data_root: Path) -> Path:
    """The scene's folder with its four flights: the synth step of ``realism.scene_map`` (no map build)."""
    data = data_root / f"{kind}-{realism.SEED}"
    scene = data / kind
    if not (scene / "04").is_dir():
        realism.run([*realism.SOAR, "data", "synth", "--out", str(data), "--scenes", kind,
                     "--seed", str(realism.SEED)])  # fmt: skip
    return scene


def level_of(key: str) -> tuple[str, str, str, str, bool]:
    axis, preset = key.split(":")
    for lv in realism.LEVELS:
        if lv[0] == axis and lv[2] == preset:
            return lv
    raise SystemExit(f"no level {key!r} in bench/realism.py's LEVELS")


def voxel_centroids(points: np.ndarray, voxel: float) -> np.ndarray:
    keys = np.floor(points / voxel).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse.ravel(), points)
    return sums / counts[:, None]


# -- KISS-Matcher against the training cloud ----------------------------------------------------------


class KissMap:
    def __init__(self, train_frames: list[Any], voxel: float) -> None:
        pts = np.concatenate([f.points @ f.pose[:3, :3].T + f.pose[:3, 3] for f in train_frames])
        self.voxel = voxel
        self.cloud = voxel_centroids(pts, voxel).astype(np.float32)
        self.map_mb = self.cloud.nbytes / 1e6  # float32 xyz; no stored features

    def config(self, quatro: bool) -> Any:
        import kiss_matcher

        return kiss_matcher.KISSMatcherConfig(voxel_size=self.voxel, use_quatro=quatro)

    def params(self) -> dict[str, Any]:
        cfg = self.config(False)
        names = ("voxel_size", "use_voxel_sampling", "thr_linearity", "num_max_corr", "normal_radius",
                 "fpfh_radius", "robin_noise_bound", "solver_noise_bound")  # fmt: skip
        return {n: getattr(cfg, n) for n in names} | {"map_points": len(self.cloud)}

    def localize(self, frame: Any, quatro: bool) -> np.ndarray | None:
        import kiss_matcher

        from soar.cellmap.dataset import frame_gravity
        from soar.geometry.descriptors import level

        if quatro:
            src, r_level = level(frame.points, frame_gravity(frame))
        else:
            src, r_level = np.asarray(frame.points, dtype=np.float64), np.eye(3)
        matcher = kiss_matcher.KISSMatcher(self.config(quatro))
        sol = matcher.estimate(src.astype(np.float32), self.cloud)
        if not sol.valid:
            return None
        pose = np.eye(4)
        pose[:3, :3] = np.asarray(sol.rotation) @ r_level  # tgt = R src + t: the map from the scan
        pose[:3, 3] = np.asarray(sol.translation)
        return pose


# -- MapClosures with a database of the training frames ------------------------------------------------


class ClosureMap:
    def __init__(self, train_frames: list[Any]) -> None:
        self.local_maps = [np.asarray(f.points, dtype=np.float64) for f in train_frames]
        self.poses = [np.asarray(f.pose, dtype=np.float64) for f in train_frames]
        self.map_mb = 0.0
        self.db: Any = None
        self.next_idx = 0

    def build(self) -> None:
        """A fresh database of the references only (indices 0 .. n-1)."""
        from map_closures.config import MapClosuresConfig
        from map_closures.map_closures import MapClosures

        self.db = MapClosures(MapClosuresConfig(**MC_PARAMS))
        for idx, local_map in enumerate(self.local_maps):
            self.db.get_best_closure(idx, local_map)
        self.next_idx = len(self.local_maps)

    def measure(self) -> None:
        """Stored bytes: density maps (uint8 in MapClosures), its HBST descriptor tree, the poses."""
        n = len(self.local_maps)
        grids = sum(self.db.get_density_map_from_id(i).size for i in range(n))
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "hbst.bin")
            self.db.save_hbst_database(path)
            tree = os.path.getsize(path)
        poses = n * 2 * 16 * 8  # world pose and ground alignment per entry, 4x4 float64
        self.map_mb = (grids + tree + poses) / 1e6

    def localize(self, frame: Any) -> np.ndarray | None:
        n = len(self.local_maps)
        idx, self.next_idx = self.next_idx, self.next_idx + 1
        closures = self.db.get_top_k_closures(idx, np.asarray(frame.points, dtype=np.float64), -1)
        refs = [c for c in closures if 0 <= c.source_id < n]
        refs = [c for c in refs if c.number_of_inliers > MC_PARAMS["inliers_threshold"]]
        if not refs:
            return None
        best = max(refs, key=lambda c: c.number_of_inliers)
        # closure.pose maps the reference local map into the query's frame (q = pose @ p).
        return self.poses[best.source_id] @ np.linalg.inv(np.asarray(best.pose))


# -- rows ---------------------------------------------------------------------------------------------


def summary(recs: list[dict[str, Any]]) -> dict[str, Any]:
    from soar import metrics

    out = peer_helpers.summarize(recs)
    s = metrics.sequence_summary([r["t"] for r in recs], [r["r"] for r in recs])
    out.update(median_t_m=s["median_t_m"], median_r_deg=s["median_r_deg"], solved=s["solved"])
    return {k: out[k] for k in SUMMARY_KEYS}


def fingerprint(frames: list[Any]) -> str:
    h = hashlib.sha1()
    for f in frames:
        h.update(np.ascontiguousarray(f.points, dtype=np.float32).tobytes())
    return h.hexdigest()


def load_peers(path: Path) -> dict[str, Any]:
    if path.is_file():
        return json.loads(path.read_text()).get("peers", {})
    return {}


def save_peers(path: Path, peers: dict[str, Any]) -> None:
    """Read-modify-write of the "peers" key only; every other key stays as the file has it."""
    data = json.loads(path.read_text()) if path.is_file() else {}
    data["peers"] = peers
    path.write_text(json.dumps(realism._clean(data), indent=1) + "\n")


def find_row(block: dict[str, Any], axis: str, level: str, scene: str) -> dict[str, Any] | None:
    for r in block.get("rows", []):
        if r["axis"] == axis and r["level"] == level and r["scene"] == scene:
            return r
    return None


def put_row(block: dict[str, Any], row: dict[str, Any]) -> None:
    rows = block.setdefault("rows", [])
    rows[:] = [
        r for r in rows if (r["axis"], r["level"], r["scene"]) != (row["axis"], row["level"], row["scene"])
    ]
    rows.append(row)


def table(results: dict[str, Any]) -> str:
    """SR per level and peer beside the product's, the peers' details, their maps (Markdown)."""

    def pct(v: Any) -> str:
        return "-" if v is None else f"{100 * v:.1f} %"

    def num(v: Any, d: int) -> str:
        return "-" if v is None else f"{v:.{d}f}"

    peers = results.get("peers", {})
    names = [n for n in PEERS if n in peers]
    seen: list[tuple[str, str, str]] = []
    for name in names:
        for r in peers[name].get("rows", []):
            if (r["axis"], r["level"], r["scene"]) not in seen:
                seen.append((r["axis"], r["level"], r["scene"]))
    # The product's per-frame successes (bench/realism.py, test flights 03 then 04, every meta.every-th
    # frame): the same frames as a peer's where the peer's step is a multiple of the product's.
    stored = json.loads(realism.FRAMES_FILE.read_text()) if realism.FRAMES_FILE.is_file() else {}
    meta = results.get("meta", {})
    prod_every, per_flight = int(meta.get("every", 2)), int(meta.get("frames_per_flight", 60))
    peer_every = max((int(peers[n].get("every", 0)) for n in names), default=0)

    def same_frames_sr(key: str) -> str:
        ok = stored.get(key, [None, []])[1]
        n = len(range(0, per_flight, prod_every))
        if not peer_every or peer_every % prod_every or len(ok) != 2 * n:
            return "-"
        step = peer_every // prod_every
        sub = [ok[f * n + j] for f in (0, 1) for j in range(0, n, step)]
        return pct(sum(sub) / len(sub))

    order = {(lv[0], lv[1]): i for i, lv in enumerate(realism.LEVELS)}
    seen.sort(key=lambda k: (k[2], order.get((k[0], k[1]), len(order))))
    lines = [
        "| axis | level | scene | product SR | product, peers' frames | "
        + " | ".join(f"{n} SR" for n in names)
        + " |",
        "|---|---|---|---|---|" + "---|" * len(names),
    ]
    for axis, level, scene in seen:
        prod = [
            r for r in results.get("axes", {}).get(axis, []) if (r["level"], r["scene"]) == (level, scene)
        ]
        cells = [pct(prod[0]["sr"]) if prod else "-", same_frames_sr(f"{axis}|{level}|{scene}")]
        for name in names:
            r = find_row(peers[name], axis, level, scene)
            cells.append("-" if r is None else pct(r["sr"]))
        lines.append(f"| {axis} | {level} | {scene} | " + " | ".join(cells) + " |")
    lines += ["", "| peer | axis | level | median t / r (answered) | answered | frames | query p50 |"]
    lines.append("|---|---|---|---|---|---|---|")
    for name in names:
        for axis, level, scene in seen:
            r = find_row(peers[name], axis, level, scene)
            if r is None:
                continue
            same = f" (= {r['same_scans_as'].split(': ', 1)[-1]})" if r.get("same_scans_as") else ""
            lines.append(
                f"| {name} | {axis} | {level}{same} | {num(r['median_t_m'], 1)} m / "
                f"{num(r['median_r_deg'], 1)}° | {pct(r.get('solved'))} | {r['frames']} | "
                f"{num(r['query_p50_ms'], 0)} ms |"
            )
    lines += ["", "| peer | map | build |", "|---|---|---|"]
    for name in names:
        lines.append(f"| {name} | {peers[name]['map_mb']:.1f} MB | {peers[name]['build_s']:.0f} s |")
    return "\n".join(lines)


def main() -> None:
    from soar.data.sequence import open_sequence

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="campus")
    ap.add_argument("--every", type=int, default=6, help="Localize every n-th frame of each test flight.")
    ap.add_argument("--levels", default=",".join(DEFAULT_LEVELS), help="Comma-separated axis:preset.")
    ap.add_argument("--peers", default=",".join(PEERS))
    ap.add_argument("--frames", type=int, default=60, help="Frames per test flight and level.")
    ap.add_argument("--data-root", default=str(realism.ROOT / "data" / "realism"))
    ap.add_argument("--axes-root", default=str(realism.ROOT / "data" / "realism" / "axes"))
    ap.add_argument("--results", default=str(RESULTS), help='The JSON whose "peers" key is written.')
    ap.add_argument("--force", action="store_true")
    ap.add_argument("--table", action="store_true")
    args = ap.parse_args()
    out = Path(args.results)
    if args.table:
        print(table(json.loads(out.read_text())))
        return
    wanted = [p for p in RUN_ORDER if p in args.peers.split(",")]
    levels = [level_of(k) for k in args.levels.split(",") if k]
    results = load_peers(out)
    for kind in [k for k in args.scenes.split(",") if k]:
        scene = scene_dir(kind, Path(args.data_root))
        train: list[Any] = []
        kiss: KissMap | None = None
        closures: ClosureMap | None = None
        level_frames: dict[str, tuple[list[Any], str]] = {}
        for name in wanted:  # MapClosures first: minutes for every level, KISS-Matcher takes hours
            block = results.setdefault(name, {})
            for axis, level, preset, gravity, _deskew in levels:
                if name == "kiss_matcher_quatro" and gravity == "none":
                    continue  # Quatro needs the vertical
                if not args.force and find_row(block, axis, level, kind) is not None:
                    continue
                if preset not in level_frames:
                    ns = argparse.Namespace(axes_root=args.axes_root, frames=args.frames)
                    data = realism.level_data(kind, preset, ns)
                    fr = [
                        open_sequence(data / s)[i]
                        for s in ("03", "04")
                        for i in range(0, args.frames, args.every)
                    ]
                    level_frames[preset] = (fr, fingerprint(fr))
                frames, sha = level_frames[preset]
                if not train:
                    train = [f for s in ("01", "02") for f in open_sequence(scene / s)]
                same = None
                if name in GRAVITY_FREE:
                    same = next((r for r in block.get("rows", []) if r.get("scans_sha1") == sha
                                 and r["scene"] == kind and "same_scans_as" not in r), None)  # fmt: skip
                t0 = time.perf_counter()
                if same is not None:
                    row = {k: same[k] for k in SUMMARY_KEYS} | {
                        "same_scans_as": f"{same['axis']}: {same['level']}"
                    }
                else:
                    if name.startswith("kiss_matcher"):
                        if kiss is None:
                            t1 = time.perf_counter()
                            kiss = KissMap(train, KISS_VOXEL)
                            build = time.perf_counter() - t1
                            for n in ("kiss_matcher_6dof", "kiss_matcher_quatro"):
                                b = results.setdefault(n, {})
                                b.update(params=kiss.params() | {"use_quatro": n.endswith("quatro")},
                                         map_mb=kiss.map_mb, build_s=build)  # fmt: skip
                        localize = functools.partial(kiss.localize, quatro=name == "kiss_matcher_quatro")
                    else:
                        if closures is None:
                            closures = ClosureMap(train)
                        t1 = time.perf_counter()
                        closures.build()
                        build = time.perf_counter() - t1
                        if not block.get("map_mb"):
                            closures.measure()
                            block.update(params=dict(MC_PARAMS), map_mb=closures.map_mb, build_s=build)
                        localize = closures.localize
                    recs = []
                    for f in frames:
                        t1 = time.perf_counter()
                        pose = localize(f)
                        recs.append(peer_helpers._record(f.pose, pose, time.perf_counter() - t1))
                    row = summary(recs)
                row = {"axis": axis, "level": level, "scene": kind, **row, "scans_sha1": sha}
                block["every"] = args.every
                put_row(block, row)
                save_peers(out, results)
                print(f"{kind:>8} {name:>20} {axis:>12} {level:<35} SR {row['sr']:.3f} "
                      f"solved {row['solved']:.3f} p50 {row['query_p50_ms']:.0f} ms "
                      f"({time.perf_counter() - t0:.0f} s)", flush=True)  # fmt: skip
    print(table(json.loads(out.read_text())))


if __name__ == "__main__":
    main()
