"""Readers and writers of common point-cloud files, numpy only.

One implementation shared by the drone client, the service's upload endpoint and the data
readers: PCD (ascii, binary), PLY (ascii, binary little/big endian), KITTI `.bin` (float32
x, y, z, intensity), native `.xyz.bin`-style float32 xyz (`fmt="xyz"`) and `.npy`.

Every size a header declares is checked against the bytes actually present before anything
is allocated, so a hostile or truncated file raises `PointFileError` instead of exhausting
memory. Rows with a non-finite coordinate (PCD's "no return" NaNs) and rows at exactly the
origin (Ouster's zero fill for missing returns) are dropped by default: neither is a return.
"""

from __future__ import annotations

import io
import struct
from pathlib import Path

import numpy as np

__all__ = ["FORMATS", "PointFileError", "read_points", "write_pcd", "write_ply"]

FORMATS = ("pcd", "ply", "bin", "xyz", "npy")
# Headers longer than this are not point files (a PCD/PLY header is a few hundred bytes).
_MAX_HEADER = 64 * 1024

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4",
              ("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}  # fmt: skip
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


class PointFileError(ValueError):
    """A point file is malformed, truncated or of an unsupported kind."""


def read_points(source: str | Path | bytes, fmt: str | None = None, drop_invalid: bool = True) -> np.ndarray:
    """Read the xyz of a point file as an `(N, 3)` float32 array.

    `source` is a path or the file's bytes. `fmt` is one of `FORMATS`; when omitted it is
    taken from a path's suffix, else sniffed from the bytes (a headerless blob is KITTI
    `.bin`). Raises `PointFileError` on anything malformed.
    """
    if isinstance(source, str | Path):
        path = Path(source)
        if fmt is None:
            fmt = _format_from_suffix(path)
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise PointFileError(f"cannot read {path}: {exc}") from exc
    elif isinstance(source, bytes | bytearray | memoryview):
        data = bytes(source)
    else:
        raise PointFileError(f"expected a path or bytes, got {type(source).__name__}")
    fmt = (fmt or _sniff(data)).lower().lstrip(".")
    readers = {"pcd": _read_pcd, "ply": _read_ply, "bin": _read_kitti_bin, "xyz": _read_xyz, "npy": _read_npy}
    if fmt not in readers:
        raise PointFileError(f"unknown point format {fmt!r}; expected one of {', '.join(FORMATS)}")
    xyz = readers[fmt](data).astype(np.float32, copy=False)
    if drop_invalid and len(xyz):
        keep = np.isfinite(xyz).all(axis=1) & (xyz != 0).any(axis=1)
        xyz = xyz[keep]
    return np.ascontiguousarray(xyz)


def _format_from_suffix(path: Path) -> str:
    suffix = path.suffix.lower().lstrip(".")
    if suffix in ("pcd", "ply", "bin", "npy"):
        return suffix
    raise PointFileError(f"cannot tell the point format of {path.name!r}; pass fmt= (one of {FORMATS})")


def _sniff(data: bytes) -> str:
    head = data[:16]
    if head.startswith(b"ply"):
        return "ply"
    if head.startswith(b"\x93NUMPY"):
        return "npy"
    if head.startswith((b"# .PCD", b"VERSION", b"FIELDS", b"#")):
        return "pcd"
    return "bin"


# --------------------------------------------------------------------------- raw float32 blobs


def _read_float_rows(data: bytes, width: int, what: str) -> np.ndarray:
    row = 4 * width
    if len(data) % row:
        raise PointFileError(f"{what}: {len(data)} bytes is not a whole number of {row}-byte points")
    return np.frombuffer(data, dtype="<f4").reshape(-1, width)[:, :3]


def _read_kitti_bin(data: bytes) -> np.ndarray:
    return _read_float_rows(data, 4, "KITTI .bin (float32 x, y, z, intensity)")


def _read_xyz(data: bytes) -> np.ndarray:
    return _read_float_rows(data, 3, "float32 xyz")


# --------------------------------------------------------------------------- npy


def _read_npy(data: bytes) -> np.ndarray:
    buf = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(buf)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(buf)
        else:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(buf)
    except ValueError as exc:
        raise PointFileError(f"npy: bad header: {exc}") from exc
    if dtype.hasobject:
        raise PointFileError("npy: object arrays are not accepted")
    count = int(np.prod(shape, dtype=np.int64))
    need = count * dtype.itemsize
    body = data[buf.tell() :]
    if len(body) < need:
        raise PointFileError(f"npy: header declares {need} bytes of data, file has {len(body)}")
    arr = np.frombuffer(body, dtype=dtype, count=count).reshape(shape, order="F" if fortran else "C")
    if dtype.names:
        if not {"x", "y", "z"} <= set(dtype.names):
            raise PointFileError(f"npy: structured array without x, y, z fields: {dtype.names}")
        return np.stack([arr["x"], arr["y"], arr["z"]], axis=-1).reshape(-1, 3).astype(np.float32)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise PointFileError(f"npy: expected an (N, >=3) array, got shape {arr.shape}")
    if arr.dtype.kind not in "fiu":
        raise PointFileError(f"npy: expected a numeric array, got {arr.dtype}")
    return arr[:, :3]


# --------------------------------------------------------------------------- PCD


def _split_header(data: bytes, end_marker: bytes, what: str) -> tuple[list[str], int]:
    """Header lines (decoded) and the offset of the first body byte after `end_marker`'s line."""
    pos = 0
    lines: list[str] = []
    while True:
        nl = data.find(b"\n", pos, pos + _MAX_HEADER)
        if nl < 0:
            raise PointFileError(f"{what}: header not terminated (no '{end_marker.decode()}' line)")
        line = data[pos:nl].decode("ascii", errors="replace").strip()
        pos = nl + 1
        lines.append(line)
        if line.startswith(end_marker.decode()):
            return lines, pos
        if pos > _MAX_HEADER:
            raise PointFileError(f"{what}: header longer than {_MAX_HEADER} bytes")


def _lzf(src: bytes, size: int) -> bytes:
    """liblzf's decompression (PCL's binary_compressed), bounded by the ``size`` the file declares."""
    out, i = bytearray(), 0
    try:
        while i < len(src):
            ctrl, i = src[i], i + 1
            if ctrl < 32:  # a literal run of ctrl + 1 bytes
                out += src[i : i + ctrl + 1]
                i += ctrl + 1
                continue
            length, back = ctrl >> 5, (ctrl & 0x1F) << 8
            if length == 7:
                length, i = length + src[i], i + 1
            ref, i = len(out) - back - src[i] - 1, i + 1
            if ref < 0:
                raise IndexError("a reference before the start")
            for k in range(length + 2):  # may overlap what it writes
                out.append(out[ref + k])
            if len(out) > size:
                break
    except IndexError as exc:
        raise PointFileError(f"pcd: corrupt binary_compressed data ({exc})") from None
    if len(out) != size:
        raise PointFileError(f"pcd: binary_compressed data gives {len(out)} bytes, the header {size}")
    return bytes(out)


def _read_pcd(data: bytes) -> np.ndarray:
    lines, body_start = _split_header(data, b"DATA", "pcd")
    header: dict[str, list[str]] = {}
    for line in lines:
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
    try:
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = [t.upper() for t in header["TYPE"]]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        width = int(header["WIDTH"][0])
        height = int(header.get("HEIGHT", ["1"])[0])
        points = int(header.get("POINTS", [str(width * height)])[0])
        encoding = header["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as exc:
        raise PointFileError(f"pcd: incomplete or bad header ({exc})") from exc
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise PointFileError("pcd: FIELDS, SIZE, TYPE and COUNT differ in length")
    if points < 0 or min(counts, default=1) < 1:
        raise PointFileError("pcd: negative point count or field count")
    if not {"x", "y", "z"} <= set(fields):
        raise PointFileError(f"pcd: no x, y, z fields (has {fields})")
    # Repeated fields ("_" padding in PCL files) get unique names so numpy accepts them.
    dtype_fields = []
    for i, (name, size, typ, count) in enumerate(zip(fields, sizes, types, counts, strict=True)):
        if (typ, size) not in _PCD_TYPES:
            raise PointFileError(f"pcd: unsupported field type {typ}{size} for {name!r}")
        unique = name if name not in fields[:i] else f"{name}__{i}"
        dtype_fields.append((unique, "<" + _PCD_TYPES[(typ, size)], (count,) if count > 1 else ()))
    if encoding == "ascii":
        cols = sum(counts)
        tokens = data[body_start:].split()
        if len(tokens) < points * cols:
            raise PointFileError(
                f"pcd: header declares {points} points of {cols} values, body has {len(tokens)}"
            )
        try:
            table = np.array(tokens[: points * cols], dtype=np.float64).reshape(points, cols)
        except ValueError as exc:
            raise PointFileError(f"pcd: non-numeric value in ascii data ({exc})") from exc
        offsets = np.cumsum([0, *counts])
        return table[:, [offsets[fields.index(axis)] for axis in "xyz"]]
    if encoding == "binary":
        dtype = np.dtype(dtype_fields)
        need = points * dtype.itemsize
        body = data[body_start:]
        if len(body) < need:
            raise PointFileError(f"pcd: header declares {points} points ({need} bytes), body has {len(body)}")
        rec = np.frombuffer(body, dtype=dtype, count=points)
        return np.stack([rec[a].astype(np.float64).reshape(points, -1)[:, 0] for a in "xyz"], axis=1)
    if encoding == "binary_compressed":  # PCL's: sizes, then LZF of the fields one after another
        body, dtype = data[body_start:], np.dtype(dtype_fields)
        csize, usize = struct.unpack_from("<II", body) if len(body) >= 8 else (-1, -1)
        # LZF expands at most 88x (3 bytes -> 264): a larger claim is a bad file, not an allocation.
        if usize != points * dtype.itemsize or not 0 <= csize <= len(body) - 8 or usize > 88 * csize:
            raise PointFileError(f"pcd: compressed block of {usize} bytes for {points} points, or cut short")
        raw, out = _lzf(body[8 : 8 + csize], usize), dict[str, np.ndarray]()
        for name, base, shape in dtype_fields:
            n = points * (shape[0] if shape else 1)
            out[name] = np.frombuffer(raw, base, n, sum(v.nbytes for v in out.values())).reshape(points, -1)
        return np.stack([out[a][:, 0].astype(np.float64) for a in "xyz"], axis=1)
    raise PointFileError(f"pcd: unknown DATA encoding {encoding!r}")


# --------------------------------------------------------------------------- PLY


# A PLY element: its name, its record count and its properties (name, type, list count type).
_PlyElement = tuple[str, int, list[tuple[str, str, str | None]]]


def _read_ply(data: bytes) -> np.ndarray:
    if not data.startswith(b"ply"):
        raise PointFileError("ply: missing 'ply' magic")
    lines, body_start = _split_header(data, b"end_header", "ply")
    encoding, elements = _ply_header(lines[1:])
    vertex_index = _ply_vertex_index(elements)
    if encoding == "ascii":
        return _ply_ascii_vertices(data[body_start:], elements, vertex_index)
    return _ply_binary_vertices(data, body_start, encoding == "binary_little_endian", elements, vertex_index)


def _ply_header(lines: list[str]) -> tuple[str, list[_PlyElement]]:
    """The header's format and elements (the lines after the magic), their types checked."""
    encoding: str | None = None
    elements: list[_PlyElement] = []
    for line in lines:
        parts = line.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        try:
            if parts[0] == "format":
                encoding = parts[1]
            elif parts[0] == "element":
                count = int(parts[2])
                if count < 0:
                    raise PointFileError(f"ply: negative count for element {parts[1]!r}")
                elements.append((parts[1], count, []))
            elif parts[0] == "property":
                if not elements:
                    raise PointFileError("ply: property before any element")
                if parts[1] == "list":
                    elements[-1][2].append((parts[4], parts[3], parts[2]))  # name, item type, count type
                else:
                    elements[-1][2].append((parts[2], parts[1], None))
        except IndexError as exc:
            raise PointFileError(f"ply: malformed header line {line!r}") from exc
        except ValueError as exc:
            raise PointFileError(f"ply: malformed header line {line!r} ({exc})") from exc
    if encoding is None or encoding not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise PointFileError(f"ply: unknown format {encoding!r}")
    for _name, _count, props in elements:
        for pname, ptype, ctype in props:
            if ptype not in _PLY_TYPES or (ctype is not None and ctype not in _PLY_TYPES):
                raise PointFileError(f"ply: unknown property type for {pname!r}")
    return encoding, elements


def _ply_vertex_index(elements: list[_PlyElement]) -> int:
    """Which element holds the vertices: one with x, y, z and no list properties."""
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise PointFileError("ply: no vertex element")
    vertex_index = names.index("vertex")
    vprops = elements[vertex_index][2]
    vnames = [p[0] for p in vprops]
    if not {"x", "y", "z"} <= set(vnames):
        raise PointFileError(f"ply: vertex element has no x, y, z (has {vnames})")
    if any(p[2] is not None for p in vprops):
        raise PointFileError("ply: list properties in the vertex element are not supported")
    return vertex_index


def _ply_ascii_vertices(body: bytes, elements: list[_PlyElement], vertex_index: int) -> np.ndarray:
    """The vertices' x, y, z of an ascii body: one line per record, earlier elements skipped."""
    _, n_vertex, vprops = elements[vertex_index]
    vnames = [p[0] for p in vprops]
    skip = sum(e[1] for e in elements[:vertex_index])
    lines = body.split(b"\n", skip + n_vertex)
    rows = [r for r in lines[skip : skip + n_vertex] if r.strip()]
    if len(rows) < n_vertex:
        raise PointFileError(f"ply: header declares {n_vertex} vertices, body has {len(rows)} lines")
    tokens = b" ".join(rows).split()
    if len(tokens) != n_vertex * len(vprops):
        raise PointFileError("ply: ascii vertex lines do not match the declared properties")
    try:
        table = np.array(tokens, dtype=np.float64).reshape(n_vertex, len(vprops))
    except ValueError as exc:
        raise PointFileError(f"ply: non-numeric value in ascii data ({exc})") from exc
    return table[:, [vnames.index(a) for a in "xyz"]]


def _ply_binary_vertices(
    data: bytes, body_start: int, little: bool, elements: list[_PlyElement], vertex_index: int
) -> np.ndarray:
    """The vertices' x, y, z of a binary body, after the fixed-size records before them."""
    _, n_vertex, vprops = elements[vertex_index]
    order = "<" if little else ">"
    offset = body_start
    for name, count, props in elements[:vertex_index]:
        if any(p[2] is not None for p in props):
            raise PointFileError(f"ply: binary element {name!r} with list properties before the vertices")
        offset += count * sum(np.dtype(_PLY_TYPES[p[1]]).itemsize for p in props)
    dtype = np.dtype([(p[0], order + _PLY_TYPES[p[1]]) for p in vprops])
    need = n_vertex * dtype.itemsize
    if len(data) - offset < need:
        raise PointFileError(
            f"ply: header declares {n_vertex} vertices ({need} bytes), body has {len(data) - offset}"
        )
    rec = np.frombuffer(data, dtype=dtype, count=n_vertex, offset=offset)
    return np.stack([rec[a].astype(np.float64) for a in "xyz"], axis=1)


# --------------------------------------------------------------------------- writers


def _check_points(points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise PointFileError(f"expected (N, 3) points, got shape {pts.shape}")
    return pts


def write_pcd(path: str | Path, points: np.ndarray, binary: bool = True) -> None:
    """Write xyz as a PCD v0.7 file (float32 fields x, y, z), binary or ascii."""
    pts = _check_points(points).astype("<f4")
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
        f"COUNT 1 1 1\nWIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(pts)}\n"
        f"DATA {'binary' if binary else 'ascii'}\n"
    )
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        if binary:
            f.write(pts.tobytes())
        else:
            np.savetxt(f, pts, fmt="%.6f")


def write_ply(
    path: str | Path, points: np.ndarray, faces: np.ndarray | None = None, binary: bool = True
) -> None:
    """Write xyz (float32) and optional triangles as PLY, binary little endian or ascii."""
    pts = _check_points(points).astype("<f4")
    tris = None if faces is None else np.asarray(faces, dtype="<i4").reshape(-1, 3)
    header = f"ply\nformat {'binary_little_endian' if binary else 'ascii'} 1.0\n"
    header += f"element vertex {len(pts)}\nproperty float x\nproperty float y\nproperty float z\n"
    if tris is not None:
        header += f"element face {len(tris)}\nproperty list uchar int vertex_indices\n"
    header += "end_header\n"
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        if binary:
            f.write(pts.tobytes())
            if tris is not None:
                rec = np.empty(len(tris), dtype=[("n", "u1"), ("v", "<i4", (3,))])
                rec["n"] = 3
                rec["v"] = tris
                f.write(rec.tobytes())
        else:
            np.savetxt(f, pts, fmt="%.6f")
            if tris is not None:
                np.savetxt(f, np.column_stack([np.full(len(tris), 3), tris]), fmt="%d")
