"""The survey reader: a tiny LAS tile the test writes becomes a DSM scene with flights over it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

laspy = pytest.importorskip("laspy")

from soar.data.survey import FOOT, dsm, read_survey, survey_scene  # noqa: E402

WKT_FEET = (
    'PROJCS["test",GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563]],'
    'PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]],PROJECTION["Transverse_Mercator"],'
    'UNIT["foot",0.3048]]'
)


def _write_tile(path: Path, feet: bool) -> None:
    """A 240 x 200 ft (or m) tile at survey coordinates: sloping ground, a 60-unit block, a gap
    without returns and one bird far above everything."""
    xs, ys = np.meshgrid(np.arange(0, 240, 0.7), np.arange(0, 200, 0.7))
    x, y = xs.ravel() + 2_000_000.0, ys.ravel() + 500_000.0
    z = 100.0 + 0.05 * xs.ravel()
    block = (np.abs(xs.ravel() - 120) < 20) & (np.abs(ys.ravel() - 100) < 15)
    z[block] += 60.0
    gap = (np.abs(xs.ravel() - 40) < 6) & (np.abs(ys.ravel() - 40) < 6)
    x, y, z = x[~gap], y[~gap], z[~gap]
    x, y, z = np.r_[x, 2_000_200.0], np.r_[y, 500_150.0], np.r_[z, 400.0]
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = [0.01, 0.01, 0.01]
    header.offsets = [2_000_000.0, 500_000.0, 0.0]
    if feet:
        header.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(WKT_FEET))
    las = laspy.LasData(header)
    las.x, las.y, las.z = x, y, z
    las.write(str(path))


def test_tiny_las_in_feet_becomes_a_dsm_in_metres(tmp_path: Path) -> None:
    path = tmp_path / "tile.las"
    _write_tile(path, feet=True)
    cloud = read_survey(path)
    assert cloud.units == "ft"
    span = cloud.points[:, :2].max(0) - cloud.points[:, :2].min(0)
    np.testing.assert_allclose(span, [239.4 * FOOT, 199.5 * FOOT], atol=0.05)
    assert abs(cloud.points[:, :2].mean(0)).max() < 5  # centred on the tile
    xs, ys, z, info = dsm(cloud.points)
    assert info["resolution_m"] == 0.5 and info["holes_filled"] > 0 and info["spikes_clipped"] >= 1
    assert np.isfinite(z).all()
    top = z.max()
    np.testing.assert_allclose(top, (100 + 0.05 * 140 + 60) * FOOT, atol=0.2)  # the block, not the bird
    gx = np.argmin(np.abs(xs - (40 - 120) * FOOT))
    gy = np.argmin(np.abs(ys - (40 - 100) * FOOT))
    np.testing.assert_allclose(z[gy, gx], (100 + 0.05 * 40) * FOOT, atol=0.3)  # the gap, filled
    metres = read_survey(path, units="m")
    np.testing.assert_allclose(np.ptp(metres.points[:, 0]), 239.4, atol=0.05)


@pytest.mark.slow
def test_survey_scene_flies_above_the_top_and_simulates_scans(tmp_path: Path) -> None:
    pytest.importorskip("open3d")
    from soar.data.sequence import open_sequence
    from soar.data.survey import synth_survey
    from soar.data.synth import SynthConfig

    path = tmp_path / "tile.las"
    _write_tile(path, feet=False)
    scene = survey_scene(path)
    assert scene.kind == "survey" and scene.extent == pytest.approx(200, abs=1.5)
    assert scene.params["datum"] + 40 >= scene.params["top_m"] + 10
    summary = synth_survey(path, tmp_path / "out", SynthConfig(scenes=(), frames=2), sequences=("03",))
    seq = open_sequence(Path(summary["path"]) / "03")
    frame = seq[0]
    assert len(frame.points) > 500
    assert frame.pose[2, 3] > scene.params["top_m"]
    world = frame.points @ frame.pose[:3, :3].T + frame.pose[:3, 3]
    assert world[:, 2].min() > 100 - 2 and world[:, 2].max() < 100 + 0.05 * 240 + 60 + 2


def test_bad_survey_files_are_clear_errors(tmp_path: Path) -> None:
    from soar.data.base import DatasetError

    with pytest.raises(DatasetError, match="no such survey"):
        read_survey(tmp_path / "missing.las")
    bad = tmp_path / "bad.las"
    bad.write_bytes(b"LASF not really")
    with pytest.raises(DatasetError, match="cannot read"):
        read_survey(bad)
    txt = tmp_path / "tile.txt"
    txt.write_text("1 2 3\n")
    with pytest.raises(DatasetError, match="must be"):
        read_survey(txt)


def _write_points(
    path: Path, x: np.ndarray, y: np.ndarray, z: np.ndarray, vlrs: tuple = (), version: str = "1.2"
) -> None:
    header = laspy.LasHeader(point_format=3 if version == "1.2" else 6, version=version)
    header.scales = [0.01, 0.01, 0.01]
    header.offsets = [float(x.min()), float(y.min()), 0.0]
    header.vlrs.extend(vlrs)
    las = laspy.LasData(header)
    las.x, las.y, las.z = x, y, z
    las.write(str(path))


def _grid(width: float, depth: float, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    xs, ys = np.meshgrid(np.arange(0, width, spacing), np.arange(0, depth, spacing))
    return xs.ravel() + 400_000.0, ys.ravel() + 5_000_000.0, 100.0 + 0.01 * xs.ravel()


@pytest.mark.parametrize(
    ("version", "suffix", "offset", "value", "match"),
    [
        ("1.2", "las", 100, 1_070_000_000, "1070000000 VLRs"),  # PDAL's garbage_nVariableLength.las
        ("1.2", "las", 107, 4_000_000_000, "4000000000 points"),
        ("1.2", "laz", 100, 1_070_000_000, "1070000000 VLRs"),
        ("1.4", "las", 243, 1_070_000_000, "1070000000 extended VLRs"),
        ("1.4", "las", 247, 10**12, "1000000000000 points"),
        # Compressed points have no size to check: read in chunks, they end with the file.
        ("1.4", "laz", 247, 10**12, "cannot read"),
    ],
)
def test_a_header_declaring_absurd_counts_is_refused_before_reading(
    tmp_path: Path, version: str, suffix: str, offset: int, value: int, match: str
) -> None:
    """laspy reads every VLR and allocates every point a header declares: a corrupt count
    hung read_survey past 13 GB. Refused from the header, against the file's size, at once."""
    import struct
    import time

    path = tmp_path / f"lying.{suffix}"
    _write_points(path, *_grid(20, 20, 1.0), version=version)
    raw = bytearray(path.read_bytes())
    if offset == 243:  # the EVLRs' count, with where they start (after the points)
        struct.pack_into("<QI", raw, 235, len(raw), value)
    else:  # the VLRs' count (100), the point count (107; LAS 1.4's 64-bit one at 247)
        struct.pack_into("<Q" if offset == 247 else "<I", raw, offset, value)
    path.write_bytes(bytes(raw))
    start = time.monotonic()
    with pytest.raises(ValueError, match=match):
        read_survey(path)
    assert time.monotonic() - start < 2.0


def _geokeys(*keys: tuple[int, int]) -> object:
    vlr = laspy.vlrs.known.GeoKeyDirectoryVlr()
    vlr.geo_keys = [laspy.vlrs.known.GeoKeyEntryStruct(k, 0, 1, v) for k, v in keys]
    vlr.geo_keys_header.number_of_keys = len(keys)
    return vlr


WKT_COMPOUND = (
    'COMPD_CS["NAD83 / UTM 15N + NAVD88 height (ftUS)",PROJCS["NAD83 / UTM zone 15N",'
    'GEOGCS["NAD83",DATUM["North_American_Datum_1983",SPHEROID["GRS 1980",6378137,298.257222101]],'
    'PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]],PROJECTION["Transverse_Mercator"],'
    'UNIT["metre",1]],VERT_CS["NAVD88 height (ftUS)",VERT_DATUM["North American Vertical Datum 1988",2005],'
    'UNIT["US survey foot",0.304800609601219],AXIS["Gravity-related height",UP]]]'
)


@pytest.mark.parametrize(
    "vlr",
    [
        _geokeys((1024, 1), (3076, 9001), (4099, 9003)),  # projected, metres; vertical US feet
        laspy.vlrs.known.WktCoordinateSystemVlr(WKT_COMPOUND),
    ],
    ids=["geokeys", "wkt"],
)
def test_a_compound_crs_scales_x_y_by_its_horizontal_unit_and_z_by_its_vertical(
    tmp_path: Path, vlr: object
) -> None:
    from soar.data.survey import US_SURVEY_FOOT

    path = tmp_path / "compound.las"
    x, y, z = _grid(60, 50, 1.0)
    _write_points(path, x, y, z, (vlr,))
    cloud = read_survey(path)
    assert cloud.units == "m/us-ft"
    np.testing.assert_allclose(np.ptp(cloud.points[:, :2], axis=0), [59, 49], atol=0.02)
    np.testing.assert_allclose(cloud.points[:, 2].max(), z.max() * US_SURVEY_FOOT, atol=0.01)


def test_too_sparse_or_geographic_tiles_are_refused_with_what_to_do(tmp_path: Path) -> None:
    from soar.data.base import DatasetError

    sparse = tmp_path / "sparse.las"
    rng = np.random.default_rng(0)
    x, y = rng.uniform(0, 1000, 1000) + 400_000.0, rng.uniform(0, 1000, 1000) + 5_000_000.0
    _write_points(sparse, x, y, np.full(1000, 100.0))
    with pytest.raises(DatasetError, match=r"0\.001 points per m².*denser"):
        survey_scene(sparse)
    wkt_degrees = (
        'GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563]],'
        'PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]]'
    )
    lon, lat, _ = _grid(0.002, 0.002, 0.00005)
    for name, vlr in [
        ("wkt", laspy.vlrs.known.WktCoordinateSystemVlr(wkt_degrees)),
        ("geokeys", _geokeys((1024, 2), (2048, 4326))),  # GTModelTypeGeoKey 2: geographic
    ]:
        path = tmp_path / f"degrees-{name}.las"
        _write_points(path, lon - 400_000.0 + 13.4, lat - 5_000_000.0 + 52.5, np.full(len(lon), 40.0), (vlr,))
        with pytest.raises(DatasetError, match=r"degrees.*reproject"):
            read_survey(path)


def test_an_e57_with_two_posed_scans_reads_in_its_world_frame(tmp_path: Path) -> None:
    # Written by pye57 (libE57Format): each scan's pose is applied; a corrupt file is one error.
    from soar.data.base import DatasetError

    pye57 = pytest.importorskip("pye57")
    rng = np.random.default_rng(5)
    a, b = rng.uniform(0, 50, (3000, 3)), rng.uniform(0, 50, (2000, 3))
    path = tmp_path / "site.e57"
    e57 = pye57.E57(str(path), mode="w")
    for pts, shift in ((a, np.zeros(3)), (b, np.array([100.0, 0.0, 2.0]))):
        cols = {"cartesianX": pts[:, 0], "cartesianY": pts[:, 1], "cartesianZ": pts[:, 2]}
        e57.write_scan_raw(cols, translation=shift)
    e57.close()
    cloud = read_survey(path)
    assert len(cloud.points) == 5000 and cloud.units == "m"
    world = cloud.points + cloud.origin
    np.testing.assert_allclose(world, np.vstack([a, b + np.array([100.0, 0.0, 2.0])]), atol=1e-4)
    bad = tmp_path / "bad.e57"
    bad.write_bytes(path.read_bytes()[:2000])
    with pytest.raises(DatasetError, match=r"bad\.e57"):
        read_survey(bad)
