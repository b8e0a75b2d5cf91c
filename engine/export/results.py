"""Rebuild a :class:`~engine.app.pipeline.Pipeline` from a finished results folder and its scan folder, for
reports and exports of a past alignment (``wednesday report`` / ``wednesday export``).

The folder's ``poses.json``, ``graph.json`` (edges, states, metrics, residuals), ``config.yaml``,
``summary.json`` (working resolution, left-out scans) and ``stages/*.json`` (status, wall time, summary)
are restored. The scans are read one file at a time: the pipeline keeps, per scan, its true point count and
content fingerprint and a light working copy (fine-voxel points and normals, no features), never the full
points, so exports re-read the files. Such a pipeline is for reporting and exporting, not for re-running
pairwise registration.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from engine.core.errors import ExportError, ScanReadError, UsageError, WednesdayError

log = logging.getLogger(__name__)


def _read_json(path: Path) -> Any:
    """A results file's JSON object; a ``UsageError`` (a ``ConfigError``) naming the file when it cannot be
    read or is no object (not "invalid configuration": it is a results file)."""
    from engine.core.fileio import read_input_text

    text = read_input_text(path, lambda reason: UsageError(f"not a readable results file: {reason}", path))
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise UsageError(f"not a readable results file: not JSON ({exc})", path) from None
    except RecursionError:
        raise UsageError("not a readable results file: its JSON is nested too deeply", path) from None
    if not isinstance(data, dict):
        raise UsageError(f"not a readable results file: expected a JSON object, got {type(data).__name__}", path)
    return data


def load_results_graph(results_dir: str | Path) -> Any:
    """The pose graph of a results folder: poses from ``poses.json``; edges (transform, state, metrics,
    weight, residuals) and the included flags from ``graph.json`` when present.

    Raises
    ------
    UsageError
        For a missing or unreadable ``poses.json``.
    """
    from engine.app.evaluation import load_poses
    from engine.core.graph import Edge, PoseGraph

    results_dir = Path(results_dir)
    poses_path = results_dir / "poses.json"
    if not poses_path.is_file():
        raise UsageError("no poses.json: not a results folder", results_dir)
    poses, _units = load_poses(poses_path)
    graph = PoseGraph(poses)
    graph.set_poses(poses)
    doc = _read_json(results_dir / "graph.json") if (results_dir / "graph.json").is_file() else {}
    for s in doc.get("scans", []):
        node = graph.nodes.get(s.get("name"))
        if node is not None:
            node.included = bool(s.get("included", True))
            node.num_points = int(s.get("num_points") or 0)
            node.fingerprint = str(s.get("fingerprint") or "")
            if s.get("excluded"):
                graph.excluded.add(node.name)
    for e in doc.get("edges", []):
        try:
            graph.add_edge(
                Edge(
                    source=e["source"], target=e["target"],
                    target_from_source=np.asarray(e["target_from_source"], dtype=np.float64),
                    method=e.get("method", "unknown"), metrics=dict(e.get("metrics") or {}),
                    accepted=bool(e.get("accepted", True)), reason=e.get("reason", ""),
                    enabled=bool(e.get("enabled", True)), weight=float(e.get("weight", 1.0)),
                    residuals={k: dict(v) for k, v in (e.get("residuals") or {}).items()},
                    user_set=bool(e.get("user_set", False)),
                    auto_disabled=e.get("state") == "auto-disabled",
                    disabled_reason=str(e.get("disabled_reason") or ""),
                )
            )
        except (WednesdayError, KeyError, TypeError, ValueError) as exc:
            log.warning("ignoring an edge of %s: %s", results_dir / "graph.json", exc)
    return graph


def load_results_pipeline(results_dir: str | Path, scan_folder: str | Path) -> Any:
    """A pipeline holding the state of a finished alignment.

    Parameters
    ----------
    results_dir:
        Folder written by ``wednesday align`` (needs ``poses.json``).
    scan_folder:
        The scans it aligned (scan names are paths relative to it).

    Returns
    -------
    engine.app.pipeline.Pipeline
        Poses, edges, stage results, config and resolution restored; ``pipeline.scans`` empty.

    Raises
    ------
    UsageError
        For a missing or unreadable results file.
    ExportError
        For a scan of ``poses.json`` that the scan folder no longer holds.
    """
    from engine.app.evaluation import load_poses
    from engine.app.pipeline import Pipeline
    from engine.core.config import PipelineConfig
    from engine.core.scan import Scan
    from engine.io import read_scan_file
    from engine.io.scan_source import ScanHandle
    from engine.matching.preprocess import prepare_scan
    from engine.matching.resolution import Resolution, choose_resolution
    from engine.stages.base import StageResult, StageStatus

    results_dir, scan_folder = Path(results_dir), Path(scan_folder)
    poses_path = results_dir / "poses.json"
    if not poses_path.is_file():
        raise UsageError("no poses.json: not a results folder", results_dir)
    poses, _units = load_poses(poses_path)
    cfg_path = results_dir / "config.yaml"
    config = PipelineConfig.load(cfg_path) if cfg_path.is_file() else PipelineConfig.model_validate({})
    summary = _read_json(results_dir / "summary.json") if (results_dir / "summary.json").is_file() else {}
    resolution = None
    if isinstance(summary.get("resolution"), dict):
        try:
            resolution = Resolution(**summary["resolution"])
        except TypeError:
            log.warning("ignoring the resolution in %s", results_dir / "summary.json")

    from engine.export.sources import _split_name

    handles: list[ScanHandle] = []
    working: dict[str, Any] = {}
    cache_file: Path | None = None
    cache: dict[int, Scan] = {}
    missing = []
    for name in poses:
        rel, idx = _split_name(name)
        path = scan_folder / rel
        if path != cache_file:
            cache_file, cache = path, {}
            if not path.is_file():
                missing.append(str(path))
                continue
            try:
                cache = {s.index_in_file: s for s in read_scan_file(path, rel)}
            except ScanReadError as exc:
                raise ExportError(path, f"cannot re-read scan {name!r}: {exc.reason}") from exc
        scan = cache.pop(idx, None)
        if scan is None:
            if path.is_file():
                missing.append(f"{path} (scan {idx})")
            continue
        if resolution is None:
            resolution = choose_resolution([scan.points], config.resolution, config.seed)
        origin = config.sensor_origins.get(name)
        ws = prepare_scan(scan, resolution, config.pairwise.classical,
                          max_layering=config.pairwise.verification.max_layering, with_features=False,
                          sensor_origin=None if origin is None else np.asarray(origin, dtype=np.float64))
        # described, then released: an export reads the scan again
        handles.append(ScanHandle.of(scan, rel, hold=False, preview_points=0))
        working[name] = ws
        del scan
    if missing:
        raise ExportError(scan_folder, f"scans of {poses_path} not found: {', '.join(dict.fromkeys(missing))}")
    restored = load_results_graph(results_dir)
    changed = [h.name for h in handles if h.name in restored.nodes and restored.nodes[h.name].fingerprint
               and restored.nodes[h.name].fingerprint != h.fingerprint]
    if changed:
        raise ExportError(scan_folder, f"scans changed since the alignment in {results_dir}: {', '.join(changed)} "
                          "(their content differs from what was aligned); give the scan folder that was aligned")
    pipe = Pipeline(handles, config, work_dir=results_dir, keep_scans=False)
    pipe.resolution = resolution
    pipe.working = working
    for n, node in restored.nodes.items():
        if n in pipe.graph.nodes:
            pipe.graph.nodes[n].world_from_scan = node.world_from_scan
            pipe.graph.nodes[n].included = node.included
    for e in restored.edges:
        pipe.graph.add_edge(e)
    pipe.left_out = list(summary.get("left_out_scans") or [])
    for s in pipe.stages:
        p = results_dir / "stages" / f"{s}.json"
        if not p.is_file():
            continue
        row = _read_json(p)
        try:
            pipe.status[s] = StageStatus(row.get("status", "pending"))
        except ValueError:
            pipe.status[s] = StageStatus.PENDING
        if row.get("seconds") is not None:
            pipe.results[s] = StageResult(stage=s, seconds=float(row["seconds"]), summary=dict(row.get("summary") or {}))
        if row.get("error"):
            pipe.errors[s] = WednesdayError(str(row["error"]))
    log.info("restored %d scans and %d edges from %s", len(pipe.info), len(pipe.graph.edges), results_dir)
    return pipe
