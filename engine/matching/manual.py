"""Aligning one pair of scans by hand, where the automatic result is wrong or missing.

Two starting points are offered, both refined by the matcher's own fine ICP unless the user says not to:

* **picked point pairs**: at least three points picked on the source scan and the same physical points
  on the target scan (not all on one line); the least-squares rigid fit of the pairs (Kabsch) is the start;
* **the current global poses**: the relative pose the pose graph gives the two scans now, for a pair that
  the global stages already put roughly in place but that pairwise registration rejected or got wrong.

The result is a :class:`~engine.matching.result.PairResult` that the pipeline puts into the graph as the
user's edge for that pair (``Pipeline.set_edge_by_hand``). It carries the fine verification's metrics, so
the user sees the overlap and RMSE of what they made, but it is accepted whatever the verification says:
the user decided. Its correspondences come from the same nearest-neighbour rule as the matchers' edges.
"""

from __future__ import annotations

import json
import logging
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from engine.core.errors import EdgeError, InputFileError
from engine.core.fileio import is_number, read_input_text
from engine.core.geometry import invert, pose_errors, transform_points

log = logging.getLogger(__name__)

#: how a hand alignment started
START_PICKS = "point-pairs"
START_POSES = "global-poses"
START_MATRIX = "matrix"
STARTS = (START_PICKS, START_POSES, START_MATRIX)


def fit_point_pairs(source_points: Any, target_points: Any, *, source: str = "source",
                    target: str = "target") -> tuple[np.ndarray, np.ndarray]:
    """The rigid transform ``target_from_source`` that best maps picked source points onto the picked target
    points (least squares, Kabsch), and each pair's residual distance after the fit.

    Raises ``EdgeError`` (naming the scans) for fewer than three pairs, unequal counts, NaN/inf, or picks
    that do not fix a rotation (all on one line, or all the same point).
    """
    S = np.asarray(source_points, dtype=np.float64).reshape(-1, 3)
    T = np.asarray(target_points, dtype=np.float64).reshape(-1, 3)
    if S.shape != T.shape:
        raise EdgeError(source, target, f"{len(S)} points picked on the source but {len(T)} on the target")
    if len(S) < 3:
        raise EdgeError(source, target, f"{len(S)} point pairs picked; at least 3 are needed")
    if not (np.isfinite(S).all() and np.isfinite(T).all()):
        raise EdgeError(source, target, "a picked point is NaN or inf")
    A, B = S - S.mean(axis=0), T - T.mean(axis=0)
    scale = max(float(np.abs(A).max()), float(np.abs(B).max()), 1e-300)
    for name, M in (("source", A), ("target", B)):
        sv = np.linalg.svd(M / scale, compute_uv=False)
        if sv[1] < 1e-6 * max(sv[0], 1e-300) or sv[0] < 1e-9:
            err = EdgeError(source, target, f"the points picked on the {name} lie on one line; they do not fix "
                            "a rotation")
            err.hint = "Pick at least three points that span a triangle, spread over the overlap."
            raise err
    from engine.matching.classical import kabsch

    R, t = kabsch(S, T)
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, t
    residuals = np.linalg.norm(transform_points(out, S) - T, axis=1)
    return out, residuals


def _correspondences(pipeline: Any, source: str, target: str, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The edge correspondences of a hand alignment: the matchers' nearest-neighbour rule and threshold."""
    from engine.matching.classical import edge_correspondences

    fv = pipeline.resolution.fine_voxel
    return edge_correspondences(pipeline.working[source], pipeline.working[target], T, 2.0 * fv,
                                pipeline.config.pairwise.classical.max_correspondences, pipeline.config.seed)


def align_pair(
    pipeline: Any,
    source: str,
    target: str,
    *,
    source_picks: Any = None,
    target_picks: Any = None,
    start: str | None = None,
    matrix: Any = None,
    refine: bool = True,
) -> Any:
    """Align ``source`` into ``target`` by hand (see the module text); returns a PairResult.

    ``start`` is ``point-pairs`` (needs ``source_picks`` and ``target_picks``, points in each scan's own
    frame), ``global-poses`` or ``matrix`` (``matrix`` is the 4x4 ``target_from_source`` to start from); by
    default the picks when given, else the global poses. ``refine`` runs the matcher's fine ICP from the
    start. Nothing in the pipeline changes.
    """
    from engine.matching.classical import polish, refine_fine
    from engine.matching.result import PairResult
    from engine.matching.verification import verify

    t0 = time.perf_counter()
    for n in (source, target):
        if n not in pipeline.info:
            raise EdgeError(source, target, f"{n!r} is not a scan of this folder")
    if source == target:
        raise EdgeError(source, target, "a pair needs two different scans")
    if start is None:
        start = START_PICKS if source_picks is not None else START_POSES
    if start not in STARTS:
        raise EdgeError(source, target, f"unknown start {start!r} (one of {', '.join(STARTS)})")
    pipeline.prepare()
    s, t = pipeline.working[source], pipeline.working[target]
    res = pipeline.resolution
    cfg = pipeline.config.pairwise.classical
    metrics: dict[str, Any] = {"hand_start": start, "hand_refined": bool(refine)}
    if start == START_PICKS:
        if source_picks is None or target_picks is None:
            raise EdgeError(source, target, "point pairs start: pick points on both scans")
        T0, resid = fit_point_pairs(source_picks, target_picks, source=source, target=target)
        metrics["picked_pairs"] = len(resid)
        metrics["picks_rmse"] = float(np.sqrt(np.mean(resid**2)))
    elif start == START_POSES:
        g = pipeline.graph
        T0 = invert(g.pose(target)) @ g.pose(source)
    else:
        from engine.core.geometry import validate_transform

        if matrix is None:
            raise EdgeError(source, target, "matrix start: no matrix given")
        T0 = validate_transform(np.asarray(matrix, dtype=np.float64), name=f"start of {source} -> {target}")
    T = polish(s, t, refine_fine(s, t, T0, res.voxel, cfg), res.voxel, cfg) if refine else np.asarray(T0, np.float64)
    if refine:
        rot, trans = pose_errors(T, T0)
        metrics["icp_rotation_deg"], metrics["icp_translation"] = rot, trans
    verdict = verify(s, t, T, res.voxel, res.fine_voxel, pipeline.config.pairwise.verification, level="fine")
    src_pts, tgt_pts = _correspondences(pipeline, source, target, T)
    metrics.update(verdict.as_metrics())
    metrics.update({"inlier_count": len(src_pts), "inlier_threshold": 2.0 * res.fine_voxel,
                    "verification": "accepted" if verdict.accepted else f"rejected: {verdict.reason}"})
    how = {START_PICKS: "picked point pairs", START_POSES: "the global poses", START_MATRIX: "a given matrix"}[start]
    reason = f"aligned by hand from {how}" + (" + ICP" if refine else "")
    if not verdict.accepted:
        log.warning("hand alignment %s -> %s: verification would reject it (%s); once applied, it is the user's edge all the same",
                    source, target, verdict.reason)
    return PairResult(
        source=source, target=target, method=f"hand-{start}" + ("+icp" if refine else ""),
        target_from_source=T, accepted=True, reason=reason, source_points=src_pts, target_points=tgt_pts,
        metrics=metrics, seconds=time.perf_counter() - t0,
    )


# ----------------------------------------------------------------------------------- files of picks
#: the columns of a point-pairs file
PAIR_COLUMNS = ("source_x", "source_y", "source_z", "target_x", "target_y", "target_z")
_SPLIT = re.compile(r"[,;\s]+")
_NAME = re.compile(r"#\s*(?P<side>source|target)\s*:\s*(?P<name>.+?)\s*$")


@dataclass(frozen=True)
class PointPairs:
    """Points picked on two scans, row ``k`` of each the same physical point, each in its scan's own frame
    and units. ``source`` / ``target`` are the scan names the file states, if it states them."""

    source_points: np.ndarray
    target_points: np.ndarray
    source: str | None = None
    target: str | None = None

    def for_pair(self, source: str, target: str, path: str | Path = "point pairs") -> tuple[np.ndarray, np.ndarray]:
        """The picks as ``(points on source, points on target)``: swapped when the names the file states
        (one or both) say the pair the other way round; ``InputFileError`` when they name another pair."""
        named = (self.source, self.target)
        if all(n is None or n == want for n, want in zip(named, (source, target), strict=True)):
            return self.source_points, self.target_points
        if all(n is None or n == want for n, want in zip(named, (target, source), strict=True)):
            return self.target_points, self.source_points
        said = f"{self.source or '?'} -> {self.target or '?'}"
        raise InputFileError(path, f"the picks are for {said}, not {source} -> {target}")


def read_point_pairs(path: str | Path) -> PointPairs:
    """Read picked point pairs: one pair per line, six numbers (source x y z, then target x y z) separated by
    commas, semicolons, tabs or spaces. Blank lines and ``#`` comments are skipped, and so is a header line
    of column names (a first line with no number in it). Comments ``# source: NAME`` and ``# target: NAME``
    (what :func:`write_point_pairs` writes) name the scans. A file may hold fewer than the three pairs an
    alignment needs (picks saved to go on with later); the fit says so. ``InputFileError`` names the file and the line of anything else."""
    path = Path(path)
    text = read_input_text(path)
    rows: list[list[float]] = []
    names: dict[str, str] = {}
    header_seen = False
    for no, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#"):
            m = _NAME.match(line)
            if m:
                names.setdefault(m["side"], m["name"])
            continue
        fields = [f for f in _SPLIT.split(line) if f]
        try:
            values = [float(f) for f in fields]
        except ValueError:
            if not rows and not header_seen and not any(is_number(f) for f in fields):  # column names
                header_seen = True
                continue
            raise InputFileError(path, f"not a number in {line!r}", line=no) from None
        if len(values) != 6:
            raise InputFileError(path, f"{len(values)} numbers; a point pair is 6 (source x y z, target x y z)",
                                 line=no)
        if not np.isfinite(values).all():
            raise InputFileError(path, "a coordinate is NaN or inf", line=no)
        rows.append(values)
    if not rows:
        raise InputFileError(path, "no point pairs in it")
    a = np.asarray(rows, dtype=np.float64)
    return PointPairs(a[:, :3], a[:, 3:], names.get("source"), names.get("target"))


def write_point_pairs(path: str | Path, source_points: Any, target_points: Any, source: str, target: str) -> Path:
    """Write picked point pairs in the layout :func:`read_point_pairs` reads (atomically)."""
    from engine.core.fileio import atomic_write_text

    S = np.asarray(source_points, dtype=np.float64).reshape(-1, 3)
    T = np.asarray(target_points, dtype=np.float64).reshape(-1, 3)
    if S.shape != T.shape:
        raise EdgeError(source, target, f"{len(S)} points picked on the source but {len(T)} on the target")
    lines = ["# Wednesday point pairs: each row one physical point, on each scan in its own frame and units",
             f"# source: {source}", f"# target: {target}", ",".join(PAIR_COLUMNS)]
    lines += [",".join(repr(float(v)) for v in (*p, *q)) for p, q in zip(S, T, strict=True)]
    atomic_write_text(path, "\n".join(lines) + "\n")
    return Path(path)


def read_transform(path: str | Path) -> np.ndarray:
    """A 4x4 ``target_from_source`` from a file: JSON (a 4x4 list, or an object with a
    ``target_from_source`` entry) or text with 16 numbers (12 for the top three rows). ``InputFileError``
    names the file when it holds no such matrix; ``InvalidTransformError`` when it is not rigid."""
    from engine.core.geometry import validate_transform

    path = Path(path)
    text = read_input_text(path)
    values: Any
    if text.lstrip().startswith(("{", "[")):
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputFileError(path, f"not valid JSON ({exc.msg})", line=exc.lineno) from None
        values = data.get("target_from_source") if isinstance(data, dict) else data
        if values is None:
            raise InputFileError(path, "no 'target_from_source' entry")
    else:
        lines = [ln.split("#", 1)[0] for ln in text.splitlines()]
        values = [f for ln in lines for f in _SPLIT.split(ln.strip()) if f]
    try:
        M = np.asarray(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputFileError(path, "the matrix holds something that is not a number") from None
    if M.size == 12:
        M = np.concatenate([M, [0.0, 0.0, 0.0, 1.0]])
    if M.size != 16:
        raise InputFileError(path, f"{M.size} numbers; a 4x4 matrix has 16")
    return validate_transform(M.reshape(4, 4), name=str(path))


def record_of(result: Any) -> dict[str, Any]:
    """The JSON record of a hand alignment (the project stores it; the correspondences are recomputed)."""
    return {
        "source": result.source, "target": result.target, "method": result.method,
        "target_from_source": np.asarray(result.target_from_source).tolist(), "reason": result.reason,
        "metrics": {k: v for k, v in result.metrics.items() if isinstance(v, bool | int | float | str) or v is None},
    }


def result_of(pipeline: Any, record: dict[str, Any]) -> Any:
    """The PairResult of a stored hand alignment record; its correspondences come again from the same
    deterministic nearest-neighbour rule (so a reopened project gives the same edge)."""
    from engine.core.geometry import validate_transform
    from engine.matching.result import PairResult

    source, target = str(record["source"]), str(record["target"])
    for n in (source, target):
        if n not in pipeline.info:
            raise EdgeError(source, target, f"{n!r} is not a scan of this folder")
    T = validate_transform(np.asarray(record["target_from_source"], dtype=np.float64),
                           name=f"hand alignment {source} -> {target}")
    pipeline.prepare()
    src_pts, tgt_pts = _correspondences(pipeline, source, target, T)
    return PairResult(source=source, target=target, method=str(record.get("method", "hand")), target_from_source=T,
                      accepted=True, reason=str(record.get("reason", "aligned by hand")), source_points=src_pts,
                      target_points=tgt_pts, metrics=dict(record.get("metrics") or {}))


__all__ = ["fit_point_pairs", "align_pair", "record_of", "result_of", "PointPairs", "read_point_pairs",
           "write_point_pairs", "read_transform", "PAIR_COLUMNS", "STARTS", "START_PICKS", "START_POSES",
           "START_MATRIX"]
