"""Configuration of the ODIN network (stored with the weights) and of its inference.

All lengths are in units of the working voxel ``v`` of :mod:`engine.matching.resolution` (the registration voxel),
so one set of weights serves scans of any scale: the network sees coordinates divided by ``v``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

from engine.core.config import dataclass_from_dict
from engine.core.errors import ConfigError


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of the network. Saved inside every weights file; changing it needs new weights.

    Attributes
    ----------
    level_factors:
        Voxel of each pyramid level in units of ``v``: level 0 is the fine working cloud (input geometry),
        level 1 the dense points (the registration voxel, where FPFH input features live), the last level
        the superpoints.
    neighbours:
        Neighbours kept per KPConv query (nearest first, within the radius).
    conv_radius, conv_sigma:
        KPConv radius and kernel-point influence distance, in voxels of the level the support lies on.
    kernel_points:
        Number of KPConv kernel points (15: a centre and 14 on a shell).
    fpfh_dim:
        Width of the rotation-invariant input descriptor on level 1 (FPFH; 0 disables it).
    fine_dim:
        Channels of the level-0 -> level-1 geometry convolution.
    dims:
        Encoder channels at levels 1, 2, 3.
    dense_dim:
        Channels of the dense (level-1) features used by point matching.
    d_model, heads, ffn_mult:
        Transformer width, heads, feed-forward expansion.
    shared_blocks, stream_a_blocks, stream_b_blocks:
        Attention layers: ``"self"`` (geometric self-attention), ``"cross"``, ``"oneway"`` (non-anchors to
        anchors). ``shared_blocks`` run first on both clouds; then stream A and stream B.
    embed_dim:
        Width of each sinusoidal embedding (distance, angle) of the geometric structure embedding.
    sigma_d:
        Distance scale of the embedding, in superpoint voxels.
    sigma_a_deg, angle_k:
        Angle scale (degrees) and number of nearest neighbours for the triplet angles.
    max_superpoints:
        The superpoint voxel grows (for both clouds) until neither has more superpoints than this.
    patch_size:
        Dense points kept per superpoint patch (nearest to the superpoint).
    denoiser_channels:
        Channels of the three UNet levels of the correlation denoiser.
    diffusion_steps:
        Length ``K`` of the diffusion schedule.
    """

    level_factors: tuple[float, float, float, float] = (0.5, 1.0, 2.0, 4.0)
    neighbours: int = 24
    conv_radius: float = 2.5
    conv_sigma: float = 2.0
    kernel_points: int = 15
    fpfh_dim: int = 33
    fine_dim: int = 16
    dims: tuple[int, int, int] = (64, 128, 128)
    dense_dim: int = 64
    d_model: int = 128
    heads: int = 4
    ffn_mult: int = 2
    shared_blocks: tuple[str, ...] = ("self", "cross", "self")
    stream_a_blocks: tuple[str, ...] = ("oneway", "cross")
    stream_b_blocks: tuple[str, ...] = ("cross",)
    embed_dim: int = 32
    sigma_d: float = 1.0
    sigma_a_deg: float = 15.0
    angle_k: int = 3
    max_superpoints: int = 384
    patch_size: int = 32
    denoiser_channels: tuple[int, int, int] = (8, 16, 32)
    diffusion_steps: int = 50

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        return dataclass_from_dict(cls, data, "ODIN model", tuples=True)


@dataclass(frozen=True)
class InferenceConfig:
    """How a pair is registered with a trained network.

    Attributes
    ----------
    superpoint_correspondences:
        Superpoint correspondences kept (top of the dual-normalised, denoised correlation).
    sinkhorn_iterations:
        Iterations of the log-domain Sinkhorn algorithm on each patch pair.
    mutual_topk:
        ``k`` of the mutual top-k selection of point correspondences in a patch pair.
    confidence_threshold:
        Minimum Sinkhorn assignment probability of a point correspondence.
    acceptance_radius:
        Inlier distance of local-to-global registration, in ``v``.
    refine_iterations:
        Weighted-SVD refinements of the selected hypothesis on its inliers.
    overlap_iterations:
        ``I``: how many times the estimated overlap is fed back as the attention mask (0 = no reintegration).
    overlap_radius:
        Nearest-neighbour distance (in ``v``) under which a dense point counts as overlapping.
    anchor_threshold:
        A superpoint is an anchor when this fraction of its patch overlaps.
    denoise:
        Run the diffusion denoiser on the correlation matrix (off = ablation).
    denoise_steps, denoise_start:
        DDIM steps, and the diffusion step (fraction of ``K``) the observed correlation is noised to.
        The defaults (one step from ``0.1 K``) were chosen on the synthetic validation pairs of the
        training data (never on evaluation data): with the shipped, briefly trained weights, longer
        chains from higher noise levels were no better and cost more.
    hypotheses:
        Distinct pose hypotheses (over all iterations) passed to verification.
    icp:
        Refine each hypothesis with point-to-plane ICP (robust kernel) on the dense clouds (voxel ``v``)
        before verification.
    icp_distance_factor, icp_iterations:
        ICP correspondence distance (in ``v``) and iterations.
    max_correspondences:
        Correspondences stored on the edge.
    threads:
        Torch threads while a pair is registered (restored afterwards); 1 suits the pairwise stage's one
        worker process per core; 0 leaves torch's setting alone.
    """

    superpoint_correspondences: int = 128
    sinkhorn_iterations: int = 30
    mutual_topk: int = 3
    confidence_threshold: float = 0.05
    acceptance_radius: float = 2.0
    refine_iterations: int = 5
    overlap_iterations: int = 1
    overlap_radius: float = 1.0
    anchor_threshold: float = 0.3
    denoise: bool = True
    denoise_steps: int = 1
    denoise_start: float = 0.1
    hypotheses: int = 4
    icp: bool = True
    icp_distance_factor: float = 1.0
    icp_iterations: int = 30
    max_correspondences: int = 4000
    threads: int = 1

    @classmethod
    def from_any(cls, obj: Any = None, **overrides: Any) -> InferenceConfig:
        """From None, a mapping or any object (e.g. a pydantic section) with some of these attribute names;
        unknown attributes of ``obj`` (such as a weights path) are ignored."""
        base: dict[str, Any] = {}
        names = [f.name for f in fields(cls)]
        if obj is not None:
            src = obj if isinstance(obj, dict) else {n: getattr(obj, n) for n in names if hasattr(obj, n)}
            base.update({k: v for k, v in src.items() if k in names and v is not None})
        bad = sorted(set(overrides) - set(names))
        if bad:
            raise ConfigError(f"unknown ODIN inference settings {bad}")
        base.update(overrides)
        return cls(**base)


@dataclass
class LossConfig:
    """Training losses (overlap-aware circle loss as in GeoTransformer, point-matching NLL, denoising)."""

    positive_overlap: float = 0.1
    positive_margin: float = 0.1
    negative_margin: float = 1.4
    positive_optimal: float = 0.1
    negative_optimal: float = 1.4
    log_scale: float = 24.0
    #: radius (in v) under which two dense points are a ground-truth match / overlap
    positive_radius: float = 1.0
    #: ground-truth superpoint correspondences sampled for the point-matching loss
    fine_correspondences: int = 48
    weight_circle: float = 1.0
    weight_fine: float = 1.0
    weight_denoise: float = 1.0
    #: cap of the positive weight of the denoising BCE (ground truth is sparse)
    max_pos_weight: float = 50.0
    extra: dict[str, Any] = field(default_factory=dict)
