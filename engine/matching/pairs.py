"""Candidate pairs: which scans to try to register with each other.

* ``all``: every pair, ``n (n - 1) / 2`` registrations; the default up to ``all_pairs_max_scans`` scans.
* ``knn``: a cheap overlap prior that keeps the number of registrations linear in the number of scans:
  each scan is paired with (1) its ``neighbours`` most similar scans by a rotation-invariant global shape
  descriptor (the normalised mean FPFH histogram of its working copy: room corners look like room
  corners, facades like facades), (2) the scans next to it in acquisition order (sorted names;
  survey stations and RGB-D fragments are numbered as captured), and (3) when prior poses exist, the
  scans whose prior positions are nearest. That is at most ``n * (neighbours + 2 + neighbours)`` pairs.

Pairs are returned as ``(source, target)`` with the target earlier in scan order.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence

import numpy as np

from engine.core.config import CandidatePairsConfig
from engine.matching.preprocess import WorkingScan

log = logging.getLogger(__name__)


def natural_key(name: str) -> list[int | str]:
    """Sort key that orders ``scan2`` before ``scan10``."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def global_descriptor(ws: WorkingScan) -> np.ndarray:
    f = ws.features.astype(np.float64)
    if len(f) == 0:
        return np.zeros(33)
    d = np.sqrt(np.maximum(f, 0)).mean(axis=0)  # Hellinger-style
    n = np.linalg.norm(d)
    return d / n if n > 0 else d


def select_pairs(
    scans: Sequence[WorkingScan], config: CandidatePairsConfig
) -> tuple[list[tuple[str, str]], str]:
    """Candidate pairs and a one-line description of how they were chosen."""
    names = [s.name for s in scans]
    n = len(names)
    order = {nm: i for i, nm in enumerate(names)}
    strategy = config.strategy
    if strategy == "auto":
        strategy = "all" if n <= config.all_pairs_max_scans else "knn"
    if strategy == "all":
        pairs = [(names[j], names[i]) for i in range(n) for j in range(i + 1, n)]
        return pairs, f"all {len(pairs)} pairs of {n} scans"
    chosen: set[tuple[int, int]] = set()

    def add(i: int, j: int) -> None:
        if i != j:
            chosen.add((min(i, j), max(i, j)))

    k = min(config.neighbours, n - 1)
    D = np.stack([global_descriptor(s) for s in scans])
    sim = D @ D.T
    np.fill_diagonal(sim, -np.inf)
    for i in range(n):
        for j in np.argsort(-sim[i], kind="stable")[:k]:
            add(i, int(j))
    seq = sorted(range(n), key=lambda i: natural_key(names[i]))
    for a, b in zip(seq, seq[1:], strict=False):
        add(a, b)
    for a, b in zip(seq, seq[2:], strict=False):
        add(a, b)
    with_prior = [i for i, s in enumerate(scans) if s.prior is not None]
    if config.use_priors and len(with_prior) > 1:
        P = np.stack([np.asarray(scans[i].prior)[:3, 3] for i in with_prior])
        dist = np.linalg.norm(P[:, None] - P[None], axis=2)
        np.fill_diagonal(dist, np.inf)
        for a, i in enumerate(with_prior):
            for b in np.argsort(dist[a], kind="stable")[:k]:
                add(i, with_prior[int(b)])
    out = [(names[j], names[i]) for i, j in sorted(chosen)]
    out.sort(key=lambda p: (order[p[1]], order[p[0]]))
    desc = (
        f"{len(out)} of {n * (n - 1) // 2} pairs by shape similarity (k={k}), scan order"
        + (", prior poses" if config.use_priors and len(with_prior) > 1 else "")
    )
    return out, desc
