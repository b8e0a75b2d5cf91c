"""The edge loss of the paper and the guidance step it drives.

Edge loss (paper, section "Pose Graph Optimization with Diffusion")::

    L = sum_{(i, j) in E} min(eps_ij, gamma),    eps_ij = sqrt( 1/|C_ij| sum_{(p, q) in C_ij} |R_ij p + t_ij - q|^2 )

over the enabled edges, with ``C_ij`` the edge's correspondences (``p`` in the source frame, ``q`` in the
target frame) and ``R_ij, t_ij`` the relative pose implied by the current global poses. Since
``|R_ij p + t_ij - q| = |R_i p + t_i - R_j q - t_j|``, every ``eps_ij`` is a closed-form function of a few
moments of its correspondences (count, centroids, spread and the 3x3 cross moment), precomputed once: the
loss and its derivatives cost O(edges), not O(correspondences), and are exact.

Guidance: each guided reverse step replaces the denoiser's estimate ``x0_hat`` by the maximum a posteriori
poses under the denoiser's Gaussian (standard deviation ``sigma_t`` per rotation axis, ``sigma_t * scale``
per translation axis) and the likelihood ``exp(-s L / v)`` (``s`` the guidance strength, ``v`` the working
voxel)::

    x0_guided = argmin_delta  s L(x0_hat (+) delta) / v  +  1/2 |delta|^2_{Sigma_t^-1}

found by a few Newton steps in the poses' tangent space from ``x0_hat`` (each on the iteratively
reweighted majoriser of ``L``: ``eps`` replaced by ``eps^2 / (2 eps_0)`` below the truncation, with each
edge's 12x12 Hessian of ``eps^2`` projected to positive semi-definite; a backtracking line search on the
true objective): the loss gradient steers the step, its curvature sizes it, and the prior keeps it within
the current noise level -- large moves early, small ones as ``sigma_t`` shrinks. The
reference scan (gauge) does not move.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np
import torch

from engine.diffusion.encoding import decode_rt, encode

log = logging.getLogger(__name__)

_TINY = 1e-30


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` rotation vectors -> ``(..., 3, 3)`` rotations (Rodrigues; exact, stable near 0)."""
    th2 = (w * w).sum(-1, keepdim=True)[..., None]
    th = torch.sqrt(th2 + _TINY)
    W = hat(w)
    small = th2 < 1e-12
    a = torch.where(small, 1.0 - th2 / 6.0, torch.sin(th) / th)
    b = torch.where(small, 0.5 - th2 / 24.0, (1.0 - torch.cos(th)) / (th2 + _TINY))
    eye = torch.eye(3, dtype=w.dtype).expand(W.shape)
    return eye + a * W + b * (W @ W)


def hat(w: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` -> ``(..., 3, 3)`` skew-symmetric matrices."""
    z = torch.zeros_like(w[..., 0])
    return torch.stack([
        torch.stack([z, -w[..., 2], w[..., 1]], -1),
        torch.stack([w[..., 2], z, -w[..., 0]], -1),
        torch.stack([-w[..., 1], w[..., 0], z], -1),
    ], -2)


def _exp2(w: torch.Tensor) -> torch.Tensor:
    """Second-order exponential ``I + W + W^2 / 2``: exact value, gradient and Hessian at ``w = 0``."""
    W = hat(w)
    return torch.eye(3, dtype=w.dtype) + W + 0.5 * (W @ W)


class EdgeLoss:
    """The truncated edge loss over a set of edges, from the moments of their correspondences.

    Parameters
    ----------
    source, target:
        ``(E,)`` node indices of each edge's source and target.
    source_points, target_points:
        Per edge, ``(K, 3)`` matched points in the source / target frame.
    gamma:
        Truncation (scan units).

    Edges with fewer than 3 correspondences carry no loss (they are counted in ``skipped``).
    """

    def __init__(
        self,
        source: Sequence[int],
        target: Sequence[int],
        source_points: Sequence[np.ndarray],
        target_points: Sequence[np.ndarray],
        gamma: float,
    ):
        keep = [k for k, p in enumerate(source_points) if len(p) >= 3]
        self.kept = keep
        self.skipped = len(source_points) - len(keep)
        self.gamma = float(gamma)
        self.src = torch.as_tensor(np.asarray([source[k] for k in keep], np.int64))
        self.dst = torch.as_tensor(np.asarray([target[k] for k in keep], np.int64))
        E = len(keep)
        K = np.zeros(E)
        pbar, qbar = np.zeros((E, 3)), np.zeros((E, 3))
        spread = np.zeros(E)
        M = np.zeros((E, 3, 3))
        for i, k in enumerate(keep):
            p = np.asarray(source_points[k], np.float64)
            q = np.asarray(target_points[k], np.float64)
            K[i] = len(p)
            pbar[i], qbar[i] = p.mean(0), q.mean(0)
            pc, qc = p - pbar[i], q - qbar[i]
            spread[i] = (pc * pc).sum() + (qc * qc).sum()
            M[i] = pc.T @ qc
        self.K = torch.as_tensor(K)
        self.pbar, self.qbar = torch.as_tensor(pbar), torch.as_tensor(qbar)
        self.spread, self.M = torch.as_tensor(spread), torch.as_tensor(M)

    @property
    def num_edges(self) -> int:
        return len(self.kept)

    # ------------------------------------------------------------------ values
    def _mse(self, Rs: torch.Tensor, ts: torch.Tensor, Rt: torch.Tensor, tt: torch.Tensor,
             idx: slice | torch.Tensor = slice(None)) -> torch.Tensor:
        K, M = self.K[idx], self.M[idx]
        A = Rs.transpose(-1, -2) @ Rt
        a = (Rs @ self.pbar[idx][..., None])[..., 0] + ts - (Rt @ self.qbar[idx][..., None])[..., 0] - tt
        return ((self.spread[idx] - 2.0 * (A * M).sum((-1, -2))) / K + (a * a).sum(-1)).clamp(min=0.0)

    def rmse(self, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``(E,)`` RMSE of every edge under the poses ``R (N, 3, 3)``, ``t (N, 3)`` (differentiable)."""
        return torch.sqrt(self._mse(R[self.src], t[self.src], R[self.dst], t[self.dst]) + _TINY)

    def loss(self, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``L = sum_e min(eps_e, gamma)`` (differentiable)."""
        return torch.clamp(self.rmse(R, t), max=self.gamma).sum()

    def loss_of_poses(self, poses: np.ndarray) -> float:
        """``L`` for ``(N, 4, 4)`` poses (any common frame)."""
        P = torch.as_tensor(np.asarray(poses, np.float64))
        return float(self.loss(P[:, :3, :3], P[:, :3, 3]))

    def rmse_of_poses(self, poses: np.ndarray) -> np.ndarray:
        """``(E,)`` RMSE of the kept edges for ``(N, 4, 4)`` poses."""
        P = torch.as_tensor(np.asarray(poses, np.float64))
        return self.rmse(P[:, :3, :3], P[:, :3, 3]).numpy()

    # ------------------------------------------------------------ derivatives
    def edge_derivatives(self, R: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per-edge mean squared error ``eps_e^2``, its gradient ``(E, 12)`` and Hessian ``(E, 12, 12)`` with
        respect to the tangent perturbations ``(w_s, tau_s, w_t, tau_t)`` (``R <- exp(w) R``, ``t <- t + tau``)
        at 0."""
        # reverse over reverse (forward-mode AD would load torch's deprecated jit decompositions)
        from torch.func import grad, jacrev, vmap

        def f(d: torch.Tensor, Rs: torch.Tensor, ts: torch.Tensor, Rt: torch.Tensor, tt: torch.Tensor,
              K: torch.Tensor, pb: torch.Tensor, qb: torch.Tensor, sp: torch.Tensor, M: torch.Tensor) -> torch.Tensor:
            Rs2 = _exp2(d[0:3]) @ Rs
            Rt2 = _exp2(d[6:9]) @ Rt
            A = Rs2.T @ Rt2
            a = Rs2 @ pb + ts + d[3:6] - Rt2 @ qb - tt - d[9:12]
            return (sp - 2.0 * (A * M).sum()) / K + (a * a).sum()

        args = (R[self.src], t[self.src], R[self.dst], t[self.dst], self.K, self.pbar, self.qbar, self.spread, self.M)
        d0 = torch.zeros(self.num_edges, 12, dtype=R.dtype)
        in_dims = (0,) * 10
        mse = self._mse(R[self.src], t[self.src], R[self.dst], t[self.dst])
        g = vmap(grad(f), in_dims=in_dims)(d0, *args)
        H = vmap(jacrev(jacrev(f)), in_dims=in_dims)(d0, *args)
        return mse, g, H


def _psd(H: torch.Tensor) -> torch.Tensor:
    """Project symmetric matrices ``(..., n, n)`` onto the positive semi-definite cone."""
    H = 0.5 * (H + H.transpose(-1, -2))
    w, V = torch.linalg.eigh(H)
    return (V * w.clamp(min=0.0)[..., None, :]) @ V.transpose(-1, -2)


class EdgeGuidance:
    """The guidance step (see the module docstring) as the sampler calls it: ``(x0_hat, sigma) -> x0``.

    Parameters
    ----------
    loss:
        The edge loss over the set's scans (node indices = rows of the encodings).
    ref:
        Row of the reference scan (fixed).
    scale:
        Scene scale of the encodings (translation units).
    voxel:
        Working voxel ``v``: the loss enters as ``s L / v``.
    strength:
        Guidance strength ``s`` (0 disables the guidance).
    iterations:
        Newton (IRLS) iterations per guided step.
    """

    def __init__(self, loss: EdgeLoss, ref: int, scale: float, voxel: float, strength: float, iterations: int = 3):
        self.loss = loss
        self.ref = int(ref)
        self.scale = float(scale)
        self.voxel = float(voxel)
        self.strength = float(strength)
        self.iterations = int(iterations)
        self.calls = 0
        self.rejected_steps = 0

    def value(self, x: torch.Tensor) -> float:
        """``L`` of the encodings ``x (N, 9)``."""
        R, t = decode_rt(x.double(), self.scale)
        return float(self.loss.loss(R, t))

    def __call__(self, x0_hat: torch.Tensor, sigma: float) -> torch.Tensor:
        self.calls += 1
        if self.strength <= 0 or self.loss.num_edges == 0:
            return x0_hat
        R, t = decode_rt(x0_hat.double(), self.scale)
        R, t = R.clone(), t.clone()
        N = R.shape[0]
        free = np.array([i for i in range(N) if i != self.ref])
        col = -np.ones(N, np.int64)
        col[free] = np.arange(len(free))
        n = 6 * len(free)
        if n == 0:
            return x0_hat
        c = self.strength / self.voxel
        prec = torch.tensor([1.0 / sigma**2] * 3 + [1.0 / (sigma * self.scale) ** 2] * 3, dtype=torch.float64)
        P = prec.repeat(len(free))
        delta = torch.zeros(n, dtype=torch.float64)

        def objective(Rc: torch.Tensor, tc: torch.Tensor, dtot: torch.Tensor) -> float:
            return c * float(self.loss.loss(Rc, tc)) + 0.5 * float((P * dtot * dtot).sum())

        J = objective(R, t, delta)
        src, dst = self.loss.src.numpy(), self.loss.dst.numpy()
        for _ in range(self.iterations):
            # majorise sqrt(mse) by its tangent at the current mse (IRLS): weight 1 / (2 eps) on the mse of
            # every edge below the truncation, 0 beyond it; the mse's Hessian projected to PSD
            mse, g_e, H_e = self.loss.edge_derivatives(R, t)
            eps = torch.sqrt(mse + _TINY)
            w_e = torch.where(eps < self.loss.gamma, 0.5 / eps.clamp(min=1e-12 * self.scale), torch.zeros_like(eps))
            g_e = w_e[:, None] * g_e
            H_e = w_e[:, None, None] * _psd(H_e)
            g = torch.zeros(n, dtype=torch.float64)
            H = torch.zeros(n, n, dtype=torch.float64)
            # scatter the 12-vectors / 12x12 blocks of every edge (source block 0:6, target block 6:12)
            for side, nodes in ((0, src), (1, dst)):
                cs = col[nodes]
                ok = np.nonzero(cs >= 0)[0]
                rows = (6 * cs[ok])[:, None] + np.arange(6)[None, :]
                g.index_add_(0, torch.as_tensor(rows.reshape(-1)), g_e[ok][:, 6 * side:6 * side + 6].reshape(-1))
                for side2, nodes2 in ((0, src), (1, dst)):
                    cs2 = col[nodes2]
                    ok2 = ok[cs2[ok] >= 0]
                    if len(ok2) == 0:
                        continue
                    r = (6 * col[nodes[ok2]])[:, None, None] + np.arange(6)[None, :, None]
                    q = (6 * cs2[ok2])[:, None, None] + np.arange(6)[None, None, :]
                    r, q = np.broadcast_arrays(r, q)
                    blk = H_e[ok2][:, 6 * side:6 * side + 6, 6 * side2:6 * side2 + 6]
                    H.index_put_((torch.as_tensor(r.reshape(-1)), torch.as_tensor(q.reshape(-1))),
                                 blk.reshape(-1), accumulate=True)
            gt = c * g + P * delta
            Ht = c * H + torch.diag(P)
            try:
                step = -torch.linalg.solve(Ht, gt)
            except RuntimeError:  # singular despite the prior (cannot happen with sigma > 0): skip
                break
            improved = False
            for _ls in range(6):
                w = step.reshape(-1, 6)
                Rn, tn = R.clone(), t.clone()
                Rn[free] = so3_exp(w[:, :3]) @ R[free]
                tn[free] = t[free] + w[:, 3:]
                dn = delta + step
                Jn = objective(Rn, tn, dn)
                if Jn < J:
                    R, t, delta, J, improved = Rn, tn, dn, Jn, True
                    break
                step = 0.5 * step
            if not improved:
                self.rejected_steps += 1
                break
        out = encode(torch.cat([torch.cat([R, t[..., None]], -1),
                                torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64).expand(N, 1, 4)], -2),
                     self.scale).to(x0_hat.dtype)
        out[self.ref] = x0_hat[self.ref]
        return out
