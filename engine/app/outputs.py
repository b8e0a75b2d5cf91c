"""Result files of an alignment, all written atomically into ``OUT_DIR``.

* ``poses.json``: ``{"convention", "units", "scans": [{"name", "world_from_scan"}]}``, one entry per scan,
  names as in the scan folder (comparable with ground truth files);
* ``graph.json``: every candidate pair with its transform, state, method, metrics and per-stage residuals;
* ``config.yaml``: the configuration actually used;
* ``stages/<stage>.json``: each stage's status, wall time and summary numbers;
* ``summary.json``: the whole run at a glance (scene size, resolution, stage table, left-out scans).
"""

from __future__ import annotations

import errno
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from engine import __version__
from engine.app.joins import join_summary
from engine.app.quality import quality_document
from engine.core.graph import Edge, PoseGraph

log = logging.getLogger(__name__)

POSE_CONVENTION = "p_world = world_from_scan @ [x, y, z, 1]^T (4x4, row-major; maps scan coordinates into the world)"
SITE_CONVENTION = ("p_site = site_from_scan @ [x, y, z, 1]^T (4x4, row-major; georeferenced: site_from_scan = "
                   "site_from_world @ world_from_scan)")
EDGE_CONVENTION = "p_target = target_from_source @ [x, y, z, 1]^T (4x4, row-major)"


def _clean(v: Any) -> Any:
    """JSON-safe values (numpy scalars, NaN/inf as null)."""
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if isinstance(v, np.ndarray):
        return _clean(v.tolist())
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def poses_document(graph: PoseGraph, units: str = "m", site_from_world: np.ndarray | None = None,
                   unfinished: str | None = None, uncertainty: dict[str, Any] | None = None) -> dict[str, Any]:
    """``poses.json``; with ``site_from_world`` (a georeference) the poses are ``site_from_scan``, under a
    ``site_from_scan`` key, and the document says so. ``unfinished`` (``Pipeline.unfinished``): the run did
    not finish, so the poses are not an alignment; the document says ``"complete": false`` and why, and
    export refuses it (:func:`alignment_unfinished`). ``uncertainty`` (``Pipeline.pose_uncertainty``): each
    scan's entry gets its pose uncertainty (sigmas at its centroid, see :mod:`engine.app.uncertainty`)."""
    doc: dict[str, Any] = {"convention": POSE_CONVENTION if site_from_world is None else SITE_CONVENTION,
                           "units": units, "complete": unfinished is None}
    if unfinished is not None:
        doc["unfinished"] = unfinished
    if site_from_world is None:
        # ``included`` false: the scan is not in the alignment (left out by the user, or not connected), and
        # its pose is the last one it had
        doc["scans"] = [{"name": n, "world_from_scan": node.world_from_scan.tolist(), "included": node.included}
                        for n, node in graph.nodes.items()]
    else:
        S = np.asarray(site_from_world, dtype=np.float64)
        doc["site_from_world"] = S.tolist()
        doc["scans"] = [{"name": n, "site_from_scan": (S @ node.world_from_scan).tolist(), "included": node.included}
                        for n, node in graph.nodes.items()]
    if uncertainty:
        for entry in doc["scans"]:
            u = uncertainty.get(entry["name"])
            if u is not None:
                # in site coordinates only the sizes: the directions and the anchor are world coordinates
                entry["uncertainty"] = _clean({k: v for k, v in u.to_dict().items()
                                               if k not in ("position_directions", "anchor", "covariance")}
                                              if site_from_world is not None else u.to_dict())
    return doc


def alignment_unfinished(results_dir: str | Path) -> str | None:
    """Why the poses of a results folder are not an alignment (its ``poses.json`` says the run did not
    finish), or None (finished, or written before the file said)."""
    import json

    try:
        doc = json.loads((Path(results_dir) / "poses.json").read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        return None  # the readers name an unreadable file
    if isinstance(doc, dict) and doc.get("complete") is False:
        return str(doc.get("unfinished") or "the run did not finish")
    return None


#: the files of a results folder that describe one run (kept together in ``previous/``, see write_results)
RESULT_FILES = ("poses.json", "poses.csv", "graph.json", "config.yaml", "summary.json", "report.html",
                "report.pdf", "stages")


def _keep_previous(out: Path) -> Path | None:
    """Before an unfinished run writes into ``out``: move a finished run's result files there into
    ``out/previous`` (replacing what that held), so that a failed or cancelled re-run never overwrites a
    finished alignment. Returns the folder, or None when ``out`` holds no finished alignment."""
    import shutil

    if not (out / "poses.json").is_file() or alignment_unfinished(out) is not None:
        return None
    prev = out / "previous"
    if prev.exists():
        shutil.rmtree(prev)
    prev.mkdir()
    for name in RESULT_FILES:
        if (out / name).exists():
            (out / name).rename(prev / name)
    return prev


def edge_document(e: Edge, graph: PoseGraph | None = None) -> dict[str, Any]:
    """An edge of ``graph.json``; with its ``graph``, whether the global stages use it (``used``: enabled,
    and both scans in the alignment; an enabled edge of a scan left out is ``unused``)."""
    used = e.enabled if graph is None else graph.is_used(e)
    if e.enabled and e.check_link:
        state = "check-link"  # held out of the global stages to check their result
    elif e.enabled:
        state = "enabled" if used else "unused"
    elif not e.accepted:
        state = "rejected"
    elif e.auto_disabled:
        state = "auto-disabled"
    else:
        state = "disabled"
    return _clean(
        {
            "source": e.source,
            "target": e.target,
            "target_from_source": e.target_from_source.tolist(),
            "enabled": e.enabled,
            "used": used,
            "accepted": e.accepted,
            "state": state,
            "reason": e.reason,
            "disabled_reason": e.disabled_reason,
            "user_set": e.user_set,
            "method": e.method,
            "weight": e.weight,
            "correspondences": e.num_correspondences,
            "metrics": e.metrics,
            "residuals": e.residuals,
        }
    )


def graph_document(graph: PoseGraph) -> dict[str, Any]:
    return {
        "convention": EDGE_CONVENTION,
        "scans": [
            {"name": n, "included": node.included, "excluded": n in graph.excluded, "num_points": node.num_points,
             **({"fingerprint": node.fingerprint} if node.fingerprint else {})}
            for n, node in graph.nodes.items()
        ],
        "edges": [edge_document(e, graph) for e in graph.edges],
    }


class _Staged:
    """Files written under temporary names beside their final ones, then renamed into place together
    (:meth:`commit`), so that a write that fails (a full disk, a name taken by a folder) leaves the final
    names as they were; :meth:`discard` removes the temporary files."""

    def __init__(self) -> None:
        self.files: list[tuple[Path, Path]] = []  # (temporary, final)

    def add(self, path: Path, text: str, folder: Path) -> None:
        """Write ``text`` for ``path`` into a temporary file in ``folder`` (on the same file system)."""
        import os

        from engine.core.fileio import new_temporary

        fd, tmp = new_temporary(path, folder)
        self.files.append((Path(tmp), path))
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(text)
                fh.flush()
                os.fsync(fh.fileno())
        except OSError as exc:
            raise OSError(exc.errno, exc.strerror, str(path)) from None

    def commit(self) -> None:
        import os

        for _tmp, final in self.files:  # a final name held by a folder would fail the renames half-way
            if final.is_dir() and not final.is_symlink():
                raise IsADirectoryError(errno.EISDIR, "a folder has that name", str(final))
        for tmp, final in self.files:
            try:
                os.replace(tmp, final)
            except OSError as exc:
                raise OSError(exc.errno, exc.strerror, str(final)) from None

    def discard(self) -> None:
        import contextlib

        for tmp, _final in self.files:
            with contextlib.suppress(OSError):
                tmp.unlink()


def write_results(pipeline: Any, out_dir: str | Path) -> dict[str, Path]:
    """Write every result file of a pipeline into ``out_dir``; returns their paths by kind.

    All of them are written under temporary names first and renamed into place once all are written (the
    stage files, then ``summary.json``, ``config.yaml``, ``graph.json`` and, last, ``poses.json``): a write
    that fails (a full disk, a name taken by a folder) leaves the folder's earlier results as they were.
    Only a rename failing part way (rare: the names are checked first) can leave some files renamed; and
    for an unfinished run the finished alignment the folder held is moved to ``previous/`` before the
    renames, so it is kept there whatever happens after.

    Raises
    ------
    ExportError
        When a file cannot be written (a full disk, no permission, a name taken by a file or a folder),
        naming it.
    """
    from engine.core.errors import ExportError

    out = Path(out_dir)
    staged = _Staged()
    try:
        paths = _write_results(pipeline, out, staged)
    except OSError as exc:
        staged.discard()
        raise ExportError(getattr(exc, "filename", None) or out,
                          f"cannot write the results: {exc.strerror or exc}") from None
    except BaseException:
        staged.discard()
        raise
    return paths


def _write_results(pipeline: Any, out: Path, staged: _Staged) -> dict[str, Path]:
    from engine.stages.base import StageStatus

    if out.exists() and not out.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, "it is a file, not a folder", str(out))
    out.mkdir(parents=True, exist_ok=True)
    units = pipeline.units
    paths = {
        "poses": out / "poses.json",
        "graph": out / "graph.json",
        "config": out / "config.yaml",
        "summary": out / "summary.json",
    }
    unfinished = pipeline.unfinished()
    rows = stage_rows(pipeline)
    stage_files = [(out / "stages" / f"{r['stage']}.json", _clean(r)) for r in rows
                   if pipeline.results.get(r["stage"]) is not None or r["stage"] in pipeline.errors
                   or pipeline.status[r["stage"]] == StageStatus.SKIPPED]
    summary = summary_document(pipeline, rows)
    # every document is made before anything is written, then written under temporary names
    texts = [(f, _json_text(d)) for f, d in stage_files] + [
        (paths["summary"], _json_text(summary)),
        (paths["config"], pipeline.config.to_yaml()),
        (paths["graph"], _json_text(graph_document(pipeline.graph))),
        (paths["poses"], _json_text(poses_document(pipeline.graph, units, unfinished=unfinished,
                                                   uncertainty=pipeline.pose_uncertainty()))),
    ]
    stages = out / "stages"
    if (stages.exists() or stages.is_symlink()) and not stages.is_dir():
        raise FileExistsError(errno.EEXIST, "a file has the name of the stages folder", str(stages))
    for f, text in texts:  # all in ``out`` itself: moving a finished run into previous/ leaves them be
        staged.add(f, text, out)
    if unfinished is not None:
        prev = _keep_previous(out)
        if prev is not None:
            paths["previous"] = prev
            log.warning(
                "this run did not finish (%s): the finished alignment that %s held is kept in %s", unfinished, out,
                prev)
    stages.mkdir(exist_ok=True)
    staged.commit()
    return paths



def stage_rows(pipeline: Any) -> list[dict[str, Any]]:
    """One row per stage of ``pipeline``: its status, wall time, summary numbers and error."""
    rows = []
    for s in pipeline.stages:
        res = pipeline.results.get(s)
        rows.append({
            "stage": s,
            "status": pipeline.status[s].value,
            "seconds": res.seconds if res is not None else None,
            "summary": res.summary if res is not None else {},
            "error": str(pipeline.errors[s]) if s in pipeline.errors else None,
        })
    return rows


def summary_document(pipeline: Any, rows: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """The content of ``summary.json``: the whole run at a glance (JSON-safe)."""
    unfinished = pipeline.unfinished()
    summary = {
        "engine_version": __version__,
        "scans": len(pipeline.info),
        "units": pipeline.units,
        "resolution": pipeline.resolution.to_dict() if pipeline.resolution else None,
        "scene_size": scene_size(pipeline),
        "final_stage": pipeline.final_stage(),
        "complete": unfinished is None,
        "unfinished": unfinished,
        "left_out_scans": pipeline.left_out,
        # files of the scan folder that could not be read (not in the alignment at all), with why
        "unread_files": list(pipeline.unread_files),
        "notices": list(pipeline.notices),
        "excluded_scans": list(pipeline.config.excluded_scans),
        # whether the pairs were registered in 4 DoF (levelled setups), and the evidence per scan
        "levelled": None if getattr(pipeline, "level", None) is None else pipeline.level.to_dict(),
        "edges": {
            "candidates": len(pipeline.graph.edges),
            "accepted": sum(e.accepted for e in pipeline.graph.edges),
            "enabled": sum(e.enabled for e in pipeline.graph.edges),
            # used by the global stages: enabled, and both scans in the alignment
            "used": sum(pipeline.graph.is_used(e) for e in pipeline.graph.edges),
        },
        "stages": rows if rows is not None else stage_rows(pipeline),
        # joins between groups of scans that few edges hold together, and whether other pairs support them
        "joins": join_summary(pipeline.check_joins()),
        # pose uncertainty, loop misclosures, and the tolerance checks
        "quality": quality_document(pipeline),
    }
    return dict(_clean(summary))

def _json_text(data: Any) -> str:
    import json

    return json.dumps(data, indent=1) + "\n"  # as fileio.atomic_write_json writes it


def scene_size(pipeline: Any) -> float | None:
    """Diagonal of the aligned scans' robust bounding box (working copies under the current poses)."""
    from engine.app.evaluation import scene_size_of
    from engine.core.geometry import transform_points

    if not pipeline.working:
        return None
    pts = [
        transform_points(pipeline.graph.pose(n), ws.coarse)
        for n, ws in pipeline.working.items()
        if pipeline.graph.nodes[n].included
    ]
    return scene_size_of(pts) if pts else None
