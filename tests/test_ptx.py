"""The PTX reader: both point conventions against generated files whose points are known, the grid, missing
returns, intensity and RGB, several setups per file, and bad input named by file and line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from engine.core.errors import ScanReadError
from engine.core.geometry import make_transform, so3_exp, transform_points
from engine.io import read_scan_file
from engine.io.ptx import PtxSetup, iter_ptx, write_ptx
from engine.io.registry import iter_scan_file
from engine.synthetic.scenes import make_site_scene
from engine.synthetic.sensors import gridded, scan_terrestrial


@pytest.fixture(scope="module")
def setup_scan():  # noqa: ANN201
    """A levelled terrestrial setup on a synthetic site, 1° grid, with mixed pixels and flying points."""
    mesh = make_site_scene(3, extent=40.0)
    return scan_terrestrial(mesh, [2.0, 1.0, 1.6], 5, h_res_deg=1.0, v_res_deg=1.0, heading_deg=30.0,
                            outlier_fraction=0.01)


def _world_from_scanner(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return make_transform(so3_exp(np.array([0.0, 0.0, rng.uniform(-3, 3)])), rng.uniform(-50, 50, 3))


def test_points_in_the_scanner_frame_with_the_registration_matrix(setup_scan, tmp_path: Path) -> None:  # noqa: ANN001
    P, inten = gridded(setup_scan)
    T = _world_from_scanner(1)
    path = write_ptx(tmp_path / "st1.ptx", [PtxSetup(P, inten, None, T, T)])
    (scan,) = read_scan_file(path)
    valid = np.isfinite(P[..., 0])
    assert scan.num_points == int(valid.sum())
    assert scan.metadata["missing_returns"] == int((~valid).sum())
    assert scan.metadata["grid_shape"] == [P.shape[0], P.shape[1]]
    assert scan.metadata["ptx_points"] == "scanner frame"
    # every point is back in its grid cell, to the file's 5 decimals, with its intensity
    np.testing.assert_allclose(scan.points, P[scan.grid[:, 0], scan.grid[:, 1]], atol=6e-6)
    np.testing.assert_allclose(scan.intensity, inten[scan.grid[:, 0], scan.grid[:, 1]], atol=6e-5)
    np.testing.assert_allclose(scan.world_from_scan_prior, T, atol=1e-8)
    assert scan.metadata["sensor_origin"] == [0.0, 0.0, 0.0]


def test_points_already_in_the_registered_frame(setup_scan, tmp_path: Path) -> None:  # noqa: ANN001
    """An export that transformed the points: the matrix is the identity and the scanner sits at the header's
    position; the reader finds that the columns fan out from there, not from the origin."""
    P, inten = gridded(setup_scan)
    T = _world_from_scanner(2)
    Pw = transform_points(T, P.reshape(-1, 3)).reshape(P.shape)
    path = write_ptx(tmp_path / "st2.ptx", [PtxSetup(Pw, inten, None, T, np.eye(4))])
    (scan,) = read_scan_file(path)
    assert scan.metadata["ptx_points"] == "registered frame", scan.metadata["ptx_points_why"]
    np.testing.assert_allclose(scan.metadata["sensor_origin"], T[:3, 3], atol=1e-8)
    np.testing.assert_allclose(scan.world_from_scan_prior, np.eye(4))
    np.testing.assert_allclose(scan.points, Pw[scan.grid[:, 0], scan.grid[:, 1]], atol=6e-6)


def test_a_scanner_straight_above_the_origin_is_told_by_its_rows(tmp_path: Path) -> None:
    """A shift along the scanner's vertical axis leaves every azimuth as it was, so the column fans cannot
    tell the two frames apart; the rows can (a scanner steps its vertical angle evenly)."""
    s = scan_terrestrial(make_site_scene(3, extent=40.0), [0.0, 0.0, 1.6], 5, h_res_deg=1.0, v_res_deg=1.0,
                         heading_deg=0.0)
    P, inten = gridded(s)
    T = s.world_from_scan
    Pw = transform_points(T, P.reshape(-1, 3)).reshape(P.shape)
    (reg,) = read_scan_file(write_ptx(tmp_path / "reg.ptx", [PtxSetup(Pw, inten, None, T, np.eye(4))]))
    assert reg.metadata["ptx_points"] == "registered frame", reg.metadata["ptx_points_why"]
    np.testing.assert_allclose(reg.metadata["sensor_origin"], [0.0, 0.0, 1.6], atol=1e-9)
    (loc,) = read_scan_file(write_ptx(tmp_path / "loc.ptx", [PtxSetup(P, inten, None, T, T)]))
    assert loc.metadata["ptx_points"] == "scanner frame", loc.metadata["ptx_points_why"]


def test_the_published_example_transform(tmp_path: Path) -> None:
    """The matrix is applied to row vectors ([x y z 1] @ M): the first point of the small example in the
    LAStools PTX notes lands at (2.156, 10.553, 2.685), as CloudCompare and Cyclone put it."""
    text = """3
3
0 0 0
1 0 0
0 1 0
0 0 1
-0.955179 0.296021 -0.002106 0
-0.296023 -0.955180 0.001152 0
-0.001670 0.001724 0.999997 0
3.847211 12.235314 -0.425777 1
1.111111 2.111111 3.111 0.111
1.222222 2.222222 3.222 0.212
0 0 0 0
0 0 0 0
1.333333 2.333333 3.333 0.312
1.444444 2.444444 3.444 0.423
0 0 0 0
1.555555 2.555555 3.555 0.534
1.666666 2.666666 3.666 0.678
"""
    path = tmp_path / "sample.ptx"
    path.write_text(text)
    (scan,) = read_scan_file(path)
    assert scan.num_points == 6 and scan.metadata["missing_returns"] == 3
    world = transform_points(scan.world_from_scan_prior, scan.points)
    np.testing.assert_allclose(world[0], [2.156, 10.553, 2.685], atol=1e-3)
    # the grid: column after column, three rows each
    assert scan.grid.tolist() == [[0, 0], [1, 0], [1, 1], [2, 1], [1, 2], [2, 2]]
    np.testing.assert_allclose(scan.intensity, [0.111, 0.212, 0.312, 0.423, 0.534, 0.678], atol=1e-6)


def test_several_setups_with_colour_read_one_at_a_time(setup_scan, tmp_path: Path) -> None:  # noqa: ANN001
    P, inten = gridded(setup_scan)
    rng = np.random.default_rng(4)
    rgb = rng.integers(1, 256, size=P.shape).astype(np.uint8)
    small = P[:, :40]
    path = write_ptx(tmp_path / "site.ptx", [PtxSetup(P, inten, rgb, None, _world_from_scanner(3)),
                                             PtxSetup(small, None, None, None, None)])
    scans = read_scan_file(path)
    assert [s.name for s in scans] == ["site.ptx", "site.ptx#1"]
    a, b = scans
    assert a.colors is not None and b.colors is None
    np.testing.assert_array_equal(a.colors, rgb[a.grid[:, 0], a.grid[:, 1]])
    assert b.num_points == int(np.isfinite(small[..., 0]).sum()) and b.world_from_scan_prior is None
    (only,) = list(iter_scan_file(path, "site.ptx", index=1))
    assert only.name == "site.ptx#1" and only.num_points == b.num_points
    assert len(list(iter_ptx(path, "site.ptx"))) == 2


HEADER = "2\n2\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"
ROWS = "1 2 3 0.5\n1 2 4 0.5\n2 2 3 0.5\n2 2 4 0.5\n"


@pytest.mark.parametrize(("text", "expected"), [
    ("", "empty file"),
    ("2\n2\n0 0 0\n1 0 0\n", "line 4: header ends|header ends at line 4"),
    ("2\nx\n" + HEADER[4:] + ROWS, "line 2: number of rows is not numeric"),
    ("0\n2\n" + HEADER[4:] + ROWS, "line 1: number of columns 0 is not a positive whole number"),
    ("2\n2.5\n" + HEADER[4:] + ROWS, "line 2: number of rows 2.5"),
    ("2\n2\n0 0\n" + HEADER[10:] + ROWS, "line 3: scanner position has 2 values, expected 3"),
    (HEADER.replace("0 1 0 0", "0 2 0 0") + ROWS, "lines 7-9: the transformation matrix's rotation is not a rotation"),
    (HEADER + ROWS[:20], "truncated"),
    (HEADER + "1 2 3 0.5\n1 2 nan 0.5\n2 2 3 0.5\n2 2 4 0.5\n", "line 12: NaN or infinite"),
    (HEADER + "1 2 3 0.5\n1 2 4 0.5\n2 two 3 0.5\n2 2 4 0.5\n", "line 13: not numeric"),
    (HEADER + "1 2 3 0.5\n1 2 4 0.5 9\n2 2 3 0.5\n2 2 4 0.5\n", "line 12: 5 values, expected 4"),
    ("2000000\n2000000\n" + HEADER[4:] + ROWS, "line 1: 2,000,000 x 2,000,000 points is more than any"),
    ("20000\n20000\n" + HEADER[4:] + ROWS, "truncated: the header at line 1 counts 20,000 x 20,000"),
])
def test_bad_input_names_the_file_and_the_line(tmp_path: Path, text: str, expected: str) -> None:
    path = tmp_path / "bad.ptx"
    path.write_text(text)
    with pytest.raises(ScanReadError, match=expected) as info:
        read_scan_file(path)
    assert "bad.ptx" in str(info.value)


def test_a_file_without_a_final_newline_and_with_crlf_reads(tmp_path: Path) -> None:
    path = tmp_path / "crlf.ptx"
    path.write_bytes((HEADER + ROWS).replace("\n", "\r\n").rstrip().encode())
    (scan,) = read_scan_file(path)
    assert scan.num_points == 4 and scan.grid.tolist() == [[0, 0], [1, 0], [0, 1], [1, 1]]


def test_big_setups_are_parsed_in_blocks(setup_scan, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: ANN001
    """Blocks far smaller than a setup (and than a header) give the same scan as one block."""
    import engine.io.ptx as ptx

    P, inten = gridded(setup_scan)
    path = write_ptx(tmp_path / "blocks.ptx", [PtxSetup(P, inten), PtxSetup(P[:, :7], inten[:, :7])])
    whole = read_scan_file(path)
    monkeypatch.setattr(ptx, "BLOCK_BYTES", 97)
    parts = read_scan_file(path)
    for a, b in zip(whole, parts, strict=True):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.grid, b.grid)


def test_a_big_file_reports_its_progress_and_can_be_cancelled_inside(setup_scan, tmp_path: Path,  # noqa: ANN001
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """The progress bar's text follows a big PTX file's read, and a cancel stops it between blocks with
    ``Cancelled`` (not as a read error of the file)."""
    import engine.io.ptx as ptx
    from engine.core.errors import Cancelled
    from engine.core.progress import RecordingProgress
    from engine.io import iter_scan_file, read_folder
    from engine.io.scan_source import ScanSet

    P, inten = gridded(setup_scan)
    (tmp_path / "big").mkdir()
    path = write_ptx(tmp_path / "big" / "site.ptx", [PtxSetup(P, inten)])
    monkeypatch.setattr(ptx, "BLOCK_BYTES", path.stat().st_size // 20)
    monkeypatch.setattr(ptx, "PROGRESS_BYTES", 1)
    texts: list[str] = []
    progress = RecordingProgress()
    monkeypatch.setattr(progress, "message", texts.append)
    (scan,) = iter_scan_file(path, progress=progress)
    shown = [int(t.split(": ")[1].rstrip(" %")) for t in texts]
    assert texts[0].startswith("site.ptx: ") and len(shown) >= 10 and shown == sorted(shown) and shown[-1] == 100
    # a cancel half-way through the file stops the read there
    halfway = RecordingProgress()

    def cancel_at_half(text: str) -> None:
        texts.append(text)
        if int(text.split(": ")[1].rstrip(" %")) >= 50:
            halfway.token.cancel()

    monkeypatch.setattr(halfway, "message", cancel_at_half)
    texts.clear()
    with pytest.raises(Cancelled):
        next(iter(iter_scan_file(path, progress=halfway)))
    assert 50 <= int(texts[-1].split(": ")[1].rstrip(" %")) < 100
    progress.token.cancel()
    # through the folder reader (the CLI's and the GUI's way in) too
    with pytest.raises(Cancelled):
        read_folder(path.parent, into=ScanSet.start(0, None), progress=progress)
    assert scan.num_points > 0


def test_grid_intensity_and_pose_round_trip_through_the_e57_export(setup_scan, tmp_path: Path) -> None:  # noqa: ANN001
    """PTX setups in, per-scan E57 data3D out: structured (rowIndex/columnIndex and indexBounds), with their
    intensity and their pose; our own reader gives back the same grid cells, values and pose. A decimated
    export keeps each kept point's cell."""
    from engine.app.pipeline import Pipeline
    from engine.export import ExportRequest, export_alignment
    from engine.io.e57 import read_e57

    P, inten = gridded(setup_scan)
    paths = [write_ptx(tmp_path / f"st{i}.ptx", [PtxSetup(P[:, 60 * i:60 * i + 200], inten[:, 60 * i:60 * i + 200])])
             for i in range(2)]
    scans = [read_scan_file(p)[0] for p in paths]
    pipe = Pipeline(scans, work_dir=tmp_path / "work")
    poses = {s.name: _world_from_scanner(10 + i) for i, s in enumerate(scans)}
    pipe.graph.set_poses(poses)
    for request, suffix in ((ExportRequest(formats=["e57"], out_dir=tmp_path / "out"), "full"),
                            (ExportRequest(formats=["e57"], out_dir=tmp_path / "dec", decimation="voxel",
                                           voxel=0.5), "decimated")):
        export_alignment(pipe, request)
        back = read_e57(request.out_dir / "merged.e57", "merged.e57")
        assert len(back) == 2, suffix
        for s, b in zip(scans, back, strict=True):
            assert b.grid is not None and b.metadata["grid_shape"] == s.metadata["grid_shape"]
            np.testing.assert_allclose(b.world_from_scan_prior, poses[s.name], atol=1e-9)
            cell = {tuple(g): i for i, g in enumerate(s.grid.tolist())}
            idx = np.array([cell[tuple(g)] for g in b.grid.tolist()])  # every point back in its own cell
            np.testing.assert_allclose(b.points, s.points[idx], atol=1e-9)
            np.testing.assert_allclose(b.intensity, s.intensity[idx], atol=1e-6)
            if suffix == "full":
                assert b.num_points == s.num_points
            else:
                assert b.num_points < s.num_points
