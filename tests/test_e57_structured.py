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
