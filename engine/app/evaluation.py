"""Accuracy of estimated poses against ground truth.

For every pair of scans ``(a, b)`` present in both files, the relative pose derived from the absolute
poses, ``inv(T_a) @ T_b``, is compared with the ground truth one: rotation error (degrees, angle of the
difference) and translation error (scan units). Registration recall at a threshold pair is the fraction of
pairs within both thresholds. Gauge and world frame do not matter.

The translation error depends on where each scan's frame origin lies: a scan whose origin is far from its
points turns a small rotation error into a large one. Given the scans' points, :func:`evaluate` also gives a
frame-independent **point error** per pair: the RMS displacement of both scans' points under the estimated
against the true relative pose (each scan's points moved into the other's frame), computed exactly from
each scan's point mean and second moment.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from engine.core.errors import UsageError
from engine.core.geometry import invert, pose_errors, validate_transform


@dataclass
class PairError:
    a: str
    b: str
    rotation_deg: float
    translation: float
    #: RMS displacement of both scans' points under the estimated against the true relative pose (scan
    #: units); None when the scans' points were not given
    point_rms: float | None = None


@dataclass
class EvalReport:
    pairs: int
    scans: int
    missing: list[str]
    rotation_mean_deg: float
    rotation_median_deg: float
    rotation_max_deg: float
    translation_mean: float
    translation_median: float
    translation_max: float
    scene_size: float | None
    recall: dict[str, float] = field(default_factory=dict)
    units: str = "m"
    errors: list[PairError] = field(default_factory=list)
    #: scans of the estimate that the ground truth does not have (not scored); ``missing``: ground-truth
    #: scans the estimate does not have
    not_in_gt: list[str] = field(default_factory=list)
    #: why the run that wrote the estimate did not finish (its poses.json says ``"complete": false``), or None
    unfinished: str | None = None
    #: the point error over the pairs (:attr:`PairError.point_rms`): mean, median, max; None without points
    point_rms_mean: float | None = None
    point_rms_median: float | None = None
    point_rms_max: float | None = None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["errors"] = [asdict(e) for e in self.errors]
        return d

    def lines(self) -> list[str]:
        u = self.units
        out = []
        if self.unfinished is not None:
            out.append(f"warning: the estimate is from a run that did not finish ({self.unfinished}): its poses are "
                       "not an alignment")
        out.append(f"scans: {self.scans} (pairs: {self.pairs})")
        if self.missing:
            n = len(self.missing)
            out.append(f"warning: {n} of the {self.scans + n} ground-truth scans {'is' if n == 1 else 'are'} missing "
                       f"from the estimate, not scored: {_names(self.missing)}")
        if self.not_in_gt:
            n = len(self.not_in_gt)
            out.append(f"note: {n} of the {self.scans + n} estimated scans {'is' if n == 1 else 'are'} not in the "
                       f"ground truth, not scored: {_names(self.not_in_gt)}")
        out += [
            f"rotation error    mean {self.rotation_mean_deg:8.3f} deg   median {self.rotation_median_deg:8.3f} deg"
            f"   max {self.rotation_max_deg:8.3f} deg",
            f"translation error mean {self.translation_mean:8.4f} {u}     median {self.translation_median:8.4f} {u}"
            f"     max {self.translation_max:8.4f} {u}",
        ]
        if self.point_rms_mean is not None:
            out.append(f"point error       mean {self.point_rms_mean:8.4f} {u}     median {self.point_rms_median:8.4f} {u}"
                       f"     max {self.point_rms_max:8.4f} {u}   (RMS displacement of the scans' points)")
        if self.scene_size:
            out.append(f"scene size (bounding-box diagonal): {self.scene_size:.4f} {u}")
        for k, v in self.recall.items():
            out.append(f"registration recall @ {k}: {v:.3f}")
        return out


def _names(names: list[str], most: int = 20) -> str:
    """Names for a message: the first ``most``, then how many more."""
    shown = ", ".join(names[:most])
    return shown + (f" and {len(names) - most} more" if len(names) > most else "")


@dataclass
class PosesFile:
    """A poses file as read by :func:`read_poses`: the poses, their units, and what the file says about the
    run that wrote it."""

    path: Path
    poses: dict[str, np.ndarray]
    units: str = "m"
    #: why the run that wrote the file did not finish (its ``"complete": false``, written by a cancelled or
    #: failed run: the poses are not an alignment), or None (finished, or a file that does not say)
    unfinished: str | None = None
    #: scans the file marks ``"included": false`` (left out of the alignment; their poses are the last
    #: they had)
    left_out: list[str] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        return self.unfinished is None


def read_poses_document(path: str | Path) -> Any:
    """The parsed JSON of a poses or ground-truth file; a ``UsageError`` naming the file when it cannot be
    read (missing, not UTF-8 text, not JSON, nested too deeply)."""
    from engine.core.fileio import read_input_text

    path = Path(path)
    text = read_input_text(path, lambda reason: UsageError(reason, path))
    try:
        return json.loads(text)
    except RecursionError:
        raise UsageError("not a poses file: its JSON is nested too deeply", path) from None
    except ValueError as exc:  # json.JSONDecodeError, or an integer of more digits than Python converts
        raise UsageError(f"cannot read poses: not valid JSON ({exc})", path) from None


def read_poses(path: str | Path) -> PosesFile:
    """Read a ``poses.json`` or a ground-truth file (see :func:`load_poses`) with what it says about the run
    that wrote it: ``unfinished`` (``"complete": false``) and the scans it marks not included."""
    path = Path(path)
    return _parse(read_poses_document(path), path)


def load_poses(path: str | Path) -> tuple[dict[str, np.ndarray], str]:
    """Read ``poses.json`` (``{"scans": [{"name", "world_from_scan"}]}``, or ``site_from_scan`` as a
    georeferenced export writes it) or a GT file
    (``{"world_from_scan": {name: 4x4}}``). Returns the poses and the units. Every problem of the file is a
    ``UsageError`` or an ``InvalidTransformError`` naming the file (and the entry)."""
    pf = read_poses(path)
    return pf.poses, pf.units


def parse_poses(data: Any, path: Path) -> tuple[dict[str, np.ndarray], str]:
    """The poses and units of an already parsed poses document (see :func:`load_poses`); ``path`` names it
    in errors."""
    pf = _parse(data, Path(path))
    return pf.poses, pf.units


_LAYOUT = "expected {\"scans\": [{\"name\": ..., \"world_from_scan\": 4x4}, ...]} or {\"world_from_scan\": {name: 4x4}}"


def _kind(v: Any) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "true/false", type(None): "null"}.get(
        type(v), "a number" if isinstance(v, int | float) else type(v).__name__)


def _parse(data: Any, path: Path) -> PosesFile:
    if not isinstance(data, dict):
        raise UsageError(f"{_LAYOUT}, got {_kind(data)}", path)
    units = data.get("units")
    if units is None:
        units = "m"
    elif not isinstance(units, str):
        raise UsageError(f"\"units\" must be a string such as \"m\", got {_kind(units)}", path)
    unfinished = None
    if data.get("complete") is False:
        why = data.get("unfinished")
        unfinished = why if isinstance(why, str) and why else "the run did not finish"
    poses: dict[str, np.ndarray] = {}
    left_out: list[str] = []
    scans = data.get("scans")
    if isinstance(scans, list):
        for i, entry in enumerate(scans):
            where = f"scans[{i}]"
            if not isinstance(entry, dict):
                raise UsageError(f"{where}: expected an object with \"name\" and \"world_from_scan\", got {_kind(entry)}",
                                 path)
            name = entry.get("name")
            if isinstance(name, bool) or not isinstance(name, str | int) or name == "":
                raise UsageError(f"{where}: no scan \"name\"" + ("" if name is None else f" (got {_kind(name)})"),
                                 path)
            name = str(name)
            where = f"{where} ({name!r})"
            # a georeferenced export's poses.json holds site_from_scan (relative poses are the same)
            key = "world_from_scan" if "world_from_scan" in entry else "site_from_scan"
            if key not in entry:
                raise UsageError(f"{where}: no \"world_from_scan\" matrix", path)
            if name in poses:
                raise UsageError(f"{where}: the scan name appears twice", path)
            poses[name] = validate_transform(entry[key], f"{path}: {where} {key}")
            if entry.get("included") is False:
                left_out.append(name)
    elif isinstance(data.get("world_from_scan"), dict):
        for name, T in data["world_from_scan"].items():
            poses[str(name)] = validate_transform(T, f"{path}: world_from_scan[{name!r}]", tol=1e-3)
    elif "scans" in data:
        raise UsageError(f"\"scans\" must be a list of {{\"name\", \"world_from_scan\"}} entries, got {_kind(scans)}",
                         path)
    elif "world_from_scan" in data:
        raise UsageError(f"\"world_from_scan\" must be an object {{name: 4x4}}, got {_kind(data['world_from_scan'])}",
                         path)
    else:
        raise UsageError(_LAYOUT, path)
    return PosesFile(path, poses, units, unfinished, left_out)


def parse_threshold(text: str) -> tuple[float, bool]:
    """``"0.05"`` -> (0.05, absolute); ``"2%"`` -> (0.02, fraction of the scene size)."""
    t = text.strip()
    rel = t.endswith("%")
    try:
        value = float(t[:-1] if rel else t)
    except ValueError:
        raise UsageError(f"translation threshold {text!r} is not a number (e.g. 0.05, or 2% of the scene size)") from None
    if not math.isfinite(value) or value <= 0:
        raise UsageError(f"translation threshold {text!r} must be a positive number")
    return (value / 100.0, True) if rel else (value, False)


def evaluate(
    estimate: dict[str, np.ndarray],
    gt: dict[str, np.ndarray],
    rotation_thresholds: list[float] | None = None,
    translation_thresholds: list[str] | None = None,
    scene_size: float | None = None,
    units: str = "m",
    unfinished: str | None = None,
    points: dict[str, np.ndarray] | None = None,
) -> EvalReport:
    """Compare all pairwise relative poses; recall for every (rotation, translation) threshold pair. Scans of
    only one side are not scored and the report names them (``missing``, ``not_in_gt``); ``unfinished``
    (:attr:`PosesFile.unfinished` of the estimate) is carried into the report, which warns about it.
    ``points`` (scan name -> (N, 3) scan-local points, a subsample will do) adds the point error of every
    pair whose two scans it has."""
    rotation_thresholds = rotation_thresholds or [5.0]
    translation_thresholds = translation_thresholds or (["2%"] if scene_size else ["0.1"])
    bad = [r for r in rotation_thresholds if not (math.isfinite(r) and r > 0)]
    if bad:
        raise UsageError(f"rotation threshold {bad[0]:g} must be a positive number of degrees")
    names = [n for n in gt if n in estimate]
    missing = [n for n in gt if n not in estimate]
    not_in_gt = [n for n in estimate if n not in gt]
    if len(names) < 2:
        raise UsageError(
            f"the estimate and the ground truth share {len(names)} scan name(s) ({', '.join(names) or 'none'}), so "
            f"there is no pair to compare; ground truth names: {', '.join(list(gt)[:4])}"
            f"{'...' if len(gt) > 4 else ''}; estimate: {', '.join(list(estimate)[:4])}{'...' if len(estimate) > 4 else ''}")
    moments = {n: point_moments(points[n]) for n in names if n in points} if points else {}
    errs: list[PairError] = []
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            est_ab, gt_ab = invert(estimate[a]) @ estimate[b], invert(gt[a]) @ gt[b]
            r, t = pose_errors(est_ab, gt_ab)
            pe = point_displacement_rms(est_ab, gt_ab, moments[b], moments[a]) if a in moments and b in moments else None
            errs.append(PairError(a, b, r, t, pe))
    R = np.array([e.rotation_deg for e in errs]) if errs else np.zeros(1)
    Tr = np.array([e.translation for e in errs]) if errs else np.zeros(1)
    recall: dict[str, float] = {}
    for rt in rotation_thresholds:
        for tt in translation_thresholds:
            val, rel = parse_threshold(tt)
            if rel and not scene_size:
                raise UsageError(f"threshold {tt} is relative to the scene size, which is unknown")
            thr = val * scene_size if rel and scene_size else val
            label = f"{rt:g} deg / {tt}" + (f" ({thr:.4g} {units})" if rel else f" {units}")
            ok = (R <= rt) & (Tr <= thr)
            recall[label] = float(ok.mean()) if errs else 0.0
    P = np.array([e.point_rms for e in errs if e.point_rms is not None])
    pstats = (float(P.mean()), float(np.median(P)), float(P.max())) if P.size else (None, None, None)
    return EvalReport(
        point_rms_mean=pstats[0], point_rms_median=pstats[1], point_rms_max=pstats[2],
        pairs=len(errs), scans=len(names), missing=missing,
        rotation_mean_deg=float(R.mean()), rotation_median_deg=float(np.median(R)), rotation_max_deg=float(R.max()),
        translation_mean=float(Tr.mean()), translation_median=float(np.median(Tr)), translation_max=float(Tr.max()),
        scene_size=scene_size, recall=recall, units=units, errors=errs, not_in_gt=not_in_gt, unfinished=unfinished,
    )


@dataclass(frozen=True)
class PointMoments:
    """What the point error needs of a scan's points: their count, mean and second moment (scan frame)."""

    count: int
    mean: np.ndarray  # (3,)
    second: np.ndarray  # (3, 3): mean of p p^T


def point_moments(points: np.ndarray) -> PointMoments:
    """The moments of a scan's finite points (an empty or all-NaN scan has count 0)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) == 0:
        return PointMoments(0, np.zeros(3), np.zeros((3, 3)))
    return PointMoments(len(p), p.mean(axis=0), p.T @ p / len(p))


def _mean_square_displacement(delta: np.ndarray, m: PointMoments) -> float:
    """Mean of |dR p + dt|^2 over points with moments ``m`` (dR, dt: the blocks of ``delta``)."""
    dR, dt = delta[:3, :3], delta[:3, 3]
    return float(np.trace(dR @ m.second @ dR.T) + 2.0 * dt @ (dR @ m.mean) + dt @ dt)


def point_displacement_rms(est_a_from_b: np.ndarray, gt_a_from_b: np.ndarray, b: PointMoments,
                           a: PointMoments) -> float | None:
    """RMS displacement of both scans' points between the estimated and the true relative pose: b's
    points moved into a's frame by each pose, and a's into b's by their inverses; weighted by point count.
    Independent of where the scans' frame origins lie. None when neither scan has a point."""
    n = a.count + b.count
    if n == 0:
        return None
    ms_b = _mean_square_displacement(est_a_from_b - gt_a_from_b, b) if b.count else 0.0
    ms_a = _mean_square_displacement(invert(est_a_from_b) - invert(gt_a_from_b), a) if a.count else 0.0
    return math.sqrt(max(0.0, (b.count * ms_b + a.count * ms_a) / n))


def scene_size_of(points_world: list[np.ndarray]) -> float:
    """Diagonal of the 1st-99th percentile bounding box of the union of (world-frame) points."""
    allp = np.concatenate([p for p in points_world if len(p)], axis=0)
    lo, hi = np.percentile(allp, [1, 99], axis=0)
    return float(np.linalg.norm(hi - lo))


# ------------------------------------------------------------------ 3DMatch benchmark-pairs protocol
@dataclass
class BenchmarkPairsReport:
    """Multiway errors under the 3DMatch benchmark protocol (as used by the multiview registration
    literature on 3DMatch): only the pairs of the benchmark's ``gt.log`` (overlap > 30 %), by default
    without consecutive fragments; a pair is *registered* when the RMSE approximation of the Redwood
    protocol (``gt.info`` covariance) is at most ``rmse_threshold``; errors are averaged over the
    registered pairs."""

    log: str
    pairs: int
    registered: int
    recall: float
    rotation_mean_deg: float
    rotation_median_deg: float
    translation_mean: float
    translation_median: float
    missing: list[str] = field(default_factory=list)
    rmse_threshold: float = 0.2
    nonconsecutive: bool = True

    def to_dict(self) -> dict[str, Any]:
        """As JSON-ready values: the error means are null when no pair registered."""
        return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in asdict(self).items()}

    def lines(self) -> list[str]:
        kind = "non-consecutive " if self.nonconsecutive else ""
        errors = (
            f"  over the registered pairs: rotation error mean {self.rotation_mean_deg:.3f} deg, median "
            f"{self.rotation_median_deg:.3f} deg; translation error mean {self.translation_mean:.4f}, median "
            f"{self.translation_median:.4f}" if self.registered else "  no pair registered: no error means"
        )
        return [
            f"benchmark pairs ({Path(self.log).name}): {self.pairs} {kind}pairs, {self.registered} registered "
            f"(RMSE <= {self.rmse_threshold:g}): recall {self.recall:.3f}",
            errors,
        ] + ([f"  missing from the estimate: {self.missing}"] if self.missing else [])


def _numeric_blocks(path: Path, rows: int) -> list[tuple[int, int, np.ndarray]]:
    """``i j n`` header lines each followed by ``rows`` numeric rows (the 3DMatch .log / .info layout)."""
    try:
        lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise UsageError(f"cannot read benchmark file: {exc}", path) from None
    if len(lines) % (rows + 1):
        raise UsageError(f"expected blocks of 1 + {rows} lines, got {len(lines)} lines", path)
    out = []
    for k in range(0, len(lines), rows + 1):
        try:
            i, j = int(lines[k][0]), int(lines[k][1])
            M = np.array([[float(x) for x in r] for r in lines[k + 1 : k + 1 + rows]])
        except (ValueError, IndexError):
            raise UsageError(f"malformed block at line {k + 1}", path) from None
        if M.shape != (rows, rows) or not np.isfinite(M).all():
            raise UsageError(f"block at line {k + 1}: expected a finite {rows}-row matrix", path)
        out.append((i, j, M))
    return out


def _redwood_rmse2(error: np.ndarray, info: np.ndarray) -> float:
    """The Redwood/3DMatch approximation of the squared RMSE of a pose error ``error`` (4x4) under the
    pair's 6x6 information matrix (translation, then the quaternion's vector part with w >= 0)."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(error[:3, :3]).as_quat()  # x, y, z, w
    if q[3] < 0:
        q = -q
    e = np.concatenate([error[:3, 3], q[:3]])
    return float(e @ info @ e / (info[0, 0] + 1e-6))


def wrong_edges(graph_doc: dict[str, Any], gt: dict[str, np.ndarray], rotation_deg: float, translation: float,
                flagged_edges: set[tuple[str, str]] | None = None) -> tuple[int, list[dict[str, Any]]]:
    """The edges the global stages used (``graph.json``'s ``used``) whose transform is wrong against the ground
    truth (rotation beyond ``rotation_deg`` or translation beyond ``translation``), worst first, each with the
    checks it passed: the pairwise verification (overlap, score), the triangles it closed, its weight from
    rotation averaging, and whether a flagged join held it (``flagged_edges``). Returns (edges scored, wrong)."""
    from engine.core.geometry import invert, pose_errors

    scored, wrong = 0, []
    for e in graph_doc.get("edges", []):
        if not isinstance(e, dict) or not e.get("used"):
            continue
        s, t = e.get("source"), e.get("target")
        if s not in gt or t not in gt:
            continue
        try:
            T = np.asarray(e["target_from_source"], dtype=np.float64).reshape(4, 4)
        except (KeyError, TypeError, ValueError):
            continue
        scored += 1
        r, d = pose_errors(T, invert(gt[t]) @ gt[s])
        if r <= rotation_deg and d <= translation:
            continue
        m = e.get("metrics") or {}
        checks = []
        if m.get("overlap") is not None:
            checks.append(f"verification (overlap {float(m['overlap']):.2f}"
                          + (f", score {float(m['score']):.2f}" if m.get("score") is not None else "") + ")")
        if m.get("consistent_triangles"):
            checks.append(f"{int(m['consistent_triangles'])} consistent triangle(s)"
                          + (f" ({int(m['inconsistent_triangles'])} not)" if m.get("inconsistent_triangles") else ""))
        if e.get("weight") is not None:
            checks.append(f"rotation-averaging weight {float(e['weight']):.2f}")
        in_flagged = flagged_edges is not None and (s, t) in flagged_edges
        wrong.append({"source": s, "target": t, "rotation_error_deg": r, "translation_error": d,
                      "passed": checks, "flagged_join": in_flagged})
    wrong.sort(key=lambda w: -w["rotation_error_deg"])
    return scored, wrong


def evaluate_benchmark_pairs(
    estimate: dict[str, np.ndarray],
    log_path: str | Path,
    info_path: str | Path | None = None,
    name_pattern: str = "cloud_bin_{}",
    nonconsecutive: bool = True,
    rmse_threshold: float = 0.2,
) -> BenchmarkPairsReport:
    """Errors of ``estimate`` over the pairs of a 3DMatch ``gt.log`` (relative poses ``inv(T_i) T_j``,
    the log's convention); ``info_path`` defaults to the ``.info`` beside the log. Scans are matched to
    fragment indices by ``name_pattern`` on the file stem."""
    log_path = Path(log_path)
    info_path = Path(info_path) if info_path is not None else log_path.with_suffix(".info")
    gt_pairs = _numeric_blocks(log_path, 4)
    infos = {(i, j): M for i, j, M in _numeric_blocks(info_path, 6)}
    by_stem = {Path(n).stem: n for n in estimate}
    errs: list[tuple[bool, float, float]] = []
    missing: set[str] = set()
    for i, j, M in gt_pairs:
        if nonconsecutive and abs(i - j) <= 1:
            continue
        a, b = name_pattern.format(i), name_pattern.format(j)
        if a not in by_stem or b not in by_stem:
            missing.update(x for x in (a, b) if x not in by_stem)
            errs.append((False, 180.0, float("inf")))
            continue
        if (i, j) not in infos:
            raise UsageError(f"pair {i} {j} of {log_path.name} has no information matrix", info_path)
        E = invert(estimate[by_stem[a]]) @ estimate[by_stem[b]]
        ok = _redwood_rmse2(invert(M) @ E, infos[(i, j)]) <= rmse_threshold**2
        r, t = pose_errors(E, M)
        errs.append((ok, r, t))
    good = [(r, t) for ok, r, t in errs if ok]
    R = np.array([g[0] for g in good]) if good else np.array([np.nan])
    T = np.array([g[1] for g in good]) if good else np.array([np.nan])
    return BenchmarkPairsReport(
        log=str(log_path), pairs=len(errs), registered=len(good),
        recall=len(good) / len(errs) if errs else 0.0,
        rotation_mean_deg=float(R.mean()), rotation_median_deg=float(np.median(R)),
        translation_mean=float(T.mean()), translation_median=float(np.median(T)),
        missing=sorted(missing), rmse_threshold=rmse_threshold, nonconsecutive=nonconsecutive,
    )
