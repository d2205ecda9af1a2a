"""Tiled maps without a build: tile plans, the package format, lazy loading under an LRU, the
tiles a position prior picks. The tiles here are copies of the bundled demo map (a real cell
map) given different bounds; tests/cellmap/test_cellmap_tiles.py builds real tiles."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from soar.assets import demo_map_dir, demo_scans_dir
from soar.data.sequence import open_sequence
from soar.geometry.gravity import GravityPrior
from soar.mappkg import MANIFEST_FILE, MapError, TiledMap, list_versions, load_map, open_map, read_manifest
from soar.pose.tracking import PosePrior
from soar.tiles import INDEX_FILE, Tile, plan_tiles, write_tiled_package


def _demo() -> Path:
    root = demo_map_dir()
    return root / list_versions(root.parent, root.name)[-1]


# --- plans ------------------------------------------------------------------------------------------


def test_plan_covers_every_position_with_overlapping_tiles() -> None:
    rng = np.random.default_rng(0)
    xy = rng.uniform([-480, -230], [520, 250], (5000, 2))
    tiles = plan_tiles(xy, 500.0, 80.0)
    assert len(tiles) == 2 and len({t.name for t in tiles}) == 2  # 1,000 m x 480 m: two 500 m tiles
    inside = np.stack([t.contains(xy) for t in tiles])
    assert (inside.sum(axis=0) == 1).all()  # the bounds partition the positions ...
    grown = np.stack([t.contains(xy, t.margin) for t in tiles])
    assert (grown.sum(axis=0) == 2).any()  # ... the trained areas overlap
    (one,) = plan_tiles(xy[:10] * 0.01, 500.0, 80.0)  # a scene smaller than a tile: one tile of full size
    assert one.bounds[2] - one.bounds[0] == pytest.approx(500.0, abs=1e-3)


def test_plan_leaves_out_empty_tiles_and_refuses_bad_sizes() -> None:
    xy = np.array([[0.0, 0.0], [10.0, 10.0], [990.0, 990.0]])  # a diagonal: 2 of the 4 tiles hold positions
    assert len(plan_tiles(xy, 500.0, 0.0)) == 2
    with pytest.raises(ValueError, match="size"):
        plan_tiles(xy, 0.0, 10.0)
    with pytest.raises(ValueError, match="positions"):
        plan_tiles(np.zeros((0, 2)), 100.0, 10.0)
    with pytest.raises(ValueError, match="bounds"):
        Tile("bad", (0.0, 0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="plain"):
        Tile("../up", (0.0, 0.0, 1.0, 1.0))


# --- the package ----------------------------------------------------------------------------------


TILES = [Tile("west", (-200.0, -200.0, 0.0, 200.0), 50.0), Tile("east", (0.0, -200.0, 200.0, 200.0), 50.0)]


def _write(store: Path, tiles=TILES) -> Path:
    demo = _demo()
    first = read_manifest(demo)
    manifest = {
        "schema_version": first["schema_version"],
        "map_id": "tiled-demo",
        **{k: first[k] for k in ("geometry", "descriptors", "ransac", "confidence", "sensor", "limits")},
        "metrics": {},
    }
    return write_tiled_package(store, manifest, [(t, demo) for t in tiles])


@pytest.fixture
def tiled(tmp_path) -> Path:
    return _write(tmp_path / "store")


def test_tiled_package_lists_every_tile_with_bounds_and_checksums(tiled) -> None:
    manifest = json.loads((tiled / MANIFEST_FILE).read_text())
    assert manifest["method"] == "tiles" and manifest["model"]["file"] == INDEX_FILE
    assert [t["name"] for t in manifest["tiles"]] == ["west", "east"]
    for entry, tile in zip(manifest["tiles"], TILES, strict=True):
        assert entry["bounds"] == list(tile.bounds) and entry["margin"] == tile.margin
        assert set(entry["sha256"]) == {MANIFEST_FILE, "model.onnx", "surface.npz"}
        assert entry["bytes"] > 0 and (tiled / entry["dir"] / "model.onnx").is_file()
    assert json.loads((tiled / INDEX_FILE).read_text()) == manifest["tiles"]
    assert list_versions(tiled.parent.parent, "tiled-demo") == [tiled.name]


def test_open_map_gives_a_tiled_map_that_loads_nothing_yet(tiled) -> None:
    model = open_map(tiled.parent)
    assert isinstance(model, TiledMap) and model.map_id == "tiled-demo" and model.version == tiled.name
    assert model.loaded == [] and model.loads == 0
    assert model.memory_bytes() > model.model_bytes // 2 > 0


def test_a_prior_picks_its_tile_and_loads_only_that_one(tiled) -> None:
    model = load_map(tiled)
    assert model.select(PosePrior((-100.0, 0.0, 50.0), 10.0)) == ["west"]
    assert model.select(PosePrior((5.0, 0.0, 50.0), 10.0)) == ["east", "west"]  # 3 sigma reaches across
    assert model.select(PosePrior((900.0, 0.0, 50.0), 10.0)) == ["east"]  # off the map: the nearest
    assert model.select(None) == ["west", "east"]
    seq = open_sequence(demo_scans_dir())
    frame = seq[0]
    gravity = GravityPrior(tuple(frame.gravity), frame.gravity_sigma_deg)
    x, y = frame.pose[0, 3], frame.pose[1, 3]
    side = "west" if x < 0 else "east"
    loc = model.localize(frame.points, gravity=gravity, pose_prior=PosePrior((x, y, 50.0), 5.0))
    assert model.loaded == [side] and loc.tiles == (side,)
    assert loc.success and np.linalg.norm(loc.pose[:3, 3] - frame.pose[:3, 3]) < 5.0
    assert "tiles_ms" in loc.timings


def test_a_prior_stops_at_the_first_tile_that_localizes_and_goes_on_when_it_does_not(tiled) -> None:
    import dataclasses

    frame = open_sequence(demo_scans_dir())[0]
    gravity = GravityPrior(tuple(frame.gravity), frame.gravity_sigma_deg)
    x, y = frame.pose[0, 3], frame.pose[1, 3]
    near, far = ("west", "east") if x < 0 else ("east", "west")
    prior = PosePrior((x, y, 50.0), 400.0)  # 3 sigma reaches both tiles
    model = load_map(tiled)
    assert model.select(prior) == [near, far]
    loc = model.localize(frame.points, gravity=gravity, pose_prior=prior)
    assert loc.status == "localized" and loc.tiles == (near,) and model.loaded == [near]

    tile = model.tile(near)  # the nearest tile now answers "uncertain": the far one is searched too
    real = tile.localize
    tile.localize = lambda *a, **k: dataclasses.replace(real(*a, **k), status="uncertain", confidence=0.01)
    loc = model.localize(frame.points, gravity=gravity, pose_prior=prior)
    assert loc.status == "localized" and loc.tiles == (far, near)
    assert sorted(model.loaded) == sorted([near, far])


def test_without_a_prior_every_tile_is_searched_and_the_cache_is_bounded(tiled) -> None:
    model = load_map(tiled, cache_size=1)
    frame = open_sequence(demo_scans_dir())[0]
    gravity = GravityPrior(tuple(frame.gravity), frame.gravity_sigma_deg)
    loc = model.localize(frame.points, gravity=gravity, motion=object())  # what a tile does not take: dropped
    assert sorted(loc.tiles) == ["east", "west"] and loc.success
    assert len(model.loaded) == 1 and model.loads == 2
    model.tile("west")
    model.tile("west")
    assert model.loaded == ["west"] and model.loads == 3  # evicted east loaded west again, once


def test_a_corrupt_tile_is_refused_when_it_loads(tiled) -> None:
    manifest = tiled / "tiles" / "east" / MANIFEST_FILE
    manifest.write_text(manifest.read_text().replace('"map_id"', '"map_id" ', 1))
    model = load_map(tiled)  # the index is fine: the map loads
    model.tile("west")
    with pytest.raises(MapError, match="checksum"):
        model.tile("east")
    with pytest.raises(KeyError):
        model.tile("north")


def test_a_tampered_index_is_refused(tiled, tmp_path) -> None:
    copy = tmp_path / "copy" / "tiled-demo" / tiled.name
    shutil.copytree(tiled, copy)
    index = json.loads((copy / INDEX_FILE).read_text())
    index[0]["bounds"] = [-1000.0, -1000.0, 1000.0, 1000.0]
    (copy / INDEX_FILE).write_text(json.dumps(index))
    with pytest.raises(MapError, match="checksum"):
        load_map(copy)
    with pytest.raises(MapError, match="differ"):
        load_map(copy, verify=False)


def test_a_tiled_map_needs_distinct_tiles(tmp_path) -> None:
    with pytest.raises(ValueError, match="twice"):
        _write(tmp_path / "s", [TILES[0], TILES[0]])
    with pytest.raises(ValueError, match="at least one"):
        _write(tmp_path / "s", [])
    assert not any((tmp_path / "s" / "tiled-demo").iterdir())  # nothing half-written left


def test_the_service_registry_serves_a_tiled_map_under_one_id(tiled) -> None:
    from soar_service.registry import MapRegistry

    registry = MapRegistry(tiled.parent.parent)
    # What the server checks before serving a version (a tiled map's model file is its JSON
    # index, which no ONNX runtime reads: it was once refused here).
    assert registry.validate("tiled-demo")
    frame = open_sequence(demo_scans_dir())[0]
    gravity = GravityPrior(tuple(frame.gravity), frame.gravity_sigma_deg)
    with registry.lease("tiled-demo") as model:
        assert isinstance(model, TiledMap) and model.version == tiled.name
        loc = model.localize(
            frame.points, gravity=gravity, pose_prior=PosePrior(tuple(frame.pose[:3, 3]), 5.0)
        )
    assert loc.success and loc.status == "localized" and loc.mode == "tracking" and len(loc.tiles) == 1


def test_head_micro_batching_reaches_every_tile_a_tiled_map_loads(tiled) -> None:
    """The service's batching is a session wrapper each loaded tile gets (it once reached the
    first tile only, so later tiles and reloads ran unbatched)."""
    from soar_service.batching import HeadBatcher
    from soar_service.registry import MapRegistry

    registry = MapRegistry(tiled.parent.parent, head_batch_wait_ms=1.0, head_batch_callers=2)
    frame = open_sequence(demo_scans_dir())[0]
    gravity = GravityPrior(tuple(frame.gravity), frame.gravity_sigma_deg)
    with registry.lease("tiled-demo") as model:
        assert isinstance(model, TiledMap)
        model.localize(frame.points, gravity=gravity)  # no prior: every tile is searched
        sessions = [model.tile(name).pipeline.session for name in ("east", "west")]
    assert all(isinstance(s, HeadBatcher) and s.requests > 0 for s in sessions)
