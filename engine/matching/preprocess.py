"""Per-scan preparation for registration: downsampled working copies, normals, FPFH features and the
visibility model. Full-resolution points are not kept here (they stay with the source file for export).

A scan is a *range image from its origin* when its points, seen from the origin of its own frame, form a
single layer (few points hidden behind others). That holds for terrestrial laser setups, RGB-D frames and
fused RGB-D fragments, whose local frame is the sensor frame, and not for scans already transformed into a
shared frame (e.g. object scans whose origin lies inside the object). Only range-image scans get the
free-space check in verification, and their normals are oriented towards the sensor.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from scipy.spatial import cKDTree

from engine.core.config import ClassicalMatcherConfig
from engine.core.scan import Scan
from engine.matching.level import UpEstimate, estimate_up
from engine.matching.resolution import Resolution, voxel_downsample

log = logging.getLogger(__name__)


class HasMetadata(Protocol):
    """A scan, its handle or its info: whatever carries the file's ``metadata``."""

    metadata: dict[str, Any]


@dataclass
class DepthMap:
    """Spherical min-range map of a scan around its sensor origin (its visible surface)."""

    resolution: float  # radians per bin
    width: int
    ranges: np.ndarray  # (H*W,) min range per bin, inf where empty
    #: the sensor's position in the scan frame (the map's centre)
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    #: :meth:`neighbourhood_ranges`, once computed (not part of the map's identity)
    _neighbourhood: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    def bins(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = p - self.origin
        r = np.linalg.norm(p, axis=1)
        az = np.arctan2(p[:, 0], p[:, 2])
        el = np.arcsin(np.clip(p[:, 1] / np.maximum(r, 1e-12), -1.0, 1.0))
        ia = np.floor((az + np.pi) / self.resolution).astype(np.int64)
        ie = np.floor((el + np.pi / 2) / self.resolution).astype(np.int64)
        ia = np.clip(ia, 0, self.width - 1)
        h = len(self.ranges) // self.width
        ie = np.clip(ie, 0, h - 1)
        return ie * self.width + ia, r

    @classmethod
    def build(cls, points: np.ndarray, resolution: float, origin: np.ndarray | None = None) -> DepthMap:
        w = int(np.ceil(2 * np.pi / resolution)) + 1
        h = int(np.ceil(np.pi / resolution)) + 1
        dm = cls(resolution, w, np.full(w * h, np.inf), np.zeros(3) if origin is None else np.asarray(origin, float))
        idx, r = dm.bins(points)
        np.minimum.at(dm.ranges, idx, r)
        return dm

    def neighbourhood_ranges(self) -> np.ndarray:
        """Per bin, the least range of it and its eight neighbours (azimuth wraps round), computed once."""
        if self._neighbourhood is None:
            from scipy.ndimage import minimum_filter

            grid = self.ranges.reshape(-1, self.width)
            self._neighbourhood = minimum_filter(grid, size=3, mode=("nearest", "wrap")).reshape(-1)
        return self._neighbourhood

    def layering(self, points: np.ndarray, margin: float) -> float:
        """Fraction of points lying more than ``margin`` behind the first surface of their bin."""
        idx, r = self.bins(points)
        return float(np.mean(r > self.ranges[idx] + margin)) if len(points) else 0.0


@dataclass
class WorkingScan:
    """What registration works on for one scan."""

    name: str
    num_points: int  # full resolution
    coarse: np.ndarray  # (n, 3) at the registration voxel
    coarse_normals: np.ndarray
    features: np.ndarray  # (n, 33) FPFH
    fine: np.ndarray  # (m, 3) at the fine voxel
    fine_normals: np.ndarray
    range_image: bool
    layering: float
    depth_map: DepthMap | None
    prior: np.ndarray | None = None
    #: the sensor's position in the scan frame (the file's, a config override, else the frame origin)
    sensor_origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    #: the up axis its data gives (:func:`up_of_scan`; None: not estimated, e.g. a copy made elsewhere)
    up: UpEstimate | None = None
    #: its measurement grid fits its sensor origin (:func:`grid_step_spread`): the origin is the scanner's position
    origin_verified: bool = False
    _trees: dict[str, Any] = field(default_factory=dict, repr=False)

    def tree(self, which: str) -> cKDTree:
        """KD-tree over ``coarse``, ``fine`` or ``features`` (built on first use, not pickled)."""
        t = self._trees.get(which)
        if t is None:
            t = cKDTree(getattr(self, which))
            self._trees[which] = t
        return t

    def __getstate__(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["_trees"] = {}
        return d


def _normals(points: np.ndarray, radius: float, max_nn: int = 30) -> Any:
    from engine.core.o3dutil import open3d

    o3d = open3d()

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    return pc


def _orient(pc: Any, range_image: bool, centre: np.ndarray, origin: np.ndarray) -> np.ndarray:
    n = np.asarray(pc.normals).copy()
    p = np.asarray(pc.points)
    if range_image:
        flip = ((origin - p) * n).sum(axis=1) < 0  # towards the sensor
    else:
        flip = ((p - centre) * n).sum(axis=1) < 0  # away from the centroid (object scans)
    n[flip] *= -1.0
    return n


#: a grid fits its sensor origin when the angles between vertically neighbouring cells, seen from it, vary by at
#: most this (median absolute deviation / median). Measured on a 1 M-point synthetic setup: 0.0000 from the
#: scanner, 0.004 / 0.018 / 0.10 / 0.17 / 0.45 from 2 cm / 10 cm / 50 cm / 1 m / 60 m beside it
GRID_STEP_SPREAD_MAX = 0.05


def grid_step_spread(points: np.ndarray, grid: np.ndarray, origin: np.ndarray, sample: int = 20_000) -> float | None:
    """How much the angle between the directions to vertically neighbouring grid cells (next row, same column),
    seen from ``origin``, varies: the median absolute deviation over the median, on a sample of cells
    (deterministic). A scanner turns by constant steps, so from its position this is ~0 (range noise moves a
    point along its ray, not across it); from anywhere else the steps shrink and grow with the range. Rotation
    invariant. None when fewer than 100 sampled cells have a neighbour."""
    g = np.asarray(grid, dtype=np.int64)
    if len(g) < 2:
        return None
    ncol = int(g[:, 1].max()) + 1
    key = g[:, 0] * ncol + g[:, 1]
    order = np.argsort(key, kind="stable")
    ks = key[order]
    i = np.random.default_rng(0).choice(len(g), min(sample, len(g)), replace=False)
    want = key[i] + ncol
    pos = np.minimum(np.searchsorted(ks, want), len(ks) - 1)
    ok = ks[pos] == want
    if ok.sum() < 100:
        return None
    a = points[i[ok]] - origin
    b = points[order[pos[ok]]] - origin
    ang = np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), (a * b).sum(axis=1))
    m = float(np.median(ang))
    return float(np.median(np.abs(ang - m)) / m) if m > 0 else None


#: the up axis is estimated at this fraction of the fine voxel: its error grows about linearly with the voxel
#: (wall-floor junctions averaged into tilted normals), e.g. on 10 M-point synthetic setups at 0.46 / 0.2 /
#: 0.1 m voxels up to 0.61° / 0.44° / 0.08° off (bench/bench_levelled.py --measure-up measures it)
UP_VOXEL_FRACTION = 0.25
#: at most this many points for the up estimate (a random subset of the finer voxels beyond it)
UP_MAX_POINTS = 300_000


def up_of_scan(points: np.ndarray, resolution: Resolution, config: ClassicalMatcherConfig, origin: np.ndarray,
               range_image: bool) -> UpEstimate:
    """The up axis of one scan from its full-resolution ``points`` (:func:`engine.matching.level.estimate_up`),
    downsampled to a quarter of the fine voxel (no finer than two point spacings), with normals at the same
    radius factor as the working copies'. Deterministic."""
    if not range_image:
        return estimate_up(points[:0], points[:0], origin, False)
    v = max(UP_VOXEL_FRACTION * resolution.fine_voxel, 2.0 * resolution.point_spacing)
    (pts,) = voxel_downsample(points, v)
    if len(pts) > UP_MAX_POINTS:
        pts = pts[np.sort(np.random.default_rng(0).choice(len(pts), UP_MAX_POINTS, replace=False))]
    pc = _normals(pts, config.normal_radius_factor * v)
    n = _orient(pc, True, pts.mean(axis=0), origin)
    return estimate_up(pts, n, origin, True)


def prepare_scan(
    scan: Scan, resolution: Resolution, config: ClassicalMatcherConfig, *, max_layering: float = 0.3,
    with_features: bool = True, sensor_origin: np.ndarray | None = None,
) -> WorkingScan:
    """Downsample, estimate normals and FPFH features, and build the visibility model of one scan, seen from
    ``sensor_origin`` (scan frame; default: the scan's ``metadata['sensor_origin']``, else its frame origin)."""
    from engine.core.o3dutil import open3d

    o3d = open3d()

    v, fv = resolution.voxel, resolution.fine_voxel
    origin = sensor_origin_of(scan) if sensor_origin is None else np.asarray(sensor_origin, dtype=np.float64)
    pts = scan.points
    (fine,) = voxel_downsample(pts, fv)
    (coarse,) = voxel_downsample(fine, v)
    # visibility model: angular bins half a voxel wide at the median range
    rng_med = float(np.median(np.linalg.norm(fine - origin, axis=1))) if len(fine) else 1.0
    ang = float(np.clip(0.5 * v / max(rng_med, 1e-12), np.radians(0.05), np.radians(3.0)))
    dm = DepthMap.build(fine, ang, origin)
    lay = dm.layering(fine, margin=2.0 * v)
    # a scanner's measurement grid (PTX, structured E57) seen from the scanner's position is a range image by
    # construction, whatever its layering (ground at grazing angles reads as layers)
    gridded = scan.grid is not None and len(scan.grid) == scan.num_points
    spread = grid_step_spread(pts, scan.grid, origin) if gridded and scan.grid is not None else None
    grid_fits = spread is not None and spread <= GRID_STEP_SPREAD_MAX
    range_image = lay <= max_layering or grid_fits
    if gridded and not grid_fits:
        what = "too few neighbouring cells to tell" if spread is None else f"they vary by {100 * spread:.0f} %"
        log.warning("%s: its measurement grid does not fit its sensor origin %s (a scanner's angular steps between "
                    "neighbouring rows are constant; %s): if that origin is not the scanner's position, set it in "
                    "config sensor_origins. Judged by its layering instead (%.0f %% behind the first surface: %s)",
                    scan.name, np.round(origin, 3).tolist(), what, 100 * lay,
                    "a range image" if range_image else "no free-space check")
    centre = coarse.mean(axis=0)
    pc_c = _normals(coarse, config.normal_radius_factor * v)
    n_c = _orient(pc_c, range_image, centre, origin)
    pc_c.normals = o3d.utility.Vector3dVector(n_c)
    pc_f = _normals(fine, config.normal_radius_factor * fv)
    n_f = _orient(pc_f, range_image, centre, origin)
    up = up_of_scan(pts, resolution, config, origin, range_image)
    if with_features:
        feat = o3d.pipelines.registration.compute_fpfh_feature(  # type: ignore[call-arg]
            pc_c, o3d.geometry.KDTreeSearchParamHybrid(radius=config.feature_radius_factor * v, max_nn=100)
        )
        features = np.asarray(feat.data).T.astype(np.float32).copy()
    else:
        features = np.zeros((len(coarse), 33), np.float32)
    log.debug(
        "prepared %s: %d -> %d coarse / %d fine points, layering %.3f (%s)",
        scan.name, scan.num_points, len(coarse), len(fine), lay,
        ("range image (its grid)" if gridded else "range image") if range_image else "no viewpoint",
    )
    return WorkingScan(
        name=scan.name,
        num_points=scan.num_points,
        coarse=coarse,
        coarse_normals=n_c,
        features=features,
        fine=fine,
        fine_normals=n_f,
        range_image=range_image,
        layering=lay,
        depth_map=dm if range_image else None,
        prior=scan.world_from_scan_prior,
        sensor_origin=origin,
        up=up,
        origin_verified=grid_fits,
    )


def sensor_origin_of(scan: HasMetadata) -> np.ndarray:
    """The sensor's position in ``scan``'s frame that its file gives (``metadata['sensor_origin']``: a PTX
    header's scanner position, ...), else the frame origin. A scan, its handle or its info (the same metadata)."""
    o = scan.metadata.get("sensor_origin")
    if o is None:
        return np.zeros(3)
    a = np.asarray(o, dtype=np.float64).reshape(-1)
    return a if a.shape == (3,) and np.isfinite(a).all() else np.zeros(3)
