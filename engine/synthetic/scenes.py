"""The three scene kinds as triangle meshes: a furnished room (:func:`make_room_scene`), an object-scale
closed surface (:func:`make_object_scene`) and an outdoor construction site (:func:`make_site_scene`)."""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np

from engine.synthetic.mesh import (
    SceneMesh,
    _box,
    _footprint_free,
    _frustum,
    _heightfield,
    _material,
    _MeshBuilder,
    _Part,
    _part,
    _quad,
    _rot_z,
    _rot_z_to,
    _sphere,
    _uv_sphere,
)

log = logging.getLogger(__name__)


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


