"""What every stage shares: status values, the result record, and the pipeline state stages read/write."""

from __future__ import annotations

import enum
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from engine.core.graph import EdgeKey, PoseGraph


class StageStatus(enum.StrEnum):
    PENDING = "pending"
    RUNNING = "running"
    DONE = "done"
    SKIPPED = "skipped"
    FAILED = "failed"
    STALE = "stale"


@dataclass
class StageResult:
    """Common part of every stage's result: its name, wall time, and summary numbers for reports/GUI."""

    stage: str
    seconds: float = 0.0
    summary: dict[str, Any] = field(default_factory=dict)
    #: the global poses as the stage left them (set by the pipeline for the stages after pairwise): what
    #: the next stage starts from, whatever the graph holds later
    poses_after: dict[str, Any] = field(default_factory=dict)


@dataclass
class GlobalState:
    """What the global stages pass along, besides the graph's node poses.

    ``edge_translations`` holds, per enabled edge, the re-estimated world-frame displacement
    ``t_source - t_target`` (positions of the two scan origins in the world), with its inlier count.
    """

    rotations: dict[str, np.ndarray] | None = None
    edge_translations: dict[EdgeKey, np.ndarray] = field(default_factory=dict)
    edge_translation_inliers: dict[EdgeKey, int] = field(default_factory=dict)


@contextmanager
def timed() -> Iterator[dict[str, float]]:
    box: dict[str, float] = {}
    t0 = time.perf_counter()
    try:
        yield box
    finally:
        box["seconds"] = time.perf_counter() - t0


def reference_name(graph: PoseGraph, requested: str | None) -> str:
    """The gauge scan: the requested one if included, else the first included scan."""
    names = graph.included_names()
    if not names:
        raise ValueError("graph has no scans")
    if requested is not None:
        if requested not in graph.nodes:
            from engine.core.errors import ConfigError

            raise ConfigError(f"reference_scan {requested!r} is not a scan of this project")
        if requested in names:
            return requested
    return names[0]
