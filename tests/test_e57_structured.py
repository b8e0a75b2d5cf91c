"""Structured (gridded) E57: rowIndex/columnIndex and indexBounds read and written, and images2D ignored."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from engine.core.errors import ExportError
from engine.io import read_scan_file
from engine.io.e57 import write_e57


def test_row_and_column_indices_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3))
    grid = np.stack([np.arange(50) % 5, np.arange(50) // 5 + 3], axis=1)  # columns 0-2 empty
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    inten = np.linspace(0, 1, 50)
    path = write_e57(tmp_path / "g.e57", [(pts, T, None, inten, "a", None, grid)])
    (s,) = read_scan_file(path)
    np.testing.assert_array_equal(s.grid, grid)
    assert s.metadata["grid_shape"] == [5, 13]
    np.testing.assert_allclose(s.points, pts, atol=1e-6)  # pye57 writes float32 coordinates
    np.testing.assert_allclose(s.intensity, inten, atol=1e-6)
    np.testing.assert_allclose(s.world_from_scan_prior, T)
    with pytest.raises(ExportError, match="grid indices"):
        write_e57(tmp_path / "bad.e57", [(pts, T, None, None, "a", None, grid[:10])])


def test_images2d_are_ignored_without_error(tmp_path: Path) -> None:
    """A scanner's photos (images2D, here a pinhole image with its JPEG blob) are not points: the scan
    reads as if they were not there."""
    import pye57
    from pye57 import libe57

    path = tmp_path / "photos.e57"
    w = pye57.E57(str(path), mode="w")
    pts = np.random.default_rng(1).normal(size=(100, 3))
    w.write_scan_raw({"cartesianX": pts[:, 0], "cartesianY": pts[:, 1], "cartesianZ": pts[:, 2]}, name="s")
    imf = w.image_file
    img = libe57.StructureNode(imf)
    img.set("guid", libe57.StringNode(imf, "{image-1}"))
    img.set("name", libe57.StringNode(imf, "photo"))
    pin = libe57.StructureNode(imf)
    for k, v in (("imageWidth", 4), ("imageHeight", 2)):
        pin.set(k, libe57.IntegerNode(imf, v))
    for k, f in (("focalLength", 0.01), ("pixelWidth", 1e-5), ("pixelHeight", 1e-5), ("principalPointX", 2.0),
                 ("principalPointY", 1.0)):
        pin.set(k, libe57.FloatNode(imf, f))
    jpeg = np.frombuffer(b"\xff\xd8\xff\xe0 not really a jpeg \xff\xd9", dtype=np.uint8).copy()
    blob = libe57.BlobNode(imf, len(jpeg))
    pin.set("jpegImage", blob)
    img.set("pinholeRepresentation", pin)
    w.root["images2D"].append(img)
    blob.write(jpeg, 0, len(jpeg))
    w.close()
    (s,) = read_scan_file(path)
    assert s.num_points == 100 and s.grid is None
    np.testing.assert_allclose(s.points, pts, atol=1e-6)


def test_a_big_e57_reads_in_chunks_with_progress_and_can_be_cancelled(tmp_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """An E57 scan is read a chunk of point records at a time: the same points, grid and intensity as one
    read, the progress bar's text follows each scan, and a cancel stops the read between chunks with
    ``Cancelled`` (not as a read error of the file)."""
    import engine.io.e57 as e57
    from engine.core.errors import Cancelled
    from engine.core.progress import RecordingProgress
    from engine.io import iter_scan_file

    rng = np.random.default_rng(1)
    n = 5000
    pts = rng.normal(size=(n, 3))
    grid = np.stack([np.arange(n) % 50, np.arange(n) // 50], axis=1)
    inten = rng.uniform(size=n)
    path = write_e57(tmp_path / "site.e57", [(pts, np.eye(4), None, inten, "a", None, grid),
                                             (pts[::-1].copy(), np.eye(4), None, inten[::-1].copy(), "b", None, grid)])
    whole = list(iter_scan_file(path))
    monkeypatch.setattr(e57, "CHUNK_RECORDS", 333)  # 16 chunks, the last one short
    monkeypatch.setattr(e57, "PROGRESS_BYTES", 1)
    texts: list[str] = []
    progress = RecordingProgress()
    monkeypatch.setattr(progress, "message", texts.append)
    chunked = list(iter_scan_file(path, progress=progress))
    for a, b in zip(whole, chunked, strict=True):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.grid, b.grid)
        np.testing.assert_array_equal(a.intensity, b.intensity)
    first = [int(t.rsplit(" ", 2)[1]) for t in texts if t.startswith("site.e57: site.e57 ")]
    second = [int(t.rsplit(" ", 2)[1]) for t in texts if t.startswith("site.e57: site.e57#1 ")]
    assert len(first) >= 10 and first == sorted(first) and first[-1] == 100
    assert second and second[-1] == 100
    halfway = RecordingProgress()

    def cancel_at_half(text: str) -> None:
        if int(text.rsplit(" ", 2)[1]) >= 50:
            halfway.token.cancel()

    monkeypatch.setattr(halfway, "message", cancel_at_half)
    with pytest.raises(Cancelled):
        list(iter_scan_file(path, progress=halfway))
