"""Pose tables: ``poses.json`` (the engine's layout), ``poses.csv`` (4x4 row-major and quaternion +
translation per scan) and ``graph.json`` (the pose graph with edge metrics), all written atomically."""

from __future__ import annotations

import csv
import io
import logging
from pathlib import Path
from typing import Any

import numpy as np

from engine.app.outputs import graph_document, poses_document
from engine.core.errors import ExportError
from engine.core.fileio import atomic_write_json, atomic_write_text
from engine.core.geometry import quaternion_to_rotation, rotation_to_quaternion
from engine.core.graph import PoseGraph

log = logging.getLogger(__name__)

MATRIX_COLUMNS = [f"m{r}{c}" for r in range(4) for c in range(4)]
CSV_COLUMNS = ["name", "included", *MATRIX_COLUMNS, "qx", "qy", "qz", "qw", "tx", "ty", "tz"]


def pose_to_row(name: str, T: np.ndarray, included: bool = True) -> dict[str, str]:
    """One ``poses.csv`` row: the 4x4 row-major, the unit quaternion ``(qx, qy, qz, qw)`` with ``qw >= 0``
    and the translation, every number with 17 significant digits (exact float64 round trip)."""
    T = np.asarray(T, dtype=np.float64)
    q = rotation_to_quaternion(T[:3, :3])
    row = {"name": name, "included": "1" if included else "0"}
    for k, v in zip(MATRIX_COLUMNS, T.reshape(-1), strict=True):
        row[k] = f"{v:.17g}"
    for k, v in zip(("qx", "qy", "qz", "qw"), q, strict=True):
        row[k] = f"{v:.17g}"
    for k, v in zip(("tx", "ty", "tz"), T[:3, 3], strict=True):
        row[k] = f"{v:.17g}"
    return row


def row_to_pose(row: dict[str, str], use_quaternion: bool = False) -> np.ndarray:
    """The 4x4 of a ``poses.csv`` row, from its matrix columns or from its quaternion + translation."""
    if not use_quaternion:
        return np.array([float(row[k]) for k in MATRIX_COLUMNS]).reshape(4, 4)
    T = np.eye(4)
    T[:3, :3] = quaternion_to_rotation(np.array([float(row[k]) for k in ("qx", "qy", "qz", "qw")]))
    T[:3, 3] = [float(row[k]) for k in ("tx", "ty", "tz")]
    return T


def read_pose_csv(path: str | Path) -> dict[str, dict[str, str]]:
    """Rows of a ``poses.csv`` by scan name."""
    with open(path, newline="", encoding="utf-8") as fh:
        return {r["name"]: r for r in csv.DictReader(fh)}


def write_pose_tables(graph: PoseGraph, out_dir: str | Path, units: str = "m",
                      site_from_world: np.ndarray | None = None, unfinished: str | None = None,
                      uncertainty: dict[str, Any] | None = None) -> list[Path]:
    """Write ``poses.json``, ``poses.csv`` and ``graph.json`` into ``out_dir``.

    Parameters
    ----------
    graph:
        The pose graph (node poses ``world_from_scan``, edges with metrics and residuals).
    out_dir:
        Destination folder (created).
    units:
        Length unit of the translations, recorded in ``poses.json``.
    site_from_world:
        A georeference: the pose tables hold ``site_from_scan = site_from_world @ world_from_scan``.
    unfinished:
        Why the poses are not an alignment yet (``Pipeline.unfinished``), recorded in ``poses.json``.
    uncertainty:
        Each scan's pose uncertainty (``Pipeline.pose_uncertainty``), recorded in ``poses.json``.

    Returns
    -------
    list of pathlib.Path
        ``[poses.json, poses.csv, graph.json]``.

    Raises
    ------
    ExportError
        When a file cannot be written (nothing half-written is left).
    """
    out = Path(out_dir)
    paths = [out / "poses.json", out / "poses.csv", out / "graph.json"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, lineterminator="\n")
    w.writeheader()
    S = np.eye(4) if site_from_world is None else np.asarray(site_from_world, dtype=np.float64)
    for name, node in graph.nodes.items():
        w.writerow(pose_to_row(name, S @ node.world_from_scan, node.included))
    current = paths[0]
    try:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(paths[0], poses_document(graph, units, site_from_world, unfinished, uncertainty))
        current = paths[1]
        atomic_write_text(paths[1], buf.getvalue())
        current = paths[2]
        atomic_write_json(paths[2], graph_document(graph))
    except OSError as exc:
        raise ExportError(current, exc.strerror or str(exc)) from None
    log.info("pose tables written to %s", out)
    return paths
