"""`wednesday georef`: place a finished alignment in the site's coordinate system from control points.

Reads the poses of a results folder of `wednesday align` (its poses.json) or of a project (a read-only
snapshot; no scan is read), fits ``site_from_world`` with :func:`engine.app.georef.fit_georeference`, prints
every control point's residual and writes the georeference file that `wednesday export --georef` applies.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

log = logging.getLogger("wednesday.cli")

#: exit code when a control point is off by more than --tolerance (the file is written all the same)
EXIT_TOLERANCE = 3


def alignment_poses(source: Path) -> tuple[dict[str, np.ndarray], dict[str, bool], str, Path]:
    """Poses, inclusion flags, units and the default output path of a results folder or a project."""
    from engine.core.errors import GeorefError, UsageError

    if source.is_dir():
        path = source / "poses.json"
        from engine.app.evaluation import parse_poses, read_poses_document

        doc = read_poses_document(path)  # a UsageError naming it: unreadable, not UTF-8, not JSON, too deep
        poses, units = parse_poses(doc, path)  # the layout and every entry checked
        if "site_from_world" in doc:
            raise UsageError("these poses are already georeferenced (an export's poses.json); use the results "
                              "folder of `wednesday align` or the project", path)
        scans = doc.get("scans")
        included = {str(e["name"]): bool(e.get("included", True)) for e in scans} if isinstance(scans, list) else {}
        try:
            final = json.loads((source / "summary.json").read_text(encoding="utf-8")).get("final_stage", "?")
        except (OSError, ValueError, AttributeError, RecursionError):
            final = "?"  # a folder without its summary (written by hand): its poses are taken as they are
        from engine.app.outputs import alignment_unfinished

        unfinished = alignment_unfinished(source)
        if unfinished is not None:
            raise GeorefError(f"the alignment in this folder did not finish ({unfinished})", source,
                              "Fix the problem and align the scans again.")
        if final in (None, "pairwise"):
            raise GeorefError("the alignment in this folder has no global poses (no stage after pairwise finished)",
                              source, "Align the scans first (`wednesday align`).")
        return poses, included, units, source / "georef.json"
    from engine.app.project import Project

    with Project.open(source, read_only=True) as proj:
        nodes, _ = proj.graph_state()
        units = proj.meta_value("units") or "m"
        # global poses exist once a stage after pairwise has a result (stale ones too: an edit since then)
        posed = [st for st, (status, result, _err) in proj.stage_records().items()
                 if st != "pairwise" and result is not None and status in ("done", "stale")]
    if not nodes or not posed:
        raise GeorefError("the project has no global poses yet (no stage after pairwise finished)", source,
                          f"Run the alignment first: `wednesday resume {source}`.")
    return ({n: T for n, (T, _) in nodes.items()}, {n: inc for n, (_, inc) in nodes.items()}, units,
            source.with_name(source.stem + ".georef.json"))


def georef_cmd(
    source: Annotated[Path, typer.Argument(help="The results folder of `wednesday align`, or a project file.", metavar="SOURCE")],
    targets: Annotated[
        Path, typer.Option("--targets", "-t", help="Targets picked in the scans: lines 'target, scan, x, y, z' "
                           "(scan-local coordinates).")
    ],
    control: Annotated[
        Path, typer.Option("--control", "-c", help="Surveyed control points: lines 'target, X, Y, Z' (site frame).")
    ],
    level: Annotated[
        bool, typer.Option("--level", help="Levelled scanners: fit only a rotation about z and a translation "
                           "(two control points suffice).", metavar="")
    ] = False,
    northing_first: Annotated[
        bool, typer.Option("--northing-first", help="The control file lists N, E, H (read as X = E, Y = N).", metavar="")
    ] = False,
    leave_out: Annotated[
        list[str] | None, typer.Option("--leave-out", help="A control point to check but not fit (repeatable).")
    ] = None,
    tolerance: Annotated[
        float | None, typer.Option("--tolerance", help="Largest acceptable residual (scan units); exit code 3 "
                                   "when a point, or its leave-one-out residual, is above it.")
    ] = None,
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="The georeference file (default: RESULTS/georef.json, or "
                                  "PROJECT.georef.json beside a project).")
    ] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug messages on the console (the log file always has them).", metavar="")] = False,
) -> None:
    """Georeference an alignment: fit site_from_world to surveyed control points and report their residuals."""
    from engine.cli.edit import _command

    with _command(verbose):
        from engine.app.georef import TABLE_COLUMNS, fit_georeference, read_control, read_targets

        poses, included, units, default_out = alignment_poses(source)
        geo = fit_georeference(
            read_targets(targets), read_control(control, northing_first), poses,
            mode="level" if level else "rigid", included=included, exclude=leave_out or (), units=units,
            targets_path=targets, control_path=control,
        )
        dest = geo.write(out or default_out)
    u = units
    typer.echo(f"{len(geo.used)} control points fitted ({geo.mode}), RMS {geo.rms:.4g} {u}, max {geo.max_error:.4g} {u}, "
               f"geometry factor {geo.geometry_factor:.2g}")
    header = [*TABLE_COLUMNS[:3], *(f"{c} {u}" for c in TABLE_COLUMNS[3:])]
    rows = [[p.target, "yes" if p.used else "check", str(len(p.scans)), *p.table_cells(lambda x: f"{x:.4f}")]
            for p in geo.points]
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    for r in [header, *rows]:
        typer.echo("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())
    if geo.unmatched_targets:
        typer.echo(f"picked but not surveyed (not used): {', '.join(geo.unmatched_targets)}")
    if geo.unused_control:
        typer.echo(f"surveyed but picked in no scan (not used): {', '.join(geo.unused_control)}")
    typer.echo("site_from_world:")
    for row in geo.site_from_world:
        typer.echo("  " + "  ".join(f"{v:17.6f}" for v in row))
    for w in geo.warnings:
        typer.secho(f"warning: {w}", fg=typer.colors.YELLOW, err=True)
    typer.echo(f"written: {dest}")
    scans = " --scans SCAN_FOLDER" if source.is_dir() else ""
    typer.echo(f"export in the site frame: wednesday export {source}{scans} --georef {dest} --format e57 --out FOLDER")
    if tolerance is not None:
        bad = geo.exceeding(tolerance)
        if bad:
            typer.secho(f"{len(bad)} control point(s) off by more than {tolerance:g} {u}: "
                        f"{', '.join(p.target for p in bad)}", fg=typer.colors.RED, err=True)
            raise typer.Exit(EXIT_TOLERANCE)
        typer.echo(f"every control point within {tolerance:g} {u}")
