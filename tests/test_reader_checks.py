"""Checks the readers and the folder reader make on content that reads but is wrong: degenerate scans, text
files meant as scans, PLY headers that understate the vertex count, rows with the wrong number of values,
float32 coordinates too large for their detail, broken links."""

from __future__ import annotations

import logging
import os
import struct
import warnings
from pathlib import Path

import numpy as np
import pytest

from engine.core.config import ResolutionConfig
from engine.core.errors import InvalidScanError, ScanReadError
from engine.core.scan import Scan
from engine.io import read_folder, read_scan_file
from engine.io.e57 import write_e57
from engine.io.pcd import write_pcd
from engine.io.ply import write_ply
from engine.io.scan_source import ScanSet
from engine.io.xyz import write_xyz
from engine.matching.resolution import choose_resolution

XYZ3 = ["property float x", "property float y", "property float z"]


def _cloud(n: int = 300, seed: int = 0) -> np.ndarray:
    """A small surface-like cloud in a 3 m box (not degenerate)."""
    return np.random.default_rng(seed).uniform(0.0, 3.0, (n, 3))


def _ply(fmt: str, elements: list[tuple[str, int, list[str]]], body: bytes) -> bytes:
    lines = ["ply", f"format {fmt} 1.0"]
    for name, count, props in elements:
        lines.append(f"element {name} {count}")
        lines += props
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode() + body


def _warnings(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]


def _read(folder: Path, into: bool):
    """read_folder into a list or, as the command line and the GUI do, into a ScanSet."""
    scan_set = ScanSet.start(budget=1 << 30) if into else None
    res = read_folder(folder, into=scan_set)
    return res, sorted(res.names)


# ------------------------------------------------------------------------------ text files in a scan folder


def test_decimal_comma_csv_is_read_from_a_folder(tmp_path: Path) -> None:
    """Semicolon separators with decimal commas: a value without a decimal part (``2``) gives its row fewer
    commas than the others, which the folder's probe once took for a different column count."""
    pts = np.round(_cloud(50), 3)
    rows = [";".join(f"{v:.3f}".replace(".", ",") for v in p) for p in pts]
    rows[0] = "0,123;1,5;2"
    pts[0] = [0.123, 1.5, 2.0]
    (tmp_path / "scan1.csv").write_text("\n".join(rows) + "\n")
    write_xyz(tmp_path / "scan2.xyz", _cloud(50, 1))
    res = read_folder(tmp_path)
    assert sorted(res.names) == ["scan1.csv", "scan2.xyz"] and not res.skipped and not res.errors
    s = next(s for s in res.scans if s.name == "scan1.csv")
    np.testing.assert_allclose(s.points, pts)


@pytest.mark.parametrize(
    "fname,text,reason",
    [
        # a header naming x y z, and rows that lack a value
        ("m.csv", "x,y,z\n" + "".join("1,2\n" if i % 2 else f"{i},2,3\n" for i in range(40)),
         "point data: line 3 has 2 values, expected 3"),
        # rows with inconsistent column counts, no header
        ("mixed.txt", "".join(f"{i} 2 3 4\n" if i % 3 == 0 else f"{i} 2 3\n" for i in range(40)),
         "point data: line 2 has 3 values, expected 4"),
        # a label column
        ("label.csv", "".join(f"{i},2,3,tree\n" for i in range(40)),
         "non-numeric value 'tree' on line 1 (not a header)"),
    ],
)
def test_text_meant_as_a_scan_is_listed_unreadable(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, fname: str, text: str, reason: str
) -> None:
    write_xyz(tmp_path / "good.xyz", _cloud())
    (tmp_path / fname).write_text(text)
    with caplog.at_level(logging.INFO):
        res = read_folder(tmp_path)
    assert res.names == ["good.xyz"] and res.skipped == []
    assert [(e.path.name, e.reason) for e in res.errors] == [(fname, reason)]
    assert any(fname in m and reason in m for m in _warnings(caplog))


def test_plain_text_files_are_skipped_quietly(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    write_xyz(tmp_path / "good.xyz", _cloud())
    eye = "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"
    texts = {
        "README.txt": "Scans of site B, 2024-05-02.\nStations 1 to 4, Leica RTC360.\n",
        "notes.txt": "hello\n",
        "poses.txt": "".join(f"s{i}.ply\n{eye}" for i in range(6)),
        "table.csv": "name,value\nfoo,1\nbar,2\n",
        "series.txt": "".join(f"{i} {i * 0.5}\n" for i in range(40)),
        "log.txt": "".join(f"2024-05-02 10:00:{i:02d} read scan {i} 12 34 56\n" for i in range(40)),
    }
    for name, text in texts.items():
        (tmp_path / name).write_text(text)
    with caplog.at_level(logging.INFO):
        res = read_folder(tmp_path)
    assert res.names == ["good.xyz"] and res.errors == []
    assert sorted(p.name for p in res.skipped) == sorted(texts)
    assert _warnings(caplog) == []


# ------------------------------------------------------------------------------ degenerate scans


@pytest.mark.parametrize("into", [False, True])
def test_degenerate_scans_are_listed_unreadable_and_the_others_load(tmp_path: Path, into: bool) -> None:
    rng = np.random.default_rng(3)
    write_ply(tmp_path / "good.ply", _cloud())
    write_ply(tmp_path / "few.ply", _cloud(5))
    write_ply(tmp_path / "same.ply", np.tile([1.0, 2.0, 3.0], (500, 1)), dtype=np.float32)
    t = np.linspace(0.0, 3.0, 500)
    write_ply(tmp_path / "line.ply", np.c_[t, 2 * t, 0 * t], dtype=np.float32)  # float32: rounded off the line
    write_ply(tmp_path / "wall.ply", np.c_[rng.uniform(0, 3, (500, 2)), np.zeros(500)])  # coplanar: a scan
    write_ply(tmp_path / "ten.ply", _cloud(10))
    res, names = _read(tmp_path, into)
    assert names == ["good.ply", "ten.ply", "wall.ply"]
    assert sorted((e.path.name, e.reason) for e in res.errors) == [
        ("few.ply", "5 points; at least 10 are needed"),
        ("line.ply", "points lie on a line"),
        ("same.ply", "all points coincide (zero extent)"),
    ]
    assert all(isinstance(e, ScanReadError) and isinstance(e.__cause__, InvalidScanError) for e in res.errors)
    with pytest.raises(InvalidScanError, match="few.ply.*5 points; at least 10 are needed"):
        read_folder(tmp_path, strict=True)


def test_a_degenerate_scan_of_a_multi_scan_file_leaves_the_others(tmp_path: Path) -> None:
    write_e57(tmp_path / "site.e57", [(_cloud(200),), (_cloud(3),), (_cloud(200, 1),)])
    write_ply(tmp_path / "good.ply", _cloud())
    res, names = _read(tmp_path, True)
    assert names == ["good.ply", "site.e57", "site.e57#2"]
    assert [(e.path.name, e.reason) for e in res.errors] == [
        ("site.e57", "scan 'site.e57#1': 3 points; at least 10 are needed")
    ]


def test_check_geometry() -> None:
    def scan(points: np.ndarray) -> Scan:
        return Scan("s.ply", Path("s.ply"), points)

    for pts, reason in [
        (np.zeros((1, 3)), "1 point; at least 10 are needed"),
        (np.ones((50, 3)), "all points coincide"),
        (np.outer(np.arange(50.0), [1.0, -2.0, 0.5]) + [5e5, 5e6, 300.0], "points lie on a line"),
    ]:
        with pytest.raises(InvalidScanError, match=reason) as ei:
            scan(pts).check_geometry()
        assert ei.value.scan == "s.ply"
    scan(np.c_[_cloud(50)[:, :2], np.zeros(50)]).check_geometry()  # a plane
    scan(_cloud(10)).check_geometry()


def test_a_zero_voxel_is_an_error_not_invalid_values() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once: "invalid value encountered in divide"
        with pytest.raises(ValueError, match="extent and point spacing are both 0"):
            choose_resolution([np.tile([1.0, 2.0, 3.0], (500, 1))] * 3, ResolutionConfig())


# ------------------------------------------------------------------------------ PLY vertex counts


def test_ply_binary_data_after_the_declared_vertices_is_warned_about(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    pts = _cloud(300).astype("<f4")
    p = tmp_path / "t.ply"
    p.write_bytes(_ply("binary_little_endian", [("vertex", 10, XYZ3)], pts.tobytes()))
    with caplog.at_level(logging.WARNING):
        s = read_scan_file(p)[0]
    assert s.num_points == 10
    assert any(str(p) in m and "3480 bytes (290 vertices) after the 10 vertices" in m for m in _warnings(caplog))
    # a final newline is not data; nor are the faces that follow the vertices
    caplog.clear()
    p.write_bytes(_ply("binary_little_endian", [("vertex", 300, XYZ3)], pts.tobytes() + b"\n"))
    faces = b"".join(struct.pack("<B3i", 3, i, i + 1, i + 2) for i in range(5))
    q = tmp_path / "mesh.ply"
    q.write_bytes(_ply("binary_little_endian", [("vertex", 300, XYZ3), ("face", 5, ["property list uchar int v"])],
                       pts.tobytes() + faces))
    with caplog.at_level(logging.WARNING):
        assert read_scan_file(p)[0].num_points == 300 and read_scan_file(q)[0].num_points == 300
    assert _warnings(caplog) == []


def test_ply_ascii_lines_after_the_declared_vertices_are_warned_about(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    p = tmp_path / "t.ply"
    p.write_bytes(_ply("ascii", [("vertex", 2, XYZ3)], b"1 2 3\n4 5 6\n7 8 9\n10 11 12\n"))
    with caplog.at_level(logging.WARNING):
        s = read_scan_file(p)[0]
    np.testing.assert_array_equal(s.points, [[1, 2, 3], [4, 5, 6]])
    assert any(str(p) in m and "2 lines after the 2 vertices" in m for m in _warnings(caplog))
    caplog.clear()
    p.write_bytes(_ply("ascii", [("vertex", 2, XYZ3), ("face", 1, ["property list uchar int v"])],
                       b"1 2 3\n4 5 6\n3 0 1 0\n\n"))
    with caplog.at_level(logging.WARNING):
        assert read_scan_file(p)[0].num_points == 2
    assert _warnings(caplog) == []


# ------------------------------------------------------------------------------ rows of ASCII data


@pytest.mark.parametrize(
    "fname,content,reason",
    [
        ("r.ply", _ply("ascii", [("vertex", 3, XYZ3)], b"1 2 3 4\n4 5\n7 8 9\n"),
         "vertex data: line 8 has 4 values, expected 3"),
        ("r.pcd", b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 3\nHEIGHT 1\nPOINTS 3\n"
                  b"DATA ascii\n1 2 3\n4 5 6 7\n8 9\n",
         "ascii data: line 11 has 4 values, expected 3"),
        ("r.xyz", b"# x y z\n1 2 3\n4 5 6\n7 8 9 1\n2 3\n", "point data: line 4 has 4 values, expected 3"),
        ("n.ply", _ply("ascii", [("vertex", 2, XYZ3)], b"1 2 3\n4 five 6\n"),
         "vertex data: non-numeric value 'five' on line 9"),
    ],
)
def test_ascii_rows_with_the_wrong_number_of_values(tmp_path: Path, fname: str, content: bytes, reason: str) -> None:
    p = tmp_path / fname
    p.write_bytes(content)
    with pytest.raises(ScanReadError) as ei:
        read_scan_file(p)
    assert ei.value.path == p and ei.value.reason == reason


# ------------------------------------------------------------------------------ float32 precision


def test_float32_coordinates_too_large_for_their_detail_are_warned_about(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    utm = _cloud(30000) + [500000.0, 5000000.0, 300.0]
    write_ply(tmp_path / "utm32.ply", utm, dtype=np.float32)
    write_pcd(tmp_path / "utm32.pcd", utm, data="binary_compressed")
    with caplog.at_level(logging.WARNING):
        for name in ("utm32.ply", "utm32.pcd"):
            read_scan_file(tmp_path / name)
    step = float(np.spacing(np.float32(5000003.0)))  # 0.5
    for name in ("utm32.ply", "utm32.pcd"):
        assert any(str(tmp_path / name) in m and f"resolve only to about {step:.3g}" in m for m in _warnings(caplog))
    caplog.clear()
    write_ply(tmp_path / "utm64.ply", utm)  # double
    write_ply(tmp_path / "local32.ply", utm - utm.min(axis=0), dtype=np.float32)  # near the origin
    write_ply(tmp_path / "ascii32.ply", utm, dtype=np.float32, binary=False)  # decimal text, read at float64
    with caplog.at_level(logging.WARNING):
        for name in ("utm64.ply", "local32.ply", "ascii32.ply"):
            read_scan_file(tmp_path / name)
    assert _warnings(caplog) == []


# ------------------------------------------------------------------------------ messages


def test_ply_list_coordinate_is_named(tmp_path: Path) -> None:
    p = tmp_path / "l.ply"
    body = b"".join(struct.pack("<Bfff", 1, i, 2.0, 3.0) for i in range(2))
    p.write_bytes(_ply("binary_little_endian",
                       [("vertex", 2, ["property list uchar float x", "property float y", "property float z"])], body))
    with pytest.raises(ScanReadError, match="vertex property x is a list; x, y and z must be scalar properties"):
        read_scan_file(p)


@pytest.mark.skipif(not hasattr(os, "symlink"), reason="no symbolic links")
def test_broken_link_is_listed_unreadable(tmp_path: Path) -> None:
    write_ply(tmp_path / "good.ply", _cloud())
    (tmp_path / "gone.pcd").symlink_to(tmp_path / "missing" / "x.pcd")
    (tmp_path / "gone.txt").symlink_to(tmp_path / "missing" / "x.txt")
    (tmp_path / "ok.ply").symlink_to(tmp_path / "good.ply")
    res = read_folder(tmp_path)
    assert sorted(res.names) == ["good.ply", "ok.ply"]
    assert sorted((e.path.name, e.reason.split(" (")[0]) for e in res.errors) == [
        ("gone.pcd", "broken link"), ("gone.txt", "broken link")
    ]
    assert str(tmp_path / "missing" / "x.pcd") in next(e.reason for e in res.errors if e.path.name == "gone.pcd")


@pytest.mark.parametrize("row", ["{:.3f},{:.3f},{:.3f},", "{:.3f};{:.3f};{:.3f};"])
def test_rows_ending_in_a_separator_are_read(tmp_path: Path, row: str) -> None:
    """Spreadsheet exports end every row with the separator: no fourth, empty column (refused before)."""
    from engine.io.registry import read_scan_file

    pts = np.random.default_rng(0).uniform(0, 5, size=(200, 3))
    text = "\n".join(row.format(*p) for p in pts) + "\n"
    f = tmp_path / "points.csv"
    f.write_text(text if row.startswith("{:.3f},") else text.replace(".", ","))
    scan = read_scan_file(f)[0]
    np.testing.assert_allclose(scan.points, np.round(pts, 3), atol=1e-9)
