"""Round trips and malformed input for soar_client.pointfiles (numpy-only point file readers)."""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from soar_client.pointfiles import PointFileError, read_points, write_pcd, write_ply


@pytest.fixture
def cloud() -> np.ndarray:
    rng = np.random.default_rng(3)
    return (rng.normal(size=(500, 3)) * 40).astype(np.float32)


@pytest.mark.parametrize("binary", [True, False])
def test_pcd_round_trip(tmp_path: Path, cloud: np.ndarray, binary: bool) -> None:
    path = tmp_path / "scan.pcd"
    write_pcd(path, cloud, binary=binary)
    got = read_points(path)
    assert got.dtype == np.float32 and got.shape == cloud.shape
    np.testing.assert_allclose(got, cloud, atol=0 if binary else 1e-5)
    np.testing.assert_allclose(read_points(path.read_bytes()), got)  # bytes, sniffed


@pytest.mark.parametrize("binary", [True, False])
def test_ply_round_trip_with_faces(tmp_path: Path, cloud: np.ndarray, binary: bool) -> None:
    path = tmp_path / "mesh.ply"
    faces = np.arange(30).reshape(10, 3)
    write_ply(path, cloud, faces=faces, binary=binary)
    got = read_points(path)
    np.testing.assert_allclose(got, cloud, atol=0 if binary else 1e-5)


def test_pcd_with_extra_fields_and_nan(tmp_path: Path) -> None:
    # An organized Ouster-style file: intensity/ring fields, a NaN and a zero-filled missing return.
    rec = np.zeros(4, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2")])
    rec["x"] = [1, np.nan, 0, 4]
    rec["y"] = [2, 0, 0, 5]
    rec["z"] = [3, 0, 0, 6]
    header = (
        "VERSION 0.7\nFIELDS x y z intensity ring\nSIZE 4 4 4 4 2\nTYPE F F F F U\nCOUNT 1 1 1 1 1\n"
        "WIDTH 2\nHEIGHT 2\nPOINTS 4\nDATA binary\n"
    )
    data = header.encode() + rec.tobytes()
    np.testing.assert_array_equal(read_points(data, "pcd"), [[1, 2, 3], [4, 5, 6]])
    assert len(read_points(data, "pcd", drop_invalid=False)) == 4


def test_big_endian_ply() -> None:
    pts = np.array([[1.5, -2.0, 3.25]], dtype=">f8")
    header = b"ply\nformat binary_big_endian 1.0\nelement vertex 1\nproperty double x\nproperty double y\n"
    header += b"property double z\nend_header\n"
    np.testing.assert_array_equal(read_points(header + pts.tobytes()), [[1.5, -2.0, 3.25]])


def test_kitti_bin_and_npy(tmp_path: Path, cloud: np.ndarray) -> None:
    xyzi = np.column_stack([cloud, np.ones(len(cloud), np.float32)])
    (tmp_path / "000000.bin").write_bytes(xyzi.tobytes())
    np.testing.assert_array_equal(read_points(tmp_path / "000000.bin"), cloud)
    np.testing.assert_array_equal(read_points(cloud.tobytes(), "xyz"), cloud)
    buf = io.BytesIO()
    np.save(buf, cloud.astype(np.float64))
    np.testing.assert_allclose(read_points(buf.getvalue()), cloud)


@pytest.mark.parametrize(
    "data, fmt, message",
    [
        (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1000000000\nPOINTS 1000000000\n"
         b"DATA binary\n" + b"\0" * 24, "pcd", "declares"),
        (b"ply\nformat binary_little_endian 1.0\nelement vertex 99999999999\nproperty float x\n"
         b"property float y\nproperty float z\nend_header\n" + b"\0" * 12, "ply", "declares"),
        (b"FIELDS x y\nSIZE 4 4\nTYPE F F\nWIDTH 1\nDATA ascii\n1 2\n", "pcd", "x, y, z"),
        (b"VERSION 0.7\nFIELDS x y z\n", "pcd", "not terminated"),
        (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
         b"end_header\n1 2 3\n", "ply", "2 vertices"),
        (b"\0" * 13, "bin", "whole number"),
        (b"hello", "las", "unknown point format"),
    ],
)  # fmt: skip
def test_malformed_input_is_a_clear_error(data: bytes, fmt: str, message: str) -> None:
    with pytest.raises(PointFileError, match=message):
        read_points(data, fmt)


def test_npy_header_larger_than_data_is_refused() -> None:
    buf = io.BytesIO()
    np.save(buf, np.zeros((4, 3), np.float32))
    raw = buf.getvalue()
    hdr_len = int.from_bytes(raw[8:10], "little")
    header = raw[10 : 10 + hdr_len].replace(b"(4, 3)", b"(999999999, 3)")
    forged = raw[:8] + len(header).to_bytes(2, "little") + header + raw[10 + hdr_len :]
    with pytest.raises(PointFileError, match="declares"):
        read_points(forged, "npy")


def test_unknown_suffix_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(PointFileError, match="pass fmt"):
        read_points(tmp_path / "scan.las")
    with pytest.raises(PointFileError, match="cannot read"):
        read_points(tmp_path / "missing.pcd")


def test_pointfiles_is_numpy_only() -> None:
    code = (
        "import sys, soar_client.pointfiles\n"
        "bad = [m for m in ('torch', 'open3d', 'onnxruntime', 'soar') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_pcd_binary_compressed_as_open3d_writes_it(tmp_path: Path) -> None:
    # PCL's LZF layout, written by a library that is not ours; a repeated run exercises the
    # back references, random points the literal runs.
    o3d = pytest.importorskip("open3d")
    pts = np.random.default_rng(3).normal(0, 20, (5000, 3)).astype(np.float32)
    pts[:700] = [1.5, -2.0, 0.25]
    path = tmp_path / "c.pcd"
    o3d.io.write_point_cloud(
        str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)), compressed=True
    )
    data = path.read_bytes()
    assert b"DATA binary_compressed" in data
    np.testing.assert_array_equal(read_points(data, "pcd"), pts)
    head, body = data.split(b"binary_compressed\n", 1)
    for bad, message in (
        (body[:8] + bytes(len(body) - 8), "gives"),  # zeros: literal runs that end short
        (body[:-20], "cut short"),
        (body[:4] + (10**9).to_bytes(4, "little") + body[8:], "compressed block"),  # a size claim
    ):
        with pytest.raises(PointFileError, match=message):
            read_points(head + b"binary_compressed\n" + bad, "pcd")
