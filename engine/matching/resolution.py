"""Working resolution chosen from the data, so one config serves a 15 cm object and a 100 m site.

The registration voxel is a fraction of the median scan extent (default 1/50), at least a few point
spacings, then adjusted until a median scan keeps a workable number of points. Every radius and threshold
of the pairwise and global stages is a multiple of this voxel.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from engine.core.config import ResolutionConfig
from engine.core.fileio import code_digest

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Resolution:
    voxel: float
    fine_voxel: float
    point_spacing: float
    median_extent: float
    source: str  # "auto" or "config"

    def to_dict(self) -> dict[str, float | str]:
        return asdict(self)


def voxel_downsample(points: np.ndarray, voxel: float, *extra: np.ndarray) -> tuple[np.ndarray, ...]:
    """Average the points (and extra per-point float arrays) falling in each voxel. Deterministic:
    output voxels are ordered by their integer key. ``ValueError`` for a voxel that is not a positive number."""
    if not (np.isfinite(voxel) and voxel > 0):
        raise ValueError(f"voxel size {voxel!r}: must be a positive number")
    if len(points) == 0:
        return (points, *extra)
    keys = _voxel_keys(points, voxel)
    _, inv, counts = np.unique(keys, axis=0 if keys.ndim == 2 else None, return_inverse=True, return_counts=True)
    del keys
    inv = inv.reshape(-1)
    out = []
    for arr in (points, *extra):
        acc = np.zeros((len(counts), arr.shape[1]))
        np.add.at(acc, inv, arr)
        out.append(acc / counts[:, None])
    return tuple(out)


def _voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """Each point's voxel as one int64 key (``(N,)``, ordered like the integer coordinates), or as ``(N, 3)``
    integer coordinates where the grid is too large for one int64."""
    keys = np.floor((points - points.min(axis=0)) / voxel).astype(np.int64)
    dims = keys.max(axis=0) + 1
    if float(dims[0]) * float(dims[1]) * float(dims[2]) >= 2.0**62:
        return keys
    return (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]


def occupied_voxels(points: np.ndarray, voxel: float) -> int:
    """How many voxels of side ``voxel`` hold at least one of ``points`` (the size of
    :func:`voxel_downsample`'s output, without averaging anything: about 1 s for 10 M points)."""
    if len(points) == 0:
        return 0
    keys = _voxel_keys(points, voxel)
    if keys.ndim == 2:
        return len(np.unique(keys, axis=0))
    keys.sort()
    return int(1 + np.count_nonzero(keys[1:] != keys[:-1]))


def robust_extent(points: np.ndarray) -> float:
    """Largest side of the 1st-99th percentile box (ignores a few flying points)."""
    lo, hi = np.percentile(points, [1, 99], axis=0)
    return float(np.max(hi - lo))


def point_spacing(points: np.ndarray, rng: np.random.Generator, sample: int = 2000) -> float:
    """Median nearest-neighbour distance, estimated on a random sample of query points."""
    if len(points) < 2:
        return 0.0
    # an unbalanced tree builds about twice as fast on millions of points; the queries are exact either way
    tree = cKDTree(points, balanced_tree=False, compact_nodes=False)
    q = points[rng.choice(len(points), size=min(sample, len(points)), replace=False)]
    d, _ = tree.query(q, k=2)
    return float(np.median(d[:, 1]))


class ResolutionSurvey:
    """What the working resolution is chosen from, gathered one scan at a time, so that scans too large to
    hold together can be read, measured and released one by one.

    Per scan: its robust extent, its point spacing (from one random stream shared by the scans in order)
    and its point count. :meth:`choose` then needs the points of one scan only, the median-sized one.
    Adding the clouds in order and choosing gives exactly :func:`choose_resolution` on all of them.
    """

    def __init__(self, seed: int = 0):
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        self.extents: list[float] = []
        self.spacings: list[float] = []
        #: point count of each surveyed (non-empty) cloud, and its position among all added
        self.counts: list[int] = []
        self.positions: list[int] = []
        self._added = 0
        #: resolutions chosen so far, by their config (a project reopened with the same config needs no points)
        self.chosen: dict[str, dict[str, float | str]] = {}

    def state(self) -> dict[str, Any]:
        """Everything the survey holds, JSON-safe (a project keeps it, so a reopen need not read the scans)."""
        return {"seed": self.seed, "rng": self._rng.bit_generator.state, "extents": self.extents,
                "spacings": self.spacings, "counts": self.counts, "positions": self.positions,
                "added": self._added, "chosen": self.chosen, "code": _code_digest()}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> ResolutionSurvey:
        """The survey :meth:`state` describes (``ValueError``/``KeyError``/``TypeError`` when it is damaged)."""
        survey = cls(int(state["seed"]))
        survey._rng.bit_generator.state = state["rng"]
        survey.extents = [float(v) for v in state["extents"]]
        survey.spacings = [float(v) for v in state["spacings"]]
        survey.counts = [int(v) for v in state["counts"]]
        survey.positions = [int(v) for v in state["positions"]]
        survey._added = int(state["added"])
        if not len(survey.extents) == len(survey.spacings) == len(survey.counts) == len(survey.positions):
            raise ValueError("survey state: lists of different lengths")
        if state.get("code") == _code_digest():  # chosen by this code (else chosen again, from the points)
            for key, value in dict(state.get("chosen", {})).items():
                res = Resolution(**value)
                if not (np.isfinite([res.voxel, res.fine_voxel]).all() and res.voxel > 0 and res.fine_voxel > 0):
                    raise ValueError(f"survey state: a resolution of voxel {res.voxel}")
                survey.chosen[str(key)] = res.to_dict()
        return survey

    @property
    def size(self) -> int:
        """Clouds added (empty ones included)."""
        return self._added

    @staticmethod
    def _key(config: ResolutionConfig) -> str:
        return json.dumps(config.model_dump(mode="json"), sort_keys=True)

    def needs_points(self, config: ResolutionConfig) -> bool:
        """Whether :meth:`choose` needs the median cloud's points for ``config`` (not when the config fixes
        the voxel, or the survey chose for the same config before)."""
        return config.voxel_size is None and self._key(config) not in self.chosen

    def add(self, points: np.ndarray, extent: float | None = None) -> None:
        """Survey one cloud (``extent``: its :func:`robust_extent`, when already known)."""
        i, self._added = self._added, self._added + 1
        self.chosen.clear()  # chosen from fewer clouds
        if len(points) == 0:
            return
        self.extents.append(robust_extent(points) if extent is None else float(extent))
        self.spacings.append(point_spacing(points, self._rng))
        self.counts.append(len(points))
        self.positions.append(i)

    def median_position(self) -> int:
        """Position (among all added clouds) of the median-sized cloud, whose points :meth:`choose` needs."""
        if not self.counts:
            raise ValueError("no points to choose a resolution from")
        return self.positions[int(np.argsort(self.counts)[len(self.counts) // 2])]

    def choose(self, config: ResolutionConfig, median_cloud: np.ndarray | None = None) -> Resolution:
        """The working resolution; ``median_cloud``: the points of :meth:`median_position`'s cloud (not needed
        when :meth:`needs_points` says so). Repeatable: it draws nothing at random, and keeps what it chose in
        :attr:`chosen`."""
        if not self.counts:
            raise ValueError("no points to choose a resolution from")
        if median_cloud is not None and len(median_cloud) != self.counts[self.positions.index(self.median_position())]:
            raise ValueError("choose needs the points of the median-sized cloud")
        known = self.chosen.get(self._key(config))
        if known is not None:
            res = Resolution(**known)  # type: ignore[arg-type]
            log.info("working resolution (%s, as chosen before): voxel %.4g, fine voxel %.4g", res.source,
                     res.voxel, res.fine_voxel)
            return res
        ext = float(np.median(self.extents))
        spacing = float(np.median(self.spacings))
        if config.voxel_size is not None:
            v = float(config.voxel_size)
            src = "config"
        else:
            if median_cloud is None:
                raise ValueError("choose needs the points of the median-sized cloud")
            v = max(ext * config.extent_fraction, config.min_spacing_factor * spacing)
            if not v > 0:
                raise ValueError("no working voxel: the median scan extent and point spacing are both 0 (scans "
                                 "whose points nearly all coincide)")
            # keep a median scan within [min_points, max_points] after downsampling: counted on all its points
            # (a subsample's count, scaled up by the sampling fraction, overstates it wherever voxels hold many
            # points: 102,000 for the 8,200 voxels of a 10 M-point terrestrial setup at 0.93 m)
            for _ in range(12):
                n = occupied_voxels(median_cloud, v)
                if n < config.min_points and v > spacing:
                    v *= 0.8
                elif n > config.max_points:
                    v *= 1.25
                else:
                    break
            src = "auto"
        res = Resolution(
            voxel=v, fine_voxel=v * config.fine_factor, point_spacing=spacing, median_extent=ext, source=src
        )
        log.info(
            "working resolution (%s): voxel %.4g, fine voxel %.4g (point spacing %.4g, median extent %.4g)",
            src, res.voxel, res.fine_voxel, spacing, ext,
        )
        self.chosen[self._key(config)] = res.to_dict()
        return res


def _code_digest() -> str:
    """A digest of this module: resolutions chosen by other code are chosen again."""
    return code_digest(__name__)


def choose_resolution(
    clouds: Sequence[np.ndarray], config: ResolutionConfig, seed: int = 0
) -> Resolution:
    """Pick the working voxel for a set of scans (each ``(N, 3)``)."""
    survey = ResolutionSurvey(seed)
    for c in clouds:
        survey.add(c)
    if not survey.counts:
        raise ValueError("no points to choose a resolution from")
    return survey.choose(config, clouds[survey.median_position()])
