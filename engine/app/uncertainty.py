"""How much to trust each pose: per-scan covariance from the pose graph, and the misclosure of its loops.

**Pose covariance.** Each used edge ``s -> t`` measures ``Z = target_from_source`` from its correspondences
``(p_k, q_k)`` (source and target frames). Its information, for a perturbation ``Z' = Exp(d) Z`` in the target
frame (``d = (w, v)``: rotation, translation), is

    L_e = sum_k J_k^T J_k / sigma_e^2,    J_k = n_k^T [-[Z p_k]_x, I]   (point-to-plane, normals n_k of the target)
                                          J_k =       [-[Z p_k]_x, I]   (point-to-point, without normals)

with the noise ``sigma_e`` estimated from the edge's own residuals (``sum r_k^2 / (dof)``). A shared plane gives
no information along the plane: an edge that can slide along a corridor is uncertain along it. With world-frame
perturbations of the poses, ``T_i' = Exp(x_i) T_i``, the edge residual is ``Ad(T_t^-1) (x_s - x_t)``. The
covariance propagated is that of the solution the global stages compute, in two stages: the rotations alone
from each edge's rotation information, then the positions with the rotations fixed (:func:`pose_covariances`);
a joint least-squares fit would be more precise, as the loops' translations also say something about the
rotations, but it is not what the poses are. The reference scan is the gauge. Positions are reported at the
scan's anchor (the centroid of its points), not at its frame origin, which may lie far from the data.

The correspondences of an edge are treated as independent. On real scans neighbouring residuals correlate, so
the sigmas are a lower bound there; on synthetic graphs with independent noise they match the errors of the
global solution (``tests/test_uncertainty.py``).

**Loops.** A cycle basis of the used edges (fundamental cycles of a spanning tree, or a minimum cycle basis for
small graphs); each cycle's misclosure is the composition of its edges' measured transforms, which is the
identity for consistent edges: its rotation angle, and the displacement it gives the first scan's anchor.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from engine.core.geometry import invert, rotation_angle
from engine.core.graph import EdgeKey

log = logging.getLogger(__name__)

#: a 3-D Gaussian error lies within this many sigmas along its ellipsoid's axes with 95 % probability
#: (sqrt of the chi-square quantile with 3 degrees of freedom)
CHI3_95 = math.sqrt(7.814727903251178)


def _skew(v: np.ndarray) -> np.ndarray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def adjoint(T: np.ndarray) -> np.ndarray:
    """The 6x6 adjoint of a rigid transform for twists ordered (rotation, translation)."""
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = _skew(t) @ R
    return A


@dataclass
class EdgeInformation:
    """The information of one edge's measurement, in its target frame."""

    information: np.ndarray  # (6, 6)
    sigma: float  # the residual noise estimated from its correspondences
    correspondences: int
    model: str  # "point-to-plane" or "point-to-point"


def edge_information(source_points: np.ndarray, target_points: np.ndarray, target_from_source: np.ndarray,
                     target_normals: np.ndarray | None = None, sigma_floor: float = 1e-9) -> EdgeInformation | None:
    """The information of ``target_from_source`` from its correspondences (see the module docstring); None with
    fewer than 7 correspondences."""
    n = len(source_points)
    if n < 7:
        return None
    zp = source_points @ target_from_source[:3, :3].T + target_from_source[:3, 3]
    r = zp - target_points
    if target_normals is not None:
        nrm = target_normals / np.maximum(np.linalg.norm(target_normals, axis=1, keepdims=True), 1e-12)
        rho = np.einsum("ij,ij->i", r, nrm)
        J = np.hstack([np.cross(zp, nrm), nrm])  # n^T [-[zp]_x, I] = [(zp x n)^T, n^T]
        sigma2 = float(rho @ rho) / max(1, n - 6)
        model = "point-to-plane"
        JtJ = J.T @ J
    else:
        sigma2 = float((r * r).sum()) / max(1, 3 * n - 6)
        model = "point-to-point"
        JtJ = np.zeros((6, 6))
        S = np.einsum("ki,kj->ij", zp, zp)
        s = zp.sum(axis=0)
        # sum_k [-[p]x, I]^T [-[p]x, I] = [[sum [p]x^T [p]x, -sum [p]x^T], [-sum [p]x, n I]]
        JtJ[:3, :3] = np.trace(S) * np.eye(3) - S
        JtJ[:3, 3:] = _skew(s)
        JtJ[3:, :3] = _skew(s).T
        JtJ[3:, 3:] = n * np.eye(3)
    sigma = max(math.sqrt(max(sigma2, 0.0)), sigma_floor)
    return EdgeInformation(JtJ / sigma**2, sigma, n, model)


@dataclass
class PoseUncertainty:
    """A scan's pose uncertainty (1 sigma and the 95 % ellipsoid's largest semi-axis)."""

    rotation_sigma_deg: float
    position_sigma: float  # largest semi-axis of the 1-sigma position ellipsoid at the anchor, scan units
    rotation_95_deg: float
    position_95: float
    #: the 1-sigma position ellipsoid at the anchor: its semi-axes (largest first) and their directions (columns)
    position_axes: list[float] = field(default_factory=list)
    position_directions: list[list[float]] = field(default_factory=list)
    anchor: list[float] = field(default_factory=list)
    reference: bool = False
    #: the 6x6 world-frame covariance (rotation in radians, translation; ``T' = Exp(x) T``) the sigmas come from
    covariance: list[list[float]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "rotation_sigma_deg": self.rotation_sigma_deg, "position_sigma": self.position_sigma,
            "rotation_95_deg": self.rotation_95_deg, "position_95": self.position_95,
            "position_axes": self.position_axes, "position_directions": self.position_directions,
            "anchor": self.anchor, "reference": self.reference, "covariance": self.covariance,
        }

    def ellipsoid_at(self, point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The 1-sigma position ellipsoid of the world point ``point`` carried by this scan (for example its
        origin, the scanner's position): semi-axes (largest first) and their directions (columns)."""
        if not self.covariance:
            return np.zeros(3), np.eye(3)
        return position_ellipsoid(np.asarray(self.covariance, dtype=np.float64), np.asarray(point, dtype=np.float64))


def _ridge(X: np.ndarray) -> float:
    """A ridge of 1e-12 of the largest diagonal entry: a vague prior that keeps inverses finite."""
    return 1e-12 * (float(np.abs(np.diag(X)).max(initial=0.0)) or 1.0)


def _inverse(X: np.ndarray) -> np.ndarray:
    """The inverse of a symmetric positive semi-definite matrix with its :func:`_ridge`: a direction that nothing
    constrains keeps a huge, finite variance (the honest answer)."""
    res: np.ndarray = np.linalg.inv(X + _ridge(X) * np.eye(len(X)))
    return res


def pose_covariances(names: Sequence[str], reference: str, poses: Mapping[str, np.ndarray],
                     edges: Sequence[tuple[str, str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The 6x6 world-frame covariance (rotation, translation of ``T' = Exp(x) T``) of every scan's pose, with the
    reference scan fixed, from ``edges`` = (source, target, information in the target frame), for the solution
    the global stages compute: first the rotations alone, from each edge's rotation information (its 6x6
    information's Schur complement on the rotation), then the positions with those rotations fixed. This
    two-stage solution does not use what the translations of the loops say about the rotations, so it is less
    precise than a joint least-squares fit: its covariance, not the joint one, is what the poses have.

    To first order each edge's measurement error is ``d_e ~ N(0, L_e^-1)`` on the residual ``A_e (x_s - x_t)``,
    ``A_e = Ad(T_t^-1)``; both stages are linear in the ``d_e``, and the covariance is ``K Q K^T`` with ``Q`` the
    covariance of the stages' right-hand sides."""
    free = [n for n in names if n != reference]
    idx = {n: i for i, n in enumerate(free)}
    m = len(free)
    out = {reference: np.zeros((6, 6))}
    if m == 0:
        return out
    H1 = np.zeros((3 * m, 3 * m))  # rotation stage
    H = np.zeros((6 * m, 6 * m))  # joint normal matrix: its (nu, nu) and (nu, omega) blocks for the position stage
    Q = np.zeros((6 * m, 6 * m))  # covariance of the right-hand sides (rotation stage; position stage)
    for s, t, L in edges:
        A = adjoint(invert(poses[t]))
        W = A.T @ L @ A
        # an edge's degenerate directions (a shared plane) get a tiny ridge: their variance comes out huge
        Cd = _inverse(L)
        M = _inverse(Cd[:3, :3])  # the rotation part's information: the Schur complement of L on it
        Rt = A[:3, :3].T  # the rotation rows of A act on the rotations only: R_t^T (w_s - w_t)
        # each end's rows of the two right-hand sides, as maps of d_e: the rotation stage reads d_e's rotation
        # part (covariance M^-1) with weight M; the position stage the position rows of A^T L d_e
        rot_map = Rt @ M @ np.hstack([np.eye(3), np.zeros((3, 3))])
        nu_map = (A.T @ L)[3:]
        ends = [(idx[n], sign) for n, sign in ((s, 1.0), (t, -1.0)) if n in idx]
        for ia, sa in ends:
            ra, va = sa * rot_map, sa * nu_map
            for ib, sb in ends:
                rb, vb = sb * rot_map, sb * nu_map
                H1[3 * ia:3 * ia + 3, 3 * ib:3 * ib + 3] += sa * sb * (Rt @ M @ Rt.T)
                H[6 * ia:6 * ia + 6, 6 * ib:6 * ib + 6] += sa * sb * W
                a_w, a_v = slice(3 * ia, 3 * ia + 3), slice(3 * m + 3 * ia, 3 * m + 3 * ia + 3)
                b_w, b_v = slice(3 * ib, 3 * ib + 3), slice(3 * m + 3 * ib, 3 * m + 3 * ib + 3)
                Q[a_w, b_w] += ra @ Cd @ rb.T
                Q[a_v, b_w] += va @ Cd @ rb.T
                Q[a_w, b_v] += ra @ Cd @ vb.T
                Q[a_v, b_v] += va @ Cd @ vb.T
    rot = np.r_[[6 * i + k for i in range(m) for k in range(3)]]
    nu = rot + 3
    Hvv, Hvw = H[np.ix_(nu, nu)], H[np.ix_(nu, rot)]
    H1i, Hvvi = _inverse(H1), _inverse(Hvv)
    # the ridges are vague priors: their variance enters too, so that a direction no edge constrains (a survey
    # along one corridor) comes out with a huge sigma rather than none
    Q[:3 * m, :3 * m] += _ridge(H1) * np.eye(3 * m)
    Q[3 * m:, 3 * m:] += _ridge(Hvv) * np.eye(3 * m)
    K = np.zeros((6 * m, 6 * m))  # (w; nu) = K (rhs_rotation; rhs_position)
    K[:3 * m, :3 * m] = H1i
    K[3 * m:, :3 * m] = -Hvvi @ Hvw @ H1i
    K[3 * m:, 3 * m:] = Hvvi
    C = K @ Q @ K.T
    for n, i in idx.items():
        sel = np.r_[3 * i:3 * i + 3, 3 * m + 3 * i:3 * m + 3 * i + 3]
        out[n] = C[np.ix_(sel, sel)]
    return out


def variance_factor(names: Sequence[str], reference: str, poses: Mapping[str, np.ndarray],
                    edges: Sequence[tuple[str, str, np.ndarray, np.ndarray]]) -> tuple[float | None, int]:
    """The a posteriori variance factor of the pose graph (the reference variance of a network adjustment):
    ``min_x sum_e r_e^T L_e r_e / dof`` with ``r_e = Ad(T_t^-1) (x_s - x_t) + d_e``, ``d_e`` each edge's
    disagreement with the final poses (``T_t^-1 T_s = Exp(d_e) Z_e``, target frame), the minimum taken over the
    pose corrections ``x`` (one linear least-squares step from the final poses, so that an estimator that is
    not the least-squares optimum does not inflate it), and ``dof = 6 E - 6 (N - 1)``. About 1 when the edges'
    information describes their errors; above 1 when the edges err more than their correspondences say
    (correlated residuals, a biased fit). ``edges`` = (source, target, target_from_source, information).
    Returns (factor or None when there is no redundancy, dof)."""
    from engine.core.geometry import so3_log

    dof = 6 * len(edges) - 6 * (len(names) - 1)
    if dof <= 0:
        return None, dof
    idx = {n: i for i, n in enumerate(n for n in names if n != reference)}
    m = len(idx)
    H = np.zeros((6 * m, 6 * m))
    b = np.zeros(6 * m)
    chi2 = 0.0
    for s, t, Z, L in edges:
        E = invert(poses[t]) @ poses[s] @ invert(Z)
        d = np.r_[so3_log(E[:3, :3]), E[:3, 3]]
        chi2 += float(d @ L @ d)
        A = adjoint(invert(poses[t]))
        W, g = A.T @ L @ A, A.T @ L @ d
        ends = [(idx[n], sign) for n, sign in ((s, 1.0), (t, -1.0)) if n in idx]
        for ia, sa in ends:
            b[6 * ia:6 * ia + 6] += sa * g
            for ib, sb in ends:
                H[6 * ia:6 * ia + 6, 6 * ib:6 * ib + 6] += sa * sb * W
    chi2_min = chi2 - float(b @ _inverse(H) @ b) if m else chi2
    return max(chi2_min, 0.0) / dof, dof


def position_ellipsoid(cov: np.ndarray, point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 1-sigma ellipsoid of the world point ``point`` moved by a pose with the 6x6 world-frame covariance
    ``cov``: its semi-axes (largest first) and their directions (columns)."""
    J = np.hstack([-_skew(point), np.eye(3)])  # d(point) = w x point + v
    Sp = J @ cov @ J.T
    wp, V = np.linalg.eigh(0.5 * (Sp + Sp.T))
    order = np.argsort(wp)[::-1]
    return np.sqrt(np.maximum(wp[order], 0.0)), V[:, order]


def describe_pose(cov: np.ndarray, anchor: np.ndarray, reference: bool = False) -> PoseUncertainty:
    """Rotation and position sigmas (at ``anchor``, world coordinates) of a 6x6 pose covariance."""
    Sw = cov[:3, :3]
    wr = np.linalg.eigvalsh(0.5 * (Sw + Sw.T))
    axes, V = position_ellipsoid(cov, anchor)
    rot = math.degrees(math.sqrt(max(float(wr[-1]), 0.0)))
    return PoseUncertainty(rot, float(axes[0]), CHI3_95 * rot, CHI3_95 * float(axes[0]), axes.tolist(),
                           V.tolist(), anchor.tolist(), reference, np.asarray(cov, dtype=np.float64).tolist())


@dataclass
class Loop:
    """A cycle of used edges and how far the composition of their transforms is from the identity."""

    scans: list[str]
    edges: list[EdgeKey]
    rotation_deg: float
    translation: float  # displacement of the first scan's anchor

    def to_dict(self) -> dict[str, Any]:
        return {"scans": self.scans, "edges": [list(k) for k in self.edges], "rotation_deg": self.rotation_deg,
                "translation": self.translation}


def loop_misclosures(edges: Mapping[EdgeKey, np.ndarray], anchors: Mapping[str, np.ndarray],
                     root: str | None = None, minimum_basis_below: int = 400) -> list[Loop]:
    """The misclosure of every cycle of a cycle basis of ``edges`` (``(source, target) -> target_from_source``),
    worst first (by rotation, then translation). ``anchors``: each scan's anchor in its own frame."""
    import networkx as nx

    G = nx.Graph()
    for s, t in edges:
        G.add_edge(s, t)
    if G.number_of_edges() == 0:
        return []
    cycles = (nx.minimum_cycle_basis(G) if G.number_of_edges() < minimum_basis_below
              else nx.cycle_basis(G, root=root if root in G else None))
    loops = []
    for cyc in cycles:
        order = _cycle_order(G.subgraph(cyc), list(cyc))
        T = np.eye(4)  # maps order[0]'s frame into itself, round the loop
        keys = []
        for a, b in zip(order, order[1:] + order[:1], strict=True):
            if (a, b) in edges:  # b_from_a is the edge a -> b's target_from_source
                b_from_a = edges[(a, b)]
                keys.append((a, b))
            else:
                b_from_a = invert(edges[(b, a)])
                keys.append((b, a))
            T = b_from_a @ T
        c = np.asarray(anchors.get(order[0], np.zeros(3)), dtype=np.float64)
        disp = float(np.linalg.norm(T[:3, :3] @ c + T[:3, 3] - c))
        loops.append(Loop(order, keys, float(np.degrees(rotation_angle(T[:3, :3]))), disp))
    loops.sort(key=lambda lp: (-lp.rotation_deg, -lp.translation))
    return loops


def _cycle_order(sub: Any, nodes: list[str]) -> list[str]:
    """The nodes of a simple cycle in walking order, from the smallest name."""
    start = min(nodes)
    order, prev = [start], None
    while True:
        nxt = sorted(n for n in sub.neighbors(order[-1]) if n != prev and (n not in order or
                                                                         (n == start and len(order) > 2)))
        if not nxt or nxt[0] == start:
            break
        prev = order[-1]
        order.append(nxt[0])
        if len(order) > len(nodes):
            break
    return order


__all__ = ["variance_factor", "CHI3_95", "EdgeInformation", "Loop", "PoseUncertainty", "adjoint", "describe_pose", "edge_information",
           "loop_misclosures", "pose_covariances", "position_ellipsoid"]
