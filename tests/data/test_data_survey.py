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
