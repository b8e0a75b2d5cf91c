"""Multi-scan datasets: sensors placed so that the overlap graph is connected (:func:`make_dataset`, a
:class:`SyntheticDataset`), written as PLY files plus ``gt_world_from_scan.json`` (:func:`save_dataset`)."""

from __future__ import annotations

import json
import logging
import math
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from engine.core.geometry import (
    invert,
    make_transform,
    transform_points,
)
from engine.core.scan import Scan
from engine.synthetic.mesh import (
    GT_CONVENTION,
    DatasetKind,
    OverlapMode,
    SceneMesh,
    SensorKind,
    _footprint_free,
    _look_rotation,
    _rot_z,
)
from engine.synthetic.scenes import make_object_scene, make_room_scene, make_site_scene
from engine.synthetic.sensors import SensorScan, _apply_frame, _cast, scan_rgbd, scan_terrestrial

log = logging.getLogger(__name__)


# =====================================================================================================
# Datasets
# =====================================================================================================


def scan_name(i: int, n: int = 0) -> str:
    """File name of the ``i``-th synthetic scan (``scan_000.ply``; wider when ``n > 1000``)."""
    width = max(3, len(str(max(n - 1, 0))))
    return f"scan_{i:0{width}d}.ply"


@dataclass
class SyntheticDataset:
    """A synthetic multi-scan dataset with its ground truth.

    Attributes
    ----------
    kind:
        ``"room"``, ``"object"`` or ``"site"``.
    sensor:
        ``"rgbd"`` or ``"terrestrial"``.
    scans:
        The scans, named ``scan_000.ply``, ..., points in their own frames, no pose prior.
    gt_world_from_scan:
        Ground-truth pose of every scan by name.
    mesh:
        The scene.
    sensor_origins:
        Sensor centre of every scan in world coordinates.
    outlier_masks, point_sigma:
        Per-scan ``(N,)`` outlier flags and simulated noise standard deviations (see :class:`SensorScan`).
    parents:
        The scan each scan's sensor was placed from (None for the first); the scan and its parent overlap.
    overlap_threshold:
        Default distance threshold of :meth:`overlap_matrix` (a few point spacings plus the noise).
    seed:
        Seed the dataset was generated from.
    """

    kind: str
    sensor: str
    scans: list[Scan]
    gt_world_from_scan: dict[str, np.ndarray]
    mesh: SceneMesh
    sensor_origins: dict[str, np.ndarray]
    outlier_masks: dict[str, np.ndarray]
    point_sigma: dict[str, np.ndarray]
    parents: dict[str, str | None]
    overlap_threshold: float
    seed: int | None = None

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.scans]

    def scan(self, name: str) -> Scan:
        for s in self.scans:
            if s.name == name:
                return s
        raise KeyError(name)

    def world_points(self, name: str) -> np.ndarray:
        """Points of a scan mapped into the world frame with the GT pose."""
        return transform_points(self.gt_world_from_scan[name], self.scan(name).points)

    def gt_target_from_source(self, source: str, target: str) -> np.ndarray:
        """Ground-truth relative transform ``target_from_source`` of a pair."""
        return invert(self.gt_world_from_scan[target]) @ self.gt_world_from_scan[source]

    def overlap_matrix(self, threshold: float | None = None) -> np.ndarray:
        """Pairwise overlap fractions under the GT poses.

        ``M[i, j]`` is the fraction of scan ``i``'s points that lie within ``threshold`` (default
        :attr:`overlap_threshold`) of a point of scan ``j``, both mapped with the GT poses. The matrix
        is not symmetric; the diagonal is 1.
        """
        thr = self.overlap_threshold if threshold is None else float(threshold)
        pts = [self.world_points(n) for n in self.names]
        n = len(pts)
        M = np.eye(n)
        lo = np.array([p.min(axis=0) for p in pts]) - thr
        hi = np.array([p.max(axis=0) for p in pts]) + thr
        trees: dict[int, cKDTree] = {}
        for i in range(n):
            for j in range(n):
                if i == j or np.any(lo[i] > hi[j]) or np.any(lo[j] > hi[i]):
                    continue
                if j not in trees:
                    trees[j] = cKDTree(pts[j])
                M[i, j] = _fraction_within(trees[j], pts[i], thr)
        return M

    def overlap_graph(
        self, min_overlap: float = 0.1, threshold: float | None = None
    ) -> list[tuple[str, str, float]]:
        """Pairs ``(a, b, overlap)`` with ``min(M[a, b], M[b, a]) >= min_overlap``."""
        M = self.overlap_matrix(threshold)
        S = np.minimum(M, M.T)
        names = self.names
        return [
            (names[i], names[j], float(S[i, j]))
            for i in range(len(names))
            for j in range(i + 1, len(names))
            if S[i, j] >= min_overlap
        ]


def _fraction_within(tree: cKDTree, pts: np.ndarray, thr: float) -> float:
    if len(pts) == 0:
        return 0.0
    d, _ = tree.query(pts, k=1, distance_upper_bound=thr, workers=-1)
    return float(np.isfinite(d).mean())


def _voxel_pick(pts: np.ndarray, target: int, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """Indices of about ``target`` points, one random point per voxel (uniform density), and the voxel."""
    n = len(pts)
    if n <= target:
        return np.arange(n), 0.0
    perm = rng.permutation(n)
    p = pts[perm]
    lo = p.min(axis=0)
    ext = float(np.max(p.max(axis=0) - lo)) + 1e-9

    def pick(s: float) -> np.ndarray:
        s = max(s, ext * 1e-6)  # keeps the flattened voxel keys inside int64
        key = np.floor((p - lo) / s).astype(np.int64)
        m = int(ext / s) + 2
        flat = (key[:, 0] * m + key[:, 1]) * m + key[:, 2]
        _, first = np.unique(flat, return_index=True)
        return first

    # the count of a surface sample scales like s^-2: a few multiplicative updates of the size suffice
    best, size = np.arange(n), 0.0
    s = ext / math.sqrt(target)
    for _ in range(10):
        first = pick(s)
        c = len(first)
        if c >= target and (size == 0.0 or c < len(best)):
            best, size = first, s
        if target <= c <= 1.08 * target:
            break
        s *= math.sqrt(max(c, 1) / (1.04 * target)) if c >= target else 0.98 * math.sqrt(max(c, 1) / target)
    if len(best) > target:
        best = rng.choice(best, target, replace=False)
    return np.sort(perm[best]), size


@dataclass
class _View:
    """Sensor placement state used while building a dataset."""

    position: np.ndarray
    yaw: float = 0.0
    pitch: float = 0.0
    azimuth: float = 0.0
    elevation: float = 0.0
    direction: float = 0.0


class _DatasetBuilder:
    """Kind-specific sensor placement and scanning."""

    def __init__(
        self,
        kind: str,
        sensor: str,
        mesh: SceneMesh,
        rng: np.random.Generator,
        noise: float,
        outlier_fraction: float,
        points_per_scan: int,
        random_frames: bool,
    ):
        self.kind, self.sensor, self.mesh, self.rng = kind, sensor, mesh, rng
        self.noise, self.outlier_fraction, self.points = noise, outlier_fraction, points_per_scan
        self.random_frames = random_frames
        self._res_cache: float | None = None

    # ---------------------------------------------------------------- placement
    def _free(self, p: np.ndarray, clearance: float) -> bool:
        m = self.mesh.meta
        lo, hi = m["bounds"]
        if np.any(p[:2] < lo[:2] + clearance) or np.any(p[:2] > hi[:2] - clearance):
            return False
        if not _footprint_free(m["obstacles"], float(p[0]), float(p[1]), clearance):
            return False
        return bool(self.mesh.distance(p[None])[0] > clearance)

    def _ground_z(self, x: float, y: float, z_from: float = 1000.0) -> float | None:
        """Height of the walkable surface below ``(x, y, z_from)``; None if something else is hit first."""
        _, _, t, tri = _cast(self.mesh, np.array([[x, y, z_from]]), np.array([[0.0, 0.0, -1.0]]))
        if not np.isfinite(t[0]) or int(self.mesh.part_ids[tri[0]]) not in self.mesh.meta["walkable_parts"]:
            return None
        return z_from - float(t[0])

    def first_view(self) -> _View:
        rng, m = self.rng, self.mesh.meta
        if self.kind == "object":
            return _View(
                np.zeros(3), azimuth=rng.uniform(0, 2 * np.pi), elevation=math.radians(rng.uniform(10, 40))
            )
        lo, hi = m["bounds"]
        for k in range(500):
            shrink = 0.3 if k < 200 else 0.05
            xy = lo[:2] + (hi[:2] - lo[:2]) * rng.uniform(shrink, 1 - shrink, 2)
            v = self._candidate(xy, rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * np.pi))
            if v is not None:
                return v
        raise RuntimeError(f"cannot place a sensor in the {self.kind} scene")

    def _candidate(self, xy: np.ndarray, yaw: float, direction: float) -> _View | None:
        rng = self.rng
        if self.kind == "room":
            z = rng.uniform(1.2, 1.8) if self.sensor == "rgbd" else rng.uniform(1.0, 1.7)
            p = np.array([xy[0], xy[1], z])
            if not self._free(p, 0.3):
                return None
            if self._ground_z(float(xy[0]), float(xy[1]), z) is None:
                return None
            return _View(p, yaw=yaw, pitch=math.radians(rng.uniform(-35, -8)), direction=direction)
        # site
        gz = self._ground_z(float(xy[0]), float(xy[1]))
        if gz is None:
            return None
        p = np.array([xy[0], xy[1], gz + rng.uniform(1.5, 1.8)])
        if not self._free(p, 1.0):
            return None
        return _View(p, yaw=yaw, direction=direction)

    def _direction(self, parent: _View, mode: str, spread: float) -> float:
        """Walking direction: keep the parent's heading (chain, mostly) or pick any."""
        lo, hi = self.mesh.meta["bounds"]
        pull = 0.5 * (lo[:2] + hi[:2]) - parent.position[:2]
        if float(np.linalg.norm(pull)) > 0.25 * float(np.min(hi[:2] - lo[:2])) and self.rng.random() < 0.7:
            # wandered off towards the boundary: head back towards the middle
            return math.atan2(pull[1], pull[0]) + self.rng.uniform(-spread, spread)
        if mode == "chain" and self.rng.random() < 0.7:
            return parent.direction + self.rng.uniform(-spread, spread)
        return self.rng.uniform(0, 2 * np.pi)

    def next_view(self, parent: _View, mode: str) -> _View | None:
        rng = self.rng
        sign = 1.0 if mode == "chain" else float(rng.choice([-1.0, 1.0]))
        if self.kind == "object":
            step = math.radians(rng.uniform(30, 50))
            az = parent.azimuth + sign * step
            if mode == "chain":
                el = math.radians(rng.uniform(-15, 55))
            else:
                el = float(
                    np.clip(
                        parent.elevation + math.radians(rng.uniform(-30, 30)),
                        math.radians(-35),
                        math.radians(65),
                    )
                )
            return _View(np.zeros(3), azimuth=az, elevation=el)
        if self.kind == "room" and self.sensor == "rgbd":
            yaw = parent.yaw + sign * math.radians(rng.uniform(35, 55))
            direction = self._direction(parent, mode, 1.0)
            step = rng.uniform(0.15, 0.7)
            xy = parent.position[:2] + step * np.array([math.cos(direction), math.sin(direction)])
            return self._candidate(xy, yaw, direction)
        # terrestrial, room or site: walk
        if self.kind == "room":
            step = rng.uniform(1.0, 2.2)
        else:
            step = rng.uniform(0.25, 0.45) * self.max_range
        direction = self._direction(parent, mode, 1.2)
        xy = parent.position[:2] + step * np.array([math.cos(direction), math.sin(direction)])
        return self._candidate(xy, rng.uniform(0, 2 * np.pi), direction)

    # ----------------------------------------------------------------- scanning
    @property
    def max_range(self) -> float:
        if self.kind == "site":
            return 0.6 * float(self.mesh.meta["size"])
        return 30.0 if self.sensor == "terrestrial" else 4.0

    def _object_camera(self, v: _View) -> np.ndarray:
        size = float(self.mesh.meta["size"])
        dist = 3.3 * size
        ce = math.cos(v.elevation)
        pos = dist * np.array([ce * math.cos(v.azimuth), ce * math.sin(v.azimuth), math.sin(v.elevation)])
        target = self.rng.normal(0.0, 0.05 * size, 3)
        R = _look_rotation(target - pos) @ _rot_z(
            self.rng.uniform(0, 2 * np.pi)
        )  # random roll: turntable frame
        return make_transform(R, pos)

    def _room_camera(self, position: np.ndarray, yaw: float, pitch: float) -> np.ndarray:
        fwd = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
        R = _look_rotation(fwd) @ _rot_z(math.radians(self.rng.normal(0.0, 3.0)))
        return make_transform(R, position)

    def scan(self, v: _View) -> SensorScan | None:
        rng = self.rng
        of = self.outlier_fraction
        if self.kind == "object":
            size = float(self.mesh.meta["size"])
            T = self._object_camera(v)
            # the object covers a fraction of the image: estimate it with a coarse cast first
            _, _, t, _ = _cast(self.mesh, T[None, :3, 3], _pixel_dirs(64, 48, 45.0) @ T[:3, :3].T)
            cover = max(float(np.isfinite(t).mean()), 0.02)
            npx = 1.4 * self.points / (0.85 * cover)
            w = int(math.ceil(math.sqrt(npx * 4.0 / 3.0)))
            s = scan_rgbd(
                self.mesh,
                T,
                rng,
                w,
                max(2, int(w * 0.75)),
                45.0,
                max_range=10.0 * size,
                min_range=0.5 * size,
                depth_noise=(0.0015 * size, 0.0, 0.0),
                noise_scale=self.noise,
                depth_quantization=0.0,
                outlier_fraction=of,
                random_frame=self.random_frames,
                frame_translation=2.0 * size,
                max_points=self.points,
            )
            return s
        if self.sensor == "rgbd":
            return self._room_fragment(v)
        return self._terrestrial(v)

    def _room_fragment(self, v: _View) -> SensorScan | None:
        """An RGB-D fragment fused from three views panning across 40 degrees around ``v.yaw``."""
        rng = self.rng
        n_views = 3
        ppv = 1.5 * self.points
        w = int(math.ceil(math.sqrt(ppv * 4.0 / 3.0)))
        h = max(2, int(w * 0.75))
        center = self._room_camera(v.position, v.yaw, v.pitch)
        cam_from_world = invert(center)
        lateral = np.array([-math.sin(v.yaw), math.cos(v.yaw), 0.0])
        inl, out = [], []
        for k, off in enumerate(np.linspace(-20.0, 20.0, n_views)):
            pos = v.position + lateral * (k - (n_views - 1) / 2) * 0.08
            pitch = v.pitch + math.radians(rng.normal(0.0, 2.0))
            Tk = (
                center
                if k == (n_views - 1) // 2
                else self._room_camera(pos, v.yaw + math.radians(off), pitch)
            )
            sk = scan_rgbd(
                self.mesh,
                Tk,
                rng,
                w,
                h,
                60.0,
                4.0,
                noise_scale=self.noise,
                depth_quantization=0.00285 if self.noise > 0 else 0.0,
                outlier_fraction=self.outlier_fraction,
            )
            rel = cam_from_world @ Tk
            pk = transform_points(rel, sk.points)
            sk = SensorScan(pk, center, sk.is_outlier, sk.sigma, None, sk.colors, np.zeros(3), "rgbd")
            inl.append(sk.select(~sk.is_outlier))
            out.append(sk.select(sk.is_outlier))
        inliers = _concat_scans(inl)
        outliers = _concat_scans(out)
        if inliers.num_points < 0.3 * self.points:
            return None
        depth = inliers.points[:, 2]
        if float(np.median(depth)) < 0.9:  # staring at a nearby surface
            return None
        n_out = int(round(self.points * min(self.outlier_fraction, 0.95))) if self.outlier_fraction > 0 else 0
        n_out = min(n_out, outliers.num_points)
        sel, _ = _voxel_pick(inliers.points, self.points - n_out, rng)
        parts = [inliers.select(sel)]
        if n_out:
            parts.append(outliers.select(rng.choice(outliers.num_points, n_out, replace=False)))
        frag = _concat_scans(parts)
        frag = frag.select(rng.permutation(frag.num_points))
        pts, world_from_scan, o = _apply_frame(rng, center, frag.points, self.random_frames, 2.0)
        return SensorScan(pts, world_from_scan, frag.is_outlier, frag.sigma, None, frag.colors, o, "rgbd")

    def _terrestrial(self, v: _View) -> SensorScan | None:
        rng = self.rng
        v_fov = (-60.0, 90.0) if self.kind == "room" else (-45.0, 60.0)
        if self._res_cache is None:
            # estimate the fraction of beams that return with a coarse sweep
            coarse = 2.0
            n_az, n_el = int(360 / coarse), int((v_fov[1] - v_fov[0]) / coarse) + 1
            az = np.radians(np.arange(n_az) * coarse)
            el = np.radians(v_fov[0] + np.arange(n_el) * coarse)
            d = np.stack(
                np.broadcast_arrays(
                    np.cos(el)[:, None] * np.cos(az), np.cos(el)[:, None] * np.sin(az), np.sin(el)[:, None]
                ),
                -1,
            ).reshape(-1, 3)
            _, _, t, _ = _cast(self.mesh, v.position[None], d)
            frac = max(float((t <= self.max_range).mean()), 0.05)
            area = 360.0 * (v_fov[1] - v_fov[0])
            self._res_cache = math.sqrt(area * frac / (1.6 * self.points))
        res = self._res_cache
        sigma = (0.002 if self.kind == "room" else 0.004) * self.noise
        return scan_terrestrial(
            self.mesh,
            v.position,
            rng,
            res,
            res,
            v_fov,
            self.max_range,
            sigma,
            range_noise_per_m=(0.0 if self.kind == "room" else 0.0001) * self.noise,
            outlier_fraction=self.outlier_fraction,
            random_frame=self.random_frames,
            frame_translation=10.0,
            max_points=self.points,
        )

    def sensor_origin(self, s: SensorScan) -> np.ndarray:
        return transform_points(s.world_from_scan, s.origin[None])[0]


def _pixel_dirs(width: int, height: int, fov_deg: float) -> np.ndarray:
    f = (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    U, V = np.meshgrid(
        (np.arange(width) + 0.5 - width / 2.0) / f, (np.arange(height) + 0.5 - height / 2.0) / f
    )
    d = np.stack([U, V, np.ones_like(U)], -1).reshape(-1, 3)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _concat_scans(parts: list[SensorScan]) -> SensorScan:
    first = parts[0]
    return SensorScan(
        np.concatenate([p.points for p in parts]),
        first.world_from_scan,
        np.concatenate([p.is_outlier for p in parts]),
        np.concatenate([p.sigma for p in parts]),
        None if first.intensity is None else np.concatenate([p.intensity for p in parts]),
        None if first.colors is None else np.concatenate([p.colors for p in parts]),
        first.origin,
        first.sensor,
    )


def _spacing(points: np.ndarray, rng: np.random.Generator, n_sample: int = 2000) -> float:
    """Median nearest-neighbour distance of (a sample of) the points."""
    tree = cKDTree(points)
    q = points[rng.choice(len(points), min(n_sample, len(points)), replace=False)]
    d, _ = tree.query(q, k=2, workers=-1)
    return float(np.median(d[:, 1]))


def make_dataset(
    kind: DatasetKind = "room",
    n_scans: int = 8,
    seed: int | None = 0,
    *,
    noise: float = 1.0,
    outlier_fraction: float = 0.0,
    overlap: OverlapMode = "chain",
    points_per_scan: int = 20000,
    sensor: SensorKind | None = None,
    random_frames: bool = False,
    overlap_range: tuple[float, float] = (0.3, 0.8),
    max_tries: int = 12,
    scene: SceneMesh | None = None,
) -> SyntheticDataset:
    """Generate a synthetic multi-scan dataset with known ground-truth poses.

    Sensors are placed one by one, each from a *parent* scan: the previous one (``overlap="chain"``: a
    path through the room, a walk across the site, a sweep around the object) or a random earlier one
    (``overlap="random"``: a random tree). A candidate placement is kept when both directed overlaps
    with its parent (fraction of points within the overlap threshold, see
    :meth:`SyntheticDataset.overlap_matrix`) fall inside ``overlap_range``; after ``max_tries``
    candidates the best one is kept (a warning is logged if its overlap is below 0.1). The overlap
    graph is therefore connected, with partial overlaps, and larger sets have non-overlapping pairs.

    Sensors per kind:

    * ``room``: RGB-D fragments (default; each fused from three 60 degree views panning across 40
      degrees, voxel-subsampled to uniform density, in the central camera's frame, 3DMatch-like) or
      ``sensor="terrestrial"`` scans at 1.0-1.7 m height;
    * ``object``: single depth views from 3.3x the object radius on a sphere around the object (a
      structured-light scanner, depth noise 0.15 % of the object radius), each with its own
      randomly rolled camera frame, like turntable scans;
    * ``site``: terrestrial scans 1.5-1.8 m above the ground, range ``0.6 * extent``.

    Parameters
    ----------
    kind:
        Scene kind.
    n_scans:
        Number of scans.
    seed:
        Seed of everything (scene, placement, noise): the dataset is a deterministic function of it.
    noise:
        Scale of the sensors' nominal noise models (0: noiseless, quantisation off).
    outlier_fraction:
        Fraction of each scan's points that are outliers (mixed pixels, flying points).
    overlap:
        ``"chain"`` or ``"random"`` placement (see above).
    points_per_scan:
        Points per scan (each scan has exactly this many when the sensor sees enough surface).
    sensor:
        Override the sensor of the room kind (``"rgbd"`` or ``"terrestrial"``).
    random_frames:
        Express each scan in an arbitrary rigid transform of its sensor frame.
    overlap_range:
        Wanted overlap of each scan with its parent.
    scene:
        Use this scene instead of generating one (its ``meta['kind']`` must match ``kind``).

    Returns
    -------
    SyntheticDataset
    """
    t0 = time.perf_counter()
    if kind not in ("room", "object", "site"):
        raise ValueError(f"unknown dataset kind {kind!r}")
    if overlap not in ("chain", "random"):
        raise ValueError(f"unknown overlap mode {overlap!r}")
    if n_scans < 1:
        raise ValueError("n_scans must be at least 1")
    default_sensor = "terrestrial" if kind == "site" else "rgbd"
    sensor_kind = sensor or default_sensor
    if sensor_kind not in ("rgbd", "terrestrial") or (kind != "room" and sensor_kind != default_sensor):
        raise ValueError(f"sensor {sensor!r} is not available for the {kind!r} kind")
    if scene is not None and scene.meta.get("kind") != kind:
        raise ValueError(f"the scene is a {scene.meta.get('kind')!r} scene, not {kind!r}")
    root = np.random.default_rng(seed)
    scene_rng, run_rng = root.spawn(2)
    if scene is None:
        if kind == "room":
            scene = make_room_scene(scene_rng)
        elif kind == "object":
            scene = make_object_scene(scene_rng)
        else:
            scene = make_site_scene(scene_rng)
    builder = _DatasetBuilder(
        kind, sensor_kind, scene, run_rng, noise, outlier_fraction, points_per_scan, random_frames
    )

    lo_ov, hi_ov = overlap_range
    views: list[_View] = []
    scans: list[SensorScan] = []
    worlds: list[np.ndarray] = []
    trees: list[cKDTree] = []
    parents: list[int | None] = []
    threshold = 0.0
    for i in range(n_scans):
        if i == 0:
            for _ in range(50):
                v = builder.first_view()
                s = builder.scan(v)
                if s is not None and s.num_points > 0.3 * points_per_scan:
                    break
            else:
                raise RuntimeError(f"cannot place the first sensor in the {kind} scene")
            pw = s.world_points()
            inl = pw[~s.is_outlier]
            threshold = max(3.0 * _spacing(inl, run_rng), 3.0 * float(np.median(s.sigma[~s.is_outlier])))
            views.append(v)
            scans.append(s)
            worlds.append(pw)
            trees.append(cKDTree(pw))
            parents.append(None)
            continue
        best: tuple[float, _View, SensorScan, np.ndarray, cKDTree, int, float] | None = None
        tries = 0
        for _ in range(max_tries * 50):
            if tries >= max_tries and best is not None:
                break
            p = i - 1 if overlap == "chain" else int(run_rng.integers(i))
            cand = builder.next_view(views[p], overlap)
            if cand is None:
                continue
            v = cand
            tries += 1
            s = builder.scan(v)
            if s is None or s.num_points < 0.3 * points_per_scan:
                continue
            pw = s.world_points()
            tree = cKDTree(pw)
            o1 = _fraction_within(trees[p], pw, threshold)
            o2 = _fraction_within(tree, worlds[p], threshold)
            lo_o, hi_o = min(o1, o2), max(o1, o2)
            score = max(lo_ov - lo_o, 0.0) + max(hi_o - hi_ov, 0.0)
            if best is None or score < best[0]:
                best = (score, v, s, pw, tree, p, lo_o)
            if score == 0.0:
                break
        if best is None:
            raise RuntimeError(f"cannot place sensor {i} in the {kind} scene")
        score, v, s, pw, tree, p, o = best
        if score > 0:
            if o < 0.1:
                log.warning("synthetic %s: scan %d overlaps its parent %d by only %.2f", kind, i, p, o)
            else:
                log.debug(
                    "synthetic %s: scan %d overlap with parent %d outside %s", kind, i, p, overlap_range
                )
        views.append(v)
        scans.append(s)
        worlds.append(pw)
        trees.append(tree)
        parents.append(p)

    names = [scan_name(i, n_scans) for i in range(n_scans)]
    ds = SyntheticDataset(
        kind=kind,
        sensor=sensor_kind,
        scans=[s.to_scan(nm) for s, nm in zip(scans, names, strict=True)],
        gt_world_from_scan={nm: s.world_from_scan.copy() for s, nm in zip(scans, names, strict=True)},
        mesh=scene,
        sensor_origins={nm: builder.sensor_origin(s) for s, nm in zip(scans, names, strict=True)},
        outlier_masks={nm: s.is_outlier.copy() for s, nm in zip(scans, names, strict=True)},
        point_sigma={nm: s.sigma.copy() for s, nm in zip(scans, names, strict=True)},
        parents={nm: (None if p is None else names[p]) for nm, p in zip(names, parents, strict=True)},
        overlap_threshold=threshold,
        seed=seed,
    )
    log.info(
        "synthetic %s dataset: %d %s scans, %d points each, threshold %.3g m, %.2f s",
        kind,
        n_scans,
        sensor_kind,
        points_per_scan,
        threshold,
        time.perf_counter() - t0,
    )
    return ds


# =====================================================================================================
# Saving
# =====================================================================================================


def write_ply(
    path: str | Path,
    points: np.ndarray,
    intensity: np.ndarray | None = None,
    colors: np.ndarray | None = None,
) -> None:
    """Write a binary little-endian PLY point cloud (``x y z`` double, optional ``intensity`` float and
    ``red green blue`` uchar). The file is written to a temporary name and renamed into place."""
    path = Path(path)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    fields: list[tuple[str, str]] = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    header = [
        "ply",
        "format binary_little_endian 1.0",
        "comment written by engine.synthetic",
        f"element vertex {len(pts)}",
    ]
    header += ["property double x", "property double y", "property double z"]
    if intensity is not None:
        fields.append(("intensity", "<f4"))
        header.append("property float intensity")
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header.append("end_header")
    rec = np.empty(len(pts), dtype=np.dtype(fields))
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if intensity is not None:
        rec["intensity"] = np.asarray(intensity, dtype=np.float32).reshape(-1)
    if colors is not None:
        c = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
        rec["red"], rec["green"], rec["blue"] = c[:, 0], c[:, 1], c[:, 2]
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(("\n".join(header) + "\n").encode("ascii"))
            fh.write(rec.tobytes())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_dataset(ds: SyntheticDataset, folder: str | Path, *, colors: bool = True) -> Path:
    """Write the scans as binary PLY files and the GT poses as ``gt_world_from_scan.json``.

    Parameters
    ----------
    ds:
        The dataset.
    folder:
        Output folder (created if needed).
    colors:
        Also write per-point colours of scans that have them.

    Returns
    -------
    Path
        The path of ``gt_world_from_scan.json``.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for s in ds.scans:
        write_ply(folder / s.name, s.points, s.intensity, s.colors if colors else None)
    gt = {
        "convention": GT_CONVENTION,
        "units": "m",
        "world_from_scan": {
            n: np.asarray(T, dtype=np.float64).tolist() for n, T in ds.gt_world_from_scan.items()
        },
    }
    out = folder / "gt_world_from_scan.json"
    out.write_text(json.dumps(gt, indent=2) + "\n", encoding="utf-8")
    log.info("wrote %d synthetic scans and %s", len(ds.scans), out)
    return out


