"""Tests of the scan readers and writers (PLY, PCD, XYZ/CSV/PTS, LAS/LAZ, E57) and of folder loading."""

from __future__ import annotations

import os
import struct
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from engine.core.errors import ExportError, ScanReadError
from engine.core.geometry import make_transform, quaternion_to_rotation, random_rotation
from engine.io import read_folder, read_scan_file, registered_extensions
from engine.io.e57 import write_e57
from engine.io.las import write_las
from engine.io.pcd import LZFError, lzf_compress, lzf_decompress, write_pcd
from engine.io.ply import PLY_TYPES, write_ply
from engine.io.xyz import write_xyz


def _shared_data() -> Path:
    env = os.environ.get("WEDNESDAY_SHARED_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1].parent / "shared" / "data"


SHARED = _shared_data()


def _need(rel: str) -> Path:
    p = SHARED / rel
    if not p.exists():
        pytest.skip(f"shared test data not available: {p} (set WEDNESDAY_SHARED_DATA to the data folder)")
    return p


@pytest.fixture
def cloud() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(7)
    n = 257
    pts = rng.normal(size=(n, 3)) * [3.0, 2.0, 1.0] + [10.0, -4.0, 2.5]
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return {
        "points": pts,
        "normals": nrm,
        "colors": rng.integers(0, 256, size=(n, 3)).astype(np.uint8),
        "intensity": rng.uniform(0, 1000, size=n).astype(np.float32),
    }


def _one(path: Path, name: str | None = None):
    scans = read_scan_file(path, name)
    assert len(scans) == 1
    s = scans[0]
    assert s.points.dtype == np.float64 and s.points.ndim == 2 and s.points.shape[1] == 3
    assert np.isfinite(s.points).all()
    return s


def _f32(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def test_all_formats_registered() -> None:
    exts = set(registered_extensions())
    assert {".ply", ".pcd", ".xyz", ".txt", ".csv", ".pts", ".las", ".laz", ".e57", ".ptx"} <= exts


# --------------------------------------------------------------------------------------------- PLY


@pytest.mark.parametrize("binary,big_endian", [(True, False), (True, True), (False, False)])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_ply_round_trip(tmp_path: Path, cloud: dict, binary: bool, big_endian: bool, dtype: type) -> None:
    p = tmp_path / "c.ply"
    write_ply(
        p,
        cloud["points"],
        cloud["normals"],
        cloud["colors"],
        cloud["intensity"],
        binary=binary,
        dtype=dtype,
        comments=["made by a test", "second line"],
        big_endian=big_endian,
    )
    s = _one(p, "c")
    fmt = "ascii" if not binary else ("binary_big_endian" if big_endian else "binary_little_endian")
    assert s.metadata["format"] == f"ply-{fmt}"
    assert s.name == "c" and s.num_points == len(cloud["points"])
    assert s.metadata["dropped_invalid_points"] == 0
    assert s.metadata["comments"] == ["made by a test", "second line"]
    if dtype is np.float64:
        np.testing.assert_array_equal(s.points, cloud["points"])
        np.testing.assert_array_equal(s.normals, cloud["normals"])
    else:  # float32 storage: exact float32 values (ASCII "%.9g" round-trips float32)
        np.testing.assert_array_equal(_f32(s.points), _f32(cloud["points"]))
        np.testing.assert_array_equal(_f32(s.normals), _f32(cloud["normals"]))
    np.testing.assert_array_equal(s.colors, cloud["colors"])
    np.testing.assert_array_equal(s.intensity, cloud["intensity"])
    assert not list(tmp_path.glob(".*"))  # no temporary file left


def _ply_header(
    fmt: str, elements: list[tuple[str, int, list[str]]], eol: str = "\n", extra: str = ""
) -> bytes:
    lines = ["ply", f"format {fmt} 1.0", "comment hand made", "obj_info something 1"]
    for name, count, props in elements:
        lines.append(f"element {name} {count}")
        lines += [f"property {p}" for p in props]
    lines.append(extra) if extra else None
    lines.append("end_header")
    return (eol.join(lines) + eol).encode()


def test_ply_ascii_crlf_with_range_grid_after(tmp_path: Path) -> None:
    pts = np.array([[0.5, 1.25, -2.0], [3.0, 4.0, 5.0], [1e-3, -7.5, 1e6]])
    body = "\r\n".join(" ".join(repr(float(v)) for v in r) for r in pts) + "\r\n"
    grid = "\r\n".join(["0", "1 0", "0", "1 1", "1 2", "0"]) + "\r\n"
    head = _ply_header(
        "ascii",
        [
            ("vertex", 3, ["float x", "float y", "float z"]),
            ("range_grid", 6, ["list uchar int vertex_indices"]),
        ],
        eol="\r\n",
    )
    p = tmp_path / "crlf.ply"
    p.write_bytes(head + body.encode() + grid.encode())
    s = _one(p)
    np.testing.assert_array_equal(s.points, pts)
    assert s.metadata["obj_info"] == ["something 1"]
    assert s.metadata["elements"] == [("vertex", 3), ("range_grid", 6)]


def test_ply_ascii_element_before_vertex(tmp_path: Path) -> None:
    head = _ply_header(
        "ascii",
        [
            ("camera", 2, ["float a", "float b"]),
            ("vertex", 2, ["double x", "double y", "double z", "uchar red", "uchar green", "uchar blue"]),
        ],
    )
    p = tmp_path / "a.ply"
    p.write_bytes(head + b"1 2\n3 4\n1 2 3 10 20 30\n4 5 6 40 50 60\n")
    s = _one(p)
    np.testing.assert_array_equal(s.points, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(s.colors, [[10, 20, 30], [40, 50, 60]])


@pytest.mark.parametrize("order", ["<", ">"])
def test_ply_binary_elements_before_vertex(tmp_path: Path, order: str) -> None:
    """Fixed-size, constant-list and variable-list elements before the vertex element, faces after."""
    fmt = "binary_little_endian" if order == "<" else "binary_big_endian"
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(50, 3))
    head = _ply_header(
        fmt,
        [
            ("camera", 3, ["float view_px", "short id", "uchar flag"]),
            ("tri", 4, ["list uchar int vertex_indices", "float quality"]),
            ("poly", 3, ["uchar kind", "list ushort uint idx", "list uchar double w"]),
            ("vertex", 50, ["double x", "double y", "double z"]),
            ("face", 2, ["list uchar int vertex_indices"]),
        ],
    )
    blob = bytearray(head)
    blob += np.zeros(3, dtype=np.dtype([("a", order + "f4"), ("b", order + "i2"), ("c", "u1")])).tobytes()
    for _ in range(4):
        blob += struct.pack(order + "B3if", 3, 0, 1, 2, 0.5)
    for k in (1, 4, 2):  # variable lengths
        blob += struct.pack(order + "BH", 7, k) + struct.pack(order + f"{k}I", *range(k))
        blob += struct.pack(order + "B", 2) + struct.pack(order + "2d", 1.0, 2.0)
    blob += pts.astype(order + "f8").tobytes()
    blob += struct.pack(order + "B3i", 3, 0, 1, 2) + struct.pack(order + "B4i", 4, 0, 1, 2, 3)
    p = tmp_path / "b.ply"
    p.write_bytes(bytes(blob))
    s = _one(p)
    np.testing.assert_array_equal(s.points, pts)


def test_ply_vertex_with_list_property(tmp_path: Path) -> None:
    props = ["float x", "list uchar int idx", "float y", "float z"]
    p = tmp_path / "vl.ply"
    p.write_bytes(_ply_header("ascii", [("vertex", 2, props)]) + b"1 2 7 8 2 3\n4 0 5 6\n")
    np.testing.assert_array_equal(_one(p).points, [[1, 2, 3], [4, 5, 6]])
    head = _ply_header("binary_little_endian", [("vertex", 2, props)])
    row = struct.pack("<fB2iff", 1, 2, 7, 8, 2, 3)
    p.write_bytes(head + row + struct.pack("<fB2iff", 4, 2, 7, 8, 5, 6))
    np.testing.assert_array_equal(_one(p).points, [[1, 2, 3], [4, 5, 6]])
    p.write_bytes(head + row + struct.pack("<fBiff", 4, 1, 7, 5, 6))
    with pytest.raises(ScanReadError, match="variable-length"):
        read_scan_file(p)


@pytest.mark.parametrize("ptype", sorted(PLY_TYPES))
@pytest.mark.parametrize("binary", [True, False])
def test_ply_every_scalar_type(tmp_path: Path, ptype: str, binary: bool) -> None:
    code = PLY_TYPES[ptype]
    vals = np.array([[1, 2, 3], [4, 5, 6], [7, 8, 9]], dtype=code)
    if code[0] == "i":
        vals[1] *= -1
    fmt = "binary_little_endian" if binary else "ascii"
    head = _ply_header(fmt, [("vertex", 3, [f"{ptype} x", f"{ptype} y", f"{ptype} z", "uchar alpha"])])
    p = tmp_path / f"{ptype}.ply"
    if binary:
        rows = np.zeros(
            3, dtype=np.dtype([("x", "<" + code), ("y", "<" + code), ("z", "<" + code), ("a", "u1")])
        )
        for j, c in enumerate("xyz"):
            rows[c] = vals[:, j]
        p.write_bytes(head + rows.tobytes())
    else:
        p.write_bytes(head + "".join(" ".join(str(v) for v in r) + " 255\n" for r in vals.tolist()).encode())
    s = _one(p)
    np.testing.assert_array_equal(s.points, vals.astype(np.float64))


def test_ply_attribute_aliases(tmp_path: Path) -> None:
    head = _ply_header(
        "ascii",
        [
            (
                "vertex",
                2,
                [
                    "float x",
                    "float y",
                    "float z",
                    "float nx",
                    "float ny",
                    "float nz",
                    "ushort diffuse_red",
                    "ushort diffuse_green",
                    "ushort diffuse_blue",
                    "float scalar_intensity",
                ],
            )
        ],
    )
    p = tmp_path / "alias.ply"
    p.write_bytes(head + b"0 0 0 0 0 1 65535 0 32896 0.5\n1 1 1 1 0 0 0 65535 257 -2\n")
    s = _one(p)
    np.testing.assert_array_equal(s.colors, [[255, 0, 128], [0, 255, 1]])
    np.testing.assert_array_equal(s.intensity, np.float32([0.5, -2]))
    np.testing.assert_array_equal(s.normals, [[0, 0, 1], [1, 0, 0]])
    head = _ply_header(
        "ascii",
        [
            (
                "vertex",
                2,
                ["float x", "float y", "float z", "float r", "float g", "float b", "uchar reflectance"],
            )
        ],
    )
    p.write_bytes(head + b"0 0 0 1 0 0.5 7\n1 1 1 0 1 0 9\n")
    s = _one(p)
    np.testing.assert_array_equal(s.colors, [[255, 0, 128], [0, 255, 0]])
    np.testing.assert_array_equal(s.intensity, np.float32([7, 9]))


def test_ply_nan_points_dropped_and_counted(tmp_path: Path) -> None:
    pts = np.array([[0, 0, 0], [np.nan, 1, 2], [1, 2, 3], [np.inf, 0, 0]], dtype=np.float64)
    p = tmp_path / "nan.ply"
    write_ply(p, pts, colors=np.array([[1, 2, 3]] * 4, dtype=np.uint8))
    s = _one(p)
    assert s.num_points == 2 and s.metadata["dropped_invalid_points"] == 2
    np.testing.assert_array_equal(s.points, [[0, 0, 0], [1, 2, 3]])
    assert s.colors.shape == (2, 3)
    write_ply(p, np.full((5, 3), np.nan))
    with pytest.raises(ScanReadError, match="no valid points"):
        read_scan_file(p)


@pytest.mark.parametrize("binary", [True, False])
def test_ply_truncated(tmp_path: Path, binary: bool) -> None:
    p = tmp_path / "t.ply"
    write_ply(p, np.arange(300, dtype=float).reshape(100, 3), binary=binary, dtype=np.float32)
    data = p.read_bytes()
    if binary:
        p.write_bytes(data[: len(data) - 12 * 40 - 5])
        expected = "truncated: header declares 100 vertices, file holds 59"
    else:
        lines = data.split(b"\n")
        head_end = lines.index(b"end_header") + 1
        p.write_bytes(b"\n".join(lines[: head_end + 60]) + b"\n")
        expected = "truncated: header declares 100 vertices, file holds 60"
    with pytest.raises(ScanReadError) as ei:
        read_scan_file(p)
    assert expected in ei.value.reason


def test_ply_huge_count_fails_fast(tmp_path: Path) -> None:
    for fmt in ("binary_little_endian", "ascii"):
        p = tmp_path / f"huge_{fmt}.ply"
        p.write_bytes(
            _ply_header(fmt, [("vertex", 10**15, ["float x", "float y", "float z"])]) + b"\x00" * 24
        )
        t0 = time.perf_counter()
        with pytest.raises(ScanReadError, match="truncated"):
            read_scan_file(p)
        assert time.perf_counter() - t0 < 1.0
    p = tmp_path / "huge_before.ply"
    p.write_bytes(
        _ply_header(
            "binary_little_endian",
            [("face", 10**12, ["list uchar int v"]), ("vertex", 1, ["float x", "float y", "float z"])],
        )
        + b"\x00" * 24
    )
    with pytest.raises(ScanReadError, match="truncated"):
        read_scan_file(p)


@pytest.mark.parametrize(
    "content,match",
    [
        (b"", "empty"),
        (b"plx\nformat ascii 1.0\n", "magic"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n1\n", "end_header"),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n",
            "x/y/z",
        ),
        (b"ply\nformat ascii 1.0\nelement vertex -3\nproperty float x\nend_header\n", "negative"),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float128 x\nend_header\n",
            "unknown property type",
        ),
        (b"ply\nformat binary_middle_endian 1.0\nelement vertex 1\nend_header\n", "unsupported format"),
        (
            b"ply\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n",
            "format",
        ),
        (
            b"ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int v\nend_header\n3 0 1 2\n",
            "no vertex",
        ),
        (
            b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
            b"end_header\n1 2 3\n4 five 6\n",
            "non-numeric",
        ),
        (
            b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
            b"end_header\n1 2 3 4\n5 6 7 8\n",
            "values",
        ),
        (
            b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
            "no vertices",
        ),
        (b"ply\nformat ascii 1.0\nbogus line\nend_header\n", "unknown keyword"),
    ],
)
def test_ply_bad_files(tmp_path: Path, content: bytes, match: str) -> None:
    p = tmp_path / "bad.ply"
    p.write_bytes(content)
    with pytest.raises(ScanReadError, match=match):
        read_scan_file(p)


def test_ply_writer_is_atomic(tmp_path: Path) -> None:
    p = tmp_path / "keep.ply"
    write_ply(p, np.zeros((2, 3)))
    before = p.read_bytes()
    with pytest.raises(ExportError):
        write_ply(p, np.zeros((2, 4)))
    with pytest.raises(ExportError):
        write_ply(p, np.zeros((2, 3)), colors=np.zeros((3, 3)))
    assert p.read_bytes() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["keep.ply"]


@pytest.mark.slow
def test_ply_10m_points_memory(tmp_path: Path) -> None:
    """A 10-million-point float32 binary PLY reads with peak memory a few times its raw size."""
    n = 10_000_000
    rng = np.random.default_rng(0)
    pts = rng.random((n, 3), dtype=np.float32)
    p = tmp_path / "big.ply"
    write_ply(p, pts, dtype=np.float32)
    raw = n * 12
    del pts
    tracemalloc.start()
    try:
        t0 = time.perf_counter()
        s = read_scan_file(p)[0]
        elapsed = time.perf_counter() - t0
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert s.num_points == n
    # raw rows (1x) + float64 points (2x) + finiteness masks: well under 4x the raw size
    assert peak < 4 * raw, f"peak {peak / 1e6:.0f} MB for {raw / 1e6:.0f} MB of raw data"
    assert elapsed < 10.0


# --------------------------------------------------------------------------------------------- PCD


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_pcd_round_trip(tmp_path: Path, cloud: dict, data: str, dtype: type) -> None:
    p = tmp_path / "c.pcd"
    write_pcd(
        p, cloud["points"], cloud["normals"], cloud["colors"], cloud["intensity"], data=data, dtype=dtype
    )
    s = _one(p, "c")
    assert s.metadata["format"] == f"pcd-{data}"
    assert s.world_from_scan_prior is None
    if dtype is np.float64:
        np.testing.assert_array_equal(s.points, cloud["points"])
        np.testing.assert_array_equal(s.normals, cloud["normals"])
    else:
        np.testing.assert_array_equal(_f32(s.points), _f32(cloud["points"]))
        np.testing.assert_array_equal(_f32(s.normals), _f32(cloud["normals"]))
    np.testing.assert_array_equal(s.colors, cloud["colors"])
    np.testing.assert_array_equal(s.intensity, cloud["intensity"])


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_pcd_organised_nan_and_viewpoint(tmp_path: Path, data: str) -> None:
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(4 * 6, 3)).astype(np.float32).astype(np.float64)
    bad = np.zeros(24, dtype=bool)
    bad[[0, 5, 6, 23]] = True
    pts[bad] = np.nan
    T = make_transform(random_rotation(rng), [1.0, -2.0, 0.5])
    p = tmp_path / "org.pcd"
    write_pcd(p, pts, data=data, viewpoint=T, width=6, height=4)
    s = _one(p)
    assert s.num_points == 20 and s.metadata["dropped_invalid_points"] == 4
    assert s.metadata["organized"] and (s.metadata["width"], s.metadata["height"]) == (6, 4)
    np.testing.assert_array_equal(_f32(s.points), pts[~bad])
    np.testing.assert_allclose(s.world_from_scan_prior, T, atol=1e-12)


def test_lzf_round_trip_and_corruption() -> None:
    rng = np.random.default_rng(5)
    samples = [
        b"",
        b"a",
        b"aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa",
        bytes(10000),
        rng.integers(0, 256, 5000, dtype=np.uint8).tobytes(),
        np.repeat(rng.integers(0, 4, 3000, dtype=np.uint8), rng.integers(1, 20, 3000)).tobytes(),
    ]
    for raw in samples:
        comp = lzf_compress(raw)
        assert bytes(lzf_decompress(comp, len(raw))) == raw
    # hand-made stream: literal "abc", then a back-reference of length 7 at distance 3 (overlapping)
    stream = bytes([2]) + b"abc" + bytes([(5 << 5) | 0, 2])
    assert bytes(lzf_decompress(stream, 10)) == b"abcabcabca"
    for bad, size in [
        (bytes([2]) + b"ab", 3),
        (bytes([(1 << 5), 5]), 3),
        (bytes([0]) + b"a", 5),
        (bytes([0xE0]), 9),
    ]:
        with pytest.raises(LZFError):
            lzf_decompress(bad, size)


def _pcd_head(
    fields: str, size: str, type_: str, count: str | None, n: int, data: str, extra: str = ""
) -> bytes:
    lines = ["# .PCD v0.7", "VERSION 0.7", f"FIELDS {fields}", f"SIZE {size}", f"TYPE {type_}"]
    if count is not None:
        lines.append(f"COUNT {count}")
    lines += [f"WIDTH {n}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {n}"]
    if extra:
        lines.append(extra)
    lines.append(f"DATA {data}")
    return ("\n".join(lines) + "\n").encode()


def test_pcd_packed_rgb_variants_and_count_fields(tmp_path: Path) -> None:
    n = 5
    rng = np.random.default_rng(2)
    xyz = rng.normal(size=(n, 3)).astype("<f4")
    hist = rng.normal(size=(n, 4)).astype("<f4")
    rgba = np.array([0xFF102030, 0x00FFFFFF, 0x80000000, 0x12345678, 0xFFFFFFFF], dtype="<u4")
    cols = np.stack([(rgba >> 16) & 255, (rgba >> 8) & 255, rgba & 255], 1).astype(np.uint8)
    head = _pcd_head("x y z hist rgba", "4 4 4 4 4", "F F F F U", "1 1 1 4 1", n, "binary")
    rows = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("h", "<f4", (4,)), ("c", "<u4")])
    rows["x"], rows["y"], rows["z"], rows["h"], rows["c"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], hist, rgba
    p = tmp_path / "rgba.pcd"
    p.write_bytes(head + rows.tobytes())
    s = _one(p)
    np.testing.assert_array_equal(s.points, xyz.astype(np.float64))
    np.testing.assert_array_equal(s.colors, cols)
    # the same, binary_compressed (structure of arrays) with trailing zero padding as old PCL wrote it
    soa = xyz[:, 0].tobytes() + xyz[:, 1].tobytes() + xyz[:, 2].tobytes() + hist.tobytes() + rgba.tobytes()
    comp = lzf_compress(soa)
    head = _pcd_head("x y z hist rgba", "4 4 4 4 4", "F F F F U", "1 1 1 4 1", n, "binary_compressed")
    p.write_bytes(head + struct.pack("<II", len(comp), len(soa)) + comp + bytes(3912))
    s = _one(p)
    np.testing.assert_array_equal(s.points, xyz.astype(np.float64))
    np.testing.assert_array_equal(s.colors, cols)
    # ASCII, PCL >= 1.8 writes rgb (TYPE F) as the uint32 value; v0.6 header without COUNT
    head = _pcd_head("x y z rgb", "4 4 4 4", "F F F F", None, 2, "ascii")
    p.write_bytes(head + f"1 2 3 {0xFF102030}\n4 5 6 16777215\n".encode())
    s = _one(p)
    np.testing.assert_array_equal(s.colors, [[0x10, 0x20, 0x30], [255, 255, 255]])
    # old writers: the float whose bits are the colour
    f = float(np.array([0x00102030], dtype="<u4").view("<f4")[0])
    p.write_bytes(head + f"1 2 3 {f!r}\n4 5 6 nan\n".encode())
    s = _one(p)
    np.testing.assert_array_equal(s.colors[0], [0x10, 0x20, 0x30])


@pytest.mark.parametrize(
    "content,match",
    [
        (b"", "empty"),
        (b"ply\nformat ascii 1.0\n", "not a PCD"),
        (
            _pcd_head("x y z", "4 4 4", "F F F", "1 1 1", 3, "binary") + bytes(20),
            "truncated: header declares 3 points",
        ),
        (_pcd_head("x y", "4 4", "F F", "1 1", 1, "ascii") + b"1 2\n", "'z'"),
        (_pcd_head("x y z", "4 4", "F F F", "1 1 1", 1, "ascii") + b"1 2 3\n", "lengths differ"),
        (_pcd_head("x y z", "4 4 3", "F F F", "1 1 1", 1, "ascii") + b"1 2 3\n", "SIZE"),
        (_pcd_head("x y z", "4 4 4", "F F Q", "1 1 1", 1, "ascii") + b"1 2 3\n", "TYPE"),
        (_pcd_head("x y z", "4 4 4", "F F F", "1 1 1", 1, "lzma") + b"1 2 3\n", "DATA"),
        (_pcd_head("x y z", "4 4 4", "F F F", "1 1 1", 2, "ascii") + b"1 2 3\n", "truncated"),
        (_pcd_head("x y z", "4 4 4", "F F F", "1 1 1", 1, "ascii") + b"1 2 zz\n", "non-numeric"),
        (_pcd_head("x y z", "4 4 4", "F F F", "1 1 1", 10**15, "binary") + bytes(12), "truncated"),
        (
            _pcd_head("x y z", "4 4 4", "F F F", "1 1 1", 2, "binary_compressed")
            + struct.pack("<II", 5, 24)
            + bytes(5),
            "LZF",
        ),
        (
            _pcd_head("x y z", "4 4 4", "F F F", "1 1 1", 2, "binary_compressed")
            + struct.pack("<II", 50, 24)
            + bytes(5),
            "truncated",
        ),
        (
            _pcd_head("x y z", "4 4 4", "F F F", "1 1 1", 2, "binary_compressed") + struct.pack("<II", 2, 25),
            "size",
        ),
        (
            _pcd_head("x y z", "4 4 4", "F F F", "1 1 1", 10**9, "binary_compressed")
            + struct.pack("<II", 10, 12 * 10**9 % 2**32),
            "size",
        ),
        (
            b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 3\nHEIGHT 2\nPOINTS 5\nDATA ascii\n",
            "WIDTH",
        ),
        (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nPOINTS 1\n", "no DATA"),
        (
            _pcd_head("x y z", "4 4 4", "F F F", "1 1 1", 1, "ascii", extra="VIEWPOINT 0 0 0 1 0 0")
            + b"1 2 3\n",
            "VIEWPOINT",
        ),
    ],
)
def test_pcd_bad_files(tmp_path: Path, content: bytes, match: str) -> None:
    p = tmp_path / "bad.pcd"
    p.write_bytes(content)
    with pytest.raises(ScanReadError, match=match):
        read_scan_file(p)


def test_pcd_header_variants(tmp_path: Path) -> None:
    p = tmp_path / "v.pcd"
    # no WIDTH/HEIGHT (POINTS only), CRLF header, COLUMNS alias of old writers
    p.write_bytes(
        b"VERSION .5\r\nCOLUMNS x y z intensity\r\nSIZE 4 4 4 4\r\nTYPE F F F F\r\nPOINTS 2\r\n"
        b"DATA ascii\r\n1 2 3 9\r\n4 5 6 8\r\n"
    )
    s = _one(p)
    np.testing.assert_array_equal(s.points, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(s.intensity, [9, 8])
    assert s.metadata["width"] == 2 and not s.metadata["organized"]


def test_pcd_nan_only(tmp_path: Path) -> None:
    p = tmp_path / "nan.pcd"
    write_pcd(p, np.full((12, 3), np.nan), data="binary_compressed", width=4, height=3)
    with pytest.raises(ScanReadError, match="no valid points"):
        read_scan_file(p)


# --------------------------------------------------------------------------------------------- text


def test_xyz_round_trips(tmp_path: Path, cloud: dict) -> None:
    pts, col, inten, nrm = cloud["points"], cloud["colors"], cloud["intensity"], cloud["normals"]
    p = tmp_path / "a.xyz"
    write_xyz(p, pts)
    s = _one(p)
    np.testing.assert_array_equal(s.points, pts)
    assert s.metadata["format"] == "xyz" and s.colors is None and s.intensity is None
    p = tmp_path / "b.csv"
    write_xyz(p, pts, colors=col, delimiter=",", header=True)
    s = _one(p)
    np.testing.assert_array_equal(s.points, pts)
    np.testing.assert_array_equal(s.colors, col)
    assert s.metadata["delimiter"] == "comma" and s.metadata["header_names"] == ["x", "y", "z", "r", "g", "b"]
    p = tmp_path / "c.pts"
    pts_int = np.rint(np.linspace(-2048, 2047, len(pts)))
    write_xyz(p, pts, colors=col, intensity=pts_int)
    assert p.read_text().splitlines()[0] == str(len(pts))
    s = _one(p)
    np.testing.assert_array_equal(s.points, pts)
    np.testing.assert_array_equal(s.colors, col)
    np.testing.assert_array_equal(s.intensity, pts_int.astype(np.float32))
    assert s.metadata["intensity_range"] == [-2048.0, 2047.0]
    assert s.metadata["columns"] == ["x", "y", "z", "intensity", "r", "g", "b"]
    p = tmp_path / "d.txt"
    write_xyz(p, pts, normals=nrm, delimiter="\t")
    s = _one(p)
    np.testing.assert_array_equal(s.normals, nrm)
    p = tmp_path / "e.xyz"
    write_xyz(p, pts, intensity=inten)
    s = _one(p)
    np.testing.assert_array_equal(s.intensity, inten)


@pytest.mark.parametrize(
    "text,expect_pts,expect_cols",
    [
        (
            "//X Y Z R G B\r\n1 2 3 255 0 0\r\n4 5 6 0 255 0\r\n",
            [[1, 2, 3], [4, 5, 6]],
            [[255, 0, 0], [0, 255, 0]],
        ),
        ("# comment\nX,Y,Z,Red,Green,Blue\n1,2,3,9,8,7\n", [[1, 2, 3]], [[9, 8, 7]]),
        ("r g b x y z\n1 2 3 4 5 6\n", [[4, 5, 6]], [[1, 2, 3]]),
        ("1,5;2,5;3,5\n4;5;6\n", [[1.5, 2.5, 3.5], [4, 5, 6]], None),
        ("2\n1 2 3\n4 5 6\n", [[1, 2, 3], [4, 5, 6]], None),
        ("  1 2 3 \n\n 4 5 6\n\n", [[1, 2, 3], [4, 5, 6]], None),
        ("x y z scalar_Intensity\n1 2 3 0.5\n", [[1, 2, 3]], None),
    ],
)
def test_xyz_headers_and_layouts(
    tmp_path: Path, text: str, expect_pts: list, expect_cols: list | None
) -> None:
    p = tmp_path / "h.txt"
    p.write_bytes(text.encode())
    s = _one(p)
    np.testing.assert_array_equal(s.points, expect_pts)
    if expect_cols is None:
        assert s.colors is None
    else:
        np.testing.assert_array_equal(s.colors, expect_cols)


@pytest.mark.parametrize(
    "text,match",
    [
        ("", "empty"),
        ("\n \n", "empty"),
        ("1 2\n3 4\n", "3"),
        ("1 2 3\n4 5\n", "point data: line 2 has 2 values, expected 3"),
        ("1 2 3\n4 5 six\n", "non-numeric"),
        ("hello world 1\n1 2 3\n", "non-numeric"),
        ("10\n1 2 3\n4 5 6\n", "truncated: header declares 10 points, file holds 2"),
        ("x y z\n", "no numeric"),
        ("1 2 3\x00\x01\x02\n", "binary"),
    ],
)
def test_xyz_bad_files(tmp_path: Path, text: str, match: str) -> None:
    p = tmp_path / "bad.pts"
    p.write_bytes(text.encode())
    with pytest.raises(ScanReadError, match=match):
        read_scan_file(p)


def test_xyz_nan_rows(tmp_path: Path) -> None:
    p = tmp_path / "n.xyz"
    p.write_text("1 2 3\nnan 1 1\n4 5 inf\n7 8 9\n")
    s = _one(p)
    assert s.num_points == 2 and s.metadata["dropped_invalid_points"] == 2
    p.write_text("nan nan nan\n")
    with pytest.raises(ScanReadError, match="no valid points"):
        read_scan_file(p)


# --------------------------------------------------------------------------------------------- LAS


@pytest.mark.parametrize("suffix", [".las", ".laz"])
@pytest.mark.parametrize("version", ["1.2", "1.4"])
def test_las_round_trip(tmp_path: Path, cloud: dict, suffix: str, version: str) -> None:
    pts = np.rint(cloud["points"] * 1000) / 1000  # exactly representable at the 1 mm scale
    inten = np.rint(cloud["intensity"]).astype(np.uint16)
    p = tmp_path / f"c{suffix}"
    write_las(p, pts, intensity=inten, colors=cloud["colors"], point_source_id=17, version=version)
    s = _one(p)
    assert s.metadata["format"] == f"{suffix[1:]}-{version}"
    np.testing.assert_allclose(s.points, pts, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(s.colors, cloud["colors"])
    np.testing.assert_array_equal(s.intensity, inten.astype(np.float32))


def test_las_survey_coordinates(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    pts = np.array([500000.0, 5000000.0, 250.0]) + rng.uniform(0, 100, size=(1000, 3))
    p = tmp_path / "utm.laz"
    write_las(p, pts, scale=0.001)
    s = _one(p)
    assert s.points.dtype == np.float64
    np.testing.assert_allclose(s.points, pts, rtol=0, atol=0.0005 + 1e-9)
    assert s.metadata["scales"] == [0.001] * 3
    assert s.metadata["offsets"][0] >= 500000 and s.metadata["offsets"][1] >= 5000000
    assert s.intensity is not None and s.colors is None


def test_las_bad_files(tmp_path: Path) -> None:
    p = tmp_path / "c.las"
    write_las(p, np.arange(300, dtype=float).reshape(100, 3))
    data = p.read_bytes()
    p.write_bytes(data[:-200])
    with pytest.raises(ScanReadError, match="truncated: header declares 100 points"):
        read_scan_file(p)
    p.write_bytes(b"")
    with pytest.raises(ScanReadError, match="empty"):
        read_scan_file(p)
    p.write_bytes(b"NOPE" + data[4:])
    with pytest.raises(ScanReadError, match="LASF"):
        read_scan_file(p)
    p.write_bytes(data[:100])
    with pytest.raises(ScanReadError):
        read_scan_file(p)
    z = tmp_path / "c.laz"
    write_las(z, np.random.default_rng(0).random((5000, 3)) * 100)
    zdata = bytearray(z.read_bytes())
    z.write_bytes(bytes(zdata[: len(zdata) // 2]))
    with pytest.raises(ScanReadError):
        read_scan_file(z)
    zdata[400:600] = bytes(200)
    z.write_bytes(bytes(zdata))
    with pytest.raises(ScanReadError):
        read_scan_file(z)


# --------------------------------------------------------------------------------------------- E57


def test_e57_two_scans_with_poses(tmp_path: Path) -> None:
    rng = np.random.default_rng(9)
    a = rng.normal(size=(300, 3)) * 5
    b = rng.normal(size=(200, 3)) * 3
    Ta = make_transform(random_rotation(rng), [100.0, 200.0, 10.0])
    Tb = make_transform(quaternion_to_rotation(np.array([0.0, 0.0, 0.0, 1.0])), [0.0, 0.0, 0.0])
    cb = rng.integers(0, 256, size=(200, 3)).astype(np.uint8)
    ib = rng.uniform(0, 1, 200)
    invalid = np.zeros(300, dtype=bool)
    invalid[[3, 30, 299]] = True
    p = tmp_path / "site.e57"
    write_e57(p, [(a, Ta, None, None, "station A", invalid), (b, Tb, cb, ib, "station B")])
    scans = read_scan_file(p, "site/site.e57")
    assert [s.name for s in scans] == ["site/site.e57", "site/site.e57#1"]
    assert [s.index_in_file for s in scans] == [0, 1]
    sa, sb = scans
    assert sa.metadata["format"] == "e57" and sa.metadata["e57_name"] == "station A"
    assert sa.num_points == 297 and sa.metadata["dropped_invalid_points"] == 3
    np.testing.assert_array_equal(sa.points, _f32(a[~invalid]))  # scan-local, float32 storage
    np.testing.assert_allclose(sa.world_from_scan_prior, Ta, atol=1e-9)
    np.testing.assert_array_equal(sb.points, _f32(b))
    np.testing.assert_allclose(sb.world_from_scan_prior, np.eye(4), atol=1e-12)
    np.testing.assert_array_equal(sb.colors, cb)
    np.testing.assert_allclose(sb.intensity, ib, atol=1e-6)
    assert sa.colors is None and sa.intensity is None


def _write_spherical_e57(path: Path, rae: np.ndarray, invalid: np.ndarray) -> None:
    """An E57 scan stored as range/azimuth/elevation (pye57 only writes cartesian), via libE57 directly."""
    import uuid

    import pye57
    from pye57 import libe57

    e = pye57.E57(str(path), mode="w")
    imf = e.image_file
    scan = libe57.StructureNode(imf)
    scan.set("guid", libe57.StringNode(imf, f"{{{uuid.uuid4()}}}"))
    scan.set("name", libe57.StringNode(imf, "spherical"))
    proto = libe57.StructureNode(imf)
    proto.set("sphericalRange", libe57.FloatNode(imf, 0.0, libe57.E57_DOUBLE, 0.0, 1000.0))
    proto.set("sphericalAzimuth", libe57.FloatNode(imf, 0.0, libe57.E57_DOUBLE, -4.0, 4.0))
    proto.set("sphericalElevation", libe57.FloatNode(imf, 0.0, libe57.E57_DOUBLE, -2.0, 2.0))
    proto.set("sphericalInvalidState", libe57.IntegerNode(imf, 0, 0, 2))
    points = libe57.CompressedVectorNode(imf, proto, libe57.VectorNode(imf, True))
    scan.set("points", points)
    e.data3d.append(scan)
    names = ["sphericalRange", "sphericalAzimuth", "sphericalElevation", "sphericalInvalidState"]
    arrays, buffers = e.make_buffers(names, len(rae))
    for j, k in enumerate(names[:3]):
        arrays[k][:] = rae[:, j]
    arrays["sphericalInvalidState"][:] = np.where(invalid, 1, 0)
    writer = points.writer(buffers)
    writer.write(len(rae))
    writer.close()
    e.close()


def test_e57_spherical_coordinates(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    rae = np.column_stack([rng.uniform(1, 10, 50), rng.uniform(-3, 3, 50), rng.uniform(-1.5, 1.5, 50)])
    invalid = np.zeros(50, dtype=bool)
    invalid[:5] = True
    p = tmp_path / "sph.e57"
    _write_spherical_e57(p, rae, invalid)
    s = _one(p)
    assert s.metadata["coordinates"] == "spherical" and s.world_from_scan_prior is None
    assert s.num_points == 45 and s.metadata["dropped_invalid_points"] == 5
    r, az, el = rae[~invalid].T
    expected = np.column_stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)])
    np.testing.assert_allclose(s.points, expected, rtol=0, atol=1e-12)


def test_e57_bad_files(tmp_path: Path) -> None:
    p = tmp_path / "s.e57"
    write_e57(p, [(np.random.default_rng(0).random((100, 3)),)])
    data = p.read_bytes()
    for bad in (
        b"",
        b"ASTM-E57" + bytes(40),
        data[: len(data) // 2],
        data[:20] + b"\xff" * 40 + data[60:],
        b"NOT-E57!" + data[8:],
    ):
        p.write_bytes(bad)
        with pytest.raises(ScanReadError):
            read_scan_file(p)
    with pytest.raises(ExportError):
        write_e57(tmp_path / "x.e57", [])
    with pytest.raises(ExportError):
        write_e57(tmp_path / "x.e57", [(np.full((3, 3), np.nan),)])
    assert not (tmp_path / "x.e57").exists()


# --------------------------------------------------------------------------------------------- folders


def test_read_folder_keeps_good_files_and_lists_errors(tmp_path: Path, cloud: dict) -> None:
    pts = cloud["points"][:50]
    write_ply(tmp_path / "a.ply", pts)
    write_pcd(tmp_path / "b.pcd", pts, data="binary_compressed")
    write_xyz(tmp_path / "c.xyz", pts)
    write_las(tmp_path / "d.laz", pts)
    write_e57(tmp_path / "e.e57", [(pts, None), (pts[:10], None)])
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\n")
    (tmp_path / "bad.pcd").write_bytes(b"garbage")
    (tmp_path / "bad.csv").write_text("x,y,z\n" + "1,2,3\n" * 20 + "1,2,oops\n" + "1,2,3\n" * 20)
    (tmp_path / "notes.txt").write_text("Scanned on site B, station order 1-4.\n")
    eye = "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"
    (tmp_path / "poses.txt").write_text(f"s1.ply\n{eye}s2.ply\n{eye}")
    (tmp_path / "bad.las").write_bytes(b"LASF" + bytes(10))
    (tmp_path / "bad.e57").write_bytes(b"ASTM-E57" + bytes(100))
    (tmp_path / "nan.xyz").write_text("nan nan nan\n")
    (tmp_path / "notes.obj").write_text("v 1 2 3\n")
    (tmp_path / "README.md").write_text("# readme\n")
    res = read_folder(tmp_path)
    assert sorted(s.name for s in res.scans) == ["a.ply", "b.pcd", "c.xyz", "d.laz", "e.e57", "e.e57#1"]
    assert sorted(e.path.name for e in res.errors) == [
        "bad.csv",
        "bad.e57",
        "bad.las",
        "bad.pcd",
        "bad.ply",
        "nan.xyz",
    ]
    assert all(isinstance(e, ScanReadError) and e.reason for e in res.errors)
    # text files that hold no point list (notes, pose tables) are skipped, not reported as broken scans
    assert [p.name for p in res.skipped] == ["notes.obj", "notes.txt", "poses.txt"]
    for s in res.scans:
        assert s.metadata["format"] and "dropped_invalid_points" in s.metadata


# --------------------------------------------------------------------------------------------- real data


KINECT_FINITE = {1: 249647, 2: 249931, 3: 248494, 4: 244573, 5: 244977}


@pytest.mark.shared_data
@pytest.mark.parametrize("idx", sorted(KINECT_FINITE))
def test_real_kinect_pcd(idx: int) -> None:
    p = _need(f"pcl_pairwise_kinect_captures_noGT/capture000{idx}.pcd")
    t0 = time.perf_counter()
    s = _one(p)
    elapsed = time.perf_counter() - t0
    assert s.metadata["format"] == "pcd-binary_compressed"
    assert s.num_points == KINECT_FINITE[idx]
    assert s.metadata["dropped_invalid_points"] == 307200 - KINECT_FINITE[idx]
    assert (s.metadata["width"], s.metadata["height"]) == (640, 480)
    lo, hi = s.bounds()
    assert lo[0] > -2.1 and hi[0] < 1.4 and lo[2] > 1.3 and hi[2] < 3.8
    # VIEWPOINT 0 0 0 0 1 0 0: 180 degrees about x
    np.testing.assert_allclose(s.world_from_scan_prior, np.diag([1.0, -1.0, -1.0, 1.0]), atol=1e-12)
    assert elapsed < 2.0


@pytest.mark.shared_data
def test_real_stanford_bunny_ascii_ply() -> None:
    p = _need("stanford_bunny_scans/bun000.ply")
    s = _one(p, "bun000.ply")
    assert s.num_points == 40256 and s.metadata["format"] == "ply-ascii"
    assert s.metadata["dropped_invalid_points"] == 0
    assert ("range_grid", 204800) in s.metadata["elements"]
    first = p.read_bytes().split(b"end_header\n", 1)[1].split(b"\n", 1)[0]
    np.testing.assert_array_equal(s.points[0], [float(v) for v in first.split()])
    assert np.ptp(s.points, axis=0).max() < 0.3  # metres, object ~15 cm


@pytest.mark.shared_data
def test_real_3dmatch_binary_double_ply() -> None:
    p = _need("3dmatch_sun3d-hotel_umd-maryland_hotel3/cloud_bin_0.ply")
    s = _one(p)
    assert s.num_points == 34208 and s.metadata["format"] == "ply-binary_little_endian"
    raw = p.read_bytes()
    body = raw[raw.index(b"end_header\n") + len(b"end_header\n") :]
    np.testing.assert_array_equal(s.points, np.frombuffer(body, dtype="<f8").reshape(-1, 3))


def test_written_files_get_the_usual_permissions(tmp_path: Path) -> None:
    """Files are written through a private temporary file, but end with 0666 minus the umask, like any
    file a program makes (a surveyor shares exports)."""
    import os

    pts = np.random.default_rng(0).normal(size=(50, 3))
    paths = [write_ply(tmp_path / "a.ply", pts), write_pcd(tmp_path / "a.pcd", pts),
             write_las(tmp_path / "a.las", pts), write_e57(tmp_path / "a.e57", [(pts, np.eye(4))])]
    umask = os.umask(0o022)
    try:
        paths.append(write_pcd(tmp_path / "b.pcd", pts))
    finally:
        os.umask(umask)
    for p in paths[:-1]:
        assert (Path(p).stat().st_mode & 0o777) == (0o666 & ~umask), p
    assert (Path(paths[-1]).stat().st_mode & 0o777) == 0o644
