"""Two tiny tiles built in parallel processes assemble into one map that lists both; a query
with a position prior loads only the tile under it. The heads train a few steps, so poses are
not asserted (tests/test_tiles.py localizes through tiles of the demo map)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("open3d")

from soar.cellmap import tilebuild
from soar.cellmap.build import CellBuildOptions
from soar.cellmap.head import HeadConfig, HeadTraining
from soar.data.sequence import open_sequence
from soar.data.synth import SynthConfig, synth_scene
from soar.geometry.descriptors import DescriptorConfig
from soar.geometry.gravity import GravityPrior
from soar.mappkg import MANIFEST_FILE, TiledMap, load_map, read_manifest, sha256_file
from soar.pose.tracking import PosePrior
from soar.tiles import Tile

pytestmark = pytest.mark.slow

OPTS = CellBuildOptions(
    descriptors=DescriptorConfig(max_anchors=256, max_neighbours=1024),
    head=HeadConfig(width=32, layers=2, cell_dim=16),
    training=HeadTraining(steps=20, warmup=5, sampled_cells=8),
    holdout_every=4,
    eval_every=6,
    calib_6dof_frames=1,
)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiles")
    synth_scene("lab", root, SynthConfig(scenes=("lab",), extent=120.0, frames=16), sequences=("01", "03"))
    scene = root / "lab"
    xy = tilebuild.flight_positions(scene, ["01"])
    cut = float(np.median(xy[:, 0]))
    lo, hi = xy.min(axis=0) - 1.0, xy.max(axis=0) + 1.0
    tiles = [
        Tile("a", (float(lo[0]), float(lo[1]), cut, float(hi[1])), 2.0),
        Tile("b", (cut, float(lo[1]), float(hi[0]), float(hi[1])), 2.0),
    ]
    staging = root / "staging"
    packages = tilebuild.build_tiles(scene, tiles, "lab-tiled", ["01"], OPTS, staging, load_map, workers=2)
    record = tilebuild.plan_record(tiles, 0.0, 2.0, 2)
    timings: dict[str, float] = {}
    path, _ = tilebuild.assemble(
        root / "store",
        "lab-tiled",
        tiles,
        packages,
        scene,
        ["03"],
        OPTS,
        root / "work",
        record,
        timings,
        load_map,
    )
    return {"root": root, "scene": scene, "tiles": tiles, "packages": packages, "path": path, "xy": xy}


def test_two_tiles_assemble_into_one_map_that_lists_both(built) -> None:
    manifest = json.loads((built["path"] / MANIFEST_FILE).read_text())
    assert manifest["map_id"] == "lab-tiled" and manifest["method"] == "tiles"
    entries = {e["name"]: e for e in manifest["tiles"]}
    assert set(entries) == {"a", "b"}
    for tile in built["tiles"]:
        entry = entries[tile.name]
        assert entry["bounds"] == list(tile.bounds)
        tile_dir = built["path"] / entry["dir"]
        for name, digest in entry["sha256"].items():
            assert sha256_file(tile_dir / name) == digest
        assert entry["steps"] == OPTS.training.steps and entry["cut_short"] is False
    assert manifest["evaluation"]["sequences"] == ["03"] and "sr" in manifest["metrics"]


def test_each_tile_trained_on_the_frames_over_it(built) -> None:
    xy = built["xy"]
    for tile, package in zip(built["tiles"], built["packages"], strict=True):
        frames = read_manifest(package)["training"]["frames"]
        # Every 4th frame is held out; the rest within the tile's bounds + margin train it.
        ids = np.flatnonzero(tile.contains(xy, tile.margin))
        assert frames == sum(1 for i in ids if i % 4 != 3)
        assert 0 < frames < int(sum(1 for i in range(len(xy)) if i % 4 != 3))


def test_pool_workers_share_the_head_threads(built) -> None:
    # Two workers of a 2-thread recipe train on one thread each (two 2-thread trainings on two
    # cores spin against each other); the manifest says so.
    assert tilebuild.worker_threads(2, 2) == 1 and tilebuild.worker_threads(2, 1) == 2
    assert tilebuild.worker_threads(1, 4) == 1 and tilebuild.worker_threads(8, 3) == 2
    for package in built["packages"]:
        fit = read_manifest(package)["training"]["fit"]
        assert fit["threads"] == tilebuild.worker_threads(OPTS.training.threads, 2)


def test_a_query_with_a_prior_loads_only_its_tile(built) -> None:
    model = load_map(built["path"])
    assert isinstance(model, TiledMap) and model.loaded == []
    frame = open_sequence(built["scene"] / "03")[0]
    x, y = float(frame.pose[0, 3]), float(frame.pose[1, 3])
    want = next(t.name for t in built["tiles"] if t.contains(np.array([[x, y]]))[0] and t.distance(x, y) == 0)
    gravity = GravityPrior(tuple(frame.gravity), frame.gravity_sigma_deg)
    loc = model.localize(frame.points, gravity=gravity, pose_prior=PosePrior((x, y, 40.0), 0.1))
    assert model.loaded == [want] and loc.tiles == (want,)
    assert loc.pose.shape == (4, 4) and np.isfinite(loc.pose).all()


def test_one_call_per_tile_stages_them_and_the_last_assembles(built, tmp_path) -> None:
    """What the Indexed Job's pods run: `soar map build --tile-index i`, one call each."""
    from typer.testing import CliRunner

    from soar.cli import build_app

    scene, app, runner = built["scene"], build_app(), CliRunner()
    span = np.ptp(built["xy"], axis=0)
    size = f"{0.6 * span.max():.1f}"
    common = ["--scene", str(scene), "--train-seqs", "01", "--tile-size", size, "--tile-overlap", "2"]
    planned = runner.invoke(app, ["map", "tiles", *common])
    assert planned.exit_code == 0, planned.output
    count = json.loads(planned.stdout)["tiles"]
    assert count >= 2
    store, staging = tmp_path / "maps", tmp_path / "maps" / ".staging" / "job-1"
    build = ["map", "build", *common, "--test-seqs", "03", "--eval-every", "8", "--steps", "8"]
    build += ["--out", str(store / "lab"), "--staging", str(staging), "--work", str(tmp_path / "w")]
    for i in range(count):
        res = runner.invoke(app, [*build, "--tile-index", str(i)])
        assert res.exit_code == 0, res.output
        assembled = [p for p in (store / "lab").glob("*") if not p.name.startswith(".")]
        assert len(assembled) == (1 if i == count - 1 else 0)  # only the last call assembles
    manifest = json.loads((assembled[0] / MANIFEST_FILE).read_text())
    assert len(manifest["tiles"]) == count and manifest["training"]["tile_size_m"] == float(size)
    bad = runner.invoke(app, [*build, "--tile-index", str(count)])
    assert bad.exit_code == 2 and "tile-index" in bad.output
