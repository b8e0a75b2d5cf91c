"""The result of registering one candidate pair, shared by all matchers (and cached on disk)."""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from engine.core.fileio import atomic_open
from engine.core.graph import Edge


@dataclass
class PairResult:
    source: str
    target: str
    method: str
    target_from_source: np.ndarray
    accepted: bool
    reason: str
    source_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    target_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    metrics: dict[str, Any] = field(default_factory=dict)
    #: other hypotheses that were verified, best first: [{"target_from_source": 4x4 list, **metrics}]
    alternatives: list[dict[str, Any]] = field(default_factory=list)
    seconds: float = 0.0

    def to_edge(self) -> Edge:
        return Edge(
            source=self.source,
            target=self.target,
            target_from_source=self.target_from_source,
            method=self.method,
            source_points=self.source_points,
            target_points=self.target_points,
            metrics={**self.metrics, "seconds": self.seconds, "alternatives": len(self.alternatives)},
            accepted=self.accepted,
            reason=self.reason,
        )

    # ---------------------------------------------------------------- cache I/O
    def save(self, path: str | Path | io.BytesIO) -> None:
        """Write as an ``.npz`` archive (atomically when ``path`` is a file path)."""
        meta = {
            "source": self.source,
            "target": self.target,
            "method": self.method,
            "accepted": self.accepted,
            "reason": self.reason,
            "metrics": self.metrics,
            "alternatives": self.alternatives,
            "seconds": self.seconds,
        }
        buf = io.BytesIO()
        np.savez(
            buf,
            target_from_source=self.target_from_source,
            source_points=self.source_points,
            target_points=self.target_points,
            meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
        )
        if isinstance(path, io.BytesIO):
            path.write(buf.getvalue())
            return
        with atomic_open(path, "wb") as fh:
            fh.write(buf.getvalue())

    @classmethod
    def load(cls, path: str | Path | io.BytesIO) -> PairResult:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(z["meta"].tobytes().decode())
            return cls(
                source=meta["source"],
                target=meta["target"],
                method=meta["method"],
                target_from_source=z["target_from_source"],
                accepted=meta["accepted"],
                reason=meta["reason"],
                source_points=z["source_points"],
                target_points=z["target_points"],
                metrics=meta["metrics"],
                alternatives=meta["alternatives"],
                seconds=meta["seconds"],
            )
