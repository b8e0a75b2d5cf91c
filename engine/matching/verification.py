"""Is a registered pair a true edge? Overlap, free-space consistency and a combined score.

A wrong registration of two scans that do not overlap is often *confident*: indoors, two walls or floors
align with high overlap. Two checks tell such edges apart from true ones:

* **overlap** at the fine resolution, in both directions (fraction of each scan's points with a
  neighbour in the other within the inlier distance);
* **free-space violation** (for scans that are range images from their origin, see
  :mod:`engine.matching.preprocess`): points of one scan, mapped into the other, that lie clearly *in front of*
  the other's observed surface along its lines of sight. The other sensor saw through that space, so it
  must be empty; true alignments violate it rarely (moving objects, noise), wrong ones often.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from engine.core.config import VerificationConfig
from engine.core.geometry import invert, transform_points
from engine.matching.preprocess import WorkingScan


@dataclass
class Verdict:
    overlap_source: float
    overlap_target: float
    overlap: float
    inlier_rmse: float
    violation: float | None  # None when neither scan is a range image
    visible_support: int
    score: float
    accepted: bool
    reason: str

    def as_metrics(self) -> dict[str, float | int | bool | str | None]:
        return {
            "overlap": self.overlap,
            "overlap_source": self.overlap_source,
            "overlap_target": self.overlap_target,
            "inlier_rmse": self.inlier_rmse,
            "free_space_violation": self.violation,
            "visible_support": self.visible_support,
            "score": self.score,
        }


def free_space_counts(observer: WorkingScan, pts: np.ndarray, margin: float,
                      neighbourhood: bool = False) -> tuple[int, int]:
    """(violating, supporting) counts of ``pts`` (in the observer's frame) against its depth map.

    ``neighbourhood``: a point is in free space only when it lies in front of the first surface of its bin and
    of the eight bins around it (:meth:`DepthMap.neighbourhood_ranges`). Where a surface is seen at grazing
    incidence its range changes by metres from one bin to the next (ground 50 m from a terrestrial setup, at
    85-88°), so a point on that very surface can lie metres in front of its own bin's first surface, but not in
    front of the nearer neighbour's."""
    dm = observer.depth_map
    if dm is None or len(pts) == 0:
        return 0, 0
    idx, r = dm.bins(pts)
    d = dm.ranges[idx]
    valid = np.isfinite(d)
    first = dm.neighbourhood_ranges()[idx] if neighbourhood else d
    viol = valid & (r < first - margin)
    sup = valid & (np.abs(r - d) <= margin)
    return int(viol.sum()), int(sup.sum())


def verify(
    source: WorkingScan,
    target: WorkingScan,
    target_from_source: np.ndarray,
    voxel: float,
    fine_voxel: float,
    config: VerificationConfig,
    *,
    level: str = "fine",
) -> Verdict:
    """Score the alignment ``target_from_source`` of two prepared scans."""
    src = source.fine if level == "fine" else source.coarse
    tgt = target.fine if level == "fine" else target.coarse
    tau = fine_voxel * 1.0 if level == "fine" else voxel
    ps = transform_points(target_from_source, src)
    d_s, _ = target.tree(level).query(ps, distance_upper_bound=3 * tau)
    pt = transform_points(invert(target_from_source), tgt)
    d_t, _ = source.tree(level).query(pt, distance_upper_bound=3 * tau)
    in_s, in_t = d_s < tau, d_t < tau
    ov_s, ov_t = float(in_s.mean()), float(in_t.mean())
    overlap = max(ov_s, ov_t)
    both = np.concatenate([d_s[in_s], d_t[in_t]])
    rmse = float(np.sqrt(np.mean(both**2))) if len(both) else float("inf")
    margin = 1.5 * voxel
    v1, s1 = free_space_counts(target, ps, margin)
    v2, s2 = free_space_counts(source, pt, margin)
    ratios = [v / (v + s) for v, s in ((v1, s1), (v2, s2)) if v + s > 0]
    have_vis = target.depth_map is not None or source.depth_map is not None
    violation = max(ratios) if ratios else (0.0 if have_vis else None)
    support = min(s for s, dm in ((s1, target.depth_map), (s2, source.depth_map)) if dm is not None) if have_vis else 0
    vpen = 0.0 if violation is None else min(1.0, violation / max(config.max_free_space_violation, 1e-9))
    score = overlap * (1.0 - vpen)
    if overlap < config.min_overlap:
        accepted, reason = False, f"overlap {overlap:.3f} < {config.min_overlap}"
    elif violation is not None and violation > config.max_free_space_violation:
        accepted, reason = (
            False,
            f"free-space violation {violation:.3f} > {config.max_free_space_violation}",
        )
    elif score < config.min_score:
        accepted, reason = False, f"score {score:.3f} < {config.min_score}"
    else:
        accepted, reason = True, "verified"
    return Verdict(ov_s, ov_t, overlap, rmse, violation, support, score, accepted, reason)
