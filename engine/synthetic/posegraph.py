"""Synthetic multi-scan datasets with known ground-truth poses.

Three scene kinds are generated as triangle meshes (:class:`SceneMesh`):

* ``"room"``: an indoor room (optionally L-shaped, with a partition wall, a door, windows) furnished
  with tables, shelves, cabinets, chairs, sofas, bins, columns, plants and clutter;
* ``"object"``: an object-scale closed surface (a sphere deformed by random low-frequency waves,
  bumps, dents and knobs), scanned like on a turntable;
* ``"site"``: an outdoor construction site (gently rolling ground, buildings, a building under
  construction, containers, walls, poles, material piles, trees, vehicles) at ~100 m scale.

Virtual sensors ray cast the mesh with ``open3d.t.geometry.RaycastingScene``:

* :func:`scan_terrestrial`: a 360 degree terrestrial laser scanner (range noise along the ray,
  incidence/reflectivity-dependent intensity, dropouts at grazing angles and for weak returns,
  mixed pixels at depth discontinuities and flying points);
* :func:`scan_rgbd`: a pinhole depth camera with a Kinect-like depth-dependent noise
  ``sigma(z) = a + b (z - z0)^2``, disparity quantisation, missing pixels at grazing angles and
  depth edges, shaded colour.

Points are returned in the sensor's frame (or, with ``random_frame=True``, in an arbitrary rigid
transform of it) together with the ground-truth pose ``world_from_scan`` (``p_world = world_from_scan
@ p_scan``, the project convention of :mod:`engine.core.geometry`).

:func:`make_dataset` places sensors so that the overlap graph is connected, with partial overlaps
between each scan and the scan it was placed from, and returns a :class:`SyntheticDataset`;
:func:`save_dataset` writes it as binary PLY files plus ``gt_world_from_scan.json``.
:func:`make_pose_graph_problem` generates pose-graph-level problems (poses, noisy and outlier edges,
optional correspondences) to test the global stages without point clouds.
"""

from __future__ import annotations

import json
import logging
import math
import os
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, minimum_spanning_tree
from scipy.spatial import cKDTree

from engine.core.geometry import (
    invert,
    make_transform,
    quaternion_to_rotation,
    so3_exp,
    so3_log,
    transform_points,
)
from engine.core.o3dutil import open3d
from engine.core.scan import Scan

log = logging.getLogger(__name__)
o3d = open3d()

__all__ = [
    "GT_CONVENTION",
    "PoseGraphProblem",
    "SceneMesh",
    "SensorScan",
    "SyntheticDataset",
    "SyntheticEdge",
    "make_dataset",
    "make_object_scene",
    "make_pose_graph_problem",
    "make_room_scene",
    "make_site_scene",
    "save_dataset",
    "scan_name",
    "scan_rgbd",
    "scan_terrestrial",
    "write_ply",
]

#: the ``"convention"`` string of ``gt_world_from_scan.json``
GT_CONVENTION = "p_world = T @ [x, y, z, 1]^T (T maps scan coordinates into the common world frame)"

DatasetKind = Literal["room", "object", "site"]
OverlapMode = Literal["chain", "random"]
SensorKind = Literal["rgbd", "terrestrial"]


# =====================================================================================================
# Scene mesh
# =====================================================================================================


def _tensor(a: np.ndarray) -> Any:
    """An ``open3d.core.Tensor`` sharing the numpy array's dtype."""
    return o3d.core.Tensor(a)  # type: ignore[call-overload]


@dataclass(eq=False)
class SceneMesh:
    """A triangle mesh with per-triangle material attributes.

    Attributes
    ----------
    vertices:
        ``(V, 3)`` float64 vertex positions (world frame, metres).
    triangles:
        ``(T, 3)`` int64 vertex indices.
    colors:
        ``(T, 3)`` uint8 per-triangle RGB colour.
    reflectivity:
        ``(T,)`` float32 per-triangle laser reflectivity in ``(0, 1]``.
    part_ids:
        ``(T,)`` int32 index of the primitive (floor, wall, table top, ...) each triangle belongs to.
    meta:
        Scene information used for sensor placement: ``kind``, ``bounds``, ``walkable_parts`` (part ids
        a sensor may stand on), ``obstacles`` (2D footprints ``("circle", cx, cy, r)`` or ``("rect",
        x0, y0, x1, y1)``), ``size``, ...
    """

    vertices: np.ndarray
    triangles: np.ndarray
    colors: np.ndarray
    reflectivity: np.ndarray
    part_ids: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)
    _scene: Any = field(default=None, init=False, repr=False)

    @property
    def num_triangles(self) -> int:
        return int(self.triangles.shape[0])

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    def raycasting_scene(self) -> Any:
        """The (cached) ``open3d.t.geometry.RaycastingScene`` holding this mesh (geometry id 0)."""
        if self._scene is None:
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(
                o3d.core.Tensor(np.ascontiguousarray(self.vertices, dtype=np.float32)),  # type: ignore[call-overload]
                o3d.core.Tensor(np.ascontiguousarray(self.triangles, dtype=np.uint32)),  # type: ignore[call-overload]
            )
            self._scene = scene
        return self._scene

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance ``(N,)`` of world points ``(N, 3)`` to the mesh surface."""
        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3), dtype=np.float32)
        d = self.raycasting_scene().compute_distance(_tensor(pts), nthreads=0)
        return d.numpy().astype(np.float64)

    def triangle_normals(self) -> np.ndarray:
        """``(T, 3)`` unit face normals (orientation follows the triangle winding)."""
        v = self.vertices[self.triangles]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        return n / np.where(norm > 0, norm, 1.0)

    def triangle_areas(self) -> np.ndarray:
        v = self.vertices[self.triangles]
        return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box ``(min, max)`` of the vertices."""
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    def to_open3d(self) -> Any:
        """A legacy ``open3d.geometry.TriangleMesh`` (vertex colours averaged from the faces)."""
        m = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(self.vertices),
            o3d.utility.Vector3iVector(self.triangles.astype(np.int32)),
        )
        acc = np.zeros((self.num_vertices, 3))
        cnt = np.zeros(self.num_vertices)
        for k in range(3):
            np.add.at(acc, self.triangles[:, k], self.colors.astype(np.float64) / 255.0)
            np.add.at(cnt, self.triangles[:, k], 1.0)
        m.vertex_colors = o3d.utility.Vector3dVector(acc / np.maximum(cnt, 1.0)[:, None])
        m.compute_triangle_normals()
        return m


class _MeshBuilder:
    """Accumulates primitives (vertices, triangles, one material each) into a :class:`SceneMesh`."""

    def __init__(self) -> None:
        self._v: list[np.ndarray] = []
        self._t: list[np.ndarray] = []
        self._c: list[np.ndarray] = []
        self._r: list[np.ndarray] = []
        self._p: list[np.ndarray] = []
        self._nv = 0
        self.num_parts = 0

    def add(self, v: np.ndarray, t: np.ndarray, color: Sequence[int] | np.ndarray, refl: float) -> int:
        """Add one primitive; returns its part id."""
        v = np.asarray(v, dtype=np.float64).reshape(-1, 3)
        t = np.asarray(t, dtype=np.int64).reshape(-1, 3)
        if t.size == 0:
            return -1
        self._v.append(v)
        self._t.append(t + self._nv)
        self._nv += len(v)
        self._c.append(np.broadcast_to(np.asarray(color, dtype=np.uint8).reshape(1, 3), (len(t), 3)))
        self._r.append(np.full(len(t), float(np.clip(refl, 0.02, 1.0)), dtype=np.float32))
        pid = self.num_parts
        self._p.append(np.full(len(t), pid, dtype=np.int32))
        self.num_parts += 1
        return pid

    def add_vt(self, vt: tuple[np.ndarray, np.ndarray], mat: tuple[np.ndarray, float]) -> int:
        """Add one primitive given as ``(vertices, triangles)`` with a ``(colour, reflectivity)`` material."""
        return self.add(vt[0], vt[1], mat[0], mat[1])

    def add_parts(self, parts: list[_Part], R: np.ndarray, t: np.ndarray) -> None:
        """Add primitives given in a local frame, placed with rotation ``R`` and translation ``t``."""
        for v, tri, color, refl in parts:
            self.add(v @ R.T + t, tri, color, refl)

    def build(self, meta: dict[str, Any]) -> SceneMesh:
        return SceneMesh(
            vertices=np.concatenate(self._v),
            triangles=np.concatenate(self._t),
            colors=np.ascontiguousarray(np.concatenate(self._c)),
            reflectivity=np.concatenate(self._r),
            part_ids=np.concatenate(self._p),
            meta=meta,
        )


#: one primitive in a local frame: vertices, triangles, colour, reflectivity
_Part = tuple[np.ndarray, np.ndarray, np.ndarray, float]

# ----------------------------------------------------------------------------------------- primitives

# corner index = 4 * ix + 2 * iy + iz; quads wound counter-clockwise seen from outside
_BOX_QUADS = np.array([[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]])
_BOX_TRIS = np.concatenate([_BOX_QUADS[:, [0, 1, 2]], _BOX_QUADS[:, [0, 2, 3]]])
_BOX_SIGNS = np.array([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)])


def _box(
    size: Sequence[float] | np.ndarray, center: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0)
) -> tuple[np.ndarray, np.ndarray]:
    """Closed axis-aligned box (8 vertices, 12 triangles)."""
    half = 0.5 * np.asarray(size, dtype=np.float64)
    return _BOX_SIGNS * half + np.asarray(center, dtype=np.float64), _BOX_TRIS


def _frustum(
    r0: float, r1: float, h: float, seg: int = 24, capped: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Closed cylinder / truncated cone along +z from ``z=0`` (radius ``r0``) to ``z=h`` (radius ``r1``)."""
    a = 2.0 * np.pi * np.arange(seg) / seg
    ca, sa = np.cos(a), np.sin(a)
    ring0 = np.stack([r0 * ca, r0 * sa, np.zeros(seg)], 1)
    ring1 = np.stack([r1 * ca, r1 * sa, np.full(seg, h)], 1)
    v = np.concatenate([ring0, ring1, [[0.0, 0.0, 0.0], [0.0, 0.0, h]]])
    j = np.arange(seg)
    jn = (j + 1) % seg
    tris = [np.stack([j, jn, seg + jn], 1), np.stack([j, seg + jn, seg + j], 1)]
    if capped:
        c0, c1 = 2 * seg, 2 * seg + 1
        tris += [np.stack([np.full(seg, c0), jn, j], 1), np.stack([np.full(seg, c1), seg + j, seg + jn], 1)]
    return v, np.concatenate(tris)


def _uv_sphere(n_lat: int, n_lon: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit UV sphere: vertices (unit directions) and outward-wound triangles."""
    th = np.pi * np.arange(1, n_lat) / n_lat
    ph = 2.0 * np.pi * np.arange(n_lon) / n_lon
    st, ct = np.sin(th)[:, None], np.cos(th)[:, None]
    rings = np.stack([st * np.cos(ph), st * np.sin(ph), np.broadcast_to(ct, (n_lat - 1, n_lon))], -1)
    v = np.concatenate([[[0.0, 0.0, 1.0]], rings.reshape(-1, 3), [[0.0, 0.0, -1.0]]])
    south = len(v) - 1
    j = np.arange(n_lon)
    jn = (j + 1) % n_lon
    tris = [np.stack([np.zeros(n_lon, int), 1 + j, 1 + jn], 1)]
    i = np.arange(n_lat - 2)[:, None]
    a = 1 + i * n_lon + j
    b = 1 + i * n_lon + jn
    c = 1 + (i + 1) * n_lon + j
    d = 1 + (i + 1) * n_lon + jn
    tris.append(np.stack([a, c, d], -1).reshape(-1, 3))
    tris.append(np.stack([a, d, b], -1).reshape(-1, 3))
    last = 1 + (n_lat - 2) * n_lon
    tris.append(np.stack([np.full(n_lon, south), last + jn, last + j], 1))
    return v, np.concatenate(tris)


def _sphere(
    radius: float, center: Sequence[float], n_lat: int = 10, n_lon: int = 16
) -> tuple[np.ndarray, np.ndarray]:
    v, t = _uv_sphere(n_lat, n_lon)
    return v * radius + np.asarray(center, dtype=np.float64), t


def _quad(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray, p3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.stack([p0, p1, p2, p3]).astype(np.float64), np.array([[0, 1, 2], [0, 2, 3]])


def _heightfield(xs: np.ndarray, ys: np.ndarray, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangulated height field ``Z[iy, ix]`` over the grid ``xs`` x ``ys``."""
    X, Y = np.meshgrid(xs, ys)
    v = np.stack([X, Y, Z], -1).reshape(-1, 3)
    nx, ny = len(xs), len(ys)
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    return v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_z_to(direction: np.ndarray) -> np.ndarray:
    """A rotation whose third column (local +z) is ``direction``."""
    z = np.asarray(direction, dtype=np.float64)
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], 1)


def _look_rotation(forward: np.ndarray, up: Sequence[float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """``world_from_camera`` rotation of an OpenCV camera (x right, y down, z forward)."""
    z = np.asarray(forward, dtype=np.float64)
    z = z / np.linalg.norm(z)
    upv = np.asarray(up, dtype=np.float64)
    if abs(float(z @ upv)) > 0.99:
        upv = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, upv)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], 1)


def _random_rigid(rng: np.random.Generator, max_translation: float) -> np.ndarray:
    """A random rigid transform: uniform rotation, translation uniform in a ball."""
    q = rng.normal(size=4)
    R = quaternion_to_rotation(q / np.linalg.norm(q))
    d = rng.normal(size=3)
    t = d / np.linalg.norm(d) * max_translation * rng.random() ** (1.0 / 3.0)
    return make_transform(R, t)


# ------------------------------------------------------------------------------------------ materials

_PALETTES: dict[str, list[tuple[int, int, int]]] = {
    "wall": [(232, 228, 218), (220, 222, 225), (236, 230, 210), (205, 215, 222), (225, 210, 200)],
    "floor": [(150, 111, 70), (120, 120, 118), (170, 140, 100), (90, 80, 75), (180, 175, 165)],
    "wood": [(160, 120, 75), (125, 85, 50), (190, 160, 120), (95, 65, 40)],
    "metal": [(170, 172, 175), (90, 92, 95), (200, 200, 205), (60, 62, 66)],
    "fabric": [(150, 40, 40), (40, 70, 140), (60, 120, 70), (110, 110, 110), (200, 180, 80), (80, 50, 100)],
    "plastic": [(220, 60, 40), (240, 200, 40), (40, 140, 220), (30, 30, 30), (240, 240, 240), (60, 170, 90)],
    "concrete": [(160, 158, 150), (140, 138, 132), (175, 170, 160)],
    "ground": [(120, 105, 80), (105, 95, 75), (135, 120, 95)],
    "plant": [(50, 110, 45), (70, 130, 50), (40, 90, 40)],
    "skin": [(205, 180, 150), (180, 150, 120), (150, 160, 170), (190, 190, 185)],
}


def _material(rng: np.random.Generator, kind: str) -> tuple[np.ndarray, float]:
    """A random colour from the palette ``kind`` (jittered) and a matching reflectivity."""
    pal = _PALETTES[kind]
    base = np.asarray(pal[int(rng.integers(len(pal)))], dtype=np.float64)
    col = np.clip(base + rng.normal(0.0, 8.0, 3), 0, 255)
    luma = float(col @ [0.299, 0.587, 0.114]) / 255.0
    refl = float(np.clip(0.08 + 0.8 * luma + rng.normal(0.0, 0.05), 0.03, 0.98))
    return col.astype(np.uint8), refl


def _part(vt: tuple[np.ndarray, np.ndarray], mat: tuple[np.ndarray, float]) -> _Part:
    return vt[0], vt[1], mat[0], mat[1]


# ----------------------------------------------------------------------------------- footprint checks


def _footprint_free(obstacles: list[tuple], x: float, y: float, r: float) -> bool:
    """True when a disc ``(x, y, r)`` does not intersect any obstacle footprint."""
    for ob in obstacles:
        if ob[0] == "circle":
            if math.hypot(x - ob[1], y - ob[2]) < r + ob[3]:
                return False
        else:
            dx = max(ob[1] - x, 0.0, x - ob[3])
            dy = max(ob[2] - y, 0.0, y - ob[4])
            if math.hypot(dx, dy) < r:
                return False
    return True


# =====================================================================================================
# Room scene
# =====================================================================================================


def _wall_with_openings(
    p0: np.ndarray, p1: np.ndarray, z0: float, z1: float, openings: list[tuple[float, float, float, float]]
) -> tuple[np.ndarray, np.ndarray]:
    """A vertical wall rectangle from ``p0`` to ``p1`` (2D) with rectangular holes ``(s0, s1, h0, h1)``."""
    p0 = np.asarray(p0, dtype=np.float64)
    p1 = np.asarray(p1, dtype=np.float64)
    L = float(np.linalg.norm(p1 - p0))
    u = (p1 - p0) / L
    us = sorted({0.0, L, *[float(np.clip(o[i], 0.0, L)) for o in openings for i in (0, 1)]})
    vs = sorted({z0, z1, *[float(np.clip(o[i], z0, z1)) for o in openings for i in (2, 3)]})
    verts: list[list[float]] = []
    tris: list[list[int]] = []
    for a0, a1 in zip(us[:-1], us[1:], strict=True):
        for b0, b1 in zip(vs[:-1], vs[1:], strict=True):
            uc, vc = 0.5 * (a0 + a1), 0.5 * (b0 + b1)
            if any(o[0] < uc < o[1] and o[2] < vc < o[3] for o in openings):
                continue
            q0, q1 = p0 + u * a0, p0 + u * a1
            k = len(verts)
            verts += [[*q0, b0], [*q1, b0], [*q1, b1], [*q0, b1]]
            tris += [[k, k + 1, k + 2], [k, k + 2, k + 3]]
    return np.asarray(verts, dtype=np.float64), np.asarray(tris, dtype=np.int64)


def _table(rng: np.random.Generator) -> tuple[list[_Part], float, float, float]:
    """Table in its local frame; returns parts, footprint radius, top height, half extents radius."""
    w, d = rng.uniform(0.8, 1.8), rng.uniform(0.6, 1.0)
    h, th = rng.uniform(0.70, 0.78), rng.uniform(0.025, 0.05)
    top_mat, leg_mat = _material(rng, "wood"), _material(rng, rng.choice(["wood", "metal"]))
    parts = [_part(_box((w, d, th), (0, 0, h - th / 2)), top_mat)]
    ls = rng.uniform(0.04, 0.07)
    for sx in (-1, 1):
        for sy in (-1, 1):
            c = (sx * (w / 2 - ls - 0.03), sy * (d / 2 - ls - 0.03), (h - th) / 2)
            parts.append(_part(_box((ls, ls, h - th), c), leg_mat))
    if rng.random() < 0.5:  # a stretcher between the legs
        parts.append(_part(_box((w - 0.2, 0.03, 0.05), (0, 0, 0.15)), leg_mat))
    # clutter on top
    for _ in range(int(rng.integers(1, 5))):
        cx, cy = rng.uniform(-w / 2 + 0.12, w / 2 - 0.12), rng.uniform(-d / 2 + 0.12, d / 2 - 0.12)
        kind = rng.choice(["box", "cyl", "sphere", "monitor"], p=[0.35, 0.35, 0.15, 0.15])
        mat = _material(rng, rng.choice(["plastic", "metal", "wood"]))
        if kind == "box":
            s = rng.uniform(0.05, 0.35, 3) * [1.0, 1.0, 0.7]
            v, t = _box(s, (0, 0, s[2] / 2))
            v = v @ _rot_z(rng.uniform(0, np.pi)).T
        elif kind == "cyl":
            r, hh = rng.uniform(0.03, 0.1), rng.uniform(0.08, 0.35)
            v, t = _frustum(r, r * rng.uniform(0.6, 1.1), hh, seg=16)
        elif kind == "sphere":
            r = rng.uniform(0.04, 0.11)
            v, t = _sphere(r, (0, 0, r))
        else:
            ww = rng.uniform(0.4, 0.65)
            v1, t1 = _box((ww, 0.03, ww * 0.6), (0, 0, 0.12 + ww * 0.3))
            v2, t2 = _box((0.05, 0.05, 0.12), (0, 0.02, 0.06))
            v3, t3 = _box((0.22, 0.18, 0.015), (0, 0.02, 0.0075))
            v = np.concatenate([v1, v2, v3])
            t = np.concatenate([t1, t2 + 8, t3 + 16])
            v = v @ _rot_z(rng.uniform(-0.5, 0.5)).T
        parts.append((v + [cx, cy, h], t, mat[0], mat[1]))
    return parts, 0.5 * math.hypot(w, d), h, 0.5 * math.hypot(w, d)


def _chair(rng: np.random.Generator) -> tuple[list[_Part], float]:
    s, h = rng.uniform(0.4, 0.5), rng.uniform(0.42, 0.48)
    mat, leg = _material(rng, rng.choice(["wood", "fabric", "plastic"])), _material(rng, "metal")
    parts = [_part(_box((s, s, 0.05), (0, 0, h)), mat)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(
                _part(
                    _box(
                        (0.035, 0.035, h - 0.025), (sx * (s / 2 - 0.03), sy * (s / 2 - 0.03), (h - 0.025) / 2)
                    ),
                    leg,
                )
            )
    bh = rng.uniform(0.35, 0.5)
    parts.append(_part(_box((s, 0.04, bh), (0, -s / 2 + 0.02, h + 0.025 + bh / 2)), mat))
    return parts, 0.5 * s * math.sqrt(2.0)


def _shelf(rng: np.random.Generator) -> tuple[list[_Part], float, float]:
    """Bookshelf with its back at local ``y = -d/2`` (to be placed against a wall); returns parts, w, d."""
    w, d, h = rng.uniform(0.7, 1.4), rng.uniform(0.28, 0.42), rng.uniform(1.3, 2.1)
    mat = _material(rng, "wood")
    t = 0.02
    parts = [
        _part(_box((t, d, h), (-w / 2 + t / 2, 0, h / 2)), mat),
        _part(_box((t, d, h), (w / 2 - t / 2, 0, h / 2)), mat),
        _part(_box((w, 0.01, h), (0, -d / 2 + 0.005, h / 2)), mat),
    ]
    n_sh = int(rng.integers(3, 6))
    levels = np.linspace(0.05, h - t / 2, n_sh + 1)
    for z in levels:
        parts.append(_part(_box((w - 2 * t, d - 0.01, t), (0, 0.005, z)), mat))
    for z0, z1 in zip(levels[:-1], levels[1:], strict=True):
        x = -w / 2 + t + 0.01
        while x < w / 2 - t - 0.06:
            if rng.random() < 0.25:  # gap
                x += rng.uniform(0.05, 0.2)
                continue
            bw = rng.uniform(0.02, 0.06)
            bh = min(rng.uniform(0.15, 0.32), z1 - z0 - t - 0.01)
            bd = rng.uniform(0.15, d - 0.04)
            if x + bw > w / 2 - t:
                break
            book = _box((bw, bd, bh), (x + bw / 2, -d / 2 + 0.02 + bd / 2, z0 + t / 2 + bh / 2))
            parts.append(_part(book, _material(rng, rng.choice(["fabric", "plastic"]))))
            x += bw + 0.002
    return parts, w, d


def _cabinet(rng: np.random.Generator) -> tuple[list[_Part], float, float, float]:
    w, d, h = rng.uniform(0.5, 1.2), rng.uniform(0.4, 0.6), rng.uniform(0.7, 1.2)
    mat = _material(rng, rng.choice(["wood", "metal", "plastic"]))
    parts = [_part(_box((w, d, h), (0, 0, h / 2)), mat)]
    n_d = int(rng.integers(1, 4))
    hm = _material(rng, "metal")
    for k in range(n_d):  # drawer handles on the front (+y)
        z = h * (k + 0.5) / n_d
        parts.append(_part(_box((0.12, 0.03, 0.02), (0, d / 2 + 0.015, z)), hm))
    if rng.random() < 0.5:
        r = rng.uniform(0.05, 0.12)
        parts.append(_part(_frustum(r, r * 0.8, rng.uniform(0.1, 0.3), seg=16), _material(rng, "plastic")))
        parts[-1] = (parts[-1][0] + [rng.uniform(-w / 3, w / 3), 0, h], *parts[-1][1:])
    return parts, w, d, h


def _sofa(rng: np.random.Generator) -> tuple[list[_Part], float]:
    w, d = rng.uniform(1.4, 2.2), rng.uniform(0.8, 0.95)
    mat = _material(rng, "fabric")
    parts = [
        _part(_box((w, d, 0.42), (0, 0, 0.21)), mat),
        _part(_box((w, 0.2, 0.45), (0, -d / 2 + 0.1, 0.42 + 0.225)), mat),
        _part(_box((0.18, d, 0.22), (-w / 2 + 0.09, 0, 0.53)), mat),
        _part(_box((0.18, d, 0.22), (w / 2 - 0.09, 0, 0.53)), mat),
    ]
    for k in range(int(rng.integers(0, 3))):  # cushions
        c = _material(rng, "fabric")
        parts.append(_part(_box((0.4, 0.12, 0.35), (-w / 4 + k * w / 2, -d / 2 + 0.27, 0.6)), c))
    return parts, 0.5 * math.hypot(w, d)


def _plant(rng: np.random.Generator) -> tuple[list[_Part], float]:
    r, h = rng.uniform(0.12, 0.22), rng.uniform(0.25, 0.45)
    parts = [_part(_frustum(r * 0.75, r, h, seg=20), _material(rng, "plastic"))]
    fol = _material(rng, "plant")
    for _ in range(int(rng.integers(2, 5))):
        rr = rng.uniform(0.15, 0.3)
        c = (rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), h + rr * rng.uniform(0.6, 1.6))
        parts.append(_part(_sphere(rr, c, 8, 12), fol))
    return parts, max(r, 0.3)


def make_room_scene(
    rng: np.random.Generator | int | None,
    size: Sequence[float] = (6.0, 5.0, 2.7),
    n_objects: int = 14,
    *,
    l_shape: bool | None = None,
    partition: bool | None = None,
) -> SceneMesh:
    """An indoor room with furniture and clutter.

    The room spans ``[0, size[0]] x [0, size[1]] x [0, size[2]]``: floor, ceiling and four walls with a
    door and one to three windows (framed, with sills and a radiator), baseboards, ceiling lamps, an
    optional floor-to-ceiling block in a corner that makes the room L-shaped, an optional partition
    wall, and ``n_objects`` pieces of furniture placed without overlap and rotated about the vertical
    axis: tables (with clutter: boxes, cups, balls, monitors), chairs, shelves with books against the
    walls, cabinets, sofas, bins, columns, balls, crate stacks and plants.

    Parameters
    ----------
    rng:
        ``numpy.random.Generator`` (or a seed); the scene is a deterministic function of it.
    size:
        Room extent ``(x, y, height)`` in metres.
    n_objects:
        Number of furniture pieces to place (fewer when the room is full).
    l_shape, partition:
        Force the corner block / the partition wall on or off (random when ``None``).

    Returns
    -------
    SceneMesh
        with ``meta['walkable_parts']`` (the floor) and ``meta['obstacles']`` (2D footprints).
    """
    rng = np.random.default_rng(rng)
    Lx, Ly, H = (float(s) for s in size)
    b = _MeshBuilder()
    obstacles: list[tuple] = []
    floor_mat, wall_mat, ceil_mat = _material(rng, "floor"), _material(rng, "wall"), _material(rng, "wall")
    floor = b.add(
        *_quad(
            np.array([0, 0, 0.0]), np.array([Lx, 0, 0.0]), np.array([Lx, Ly, 0.0]), np.array([0, Ly, 0.0])
        ),
        *floor_mat,
    )
    b.add(
        *_quad(np.array([0, 0, H]), np.array([0, Ly, H]), np.array([Lx, Ly, H]), np.array([Lx, 0, H])),
        *ceil_mat,
    )

    corners = np.array([[0.0, 0.0], [Lx, 0.0], [Lx, Ly], [0.0, Ly]])
    walls = [(corners[i], corners[(i + 1) % 4]) for i in range(4)]
    openings: list[list[tuple[float, float, float, float]]] = [[] for _ in range(4)]
    door_wall = int(rng.integers(4))
    Ld = float(np.linalg.norm(walls[door_wall][1] - walls[door_wall][0]))
    s0 = rng.uniform(0.3, max(0.31, Ld - 1.3))
    openings[door_wall].append((s0, s0 + rng.uniform(0.85, 1.0), 0.0, min(2.05, H - 0.3)))
    n_win = int(rng.integers(1, 4))
    for _ in range(n_win * 4):
        if sum(len(o) for o in openings) >= n_win + 1:
            break
        wi = int(rng.integers(4))
        L = float(np.linalg.norm(walls[wi][1] - walls[wi][0]))
        ww = rng.uniform(0.8, 1.6)
        if L < ww + 0.8:
            continue
        s = rng.uniform(0.4, L - ww - 0.4)
        h0 = rng.uniform(0.8, 1.0)
        h1 = min(h0 + rng.uniform(1.0, 1.4), H - 0.25)
        if any(s < o[1] + 0.3 and o[0] - 0.3 < s + ww for o in openings[wi]):
            continue
        openings[wi].append((s, s + ww, h0, h1))

    frame_mat, rad_mat, base_mat = _material(rng, "wood"), _material(rng, "metal"), _material(rng, "wood")
    for wi, (p0, p1) in enumerate(walls):
        b.add_vt(_wall_with_openings(p0, p1, 0.0, H, openings[wi]), wall_mat)
        L = float(np.linalg.norm(p1 - p0))
        u2 = (p1 - p0) / L
        u = np.array([u2[0], u2[1], 0.0])
        n = np.array([-u2[1], u2[0], 0.0])  # inward normal (walls run counter-clockwise)
        R = np.stack([u, n, [0.0, 0.0, 1.0]], 1)
        origin = np.array([p0[0], p0[1], 0.0])

        def local_box(
            center: Sequence[float], sz: Sequence[float], R: np.ndarray = R, origin: np.ndarray = origin
        ):
            v, t = _box(sz, center)
            return v @ R.T + origin, t

        # baseboards along the wall, interrupted by doors
        cuts = sorted((o[0], o[1]) for o in openings[wi] if o[2] < 0.1)
        a = 0.0
        for c0, c1 in [*cuts, (L, L)]:
            if c0 - a > 0.05:
                b.add_vt(local_box(((a + c0) / 2, 0.01, 0.04), (c0 - a, 0.02, 0.08)), base_mat)
            a = c1
        for s0, s1, h0, h1 in openings[wi]:
            fw, fd = 0.06, 0.05
            j0, j1 = max(h0 - fw, 0.0), h1 + fw  # jambs
            for sj in (s0 - fw / 2, s1 + fw / 2):
                b.add_vt(local_box((sj, fd / 2 - 0.02, (j0 + j1) / 2), (fw, fd + 0.04, j1 - j0)), frame_mat)
            lintel = local_box(((s0 + s1) / 2, fd / 2 - 0.02, h1 + fw / 2), (s1 - s0 + 2 * fw, fd + 0.04, fw))
            b.add_vt(lintel, frame_mat)
            if h0 > 0.1:  # window: sill and radiator below it
                b.add_vt(local_box(((s0 + s1) / 2, 0.1, h0 - 0.02), (s1 - s0 + 0.2, 0.2, 0.04)), frame_mat)
                rw, rh = min(s1 - s0, 1.2), min(0.6, h0 - 0.3)
                n_fin = max(3, int(rw / 0.06))
                for k in range(n_fin):
                    x = (s0 + s1) / 2 - rw / 2 + (k + 0.5) * rw / n_fin
                    b.add_vt(local_box((x, 0.08, 0.15 + rh / 2), (0.025, 0.08, rh)), rad_mat)
                obstacles.append(("circle", *(origin + u * (s0 + s1) / 2 + n * 0.1)[:2], 0.35))
            else:
                c = origin + u * (s0 + s1) / 2
                obstacles.append(("circle", c[0], c[1], 0.6))  # keep the doorway free

    # L-shape: a floor-to-ceiling block in one corner
    if l_shape if l_shape is not None else rng.random() < 0.5:
        bx, by = rng.uniform(0.25, 0.4) * Lx, rng.uniform(0.25, 0.4) * Ly
        cx = bx / 2 if rng.random() < 0.5 else Lx - bx / 2
        cy = by / 2 if rng.random() < 0.5 else Ly - by / 2
        b.add_vt(_box((bx, by, H), (cx, cy, H / 2)), wall_mat)
        obstacles.append(("rect", cx - bx / 2, cy - by / 2, cx + bx / 2, cy + by / 2))
    # a partition wall from one of the walls
    if partition if partition is not None else rng.random() < 0.5:
        for _ in range(10):
            along_x = rng.random() < 0.5
            length = rng.uniform(0.35, 0.55) * (Ly if along_x else Lx)
            pos = rng.uniform(0.35, 0.65) * (Lx if along_x else Ly)
            from_low = rng.random() < 0.5
            ph = H if rng.random() < 0.6 else rng.uniform(1.8, 2.2)
            if along_x:
                c = np.array([pos, length / 2 if from_low else Ly - length / 2])
                sz = (0.1, length, ph)
            else:
                c = np.array([length / 2 if from_low else Lx - length / 2, pos])
                sz = (length, 0.1, ph)
            rect = ("rect", c[0] - sz[0] / 2, c[1] - sz[1] / 2, c[0] + sz[0] / 2, c[1] + sz[1] / 2)
            free = all(
                _footprint_free([ob], c[0] + dx * sz[0] / 2, c[1] + dy * sz[1] / 2, 0.3)
                for ob in obstacles
                if ob[0] == "rect"
                for dx in (-1, 0, 1)
                for dy in (-1, 0, 1)
            )
            if free:
                b.add_vt(_box(sz, (c[0], c[1], ph / 2)), wall_mat)
                obstacles.append(rect)
                break
    # ceiling lamps
    lamp_mat = _material(rng, "metal")
    for _ in range(int(rng.integers(1, 3))):
        x, y = rng.uniform(0.25, 0.75) * Lx, rng.uniform(0.25, 0.75) * Ly
        drop = rng.uniform(0.3, 0.8)
        v, t = _frustum(0.01, 0.01, drop, seg=8)
        b.add(v + [x, y, H - drop], t, *lamp_mat)
        r = rng.uniform(0.15, 0.3)
        v, t = _frustum(r, r * 0.4, r * 0.8, seg=20)
        b.add(v + [x, y, H - drop - r * 0.8], t, *_material(rng, "plastic"))

    # furniture
    margin = 0.05
    placed = 0
    kinds = ["table", "chair", "shelf", "cabinet", "sofa", "bin", "column", "ball", "crates", "plant"]
    probs = np.array([0.18, 0.16, 0.14, 0.12, 0.06, 0.08, 0.05, 0.06, 0.08, 0.07])
    for _ in range(n_objects * 30):
        if placed >= n_objects:
            break
        kind = str(rng.choice(kinds, p=probs / probs.sum()))
        yaw = rng.uniform(0, 2 * np.pi)
        if kind == "shelf":
            parts, w, d = _shelf(rng)
            wi = int(rng.integers(4))
            p0, p1 = walls[wi]
            L = float(np.linalg.norm(p1 - p0))
            if L < w + 0.4:
                continue
            u2 = (p1 - p0) / L
            n2 = np.array([-u2[1], u2[0]])
            s = rng.uniform(w / 2 + 0.1, L - w / 2 - 0.1)
            c2 = p0 + u2 * s + n2 * (d / 2 + 0.02)
            yaw = math.atan2(-n2[0], n2[1])  # local +y (front) points into the room
            r = 0.5 * math.hypot(w, d)
            if any(o[0] - 0.1 < s + w / 2 and s - w / 2 < o[1] + 0.1 for o in openings[wi]):
                continue
            if not _footprint_free(obstacles, c2[0], c2[1], 0.9 * r):
                continue
            b.add_parts(parts, _rot_z(yaw), np.array([c2[0], c2[1], 0.0]))
            obstacles.append(("circle", c2[0], c2[1], r))
            placed += 1
            continue
        if kind == "table":
            parts, r, _, _ = _table(rng)
        elif kind == "chair":
            parts, r = _chair(rng)
        elif kind == "cabinet":
            parts, w, d, _ = _cabinet(rng)
            r = 0.5 * math.hypot(w, d)
        elif kind == "sofa":
            parts, r = _sofa(rng)
        elif kind == "bin":
            rr, hh = rng.uniform(0.12, 0.25), rng.uniform(0.3, 0.7)
            parts, r = [_part(_frustum(rr * 0.85, rr, hh, seg=20), _material(rng, "plastic"))], rr
        elif kind == "column":
            rr = rng.uniform(0.12, 0.3)
            parts, r = [_part(_frustum(rr, rr, H, seg=24, capped=False), _material(rng, "concrete"))], rr
        elif kind == "ball":
            rr = rng.uniform(0.1, 0.3)
            parts, r = [_part(_sphere(rr, (0, 0, rr), 12, 20), _material(rng, "plastic"))], rr
        elif kind == "crates":
            parts, z = [], 0.0
            s0 = rng.uniform(0.3, 0.6)
            for _k in range(int(rng.integers(1, 4))):
                s = s0 * rng.uniform(0.6, 1.0)
                hh = s * rng.uniform(0.5, 1.0)
                v, t = _box((s, s * rng.uniform(0.7, 1.0), hh), (0, 0, z + hh / 2))
                parts.append(
                    (
                        v @ _rot_z(rng.uniform(-0.4, 0.4)).T,
                        t,
                        *_material(rng, rng.choice(["wood", "plastic"])),
                    )
                )
                z += hh
            r = s0 * 0.75
        else:
            parts, r = _plant(rng)
        x, y = rng.uniform(r + margin, Lx - r - margin), rng.uniform(r + margin, Ly - r - margin)
        if not _footprint_free(obstacles, x, y, r):
            continue
        b.add_parts(parts, _rot_z(yaw), np.array([x, y, 0.0]))
        obstacles.append(("circle", x, y, r))
        placed += 1
    if placed < n_objects:
        log.debug("room scene: placed %d of %d objects (room full)", placed, n_objects)
    mesh = b.build(
        {
            "kind": "room",
            "size": (Lx, Ly, H),
            "walkable_parts": [floor],
            "obstacles": obstacles,
            "bounds": (np.zeros(3), np.array([Lx, Ly, H])),
        }
    )
    log.debug("room scene: %d triangles, %d parts", mesh.num_triangles, b.num_parts)
    return mesh


# =====================================================================================================
# Object scene
# =====================================================================================================


def make_object_scene(
    rng: np.random.Generator | int | None,
    size: float = 0.15,
    *,
    n_waves: int = 8,
    n_bumps: int = 7,
    n_knobs: int | None = None,
    resolution: int = 96,
) -> SceneMesh:
    """An object-scale closed surface centred on the origin, like a turntable object scan.

    A UV sphere of mean radius ``size`` whose radius is modulated by ``n_waves`` random low-frequency
    waves (frequencies 1-4 around random axes), ``n_bumps`` Gaussian bumps and dents, plus a few
    cylindrical knobs sticking out radially.

    Parameters
    ----------
    rng:
        ``numpy.random.Generator`` or seed.
    size:
        Mean radius in metres.
    n_waves, n_bumps, n_knobs:
        Number of surface waves, bumps/dents and knobs (knobs: 1-3 when ``None``).
    resolution:
        Number of latitude bands of the sphere (``2 * resolution`` longitudes).
    """
    rng = np.random.default_rng(rng)
    dirs, tris = _uv_sphere(resolution, 2 * resolution)
    r = np.ones(len(dirs))
    for _ in range(n_waves):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        f = int(rng.integers(1, 5))
        r += rng.uniform(0.03, 0.12) / f * np.cos(f * np.pi * (dirs @ axis) + rng.uniform(0, 2 * np.pi))
    for _ in range(n_bumps):
        c = rng.normal(size=3)
        c /= np.linalg.norm(c)
        w = rng.uniform(0.15, 0.4)
        ang = np.arccos(np.clip(dirs @ c, -1.0, 1.0))
        r += rng.choice([-1.0, 1.0], p=[0.35, 0.65]) * rng.uniform(0.08, 0.25) * np.exp(-0.5 * (ang / w) ** 2)
    r = np.clip(r, 0.45, None) * size
    b = _MeshBuilder()
    mat = _material(rng, "skin")
    body = b.add(dirs * r[:, None], tris, *mat)
    n_knobs = int(rng.integers(1, 4)) if n_knobs is None else n_knobs
    for _ in range(n_knobs):
        c = rng.normal(size=3)
        c /= np.linalg.norm(c)
        i = int(np.argmax(dirs @ c))
        base = r[i] * 0.8
        kr = rng.uniform(0.08, 0.15) * size
        v, t = _frustum(kr, kr * rng.uniform(0.5, 1.0), base * 0.2 + rng.uniform(0.25, 0.5) * size, seg=20)
        v = v + [0.0, 0.0, base]
        b.add(v @ _rot_z_to(dirs[i]).T, t, *_material(rng, "plastic"))
    mesh = b.build(
        {"kind": "object", "size": size, "walkable_parts": [body], "obstacles": [], "bounds": None}
    )
    mesh.meta["bounds"] = mesh.bounds()
    return mesh


# =====================================================================================================
# Construction site scene
# =====================================================================================================


def make_site_scene(
    rng: np.random.Generator | int | None,
    extent: float = 60.0,
    *,
    n_buildings: int | None = None,
    ground_resolution: float = 1.0,
) -> SceneMesh:
    """An outdoor construction-site-like scene centred on the origin, ``extent`` metres wide.

    Gently rolling ground (sum of long waves plus a mound and a shallow pit), closed buildings, a
    building under construction (floor slabs on a grid of columns), shipping containers, walls and
    fences, poles, material piles (truncated cones), trees and vehicles.

    Parameters
    ----------
    rng:
        ``numpy.random.Generator`` or seed.
    extent:
        Side length of the square site in metres (the ground extends 20 % further).
    n_buildings:
        Number of closed buildings (3-5 when ``None``).
    ground_resolution:
        Grid spacing of the ground height field in metres.
    """
    rng = np.random.default_rng(rng)
    half = extent / 2.0
    b = _MeshBuilder()
    obstacles: list[tuple] = []
    gh = 0.6 * half
    waves = [
        (
            rng.uniform(0.15, 0.5) * extent / 60.0,
            rng.normal(size=2),
            rng.uniform(25, 90) * extent / 60.0,
            rng.uniform(0, 2 * np.pi),
        )
        for _ in range(4)
    ]
    mound = (rng.uniform(-gh, gh, 2), rng.uniform(0.8, 2.0), rng.uniform(4, 8) * extent / 60.0)
    pit = (rng.uniform(-gh, gh, 2), -rng.uniform(0.5, 1.5), rng.uniform(4, 8) * extent / 60.0)

    def ground(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        z = np.zeros(np.broadcast(x, y).shape)
        for a, d, lam, ph in waves:
            d = d / np.linalg.norm(d)
            z += a * np.sin(2 * np.pi * (d[0] * x + d[1] * y) / lam + ph)
        for c, hgt, w in (mound, pit):
            z += hgt * np.exp(-0.5 * ((x - c[0]) ** 2 + (y - c[1]) ** 2) / w**2)
        return z

    ge = 1.2 * half
    n = max(2, int(round(2 * ge / ground_resolution)) + 1)
    xs = np.linspace(-ge, ge, n)
    X, Y = np.meshgrid(xs, xs)
    ground_part = b.add_vt(_heightfield(xs, xs, ground(X, Y)), _material(rng, "ground"))

    def place(r: float, tries: int = 60, lim: float = 0.9 * half) -> tuple[float, float] | None:
        for _ in range(tries):
            x, y = rng.uniform(-lim + r, lim - r, 2)
            if _footprint_free(obstacles, x, y, r):
                return float(x), float(y)
        return None

    def zmin_under(x: float, y: float, r: float) -> float:
        a = np.linspace(0, 2 * np.pi, 12, endpoint=False)
        return float(
            min(ground(x + r * np.cos(a), y + r * np.sin(a)).min(), ground(np.array(x), np.array(y)))
        )

    def add_local(parts: list[_Part], x: float, y: float, z: float, yaw: float) -> None:
        b.add_parts(parts, _rot_z(yaw), np.array([x, y, z]))

    n_buildings = int(rng.integers(3, 6)) if n_buildings is None else n_buildings
    for _ in range(n_buildings):
        w, d, h = rng.uniform(6, 15) * extent / 60, rng.uniform(5, 12) * extent / 60, rng.uniform(3, 12)
        r = 0.5 * math.hypot(w, d)
        pos = place(r + 2.0)
        if pos is None:
            continue
        x, y = pos
        yaw = rng.uniform(0, np.pi) if rng.random() < 0.5 else rng.choice([0.0, np.pi / 2])
        z = zmin_under(x, y, r) - 0.3
        mat = _material(rng, "concrete")
        parts = [_part(_box((w, d, h + 0.3), (0, 0, (h + 0.3) / 2)), mat)]
        if rng.random() < 0.7:  # a flat-roof parapet and a roof box
            parts.append(
                _part(_box((w * 0.3, d * 0.3, 1.5), (w * 0.2, 0, h + 1.05)), _material(rng, "metal"))
            )
        for _k in range(int(rng.integers(0, 4))):  # window recess frames (protruding boxes)
            side = rng.choice([-1, 1])
            px = rng.uniform(-w / 2 + 1, w / 2 - 1)
            parts.append(
                _part(
                    _box((1.2, 0.15, 1.4), (px, side * (d / 2 + 0.07), rng.uniform(1.0, max(1.1, h - 2)))),
                    _material(rng, "metal"),
                )
            )
        add_local(parts, x, y, z, float(yaw))
        obstacles.append(("circle", x, y, r))
    # building under construction: slabs on columns
    w, d = rng.uniform(10, 18) * extent / 60, rng.uniform(8, 14) * extent / 60
    r = 0.5 * math.hypot(w, d)
    pos = place(r + 2.0)
    if pos is not None:
        x, y = pos
        yaw = float(rng.uniform(0, np.pi))
        z = zmin_under(x, y, r) - 0.2
        cm, sm = _material(rng, "concrete"), _material(rng, "concrete")
        n_fl = int(rng.integers(1, 4))
        nx, ny = max(2, int(w / 4) + 1), max(2, int(d / 4) + 1)
        parts = [_part(_box((w, d, 0.4), (0, 0, 0.2)), sm)]
        for fl in range(n_fl):
            z0 = 0.4 + fl * 3.2
            for ix in np.linspace(-w / 2 + 0.3, w / 2 - 0.3, nx):
                for iy in np.linspace(-d / 2 + 0.3, d / 2 - 0.3, ny):
                    parts.append(_part(_box((0.4, 0.4, 3.0), (ix, iy, z0 + 1.5)), cm))
            parts.append(_part(_box((w, d, 0.25), (0, 0, z0 + 3.0 + 0.125)), sm))
        add_local(parts, x, y, z, yaw)
        obstacles.append(("circle", x, y, r))
    # containers
    for _ in range(int(rng.integers(2, 6))):
        pos = place(3.4)
        if pos is None:
            continue
        x, y = pos
        z = zmin_under(x, y, 3.2)
        parts = [_part(_box((6.06, 2.44, 2.59), (0, 0, 1.295)), _material(rng, "plastic"))]
        if rng.random() < 0.3:
            parts.append(_part(_box((6.06, 2.44, 2.59), (0, 0, 2.59 + 1.295)), _material(rng, "plastic")))
        add_local(parts, x, y, z, float(rng.uniform(0, np.pi)))
        obstacles.append(("circle", x, y, 3.3))
    # walls / fences
    for _ in range(int(rng.integers(2, 6))):
        L = rng.uniform(5, 20) * extent / 60
        pos = place(L / 2, lim=half)
        if pos is None:
            continue
        x, y = pos
        yaw = float(rng.uniform(0, np.pi))
        hh = rng.uniform(1.2, 2.5)
        thick = rng.uniform(0.15, 0.3)
        z = zmin_under(x, y, L / 2) - 0.2
        add_local(
            [_part(_box((L, thick, hh + 0.2), (0, 0, (hh + 0.2) / 2)), _material(rng, "concrete"))],
            x,
            y,
            z,
            yaw,
        )
        c, s = math.cos(yaw), math.sin(yaw)
        for k in np.linspace(-L / 2, L / 2, max(2, int(L / 2.5))):
            obstacles.append(("circle", x + c * k, y + s * k, 0.5))
    # poles
    for _ in range(int(rng.integers(5, 13))):
        rr = rng.uniform(0.08, 0.2)
        pos = place(rr + 0.5, lim=half)
        if pos is None:
            continue
        x, y = pos
        hh = rng.uniform(3, 9)
        parts = [_part(_frustum(rr, rr * 0.7, hh, seg=16), _material(rng, "metal"))]
        if rng.random() < 0.5:  # a lamp arm
            parts.append(_part(_box((1.2, 0.1, 0.1), (0.6, 0, hh - 0.2)), _material(rng, "metal")))
        add_local(
            parts, x, y, float(ground(np.array(x), np.array(y))) - 0.2, float(rng.uniform(0, 2 * np.pi))
        )
        obstacles.append(("circle", x, y, rr + 0.3))
    # material piles
    for _ in range(int(rng.integers(2, 5))):
        rr = rng.uniform(2, 5) * extent / 60
        pos = place(rr)
        if pos is None:
            continue
        x, y = pos
        v, t = _frustum(rr, rr * rng.uniform(0.1, 0.3), rng.uniform(1.0, 3.0), seg=28, capped=True)
        v[:, :2] *= rng.uniform(0.7, 1.0, 2)
        add_local(
            [(v, t, *_material(rng, rng.choice(["ground", "concrete"])))],
            x,
            y,
            zmin_under(x, y, rr) - 0.1,
            float(rng.uniform(0, np.pi)),
        )
        obstacles.append(("circle", x, y, rr))
    # trees
    for _ in range(int(rng.integers(3, 9))):
        pos = place(1.5, lim=half)
        if pos is None:
            continue
        x, y = pos
        th = rng.uniform(2, 5)
        parts = [_part(_frustum(0.2, 0.12, th, seg=12), _material(rng, "wood"))]
        fol = _material(rng, "plant")
        for _k in range(int(rng.integers(2, 5))):
            rr = rng.uniform(1.0, 2.2)
            parts.append(
                _part(
                    _sphere(
                        rr,
                        (rng.uniform(-0.8, 0.8), rng.uniform(-0.8, 0.8), th + rr * rng.uniform(0.3, 1.0)),
                        8,
                        12,
                    ),
                    fol,
                )
            )
        add_local(parts, x, y, float(ground(np.array(x), np.array(y))) - 0.2, 0.0)
        obstacles.append(("circle", x, y, 1.0))
    # vehicles
    for _ in range(int(rng.integers(1, 4))):
        pos = place(3.0)
        if pos is None:
            continue
        x, y = pos
        L, W = rng.uniform(4, 8), rng.uniform(1.8, 2.5)
        body = _material(rng, "plastic")
        parts = [
            _part(_box((L, W, 1.2), (0, 0, 0.9)), body),
            _part(_box((L * 0.3, W, 1.2), (L * 0.3, 0, 2.1)), body),
        ]
        for sx in (-1, 1):
            for sy in (-1, 1):
                v, t = _frustum(0.45, 0.45, 0.3, seg=16)
                v = v @ np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]).T  # axle along y
                parts.append((v + [sx * L * 0.35, sy * (W / 2 + 0.15), 0.45], t, *_material(rng, "metal")))
        add_local(parts, x, y, zmin_under(x, y, L / 2), float(rng.uniform(0, 2 * np.pi)))
        obstacles.append(("circle", x, y, 0.5 * math.hypot(L, W)))
    mesh = b.build(
        {
            "kind": "site",
            "size": extent,
            "walkable_parts": [ground_part],
            "obstacles": obstacles,
            "bounds": (np.array([-half, -half, -5.0]), np.array([half, half, 20.0])),
        }
    )
    log.debug("site scene: %d triangles, %d parts", mesh.num_triangles, b.num_parts)
    return mesh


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
    if n_out > 0:
        # mixed pixels at range jumps between azimuth neighbours
        T = np.where(hit, t, np.inf).reshape(n_el, n_az)
        Tn = np.roll(T, -1, axis=1)
        both = np.isfinite(T) & np.isfinite(Tn)
        with np.errstate(invalid="ignore"):
            jump = both & (np.abs(T - Tn) > np.maximum(0.2, 0.05 * np.minimum(T, Tn)))
        cand = np.nonzero(jump.ravel())[0]
        n_mix = min(n_out // 2, cand.size)
        parts_p, parts_i = [], []
        if n_mix > 0:
            k = rng.choice(cand, n_mix, replace=cand.size < n_mix)
            kn = (k // n_az) * n_az + (k % n_az + 1) % n_az
            d = d_s[k] + d_s[kn]
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            lo, hi = np.minimum(t[k], t[kn]), np.maximum(t[k], t[kn])
            rr = lo + rng.uniform(0.1, 0.9, n_mix) * (hi - lo)
            parts_p.append(d * rr[:, None])
            parts_i.append(0.5 * (inten[k] + inten[kn]) * rng.uniform(0.3, 0.8, n_mix))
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
        if parts_p:
            pts_out, inten_out = np.concatenate(parts_p), np.concatenate(parts_i)

    pts = np.concatenate([pts_in, pts_out])
    is_out = np.concatenate([np.zeros(len(pts_in), bool), np.ones(len(pts_out), bool)])
    sigma = np.concatenate([sig, np.zeros(len(pts_out))])
    inten_all = np.concatenate([inten_in, inten_out]).astype(np.float32)
    perm = rng.permutation(len(pts))
    pts_scan, world_from_scan, o_scan = _apply_frame(
        rng, world_from_sensor, pts[perm], random_frame, frame_translation
    )
    return SensorScan(
        pts_scan, world_from_scan, is_out[perm], sigma[perm], inten_all[perm], None, o_scan, "terrestrial"
    )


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


# =====================================================================================================
# Pose-graph problems
# =====================================================================================================


@dataclass
class SyntheticEdge:
    """One measured relative pose of a :class:`PoseGraphProblem`.

    Attributes
    ----------
    source, target:
        Node names.
    target_from_source:
        The measurement: the true relative pose with noise, or a random wrong pose for outliers.
    is_outlier:
        True for a wrong registration.
    true_target_from_source:
        The ground-truth relative pose.
    source_points, target_points:
        ``(K, 3)`` matched points in the source / target frames (None without correspondences):
        ``target_points ~ T @ source_points`` with ``T`` the true relative pose for inlier edges and the
        wrong measured pose for outlier edges, plus noise, except for the outlier correspondences.
    correspondence_is_outlier:
        ``(K,)`` bool flags of the outlier correspondences (None without correspondences).
    """

    source: str
    target: str
    target_from_source: np.ndarray
    is_outlier: bool
    true_target_from_source: np.ndarray
    source_points: np.ndarray | None = None
    target_points: np.ndarray | None = None
    correspondence_is_outlier: np.ndarray | None = None


@dataclass
class PoseGraphProblem:
    """A pose graph with known ground truth. Unpacks as ``gt_world_from_scan, edges``."""

    gt_world_from_scan: dict[str, np.ndarray]
    edges: list[SyntheticEdge]
    positions: np.ndarray

    @property
    def names(self) -> list[str]:
        return list(self.gt_world_from_scan)

    def __iter__(self) -> Iterator[Any]:
        return iter((self.gt_world_from_scan, self.edges))

    def to_pose_graph(self) -> Any:
        """An :class:`engine.core.graph.PoseGraph` with identity poses and the edges (``method="synthetic"``)."""
        from engine.core.graph import Edge, PoseGraph

        g = PoseGraph(self.names)
        for e in self.edges:
            g.add_edge(
                Edge(
                    e.source,
                    e.target,
                    e.target_from_source,
                    method="synthetic",
                    source_points=e.source_points if e.source_points is not None else np.zeros((0, 3)),
                    target_points=e.target_points if e.target_points is not None else np.zeros((0, 3)),
                    metrics={"synthetic_outlier": bool(e.is_outlier)},
                )
            )
        return g


def _spanning_tree(pos: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random spanning tree preferring short edges: MST of a kNN graph with jittered lengths."""
    n = len(pos)
    k = min(n - 1, 10)
    tree = cKDTree(pos)
    d, j = tree.query(pos, k=k + 1)
    i = np.repeat(np.arange(n), k)
    jj = j[:, 1:].ravel()
    w = d[:, 1:].ravel() * rng.uniform(1.0, 2.0, i.size) + 1e-12
    G = coo_matrix((w, (i, jj)), shape=(n, n)).tocsr()
    G = G.maximum(G.T)
    T = minimum_spanning_tree(G).tocoo()
    edges = np.stack([T.row, T.col], 1)
    ncomp, labels = connected_components(T, directed=False)
    extra = []
    while ncomp > 1:  # join components (rare with k = 10): closest pair between component 0 and the rest
        a = np.nonzero(labels == labels[0])[0]
        b = np.nonzero(labels != labels[0])[0]
        dd, jb = cKDTree(pos[b]).query(pos[a], k=1)
        ia = int(np.argmin(dd))
        u, v = int(a[ia]), int(b[jb[ia]])
        extra.append((u, v))
        labels[labels == labels[v]] = labels[0]
        ncomp -= 1
    if extra:
        edges = np.concatenate([edges, np.asarray(extra)])
    return np.sort(edges, axis=1)


def make_pose_graph_problem(
    n_nodes: int,
    n_edges: int,
    rng: np.random.Generator | int | None,
    rot_noise_deg: float = 1.0,
    trans_noise: float = 0.02,
    outlier_fraction: float = 0.0,
    scene_size: float | Sequence[float] = 50.0,
    n_correspondences: int = 0,
    corr_noise: float = 0.01,
    corr_outlier_fraction: float = 0.0,
    *,
    upright: bool = False,
) -> PoseGraphProblem:
    """A pose-graph problem with known ground truth, for testing the global stages without point clouds.

    Nodes: positions uniform in a box of ``scene_size`` (a float ``s`` means ``s x s x 0.2 s``) and
    uniformly random rotations (yaw only with ``upright=True``). Edges: a random spanning tree over short
    edges (MST of the 10-nearest-neighbour graph with randomly jittered lengths) plus ``n_edges - (n_nodes -
    1)`` extra pairs sampled without replacement with probability ``exp(-(d / l)^2)`` (``l`` the typical
    distance to the ``2 n_edges / n_nodes``-th neighbour), so the graph is connected and prefers nearby
    nodes like a real scan graph. Each edge's direction is random.

    Measurements: inlier edges carry ``exp(w) R, t + e`` (``w ~ N(0, rot_noise_deg)`` per axis in
    radians, ``e ~ N(0, trans_noise)`` per axis) of the true ``target_from_source``. A fraction
    ``outlier_fraction`` of the edges (taken from the non-tree edges first, so the inlier edges keep the
    graph connected while possible) carries a random wrong pose (uniform rotation at least 30 degrees
    from the truth, translation displaced by 0.5-2 times the edge length).

    Correspondences (``n_correspondences > 0``): world points around the pair's midpoint (Gaussian, spread
    half the edge length, at least ``l / 4``) expressed in the source frame; ``target_points = T @
    source_points + N(0, corr_noise)`` with ``T`` the true relative pose for inlier edges and the stated
    wrong pose for outlier edges (as a wrong registration would produce); a fraction
    ``corr_outlier_fraction`` of them is replaced by random points in the box of the edge's target points.

    Returns
    -------
    PoseGraphProblem
        ``gt_world_from_scan`` (name -> 4x4), ``edges`` (list of :class:`SyntheticEdge`), ``positions``.
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(rng)
    n = int(n_nodes)
    max_edges = n * (n - 1) // 2
    if n < 2:
        raise ValueError("a pose graph problem needs at least 2 nodes")
    if not n - 1 <= n_edges <= max_edges:
        raise ValueError(f"n_edges must be in [{n - 1}, {max_edges}] for {n} nodes, got {n_edges}")
    size = np.asarray(scene_size, dtype=np.float64)
    size = np.array([size, size, 0.2 * size]) if size.ndim == 0 else size.reshape(3)
    pos = rng.uniform(0.0, 1.0, (n, 3)) * size
    if upright:
        yaw = rng.uniform(0, 2 * np.pi, n)
        R = so3_exp(np.stack([np.zeros(n), np.zeros(n), yaw], 1))
    else:
        q = rng.normal(size=(n, 4))
        R = quaternion_to_rotation(q / np.linalg.norm(q, axis=1, keepdims=True))
    names = [scan_name(i, n) for i in range(n)]

    tree_edges = _spanning_tree(pos, rng)
    m_extra = n_edges - len(tree_edges)
    kd = cKDTree(pos)
    deg = max(1, int(math.ceil(2 * n_edges / n)))
    kq = min(n - 1, deg)
    dk, _ = kd.query(pos, k=kq + 1)
    ell = float(np.median(dk[:, -1])) + 1e-12
    extra = np.zeros((0, 2), dtype=np.int64)
    if m_extra > 0:
        if max_edges <= 2_000_000:
            ii, jj = np.triu_indices(n, 1)
        else:
            kc = min(n - 1, 4 * deg)
            _, jn = kd.query(pos, k=kc + 1)
            ii = np.repeat(np.arange(n), kc)
            jj = jn[:, 1:].ravel()
            pairs = np.unique(np.sort(np.stack([ii, jj], 1), axis=1), axis=0)
            ii, jj = pairs[:, 0], pairs[:, 1]
        key_all = ii.astype(np.int64) * n + jj
        key_tree = tree_edges[:, 0].astype(np.int64) * n + tree_edges[:, 1]
        cand = ~np.isin(key_all, key_tree)
        ii, jj = ii[cand], jj[cand]
        if ii.size < m_extra:
            raise ValueError(f"cannot place {n_edges} edges among the candidate pairs of {n} nodes")
        d = np.linalg.norm(pos[ii] - pos[jj], axis=1)
        # Gumbel top-k: sampling without replacement with probability ~ exp(-(d / ell)^2)
        key = -((d / ell) ** 2) + rng.gumbel(size=d.size)
        pick = np.argpartition(-key, m_extra - 1)[:m_extra]
        extra = np.stack([ii[pick], jj[pick]], 1)
    pairs = np.concatenate([tree_edges, extra]).astype(np.int64)
    is_tree = np.concatenate([np.ones(len(tree_edges), bool), np.zeros(len(extra), bool)])
    E = len(pairs)
    flip = rng.random(E) < 0.5
    src = np.where(flip, pairs[:, 1], pairs[:, 0])
    tgt = np.where(flip, pairs[:, 0], pairs[:, 1])

    Rs, Rt = R[src], R[tgt]
    R_true = np.einsum("eji,ejk->eik", Rt, Rs)
    t_true = np.einsum("eji,ej->ei", Rt, pos[src] - pos[tgt])
    R_meas = np.einsum("eij,ejk->eik", so3_exp(rng.normal(0.0, math.radians(rot_noise_deg), (E, 3))), R_true)
    t_meas = t_true + rng.normal(0.0, trans_noise, (E, 3))

    n_out = int(round(outlier_fraction * E))
    is_out = np.zeros(E, bool)
    if n_out > 0:
        order = np.concatenate(
            [rng.permutation(np.nonzero(~is_tree)[0]), rng.permutation(np.nonzero(is_tree)[0])]
        )
        out_idx = order[:n_out]
        is_out[out_idx] = True
        q = rng.normal(size=(n_out, 4))
        Rw = quaternion_to_rotation(q / np.linalg.norm(q, axis=1, keepdims=True))
        for _ in range(100):  # keep wrong rotations at least 30 degrees from the truth
            dR = np.einsum("eji,ejk->eik", R_true[out_idx], Rw)
            bad = np.linalg.norm(so3_log(dR), axis=1) < math.radians(30.0)
            if not bad.any():
                break
            q = rng.normal(size=(int(bad.sum()), 4))
            Rw[bad] = quaternion_to_rotation(q / np.linalg.norm(q, axis=1, keepdims=True))
        L = np.linalg.norm(t_true[out_idx], axis=1)
        dirs = rng.normal(size=(n_out, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        R_meas[out_idx] = Rw
        t_meas[out_idx] = (
            t_true[out_idx] + dirs * (np.maximum(L, ell) * rng.uniform(0.5, 2.0, n_out))[:, None]
        )

    src_pts = tgt_pts = corr_out = None
    K = int(n_correspondences)
    if K > 0:
        mid = 0.5 * (pos[src] + pos[tgt])
        spread = np.maximum(0.5 * np.linalg.norm(pos[src] - pos[tgt], axis=1), 0.25 * ell)
        X = mid[:, None, :] + spread[:, None, None] * rng.normal(size=(E, K, 3))
        src_pts = np.einsum("eji,ekj->eki", Rs, X - pos[src][:, None, :])
        R_use = np.where(is_out[:, None, None], R_meas, R_true)
        t_use = np.where(is_out[:, None], t_meas, t_true)
        tgt_pts = np.einsum("eij,ekj->eki", R_use, src_pts) + t_use[:, None, :]
        tgt_pts += rng.normal(0.0, corr_noise, tgt_pts.shape)
        corr_out = rng.random((E, K)) < corr_outlier_fraction
        if corr_out.any():
            lo, hi = tgt_pts.min(axis=1), tgt_pts.max(axis=1)
            rnd = lo[:, None, :] + rng.random((E, K, 3)) * (hi - lo)[:, None, :]
            tgt_pts = np.where(corr_out[..., None], rnd, tgt_pts)

    T_true = np.zeros((E, 4, 4))
    T_true[:, :3, :3], T_true[:, :3, 3], T_true[:, 3, 3] = R_true, t_true, 1.0
    T_meas = np.zeros((E, 4, 4))
    T_meas[:, :3, :3], T_meas[:, :3, 3], T_meas[:, 3, 3] = R_meas, t_meas, 1.0
    edges = [
        SyntheticEdge(
            names[src[e]],
            names[tgt[e]],
            T_meas[e],
            bool(is_out[e]),
            T_true[e],
            None if src_pts is None else src_pts[e],
            None if tgt_pts is None else tgt_pts[e],
            None if corr_out is None else corr_out[e],
        )
        for e in range(E)
    ]
    gt = {}
    for i, nm in enumerate(names):
        gt[nm] = make_transform(R[i], pos[i])
    log.debug(
        "pose graph problem: %d nodes, %d edges (%d outliers), %.2f s", n, E, n_out, time.perf_counter() - t0
    )
    return PoseGraphProblem(gt, edges, pos)
