"""Exports of an alignment: merged and per-scan clouds (PLY, LAS/LAZ, E57) and pose tables.

>>> from engine.export import ExportRequest, export_alignment, write_pose_tables
>>> export_alignment(pipeline, ExportRequest(formats=["ply", "laz", "e57"], out_dir="deliverable"))
>>> write_pose_tables(pipeline.graph, "deliverable")     # poses.json, poses.csv, graph.json

Every file is written to a temporary name and renamed when the whole export succeeded; a failed or
cancelled export leaves nothing behind. Exports stream scan by scan (see :mod:`engine.export.exporter`).
"""

from engine.export.decimate import SpacingDecimator, VoxelDecimator
from engine.export.exporter import (
    PER_SCAN_DIR,
    check_finished,
    choose_offset,
    export_alignment,
    export_results,
    previous_export,
    run_export,
)
from engine.export.poses import read_pose_csv, row_to_pose, write_pose_tables
from engine.export.request import FORMATS, ExportRequest, parse_formats
from engine.export.results import load_results_graph, load_results_pipeline
from engine.export.sources import ExportItem, ScanLoader, items_from_pipeline, items_from_results

__all__ = [
    "FORMATS",
    "PER_SCAN_DIR",
    "ExportItem",
    "ExportRequest",
    "ScanLoader",
    "SpacingDecimator",
    "VoxelDecimator",
    "choose_offset",
    "check_finished",
    "export_alignment",
    "export_results",
    "items_from_pipeline",
    "items_from_results",
    "load_results_graph",
    "load_results_pipeline",
    "parse_formats",
    "previous_export",
    "read_pose_csv",
    "row_to_pose",
    "run_export",
    "write_pose_tables",
]
