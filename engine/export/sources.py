"""Where the exported scans come from: the pipeline's scans in memory, or their source files re-read one at
a time (scans released after preparation, or a finished results folder plus its scan folder).

An :class:`ExportItem` is one scan to export: its name, its id (position in the project's scan list, used
as LAS ``point_source_id``), its pose and how to get its full-resolution points. :class:`ScanLoader` hands
out the scans one by one; only the scans of the file being read are held.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from engine.core.errors import ExportError, ScanReadError, WednesdayError
from engine.core.geometry import transform_points, validate_transform
from engine.core.scan import Scan

log = logging.getLogger(__name__)


@dataclass
class ExportItem:
    """One scan to export.

    Attributes
    ----------
    name:
        Scan name (as in ``poses.json``).
    scan_id:
        Position of the scan in the project's scan list (LAS ``point_source_id``, PLY ``scan_id``).
    world_from_scan:
        ``(4, 4)`` pose, ``p_world = T @ p_scan``.
    source_path:
        The scan's file.
    index_in_file:
        Position of the scan inside a multi-scan file.
    num_points:
        Expected full-resolution point count, when known (checked after a re-read).
    fingerprint:
        Content fingerprint (:func:`engine.matching.cache.scan_fingerprint`), when known (checked after a re-read).
    local_bounds:
        ``(min, max)`` of the scan-local coordinates, exact or approximate, when known without reading.
    """

    name: str
    scan_id: int
    world_from_scan: np.ndarray
    source_path: Path
    index_in_file: int = 0
    num_points: int | None = None
    fingerprint: str | None = None
    local_bounds: tuple[np.ndarray, np.ndarray] | None = None
    #: whether the full scan has colours / intensities, when known without reading it
    has_colors: bool = False
    has_intensity: bool = False

    def world_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned world box of the scan (its local box's corners transformed), or of its origin."""
        T = self.world_from_scan
        if self.local_bounds is None:
            o = T[:3, 3].copy()
            return o, o
        lo, hi = self.local_bounds
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        w = transform_points(T, corners)
        return w.min(axis=0), w.max(axis=0)


def _base_name(name: str, index_in_file: int) -> str:
    """The name a reader must be given so that scan ``index_in_file`` of the file gets ``name``."""
    suffix = f"#{index_in_file}"
    if index_in_file > 0 and name.endswith(suffix):
        return name[: -len(suffix)]
    return name


class ScanLoader:
    """Full-resolution scans for export: from memory when available, else re-read from the source file.

    Parameters
    ----------
    in_memory:
        Scans kept by the pipeline, by name (may be empty).
    verify:
        After a re-read, compare the point count and content fingerprint with the item's (when known).
    """

    def __init__(self, in_memory: Mapping[str, Scan] | None = None, verify: bool = True):
        self._mem = dict(in_memory or {})
        self._verify = verify
        self._file: Path | None = None
        #: the scans of the current file read past (asked for out of order), and the rest still to read
        self._file_scans: dict[int, Scan] = {}
        self._rest: Iterator[Scan] | None = None

    def in_memory(self, name: str) -> Scan | None:
        return self._mem.get(name)

    def load(self, item: ExportItem, dest: Path) -> Scan:
        """The scan of ``item``.

        Parameters
        ----------
        item:
            The scan to load.
        dest:
            Export file named in errors.

        Raises
        ------
        ExportError
            When the source file cannot be read, lacks the scan, or no longer holds the aligned content.
        """
        scan = self._mem.get(item.name)
        if scan is not None:
            return scan
        from engine.io import iter_scan_file

        path = Path(item.source_path)
        if self._file != path:
            self.release()
            self._file = path
            self._rest = iter_scan_file(path, _base_name(item.name, item.index_in_file))
        scan = self._file_scans.pop(item.index_in_file, None)  # each scan is exported once: drop it
        try:
            while scan is None and self._rest is not None:  # one scan at a time (an E57 file's too)
                s = next(self._rest, None)
                if s is None:
                    self._rest = None
                elif s.index_in_file == item.index_in_file:
                    scan = s
                else:
                    self._file_scans[s.index_in_file] = s
        except ScanReadError as exc:
            self.release()
            raise ExportError(dest, f"scan {item.name!r}: {exc}") from exc
        if scan is None:
            raise ExportError(
                dest, f"scan {item.name!r}: {path} holds no scan at index {item.index_in_file} any more"
            )
        if self._verify:
            self._check(item, scan, dest)
        log.debug("re-read %s from %s (%d points)", item.name, path, scan.num_points)
        return scan

    def release(self) -> None:
        """Forget the scans of the last file read."""
        self._file, self._file_scans, self._rest = None, {}, None

    @staticmethod
    def _check(item: ExportItem, scan: Scan, dest: Path) -> None:
        from engine.matching.cache import scan_fingerprint

        if item.num_points is not None and scan.num_points != item.num_points:
            raise ExportError(
                dest,
                f"scan {item.name!r}: {item.source_path} now holds {scan.num_points} points, the alignment used "
                f"{item.num_points}; the file changed since it was aligned",
            )
        if item.fingerprint is not None:
            got = scan_fingerprint(SimpleNamespace(name=item.name, points=scan.points))  # type: ignore[arg-type]
            if got != item.fingerprint:
                raise ExportError(
                    dest,
                    f"scan {item.name!r}: the content of {item.source_path} changed since it was aligned",
                )


def items_from_pipeline(
    pipeline: Any, names: Sequence[str] | None = None, dest: str | Path = "."
) -> list[ExportItem]:
    """The export items of a pipeline: the requested scans, or every scan included in the pose graph.

    Parameters
    ----------
    pipeline:
        An :class:`engine.app.pipeline.Pipeline`.
    names:
        Scans to export (``None``: the included ones, in project order).
    dest:
        Export destination, named in errors.

    Raises
    ------
    ExportError
        For an unknown scan name or nothing to export.
    """
    order = list(pipeline.info)
    graph = pipeline.graph
    if names is None:
        chosen = [n for n in order if graph.nodes[n].included]
        left = [n for n in order if not graph.nodes[n].included]
        if left:
            log.warning("not exported (not part of the aligned pose graph): %s", ", ".join(left))
    else:
        unknown = [n for n in names if n not in pipeline.info]
        if unknown:
            raise ExportError(Path(dest), f"unknown scans: {', '.join(unknown)}")
        chosen = [n for n in order if n in set(names)]
        for n in chosen:
            if not graph.nodes[n].included:
                log.warning("exporting %s although it is not part of the aligned pose graph", n)
    if not chosen:
        raise ExportError(Path(dest), "no scans to export")
    items = []
    for n in chosen:
        info = pipeline.info[n]
        bounds = info.bounds  # exact, recorded when the scan was read
        scan = pipeline.scans.get(n)
        if bounds is not None:
            pass
        elif scan is not None and scan.num_points:
            bounds = (scan.points.min(axis=0), scan.points.max(axis=0))
        elif n in pipeline.working and len(pipeline.working[n].fine):
            fine = pipeline.working[n].fine  # voxel centroids: the box is a little smaller than the scan's
            pad = pipeline.resolution.fine_voxel if pipeline.resolution is not None else 0.0
            bounds = (fine.min(axis=0) - pad, fine.max(axis=0) + pad)
        items.append(
            ExportItem(
                name=n,
                scan_id=order.index(n),
                world_from_scan=graph.pose(n).copy(),
                source_path=Path(info.source_path),
                index_in_file=int(info.index_in_file),
                num_points=int(info.num_points),
                fingerprint=info.fingerprint,
                local_bounds=bounds,
                has_colors=info.has_colors,
                has_intensity=info.has_intensity,
            )
        )
    return items


def _split_name(name: str) -> tuple[str, int]:
    """``"a/b.e57#2"`` -> ``("a/b.e57", 2)``; ``"c.ply"`` -> ``("c.ply", 0)``."""
    base, sep, idx = name.rpartition("#")
    if sep and idx.isdigit() and base:
        return base, int(idx)
    return name, 0


def items_from_results(
    results_dir: str | Path, scan_folder: str | Path, names: Sequence[str] | None = None
) -> list[ExportItem]:
    """Export items from a finished results folder (``poses.json``, and ``graph.json`` when present) and the
    scan folder it was computed from; nothing is read from the scans yet.

    Parameters
    ----------
    results_dir:
        Folder written by ``wednesday align``.
    scan_folder:
        The scans (names in ``poses.json`` are paths relative to it, ``#i`` for the i-th scan of a file).
    names:
        Scans to export (default: the ones included in the aligned graph, else all in ``poses.json``).

    Raises
    ------
    ExportError
        For a missing/invalid ``poses.json``, unknown names or missing scan files.
    """
    from engine.app.evaluation import load_poses

    results_dir, scan_folder = Path(results_dir), Path(scan_folder)
    poses_path = results_dir / "poses.json"
    if not poses_path.is_file():
        raise ExportError(poses_path, "no poses.json in the results folder")
    try:
        poses, _units = load_poses(poses_path)
    except WednesdayError as exc:
        raise ExportError(poses_path, str(exc)) from exc
    included = {n: True for n in poses}
    counts: dict[str, int] = {}
    fingerprints: dict[str, str] = {}
    gpath = results_dir / "graph.json"
    if gpath.is_file():
        try:
            g = json.loads(gpath.read_text())
            for s in g.get("scans", []):
                included[str(s["name"])] = bool(s.get("included", True))
                if s.get("num_points"):
                    counts[str(s["name"])] = int(s["num_points"])
                if s.get("fingerprint"):  # checked after the scan is read again (ScanLoader)
                    fingerprints[str(s["name"])] = str(s["fingerprint"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            log.warning("ignoring unreadable %s (%s)", gpath, exc)
    order = list(poses)
    if names is None:
        chosen = [n for n in order if included.get(n, True)]
    else:
        unknown = [n for n in names if n not in poses]
        if unknown:
            raise ExportError(poses_path, f"scans not in poses.json: {', '.join(unknown)}")
        chosen = [n for n in order if n in set(names)]
    if not chosen:
        raise ExportError(poses_path, "no scans to export")
    items, missing = [], []
    for n in chosen:
        rel, idx = _split_name(n)
        path = scan_folder / rel
        if not path.is_file():
            missing.append(str(path))
            continue
        items.append(
            ExportItem(
                name=n,
                scan_id=order.index(n),
                world_from_scan=validate_transform(poses[n], f"pose of {n!r}"),
                source_path=path,
                index_in_file=idx,
                num_points=counts.get(n),
                fingerprint=fingerprints.get(n),
            )
        )
    if missing:
        raise ExportError(scan_folder, f"scan files not found: {', '.join(dict.fromkeys(missing))}")
    return items
