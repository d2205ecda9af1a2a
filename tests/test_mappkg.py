"""Map package writing and validation (no network needed for these)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from soar.mappkg import (
    MANIFEST_FILE,
    MapError,
    list_map_ids,
    list_versions,
    read_manifest,
    sha256_file,
    validate_manifest,
    validate_map_id,
    write_map_package,
)


def _manifest(map_id: str = "town") -> dict:
    return {
        "schema_version": 1,
        "map_id": map_id,
        "version": "",
        "model": {"file": "model.onnx", "sha256": "", "inputs": ["a"], "outputs": ["offsets"]},
        "geometry": {"voxel_size": 0.3},
        "scene_centre": [100.0, 200.0, 30.0],
        "ransac": {},
        "confidence": {},
        "sensor": {},
        "limits": {"min_points": 10, "max_points": 1000},
        "metrics": {"sr": 0.5},
    }


@pytest.fixture
def model_file(tmp_path: Path) -> Path:
    path = tmp_path / "model.bin"
    path.write_bytes(os.urandom(4096))
    return path


@pytest.mark.parametrize("bad", ["", "../etc", "a/b", "UPPER", ".hidden", "x" * 65, "a..b", "a b"])
def test_map_id_rejects_unsafe_names(bad: str) -> None:
    with pytest.raises(ValueError):
        validate_map_id(bad)


@pytest.mark.parametrize("good", ["demo", "town-2", "a.b_c", "0"])
def test_map_id_accepts_store_keys(good: str) -> None:
    assert validate_map_id(good) == good


def test_write_is_atomic_and_checksummed(tmp_path: Path, model_file: Path) -> None:
    store = tmp_path / "store"
    path = write_map_package(store, _manifest(), model_file, version="20260101T000000Z")
    assert path == store / "town" / "20260101T000000Z"
    manifest = read_manifest(path)
    assert manifest["version"] == "20260101T000000Z"
    assert manifest["model"]["sha256"] == sha256_file(path / "model.onnx") == sha256_file(model_file)
    assert manifest["model"]["bytes"] == 4096
    # nothing but the finished version is left in the map directory
    assert sorted(p.name for p in (store / "town").iterdir()) == ["20260101T000000Z"]
    assert list_map_ids(store) == ["town"]


def test_half_written_version_is_invisible(tmp_path: Path, model_file: Path) -> None:
    store = tmp_path / "store"
    write_map_package(store, _manifest(), model_file, version="20260101T000000Z")
    # what a crashed writer leaves behind: a hidden temporary directory
    (store / "town" / ".20260102T000000Z.abc").mkdir()
    assert list_versions(store, "town") == ["20260101T000000Z"]


def test_failed_write_leaves_nothing(tmp_path: Path, model_file: Path) -> None:
    store = tmp_path / "store"
    bad = _manifest()
    bad["scene_centre"] = [1.0, float("nan"), 2.0]
    with pytest.raises(MapError):
        write_map_package(store, bad, model_file, version="20260101T000000Z")
    assert list(p.name for p in (store / "town").iterdir()) == []


def test_versions_sort_oldest_first(tmp_path: Path, model_file: Path) -> None:
    store = tmp_path / "store"
    for v in ["20260103T000000Z", "20260101T000000Z", "20260102T000000Z"]:
        write_map_package(store, _manifest(), model_file, version=v)
    assert list_versions(store, "town") == ["20260101T000000Z", "20260102T000000Z", "20260103T000000Z"]
    with pytest.raises(FileExistsError):
        write_map_package(store, _manifest(), model_file, version="20260101T000000Z")


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda m: m.pop("geometry"), "missing field 'geometry'"),
        (lambda m: m.update(schema_version=99), "schema_version"),
        (lambda m: m.update(map_id="../x"), "invalid map id"),
        (lambda m: m["model"].update(file="../model.onnx"), "plain file name"),
        (lambda m: m.update(scene_centre=[1, 2]), "scene_centre"),
        (lambda m: m.update(limits={"min_points": 10, "max_points": 5}), "limits"),
        (lambda m: m.update(metrics=[1, 2]), "wrong type"),
    ],
)
def test_manifest_validation_names_the_problem(mutate, message: str) -> None:
    manifest = _manifest()
    mutate(manifest)
    with pytest.raises(MapError, match=message):
        validate_manifest(manifest)


def test_unreadable_manifest_is_a_map_error(tmp_path: Path) -> None:
    (tmp_path / MANIFEST_FILE).write_text("{not json")
    with pytest.raises(MapError, match="unreadable manifest"):
        read_manifest(tmp_path)
    (tmp_path / MANIFEST_FILE).write_text(json.dumps([1, 2]))
    with pytest.raises(MapError, match="not a JSON object"):
        read_manifest(tmp_path)


def test_a_map_of_the_paper_network_is_refused_naming_its_extra(tmp_path: Path) -> None:
    """The served route takes cell maps only; a network package says where it is evaluated."""
    from support.maps import make_tiny_map

    from soar.mappkg import MapError, load_map

    version = make_tiny_map(tmp_path, "net")
    manifest = json.loads((version / "manifest.json").read_text())
    manifest["method"] = "network"
    (version / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(MapError, match=r"paper's network.*soar paper eval.*soar\[paper\]"):
        load_map(version)
