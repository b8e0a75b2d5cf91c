"""Stage 3: robust global rotation averaging (Chatterjee & Govindu, ICCV 2013 / TPAMI 2018).

Unknowns are the world rotations ``R_i`` (rotation part of ``world_from_scan``). An edge ``s -> t`` with
relative rotation ``M`` (of ``target_from_source``) asks for ``R_t M R_s^T = I``. With world-frame
updates ``R_i <- exp(w_i) R_i`` the linearised residual of the edge is ``w_s - w_t - log(R_t M R_s^T)``, one
sparse row pair per edge of the incidence matrix. Each outer iteration solves for all ``w`` and updates the
rotations:

1. **L1 averaging** -- minimises ``sum_e ||w_s - w_t - r_e||`` (per-edge L2 norm, summed: an L1 cost over
   edges), solved by iteratively reweighted least squares with weights ``1 / max(||res||, delta)``. This
   is robust to large outliers and gives the coarse estimate.
2. **IRLS refinement** -- the same linear system with robust kernel weights (Cauchy, Geman-McClure or
   Huber at ``kernel_scale_deg``) recomputed from the exact (non-linearised) residual angles at every
   iteration.

Initialisation comes from the current node poses (the spanning-tree stage). The reference scan's rotation is
held fixed (gauge). The final IRLS weights, in ``[0, 1]``, are the per-edge trust scores.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from engine.core.config import RotationAveragingConfig
from engine.core.geometry import so3_exp, so3_log
from engine.core.graph import EdgeKey
from engine.core.progress import NullProgress, Progress
from engine.stages.base import StageResult, timed

log = logging.getLogger(__name__)

NAME = "rotation_averaging"


@dataclass
class RotationInputs:
    names: list[str]
    #: edges as (source, target, R_target_from_source)
    edges: list[tuple[str, str, np.ndarray]]
    initial: dict[str, np.ndarray]
    reference: str
    #: optional prior weight of each edge (e.g. pairwise confidence); defaults to 1
    prior_weights: list[float] | None = None
    #: measured noise level of the edges (e.g. the median closure error of consistent triangles, degrees);
    #: sets the adaptive kernel scale when given
    noise_deg: float | None = None
    #: the edges are rotations about the vertical (levelled setups): every scan keeps the reference's tilt and
    #: only its heading is averaged (engine.matching.level)
    levelled: bool = False


def _with_rotation(T: np.ndarray, R: np.ndarray) -> np.ndarray:
    out = np.array(T, dtype=np.float64, copy=True)
    out[:3, :3] = R
    return out


@dataclass
class RotationResult(StageResult):
    rotations: dict[str, np.ndarray] = field(default_factory=dict)
    weights: dict[EdgeKey, float] = field(default_factory=dict)
    residual_deg: dict[EdgeKey, float] = field(default_factory=dict)
    l1_iterations: int = 0
    irls_iterations: int = 0


def _kernel_weights(r: np.ndarray, kernel: str, c: float) -> np.ndarray:
    u = r / c
    if kernel == "cauchy":
        return 1.0 / (1.0 + u * u)
    if kernel == "geman_mcclure":
        return 1.0 / (1.0 + u * u) ** 2
    if kernel == "huber":
        return np.where(u <= 1.0, 1.0, 1.0 / np.maximum(u, 1e-12))
    raise ValueError(f"unknown kernel {kernel!r}")


def _scale(r: np.ndarray, config: RotationAveragingConfig, noise_deg: float | None = None) -> float:
    """Kernel scale (radians) within the configured bounds: three times the measured edge noise (triangle
    closure errors) when known, else three robust standard deviations of the residuals.

    Residuals after averaging understate the edge noise (averaging absorbs part of it, and loops spread
    their drift), so a scale from the residuals alone would treat a loop's drift as an outlier edge.
    """
    hi = np.radians(config.kernel_scale_deg)
    if not config.adaptive_scale or len(r) == 0:
        return float(hi)
    lo = np.radians(config.min_kernel_scale_deg)
    if noise_deg is not None:
        return float(np.clip(3.0 * np.radians(noise_deg), lo, hi))
    return float(np.clip(3.0 * 1.4826 * np.median(r), lo, hi))


class _System:
    """Sparse incidence system with the reference node removed (gauge)."""

    def __init__(self, names: list[str], edges: list[tuple[str, str, np.ndarray]], reference: str):
        self.index = {n: i for i, n in enumerate(names)}
        self.n = len(names)
        self.src = np.array([self.index[s] for s, _, _ in edges], dtype=np.int64)
        self.dst = np.array([self.index[t] for _, t, _ in edges], dtype=np.int64)
        self.M = np.stack([m for _, _, m in edges]) if edges else np.zeros((0, 3, 3))
        self.ref = self.index[reference]
        m = len(edges)
        # column of each node in the reduced unknown vector (reference removed)
        col = np.arange(self.n) - (np.arange(self.n) > self.ref)
        col[self.ref] = -1
        self.col = col
        rows, cols, vals = [], [], []
        for sign, nodes in ((1.0, self.src), (-1.0, self.dst)):
            keep = nodes != self.ref
            rows.append(np.nonzero(keep)[0])
            cols.append(col[nodes[keep]])
            vals.append(np.full(int(keep.sum()), sign))
        self.A = sp.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(m, self.n - 1)
        )

    def residuals(self, R: np.ndarray) -> np.ndarray:
        """Axis-angle residual ``log(R_t M R_s^T)`` of every edge, ``(m, 3)``."""
        Q = R[self.dst] @ self.M @ np.transpose(R[self.src], (0, 2, 1))
        return so3_log(Q)

    def solve(self, r: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Weighted least squares ``min sum_e w_e ||A w - r_e||^2`` -> updates ``(n, 3)``."""
        W = sp.diags(w)
        H = (self.A.T @ W @ self.A).tocsc()
        H = H + sp.identity(H.shape[0], format="csc") * (1e-12 * max(1.0, float(H.diagonal().max(initial=1.0))))
        rhs = self.A.T @ (w[:, None] * r)
        lu = spla.splu(H)
        x = lu.solve(np.ascontiguousarray(rhs))
        out = np.zeros((self.n, 3))
        mask = self.col >= 0
        out[mask] = x[self.col[mask]]
        return out


def _shonan(inputs: RotationInputs) -> np.ndarray:
    """gtsam Shonan averaging (certifiably optimal for Gaussian noise, not robust to outliers)."""
    import gtsam

    idx = {n: i for i, n in enumerate(inputs.names)}
    ms = gtsam.BinaryMeasurementsRot3()
    noise = gtsam.noiseModel.Isotropic.Sigma(3, np.radians(1.0))  # Shonan accepts Gaussian models only
    for s, t, M in inputs.edges:
        # gtsam: measured = R_key1^T R_key2; ours: M = R_t^T R_s
        ms.append(gtsam.BinaryMeasurementRot3(idx[t], idx[s], gtsam.Rot3(M), noise))
    params = gtsam.ShonanAveragingParameters3(gtsam.LevenbergMarquardtParams.CeresDefaults())
    sa = gtsam.ShonanAveraging3(ms, params)
    values = gtsam.Values()
    for n, i in idx.items():
        values.insert(i, gtsam.Rot3(inputs.initial[n][:3, :3]))
    try:
        result, _ = sa.run(values, 3, 10)
    except RuntimeError:
        try:
            result, _ = sa.run(sa.initializeRandomly(), 3, 20)
        except RuntimeError as exc:
            from engine.core.errors import StageError

            raise StageError(
                NAME, f"Shonan averaging did not converge ({exc}); it is not robust to outlier edges, "
                "use rotation_averaging.method: l1_irls",
            ) from None
    R = np.stack([result.atRot3(idx[n]).matrix() for n in inputs.names])
    # gauge: the reference keeps its initial rotation
    ref = idx[inputs.reference]
    G = inputs.initial[inputs.reference][:3, :3] @ R[ref].T
    return G[None] @ R


def run(
    inputs: RotationInputs,
    config: RotationAveragingConfig,
    progress: Progress | None = None,
) -> RotationResult:
    """Average the edge rotations into world rotations (gauge: ``inputs.reference`` keeps its rotation)."""
    progress = progress or NullProgress()
    with timed() as t:
        names = inputs.names
        edges = inputs.edges
        R_ref = inputs.initial[inputs.reference][:3, :3]
        if inputs.levelled:  # headings only: R_n = R_ref Rz(yaw_n), edges Rz(yaw_s - yaw_t)
            from engine.matching.level import nearest_yaw

            edges = [(s, t, nearest_yaw(Rst)) for s, t, Rst in edges]
            inputs = replace(inputs, edges=edges, initial={
                n: _with_rotation(T, R_ref @ nearest_yaw(R_ref.T @ T[:3, :3])) for n, T in inputs.initial.items()})
        sys_ = _System(names, inputs.edges, inputs.reference)
        R = np.stack([inputs.initial[n][:3, :3] for n in names])
        prior = np.ones(len(inputs.edges)) if inputs.prior_weights is None else np.asarray(inputs.prior_weights)
        progress.start(NAME, config.l1_iterations + config.irls_iterations)
        l1_done = irls_done = 0
        if inputs.edges and config.method == "shonan":
            R = _shonan(inputs)
        elif inputs.edges:
            # 1. L1 rotation averaging (IRLS approximation of the L1 cost)
            delta = 1e-4
            for _ in range(config.l1_iterations):
                progress.check()
                r = sys_.residuals(R)
                w = np.ones(len(r))
                x = np.zeros((sys_.n, 3))
                for _inner in range(8):
                    res = np.linalg.norm(sys_.A @ x[sys_.col >= 0] - r, axis=1) if sys_.n > 1 else np.zeros(len(r))
                    w = prior / np.maximum(res, delta)
                    x = sys_.solve(r, w)
                R = so3_exp(x) @ R
                l1_done += 1
                progress.advance()
                if np.abs(x).max() < config.tolerance:
                    break
            # 2. IRLS refinement with a robust kernel on the exact residual angles, with graduated
            #    non-convexity: the scale starts wide (close to least squares, which spreads the drift of a
            #    loop over its edges instead of blaming one edge) and shrinks to its target, down-weighting
            #    the edges that stay inconsistent
            c_wide = np.radians(config.gnc_start_scale_deg)
            for k in range(config.irls_iterations):
                progress.check()
                r = sys_.residuals(R)
                rn = np.linalg.norm(r, axis=1)
                c = max(_scale(rn, config, inputs.noise_deg), c_wide * config.gnc_decay**k)
                w = prior * _kernel_weights(rn, config.kernel, c)
                x = sys_.solve(r, np.maximum(w, 1e-12))
                R = so3_exp(x) @ R
                irls_done += 1
                progress.advance()
                at_target = c <= _scale(rn, config, inputs.noise_deg) * (1 + 1e-9)
                if np.abs(x).max() < config.tolerance and at_target:
                    break
        if inputs.levelled:  # rounding never tilts a scan
            from engine.matching.level import nearest_yaw

            R = np.stack([R_ref @ nearest_yaw(R_ref.T @ Ri) for Ri in R])
        r_final = np.linalg.norm(sys_.residuals(R), axis=1) if inputs.edges else np.zeros(0)
        c_final = _scale(r_final, config, inputs.noise_deg)
        w_final = _kernel_weights(r_final, config.kernel, c_final) if len(r_final) else r_final
        progress.finish()
    keys = [(s, tt) for s, tt, _ in inputs.edges]
    result = RotationResult(
        stage=NAME,
        seconds=t["seconds"],
        rotations={n: R[i] for i, n in enumerate(names)},
        weights={k: float(w) for k, w in zip(keys, w_final, strict=True)},
        residual_deg={k: float(np.degrees(a)) for k, a in zip(keys, r_final, strict=True)},
        l1_iterations=l1_done,
        irls_iterations=irls_done,
    )
    deg = np.degrees(r_final) if len(r_final) else np.zeros(1)
    result.summary = {
        "edges": len(inputs.edges),
        "median_residual_deg": float(np.median(deg)),
        "edges_weight_below_0.5": int((w_final < 0.5).sum()),
        "l1_iterations": l1_done,
        "irls_iterations": irls_done,
        "levelled": inputs.levelled,
    }
    log.info(
        "rotation averaging: %d edges, median residual %.3f deg, %d edges down-weighted below 0.5 (%.3f s)",
        len(inputs.edges), result.summary["median_residual_deg"], result.summary["edges_weight_below_0.5"],
        result.seconds,
    )
    return result
