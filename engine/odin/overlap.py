"""Overlap reintegration: the overlap of the two clouds under an estimated pose, by nearest neighbours,
as per-superpoint scores (fraction of each patch's dense points with a neighbour in the other cloud)
and the anchor masks fed back to the attention (PEAL's 3D overlap prior, repeated ``I`` times in ODIN).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from engine.core.geometry import invert, transform_points


@dataclass
class OverlapEstimate:
    """Per-superpoint overlap scores of both clouds and the overall overlap."""

    source_scores: np.ndarray  # (Np,) in [0, 1]
    target_scores: np.ndarray  # (Nq,)
    source_overlap: float  # fraction of the source's dense points that overlap
    target_overlap: float

    @property
    def overlap(self) -> float:
        return max(self.source_overlap, self.target_overlap)

    def anchors(self, threshold: float) -> tuple[np.ndarray, np.ndarray]:
        """Anchor masks: superpoints whose patch overlaps by at least ``threshold``."""
        return self.source_scores >= threshold, self.target_scores >= threshold


def patch_scores(inside: np.ndarray, point_to_node: np.ndarray, n_nodes: int) -> np.ndarray:
    """Fraction of each superpoint's dense points flagged in ``inside``."""
    cnt = np.bincount(point_to_node, minlength=n_nodes).astype(np.float64)
    hit = np.bincount(point_to_node, weights=inside.astype(np.float64), minlength=n_nodes)
    return np.where(cnt > 0, hit / np.maximum(cnt, 1), 0.0)


def estimate_overlap(
    source_dense: np.ndarray, target_dense: np.ndarray, source_p2n: np.ndarray, target_p2n: np.ndarray,
    n_source_nodes: int, n_target_nodes: int, target_from_source: np.ndarray, radius: float,
    target_tree: cKDTree | None = None, source_tree: cKDTree | None = None,
) -> OverlapEstimate:
    """Overlap of the dense clouds (scan frames) under ``target_from_source``, nearest neighbours within
    ``radius``."""
    tt = target_tree or cKDTree(target_dense)
    st = source_tree or cKDTree(source_dense)
    d_s, _ = tt.query(transform_points(target_from_source, source_dense), distance_upper_bound=radius)
    d_t, _ = st.query(transform_points(invert(target_from_source), target_dense), distance_upper_bound=radius)
    in_s, in_t = d_s < radius, d_t < radius
    return OverlapEstimate(
        patch_scores(in_s, source_p2n, n_source_nodes),
        patch_scores(in_t, target_p2n, n_target_nodes),
        float(in_s.mean()) if len(in_s) else 0.0,
        float(in_t.mean()) if len(in_t) else 0.0,
    )
