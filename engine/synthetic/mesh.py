"""Scene meshes (:class:`SceneMesh`) and the primitives, materials and footprint checks the scenes are built
from, plus the kinds of dataset, sensor and overlap (shared by the other modules)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from engine.core.geometry import (
    make_transform,
    quaternion_to_rotation,
)
from engine.core.o3dutil import open3d

o3d = open3d()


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


