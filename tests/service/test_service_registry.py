"""The map registry on its own: one load however many wait, LRU eviction that spares leased
maps, hot reload (admin and polling) that keeps the old version when the new one is broken."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest
from support import maps as testing
from support.service import corrupt_copy

from soar_service.errors import ServiceError
from soar_service.registry import MapRegistry


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    # Built once: exporting is the slow part; each test copies what it needs.
    store = tmp_path_factory.mktemp("built")
    a1 = Path(testing.make_tiny_map(store, "a", version="20260101T000000Z"))
    return {"a1": a1, "a2": a1}  # one export serves as every version: versions differ by name


def _install(src: Path, store: Path, map_id: str, version: str) -> Path:
    import json
    import shutil

    dest = store / map_id / version
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.copytree(src, dest)
    manifest = json.loads((dest / "manifest.json").read_text())
    manifest.update(map_id=map_id, version=version)
    (dest / "manifest.json").write_text(json.dumps(manifest))
    return dest


def test_one_load_for_many_waiters(built: dict[str, Path], tmp_path: Path) -> None:
    _install(built["a1"], tmp_path, "m", "v1")
    reg = MapRegistry(tmp_path)
    barrier = threading.Barrier(6)
    versions: list[str] = []

    def worker() -> None:
        barrier.wait()
        with reg.lease("m") as m:
            versions.append(m.version)

    threads = [threading.Thread(target=worker) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert versions == ["v1"] * 6 and reg.loads == 1


def test_newest_valid_version_and_pins(built: dict[str, Path], tmp_path: Path) -> None:
    _install(built["a1"], tmp_path, "m", "v1")
    _install(built["a1"], tmp_path, "m", "v2")
    corrupt_copy(built["a1"], tmp_path, "m", "v3")  # newest, broken: skipped
    with MapRegistry(tmp_path).lease("m") as m:
        assert m.version == "v2"
    with MapRegistry(tmp_path, pinned={"m": "v1"}).lease("m") as m:
        assert m.version == "v1"
    with pytest.raises(ServiceError) as info, MapRegistry(tmp_path, pinned={"m": "v9"}).lease("m"):
        pass
    assert info.value.code == "UNAVAILABLE"


def test_lru_eviction_never_evicts_a_leased_map(built: dict[str, Path], tmp_path: Path) -> None:
    for name in ("x", "y", "z"):
        _install(built["a1"], tmp_path, name, "v1")
    probe = MapRegistry(tmp_path)
    with probe.lease("x") as m:
        one = m.memory_bytes()
    reg = MapRegistry(tmp_path, memory_budget_bytes=int(1.5 * one))  # room for one map
    with reg.lease("x"):
        pass
    with reg.lease("y"):
        pass
    assert reg.loaded_ids() == ["y"] and reg.evictions == 1  # x was least recently used and idle
    with reg.lease("y"), reg.lease("z"):
        # y is leased: loading z goes over budget rather than pull y from under its request.
        assert sorted(reg.loaded_ids()) == ["y", "z"]
    with reg.lease("x"):
        pass
    assert reg.loaded_ids() == ["x"]


def test_hot_reload_swaps_and_keeps_old_on_broken(built: dict[str, Path], tmp_path: Path) -> None:
    _install(built["a1"], tmp_path, "m", "v1")
    reg = MapRegistry(tmp_path)
    with reg.lease("m") as m:
        assert m.version == "v1"
    _, swapped, msg = reg.reload("m")
    assert not swapped and "already" in msg
    _install(built["a2"], tmp_path, "m", "v2")
    info, swapped, _ = reg.reload("m")
    assert swapped and info["version"] == "v2"
    with reg.lease("m") as m:
        assert m.version == "v2"
    corrupt_copy(built["a2"], tmp_path, "m", "v3")
    info, swapped, msg = reg.reload("m")
    assert not swapped and info["version"] == "v2" and "checksum" in msg
    with reg.lease("m") as m:
        assert m.version == "v2"


def test_polling_picks_up_a_new_version(built: dict[str, Path], tmp_path: Path) -> None:
    _install(built["a1"], tmp_path, "m", "v1")
    reg = MapRegistry(tmp_path)
    with reg.lease("m"):
        pass
    corrupt_copy(built["a1"], tmp_path, "m", "v2")
    reg.poll_once()
    with reg.lease("m") as m:
        assert m.version == "v1"  # broken newer version: the old one keeps serving
    _install(built["a2"], tmp_path, "m", "v3")
    reg.poll_once()
    with reg.lease("m") as m:
        assert m.version == "v3"


def test_corrupt_map_is_unavailable_others_served(built: dict[str, Path], tmp_path: Path) -> None:
    _install(built["a1"], tmp_path, "good", "v1")
    corrupt_copy(built["a1"], tmp_path, "bad", "v1")
    (tmp_path / "empty").mkdir()
    reg = MapRegistry(tmp_path)
    assert reg.map_ids() == ["bad", "good"]
    for _ in range(2):  # the failure is remembered, and stays the same clear error
        with pytest.raises(ServiceError) as info, reg.lease("bad"):
            pass
        assert info.value.code == "UNAVAILABLE" and "checksum" in info.value.message
    with reg.lease("good") as m:
        assert m.map_id == "good"
    for bad, code in (("../good", "INVALID_ARGUMENT"), ("empty", "NOT_FOUND"), ("nope", "NOT_FOUND")):
        with pytest.raises(ServiceError) as info, reg.lease(bad):
            pass
        assert info.value.code == code


def test_version_named_unlike_its_manifest_is_refused_not_reloaded_forever(
    built: dict[str, Path], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    import shutil

    _install(built["a1"], tmp_path, "m", "v1")
    # A copy under a newer directory name whose manifest still says v1.
    shutil.copytree(tmp_path / "m" / "v1", tmp_path / "m" / "v2")
    reg = MapRegistry(tmp_path)
    with reg.lease("m") as m:
        assert m.version == "v1"
    assert reg.loads == 1
    for _ in range(3):
        reg.poll_once()
    assert reg.loads == 1  # before: loaded and warmed again on every poll ("swapped v1 -> v1")
    _, swapped, msg = reg.reload("m")
    assert not swapped and "directory" in msg and reg.loads == 1
    assert any("v2" in r.getMessage() and "directory" in r.getMessage() for r in caplog.records)


def test_corrupt_map_is_not_serving_at_discovery(built: dict[str, Path], tmp_path: Path) -> None:
    _install(built["a1"], tmp_path, "good", "v1")
    corrupt_copy(built["a1"], tmp_path, "bad", "v1")
    reg = MapRegistry(tmp_path)
    states: dict[str, str] = {}
    reg.add_listener(lambda map_id, state: states.__setitem__(map_id, state))
    reg.start(preload=[])
    try:
        # No request has touched either map yet.
        assert states == {"good": "serving", "bad": "not_serving"}
        assert "checksum" in (reg.info("bad")["error"] or "") and reg.loads == 0
        # A new corrupt map that appears later is caught by the poll the same way.
        corrupt_copy(built["a1"], tmp_path, "late", "v1")
        reg.poll_once(set(reg.map_ids()) - {"late"})
        assert states["late"] == "not_serving"
    finally:
        reg.stop()


def test_a_version_signature_covers_every_listed_file(tmp_path: Path) -> None:
    """A repaired surface layer changes the signature, so a version that failed is retried."""
    import os

    from support.maps import make_tiny_map

    from soar_service.store import version_signature as _version_signature

    version = make_tiny_map(tmp_path, "sig")
    before = _version_signature(version)
    surface = version / "surface.npz"
    st = surface.stat()
    os.utime(surface, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    assert _version_signature(version) != before


def test_the_candidate_loop_skips_a_bad_newest_version_on_load_and_reload(
    built: dict[str, Path], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Load and reload pick through one loop: the newest version that loads, a broken newer one
    skipped, and once it failed, skipped without trying it again until its files change."""

    def failures() -> list[str]:
        return [r.getMessage().split()[3] for r in caplog.records if "failed validation" in r.getMessage()]

    _install(built["a1"], tmp_path, "m", "v1")
    corrupt_copy(built["a1"], tmp_path, "m", "v2")
    reg = MapRegistry(tmp_path)
    with reg.lease("m") as m:
        assert m.version == "v1"  # load: the bad newest v2 skipped
    _install(built["a2"], tmp_path, "m", "v3")
    corrupt_copy(built["a1"], tmp_path, "m", "v4")
    info, swapped, msg = reg.reload("m")
    assert swapped and info["version"] == "v3" and msg == "swapped v1 -> v3"  # reload: v4 skipped
    info, swapped, msg = reg.reload("m")
    assert not swapped and info["version"] == "v3" and "v4: " in msg and "checksum" in msg
    reg.poll_once()
    assert failures() == ["v2", "v4"] and reg.loads == 2  # each bad version was tried once


def test_a_reload_asked_of_one_replica_reaches_the_others_through_the_store(
    built: dict[str, Path], tmp_path: Path
) -> None:
    """Two replicas over one store, neither polling (reload_interval_s 0): a reload asked of one
    makes the other serve the new version within seconds, through the store's reload marker."""
    import time

    _install(built["a1"], tmp_path, "m", "v1")
    asked, other = MapRegistry(tmp_path), MapRegistry(tmp_path)
    for reg in (asked, other):
        reg.start(preload=["m"])
    try:
        assert asked.wait_ready(60) and other.wait_ready(60)
        _install(built["a2"], tmp_path, "m", "v2")
        info, swapped, _ = asked.reload("m")
        assert swapped and info["version"] == "v2" and info["versions"] == ["v1", "v2"]
        deadline = time.monotonic() + 5
        while other.info("m")["version"] != "v2" and time.monotonic() < deadline:
            time.sleep(0.05)
        with other.lease("m") as m:
            assert m.version == "v2"
        time.sleep(1.5 * asked.watch_interval_s)  # its own marker: no second reload on the one asked
        assert asked.loads == 2 and other.loads == 2
    finally:
        for reg in (asked, other):
            reg.stop()
