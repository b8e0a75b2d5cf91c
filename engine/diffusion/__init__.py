"""Diffusion-based pose-graph refinement (paper, section "Pose Graph Optimization with Diffusion").

Modules, in the order the data flows through them:

* :mod:`engine.diffusion.encoding`: 4x4 poses <-> 9-vectors (6D rotation + translation / scene scale),
  expressed relative to the reference scan (the gauge);
* :mod:`engine.diffusion.features`: the per-scan feature embedding ``psi(P_i)`` (a fixed descriptor of the
  working scan by default; the ODIN backbone's pooled superpoint features when available);
* :mod:`engine.diffusion.denoiser`: the Transformer denoiser ``D_theta(x_t, t, psi)`` over the set of scans;
* :mod:`engine.diffusion.diffuser`: noise schedule, forward noising and the guided reverse sampling loop;
* :mod:`engine.diffusion.guidance`: the edge loss ``L = sum_ij min(eps_ij, gamma)`` (differentiable) and the
  guidance step it drives;
* :mod:`engine.diffusion.weights`: saving and loading weights (shipped under ``assets/diffusion/``);
* :mod:`engine.diffusion.data`: the training data recipe (synthetic scenes, crops of real scans without
  ground truth) -- never the evaluation scans;
* :mod:`engine.diffusion.train`: the training command (``python -m engine.diffusion.train``).

The pipeline stage is :mod:`engine.stages.diffusion_refinement`.
"""
