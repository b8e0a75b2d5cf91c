"""The export run: one pass over the scans, each loaded once (from memory or re-read from its file),
transformed chunk by chunk and fed to every open writer; nothing becomes visible under a final name until
every file is complete.

Memory: the scan being exported, one chunk of transformed points per writer, and the decimator's
bookkeeping (8 bytes per kept point for voxel decimation); never all the points at once.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import re
import time
from collections.abc import Sequence
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from engine import __version__
from engine.core.errors import ExportError
from engine.core.progress import NullProgress, Progress
from engine.core.scan import Scan
from engine.core.units import LengthUnit, length_unit
from engine.export.decimate import make_decimator
from engine.export.request import ExportRequest
from engine.export.sources import ExportItem, ScanLoader, _split_name, items_from_pipeline, items_from_results
from engine.export.writers import Chunk, E57Writer, LasWriter, PlyWriter, ScanStart, Staging, Writer

log = logging.getLogger(__name__)

#: per-scan files go into this sub-folder of the export folder
PER_SCAN_DIR = "per_scan"


def choose_offset(items: Sequence[ExportItem], unit: float = 1.0) -> np.ndarray:
    """The coordinate offset of an export: the centre of the scans' world bounding box, rounded to ``unit``.

    Keeps float32 PLY coordinates and LAS integers small for survey coordinates (UTM eastings of 500 000,
    northings of 5 000 000). Scans without known bounds contribute their origin.
    """
    boxes = [it.world_bounds() for it in items]
    lo = np.min([b[0] for b in boxes], axis=0)
    hi = np.max([b[1] for b in boxes], axis=0)
    return np.round((lo + hi) / 2.0 / unit) * unit


def per_scan_filename(name: str, used: set[str]) -> str:
    """A file stem for a scan's own export file: ``"site/st3.e57#2"`` -> ``"site__st3_2"`` (unique in ``used``)."""
    base, idx = _split_name(name)
    stem = str(PurePosixPath(base).with_suffix("")) if PurePosixPath(base).suffix else base
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", stem.replace("/", "__").replace("\\", "__")).strip("._") or "scan"
    if idx:
        safe += f"_{idx}"
    candidate, k = safe, 2
    while candidate.lower() in used:
        candidate, k = f"{safe}_{k}", k + 1
    used.add(candidate.lower())
    return candidate


def transform_chunk(T: np.ndarray, local: np.ndarray) -> np.ndarray:
    """``local @ R.T + t`` (as :func:`engine.core.geometry.transform_points`) computed column by column: a
    BLAS matrix product with an inner dimension of 3 is several times slower than these nine multiply-adds.
    The rotated coordinates are formed first and the translation added last, so the result is the exact
    value rounded once at survey magnitudes, like ``transform_points`` (the two agree to an ulp)."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.empty((len(local), 3), dtype=np.float64)
    x, y, z = local[:, 0], local[:, 1], local[:, 2]
    for j in range(3):
        col = out[:, j]
        np.multiply(x, R[j, 0], out=col)
        col += y * R[j, 1]
        col += z * R[j, 2]
        col += t[j]
    return out


def _intensity_factor(scan: Scan) -> float:
    """LAS stores 16-bit intensity: values in 0..1 (E57, normalised readers) are scaled to 0..65535."""
    i = scan.intensity
    if i is None or i.size == 0:
        return 1.0
    lo, hi = float(np.min(i)), float(np.max(i))
    return 65535.0 if lo >= 0.0 and hi <= 1.0 else 1.0


def _make_writer(
    fmt: str,
    final: Path,
    request: ExportRequest,
    staging: Staging,
    offset: np.ndarray,
    colors: bool,
    intensity: bool,
    scan_name: str | None = None,
    units: LengthUnit | None = None,
) -> Writer:
    """A writer for ``final``; ``scan_name`` marks a per-scan file (its E57 holds that scan's single
    ``data3D``: scan-local + pose, or world coordinates when only merged ``data3D`` were requested).
    ``units``: the scans' unit (PLY and LAS record it; E57 converts to metres)."""
    tmp = staging.temp_for(final)
    if fmt == "ply":
        return PlyWriter(tmp, final, request.ply_dtype, offset, colors, intensity, units=units)
    if fmt in ("las", "laz"):
        return LasWriter(tmp, final, request.las_scale, offset, request.las_version, colors, compress=fmt == "laz",
                         units=units)
    if fmt == "e57" and scan_name is not None:
        return E57Writer(
            tmp, final, request.e57_scan_data3d, not request.e57_scan_data3d, colors, intensity, None,
            merged_name=scan_name, units=units,
        )
    if fmt == "e57":
        spool = None
        if request.e57_scan_data3d and request.e57_merged_data3d:
            spool = staging.temp_for(final.with_name(final.name + ".spool"), scratch=True)
        return E57Writer(
            tmp, final, request.e57_scan_data3d, request.e57_merged_data3d, colors, intensity, spool,
            merged_name=request.stem, units=units,
        )
    raise ExportError(final, f"unknown format {fmt!r}")


def export_alignment(pipeline: Any, request: ExportRequest, progress: Progress | None = None) -> list[Path]:
    """Export the aligned scans of a pipeline (merged and/or per-scan files in every requested format).

    Scans are taken from ``pipeline.scans`` when kept in memory, else re-read one at a time from their
    source files (checked against the aligned content unless ``request.verify_sources`` is off).

    Parameters
    ----------
    pipeline:
        An :class:`engine.app.pipeline.Pipeline` (poses from ``pipeline.graph``).
    request:
        What to write.
    progress:
        Progress and cancellation (``progress.check()`` raising :class:`~engine.core.errors.Cancelled` stops the
        export and removes every temporary file).

    Returns
    -------
    list of pathlib.Path
        The files written: merged files, per-scan files, then the manifest ``<stem>.export.json``.

    Raises
    ------
    ExportError
        For a failed write (naming the file; no partial file is left) or a source that changed.
    Cancelled
        When cancelled (nothing is left under any final name by this export).
    """
    items = items_from_pipeline(pipeline, request.scans, request.out_dir)
    loader = ScanLoader(pipeline.scans, verify=request.verify_sources)
    units = pipeline.units
    return run_export(items, loader, request, progress, units=units)


def check_finished(pipeline: Any, dest: str | Path) -> None:
    """What the user-facing exports (CLI, GUI) check first: an ``ExportError`` when the pipeline's run did not
    finish (``Pipeline.unfinished``: its poses are not an alignment), a warning when edits since the run
    are not in its poses (stale stages). :func:`export_alignment` itself exports whatever poses it is given."""
    unfinished = pipeline.unfinished()
    if unfinished is not None:
        raise ExportError(dest, f"the alignment did not finish ({unfinished}), so its poses are not an alignment; "
                          "run it to the end first")
    stale = pipeline.stale_stages()
    if stale:
        log.warning("exporting the poses of the last run: edits since then are not in them (stale: %s); run the "
                    "stages again to include them", ", ".join(stale))


def export_results(
    results_dir: str | Path, scan_folder: str | Path, request: ExportRequest, progress: Progress | None = None
) -> list[Path]:
    """Export from a finished results folder (its ``poses.json``/``graph.json``) and the scan folder.

    Scans are read one at a time from ``scan_folder``; see :func:`export_alignment` for the rest.
    """
    from engine.app.outputs import alignment_unfinished

    unfinished = alignment_unfinished(results_dir)
    if unfinished is not None:
        raise ExportError(request.out_dir, f"the alignment in {results_dir} did not finish ({unfinished}), so its "
                          "poses are not an alignment; fix the problem and run it again")
    items = items_from_results(results_dir, scan_folder, request.scans)
    units = "m"
    try:
        units = str(json.loads((Path(results_dir) / "poses.json").read_text()).get("units") or "m")
    except (OSError, ValueError, AttributeError):
        pass
    return run_export(items, ScanLoader({}, verify=request.verify_sources), request, progress, units=units)


def run_export(
    items: Sequence[ExportItem],
    loader: ScanLoader,
    request: ExportRequest,
    progress: Progress | None = None,
    units: str = "m",
) -> list[Path]:
    """Export ``items`` as described by ``request`` (the engine behind :func:`export_alignment`).

    ``units`` is the scans' length unit: PLY and LAS/LAZ keep the coordinates in it and record it, E57
    files hold metres (ASTM E2807), converted from it. An unknown unit is an ``ExportError``."""
    progress = progress or NullProgress()
    if not items:
        raise ExportError(request.out_dir, "no scans to export")
    out = Path(request.out_dir)
    try:
        unit = length_unit(units)
    except ValueError as exc:
        raise ExportError(out, str(exc)) from None
    formats = request.ordered_formats()
    ext = {"ply": "ply", "las": "las", "laz": "laz", "e57": "e57"}
    merged_paths = {f: out / f"{request.stem}.{ext[f]}" for f in formats} if request.merged else {}
    dest0 = next(iter(merged_paths.values()), out)
    t0 = time.perf_counter()
    site = None if request.site_from_world is None else np.asarray(request.site_from_world, dtype=np.float64)
    if site is not None:  # georeferenced: every pose in the site frame, the offset chosen there
        items = [dataclasses.replace(it, world_from_scan=site @ it.world_from_scan) for it in items]
    offset = choose_offset(items)
    staging = Staging()
    open_writers: list[Writer] = []
    done_writers: list[Writer] = []
    scan_rows: list[dict[str, Any]] = []
    total = sum(it.num_points or 0 for it in items) if all(it.num_points for it in items) else None
    if "e57" in formats and unit.metres != 1.0:
        log.info("E57 coordinates and pose translations are written in metres, as ASTM E2807 defines them: "
                 "converted from %s (1 %s = %r m)", unit.label, unit.label, unit.metres)
    progress.start("exporting", total)
    try:
        first = loader.load(items[0], dest0)
        mem = [s for s in (loader.in_memory(it.name) for it in items) if s is not None]
        # the attributes of any exported scan, known also for scans not in memory
        colors = request.colors
        if colors is None:
            colors = any(s.colors is not None for s in [first, *mem]) or any(it.has_colors for it in items)
        intensity = request.intensity
        if intensity is None:
            intensity = (any(s.intensity is not None for s in [first, *mem])
                         or any(it.has_intensity for it in items))
        merged = [
            _make_writer(f, p, request, staging, offset, colors, intensity, units=unit)
            for f, p in merged_paths.items()
        ]
        open_writers += merged
        merged_dec = make_decimator(request.decimation, request.voxel, offset) if merged else None
        used: set[str] = set()
        step = int(request.chunk_points)
        for k, item in enumerate(items):
            progress.check()
            scan = first if k == 0 else loader.load(item, dest0)
            first = None  # type: ignore[assignment]  # the loop owns the scan now
            start = ScanStart(item.name, item.scan_id, item.world_from_scan, _intensity_factor(scan),
                              _grid_shape(scan))
            own: list[Writer] = []
            if request.per_scan:
                stem = per_scan_filename(item.name, used)
                for f in formats:
                    own.append(
                        _make_writer(f, out / PER_SCAN_DIR / f"{stem}.{ext[f]}", request, staging, offset, colors,
                                     intensity, scan_name=item.name, units=unit)
                    )
                open_writers += own
            own_dec = make_decimator(request.decimation, request.voxel, offset) if own else None
            for w in merged + own:
                w.begin_scan(start, scan.num_points)
            kept_merged = kept_own = 0
            T = item.world_from_scan
            n = scan.num_points
            for s in range(0, n, step):
                progress.check()
                e = min(s + step, n)
                local = scan.points[s:e]
                world = transform_chunk(T, local)
                col = scan.colors[s:e] if colors and scan.colors is not None else None
                inten = scan.intensity[s:e] if intensity and scan.intensity is not None else None
                grid = scan.grid[s:e] if start.grid_shape is not None and scan.grid is not None else None
                full = Chunk(item.scan_id, world, local, col, inten, grid)
                if merged:
                    part = _subset(full, merged_dec.select(world) if merged_dec is not None else None)
                    for w in merged:
                        w.write(part)
                    kept_merged += len(part)
                if own:
                    part = _subset(full, own_dec.select(world) if own_dec is not None else None)
                    for w in own:
                        w.write(part)
                    kept_own += len(part)
                progress.advance(e - s)
            for w in merged + own:
                w.end_scan()
            for w in own:
                w.close()
                open_writers.remove(w)
                done_writers.append(w)
            row: dict[str, Any] = {
                "name": item.name,
                "scan_id": item.scan_id,
                "source": str(item.source_path),
                "points": n,
                "world_from_scan": np.asarray(T).tolist(),
            }
            if merged:
                row["points_merged"] = kept_merged
            if own:
                row["files"] = [str(w.final.relative_to(out)) for w in own]
                row["points_per_scan_file"] = kept_own
            scan_rows.append(row)
            log.debug("exported %s: %d points (%d kept in the merged cloud)", item.name, n, kept_merged)
            del scan
        loader.release()
        for w in merged:
            w.close()
            open_writers.remove(w)
            done_writers.append(w)
        manifest = out / f"{request.stem}.export.json"
        doc = _manifest(request, unit, offset, scan_rows, merged, done_writers, out, time.perf_counter() - t0)
        if site is not None:
            doc["convention"] = "site = site_from_world @ world_from_scan @ [x, y, z, 1]^T (4x4 row-major)"
            doc["site_from_world"] = site.tolist()
            for r in scan_rows:
                r["site_from_scan"] = r.pop("world_from_scan")
        tmp = staging.temp_for(manifest)
        try:
            tmp.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
        except OSError as exc:
            raise ExportError(manifest, exc.strerror or str(exc)) from None
        previous = _previous_export_files(manifest, out)
        paths = staging.commit()
        _remove_superseded(previous, paths)
    except BaseException:
        for w in open_writers:
            w.abort()
        staging.discard()
        loader.release()
        raise
    finally:
        progress.finish()
    total_out = max((w.points for w in merged), default=0)  # each merged file (one per format) holds them all
    log.info(
        "exported %d scans to %s (%s) in %.1f s%s",
        len(items), out, ", ".join(formats), time.perf_counter() - t0,
        f", {total_out} points in each merged file" if merged else "",
    )
    return paths


def previous_export(out_dir: str | Path, stem: str = "merged") -> list[Path]:
    """The files of an earlier export in ``out_dir`` (from its manifest ``<stem>.export.json``, which is
    listed too when it exists): an export into the folder replaces them."""
    out = Path(out_dir)
    manifest = out / f"{stem}.export.json"
    files = _previous_export_files(manifest, out)
    return files + ([manifest.resolve()] if manifest.is_file() else [])


def _previous_export_files(manifest: Path, out: Path) -> list[Path]:
    """The files an earlier export with this manifest wrote into ``out`` (from its manifest; none when there
    is none or it is unreadable). Only those can be superseded: nothing else in the folder is touched."""
    try:
        doc = json.loads(manifest.read_text(encoding="utf-8"))
        rels = [str(f["path"]) for f in doc.get("files", [])]
    except FileNotFoundError:
        return []
    except (OSError, ValueError, TypeError, KeyError, AttributeError) as exc:
        log.warning("%s: unreadable (%s); files of the export before are left as they are", manifest, exc)
        return []
    root = out.resolve()
    found = []
    for rel in rels:
        p = (out / rel).resolve()
        if p.is_relative_to(root) and p.is_file():
            found.append(p)
    return found


def _remove_superseded(previous: list[Path], written: list[Path]) -> None:
    """After an export: remove the files the export before it wrote into the same folder and this one did
    not (a scan left out since, per-scan files no longer asked for), so the folder holds one export."""
    now = {p.resolve() for p in written}
    for p in previous:
        if p in now:
            continue
        try:
            p.unlink()
            log.info("removed %s: written by the previous export into this folder, not part of this one", p)
        except OSError as exc:
            log.warning("could not remove %s, left by the previous export into this folder (%s)", p, exc)


def _subset(chunk: Chunk, idx: np.ndarray | None) -> Chunk:
    if idx is None:
        return chunk
    return Chunk(
        chunk.scan_id,
        chunk.world[idx],
        chunk.local[idx],
        None if chunk.colors is None else chunk.colors[idx],
        None if chunk.intensity is None else chunk.intensity[idx],
        None if chunk.grid is None else chunk.grid[idx],
    )


def _grid_shape(scan: Any) -> tuple[int, int] | None:
    """A structured scan's (rows, columns), for the E57 ``rowIndex``/``columnIndex`` of its own ``data3D``."""
    if scan.grid is None or not len(scan.grid):
        return None
    shape = scan.metadata.get("grid_shape")
    lo = scan.grid.max(axis=0) + 1
    if shape is None or len(shape) != 2:
        return int(lo[0]), int(lo[1])
    return max(int(shape[0]), int(lo[0])), max(int(shape[1]), int(lo[1]))


def _units_note(unit: LengthUnit, formats: Sequence[str]) -> str:
    """What the manifest says about the unit of each file."""
    u = unit.label
    parts = [f"the scans' unit is {u}; the poses, the offset and the pose tables are in {u}"]
    if "ply" in formats:
        parts.append(f"PLY coordinates are in {u} (header comment 'units: {u}')")
    las = [f.upper() for f in formats if f in ("las", "laz")]
    if las:
        parts.append(f"{'/'.join(las)} coordinates are in {u} (the linear unit of the coordinate reference "
                     "system records)")
    if "e57" in formats:
        if unit.metres != 1.0:
            parts.append(f"E57 coordinates and pose translations are in metres, as ASTM E2807 defines them: "
                         f"converted from {u} (1 {u} = {unit.metres!r} m)")
        else:
            parts.append("E57 coordinates and pose translations are in metres (ASTM E2807)")
    return "; ".join(parts)


def _manifest(
    request: ExportRequest,
    unit: LengthUnit,
    offset: np.ndarray,
    scan_rows: list[dict[str, Any]],
    merged: list[Writer],
    writers: list[Writer],
    out: Path,
    seconds: float,
) -> dict[str, Any]:
    files = []
    for w in writers:
        files.append(
            {
                "path": str(w.final.relative_to(out)),
                "format": w.final.suffix.lstrip(".").lower(),
                "points": w.points,
                "merged": w in merged,
                **w.describe(),
            }
        )
    return {
        "software": f"Wednesday {__version__}",
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "units": unit.label,
        "units_note": _units_note(unit, request.ordered_formats()),
        "convention": "world = world_from_scan @ [x, y, z, 1]^T (4x4 row-major)",
        "offset": offset.tolist(),
        "offset_note": "float32 PLY coordinates and LAS integers are relative to this offset",
        "decimation": None if request.voxel is None else {"mode": request.decimation, "size": request.voxel},
        "request": json.loads(request.model_dump_json()),
        "seconds": seconds,
        "files": files,
        "scans": scan_rows,
    }
