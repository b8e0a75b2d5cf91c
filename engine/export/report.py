"""The registration report a surveyor files with the deliverable: ``report.html`` (self-contained: images
embedded as base64 PNG, the numbers also embedded as JSON) and ``report.pdf`` (the same content as
matplotlib pages).

Content: a summary, the pose graph picture (scans at their positions projected onto the best-fitting
plane, edges coloured by their residual RMSE under the global poses, dashed when disabled, dotted grey when
pairwise registration rejected them), the edge table (method, overlap, RMSE, weight, state and reason),
per-scan residual statistics (distances of each scan's working points to the nearest point of any other
scan under the global poses, point-to-point and point-to-plane, over the overlapping points), stage
timings and summaries, the configuration (YAML) and the software versions.

>>> from engine.export.report import write_report
>>> write_report(pipeline, "results/")            # [results/report.html, results/report.pdf]
"""

from __future__ import annotations

import base64
import io
import json
import logging
import math
import platform
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np

from engine import __version__
from engine.app.georef import TABLE_COLUMNS, residual_cells
from engine.app.joins import join_summary
from engine.app.quality import quality_document
from engine.core.errors import ExportError, WednesdayError
from engine.core.geometry import transform_points
from engine.core.graph import edge_rmse

log = logging.getLogger(__name__)

#: overlap threshold of the residual statistics, in fine voxels (or working point spacings)
OVERLAP_FACTOR = 3.0
#: (module, distribution names to try) for the versions table
_PACKAGES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("numpy", ("numpy",)),
    ("scipy", ("scipy",)),
    ("open3d", ("open3d-cpu", "open3d")),
    ("torch", ("torch",)),
    ("gtsam", ("gtsam",)),
    ("laspy", ("laspy",)),
    ("pye57", ("pye57",)),
    ("pydantic", ("pydantic",)),
    ("matplotlib", ("matplotlib",)),
)


# ------------------------------------------------------------------------------------------- helpers
def fmt(v: Any, digits: int = 4) -> str:
    """How the report prints a value: ``"–"`` for missing/non-finite, ``digits`` significant digits for
    floats, integers as they are, percentages for ``fraction``-like callers (see :func:`pct`)."""
    if v is None:
        return "–"
    if isinstance(v, bool | np.bool_):
        return "yes" if v else "no"
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        f = float(v)
        if not math.isfinite(f):
            return "–"
        return f"{f:.{digits}g}"
    if isinstance(v, list | tuple):
        return ", ".join(fmt(x, digits) for x in v)
    if isinstance(v, dict):
        return ", ".join(f"{k}: {fmt(x, digits)}" for k, x in v.items())
    return str(v)


def pct(v: float | None) -> str:
    """A fraction as a percentage with one decimal (``"–"`` when missing)."""
    if v is None or not math.isfinite(float(v)):
        return "–"
    return f"{100.0 * float(v):.1f}%"


def _clean(v: Any) -> Any:
    from engine.app.outputs import _clean as clean

    return clean(v)


def software_versions() -> dict[str, str]:
    """Versions of the engine, Python and the main libraries (``"not installed"`` when missing).

    Libraries are not imported for this (torch takes seconds): the version of an imported module is its
    ``__version__``, otherwise the installed distribution's.
    """
    from importlib.metadata import PackageNotFoundError, version

    out = {"wednesday": __version__, "python": platform.python_version(), "platform": platform.platform()}
    for mod, dists in _PACKAGES:
        m = sys.modules.get(mod)
        ver = str(getattr(m, "__version__", "") or "") if m is not None else ""
        for d in dists:
            if ver:
                break
            try:
                ver = version(d)
            except PackageNotFoundError:
                continue
        out[mod] = ver or "not installed"
    return out


def _state(e: Any) -> str:
    return "enabled" if e.enabled else ("rejected" if not e.accepted else "disabled")


# ------------------------------------------------------------------------------ per-scan residuals
def _estimate_normals(points: np.ndarray, radius: float) -> np.ndarray:
    from engine.core.o3dutil import open3d

    o3d = open3d()

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
    return np.asarray(pc.normals).copy()


def _residual_clouds(pipeline: Any, names: list[str]) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], float]:
    """Scan-local working points and normals per scan, and the voxel they are sampled at."""
    from engine.matching.resolution import voxel_downsample

    res = pipeline.resolution
    clouds: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    voxel = float(res.fine_voxel) if res is not None else None
    missing = []
    for n in names:
        ws = pipeline.working.get(n)
        if ws is not None and len(ws.fine):
            clouds[n] = (ws.fine, ws.fine_normals)
        else:
            missing.append(n)
    if missing:
        from engine.io import iter_scan_file

        if voxel is None:
            from engine.core.config import ResolutionConfig
            from engine.matching.resolution import choose_resolution

            sample = []
            for n in missing[:5]:
                s = pipeline.scans.get(n)
                if s is not None:
                    sample.append(s.points)
            voxel = (
                choose_resolution(sample, ResolutionConfig.model_validate({}), 0).fine_voxel if sample else None
            )
        for n in missing:
            s = pipeline.scans.get(n)
            if s is None:
                info = pipeline.info[n]
                try:
                    s = next(iter_scan_file(info.source_path, index=info.index_in_file))
                except (WednesdayError, StopIteration) as exc:
                    log.warning("report: no residuals for %s (cannot read %s: %s)", n, info.source_path, exc)
                    continue
            if voxel is None:
                ext = float(np.max(np.ptp(s.points, axis=0))) if s.num_points else 1.0
                voxel = max(ext / 100.0, 1e-9)
            (pts,) = voxel_downsample(s.points, voxel)
            clouds[n] = (pts, _estimate_normals(pts, 4.0 * voxel))
    return clouds, float(voxel) if voxel is not None else 0.0


def scan_residuals(pipeline: Any, threshold: float | None = None) -> tuple[dict[str, dict[str, Any]], float]:
    """Per-scan residual statistics under the pipeline's current poses.

    For every included scan, each working point (``pipeline.working[name].fine``, or the scan voxel
    downsampled when no working copy exists) is mapped into the world and matched to its nearest point
    among the other included scans. Points within ``threshold`` of another scan are *overlapping*; over
    them the point-to-point distance and the point-to-plane distance (along the nearest point's normal) are
    summarised.

    Parameters
    ----------
    pipeline:
        An :class:`engine.app.pipeline.Pipeline`.
    threshold:
        Overlap distance (default: 3 fine voxels).

    Returns
    -------
    tuple
        ``({name: stats}, threshold)`` where stats has ``points``, ``overlap_points``, ``overlap_fraction``,
        ``p2p_median``, ``p2p_p90``, ``p2p_rms``, ``p2plane_median``, ``p2plane_p90``, ``p2plane_rms`` and
        ``nearest_scan`` (the scan sharing most overlapping points; ``None`` without overlap).
    """
    from scipy.spatial import cKDTree

    graph = pipeline.graph
    names = [n for n in pipeline.info if graph.nodes[n].included]
    clouds, voxel = _residual_clouds(pipeline, names)
    thr = float(threshold) if threshold is not None else OVERLAP_FACTOR * voxel
    world: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for n, (p, nrm) in clouds.items():
        T = graph.pose(n)
        world[n] = (transform_points(T, p), nrm @ T[:3, :3].T)
    boxes = {n: (w.min(axis=0) - thr, w.max(axis=0) + thr) for n, (w, _) in world.items() if len(w)}
    trees = {n: cKDTree(w) for n, (w, _) in world.items() if len(w)}
    out: dict[str, dict[str, Any]] = {}
    for a, (pa, _) in world.items():
        m = len(pa)
        best = np.full(m, np.inf)
        plane = np.full(m, np.inf)
        owner = np.full(m, -1, dtype=np.int64)
        others = [b for b in trees if b != a and a in boxes and _boxes_meet(boxes[a], boxes[b])]
        for k, b in enumerate(others):
            d, idx = trees[b].query(pa, distance_upper_bound=thr)
            better = d < best
            if better.any():
                best[better] = d[better]
                owner[better] = k
                nb = world[b][1][idx[better]]
                plane[better] = np.abs(((pa[better] - world[b][0][idx[better]]) * nb).sum(axis=1))
        ov = np.isfinite(best) & (best <= thr)
        stats: dict[str, Any] = {
            "points": int(m),
            "overlap_points": int(ov.sum()),
            "overlap_fraction": float(ov.mean()) if m else 0.0,
            "p2p_median": None, "p2p_p90": None, "p2p_rms": None,
            "p2plane_median": None, "p2plane_p90": None, "p2plane_rms": None,
            "nearest_scan": None,
        }
        if ov.any():
            d, q = best[ov], plane[ov]
            stats.update(
                p2p_median=float(np.median(d)), p2p_p90=float(np.percentile(d, 90)),
                p2p_rms=float(np.sqrt(np.mean(d**2))),
                p2plane_median=float(np.median(q)), p2plane_p90=float(np.percentile(q, 90)),
                p2plane_rms=float(np.sqrt(np.mean(q**2))),
            )
            counts = np.bincount(owner[ov], minlength=len(others))
            stats["nearest_scan"] = others[int(np.argmax(counts))]
        out[a] = stats
    return out, thr


def _boxes_meet(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> bool:
    return bool(np.all(a[0] <= b[1]) and np.all(b[0] <= a[1]))


# ------------------------------------------------------------------------------------ collecting
def collect_report(pipeline: Any, title: str | None = None) -> dict[str, Any]:
    """Everything the report shows, as plain JSON-safe data (the HTML embeds it as ``report-data``)."""
    from engine.app.outputs import scene_size

    graph = pipeline.graph
    stages = list(pipeline.stages)
    units = pipeline.units
    residuals, thr = scan_residuals(pipeline)
    scans = []
    for n, info in pipeline.info.items():
        node = graph.nodes[n]
        scans.append(
            {
                "name": n,
                "included": bool(node.included),
                "points": int(info.num_points),
                "source": str(info.source_path),
                "position": node.world_from_scan[:3, 3].tolist(),
                "world_from_scan": node.world_from_scan.tolist(),
                "residuals": residuals.get(n),
            }
        )
    edges = []
    for e in graph.edges:
        rmse, rstage = edge_rmse(e, stages)
        res = e.residuals.get(rstage, {}) if rstage else {}
        edges.append(
            {
                "source": e.source,
                "target": e.target,
                "method": e.method,
                "overlap": e.metrics.get("overlap"),
                "pairwise_rmse": e.metrics.get("inlier_rmse", e.metrics.get("rmse")),
                "rmse": rmse,
                "rmse_stage": rstage,
                "rotation_residual_deg": res.get("rotation_deg"),
                "translation_residual": res.get("translation"),
                "weight": float(e.weight),
                "correspondences": int(e.num_correspondences),
                "inliers": e.metrics.get("inlier_count"),
                "state": _state(e),
                "enabled": bool(e.enabled),
                "accepted": bool(e.accepted),
                "reason": e.reason,
            }
        )
    stage_rows = []
    for s in stages:
        r = pipeline.results.get(s)
        err = pipeline.errors.get(s)
        stage_rows.append(
            {
                "stage": s,
                "status": str(getattr(pipeline.status[s], "value", pipeline.status[s])),
                "seconds": float(r.seconds) if r is not None else None,
                "summary": dict(r.summary) if r is not None else {},
                "error": str(err) if err is not None else None,
            }
        )
    try:
        size = scene_size(pipeline)
    except Exception:  # the report never fails for a summary number
        size = None
    data = {
        "title": title or f"Registration report: {len(pipeline.info)} scans",
        "created": time.strftime("%Y-%m-%d %H:%M:%S %z"),
        "units": units,
        "work_dir": str(pipeline.work_dir),
        "final_stage": pipeline.final_stage(),
        "scene_size": size,
        "resolution": pipeline.resolution.to_dict() if pipeline.resolution is not None else None,
        # every scan not in the alignment: left out by the user (``excluded``) or not connected to the rest
        "left_out": [n for n, nd in graph.nodes.items() if not nd.included],
        "excluded": [n for n in graph.nodes if n in graph.excluded],
        # files of the scan folder that could not be read, so are not in the alignment at all
        "unread": [f"{u['file']} ({u['reason']})" for u in pipeline.unread_files],
        "unfinished": pipeline.unfinished(),
        "overlap_threshold": thr,
        "counts": {
            "scans": len(pipeline.info),
            "included": len(graph.included_names()),
            "edges": len(graph.edges),
            "accepted": sum(e.accepted for e in graph.edges),
            "enabled": sum(e.enabled for e in graph.edges),
        },
        "total_seconds": sum(r["seconds"] or 0.0 for r in stage_rows),
        "scans": scans,
        "edges": edges,
        "stages": stage_rows,
        "config_yaml": pipeline.config.to_yaml(),
        "versions": software_versions(),
        "georef": None,  # write_report(georef=...) puts a georeference here
        "joins": join_summary(pipeline.check_joins()),
        "quality": quality_document(pipeline),
    }
    return _clean(data)


# ----------------------------------------------------------------------------------------- figures
def plane_axes(points: np.ndarray) -> np.ndarray:
    """``(2, 3)`` orthonormal axes of the plane best fitting ``points`` (their two principal directions),
    oriented so that the plane's normal points up (+z) and the axes are right-handed: a horizontal layout
    is shown as a plan view from above."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(P) == 0:
        return np.eye(3)[:2]
    X = P - P.mean(axis=0)
    if len(P) >= 2 and np.linalg.norm(X) > 0:
        _, _, Vt = np.linalg.svd(X, full_matrices=True)
    else:
        Vt = np.eye(3)
    a1, normal = Vt[0], Vt[2]
    if len(P) < 3 or np.linalg.matrix_rank(X, tol=1e-9 * max(np.abs(X).max(), 1e-12)) < 2:
        # collinear (or one) scans: any plane holds them; take the one closest to horizontal
        z = np.array([0.0, 0.0, 1.0])
        normal = z - a1 * (a1 @ z)
        if np.linalg.norm(normal) < 1e-9:
            normal = np.array([1.0, 0.0, 0.0]) - a1 * a1[0]
        normal /= np.linalg.norm(normal)
    if normal[2] < 0 or (normal[2] == 0 and normal.sum() < 0):
        normal = -normal
    if np.abs(a1).max() > 0 and a1[np.argmax(np.abs(a1))] < 0:
        a1 = -a1
    a2 = np.cross(normal, a1)
    return np.stack([a1, a2 / np.linalg.norm(a2)])


def pose_graph_figure(data: dict[str, Any], figsize: tuple[float, float] = (8.0, 6.5)) -> Any:
    """The pose graph picture (a matplotlib ``Figure``; no pyplot state)."""
    from matplotlib import colormaps
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    fig = Figure(figsize=figsize, dpi=110)
    ax = fig.add_subplot(1, 1, 1)
    scans = data["scans"]
    P = np.array([s["position"] for s in scans], dtype=np.float64).reshape(-1, 3)
    axes = plane_axes(P)
    xy = (P - P.mean(axis=0)) @ axes.T if len(P) else np.zeros((0, 2))
    where = {s["name"]: xy[i] for i, s in enumerate(scans)}
    vals = [e["rmse"] if e["rmse"] is not None else e["pairwise_rmse"] for e in data["edges"]]
    finite = [v for v in vals if v is not None and math.isfinite(v)]
    cmap = colormaps["viridis"]
    norm = Normalize(vmin=min(finite) if finite else 0.0, vmax=max(finite) if finite else 1.0)
    if finite and min(finite) == max(finite):
        norm = Normalize(vmin=min(finite) * 0.9, vmax=max(finite) * 1.1 + 1e-12)
    for e, v in zip(data["edges"], vals, strict=True):
        a, b = where[e["source"]], where[e["target"]]
        if e["state"] == "rejected":
            ax.plot([a[0], b[0]], [a[1], b[1]], ls=":", color="0.7", lw=0.8, zorder=1)
            continue
        color = cmap(norm(v)) if v is not None and math.isfinite(v) else "0.4"
        ls = "-" if e["state"] == "enabled" else "--"
        ax.plot([a[0], b[0]], [a[1], b[1]], ls=ls, color=color, lw=1.0 + 2.5 * float(e["weight"]), zorder=2)
    inc = np.array([s["included"] for s in scans], dtype=bool)
    if inc.any():
        ax.scatter(xy[inc, 0], xy[inc, 1], s=60, color="tab:red", edgecolor="k", zorder=3)
    if (~inc).any():
        ax.scatter(xy[~inc, 0], xy[~inc, 1], s=60, facecolor="white", edgecolor="tab:red", zorder=3)
    for i, s in enumerate(scans):
        ax.annotate(s["name"], xy[i], xytext=(4, 4), textcoords="offset points", fontsize=7, zorder=4)
    if finite:
        from matplotlib.cm import ScalarMappable

        sm = ScalarMappable(norm=norm, cmap=cmap)
        cb = fig.colorbar(sm, ax=ax, shrink=0.8)
        cb.set_label(f"edge RMSE under the global poses [{data['units']}]")
    handles = [
        Line2D([], [], color="k", ls="-", label="enabled"),
        Line2D([], [], color="k", ls="--", label="disabled"),
        Line2D([], [], color="0.7", ls=":", label="rejected by pairwise"),
        Line2D([], [], color="tab:red", marker="o", ls="", markeredgecolor="k", label="scan"),
    ]
    if (~inc).any():
        handles.append(Line2D([], [], color="tab:red", marker="o", ls="", markerfacecolor="white", label="left out"))
    ax.legend(handles=handles, loc="best", fontsize=7)
    ax.margins(0.12)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"first principal axis [{data['units']}]")
    ax.set_ylabel(f"second principal axis [{data['units']}]")
    ax.set_title("Pose graph (scan positions on their best-fitting plane; edge width = weight)", fontsize=9)
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    return fig


def residual_figure(data: dict[str, Any], figsize: tuple[float, float] = (8.0, 4.0)) -> Any:
    """Bar chart of each scan's point-to-plane residual (median and 90th percentile) in its overlap."""
    from matplotlib.figure import Figure

    rows = [s for s in data["scans"] if s["residuals"]]
    fig = Figure(figsize=figsize, dpi=110)
    ax = fig.add_subplot(1, 1, 1)
    x = np.arange(len(rows))
    med = [s["residuals"]["p2plane_median"] or 0.0 for s in rows]
    p90 = [s["residuals"]["p2plane_p90"] or 0.0 for s in rows]
    ax.bar(x - 0.2, med, width=0.4, label="median", color="tab:blue")
    ax.bar(x + 0.2, p90, width=0.4, label="90th percentile", color="tab:orange")
    ax.set_xticks(x, [s["name"] for s in rows], rotation=45, ha="right", fontsize=7)
    ax.set_ylabel(f"point-to-plane distance [{data['units']}]")
    ax.set_title(
        f"Per-scan residuals in the overlap (points within {fmt(data['overlap_threshold'])} of another scan)",
        fontsize=9,
    )
    ax.legend(fontsize=7)
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    return fig


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return base64.b64encode(buf.getvalue()).decode("ascii")


# -------------------------------------------------------------------------------------------- tables
EDGE_COLUMNS = ["source", "target", "method", "overlap", "pairwise RMSE", "RMSE", "weight", "state", "reason"]
SCAN_COLUMNS = [
    "scan", "points", "included", "overlap", "p2p median", "p2p p90", "p2plane median", "p2plane p90",
    "p2plane RMS", "nearest scan",
]
STAGE_COLUMNS = ["stage", "status", "seconds", "summary"]


def edge_rows(data: dict[str, Any]) -> list[list[str]]:
    return [
        [
            e["source"], e["target"], e["method"], pct(e["overlap"]), fmt(e["pairwise_rmse"]), fmt(e["rmse"]),
            fmt(e["weight"], 3), e["state"], e["reason"] or "",
        ]
        for e in data["edges"]
    ]


def scan_rows(data: dict[str, Any]) -> list[list[str]]:
    rows = []
    for s in data["scans"]:
        r = s["residuals"] or {}
        rows.append(
            [
                s["name"], fmt(s["points"]), fmt(s["included"]), pct(r.get("overlap_fraction")),
                fmt(r.get("p2p_median")), fmt(r.get("p2p_p90")), fmt(r.get("p2plane_median")),
                fmt(r.get("p2plane_p90")), fmt(r.get("p2plane_rms")), r.get("nearest_scan") or "–",
            ]
        )
    return rows


def georef_rows(data: dict[str, Any]) -> list[list[str]]:
    g = data.get("georef") or {}
    return [[p["target"], "yes" if p["used"] else "check only", ", ".join(p["scans"]),
             *residual_cells(p["residual"], p["error"], p.get("loo_error"), p["spread"], len(p["scans"]),
                             lambda x: f"{x:.4f}", missing="–")]
            for p in g.get("points", [])]


def georef_summary(data: dict[str, Any]) -> list[str]:
    g = data.get("georef")
    if not g:
        return []
    u = data["units"]
    out = [f"{sum(p['used'] for p in g['points'])} control points fitted ({g['mode']}): RMS {g['rms']:.4f} {u}, "
           f"max {g['max']:.4f} {u}"]
    if g.get("control_file"):
        out.append(f"control: {g['control_file']}; targets: {g.get('targets_file')}")
    if g.get("unmatched_targets"):
        out.append(f"picked but not surveyed: {', '.join(g['unmatched_targets'])}")
    if g.get("unused_control"):
        out.append(f"surveyed but picked in no scan: {', '.join(g['unused_control'])}")
    if g.get("geometry_factor") is not None:
        out.append(f"geometry factor: {g['geometry_factor']:.2g} (how much an error at the control points can grow "
                   "at the farthest scan)")
    out += [f"check: {w}" for w in g.get("warnings") or []]
    out.append("site_from_world:")
    out += ["  " + "  ".join(f"{v:17.6f}" for v in row) for row in g["site_from_world"]]
    return out


def stage_rows(data: dict[str, Any]) -> list[list[str]]:
    rows = []
    for s in data["stages"]:
        summary = fmt(s["summary"]) if s["summary"] else ""
        if s["stage"] == "diffusion_refinement" and s["summary"] and "accepted" in s["summary"]:
            checked = s["summary"].get("dense_fit_before") is not None
            verdict = (f"refinement ACCEPTED (lower edge loss{', dense fit no worse' if checked else ''})"
                       if s["summary"]["accepted"]
                       else "refinement NOT accepted: the previous poses were kept")
            summary = f"{verdict}; {summary}"
        if s["error"]:
            summary = (summary + "; " if summary else "") + f"error: {s['error']}"
        rows.append([s["stage"], s["status"], fmt(s["seconds"], 3), summary])
    return rows


# ---------------------------------------------------------------------------------------------- HTML
_TEMPLATE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>{{ d.title }}</title>
<style>
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 2em; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 1.6em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; font-size: 0.85em; margin: 0.5em 0; }
th, td { border: 1px solid #ccc; padding: 3px 7px; text-align: left; vertical-align: top; }
th { background: #f0f0f0; } tr.rejected td { color: #888; } tr.disabled td { font-style: italic; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
pre { background: #f7f7f7; padding: 0.8em; font-size: 0.8em; overflow-x: auto; }
img { max-width: 100%; } .meta td:first-child { font-weight: bold; }
</style>
</head>
<body>
<h1>{{ d.title }}</h1>
<table class="meta">
<tr><td>created</td><td>{{ d.created }}</td></tr>
<tr><td>software</td><td>Wednesday {{ d.versions.wednesday }}</td></tr>
<tr><td>work folder</td><td>{{ d.work_dir }}</td></tr>
<tr><td>scans</td><td>{{ d.counts.scans }} ({{ d.counts.included }} in the aligned graph)</td></tr>
<tr><td>edges</td><td>{{ d.counts.edges }} candidates, {{ d.counts.accepted }} accepted,
 {{ d.counts.enabled }} enabled</td></tr>
<tr><td>final stage</td><td>{{ d.final_stage or "none" }}{% if d.unfinished %}: the run did NOT finish
 ({{ d.unfinished }}), these poses are not an alignment{% endif %}</td></tr>
<tr><td>units</td><td>{{ d.units }}</td></tr>
<tr><td>scene size</td><td>{{ fmt(d.scene_size) }}</td></tr>
{% if d.resolution %}<tr><td>working resolution</td><td>voxel {{ fmt(d.resolution.voxel) }},
 fine voxel {{ fmt(d.resolution.fine_voxel) }} ({{ d.resolution.source }})</td></tr>{% endif %}
<tr><td>left out</td><td>{{ d.left_out | join(", ") if d.left_out else "none" }}{% if d.excluded %}
 (by the user: {{ d.excluded | join(", ") }}){% endif %}</td></tr>
<tr><td>files not read</td><td>{{ d.unread | join("; ") if d.unread else "none" }}</td></tr>
<tr><td>total stage time</td><td>{{ fmt(d.total_seconds, 3) }} s</td></tr>
</table>

<h2>Joins</h2>
<p id="joins-summary"{% if d.joins.flagged %} style="color:#b00; font-weight:bold"{% endif %}>{{ d.joins.text }}</p>
{% if d.joins.flagged %}<ul id="joins">{% for j in d.joins.flagged %}<li>{{ j.verdict | upper }}: {{ j.text }}</li>
{% endfor %}</ul>
<p>A flagged join is held together only by its own edges: nothing else confirms it. Check it in the 3D view;
disable a wrong edge, leave the group out, or add a scan that overlaps both groups.</p>{% endif %}

<h2>Tolerances and uncertainty</h2>
<p id="quality-summary"{% if d.quality.passed == false %} style="color:#b00; font-weight:bold"{% endif %}>{{ d.quality.text }}</p>
{% if d.quality.failures %}<ul id="quality-failures">{% for f in d.quality.failures[:30] %}<li>{{ f.kind }}
 {{ f.what }}: {{ fmt(f.value) }} &gt; {{ fmt(f.limit) }}</li>{% endfor %}</ul>{% endif %}
{% if d.quality.checked %}<p>Pose uncertainty from the pose graph: each edge's information from its correspondences,
propagated through the global solution with the reference scan fixed; positions at each scan's centroid
({{ d.units }}); scaled by the pose graph's a posteriori variance factor
({% if d.quality.variance_factor is not none %}{{ fmt(d.quality.variance_factor) }} with {{ d.quality.variance_dof }}
degrees of freedom{% else %}none: the graph has no loops, so these sigmas are a lower bound{% endif %}).</p>
<table id="uncertainty">
<tr><th>scan</th><th>rotation 1σ (°)</th><th>rotation 95 % (°)</th><th>position 1σ</th><th>position 95 %</th></tr>
{% for row in uncertainty %}<tr>{% for v in row %}<td{% if loop.index > 1 %} class="num"{% endif %}>{{ v }}</td>{% endfor %}</tr>
{% endfor %}</table>
{% if d.quality.check_links.held_out %}<p id="check-links">Check links: {{ d.quality.check_links.held_out | length }}
 edges held out of the global stages (config check_links). Under the final poses their rotation residual is
 {{ fmt(d.quality.check_links.check.rotation_median_deg) }}° median / {{ fmt(d.quality.check_links.check.rotation_max_deg) }}° max
 and their RMSE {{ fmt(d.quality.check_links.check.rmse_median) }} / {{ fmt(d.quality.check_links.check.rmse_max) }} {{ d.units }},
 against {{ fmt(d.quality.check_links.used.rotation_median_deg) }}° / {{ fmt(d.quality.check_links.used.rotation_max_deg) }}° and
 {{ fmt(d.quality.check_links.used.rmse_median) }} / {{ fmt(d.quality.check_links.used.rmse_max) }} {{ d.units }} for the
 {{ d.quality.check_links.used.edges }} edges that were used.</p>{% endif %}
<p>Loops: {{ d.quality.loops.count }} in a cycle basis of the used edges; the worst misclosures (the edges'
transforms composed round the loop; translation at its first scan's centroid):</p>
<table id="loops">
<tr><th>loop</th><th>rotation (°)</th><th>translation</th></tr>
{% for lp in d.quality.loops.worst[:10] %}<tr><td>{{ lp.scans | join(" → ") }}</td><td class="num">{{ fmt(lp.rotation_deg) }}</td>
<td class="num">{{ fmt(lp.translation) }}</td></tr>{% endfor %}</table>{% endif %}

<h2>Pose graph</h2>
<img id="pose-graph" alt="pose graph" src="data:image/png;base64,{{ graph_png }}">

<h2>Edges</h2>
<p>Overlap and pairwise RMSE from pairwise registration; RMSE under the global poses
({{ d.units }}); weight from robust rotation averaging.</p>
<table id="edges">
<tr>{% for c in edge_columns %}<th>{{ c }}</th>{% endfor %}</tr>
{% for e, row in edges %}<tr class="{{ e.state }}">{% for v in row %}<td{% if loop.index in [4, 5, 6, 7] %}
 class="num"{% endif %}>{{ v }}</td>{% endfor %}</tr>
{% endfor %}</table>

<h2>Per-scan residuals</h2>
<p>Each scan's working points under the global poses, matched to the nearest point of any other scan;
statistics over the points within {{ fmt(d.overlap_threshold) }} {{ d.units }} of another scan
(point-to-plane: along the nearest point's normal).</p>
<img id="residuals" alt="per-scan residuals" src="data:image/png;base64,{{ residual_png }}">
<table id="scans">
<tr>{% for c in scan_columns %}<th>{{ c }}</th>{% endfor %}</tr>
{% for row in scans %}<tr>{% for v in row %}<td{% if 2 <= loop.index <= 9 and loop.index != 3 %} class="num"{% endif %}>{{ v }}</td>
{% endfor %}</tr>
{% endfor %}</table>

{% if d.georef %}<h2>Georeference</h2>
<p>Control points: residuals after the fit of site_from_world ({{ d.units }}), the residual of each point
when the fit is made without it (leave-one-out), and for targets picked in several scans how far apart
the scans put them.</p>
<pre id="georef-summary">{{ georef_summary | join("\n") }}</pre>
<table id="georef">
<tr>{% for c in georef_columns %}<th>{{ c }}</th>{% endfor %}</tr>
{% for row in georef %}<tr>{% for v in row %}<td{% if loop.index > 3 %} class="num"{% endif %}>{{ v }}</td>
{% endfor %}</tr>
{% endfor %}</table>
{% endif %}
<h2>Stages</h2>
<table id="stages">
<tr>{% for c in stage_columns %}<th>{{ c }}</th>{% endfor %}</tr>
{% for row in stages %}<tr>{% for v in row %}<td{% if loop.index == 3 %} class="num"{% endif %}>{{ v }}</td>
{% endfor %}</tr>
{% endfor %}</table>

<h2>Configuration</h2>
<pre id="config">{{ d.config_yaml }}</pre>

<h2>Software</h2>
<table id="versions">
{% for k, v in d.versions.items() %}<tr><td>{{ k }}</td><td>{{ v }}</td></tr>
{% endfor %}</table>

<script type="application/json" id="report-data">{{ data_json | safe }}</script>
</body>
</html>
"""


def uncertainty_rows(data: dict[str, Any]) -> list[list[str]]:
    """The pose uncertainty table: scan, rotation 1 sigma and 95 % (degrees), position 1 sigma and 95 %."""
    rows = []
    for name, u in (data.get("quality", {}).get("uncertainty") or {}).items():
        if u.get("reference"):
            rows.append([name, "reference", "", "", ""])
        else:
            rows.append([name, fmt(u["rotation_sigma_deg"]), fmt(u["rotation_95_deg"]), fmt(u["position_sigma"]),
                         fmt(u["position_95"])])
    return rows


def render_html(data: dict[str, Any]) -> str:
    """The self-contained HTML report of :func:`collect_report`'s data."""
    import jinja2

    env = jinja2.Environment(autoescape=True, undefined=jinja2.StrictUndefined)
    tmpl = env.from_string(_TEMPLATE)
    data_json = json.dumps(data, indent=None, allow_nan=False).replace("</", "<\\/")
    return tmpl.render(
        d=data,
        fmt=fmt,
        graph_png=_png(pose_graph_figure(data)),
        residual_png=_png(residual_figure(data)),
        edge_columns=EDGE_COLUMNS,
        edges=list(zip(data["edges"], edge_rows(data), strict=True)),
        scan_columns=SCAN_COLUMNS,
        scans=scan_rows(data),
        stage_columns=STAGE_COLUMNS,
        stages=stage_rows(data),
        georef_columns=TABLE_COLUMNS,
        georef=georef_rows(data),
        georef_summary=georef_summary(data),
        uncertainty=uncertainty_rows(data),
        data_json=data_json,
    )


# ----------------------------------------------------------------------------------------------- PDF
_A4 = (8.27, 11.69)


def _text_page(pdf: Any, title: str, lines: list[str], mono: bool = True) -> None:
    from matplotlib.figure import Figure

    per_page = 78
    chunks = [lines[i : i + per_page] for i in range(0, max(len(lines), 1), per_page)] or [[]]
    for k, chunk in enumerate(chunks):
        fig = Figure(figsize=_A4)
        fig.text(0.06, 0.965, title + (f" ({k + 1}/{len(chunks)})" if len(chunks) > 1 else ""), fontsize=12,
                 weight="bold", va="top")
        fig.text(0.06, 0.935, "\n".join(chunk), fontsize=7, va="top", family="monospace" if mono else None)
        pdf.savefig(fig)


def _table_pages(pdf: Any, title: str, columns: list[str], rows: list[list[str]], widths: list[int]) -> None:
    from matplotlib.figure import Figure

    per_page = 40
    cut = [[textwrap.shorten(str(v), width=w, placeholder="…") for v, w in zip(r, widths, strict=True)] for r in rows]
    pages = [cut[i : i + per_page] for i in range(0, len(cut), per_page)] or [[]]
    for k, chunk in enumerate(pages):
        fig = Figure(figsize=(_A4[1], _A4[0]))  # landscape
        fig.text(0.04, 0.96, title + (f" ({k + 1}/{len(pages)})" if len(pages) > 1 else ""), fontsize=12,
                 weight="bold", va="top")
        ax = fig.add_axes((0.03, 0.03, 0.94, 0.88))
        ax.axis("off")
        if chunk:
            tab = ax.table(cellText=chunk, colLabels=columns, loc="upper left", cellLoc="left",
                           colWidths=[w / sum(widths) for w in widths])
            tab.auto_set_font_size(False)
            tab.set_fontsize(6.5)
            tab.scale(1.0, 1.15)
        else:
            ax.text(0.0, 1.0, "(none)", va="top")
        pdf.savefig(fig)


def render_pdf(data: dict[str, Any], path: Path) -> None:
    """Write the report as a PDF (matplotlib pages) to ``path``."""
    from matplotlib.backends.backend_pdf import PdfPages

    summary = [
        f"created: {data['created']}",
        f"software: Wednesday {data['versions']['wednesday']}",
        f"work folder: {data['work_dir']}",
        f"scans: {data['counts']['scans']} ({data['counts']['included']} in the aligned graph)",
        f"edges: {data['counts']['edges']} candidates, {data['counts']['accepted']} accepted, "
        f"{data['counts']['enabled']} enabled",
        f"final stage: {data['final_stage'] or 'none'}"
        + (f": the run did NOT finish ({data['unfinished']})" if data.get("unfinished") else ""),
        f"units: {data['units']}   scene size: {fmt(data['scene_size'])}",
        f"left out: {', '.join(data['left_out']) if data['left_out'] else 'none'}"
        + (f" (by the user: {', '.join(data['excluded'])})" if data.get("excluded") else ""),
        f"files not read: {'; '.join(data['unread']) if data.get('unread') else 'none'}",
        f"total stage time: {fmt(data['total_seconds'], 3)} s",
        f"tolerances: {data['quality']['text']}",
        *([f"check links: {len(data['quality']['check_links']['held_out'])} held out; rotation residual median "
           f"{fmt(data['quality']['check_links']['check']['rotation_median_deg'])} deg (used edges "
           f"{fmt(data['quality']['check_links']['used']['rotation_median_deg'])}), RMSE median "
           f"{fmt(data['quality']['check_links']['check']['rmse_median'])} (used "
           f"{fmt(data['quality']['check_links']['used']['rmse_median'])})"]
          if data["quality"].get("check_links", {}).get("held_out") else []),
        *(f"  {f['kind']} {f['what']}: {fmt(f['value'])} > {fmt(f['limit'])}" for f in data["quality"]["failures"][:6]),
        f"joins: {data['joins']['text']}",
        *(line for j in data["joins"]["flagged"][:6]
          for line in textwrap.wrap(f"{j['verdict'].upper()}: {j['text']}", 130, initial_indent="  ",
                                    subsequent_indent="    ")),
    ]
    meta = {"Title": data["title"], "Creator": f"Wednesday {data['versions']['wednesday']}"}
    with PdfPages(path, metadata=meta) as pdf:
        fig = pose_graph_figure(data, figsize=_A4)
        fig.subplots_adjust(top=0.78)
        fig.text(0.06, 0.975, data["title"], fontsize=14, weight="bold", va="top")
        fig.text(0.06, 0.95, "\n".join(summary), fontsize=8, va="top")
        pdf.savefig(fig)
        pdf.savefig(residual_figure(data, figsize=(_A4[1], _A4[0] * 0.8)))
        _table_pages(pdf, "Edges", EDGE_COLUMNS, edge_rows(data), [18, 18, 24, 8, 9, 9, 7, 9, 40])
        _table_pages(pdf, "Per-scan residuals", SCAN_COLUMNS, scan_rows(data), [24, 9, 6, 8, 9, 9, 9, 9, 9, 24])
        if data["quality"].get("checked"):
            _table_pages(pdf, "Pose uncertainty", ["scan", "rot 1σ (°)", "rot 95 % (°)", "pos 1σ", "pos 95 %"],
                         uncertainty_rows(data), [30, 12, 12, 12, 12])
            _text_page(pdf, "Loops (worst misclosures)", [
                f"{lp['rotation_deg']:8.3f} deg  {fmt(lp['translation']):>10}  {' -> '.join(lp['scans'])}"
                for lp in data["quality"]["loops"]["worst"][:40]] or ["no loop"])
        if data.get("georef"):
            _text_page(pdf, "Georeference", georef_summary(data))
            _table_pages(pdf, "Georeference: control points", TABLE_COLUMNS, georef_rows(data),
                         [14, 9, 34, 10, 10, 10, 10, 12, 10])
        lines = []
        for row in stage_rows(data):
            lines.append(f"{row[0]:<26} {row[1]:<8} {row[2]:>9} s")
            lines += ["    " + w for w in textwrap.wrap(row[3], 110)] if row[3] else []
        _text_page(pdf, "Stages", lines)
        _text_page(pdf, "Configuration", data["config_yaml"].splitlines())
        _text_page(pdf, "Software", [f"{k:<12} {v}" for k, v in data["versions"].items()])


# ------------------------------------------------------------------------------------------- writing
def write_report(pipeline: Any, out_dir: str | Path, *, pdf: bool = True, title: str | None = None,
                 georef: str | Path | None = None) -> list[Path]:
    """Write ``report.html`` (and ``report.pdf``) into ``out_dir``, atomically.

    Parameters
    ----------
    pipeline:
        An :class:`engine.app.pipeline.Pipeline` in any state (a failed or partial run gives a partial report).
    out_dir:
        Destination folder (created).
    pdf:
        Also write the PDF.
    title:
        Report title (default: ``"Registration report: <n> scans"``).
    georef:
        A georeference file (:mod:`engine.app.georef`): the report adds its control-point table.

    Returns
    -------
    list of pathlib.Path
        ``[report.html]`` or ``[report.html, report.pdf]``.

    Raises
    ------
    ExportError
        When a file cannot be written (no half-written file is left).
    """
    from engine.io._common import atomic_write

    out = Path(out_dir)
    t0 = time.perf_counter()
    paths = [out / "report.html"]
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ExportError(paths[0], f"cannot create {out}: {exc.strerror or exc}") from None
    data = collect_report(pipeline, title)
    if georef is not None:
        data["georef"] = read_georeference(georef, pipeline.graph.poses())
    text = render_html(data)
    with atomic_write(paths[0]) as tmp:
        tmp.write_text(text, encoding="utf-8")
        tmp.chmod(0o644)
    if pdf:
        paths.append(out / "report.pdf")
        with atomic_write(paths[1]) as tmp:
            try:
                render_pdf(data, tmp)
            except (OSError, ExportError):
                raise
            except Exception as exc:
                raise ExportError(paths[1], f"PDF rendering failed: {exc}") from exc
            tmp.chmod(0o644)
    log.info("report written to %s (%.1f s)", ", ".join(str(p) for p in paths), time.perf_counter() - t0)
    return paths


def read_georeference(path: str | Path, world_from_scan: Any = None) -> dict[str, Any]:
    """A georeference file's document (checked: its transform is rigid, its points are listed, and it was
    fitted under ``world_from_scan`` when given)."""
    from engine.app.georef import read_georeference as read
    from engine.core.errors import InputFileError

    path = Path(path)
    _, doc = read(path, world_from_scan)  # InputFileError for a file that is not one
    need = {"target", "used", "scans", "residual", "error", "spread"}
    points = doc.get("points")
    if (not isinstance(points, list) or not {"rms", "max", "mode"} <= set(doc)
            or not all(isinstance(p, dict) and need <= set(p) for p in points)):
        raise InputFileError(path, "not a georeference of `wednesday georef` (no control points in it)")
    return _clean(doc)


def html_text(s: str) -> str:
    """``s`` as the report's HTML writes it (escaped), for tests and tools that search the report."""
    from markupsafe import escape

    return str(escape(s))
