"""Pipeline configuration: one pydantic model per stage, composed into :class:`PipelineConfig`.

The config actually used is written next to every result (``OUT_DIR/config.yaml``);
``wednesday dump-config`` prints the defaults. Unknown keys are errors, so a typo never passes silently.
"""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from engine.core.errors import ConfigError

#: Stage names, in pipeline order. Used by ``--skip`` and in every file and message.
STAGE_NAMES: tuple[str, ...] = (
    "pairwise",
    "spanning_tree",
    "rotation_averaging",
    "translation_reestimation",
    "translation_averaging",
    "diffusion_refinement",
)

#: settings of ``pairwise`` that say where the pairs run, not what comes out: changing them makes no stage stale
DISPATCH_FIELDS: tuple[str, ...] = ("scheduler", "ship_scans")


_D = TypeVar("_D")


def dataclass_from_dict(cls: type[_D], data: dict[str, Any], what: str, tuples: bool = False) -> _D:
    """A settings dataclass from a mapping (e.g. read back from a weights file), refusing unknown keys with
    a :class:`ConfigError` that names ``what`` they are settings of; ``tuples``: lists become tuples."""
    known = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    bad = sorted(set(data) - known)
    if bad:
        raise ConfigError(f"unknown {what} settings {bad}")
    values = {k: tuple(v) if tuples and isinstance(v, list) else v for k, v in data.items()}
    return cls(**values)


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


class ResolutionConfig(_Section):
    """Working resolution. ``voxel_size`` null means automatic from the data (point spacing and extent)."""

    voxel_size: float | None = Field(None, gt=0, description="registration voxel size in scan units; null = auto")
    extent_fraction: float = Field(
        1.0 / 50.0, gt=0, description="auto voxel = this fraction of the median scan extent ..."
    )
    min_spacing_factor: float = Field(2.0, gt=0, description="... but at least this many point spacings")
    min_points: int = Field(2500, ge=100, description="auto voxel shrinks until a median scan keeps this many points")
    max_points: int = Field(25000, ge=1000, description="auto voxel grows until a median scan keeps at most this many")
    fine_factor: float = Field(0.5, gt=0, le=1, description="fine (ICP / verification) voxel as a fraction of voxel")


class CandidatePairsConfig(_Section):
    """Which pairs to register."""

    strategy: Literal["all", "auto", "knn"] = Field(
        "auto", description="all pairs; knn by a global shape descriptor; auto = all up to all_pairs_max_scans"
    )
    all_pairs_max_scans: int = Field(40, ge=2)
    neighbours: int = Field(10, ge=1, description="knn: candidate partners per scan (registered pairs ~ n*k)")
    use_priors: bool = Field(True, description="knn: also pair scans whose prior poses put them close together")
    spatial_rounds: int = Field(
        2, ge=0, description="knn: rounds of adding the pairs that the provisional poses put next to each other"
    )


class VerificationConfig(_Section):
    """The decision whether a registered pair really overlaps (true edge) or is a confident mistake."""

    min_overlap: float = Field(0.10, ge=0, le=1, description="min fraction of the smaller scan within inlier distance")
    max_free_space_violation: float = Field(
        0.15, ge=0, le=1, description="max fraction of overlapping points seen through the other scan's surface"
    )
    min_inliers: int = Field(
        30, ge=3, description="min feature matches explained by the transform (weaker direction)"
    )
    free_space: Literal["auto", "on", "off"] = Field(
        "auto",
        description="use the free-space check; auto = only if the cycle-consistent edges confirm the data fit it",
    )
    max_layering: float = Field(
        0.3, ge=0, le=1, description="visibility checks need scans that are range images from their origin"
    )
    min_score: float = Field(0.0, description="min combined confidence score to accept an edge")


class ClassicalMatcherConfig(_Section):
    """FPFH features, hypotheses ranked by second-order spatial compatibility (SC^2, deterministic: no random
    sampling), point-to-plane ICP of the best distinct ones, verification (engine.matching.classical)."""

    normal_radius_factor: float = Field(2.0, gt=0, description="normal estimation radius / voxel")
    feature_radius_factor: float = Field(5.0, gt=0, description="FPFH radius / voxel")
    ransac_iterations: int = Field(
        100_000, ge=100, description="not used: the hypotheses come from SC^2, not random sampling (kept so that "
        "configs of earlier versions load)",
    )
    ransac_confidence: float = Field(0.999, gt=0, lt=1, description="not used (see ransac_iterations)")
    ransac_distance_factor: float = Field(
        1.5, gt=0, description="inlier distance of feature correspondences / voxel (SC^2 compatibility, support)"
    )
    hypotheses: int = Field(8, ge=1, description="distinct hypotheses refined and verified per pair")
    icp_distance_factor: float = Field(2.0, gt=0, description="coarse ICP max correspondence distance / voxel")
    icp_fine_distance_factor: float = Field(1.0, gt=0, description="fine ICP distance / voxel (on the fine cloud)")
    icp_final_distance_factor: float = Field(
        0.5, gt=0, description="last, robust (Tukey) ICP pass distance / voxel (on the fine cloud)"
    )
    icp_iterations: int = Field(40, ge=1)
    polish: Literal["gicp", "none"] = Field(
        "gicp", description="last refinement of an accepted pair: generalized ICP at icp_final_distance_factor "
        "voxels on the fine clouds (none: keep the point-to-plane result)",
    )
    max_correspondences: int = Field(4000, ge=10, description="correspondences stored per edge")
    fine_support_fraction: float = Field(
        0.5, ge=0, le=1, description="a hypothesis goes on to the fine ICP (and to its second, robust pass) only "
        "with a feature support of at least this fraction of verification.min_inliers (0: every hypothesis)",
    )


class OdinMatcherConfig(_Section):
    """ODIN: the learned, overlap-aware, diffusion-denoised matcher (engine.odin)."""

    weights: str | None = Field(None, description="weights file; null = the shipped assets/odin/odin.pt")
    overlap_iterations: int = Field(1, ge=0, description="overlap reintegration rounds (I)")
    denoise: bool = Field(True, description="diffusion denoising of the superpoint correlation matrix")
    denoise_steps: int = Field(1, ge=1)
    denoise_start: float = Field(0.1, gt=0, le=1, description="noise level the denoising starts from (of K)")
    superpoint_correspondences: int = Field(128, ge=1)
    hypotheses: int = Field(4, ge=1, description="distinct poses refined by ICP and verified")
    icp: bool = Field(True, description="refine the network's poses with point-to-plane ICP")
    max_correspondences: int = Field(4000, ge=10, description="correspondences stored per edge")
    threads: int = Field(1, ge=0, description="torch threads per worker (0 = torch's default)")
    min_score: float = Field(
        0.2, description="ODIN edges need at least this verification score (on top of verification.min_score): "
        "calibrated on self-made synthetic rooms, where it keeps 51 of 52 correct accepted edges and 1 of 6 wrong",
    )


class PairwiseConfig(_Section):
    matcher: Literal["classical", "odin"] = Field(
        "classical", description="classical (FPFH + SC2 + ICP; better on the real benchmarks) or odin (learned)"
    )
    candidates: CandidatePairsConfig = Field(default_factory=CandidatePairsConfig)
    classical: ClassicalMatcherConfig = Field(default_factory=ClassicalMatcherConfig)
    odin: OdinMatcherConfig = Field(default_factory=OdinMatcherConfig)
    verification: VerificationConfig = Field(default_factory=VerificationConfig)
    workers: int = Field(0, ge=0, description="worker processes; 0 = number of CPU cores")
    scheduler: str | None = Field(
        None, description="Dask scheduler that registers the pairs: tcp://host:port, local:N (a local cluster of N "
        "worker processes) or pool (the local process pool); null = $WEDNESDAY_SCHEDULER, else the local pool. "
        "The results are the same", json_schema_extra={"placeholder": "local process pool"},
    )
    ship_scans: bool = Field(
        False, description="with a scheduler: send the working copies to the workers instead of having them read "
        "the files (automatic when a worker cannot read them)",
    )
    cache: bool = Field(True, description="reuse pair results cached under the output folder")
    reconnect_without_free_space: bool = Field(
        True, description="when the accepted pairs leave groups of scans unconnected, join each group by its "
        "strongest pair that only the free-space check refused (a range image's free space is an approximation "
        "for fused RGB-D fragments); such a join is a weak join: checked, flagged and named like any other",
    )

    @field_validator("scheduler")
    @classmethod
    def _scheduler_address(cls, v: str | None) -> str | None:
        from engine.core.distributed import normalize_scheduler

        return normalize_scheduler(v)


class SpanningTreeConfig(_Section):
    weight: Literal["score", "inliers", "overlap"] = Field("score", description="edge weight maximised by the tree")
    verify_merges: bool = Field(
        True, description="choose between conflicting bridges by the evidence of all scan pairs they align"
    )
    disable_inconsistent: bool = Field(True, description="disable (flag) edges that contradict the tree")
    inconsistent_rotation_deg: float = Field(
        25.0, gt=0, description="an edge contradicts the tree beyond this (loop drift stays below it)"
    )
    inconsistent_translation_factor: float = Field(25.0, gt=0, description="translation tolerance / voxel")


class RotationAveragingConfig(_Section):
    method: Literal["l1_irls", "shonan"] = Field(
        "l1_irls", description="L1 + IRLS (robust); shonan = gtsam Shonan averaging (Gaussian, not robust)"
    )
    l1_iterations: int = Field(20, ge=0)
    irls_iterations: int = Field(40, ge=0)
    kernel: Literal["cauchy", "geman_mcclure", "huber"] = "cauchy"
    kernel_scale_deg: float = Field(5.0, gt=0, description="robust kernel scale on the rotation residual (max)")
    adaptive_scale: bool = Field(
        True, description="shrink the scale to 3 robust sigmas of the residuals (not below min_kernel_scale_deg)"
    )
    min_kernel_scale_deg: float = Field(0.3, gt=0)
    gnc_start_scale_deg: float = Field(
        30.0, gt=0, description="graduated non-convexity: IRLS starts at this scale and shrinks to the target"
    )
    gnc_decay: float = Field(0.7, gt=0, le=1, description="scale factor per IRLS iteration until the target")
    tolerance: float = Field(1e-9, gt=0)
    edge_prior: Literal["uniform", "overlap"] = Field(
        "uniform", description="prior weight of each edge in rotation and translation averaging: uniform, or "
        "overlap (the pair's verified overlap over overlap_prior_full, at least overlap_prior_floor: edges of "
        "small overlap are the noisy ones)")
    overlap_prior_full: float = Field(0.5, gt=0, le=1, description="overlap from which an edge has full prior weight")
    overlap_prior_floor: float = Field(0.1, gt=0, le=1, description="smallest prior weight under edge_prior overlap")


class TranslationReestimationConfig(_Section):
    method: Literal["bnb", "exhaustive_ransac"] = "bnb"
    epsilon_factor: float = Field(2.0, gt=0, description="inlier radius epsilon / voxel")
    max_zoom_levels: int = Field(20, ge=1, description="cells stop splitting at epsilon / 2**levels")
    max_work_pairs: int = Field(2_000_000, ge=1000, description="work limit per zoom level (cell, sphere) pairs")
    bias_correction: bool = Field(
        True, description="subtract the inliers' mean residual under the edge's own transform (the sampling "
        "bias of nearest-neighbour correspondences) from the least-squares fit",
    )


class TranslationAveragingConfig(_Section):
    loss_scale_factor: float = Field(2.0, gt=0, description="soft-L1 scale / voxel")
    truncation_factor: float = Field(20.0, gt=0, description="residuals beyond this many voxels add a constant")
    max_iterations: int = Field(200, ge=1)
    information: Literal["isotropic", "correspondences"] = Field(
        "correspondences", description="weigh each edge's residual alike in every direction, or by the translation "
        "information of its correspondences (a pair that overlaps on a wall or a corridor is not trusted along it)",
    )
    information_floor: float = Field(
        0.01, gt=0, le=1, description="smallest eigenvalue of an edge's information metric, relative to its largest",
    )


class DiffusionRefinementConfig(_Section):
    """Diffusion refinement of the global poses, guided by the edge loss (engine.stages.diffusion_refinement)."""

    weights: str | None = Field(None, description="denoiser weights file; null = the shipped assets/diffusion/diffusion.pt")
    gamma_factor: float = Field(3.0, gt=0, description="edge loss truncation gamma / voxel")
    guidance_scale: float = Field(
        1000.0, ge=0,
        description="guidance strength s: the edge loss enters each guided step as s * L / voxel against the "
        "denoiser's Gaussian prior; large = each guided estimate is close to a local minimum of L; 0 = none",
    )
    start_step: int | None = Field(
        None, ge=1,
        description="the previous poses are noised to this step of the schedule, then denoised to 0; "
        "null = the step whose noise moves points by about start_noise_voxels",
    )
    start_noise_voxels: float = Field(
        0.5, gt=0, description="automatic start_step: noise level sigma = this * voxel / scene scale"
    )
    guidance_from_step: int | None = Field(
        None, ge=1, description="guide the reverse steps t <= this; null = every step from start_step"
    )
    guidance_iterations: int = Field(3, ge=1, description="Newton iterations of each guided step")
    eta: float = Field(
        0.0, ge=0, le=1, description="reverse-step stochasticity: 0 = deterministic DDIM, 1 = ancestral DDPM sampling"
    )
    dense_check: bool = Field(
        True,
        description="accept a refinement only if it also keeps or improves the dense fit of the enabled edges: "
        "point-to-plane residuals of the fine clouds, correspondences re-found under the poses (the edge loss "
        "uses the pairwise stage's correspondences, which the guidance can over-fit)",
    )


class JoinCheckConfig(_Section):
    """The check of weak joins after the global stages (engine.app.joins): groups of scans held together by a
    few edges, verified by the other pairs across them. It changes no pose; it flags."""

    enabled: bool = Field(True, description="check the joins after the last global stage")
    max_cut_edges: int = Field(
        3, ge=1, description="a join is checked when at most this many used edges hold its two groups together",
    )
    min_support: int = Field(
        1, ge=1, description="other overlapping pairs across a join that must verify for it to count as supported",
    )
    min_overlap: float = Field(
        0.10, gt=0, le=1, description="fraction of the smaller scan within a voxel (normals agreeing) for a pair "
        "across a join to count",
    )
    min_conditioning: float = Field(
        0.01, ge=0, le=1, description="smallest / largest eigenvalue of a supporting pair's point-to-plane "
        "information: a shared plane alone (floor, wall) constrains three of six motions and does not count",
    )
    normal_angle_deg: float = Field(30.0, gt=0, le=90, description="normals of overlapping points agree within this")
    contradiction_factor: float = Field(
        2.0, ge=1, description="a pair across a join contradicts it when its free-space violation exceeds this "
        "multiple of verification.max_free_space_violation (pairs across joins overlap little, so their violation "
        "is noisier than an edge's)",
    )
    max_pairs: int = Field(60, ge=1, description="pairs verified per join, nearest first")
    min_rival_edges: int | None = Field(
        2, ge=2, description="overruled verified edges that must agree on another place for a group of scans to "
        "flag its join as contested (engine.app.rivals); null: no rival check",
    )
    rival_angle_deg: float = Field(5.0, gt=0, le=90, description="overruled edges agree on a rival placement when "
                                   "their corrections differ by less than this rotation")
    rival_shift_voxels: float = Field(4.0, gt=0, description="... and move each other's scans to within this many "
                                      "voxels")


class TolerancesConfig(_Section):
    """The tolerances a survey is checked against after the run (engine.app.quality): each value beyond one
    fails the check (report, GUI, ``wednesday align`` exit code 4). ``null``: not checked."""

    max_rotation_sigma_deg: float | None = Field(None, gt=0, description="largest 1-sigma rotation uncertainty of a pose")
    max_position_sigma: float | None = Field(
        None, gt=0, description="largest 1-sigma position uncertainty of a pose at its scan's centroid (scan units)"
    )
    max_edge_rmse: float | None = Field(None, gt=0, description="largest RMSE of a used edge under the final poses (scan units)")
    max_loop_rotation_deg: float | None = Field(None, gt=0, description="largest rotation misclosure of a loop of used edges")
    max_loop_translation: float | None = Field(
        None, gt=0, description="largest translation misclosure of a loop, at its first scan's centroid (scan units)"
    )


class PipelineConfig(_Section):
    """Everything that determines a result. Same inputs + same config = same poses."""

    seed: int = 0
    reference_scan: str | None = Field(None, description="scan whose pose fixes the gauge; null = the first")
    disconnected: Literal["error", "largest_component"] = "error"
    excluded_scans: list[str] = Field(
        default_factory=list,
        description="scans left out of the alignment by the user (kept in the project, their pairs unused)",
    )
    units_check: bool = Field(True, description="refuse a scan whose size is off by a units-like factor")
    levelled: Literal["auto", "on", "off"] = Field(
        "auto", description="register heading and translation only (4 DoF), for setups levelled by the "
        "scanner's compensator: on refuses a scan off level, naming it; auto is on when every scan's pose or "
        "data says it is levelled (engine.matching.level), else 6 DoF with the reason logged",
    )
    sensor_origins: dict[str, tuple[float, float, float]] = Field(
        default_factory=dict,
        description="per scan, the sensor's position in the scan's own frame (scan units), for the free-space "
        "check and the normals; overrides the file's (PTX header, E57 pose); a scan not listed uses the file's, "
        "else its frame origin",
    )
    check_links: float = Field(
        0.0, ge=0, lt=1, description="share of the enabled edges held out of the global stages (seeded, never a "
        "bridge the graph needs), whose residuals under the final poses check the result independently",
    )
    units: Literal["m", "cm", "mm", "ft", "us-ft", "in"] | None = Field(
        None, description="length unit of the scans' coordinates, for labels and files (null: what the files "
        "say, else metres); no computation depends on it",
    )
    skip: list[str] = Field(default_factory=list, description="stages to skip (their input passes through)")
    stages: list[str] = Field(
        default_factory=lambda: [
            "pairwise", "spanning_tree", "rotation_averaging", "translation_reestimation", "translation_averaging",
        ],
        description="stages to run, in order",
    )
    resolution: ResolutionConfig = Field(default_factory=ResolutionConfig)
    pairwise: PairwiseConfig = Field(default_factory=PairwiseConfig)
    spanning_tree: SpanningTreeConfig = Field(default_factory=SpanningTreeConfig)
    rotation_averaging: RotationAveragingConfig = Field(default_factory=RotationAveragingConfig)
    translation_reestimation: TranslationReestimationConfig = Field(default_factory=TranslationReestimationConfig)
    translation_averaging: TranslationAveragingConfig = Field(default_factory=TranslationAveragingConfig)
    diffusion_refinement: DiffusionRefinementConfig = Field(default_factory=DiffusionRefinementConfig)
    joins: JoinCheckConfig = Field(default_factory=JoinCheckConfig)
    tolerances: TolerancesConfig = Field(default_factory=TolerancesConfig)

    @field_validator("skip", "stages")
    @classmethod
    def _known_stages(cls, v: list[str]) -> list[str]:
        bad = [s for s in v if s not in STAGE_NAMES]
        if bad:
            raise ValueError(f"unknown stage(s) {bad}; known: {list(STAGE_NAMES)}")
        return v

    # ------------------------------------------------------------------ YAML
    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)

    def save(self, path: str | Path) -> None:
        from engine.core.fileio import atomic_write_text

        atomic_write_text(path, self.to_yaml())

    @classmethod
    def from_dict(cls, data: dict[str, Any], path: str | Path | None = None) -> PipelineConfig:
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            msgs = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors())
            raise ConfigError(msgs, path) from None

    @classmethod
    def load(cls, path: str | Path) -> PipelineConfig:
        from engine.core.fileio import read_input_text

        path = Path(path)
        text = read_input_text(path, lambda reason: ConfigError(reason, path))
        try:
            data = yaml.safe_load(text) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"not valid YAML: {exc}", path) from None
        except RecursionError:
            raise ConfigError("not valid YAML for a configuration: nested too deeply", path) from None
        if not isinstance(data, dict):
            raise ConfigError("top level must be a mapping", path)
        return cls.from_dict(data, path)

    def section(self, stage: str) -> _Section:
        return getattr(self, stage)
