"""The surface layer's cache: decoded once, memory-mapped after, never stale, optional."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from soar.geometry import surface_cache
from soar.geometry.surface import SurfaceLayer, build_surface
from soar.package import sha256_file
from soar.pose.refine import refine_pose


@pytest.fixture
def layer_file(tmp_path: Path) -> Path:
    rng = np.random.default_rng(3)
    ground = np.column_stack([rng.uniform(-40, 40, (20000, 2)), rng.normal(0, 0.05, 20000)])
    wall = np.column_stack([rng.uniform(-40, 40, 4000), np.full(4000, 12.0), rng.uniform(0, 8, 4000)])
    return build_surface(np.concatenate([ground, wall]), voxel=1.0).save(tmp_path / "surface.npz")


def _mapped(a: np.ndarray) -> bool:
    """Whether the array's memory is a file mapping (a plain view of an ``np.memmap``)."""
    return type(a) is np.ndarray and isinstance(a.base, np.memmap)


def _same(a: SurfaceLayer, b: SurfaceLayer) -> None:
    assert a.voxel == b.voxel
    for name, x in a.arrays().items():
        np.testing.assert_array_equal(np.asarray(x), np.asarray(b.arrays()[name]), err_msg=name)


def test_second_load_is_memory_mapped_and_equal(layer_file, tmp_path, monkeypatch) -> None:
    path = layer_file
    monkeypatch.setenv("SOAR_CACHE_DIR", str(tmp_path / "cache"))
    plain = SurfaceLayer.decode(path)
    first = SurfaceLayer.load(path, cache=True)
    second = SurfaceLayer.load(path, cache=True)
    for layer in (first, second):
        assert _mapped(layer.keys) and _mapped(layer.face_neighbours)
        _same(plain, layer)
    # The served step gives the same pose from either.
    rng = np.random.default_rng(5)
    scan = np.column_stack([rng.uniform(-20, 20, (3000, 2)), rng.normal(0, 0.03, 3000)])
    scan = np.concatenate(
        [scan, np.column_stack([rng.uniform(-20, 20, 500), np.full(500, 12.0), rng.uniform(0, 6, 500)])]
    )
    pose = np.eye(4)
    pose[:3, 3] = [0.4, -0.3, 0.2]
    a, _ = refine_pose(scan, pose, plain, np.zeros(3))
    b, _ = refine_pose(scan, pose, second, np.zeros(3))
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_entries_are_keyed_by_checksum(layer_file, tmp_path, monkeypatch) -> None:
    path = layer_file
    monkeypatch.setenv("SOAR_CACHE_DIR", str(tmp_path / "cache"))
    SurfaceLayer.load(path, cache=True)
    other = build_surface(np.random.default_rng(9).uniform(-5, 5, (500, 3)), voxel=1.0)
    other_path = other.save(tmp_path / "other.npz")
    _same(SurfaceLayer.load(other_path, cache=True), SurfaceLayer.decode(other_path))
    entries = sorted(p.name for p in (tmp_path / "cache" / "surface").iterdir())
    assert len(entries) == 2 and all(not e.startswith(".") for e in entries)
    with pytest.raises(ValueError, match="hex digest"):
        surface_cache.entry_dir(tmp_path, "../../etc")


def test_a_file_changed_in_place_is_decoded_afresh(layer_file, tmp_path, monkeypatch) -> None:
    path = layer_file
    monkeypatch.setenv("SOAR_CACHE_DIR", str(tmp_path / "cache"))
    SurfaceLayer.load(path, cache=True)
    path.write_bytes(path.read_bytes()[:500])  # truncated behind the cache's back
    with pytest.raises(ValueError, match="unreadable surface layer"):
        SurfaceLayer.load(path, cache=True)


def test_off_and_unwritable_caches_keep_the_layer_in_memory(layer_file, tmp_path, monkeypatch) -> None:
    path = layer_file
    monkeypatch.setenv("SOAR_CACHE_DIR", "off")
    layer = SurfaceLayer.load(path, cache=True)
    assert not _mapped(layer.keys)
    blocked = tmp_path / "blocked"
    blocked.write_text("a file where the cache directory should be")
    monkeypatch.setenv("SOAR_CACHE_DIR", str(blocked))
    layer = SurfaceLayer.load(path, cache=True)
    assert not _mapped(layer.keys)
    _same(layer, SurfaceLayer.decode(path))


def test_a_damaged_entry_is_rebuilt_not_served(layer_file, tmp_path, monkeypatch) -> None:
    path = layer_file
    monkeypatch.setenv("SOAR_CACHE_DIR", str(tmp_path / "cache"))
    SurfaceLayer.load(path, cache=True)
    entry = surface_cache.entry_dir(tmp_path / "cache" / "surface", sha256_file(path))
    (entry / "normal.npy").write_bytes(b"not an array")
    layer = SurfaceLayer.load(path, cache=True)  # decoded again, the entry written anew
    _same(layer, SurfaceLayer.decode(path))
    assert _mapped(layer.keys)
    assert np.load(entry / "normal.npy").shape == (len(layer), 3)


def test_a_user_without_a_home_gets_no_cache(monkeypatch) -> None:
    monkeypatch.delenv("SOAR_CACHE_DIR", raising=False)
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.setattr(surface_cache.os.path, "expanduser", lambda p: p)  # no HOME, no passwd entry
    assert surface_cache.cache_root() is None
    monkeypatch.setenv("XDG_CACHE_HOME", "/somewhere")
    assert surface_cache.cache_root() == Path("/somewhere/soar/surface")
