"""Georeferencing: placing the aligned scans in a site coordinate system from surveyed control points.

The alignment's ``world`` frame is the reference scan's frame. A survey delivers points in the site's own
system (a national grid, a plant's coordinate system), measured on targets with a total station or GNSS.
Two files connect the two:

* the **targets** file: each target as picked in a scan, ``target, scan, x, y, z`` in that scan's own
  (scan-local) coordinates; a target picked in several scans gives one line per scan;
* the **control** file: the surveyed site coordinates, ``target, X, Y, Z`` (more columns, such as a code or
  a description, are ignored).

:func:`fit_georeference` takes the targets into the world frame with the scans' poses and fits the rigid
transform ``site_from_world`` by least squares (``mode="rigid"``, at least three targets not on one line),
or, for levelled scanners whose world frame already has z up, a rotation about z plus a translation
(``mode="level"``, at least two targets). It reports every control point's residual after the fit and its
leave-one-out residual (the residual when the fit does not use it: a wrong control point stands out
there), and for targets picked in several scans how far apart the scans put them (a check of the
alignment itself that needs no survey). A scale between the two sets far from 1 (control in millimetres,
scans in metres) is refused with a hint instead of fitted. The export applies ``site_from_world`` to every
pose (``ExportRequest.site_from_world``).

Both files: values separated by commas, semicolons or tabs (or spaces when there is none of those), ``#``
comments (at the start of a line or after a space) and blank lines skipped, a first line of column names allowed. ``InputFileError`` names the file
and the line of anything else.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from engine.core.errors import GeorefError, InputFileError
from engine.core.fileio import is_number, read_input_text
from engine.core.geometry import transform_points, validate_transform

log = logging.getLogger(__name__)

CONVENTION = "p_site = site_from_world @ [x, y, z, 1]^T (4x4, row-major); site_from_scan = site_from_world @ world_from_scan"
Mode = Literal["rigid", "level"]
#: the smallest number of control points each mode needs
MIN_POINTS: dict[str, int] = {"rigid": 3, "level": 2}
#: a scale between the control and the world distances outside this range is refused (not a rigid fit)
SCALE_RANGE = (0.9, 1.1)
#: a geometry factor above this is reported as weak control geometry
GEOMETRY_WARN = 10.0
_UNIT_FACTORS = {1000.0: "millimetres against metres", 0.001: "metres against millimetres",
                 100.0: "centimetres against metres", 0.01: "metres against centimetres",
                 3.28084: "feet against metres", 0.3048: "metres against feet"}


@dataclass(frozen=True)
class TargetObservation:
    """A target as picked in one scan, in that scan's own coordinates."""

    target: str
    scan: str
    local: np.ndarray  # (3,)
    line: int | None = None


#: the columns of a control-point table: the CLI, the GUI and the report write the same ones
TABLE_COLUMNS = ["target", "in fit", "scans", "dX", "dY", "dZ", "|d|", "leave-one-out", "spread"]


def residual_cells(residual: Iterable[float], error: float, loo_error: float | None, spread: float, n_scans: int,
                   value: Callable[[float], str], missing: str = "-") -> list[str]:
    """The cells of a control-point table after its first three columns (``TABLE_COLUMNS``), each length
    written by ``value``: the residual's components signed, its length, the leave-one-out residual, and the
    spread of a target picked in several scans (``missing`` where there is none)."""

    def signed(x: float) -> str:
        text = value(float(x))
        return text if text.startswith("-") else "+" + text

    return [*(signed(x) for x in residual), value(error), missing if loo_error is None else value(loo_error),
            value(spread) if n_scans > 1 else missing]


@dataclass
class ControlPointFit:
    """One control point after the fit (site units = world units)."""

    target: str
    site: np.ndarray  # (3,) surveyed
    world: np.ndarray  # (3,) the mean over the scans that see it
    scans: list[str]
    spread: float  # the largest distance of one scan's pick from ``world`` (0 for a single scan)
    used: bool  # in the fit (false: left out by the user, only checked)
    residual: np.ndarray = field(default_factory=lambda: np.zeros(3))  # site_from_world @ world - site
    loo_residual: np.ndarray | None = None  # the same with the fit made without this point

    @property
    def error(self) -> float:
        return float(np.linalg.norm(self.residual))

    @property
    def loo_error(self) -> float | None:
        return None if self.loo_residual is None else float(np.linalg.norm(self.loo_residual))

    def table_cells(self, value: Callable[[float], str], missing: str = "-") -> list[str]:
        """:func:`residual_cells` of this point."""
        return residual_cells(self.residual, self.error, self.loo_error, self.spread, len(self.scans), value, missing)


@dataclass
class Georeference:
    """``site_from_world`` and how well the control points agree with it."""

    site_from_world: np.ndarray
    mode: str
    points: list[ControlPointFit]
    units: str = "m"
    unmatched_targets: list[str] = field(default_factory=list)  # picked, but not in the control file
    unused_control: list[str] = field(default_factory=list)  # surveyed, but picked in no scan
    targets_file: str | None = None
    control_file: str | None = None
    #: the picks the fit used; saved, so that a later export can check the poses have not changed since
    observations: list[TargetObservation] = field(default_factory=list)
    #: how much an error at the control points can grow at the farthest scan or target: the farthest distance
    #: from the control points' centre over the RMS distance of the control points from their weakest
    #: rotation axis (over sqrt(n)); large for targets nearly on a line or bunched together
    geometry_factor: float = float("nan")
    #: things the user should check (weak geometry, a fit that would rather be a mirror image)
    warnings: list[str] = field(default_factory=list)

    @property
    def used(self) -> list[ControlPointFit]:
        return [p for p in self.points if p.used]

    @property
    def rms(self) -> float:
        e = [p.error for p in self.used]
        return float(math.sqrt(sum(x * x for x in e) / len(e))) if e else float("nan")

    @property
    def max_error(self) -> float:
        return max((p.error for p in self.used), default=float("nan"))

    def exceeding(self, tolerance: float) -> list[ControlPointFit]:
        """Control points whose residual, or leave-one-out residual, is above ``tolerance``."""
        return [p for p in self.points if p.error > tolerance or (p.loo_error or 0.0) > tolerance]

    def to_dict(self) -> dict[str, Any]:
        def vec(a: np.ndarray | None) -> list[float] | None:
            return None if a is None else [float(x) for x in a]

        return {
            "convention": CONVENTION,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "units": self.units,
            "mode": self.mode,
            "site_from_world": self.site_from_world.tolist(),
            "rms": self.rms,
            "max": self.max_error,
            "targets_file": self.targets_file,
            "control_file": self.control_file,
            "points": [
                {"target": p.target, "used": p.used, "site": vec(p.site), "world": vec(p.world), "scans": p.scans,
                 "spread": p.spread, "residual": vec(p.residual), "error": p.error,
                 "loo_residual": vec(p.loo_residual), "loo_error": p.loo_error}
                for p in self.points
            ],
            "unmatched_targets": self.unmatched_targets,
            "unused_control": self.unused_control,
            "observations": [{"target": o.target, "scan": o.scan, "local": vec(o.local)} for o in self.observations
                             if o.target in {p.target for p in self.points}],
            "geometry_factor": self.geometry_factor if math.isfinite(self.geometry_factor) else None,
            "warnings": self.warnings,
        }

    def write(self, path: str | Path) -> Path:
        from engine.core.fileio import atomic_write_json

        path = Path(path)
        try:
            atomic_write_json(path, self.to_dict())
        except OSError as exc:
            raise GeorefError(f"cannot write it ({exc.strerror or exc})", path) from None
        return path


# ----------------------------------------------------------------------------------------------- reading
def _strip_comment(line: str) -> str:
    """``line`` without its comment: ``#`` at the start or after a space, outside double quotes
    (``site.e57#2``, a scan of a multi-scan file, and a quoted ``"Scan #3.e57"`` are names)."""
    quoted = False
    for i, ch in enumerate(line):
        if ch == '"':
            quoted = not quoted
        elif ch == "#" and not quoted and (i == 0 or line[i - 1].isspace()):
            return line[:i]
    return line


def _read_rows(path: Path) -> list[tuple[int, list[str]]]:
    text = read_input_text(path)
    rows = []
    for k, raw in enumerate(text.splitlines(), start=1):
        line = _strip_comment(raw).strip()
        if not line:
            continue
        delim = next((d for d in (",", ";", "\t") if d in line), None)
        cells = next(csv.reader([line], delimiter=delim)) if delim else line.split()
        rows.append((k, [c.strip() for c in cells]))
    return rows


def _numbers(path: Path, line: int, cells: list[str], what: str, first: bool) -> np.ndarray | None:
    """The three numbers; None for a header (the file's first line with no number where the coordinates go).
    A line with some of its coordinates unreadable is an error, the first one too."""
    ok = [is_number(c) for c in cells]
    if not all(ok):
        if first and not any(ok):
            return None
        raise InputFileError(path, f"{what}: {cells} are not all numbers", line)
    v = np.array([float(c) for c in cells], dtype=np.float64)
    if not np.isfinite(v).all():
        raise InputFileError(path, f"{what} is NaN or inf", line)
    return v


def _named_points(path: Path, names: int, layout: str, what: str) -> list[tuple[int, list[str], np.ndarray]]:
    """The lines ``name(s), x, y, z[, ...]`` of a targets or control file: ``(line, names, xyz)``, a header
    skipped; a short line, unreadable coordinates or an empty name is an ``InputFileError``."""
    out = []
    for n, (line, cells) in enumerate(_read_rows(path)):
        if len(cells) < names + 3:
            raise InputFileError(path, f"expected '{layout}', found {len(cells)} value(s)", line)
        xyz = _numbers(path, line, cells[names:names + 3], f"the coordinates of {what} {cells[0]!r}", n == 0)
        if xyz is None:
            continue  # a header
        if not all(cells[:names]):
            raise InputFileError(path, f"a {what} has an empty name", line)
        out.append((line, cells[:names], xyz))
    if not out:
        raise InputFileError(path, f"no {what}s in it (expected lines '{layout}')")
    return out


def read_targets(path: str | Path) -> list[TargetObservation]:
    """Targets picked in scans: ``target, scan, x, y, z`` (scan-local coordinates) per line."""
    path = Path(path)
    out: list[TargetObservation] = []
    seen: set[tuple[str, str]] = set()
    for line, (target, scan), xyz in _named_points(path, 2, "target, scan, x, y, z", "target"):
        if (target, scan) in seen:
            raise InputFileError(path, f"target {target!r} is picked twice in scan {scan!r}", line)
        seen.add((target, scan))
        out.append(TargetObservation(target, scan, xyz, line))
    return out


def read_control(path: str | Path, northing_first: bool = False) -> dict[str, np.ndarray]:
    """Surveyed control points: ``target, X, Y, Z`` per line (``northing_first``: ``target, N, E, Z``, read as
    ``X = E, Y = N``). Further columns are ignored."""
    path = Path(path)
    out: dict[str, np.ndarray] = {}
    for line, (name,), xyz in _named_points(path, 1, "target, X, Y, Z", "control point"):
        if name in out:
            raise InputFileError(path, f"control point {name!r} is listed twice", line)
        out[name] = xyz[[1, 0, 2]] if northing_first else xyz
    return out


# ------------------------------------------------------------------------------------------------- fitting
def _fit(world: np.ndarray, site: np.ndarray, mode: str) -> np.ndarray:
    """Least-squares ``site_from_world`` (rigid, or a rotation about z plus a translation)."""
    cw, cs = world.mean(axis=0), site.mean(axis=0)
    A, B = world - cw, site - cs
    T = np.eye(4)
    if mode == "level":
        # the 2D Procrustes angle of the horizontal parts; the heights only shift
        s = float(np.sum(A[:, 0] * B[:, 1] - A[:, 1] * B[:, 0]))
        c = float(np.sum(A[:, 0] * B[:, 0] + A[:, 1] * B[:, 1]))
        a = math.atan2(s, c)
        R = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    else:
        U, _, Vt = np.linalg.svd(A.T @ B)
        d = 1.0 if np.linalg.det(Vt.T @ U.T) >= 0 else -1.0
        R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    T[:3, :3] = R
    T[:3, 3] = cs - R @ cw
    return T


def _check_geometry(world: np.ndarray, site: np.ndarray, mode: str, names: list[str], path: Path | None) -> None:
    A, B = world - world.mean(axis=0), site - site.mean(axis=0)
    if mode == "level":
        A, B = A[:, :2], B[:, :2]
    span = float(np.abs(A).max()) if A.size else 0.0
    if span <= 0.0:
        raise GeorefError(f"the control points {', '.join(names)} are all at one place in the scans", path,
                          "Use targets spread over the site.")
    sv = np.linalg.svd(A / span, compute_uv=False)
    if mode == "rigid" and sv[1] < 1e-3 * sv[0]:
        raise GeorefError(f"the control points {', '.join(names)} lie on one line; they do not fix a rotation",
                          path, "Add a target off that line, or use the level mode (rotation about z only) "
                          "if the scanners were levelled.")
    scale = float(np.sqrt((B * B).sum() / max((A * A).sum(), 1e-300)))
    if not math.isfinite(scale) or scale <= 0.0:
        raise GeorefError(f"the control points {', '.join(names)} are all at one place in the control file", path,
                          "Check the control coordinates.")
    if not SCALE_RANGE[0] <= scale <= SCALE_RANGE[1]:
        guess = min(_UNIT_FACTORS, key=lambda f: abs(math.log(scale / f)))
        unit = f" They look like {_UNIT_FACTORS[guess]}." if abs(math.log(scale / guess)) < 0.05 else ""
        raise GeorefError(
            f"the distances between the control points are {scale:.4g} times those between the same targets in "
            f"the scans; a rigid fit cannot place them.{unit}", path,
            "Check the units of the control file and of the scans, and that each target name means the same "
            "point in both files.",
        )


def _collect(observations: Iterable[TargetObservation], world_from_scan: Mapping[str, np.ndarray],
             included: Mapping[str, bool] | None, targets_path: Path | None
             ) -> dict[str, tuple[np.ndarray, list[str], float]]:
    picks: dict[str, list[tuple[str, np.ndarray]]] = {}
    for ob in observations:
        if ob.scan not in world_from_scan:
            raise InputFileError(targets_path or Path("targets"), f"scan {ob.scan!r} (target {ob.target!r}) is not "
                                 "one of the aligned scans", ob.line)
        if included is not None and not included.get(ob.scan, True):
            raise GeorefError(f"target {ob.target!r} is picked in scan {ob.scan!r}, which is not in the alignment "
                              "(left out or not connected)", targets_path,
                              "Pick the target in an aligned scan, or bring the scan back into the alignment.")
        w = transform_points(np.asarray(world_from_scan[ob.scan], dtype=np.float64), ob.local[None])[0]
        picks.setdefault(ob.target, []).append((ob.scan, w))
    out = {}
    for t, lst in picks.items():
        P = np.array([w for _, w in lst])
        m = P.mean(axis=0)
        out[t] = (m, [s for s, _ in lst], float(np.linalg.norm(P - m, axis=1).max()))
    return out


def geometry_factor(control_world: np.ndarray, extent: np.ndarray, mode: str) -> float:
    """How much a position error at the control points can grow at the farthest of ``extent`` (points in the
    world frame: the targets and the scan origins): ``D / (r sqrt(n))``, with ``D`` the farthest distance
    from the control points' centre and ``r`` their RMS distance from the rotation axis they fix worst
    (rigid: the principal axis of largest spread; level: the vertical)."""
    W = np.asarray(control_world, dtype=np.float64)
    c = W.mean(axis=0)
    A = W - c
    if mode == "level":
        r2 = float(np.mean(np.sum(A[:, :2] ** 2, axis=1)))
    else:
        _, _, Vt = np.linalg.svd(A, full_matrices=False)
        sq = np.sum(A * A, axis=1)
        r2 = min(float(np.mean(sq - (A @ a) ** 2)) for a in Vt)
    D = float(np.linalg.norm(np.asarray(extent, dtype=np.float64) - c, axis=1).max())
    if r2 <= 0.0:
        return float("inf")
    return D / (math.sqrt(r2) * math.sqrt(len(W)))


def _mirror_fits_better(world: np.ndarray, site: np.ndarray, rigid: np.ndarray) -> bool:
    """The best orthogonal map of the control points is a reflection, and it fits far better than ``rigid``,
    the best rotation (swapped axes in the control file)."""
    A, B = world - world.mean(axis=0), site - site.mean(axis=0)
    U, _, Vt = np.linalg.svd(A.T @ B)
    M = Vt.T @ U.T
    if np.linalg.det(M) >= 0:
        return False
    r_rigid = float(np.sqrt(np.mean(np.sum((transform_points(rigid, world) - site) ** 2, axis=1))))
    r_mirror = float(np.sqrt(np.mean(np.sum((A @ M.T - B) ** 2, axis=1))))
    return r_mirror < 0.2 * r_rigid


def fit_georeference(
    observations: Iterable[TargetObservation],
    control: Mapping[str, np.ndarray],
    world_from_scan: Mapping[str, np.ndarray],
    *,
    mode: Mode = "rigid",
    included: Mapping[str, bool] | None = None,
    exclude: Iterable[str] = (),
    units: str = "m",
    targets_path: str | Path | None = None,
    control_path: str | Path | None = None,
) -> Georeference:
    """Fit ``site_from_world`` to the targets (world positions from the scans' poses) and the control points.

    ``exclude`` names control points to leave out of the fit; their residuals are still reported. Targets
    without a control point and control points picked in no scan are listed, not used.

    Raises
    ------
    GeorefError
        fewer control points than the mode needs, all on one line (rigid) or one place, a scale far from 1
        (units), an unknown ``mode``, or a target picked in a scan outside the alignment.
    InputFileError
        a target picked in a scan that is not aligned (naming the targets file and its line).
    """
    if mode not in MIN_POINTS:
        raise GeorefError(f"unknown mode {mode!r}; one of {', '.join(MIN_POINTS)}")
    tp = None if targets_path is None else Path(targets_path)
    cp = None if control_path is None else Path(control_path)
    observations = list(observations)
    seen = _collect(observations, world_from_scan, included, tp)
    excluded = set(exclude)
    unknown = sorted(excluded - set(control))
    if unknown:
        raise GeorefError(f"control point(s) {', '.join(unknown)} to leave out are not in the control file", cp)
    names = [t for t in control if t in seen]
    used = [t for t in names if t not in excluded]
    need = MIN_POINTS[mode]
    if len(used) < need:
        raise GeorefError(
            f"{len(used)} control point(s) are both surveyed and picked in a scan"
            + (f" ({', '.join(used)})" if used else "") + f"; the {mode} fit needs at least {need}", cp,
            "Check that the target names match between the two files." if not names else
            "Pick more of the surveyed targets in the scans.",
        )
    W = np.array([seen[t][0] for t in used])
    S = np.array([control[t] for t in used])
    _check_geometry(W, S, mode, used, cp)
    T = _fit(W, S, mode)
    points = []
    for t in names:
        world, scans, spread = seen[t]
        p = ControlPointFit(t, np.asarray(control[t], dtype=np.float64), world, scans, spread, t in used)
        p.residual = transform_points(T, world[None])[0] - p.site
        others = [u for u in used if u != t]
        if len(others) >= need:
            W2 = np.array([seen[u][0] for u in others])
            S2 = np.array([control[u] for u in others])
            try:
                _check_geometry(W2, S2, mode, others, cp)
            except GeorefError:
                pass  # without it the rest do not fix the transform: no leave-one-out residual
            else:
                p.loo_residual = transform_points(_fit(W2, S2, mode), world[None])[0] - p.site
        points.append(p)
    extent = [w for w in W] + [np.asarray(world_from_scan[n], dtype=np.float64)[:3, 3] for n in world_from_scan
                               if included is None or included.get(n, True)]
    g = geometry_factor(W, np.array(extent), mode)
    warnings = []
    if g > GEOMETRY_WARN:
        warnings.append(
            f"weak control geometry: the control points are close together or nearly on one line for the extent "
            f"of the scans, and an error at them can grow about {g:.0f}-fold at the farthest scan; add targets "
            "away from that line and towards the far scans")
    if mode == "rigid" and _mirror_fits_better(W, S, T):
        warnings.append("a mirror image of the targets fits the control points far better than any rotation: are "
                        "two axes swapped (northing before easting: --northing-first)?")
    return Georeference(
        site_from_world=T, mode=mode, points=points, units=units, geometry_factor=g, warnings=warnings,
        unmatched_targets=sorted(t for t in seen if t not in control),
        unused_control=sorted(t for t in control if t not in seen),
        targets_file=None if tp is None else str(tp), control_file=None if cp is None else str(cp),
        observations=observations,
    )


def read_georeference(path: str | Path, world_from_scan: Mapping[str, np.ndarray] | None = None
                      ) -> tuple[np.ndarray, dict[str, Any]]:
    """``(site_from_world, document)`` of a georeference file written by :meth:`Georeference.write` (or any
    JSON with that key), the transform checked to be rigid.

    With ``world_from_scan`` (the poses about to be exported), the file's picks are taken into the world
    again: a ``GeorefError`` names the target that moved when the alignment changed since the fit (the
    georeference would place the scans wrongly), or a scan the alignment no longer has."""
    path = Path(path)
    try:
        doc = json.loads(read_input_text(path))
    except ValueError as exc:
        raise InputFileError(path, f"not JSON ({exc})") from None
    if not isinstance(doc, dict) or "site_from_world" not in doc:
        raise InputFileError(path, "no 'site_from_world' in it (write one with `wednesday georef`)")
    from engine.core.errors import InvalidTransformError

    try:
        T = validate_transform(doc["site_from_world"], name=f"site_from_world of {path}")
    except InvalidTransformError as exc:
        raise InputFileError(path, f"site_from_world: {exc.reason}") from None
    if world_from_scan is not None:
        _check_poses(doc, world_from_scan, path)
    return T, doc


def read_site_from_world(path: str | Path, world_from_scan: Mapping[str, np.ndarray] | None = None) -> np.ndarray:
    """``site_from_world`` of :func:`read_georeference`."""
    return read_georeference(path, world_from_scan)[0]


def _check_poses(doc: dict[str, Any], world_from_scan: Mapping[str, np.ndarray], path: Path) -> None:
    """Refuse a georeference fitted under other poses than ``world_from_scan`` (see read_site_from_world)."""
    try:
        _compare_poses(doc, world_from_scan, path)
    except (TypeError, ValueError, KeyError, AttributeError) as exc:
        raise InputFileError(path, f"its points or picks are damaged ({exc})") from None


def _compare_poses(doc: dict[str, Any], world_from_scan: Mapping[str, np.ndarray], path: Path) -> None:
    fitted = {p["target"]: p["world"] for p in doc.get("points") or []}
    obs = list(doc.get("observations") or [])
    if not obs or not fitted:
        log.warning("%s holds no picks: cannot check that it was fitted to the current alignment", path)
        return  # a file without its picks (written by hand or by another tool): nothing to compare
    hint = "Fit the georeference again on the current alignment (`wednesday georef`, or File > Georeference…)."
    now: dict[str, list[np.ndarray]] = {}
    for o in obs:
        scan = str(o["scan"])
        if scan not in world_from_scan:
            raise GeorefError(f"scan {scan!r} of target {o['target']!r} is not in this alignment", path, hint)
        local = np.asarray(o["local"], dtype=np.float64).reshape(3)
        now.setdefault(str(o["target"]), []).append(transform_points(world_from_scan[scan], local[None])[0])
    worlds = np.array([np.asarray(w, dtype=np.float64).reshape(3) for w in fitted.values() if w is not None])
    span = float(np.ptp(worlds, axis=0).max()) if len(worlds) > 1 else 1.0
    tol = 1e-6 * max(1.0, span)
    for target, pts in now.items():
        then = fitted.get(target)
        if then is None:
            continue
        moved = float(np.linalg.norm(np.mean(pts, axis=0) - np.asarray(then, dtype=np.float64).reshape(3)))
        if moved > tol:
            raise GeorefError(f"the alignment changed since the georeference was fitted: target {target!r} is "
                              f"{moved:.4g} {doc.get('units') or 'm'} away from where the fit had it", path, hint)


__all__ = ["CONVENTION", "ControlPointFit", "GeorefError", "Georeference", "TargetObservation", "fit_georeference",
           "read_control", "read_georeference", "read_site_from_world", "read_targets"]
