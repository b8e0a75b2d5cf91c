"""Levelled setups: terrestrial scanners with a dual-axis compensator measure with their z axis along gravity,
so between two levelled setups only the heading (a rotation about z) and the translation are unknown.

This module says whether a survey is levelled and gives the 4-DoF tools the matcher uses:

* **Evidence per scan.** (a) The file: a scan's pose prior (E57 pose, PTX registration) whose z axis is
  vertical says it is levelled; one tilted beyond the tolerance says it is not; an identity or no pose says
  nothing. (b) The data (:func:`estimate_up`): the walls, poles and facades of a scan seen from its sensor
  are vertical, so the up axis is the direction their normals are perpendicular to; ground seen below the
  sensor, facing it, tells up from the horizontal axes (an RGB-D frame's z looks forward, and nothing lies
  below its sensor along it).
* **The decision** (:func:`decide_levelled`): ``on`` refuses any scan whose evidence puts it more than the
  tolerance off level, naming it; ``auto`` is on when every scan's file or data says levelled, and otherwise
  falls back to 6 DoF, saying which scan and why; ``off`` never.
* **4-DoF estimation**: :func:`kabsch_yaw` (weighted least-squares heading and translation),
  :func:`nearest_yaw` (the closest rotation about z) and :func:`point_to_plane_icp_yaw`.

The data tolerance :data:`LEVEL_TOLERANCE_DEG` is measured (``bench/bench_levelled.py --measure-up``) on 30
levelled synthetic setups, 18 on six sites and 12 in six rooms, with scanner noise and outliers, read as the
pipeline reads them (:func:`engine.matching.preprocess.up_of_scan`: at a quarter of the fine voxel): the
estimate's error there is at most :data:`MEASURED_UP_ERROR_DEG` (median 0.02°); on the 10 M-point setups of
``bench/bench_tls.py`` up to 0.14°. The tolerance is about three times the first, twice the second. The data can thus check level to about a third of a degree; a compensator levels to arcseconds,
so a scanner's own levelled pose (its file) is the better evidence.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from engine.core.errors import ConfigError
from engine.core.geometry import weighted_centroids

log = logging.getLogger(__name__)

#: largest error of the up estimate on the levelled synthetic setups of bench_levelled --measure-up (0.106°)
MEASURED_UP_ERROR_DEG = 0.11
#: a scan whose up axis (file or data) is further than this from its z axis is not levelled (degrees)
LEVEL_TOLERANCE_DEG = 0.35
#: normals within this angle of horizontal count as walls, within this of vertical as ground (degrees)
_WALL_DEG = 20.0
_GROUND_DEG = 25.0


def nearest_yaw(R: np.ndarray) -> np.ndarray:
    """The rotation about z closest to ``R`` (batched over leading axes)."""
    yaw = np.arctan2(R[..., 1, 0] - R[..., 0, 1], R[..., 0, 0] + R[..., 1, 1])
    return rot_z(yaw)


def rot_z(yaw: np.ndarray | float) -> np.ndarray:
    y = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(y), np.sin(y)
    R = np.zeros(y.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def tilt_deg(R: np.ndarray) -> float:
    """How far ``R`` turns the z axis away from z (degrees): 0 for a rotation about z."""
    return float(np.degrees(np.arccos(np.clip(R[2, 2], -1.0, 1.0))))


def kabsch_yaw(A: np.ndarray, B: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares ``Rz(yaw) A + t ~ B`` (heading and translation only), batched over leading axes
    (``(..., k, 3)``), as :func:`engine.matching.classical.kabsch` is for six degrees of freedom."""
    w, ca, cb = weighted_centroids(A, B, w)
    a, b = A - ca[..., None, :], B - cb[..., None, :]
    sxx = (w * (a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1])).sum(axis=-1)
    sxy = (w * (a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0])).sum(axis=-1)
    R = rot_z(np.arctan2(sxy, sxx))
    t = cb - np.einsum("...ij,...j->...i", R, ca)
    return R, t


def point_to_plane_icp_yaw(source_pts: np.ndarray, target_pts: np.ndarray, target_normals: np.ndarray,
                           init: np.ndarray, max_dist: float, iterations: int, robust: bool = False,
                           tree: Any = None, source_normals: np.ndarray | None = None) -> np.ndarray:
    """Point-to-plane ICP over heading and translation (Gauss-Newton; ``robust``: a Tukey kernel at half the
    distance threshold), from ``init`` levelled first (:func:`nearest_yaw`). The heading turns about the
    moved source's centroid, so clouds far from their frame's origin are as well conditioned as near it.
    ``tree``: a KD-tree over ``target_pts`` (built when not given). ``source_normals``: the symmetric objective,
    along the sum of both clouds' normals (plane-to-plane, less biased where the scans sample a surface
    differently; the levelled matcher's polish)."""
    from scipy.spatial import cKDTree

    T = np.asarray(init, dtype=np.float64).copy()
    T[:3, :3] = nearest_yaw(T[:3, :3])
    if len(source_pts) < 6 or len(target_pts) < 6:
        return T
    tree = cKDTree(target_pts) if tree is None else tree
    k = 0.5 * max_dist
    prev = math.inf
    for _ in range(max(1, iterations)):
        p = source_pts @ T[:3, :3].T + T[:3, 3]
        d, j = tree.query(p, distance_upper_bound=max_dist)
        ok = d < max_dist
        if ok.sum() < 6:
            break
        p, q, n = p[ok], target_pts[j[ok]], target_normals[j[ok]]
        if source_normals is not None:
            ns = source_normals[ok] @ T[:3, :3].T
            ns *= np.where((ns * n).sum(axis=1) < 0, -1.0, 1.0)[:, None]
            n = n + ns
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        c = p.mean(axis=0)
        a = p - c
        r = ((p - q) * n).sum(axis=1)
        J = np.stack([n[:, 1] * a[:, 0] - n[:, 0] * a[:, 1], n[:, 0], n[:, 1], n[:, 2]], axis=1)
        wt = np.where(np.abs(r) < k, (1.0 - (r / k) ** 2) ** 2, 0.0) if robust else np.ones(len(r))
        H = (J * wt[:, None]).T @ J
        g = (J * wt[:, None]).T @ r
        H[np.diag_indices(4)] += 1e-12 * (np.trace(H) + 1e-300)
        try:
            delta = -np.linalg.solve(H, g)
        except np.linalg.LinAlgError:
            break
        Rz = rot_z(float(delta[0]))
        T_step = np.eye(4)
        T_step[:3, :3] = Rz
        T_step[:3, 3] = c - Rz @ c + delta[1:]
        T = T_step @ T
        rmse = float(np.sqrt(np.mean(wt * r**2)))
        if abs(delta[0]) < 1e-9 and np.linalg.norm(delta[1:]) < 1e-9 * max_dist or abs(prev - rmse) <= 1e-6 * rmse:
            break
        prev = rmse
    T[:3, :3] = nearest_yaw(T[:3, :3])  # no drift off level from rounding
    return T


@dataclass
class UpEstimate:
    """A scan's up axis from its data (scan frame), and how far it is from the scan's z axis."""

    up: np.ndarray | None
    deviation_deg: float | None
    walls: int
    ground: int
    why: str


def estimate_up(points: np.ndarray, normals: np.ndarray, sensor_origin: np.ndarray, range_image: bool,
                min_points: int = 100) -> UpEstimate:
    """The up axis of a scan seen from ``sensor_origin``, from its oriented normals (see the module
    docstring); ``up`` is None when the data cannot tell (not a range image, too few walls or no ground
    below the sensor)."""
    if not range_image:
        return UpEstimate(None, None, 0, 0, "not a range image from its sensor (no viewpoint to tell up by)")
    n = np.asarray(normals, dtype=np.float64)
    rel = np.asarray(points, dtype=np.float64) - sensor_origin
    ground = (n[:, 2] > math.cos(math.radians(_GROUND_DEG))) & (rel[:, 2] < 0)
    n_ground = int(ground.sum())
    if n_ground < max(min_points, 0.02 * len(n)):
        return UpEstimate(None, None, 0, n_ground, f"{n_ground} ground points below the sensor facing it "
                                                   "(too few to tell up)")
    up = np.array([0.0, 0.0, 1.0])
    walls = 0
    for cone in (_WALL_DEG, 0.5 * _WALL_DEG, 0.25 * _WALL_DEG):  # walls relative to the current up, narrowing
        sel = np.abs(n @ up) < math.sin(math.radians(cone))
        walls = int(sel.sum())
        if walls < min_points:
            return UpEstimate(None, None, walls, n_ground, f"{walls} wall points (too few to tell up)")
        S = n[sel].T @ n[sel]
        w, V = np.linalg.eigh(S)
        if w[0] > 0.2 * w[1]:  # walls facing one way only leave up free about them
            return UpEstimate(None, None, walls, n_ground, "the vertical surfaces face one way only")
        cand = V[:, 0] * (1.0 if V[2, 0] >= 0 else -1.0)
        up = cand
    dev = float(np.degrees(np.arccos(np.clip(up[2], -1.0, 1.0))))
    return UpEstimate(up, dev, walls, n_ground, f"up {dev:.3f}° from z ({walls} wall and {n_ground} ground points)")


@dataclass
class LevelDecision:
    """Whether the alignment is levelled (4 DoF), and why; per scan, the evidence."""

    levelled: bool
    why: str
    evidence: dict[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"levelled": self.levelled, "why": self.why, "evidence": dict(self.evidence)}


def _file_tilt(prior: np.ndarray | None) -> float | None:
    """The tilt a scan's pose prior gives it (None: no pose, or the identity, which says nothing)."""
    if prior is None or np.allclose(prior, np.eye(4), atol=1e-12):
        return None
    return tilt_deg(np.asarray(prior, dtype=np.float64)[:3, :3])


def decide_levelled(mode: str, names: Sequence[str], priors: Mapping[str, np.ndarray | None],
                    ups: Mapping[str, UpEstimate], tolerance_deg: float = LEVEL_TOLERANCE_DEG) -> LevelDecision:
    """The decision for ``mode`` (``"auto"``, ``"on"``, ``"off"``) from each scan's pose prior and up estimate.
    ``on`` raises ``ConfigError`` naming every scan that its file or its data puts off level."""
    if mode == "off":
        return LevelDecision(False, "off (config)")
    evidence: dict[str, str] = {}
    off: list[str] = []
    unknown: list[str] = []
    for n in names:
        ft = _file_tilt(priors.get(n))
        u = ups.get(n)
        if ft is not None and ft > tolerance_deg:
            off.append(n)
            evidence[n] = f"its pose is tilted {ft:.3f}° (tolerance {tolerance_deg:g}°)"
        elif u is not None and u.deviation_deg is not None and u.deviation_deg > tolerance_deg:
            off.append(n)
            evidence[n] = f"its data put up {u.deviation_deg:.3f}° from its z axis (tolerance {tolerance_deg:g}°)"
        elif ft is not None:
            evidence[n] = f"levelled by its pose (tilt {ft:.4f}°)"
        elif u is not None and u.deviation_deg is not None:
            evidence[n] = f"levelled by its data ({u.why})"
        else:
            unknown.append(n)
            evidence[n] = f"cannot tell: no pose and {u.why if u is not None else 'no data'}"
    if mode == "on":
        if off:
            err = ConfigError("levelled: on, but " + "; ".join(f"{n}: {evidence[n]}" for n in off))
            err.hint = ("Level those scans (the scanner's compensator), leave them out, or set levelled: auto "
                        "(6 DoF when a scan is not levelled).")
            raise err
        return LevelDecision(True, "on (config)" + (f"; {len(unknown)} scans could not be checked" if unknown else ""),
                             evidence)
    if off:
        return LevelDecision(False, f"auto: 6 DoF, {off[0]} is not levelled ({evidence[off[0]]})"
                             + (f" and {len(off) - 1} more" if len(off) > 1 else ""), evidence)
    if unknown:
        return LevelDecision(False, f"auto: 6 DoF, {unknown[0]} cannot be checked ({evidence[unknown[0]]})"
                             + (f" and {len(unknown) - 1} more" if len(unknown) > 1 else ""), evidence)
    return LevelDecision(True, f"auto: all {len(names)} scans levelled (tolerance {tolerance_deg:g}°)", evidence)


__all__ = ["LEVEL_TOLERANCE_DEG", "MEASURED_UP_ERROR_DEG", "LevelDecision", "UpEstimate", "decide_levelled",
           "estimate_up", "kabsch_yaw", "nearest_yaw", "point_to_plane_icp_yaw", "rot_z", "tilt_deg"]
