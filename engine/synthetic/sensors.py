"""Virtual sensors that ray cast a :class:`~engine.synthetic.mesh.SceneMesh`: a 360 degree terrestrial laser
scanner (:func:`scan_terrestrial`) and a Kinect-like depth camera (:func:`scan_rgbd`), each returning a
:class:`SensorScan` with its ground-truth ``world_from_scan``."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from engine.core.geometry import (
    invert,
    make_transform,
    so3_exp,
    transform_points,
)
from engine.core.scan import Scan
from engine.synthetic.mesh import SceneMesh, _random_rigid, _rot_z, _tensor

# =====================================================================================================
# Virtual sensors
# =====================================================================================================


@dataclass
class SensorScan:
    """The output of a virtual sensor.

    Attributes
    ----------
    points:
        ``(N, 3)`` float64 points in the scan frame.
    world_from_scan:
        Ground-truth pose of the scan frame (``p_world = world_from_scan @ p_scan``).
    is_outlier:
        ``(N,)`` bool, True for spurious points (mixed pixels, flying points).
    sigma:
        ``(N,)`` float64 standard deviation of the simulated measurement error of each inlier point
        along its ray (range/depth noise, including quantisation); 0 for outliers.
    intensity:
        ``(N,)`` float32 laser intensity in ``[0, 1]`` (terrestrial scans) or None.
    colors:
        ``(N, 3)`` uint8 colour (RGB-D scans) or None.
    origin:
        ``(3,)`` sensor centre in the scan frame.
    sensor:
        ``"terrestrial"`` or ``"rgbd"``.
    """

    points: np.ndarray
    world_from_scan: np.ndarray
    is_outlier: np.ndarray
    sigma: np.ndarray
    intensity: np.ndarray | None
    colors: np.ndarray | None
    origin: np.ndarray
    sensor: str
    #: terrestrial scans: each point's ray in the scanner's grid (row = elevation step, column = azimuth step)
    #: and the grid's (rows, columns); mixed pixels take their ray's cell, flying points a random beam's
    grid: np.ndarray | None = None
    grid_shape: tuple[int, int] | None = None

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    def world_points(self) -> np.ndarray:
        return transform_points(self.world_from_scan, self.points)

    def select(self, idx: np.ndarray) -> SensorScan:
        return SensorScan(
            self.points[idx],
            self.world_from_scan,
            self.is_outlier[idx],
            self.sigma[idx],
            None if self.intensity is None else self.intensity[idx],
            None if self.colors is None else self.colors[idx],
            self.origin,
            self.sensor,
            None if self.grid is None else self.grid[idx],
            self.grid_shape,
        )

    def to_scan(self, name: str, source_path: str | Path | None = None) -> Scan:
        """A :class:`engine.core.scan.Scan` (no pose prior; the GT pose is kept by the dataset)."""
        return Scan(
            name=name,
            source_path=Path(source_path if source_path is not None else name),
            points=self.points,
            colors=self.colors,
            intensity=self.intensity,
            metadata={
                "format": "synthetic",
                "sensor": self.sensor,
                "num_outliers": int(self.is_outlier.sum()),
            },
        )


def _cast(
    mesh: SceneMesh, origins: np.ndarray, dirs: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cast rays; returns float64 ``origins``, ``dirs`` (as cast), ``t`` (inf on a miss), triangle ids."""
    n = dirs.shape[0]
    rays = np.empty((n, 6), dtype=np.float32)
    rays[:, :3] = origins
    rays[:, 3:] = dirs
    ans = mesh.raycasting_scene().cast_rays(_tensor(rays), nthreads=0)
    t = ans["t_hit"].numpy().astype(np.float64)
    tri = ans["primitive_ids"].numpy().astype(np.int64)
    miss = ~np.isfinite(t)
    tri[miss] = -1
    return rays[:, :3].astype(np.float64), rays[:, 3:].astype(np.float64), t, tri


def _incidence_cos(mesh: SceneMesh, tri: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """``|cos|`` of the angle between the rays and the normals of the triangles they hit."""
    n = mesh.triangle_normals()[np.maximum(tri, 0)]
    return np.abs(np.einsum("ij,ij->i", n, dirs))


def _apply_frame(
    rng: np.random.Generator,
    world_from_sensor: np.ndarray,
    pts: np.ndarray,
    random_frame: bool,
    max_translation: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Express sensor-frame points in the scan frame; returns points, world_from_scan, scan-frame origin."""
    if not random_frame:
        return pts, world_from_sensor, np.zeros(3)
    scan_from_sensor = _random_rigid(rng, max_translation)
    return (
        transform_points(scan_from_sensor, pts),
        world_from_sensor @ invert(scan_from_sensor),
        scan_from_sensor[:3, 3].copy(),
    )


def _outlier_count(n_in: int, fraction: float) -> int:
    """Number of outliers to add to ``n_in`` inliers so that they make ``fraction`` of the total."""
    if fraction <= 0:
        return 0
    fraction = min(fraction, 0.95)
    return int(round(n_in * fraction / (1.0 - fraction)))


def scan_terrestrial(
    mesh: SceneMesh,
    origin: Sequence[float] | np.ndarray,
    rng: np.random.Generator | int | None,
    h_res_deg: float = 0.2,
    v_res_deg: float = 0.2,
    v_fov: tuple[float, float] = (-30.0, 60.0),
    max_range: float = 80.0,
    noise_sigma: float = 0.003,
    *,
    min_range: float = 0.5,
    range_noise_per_m: float = 0.0,
    dropout: float = 0.01,
    outlier_fraction: float = 0.0,
    heading_deg: float | None = None,
    tilt_deg: float = 0.0,
    random_frame: bool = False,
    frame_translation: float = 10.0,
    max_points: int | None = None,
) -> SensorScan:
    """Simulate a 360 degree terrestrial laser scanner standing at ``origin`` (world frame).

    The scanner frame has +z up (tilted by up to ``tilt_deg`` about a random horizontal axis) and +x
    along ``heading_deg`` (random when None). Rays sweep azimuth ``[0, 360)`` in ``h_res_deg`` steps and
    elevation ``v_fov`` in ``v_res_deg`` steps.

    Measurement model: range noise ``N(0, noise_sigma + range_noise_per_m * r)`` along the ray; intensity
    ``reflectivity * |cos(incidence)|^0.7`` with mild range attenuation and 3 % speckle; a return is
    dropped with probability ``dropout``, more at grazing incidence (beyond ~75 degrees) and for weak
    returns; returns outside ``[min_range, max_range]`` are discarded.

    Outliers (``outlier_fraction`` of the returned points): half are mixed pixels at range
    discontinuities (between the foreground and background ranges, along the averaged beam), the rest
    flying points at a uniform random range in front of the surface hit by a random beam.

    Parameters
    ----------
    mesh:
        Scene to scan.
    origin:
        Scanner centre in world coordinates.
    rng:
        ``numpy.random.Generator`` or seed.
    random_frame:
        Express the points in an arbitrary rigid transform of the scanner frame (uniform rotation,
        translation up to ``frame_translation``), so the frame is not levelled nor centred on the scanner.
    max_points:
        Randomly subsample the returned points to at most this many (outlier fraction preserved).

    Returns
    -------
    SensorScan
        points in the scan frame, ``world_from_scan`` the GT pose, per-point outlier flags, sigma and
        intensity. Points are in random order.
    """
    rng = np.random.default_rng(rng)
    origin = np.asarray(origin, dtype=np.float64).reshape(3)
    heading = math.radians(rng.uniform(0.0, 360.0) if heading_deg is None else heading_deg)
    R = _rot_z(heading)
    if tilt_deg > 0:
        ax = rng.normal(size=3)
        ax[2] = 0.0
        ax /= np.linalg.norm(ax)
        R = so3_exp(ax * math.radians(rng.uniform(0.0, tilt_deg))) @ R
    world_from_sensor = make_transform(R, origin)

    n_az = max(4, int(round(360.0 / h_res_deg)))
    n_el = max(2, int(math.floor((v_fov[1] - v_fov[0]) / v_res_deg + 1e-9)) + 1)
    az = np.radians(np.arange(n_az) * (360.0 / n_az))
    el = np.radians(v_fov[0] + np.arange(n_el) * v_res_deg)
    ce, se = np.cos(el)[:, None], np.sin(el)[:, None]
    d_s = np.stack(
        [ce * np.cos(az)[None, :], ce * np.sin(az)[None, :], np.broadcast_to(se, (n_el, n_az))], -1
    ).reshape(-1, 3)
    _, d_w, t, tri = _cast(mesh, origin[None, :], d_s @ R.T)
    t[(t > max_range) | (t < min_range)] = np.inf
    hit = np.isfinite(t)
    cos_i = _incidence_cos(mesh, tri, d_w)
    refl = mesh.reflectivity[np.maximum(tri, 0)].astype(np.float64)
    inten = refl * np.maximum(cos_i, 1e-3) ** 0.7 * (1.0 - 0.4 * np.minimum(t, max_range) / max_range)
    inten = np.clip(inten * (1.0 + 0.03 * rng.standard_normal(inten.shape)), 0.0, 1.0)
    p_drop = dropout + 0.6 * np.clip((0.26 - cos_i) / 0.26, 0.0, 1.0) + np.where(inten < 0.02, 0.8, 0.0)
    keep = hit & (rng.random(t.shape) >= p_drop)

    idx = np.nonzero(keep)[0]
    n_target = idx.size if max_points is None else min(idx.size, max_points)
    n_out = _outlier_count(n_target, outlier_fraction)
    if max_points is not None and n_target + n_out > max_points:
        n_out = int(round(max_points * min(outlier_fraction, 0.95)))
        n_target = max_points - n_out
    if idx.size > n_target:
        idx = np.sort(rng.choice(idx, n_target, replace=False))
    sig = noise_sigma + range_noise_per_m * t[idx]
    r_in = t[idx] + sig * rng.standard_normal(idx.size)
    pts_in = d_s[idx] * r_in[:, None]
    inten_in = inten[idx]

    pts_out, inten_out = np.zeros((0, 3)), np.zeros(0)
    rays_out = np.zeros(0, dtype=np.int64)
    if n_out > 0:
        # mixed pixels at range jumps between azimuth neighbours
        T = np.where(hit, t, np.inf).reshape(n_el, n_az)
        Tn = np.roll(T, -1, axis=1)
        both = np.isfinite(T) & np.isfinite(Tn)
        with np.errstate(invalid="ignore"):
            jump = both & (np.abs(T - Tn) > np.maximum(0.2, 0.05 * np.minimum(T, Tn)))
        cand = np.nonzero(jump.ravel())[0]
        n_mix = min(n_out // 2, cand.size)
        parts_p, parts_i, parts_k = [], [], []
        if n_mix > 0:
            k = rng.choice(cand, n_mix, replace=cand.size < n_mix)
            kn = (k // n_az) * n_az + (k % n_az + 1) % n_az
            d = d_s[k] + d_s[kn]
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            lo, hi = np.minimum(t[k], t[kn]), np.maximum(t[k], t[kn])
            rr = lo + rng.uniform(0.1, 0.9, n_mix) * (hi - lo)
            parts_p.append(d * rr[:, None])
            parts_i.append(0.5 * (inten[k] + inten[kn]) * rng.uniform(0.3, 0.8, n_mix))
            parts_k.append(k)
        n_fly = n_out - n_mix
        hidx = np.nonzero(hit)[0]
        if n_fly > 0:
            # flying points in front of surfaces (mostly), some on beams into the void (dust, rain)
            anywhere = rng.integers(0, d_s.shape[0], n_fly)
            k = (
                np.where(rng.random(n_fly) < 0.8, rng.choice(hidx, n_fly), anywhere)
                if hidx.size
                else anywhere
            )
            far = np.where(np.isfinite(t[k]), t[k], max_range)
            rr = rng.uniform(min_range, np.maximum(far, min_range + 1e-3))
            parts_p.append(d_s[k] * rr[:, None])
            parts_i.append(rng.uniform(0.0, 0.2, n_fly))
            parts_k.append(k)
        if parts_p:
            pts_out, inten_out = np.concatenate(parts_p), np.concatenate(parts_i)
            rays_out = np.concatenate(parts_k)

    pts = np.concatenate([pts_in, pts_out])
    is_out = np.concatenate([np.zeros(len(pts_in), bool), np.ones(len(pts_out), bool)])
    sigma = np.concatenate([sig, np.zeros(len(pts_out))])
    inten_all = np.concatenate([inten_in, inten_out]).astype(np.float32)
    rays = np.concatenate([idx, rays_out]).astype(np.int64)
    grid = np.stack([rays // n_az, rays % n_az], axis=1).astype(np.int32)
    perm = rng.permutation(len(pts))
    pts_scan, world_from_scan, o_scan = _apply_frame(
        rng, world_from_sensor, pts[perm], random_frame, frame_translation
    )
    return SensorScan(
        pts_scan, world_from_scan, is_out[perm], sigma[perm], inten_all[perm], None, o_scan, "terrestrial",
        grid[perm], (n_el, n_az),
    )


def gridded(scan: SensorScan) -> tuple[np.ndarray, np.ndarray]:
    """A terrestrial scan as its scanner's grid: ``(rows, columns, 3)`` points (NaN: no return) and
    ``(rows, columns)`` intensity, one return per cell (an outlier in a cell replaces the surface's return,
    as a mixed pixel does in a real scanner)."""
    if scan.grid is None or scan.grid_shape is None:
        raise ValueError("not a gridded scan (terrestrial scans of scan_terrestrial are)")
    rows, cols = scan.grid_shape
    P = np.full((rows, cols, 3), np.nan)
    inten = np.zeros((rows, cols), dtype=np.float32)
    order = np.argsort(scan.is_outlier, kind="stable")  # outliers last: they win their cell
    r, c = scan.grid[order, 0], scan.grid[order, 1]
    P[r, c] = scan.points[order]
    if scan.intensity is not None:
        inten[r, c] = scan.intensity[order]
    return P, inten


def _kinect_sigma(z: np.ndarray, depth_noise: tuple[float, float, float]) -> np.ndarray:
    a, b, z0 = depth_noise
    return a + b * (z - z0) ** 2


def scan_rgbd(
    mesh: SceneMesh,
    world_from_camera: np.ndarray,
    rng: np.random.Generator | int | None,
    width: int = 320,
    height: int = 240,
    fov_deg: float = 60.0,
    max_range: float = 4.0,
    *,
    min_range: float = 0.4,
    depth_noise: tuple[float, float, float] = (0.0012, 0.0019, 0.4),
    noise_scale: float = 1.0,
    depth_quantization: float = 0.00285,
    grazing_deg: tuple[float, float] = (65.0, 85.0),
    edge_drop: float = 0.8,
    dropout: float = 0.005,
    outlier_fraction: float = 0.0,
    random_frame: bool = False,
    frame_translation: float = 2.0,
    max_points: int | None = None,
) -> SensorScan:
    """Simulate one frame of a depth (RGB-D) camera.

    The camera follows the OpenCV convention (x right, y down, z forward); ``world_from_camera`` is its
    pose and ``fov_deg`` the horizontal field of view of a ``width x height`` pinhole image.

    Measurement model (Kinect-like): depth noise ``N(0, noise_scale * sigma(z))`` with ``sigma(z) = a +
    b (z - z0)^2`` (``depth_noise = (a, b, z0)``), then disparity quantisation ``1/z`` to steps of
    ``depth_quantization`` (a depth step of ``depth_quantization * z^2``; 0 disables it). Pixels are
    missing outside ``[min_range, max_range]``, with a probability rising from 0 to 1 between the
    incidence angles ``grazing_deg``, with probability ``edge_drop`` at depth discontinuities (relative
    jump above 5 % to a 4-neighbour, or a neighbour with no return), and at random with ``dropout``.
    Colours are the surface colour shaded by the incidence angle, with sensor noise.

    Outliers (``outlier_fraction`` of the returned points): half mixed pixels at depth edges
    (interpolated between foreground and background along the pixel ray), the rest flying pixels at a
    uniform random depth in front of the surface.

    Parameters
    ----------
    random_frame:
        Express the points in an arbitrary rigid transform of the camera frame.
    max_points:
        Randomly subsample to at most this many points (outlier fraction preserved).

    Returns
    -------
    SensorScan
        points in the scan frame (random order), GT pose, per-point outlier flags, sigma, colours.
    """
    rng = np.random.default_rng(rng)
    world_from_camera = np.asarray(world_from_camera, dtype=np.float64)
    R, o = world_from_camera[:3, :3], world_from_camera[:3, 3]
    f = (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    u = (np.arange(width) + 0.5 - width / 2.0) / f
    v = (np.arange(height) + 0.5 - height / 2.0) / f
    U, V = np.meshgrid(u, v)
    d_c = np.stack([U, V, np.ones_like(U)], -1).reshape(-1, 3)
    d_c /= np.linalg.norm(d_c, axis=1, keepdims=True)
    _, d_w, t, tri = _cast(mesh, o[None, :], d_c @ R.T)
    z = t * d_c[:, 2]
    valid = np.isfinite(z) & (z >= min_range) & (z <= max_range)
    Z = np.where(valid, z, np.nan).reshape(height, width)

    # depth discontinuities: a 4-neighbour with a > 5 % jump or no return
    edge = np.zeros((height, width), bool)
    with np.errstate(invalid="ignore"):
        for axis in (0, 1):
            for shift in (1, -1):
                Zn = np.roll(Z, shift, axis=axis)
                e = ~np.isfinite(Zn) | (np.abs(Z - Zn) > 0.05 * np.fmin(Z, Zn))
                if axis == 0:
                    e[0 if shift == 1 else -1, :] = False
                else:
                    e[:, 0 if shift == 1 else -1] = False
                edge |= e
    edge = edge.ravel() & valid
    cos_i = _incidence_cos(mesh, tri, d_w)
    ang = np.degrees(np.arccos(np.clip(cos_i, 0.0, 1.0)))
    p_drop = dropout + np.clip((ang - grazing_deg[0]) / (grazing_deg[1] - grazing_deg[0]), 0.0, 1.0)
    p_drop = p_drop + np.where(edge, edge_drop, 0.0)
    p_drop += np.clip(0.12 - mesh.reflectivity[np.maximum(tri, 0)], 0.0, None)  # very dark surfaces
    keep = valid & (rng.random(z.shape) >= p_drop)

    idx = np.nonzero(keep)[0]
    n_target = idx.size if max_points is None else min(idx.size, max_points)
    n_out = _outlier_count(n_target, outlier_fraction)
    if max_points is not None and n_target + n_out > max_points:
        n_out = int(round(max_points * min(outlier_fraction, 0.95)))
        n_target = max_points - n_out
    if idx.size > n_target:
        idx = np.sort(rng.choice(idx, n_target, replace=False))
    zi = z[idx]
    sig = noise_scale * _kinect_sigma(zi, depth_noise)
    zn = zi + sig * rng.standard_normal(idx.size)
    if depth_quantization > 0:
        zn = 1.0 / (
            np.maximum(np.round(1.0 / (np.maximum(zn, 1e-3) * depth_quantization)), 1.0) * depth_quantization
        )
        sig = np.sqrt(sig**2 + (depth_quantization * zi**2) ** 2 / 12.0)
    pts_in = d_c[idx] / d_c[idx, 2:3] * zn[:, None]

    base = mesh.colors[np.maximum(tri, 0)].astype(np.float64)
    shade = 0.35 + 0.65 * cos_i
    col = base * shade[:, None]
    col_in = np.clip(col[idx] + rng.normal(0.0, 3.0, (idx.size, 3)), 0, 255)

    pts_out, col_out = np.zeros((0, 3)), np.zeros((0, 3))
    if n_out > 0:
        parts_p, parts_c = [], []
        # mixed pixels: foreground edge pixels next to a valid background pixel
        Zf = np.where(np.isfinite(Z), Z, np.inf)
        Zr = np.roll(Zf, -1, axis=1)
        Zr[:, -1] = np.inf
        with np.errstate(invalid="ignore"):
            mixed = np.isfinite(Zf) & np.isfinite(Zr) & (np.abs(Zf - Zr) > 0.05 * np.minimum(Zf, Zr))
        cand = np.nonzero(mixed.ravel())[0]
        n_mix = min(n_out // 2, cand.size)
        if n_mix > 0:
            k = rng.choice(cand, n_mix, replace=cand.size < n_mix)
            lo, hi = np.minimum(z[k], z[k + 1]), np.maximum(z[k], z[k + 1])
            zz = lo + rng.uniform(0.1, 0.9, n_mix) * (hi - lo)
            d = 0.5 * (d_c[k] / d_c[k, 2:3] + d_c[k + 1] / d_c[k + 1, 2:3])
            parts_p.append(d * zz[:, None])
            parts_c.append(0.5 * (col[k] + col[k + 1]))
        n_fly = n_out - n_mix
        vidx = np.nonzero(valid)[0]
        if n_fly > 0 and vidx.size:
            # flying pixels in front of surfaces (mostly), a few anywhere in the frustum
            k = np.where(
                rng.random(n_fly) < 0.9, rng.choice(vidx, n_fly), rng.integers(0, d_c.shape[0], n_fly)
            )
            far = np.where(valid[k], z[k], max_range)
            zz = rng.uniform(min_range, np.maximum(far, min_range + 1e-3))
            parts_p.append(d_c[k] / d_c[k, 2:3] * zz[:, None])
            parts_c.append(np.where(valid[k, None], col[k], 128.0))
        if parts_p:
            pts_out, col_out = np.concatenate(parts_p), np.concatenate(parts_c)

    pts = np.concatenate([pts_in, pts_out])
    is_out = np.concatenate([np.zeros(len(pts_in), bool), np.ones(len(pts_out), bool)])
    sigma = np.concatenate([sig, np.zeros(len(pts_out))])
    colors = np.clip(np.concatenate([col_in, col_out]) + 0.5, 0, 255).astype(np.uint8)
    perm = rng.permutation(len(pts))
    pts_scan, world_from_scan, o_scan = _apply_frame(
        rng, world_from_camera, pts[perm], random_frame, frame_translation
    )
    return SensorScan(
        pts_scan, world_from_scan, is_out[perm], sigma[perm], None, colors[perm], o_scan, "rgbd"
    )


