"""Choosing and judging a pair's pose among verified candidates, shared by every matcher.

Each matcher refines a few candidate poses and verifies each (:func:`engine.matching.verification.verify`). The
*primary* pose is the best by the verification score with the free-space check; the *fallback* is the best
by overlap alone (what the edge would be if free space were not trusted). The primary pose is accepted or
rejected by :func:`decide`; the others are kept as the result's ``alternatives`` for the GUI and the report.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from engine.core.config import VerificationConfig
from engine.matching.verification import Verdict


@dataclass
class Candidate:
    """A verified candidate pose ``target_from_source``."""

    T: np.ndarray
    verdict: Verdict
    #: the matcher's count of its correspondences that the pose explains
    support: int
    #: resolution level of the verification ("coarse" or "fine")
    level: str = "fine"
    #: the matcher's iteration that proposed it (ODIN's overlap-reintegration round; 0 otherwise)
    iteration: int = 0

    def score(self, use_visibility: bool) -> float:
        return self.verdict.score if use_visibility else self.verdict.overlap


def decide(c: Candidate, verification: VerificationConfig, use_visibility: bool, min_score: float = 0.0,
           support_name: str = "feature support") -> tuple[bool, str]:
    """Accept ``c`` or say why not. ``min_score`` raises ``verification.min_score`` for one matcher."""
    vd = c.verdict
    if vd.overlap < verification.min_overlap:
        return False, f"overlap {vd.overlap:.3f} < {verification.min_overlap}"
    if use_visibility and vd.violation is not None and vd.violation > verification.max_free_space_violation:
        return False, f"free-space violation {vd.violation:.3f} > {verification.max_free_space_violation}"
    if c.support < verification.min_inliers:
        return False, f"{support_name} {c.support} < {verification.min_inliers}"
    floor = max(verification.min_score, min_score)
    if c.score(use_visibility) < floor:
        return False, f"score {c.score(use_visibility):.3f} < {floor}"
    return True, "verified"


@dataclass
class Judgement:
    primary: Candidate
    accepted: bool
    reason: str
    #: metrics to add to the edge's (the free-space-free verdict when the fallback is the primary pose)
    metrics: dict[str, Any]
    alternatives: list[dict[str, Any]]


def judge(finals: Sequence[Candidate], others: Iterable[Candidate], verification: VerificationConfig,
          min_score: float = 0.0, support_name: str = "feature support") -> Judgement:
    """Pick the primary and fallback poses among ``finals`` and judge them; ``others`` (may include
    ``finals``) become the remaining alternatives, in order."""
    primary = max(finals, key=lambda c: (c.score(True), c.support))
    fallback = max(finals, key=lambda c: (c.score(False), c.support))
    accepted, reason = decide(primary, verification, True, min_score, support_name)
    metrics: dict[str, Any] = {}
    alternatives: list[dict[str, Any]] = []
    if fallback is not primary:
        ok_b, reason_b = decide(fallback, verification, False, min_score, support_name)
        alternatives.append(
            {"selection": "overlap", "target_from_source": fallback.T.tolist(), **fallback.verdict.as_metrics(),
             "feature_support": fallback.support, "accepted": ok_b, "reason": reason_b}
        )
    else:
        ok_b, reason_b = decide(primary, verification, False, min_score, support_name)
        metrics["accepted_without_free_space"] = ok_b
        metrics["reason_without_free_space"] = reason_b
    for c in others:
        if c is primary or c is fallback:
            continue
        alternatives.append(
            {"selection": "other", "level": c.level, "target_from_source": c.T.tolist(),
             **c.verdict.as_metrics(), "feature_support": c.support}
        )
    return Judgement(primary, accepted, reason, metrics, alternatives)
