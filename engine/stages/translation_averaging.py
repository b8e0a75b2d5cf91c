"""Stage 5: global positions from the edges' world-frame displacements and the global rotations.

Each enabled edge ``s -> t`` gives a displacement ``d_e ~ t_s - t_t`` between the two scan origins in the
world frame: the re-estimated one from translation re-estimation, or, when that stage is skipped,
``R_t @ t_ts`` from the edge's own transform with the global rotation ``R_t``. Positions minimise

    F(t) = sum_e  w_e * rho(||t_s - t_t - d_e||)

with the truncated soft-L1 loss ``rho(r) = min(2 s^2 (sqrt(1 + r^2/s^2) - 1), rho(tau))``, by
Levenberg-Marquardt. With ``information`` (``translation_averaging.information: correspondences``) the length
of each residual is measured in the metric ``Omega_e`` of its edge's translation information (the
point-to-plane information ``sum n n^T`` of its correspondences, rotated into the world and scaled to a
largest eigenvalue of 1, its eigenvalues floored): an edge whose overlap is a wall, a floor or a corridor pins
its displacement across them and leaves it free along them, so a pair slid along a corridor neither pulls
the positions nor gets truncated for it; the normal equations are then 3x3 blocks per scan. The solver is our own sparse LM rather than ``scipy.optimize.least_squares`` or gtsam:
the residuals are linear in the positions with one scalar robust weight per edge, so the normal equations
are a weighted graph Laplacian shared by the x, y and z coordinates -- one sparse LU factorisation per
iteration solves all three, which keeps 10,000 edges well under a second. scipy's ``lm`` method has no robust
losses or sparse Jacobians, its ``trf`` method cannot truncate a loss, and gtsam has no soft-L1 kernel
except through slow Python callbacks.

The problem without truncation is convex, so it is solved first from the spanning-tree positions (its
optimum does not depend on the start); the truncated loss then refines from there, so edges whose residual
stays beyond ``tau`` stop pulling. The reference scan's position is fixed (gauge).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from engine.core.config import TranslationAveragingConfig
from engine.core.graph import EdgeKey
from engine.core.progress import NullProgress, Progress
from engine.stages.base import StageResult, timed

log = logging.getLogger(__name__)

NAME = "translation_averaging"


@dataclass
class PositionInputs:
    names: list[str]
    #: edges as (source, target, d = t_source - t_target in the world frame)
    edges: list[tuple[str, str, np.ndarray]]
    initial: dict[str, np.ndarray]  # (3,) positions
    reference: str
    scale: float  # soft-L1 scale s (scan units)
    truncation: float  # tau
    prior_weights: list[float] | None = None
    #: per edge, a 3x3 weight of its residual's directions in the world frame (symmetric, largest eigenvalue 1):
    #: the translation information of its correspondences, so that a direction they leave free (sliding along
    #: a wall, a floor or a corridor) is not trusted; ``None``: every direction alike
    information: list[np.ndarray] | None = None


@dataclass
class PositionResult(StageResult):
    positions: dict[str, np.ndarray] = field(default_factory=dict)
    residuals: dict[EdgeKey, float] = field(default_factory=dict)
    truncated: list[EdgeKey] = field(default_factory=list)
    iterations: int = 0


def soft_l1(r: np.ndarray, s: float) -> np.ndarray:
    return 2.0 * s * s * (np.sqrt(1.0 + (r / s) ** 2) - 1.0)


def _cost(r: np.ndarray, w: np.ndarray, s: float, tau: float | None) -> float:
    rho = soft_l1(r, s)
    if tau is not None:
        rho = np.minimum(rho, soft_l1(np.asarray(tau), s))
    return float((w * rho).sum())


class _LM:
    def __init__(self, inputs: PositionInputs):
        self.idx = {n: i for i, n in enumerate(inputs.names)}
        self.n = len(inputs.names)
        self.ref = self.idx[inputs.reference]
        self.src = np.array([self.idx[s] for s, _, _ in inputs.edges], dtype=np.int64)
        self.dst = np.array([self.idx[t] for _, t, _ in inputs.edges], dtype=np.int64)
        self.d = np.array([d for _, _, d in inputs.edges], dtype=np.float64).reshape(-1, 3)
        m = len(inputs.edges)
        self.prior = np.ones(m) if inputs.prior_weights is None else np.asarray(inputs.prior_weights, float)
        free = np.ones(self.n, bool)
        free[self.ref] = False
        self.col = np.cumsum(free) - 1
        self.col[~free] = -1
        rows, cols, vals = [], [], []
        for sign, nodes in ((1.0, self.src), (-1.0, self.dst)):
            keep = nodes != self.ref
            rows.append(np.nonzero(keep)[0])
            cols.append(self.col[nodes[keep]])
            vals.append(np.full(int(keep.sum()), sign))
        self.A = sp.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(m, self.n - 1)
        )

        self.omega = None if inputs.information is None else np.array(inputs.information, float).reshape(-1, 3, 3)
        if self.omega is not None:  # the same incidence, one 3x3 block per entry: rows 3e+i, columns 3c+i
            coo = self.A.tocoo()
            i3 = np.arange(3)
            self.B = sp.csr_matrix(
                (np.repeat(coo.data, 3), (((3 * coo.row)[:, None] + i3).ravel(), ((3 * coo.col)[:, None] + i3).ravel())),
                shape=(3 * m, 3 * (self.n - 1)))
            e3 = np.arange(m)[:, None, None] * 3
            self.w_rows = np.broadcast_to(e3 + i3[None, :, None], (m, 3, 3)).ravel()
            self.w_cols = np.broadcast_to(e3 + i3[None, None, :], (m, 3, 3)).ravel()

    def residual(self, X: np.ndarray) -> np.ndarray:
        return X[self.src] - X[self.dst] - self.d

    def norms(self, r: np.ndarray) -> np.ndarray:
        """Each edge's residual length: Euclidean, or in the metric of its information."""
        if self.omega is None:
            return np.linalg.norm(r, axis=1)
        return np.sqrt(np.maximum(np.einsum("ei,eij,ej->e", r, self.omega, r), 0.0))

    def normal_equations(self, w: np.ndarray, r: np.ndarray) -> tuple[sp.csc_matrix, np.ndarray]:
        """H and g of the weighted least squares step, as (n-1) x (n-1) and (n-1, 3) for the shared Laplacian,
        or 3(n-1) x 3(n-1) and (3(n-1), 1) with the edges' information."""
        if self.omega is None:
            W = sp.diags(w)
            return (self.A.T @ W @ self.A).tocsc(), self.A.T @ (w[:, None] * r)
        blocks = w[:, None, None] * self.omega
        W = sp.csr_matrix((blocks.ravel(), (self.w_rows, self.w_cols)), shape=(3 * len(w), 3 * len(w)))
        return (self.B.T @ W @ self.B).tocsc(), (self.B.T @ np.einsum("eij,ej->ei", blocks, r).ravel())[:, None]

    def apply(self, X: np.ndarray, step: np.ndarray) -> np.ndarray:
        Xn = X.copy()
        mask = self.col >= 0
        Xn[mask] += step[self.col[mask]] if self.omega is None else step.reshape(-1, 3)[self.col[mask]]
        return Xn

    def solve(self, X0: np.ndarray, s: float, tau: float | None, iters: int, progress: Progress) -> tuple[np.ndarray, int]:
        X = X0.copy()
        lam = 1e-4
        r = self.residual(X)
        rn = self.norms(r)
        cost = _cost(rn, self.prior, s, tau)
        it = 0
        for it in range(1, iters + 1):  # noqa: B007
            progress.check()
            w = self.prior / np.sqrt(1.0 + (rn / s) ** 2)
            if tau is not None:
                w = np.where(rn < tau, w, 0.0)
            H, g = self.normal_equations(w, r)
            diag = H.diagonal()
            floor = 1e-9 * max(float(diag.max(initial=0.0)), 1.0)
            improved = False
            for _ in range(10):
                M = H + sp.diags(lam * diag + floor, format="csc")
                step = spla.splu(M.tocsc()).solve(-np.ascontiguousarray(g))
                Xn = self.apply(X, step)
                rn_new = self.norms(self.residual(Xn))
                c_new = _cost(rn_new, self.prior, s, tau)
                if c_new <= cost:
                    improved = c_new < cost - 1e-12 * max(cost, 1.0)
                    X, rn, cost = Xn, rn_new, c_new
                    r = self.residual(X)
                    lam = max(lam / 3.0, 1e-12)
                    break
                lam *= 4.0
            if not improved:
                break
        return X, it


def run(inputs: PositionInputs, config: TranslationAveragingConfig, progress: Progress | None = None) -> PositionResult:
    """Solve for global positions with the reference scan's position fixed."""
    progress = progress or NullProgress()
    with timed() as t:
        progress.start(NAME, 2)
        X0 = np.stack([np.asarray(inputs.initial[n], dtype=np.float64).reshape(3) for n in inputs.names])
        iters = 0
        if inputs.edges:
            lm = _LM(inputs)
            # 1. convex soft-L1 problem (global optimum), 2. truncated loss from there
            X1, i1 = lm.solve(X0, inputs.scale, None, config.max_iterations, progress)
            progress.advance()
            X, i2 = lm.solve(X1, inputs.scale, inputs.truncation, config.max_iterations, progress)
            progress.advance()
            iters = i1 + i2
            rn = lm.norms(lm.residual(X))
        else:
            X, rn = X0, np.zeros(0)
        progress.finish()
    keys = [(s, tt) for s, tt, _ in inputs.edges]
    res = PositionResult(
        stage=NAME,
        seconds=t["seconds"],
        positions={n: X[i] for i, n in enumerate(inputs.names)},
        residuals={k: float(v) for k, v in zip(keys, rn, strict=True)},
        truncated=[k for k, v in zip(keys, rn, strict=True) if v >= inputs.truncation],
        iterations=iters,
    )
    res.summary = {
        "edges": len(keys),
        "median_residual": float(np.median(rn)) if len(rn) else 0.0,
        "truncated_edges": len(res.truncated),
        "iterations": iters,
        "loss_scale": inputs.scale,
        "truncation": inputs.truncation,
        "information": "correspondences" if inputs.information is not None else "isotropic",
    }
    log.info(
        "translation averaging: %d edges, median residual %.4g, %d truncated, %d LM iterations (%.3f s)",
        len(keys), res.summary["median_residual"], len(res.truncated), iters, res.seconds,
    )
    return res
