"""The ``Scan`` data type: one point cloud as read from disk, in its own (scan-local) frame."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from engine.core.errors import InvalidScanError
from engine.core.geometry import validate_transform

log = logging.getLogger(__name__)

#: The fewest points a scan needs to be registered: the pairwise matchers need 10 points in a scan's
#: downsampled copy (which never has more points than the scan) to match it with another scan.
MIN_POINTS = 10
#: Points lie on a line when their spread across their main direction is below this fraction of their spread
#: along it: what float rounding leaves of points on a line, far below the thickness of any scanned surface.
LINE_TOLERANCE = 1e-6


@dataclass
class Scan:
    """One scan.

    Attributes
    ----------
    name:
        Stable identifier: the file name relative to the scan folder, plus ``#<index>`` for the
        scans after the first one of a multi-scan file (E57), e.g. ``"site/station3.e57#2"``.
    source_path:
        File the scan was read from.
    points:
        ``(N, 3)`` float64 coordinates in the scan's own frame (metres unless ``metadata['units']``
        says otherwise).
    normals, colors, intensity:
        Optional per-point attributes: ``(N, 3)`` float64 unit normals, ``(N, 3)`` uint8 RGB, ``(N,)``
        float32 intensity.
    world_from_scan_prior:
        Optional ``(4, 4)`` pose stored with the scan (E57 pose, PCD viewpoint, a GNSS/total-station
        estimate). Used as a prior, never trusted blindly.
    index_in_file:
        Position of the scan inside a multi-scan file (0 for single-scan files).
    metadata:
        Free-form reader metadata (format, header fields, dropped invalid point count, ...). A scanner
        setup's sensor position, where the file gives it, is ``metadata['sensor_origin']`` (scan frame).
    grid:
        Optional ``(N, 2)`` int32 (row, column) of each point in the scanner's measurement grid (PTX,
        structured E57); ``metadata['grid_shape']`` is (rows, columns). Missing returns have no point.
    """

    name: str
    source_path: Path
    points: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    intensity: np.ndarray | None = None
    world_from_scan_prior: np.ndarray | None = None
    index_in_file: int = 0
    metadata: dict[str, Any] = field(default_factory=dict)
    grid: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.source_path = Path(self.source_path)
        self.points = np.ascontiguousarray(self.points, dtype=np.float64)
        n = self.num_points
        if self.points.ndim != 2 or self.points.shape[1] != 3:
            raise InvalidScanError(self.name, f"points have shape {self.points.shape}, expected (N, 3)")
        if self.normals is not None:
            self.normals = np.asarray(self.normals, dtype=np.float64)
            if self.normals.shape != (n, 3):
                raise InvalidScanError(self.name, f"normals shape {self.normals.shape} != ({n}, 3)")
        if self.colors is not None:
            c = np.asarray(self.colors)
            if c.shape != (n, 3):
                raise InvalidScanError(self.name, f"colors shape {c.shape} != ({n}, 3)")
            if c.dtype != np.uint8:
                if np.issubdtype(c.dtype, np.floating) and (c.size == 0 or float(np.nanmax(c)) <= 1.0):
                    c = np.clip(np.nan_to_num(c) * 255.0 + 0.5, 0, 255)
                elif np.issubdtype(c.dtype, np.integer) and c.size and int(c.max()) > 255:
                    c = c / 257.0  # 16-bit colour (LAS)
                c = np.clip(c, 0, 255).astype(np.uint8)
            self.colors = c
        if self.intensity is not None:
            self.intensity = np.asarray(self.intensity, dtype=np.float32).reshape(-1)
            if self.intensity.shape != (n,):
                raise InvalidScanError(self.name, f"intensity shape {self.intensity.shape} != ({n},)")
        if self.grid is not None:
            g = np.asarray(self.grid)
            if g.shape != (n, 2) or not np.issubdtype(g.dtype, np.integer):
                raise InvalidScanError(self.name, f"grid indices shape {g.shape} ({g.dtype}) != ({n}, 2) integers")
            self.grid = g.astype(np.int32, copy=False)
        if self.world_from_scan_prior is not None:
            self.world_from_scan_prior = validate_transform(
                self.world_from_scan_prior, name=f"pose prior of scan {self.name!r}"
            )

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    def check_finite(self) -> None:
        """Raise ``InvalidScanError`` if any coordinate is NaN or infinite."""
        if not np.all(np.isfinite(self.points)):
            bad = int((~np.isfinite(self.points).all(axis=1)).sum())
            raise InvalidScanError(self.name, f"{bad} points have NaN or infinite coordinates")

    def check_geometry(self) -> None:
        """Raise ``InvalidScanError`` for a scan that no registration can place, whatever the other scans:
        fewer than :data:`MIN_POINTS` points, all points at one place (zero extent), or all on one line
        (a rotation about the line changes nothing; judged on some 100,000 of them, evenly strided). Points on
        a plane (a wall) pass."""
        n = self.num_points
        if n < MIN_POINTS:
            raise InvalidScanError(self.name, f"{n} point{'' if n == 1 else 's'}; at least {MIN_POINTS} are needed")
        if (self.points == self.points[0]).all():
            raise InvalidScanError(self.name, "all points coincide (zero extent)")
        d = self.points[:: max(1, n // 100_000)]  # some 100,000 points spread through the scan tell a line
        d = d - d.mean(axis=0)
        spread = np.sqrt(np.maximum(np.linalg.eigvalsh(d.T @ d), 0.0))  # ascending
        if spread[1] <= LINE_TOLERANCE * spread[2]:
            raise InvalidScanError(self.name, "points lie on a line")

    def select(self, mask_or_index: np.ndarray) -> Scan:
        """A new scan with only the selected points (all attributes kept in step)."""
        sel = mask_or_index

        def pick(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[sel]

        picked = self.points[sel]
        return Scan(
            name=self.name,
            source_path=self.source_path,
            points=picked,
            normals=pick(self.normals),
            colors=pick(self.colors),
            intensity=pick(self.intensity),
            world_from_scan_prior=self.world_from_scan_prior,
            index_in_file=self.index_in_file,
            metadata=dict(self.metadata),
            grid=pick(self.grid),
        )

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box ``(min, max)`` of the points."""
        if self.num_points == 0:
            raise InvalidScanError(self.name, "scan has no points")
        return self.points.min(axis=0), self.points.max(axis=0)


def drop_invalid_points(scan_name: str, arrays: dict[str, np.ndarray | None]) -> tuple[dict, int]:
    """Drop points whose coordinates are NaN/inf, keeping the other attribute arrays in step.

    ``arrays['points']`` must be ``(N, 3)``. Returns the filtered arrays and the number dropped.
    """
    pts = arrays["points"]
    assert pts is not None, "points are required"
    good = np.isfinite(pts).all(axis=1)
    dropped = int(good.size - int(good.sum()))
    if dropped == 0:
        return arrays, 0
    log.info("scan %s: dropped %d points with NaN/inf coordinates", scan_name, dropped)
    out = {k: (None if v is None else v[good]) for k, v in arrays.items()}
    return out, dropped
