"""Per-scan feature embeddings ``psi(P_i)`` that condition the denoiser.

Two extractors share one interface (:class:`FeatureExtractor`: a ``name``, a width ``dim`` and a call on a
:class:`engine.matching.preprocess.WorkingScan`):

* ``"descriptor"`` (:class:`DescriptorFeatures`, the default, needs nothing else): a fixed, deterministic
  global descriptor of the working scan -- the mean FPFH histogram (square-rooted, so the three 11-bin
  histograms become Hellinger-normalised fractions) and shape statistics in the scan's own frame (centroid,
  second moments, principal extents, mean range, point count), lengths divided by the scene scale. The
  frame-dependent statistics (centroid, moments) tell the Transformer where each scan's points lie once the
  scan is placed by a pose, which is what relates the poses of overlapping scans.
* ``"odin"`` (:class:`OdinFeatures`): the ODIN KPConv backbone's superpoint features of the scan (mean and
  max pooled), plus the same shape statistics. Used only when :mod:`engine.odin` imports and its weights
  exist (checked at run time by :func:`odin_available`).

A weights file records which extractor (and width) it was trained with; the stage always uses that one
(:func:`make_extractor`), because the denoiser only understands the features it was trained on.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from engine.core.errors import StageError
from engine.matching.preprocess import WorkingScan

log = logging.getLogger(__name__)

STAGE = "diffusion_refinement"

#: width of :func:`shape_statistics`
SHAPE_DIM = 17
#: FPFH width (Open3D layout: three 11-bin histograms, each summing to 100)
FPFH_DIM = 33


class FeatureExtractor(Protocol):
    """What the stage and the training need from a feature extractor."""

    name: str
    dim: int

    def __call__(self, scan: WorkingScan, scale: float, voxel: float) -> np.ndarray:
        """The ``(dim,)`` float32 feature vector of one working scan.

        Parameters
        ----------
        scan:
            The working copy (``coarse`` points, normals, FPFH ``features``).
        scale:
            Scene scale (lengths are divided by it).
        voxel:
            The working voxel the scan was prepared at.
        """
        ...


def shape_statistics(points: np.ndarray, scale: float, range_image: bool) -> np.ndarray:
    """Shape statistics of a cloud in its own frame, lengths in units of ``scale``.

    Returns ``(17,)``: centroid (3), the six distinct entries of the covariance times 12 (a uniform box of
    side ``scale`` gives 1 on the diagonal), principal extents ``sqrt(12 lambda)`` sorted descending (3), mean
    distance of the points from the frame origin (1), ``log10`` of the point count minus 3 (1), the spread of
    the point distances from the origin (1), the range-image flag (1) and a constant 1 (1).
    """
    p = np.asarray(points, np.float64)
    s = float(scale) if scale > 0 else 1.0
    if len(p) == 0:
        out = np.zeros(SHAPE_DIM, np.float32)
        out[-1] = 1.0
        return out
    q = p / s
    c = q.mean(axis=0)
    C = np.cov((q - c).T) if len(q) > 1 else np.zeros((3, 3))
    C = np.atleast_2d(C) * 12.0
    ev = np.sort(np.clip(np.linalg.eigvalsh(C), 0.0, None))[::-1]
    r = np.linalg.norm(q, axis=1)
    out = np.concatenate([
        c,
        [C[0, 0], C[1, 1], C[2, 2], C[0, 1], C[0, 2], C[1, 2]],
        np.sqrt(ev),
        [r.mean(), np.log10(len(p)) - 3.0, r.std(), 1.0 if range_image else 0.0, 1.0],
    ])
    return out.astype(np.float32)


def mean_fpfh(features: np.ndarray) -> np.ndarray:
    """Mean FPFH histogram as square-rooted fractions ``(33,)`` (each 11-bin block of the squares sums to 1)."""
    f = np.asarray(features, np.float64)
    if f.ndim != 2 or f.shape[1] != FPFH_DIM or len(f) == 0:
        return np.zeros(FPFH_DIM, np.float32)
    m = np.clip(f, 0.0, None).mean(axis=0).reshape(3, 11)
    m = m / np.maximum(m.sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(m).reshape(-1).astype(np.float32)


class DescriptorFeatures:
    """The default extractor: mean FPFH + shape statistics (``dim`` = 50). Deterministic, no weights."""

    name = "descriptor"
    dim = FPFH_DIM + SHAPE_DIM

    def __call__(self, scan: WorkingScan, scale: float, voxel: float) -> np.ndarray:
        return np.concatenate([mean_fpfh(scan.features), shape_statistics(scan.coarse, scale, scan.range_image)])


def odin_available(weights: str | Path | None = None) -> tuple[bool, str]:
    """Whether the ODIN backbone can be used now: ``(available, why not)``."""
    try:
        from engine.odin import weights as ow
    except Exception as exc:  # noqa: BLE001 - engine.odin is optional and may be half-built
        return False, f"engine.odin does not import ({type(exc).__name__}: {exc})"
    path = Path(weights) if weights is not None else Path(getattr(ow, "DEFAULT_WEIGHTS", ""))
    if not path.is_file():
        return False, f"ODIN weights {path} not found"
    return True, ""


class OdinFeatures:
    """The ODIN KPConv backbone's superpoint features, mean and max pooled, plus the shape statistics.

    Parameters
    ----------
    weights:
        ODIN weights file (default: the shipped ``assets/odin/odin.pt``).

    Raises
    ------
    StageError
        When :mod:`engine.odin` does not import, its weights are missing, or its interface does not fit.
    """

    name = "odin"

    def __init__(self, weights: str | Path | None = None):
        ok, why = odin_available(weights)
        if not ok:
            raise StageError(STAGE, f"the ODIN feature extractor is not available: {why}")
        try:
            from engine.odin.weights import load_model

            self.net: Any = load_model(weights)
            self.d_model = int(self.net.config.d_model)
        except Exception as exc:  # noqa: BLE001 - the ODIN package is developed separately
            raise StageError(STAGE, f"cannot load the ODIN backbone: {type(exc).__name__}: {exc}") from None
        self.dim = 2 * self.d_model + SHAPE_DIM

    def __call__(self, scan: WorkingScan, scale: float, voxel: float) -> np.ndarray:
        import torch

        try:
            from engine.odin.pyramid import build_pyramid, superpoint_scale

            cfg = self.net.config
            dense = np.asarray(scan.coarse, np.float64)
            s = superpoint_scale(dense / voxel, dense / voxel, 1.0, cfg)
            pyr = build_pyramid(scan.fine, dense, scan.features, voxel, cfg, s)
            with torch.no_grad():
                sp, _ = self.net.backbone(pyr.tensors(), s)
            pooled = torch.cat([sp.mean(0), sp.max(0).values]).double().numpy()
        except Exception as exc:  # noqa: BLE001
            raise StageError(STAGE, f"ODIN features of {scan.name!r} failed: {type(exc).__name__}: {exc}") from None
        return np.concatenate([pooled, shape_statistics(scan.coarse, scale, scan.range_image)]).astype(np.float32)


def make_extractor(name: str, dim: int | None = None) -> FeatureExtractor:
    """The extractor called ``name`` (as recorded in a weights file), checked against the width ``dim``.

    Raises
    ------
    StageError
        For an unknown name, an unavailable extractor or a width that differs from ``dim``.
    """
    ex: FeatureExtractor
    if name == "descriptor":
        ex = DescriptorFeatures()
    elif name == "odin":
        ex = OdinFeatures()
    else:
        raise StageError(STAGE, f"unknown feature extractor {name!r} (known: descriptor, odin)")
    if dim is not None and ex.dim != dim:
        raise StageError(STAGE, f"feature extractor {name!r} gives {ex.dim} values, the weights expect {dim}")
    return ex


def scan_features(extractor: FeatureExtractor, scans: list[WorkingScan], scale: float, voxel: float) -> np.ndarray:
    """``(N, dim)`` features of several scans (checked finite)."""
    F = np.stack([np.asarray(extractor(s, scale, voxel), np.float32).reshape(-1) for s in scans])
    if not np.isfinite(F).all():
        raise StageError(STAGE, f"the {extractor.name} features are not finite")
    return F
