"""Stage 6: diffusion-based pose-graph refinement (paper, section "Pose Graph Optimization with Diffusion").

The previous stage's poses (relative to the reference scan, which fixes the gauge) are encoded
(:mod:`engine.diffusion.encoding`), noised to an intermediate step ``start_step`` of the schedule with
seeded noise (by default the step whose noise moves points by about half a voxel, well inside the truncation
``gamma``), and denoised back to step 0 by the learned denoiser (:mod:`engine.diffusion.denoiser`,
conditioned on per-scan features of the working scans, :mod:`engine.diffusion.features`) along the
deterministic DDIM path (``eta`` = 0; 1 = ancestral DDPM sampling), each reverse step from
``guidance_from_step`` on steered by the paper's edge loss ``L = sum_ij min(eps_ij, gamma)`` over the enabled
edges (:mod:`engine.diffusion.guidance`). The stage refines; it does not re-solve.

What to expect (bench/bench_diffusion.py, assets/diffusion/README.md): at the accuracy the earlier stages
reach, ``L`` no longer ranks poses by their true accuracy -- on synthetic scenes with exact ground truth, and
on both real datasets, the true poses score a *higher* ``L`` than the translation-averaging result -- so a
refinement that lowers ``L`` from there usually moves away from the truth. The dense check below rejects it
on the bunny (its poses fit the scans worse); on 3DMatch it passes. The stage is not in the default stage list.

Honesty: the stage reports ``L`` before and after (``summary["edge_loss_before"]`` / ``["edge_loss_after"]``).
If the refined poses do not lower ``L``, the previous poses are kept and ``summary["accepted"]`` is False
with the reason. ``L`` is measured on the correspondences the pairwise stage stored, which the guidance can
over-fit; so a refinement that lowers it is also checked against the scans themselves (``dense_check``,
:class:`DenseFit`: point-to-plane residuals of the enabled edges' fine clouds, correspondences re-found
under the poses), and kept only if that fit does not get worse (``summary["dense_fit_before"]`` /
``["dense_fit_after"]``). Either way the edges' residuals are recorded under ``"diffusion_refinement"``.

The run is a deterministic function of the inputs, the weights and the pipeline seed.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from engine.core.config import DiffusionRefinementConfig
from engine.core.errors import StageError, WednesdayError
from engine.core.graph import EdgeKey
from engine.core.progress import NullProgress, Progress
from engine.diffusion.diffuser import refine
from engine.diffusion.encoding import decode_np, encode, relative_to_reference, to_world
from engine.diffusion.features import make_extractor, scan_features
from engine.diffusion.guidance import EdgeGuidance, EdgeLoss
from engine.diffusion.weights import DiffusionModel, load_model
from engine.stages.base import StageResult, timed

log = logging.getLogger(__name__)

NAME = "diffusion_refinement"


@dataclass
class DiffusionInputs:
    """What the stage needs, independent of the pipeline.

    Attributes
    ----------
    names:
        The scans, in the order of the rows of ``features``.
    initial:
        The previous stage's ``world_from_scan`` of every scan.
    reference:
        The gauge scan (its pose does not change).
    edges:
        ``(source, target, source_points, target_points)`` of every enabled edge (correspondences in the
        source / target frame).
    features:
        ``(N, F)`` per-scan features of the extractor the weights were trained with.
    scale:
        Scene scale of the pose encoding (the median scan extent).
    voxel:
        The working voxel (``gamma`` and the guidance strength are relative to it).
    seed:
        Seed of the sampling noise.
    clouds:
        Fine points and unit normals of every scan (scan frame) for the dense check; empty = no dense check.
    fine_voxel:
        The fine voxel of ``clouds`` (the dense check's truncation).
    """

    names: list[str]
    initial: dict[str, np.ndarray]
    reference: str
    edges: list[tuple[str, str, np.ndarray, np.ndarray]]
    features: np.ndarray
    scale: float
    voxel: float
    seed: int = 0
    clouds: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    fine_voxel: float = 0.0


@dataclass
class DiffusionResult(StageResult):
    """The refined poses (or the previous ones, when the refinement was not accepted) and the evidence."""

    poses: dict[str, np.ndarray] = field(default_factory=dict)
    #: the refined poses, also when they were not accepted (for inspection)
    refined: dict[str, np.ndarray] = field(default_factory=dict)
    accepted: bool = False
    reason: str = ""
    edge_loss_before: float = 0.0
    edge_loss_after: float = 0.0
    #: the dense fit of the enabled edges (:func:`dense_fit`) before / after; None where it was not measured
    dense_fit_before: float | None = None
    dense_fit_after: float | None = None
    #: RMSE of every edge with correspondences before / after the refinement (after: the refined poses, even
    #: when they were not accepted)
    rmse_before: dict[EdgeKey, float] = field(default_factory=dict)
    rmse_after: dict[EdgeKey, float] = field(default_factory=dict)
    #: per reverse step (from start_step down to 1): noise level and edge loss after the guidance
    sigma_trace: list[float] = field(default_factory=list)
    loss_trace: list[float] = field(default_factory=list)
    features: str = ""
    weights: str = ""


def run(
    inputs: DiffusionInputs,
    config: DiffusionRefinementConfig,
    model: DiffusionModel,
    progress: Progress | None = None,
) -> DiffusionResult:
    """Refine the poses of ``inputs`` with the denoiser of ``model``, guided by the edge loss.

    Raises
    ------
    StageError
        For inconsistent inputs (unknown scans, feature width, start step beyond the schedule).
    """
    progress = progress or NullProgress()
    names = list(inputs.names)
    idx = {n: i for i, n in enumerate(names)}
    if inputs.reference not in idx:
        raise StageError(NAME, f"reference scan {inputs.reference!r} is not among the scans")
    F = np.asarray(inputs.features, np.float32)
    if F.shape != (len(names), model.feature_dim):
        raise StageError(NAME, f"features have shape {F.shape}, expected ({len(names)}, {model.feature_dim})")
    T = model.schedule.steps
    start = start_step(config, model, inputs.voxel, inputs.scale)
    if start > T:
        raise StageError(NAME, f"start_step {start} is beyond the schedule's {T} steps")
    ref = idx[inputs.reference]
    gamma = config.gamma_factor * inputs.voxel
    bad = [(s, t) for s, t, _, _ in inputs.edges if s not in idx or t not in idx]
    if bad:
        raise StageError(NAME, f"edges between unknown scans: {bad[:3]}")
    loss = EdgeLoss([idx[s] for s, _, _, _ in inputs.edges], [idx[t] for _, t, _, _ in inputs.edges],
                    [p for _, _, p, _ in inputs.edges], [q for _, _, _, q in inputs.edges], gamma)
    keys = [(inputs.edges[k][0], inputs.edges[k][1]) for k in loss.kept]
    P0 = np.stack([np.asarray(inputs.initial[n], np.float64) for n in names])

    with timed() as tm:
        L0 = loss.loss_of_poses(P0)
        r0 = loss.rmse_of_poses(P0)
        scale = float(inputs.scale)
        x_start = encode(torch.as_tensor(relative_to_reference(P0, ref)), scale)
        net = model.net
        feats = torch.as_tensor(F)[None]
        ref_mask = torch.zeros(1, len(names), dtype=torch.bool)
        ref_mask[0, ref] = True

        def denoise(y: torch.Tensor, sigma: float) -> torch.Tensor:
            with torch.no_grad():
                out = net(y.float()[None], torch.tensor([sigma], dtype=torch.float32), feats, ref_mask)
            return out[0].double()

        guide = EdgeGuidance(loss, ref, scale, inputs.voxel, config.guidance_scale, config.guidance_iterations)
        gen = torch.Generator().manual_seed(int(inputs.seed))
        progress.start(NAME, start)

        def check() -> None:
            progress.check()
            progress.advance()

        x0, trace = refine(
            model.schedule, denoise, x_start, ref, start, gen,
            guide=guide if config.guidance_scale > 0 else None,
            guidance_from=config.guidance_from_step, loss=guide.value, check=check, eta=config.eta,
        )
        progress.finish()
        rel = decode_np(x0.numpy(), scale)
        P1 = to_world(rel, P0[ref])
        P1[ref] = P0[ref]
        L1 = loss.loss_of_poses(P1)
        r1 = loss.rmse_of_poses(P1)
    finite = bool(np.isfinite(P1).all() and np.isfinite(L1))
    D0 = D1 = None
    if not finite:
        accepted, reason = False, "the refinement produced non-finite poses; the previous poses are kept"
    elif loss.num_edges == 0:
        accepted, reason = False, "no edge has correspondences, so the edge loss cannot tell; the previous poses are kept"
    elif L1 < L0:
        accepted, reason = True, f"edge loss lowered from {L0:.6g} to {L1:.6g}"
        if config.dense_check and inputs.clouds and inputs.fine_voxel > 0:
            pairs = [(s, t) for s, t, _, _ in inputs.edges]
            fit = DenseFit(inputs.clouds, pairs, inputs.voxel, inputs.fine_voxel)
            D0 = fit({n: P0[i] for i, n in enumerate(names)})
            D1 = fit({n: P1[i] for i, n in enumerate(names)})
            if D1 > D0:
                accepted = False
                reason += (f", but the dense fit of the enabled edges got worse ({D0:.4g} -> {D1:.4g} fine voxels "
                           "RMS, correspondences re-found on the fine clouds); the previous poses are kept")
            else:
                reason += f"; the dense fit of the enabled edges kept or improved ({D0:.4g} -> {D1:.4g} fine voxels)"
    else:
        accepted, reason = False, f"edge loss not lowered ({L0:.6g} -> {L1:.6g}); the previous poses are kept"
    poses = {n: (P1[i] if accepted else P0[i]).copy() for i, n in enumerate(names)}
    res = DiffusionResult(
        stage=NAME, seconds=tm["seconds"], poses=poses, refined={n: P1[i].copy() for i, n in enumerate(names)},
        accepted=accepted, reason=reason,
        edge_loss_before=L0, edge_loss_after=L1, dense_fit_before=D0, dense_fit_after=D1,
        rmse_before={k: float(v) for k, v in zip(keys, r0, strict=True)},
        rmse_after={k: float(v) for k, v in zip(keys, r1, strict=True)},
        sigma_trace=list(trace.sigmas), loss_trace=list(trace.losses),
        features=model.features, weights=f"{model.path.name} ({model.digest})",
    )
    moved_r, moved_t = _movement(P0, P1)
    res.summary = {
        "accepted": accepted,
        "reason": reason,
        "edge_loss_before": L0,
        "edge_loss_after": L1,
        "dense_fit_before": D0,
        "dense_fit_after": D1,
        "edges": loss.num_edges,
        "edges_without_correspondences": loss.skipped,
        "truncated_before": int((r0 >= gamma).sum()),
        "truncated_after": int((r1 >= gamma).sum()),
        "median_rmse_before": float(np.median(r0)) if len(r0) else 0.0,
        "median_rmse_after": float(np.median(r1)) if len(r1) else 0.0,
        "gamma": gamma,
        "start_step": start,
        "start_sigma": float(model.schedule.sigma[start]),
        "guidance_scale": config.guidance_scale,
        "eta": config.eta,
        "max_rotation_change_deg": moved_r,
        "max_translation_change": moved_t,
        "features": model.features,
        "weights": res.weights,
    }
    log.info(
        "diffusion refinement: edge loss %.6g -> %.6g over %d edges, %s (%.2f s)",
        L0, L1, loss.num_edges, "accepted" if accepted else "NOT accepted, previous poses kept", res.seconds,
    )
    return res


class DenseFit:
    """How well the poses fit the edges' scans themselves, independent of the stored correspondences.

    For each ``(source, target)`` pair, the source's fine points are taken into the target's frame under the
    poses and matched to the target's nearest fine point within ``radius``; each match's point-to-plane
    distance is truncated at ``truncation``. A pair's value is the RMS of those, in units of
    ``truncation`` (a pair with fewer than ``MIN_MATCHES`` matches counts as 1, the truncation); the fit is
    the mean over the pairs. Lower is better; 0 is a perfect fit."""

    MIN_MATCHES = 20

    def __init__(self, clouds: dict[str, tuple[np.ndarray, np.ndarray]], pairs: list[tuple[str, str]],
                 radius: float, truncation: float) -> None:
        from scipy.spatial import cKDTree

        self.clouds, self.pairs = clouds, pairs
        self.radius, self.truncation = float(radius), float(truncation)
        self.trees = {t: cKDTree(clouds[t][0]) for _, t in pairs}

    def __call__(self, world_from_scan: dict[str, np.ndarray]) -> float:
        from engine.core.geometry import invert, transform_points

        values = []
        for s, t in self.pairs:
            x = transform_points(invert(world_from_scan[t]) @ world_from_scan[s], self.clouds[s][0])
            d, j = self.trees[t].query(x, distance_upper_bound=self.radius)
            m = np.isfinite(d)
            if m.sum() < self.MIN_MATCHES:
                values.append(1.0)
                continue
            q, nq = self.clouds[t][0][j[m]], self.clouds[t][1][j[m]]
            r = np.minimum(np.abs(np.einsum("ij,ij->i", x[m] - q, nq)), self.truncation) / self.truncation
            values.append(float(np.sqrt(np.mean(r * r))))
        return float(np.mean(values)) if values else 0.0


def start_step(config: DiffusionRefinementConfig, model: DiffusionModel, voxel: float, scale: float) -> int:
    """The configured start step, or (``start_step`` null) the step whose noise level is closest to
    ``start_noise_voxels * voxel / scale``: noise that moves points by about that many voxels, well inside the
    truncation ``gamma`` so that every edge still steers the guidance."""
    if config.start_step is not None:
        return int(config.start_step)
    target = config.start_noise_voxels * voxel / max(scale, 1e-300)
    sig = model.schedule.sigma[1:].numpy()
    return int(np.argmin(np.abs(np.log(sig) - np.log(max(target, 1e-300))))) + 1


def _movement(P0: np.ndarray, P1: np.ndarray) -> tuple[float, float]:
    """Largest rotation (degrees) and translation change between two sets of poses."""
    if not np.isfinite(P1).all():
        return float("nan"), float("nan")
    dR = np.einsum("nji,njk->nik", P0[:, :3, :3], P1[:, :3, :3])
    cos = np.clip((np.trace(dR, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)).max()), float(np.linalg.norm(P1[:, :3, 3] - P0[:, :3, 3], axis=1).max())


def pipeline_inputs(pipeline: Any, extractor_features: str, feature_dim: int) -> DiffusionInputs:
    """Collect the stage's inputs from a :class:`engine.app.pipeline.Pipeline` (after its earlier stages)."""
    pipeline._check_connected()
    try:
        pipeline.prepare()
    except WednesdayError as exc:
        raise StageError(NAME, f"the working scans are not available: {exc}") from None
    if pipeline.resolution is None:
        raise StageError(NAME, "the working resolution is not known (run the pairwise stage first)")
    graph = pipeline.graph
    names = graph.included_names()
    missing = [n for n in names if n not in pipeline.working]
    if missing:
        raise StageError(NAME, f"no working copy of {missing[:3]}")
    scale = float(pipeline.resolution.median_extent)
    voxel = float(pipeline.resolution.voxel)
    extractor = make_extractor(extractor_features, feature_dim)
    feats = scan_features(extractor, [pipeline.working[n] for n in names], scale, voxel)
    edges = [(e.source, e.target, e.source_points, e.target_points) for e in graph.enabled_edges()]
    return DiffusionInputs(
        # what the stage before left (not a previous refinement's output); with no earlier stage run, the
        # graph's poses as they are
        names=names, initial={n: P for n, P in pipeline.poses_before(NAME, graph.poses()).items() if n in names},
        reference=pipeline._reference(), edges=edges,
        features=feats, scale=scale, voxel=voxel, seed=int(pipeline.config.seed),
        clouds={n: (pipeline.working[n].fine, pipeline.working[n].fine_normals) for n in names},
        fine_voxel=float(pipeline.resolution.fine_voxel),
    )


def run_in_pipeline(pipeline: Any, progress: Progress | None = None) -> DiffusionResult:
    """The pipeline's entry point (``Pipeline.run_stage("diffusion_refinement")``).

    Loads the weights (``config.diffusion_refinement.weights``, default the shipped ones; a missing file is a
    :class:`engine.diffusion.weights.DiffusionWeightsError`, a :class:`engine.core.errors.StageError`), computes
    the features the weights were trained with, refines, sets the poses if accepted and records the edges'
    residuals.
    """
    progress = progress or NullProgress()
    config: DiffusionRefinementConfig = pipeline.config.diffusion_refinement
    t0 = time.perf_counter()
    model = load_model(config.weights)
    inputs = pipeline_inputs(pipeline, model.features, model.feature_dim)
    result = run(inputs, config, model, progress)
    if result.accepted:
        pipeline.graph.set_solved_poses(result.poses, inputs.reference)
    pipeline.graph.record_residuals(NAME)
    result.seconds = time.perf_counter() - t0
    return result
