"""Inspecting and correcting a project from the command line: ``wednesday edges`` and ``wednesday edit ...``.

The same edits as the desktop application, through the same :class:`engine.app.session.Session` calls, so they
land in the project's edit history: undoable here and in the GUI, and kept across restarts. An edit only
changes the pose graph; the global stages it touches become stale and ``wednesday resume PROJECT``
re-optimises (pairwise results are reused).

    wednesday edges PROJECT                        the edge table, worst first
    wednesday edit disable PROJECT A B [C D ...]   disable edges A-B, C-D (one edit)
    wednesday edit enable PROJECT A B              enable an edge (also a rejected one: the user's override)
    wednesday edit align PROJECT A B --picks F     align a pair by hand from picked point pairs (+ ICP)
    wednesday edit align PROJECT A B --from-poses  ... from the current global poses (+ ICP)
    wednesday edit align PROJECT A B --matrix F    ... from a 4x4 target_from_source (+ ICP)
    wednesday edit give-back PROJECT A B           give a pair aligned by hand its pairwise result back
    wednesday edit reference PROJECT NAME          the scan that fixes the frame
    wednesday edit exclude / include PROJECT A ... leave scans out of the alignment, or bring them back
    wednesday edit undo / redo PROJECT [--steps N]
    wednesday edit history PROJECT
"""

from __future__ import annotations

import csv
import logging
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer

log = logging.getLogger("wednesday.cli")

edit_app = typer.Typer(
    name="edit",
    help="Correct a project: disable or enable edges, align a pair by hand, change the reference, undo, redo. "
    "Each change is saved in the project at once; `wednesday resume PROJECT` re-optimises.",
    no_args_is_help=True,
    add_completion=False,
)

ProjectArg = Annotated[Path, typer.Argument(help="Project file written by `align --project` or the GUI.",
                                           metavar="PROJECT")]
ProjectOrResults = Annotated[
    Path, typer.Argument(help="A project file, or the results folder of `wednesday align` (read only).",
                         metavar="PROJECT|RESULTS")
]
Verbose = Annotated[bool, typer.Option("--verbose", "-v", metavar="",
                                       help="Debug messages on the console (the log file always has them).")]

#: edge states as `wednesday edges --state` names them (``EdgeRow.state`` plus the user's overrides)
STATES = ("enabled", "check-link", "unused", "override", "by-hand", "disabled", "auto-disabled", "rejected")


def _setup_logging(verbose: bool) -> None:
    """Warnings and errors on stderr (details with ``--verbose``): stdout is the command's result."""
    from engine.cli.main import _setup_logging as setup

    setup(verbose, level=logging.WARNING, stderr=True)


@contextmanager
def _command(verbose: bool) -> Iterator[None]:
    """A command's frame: its logging, and a ``WednesdayError`` raised inside shown as the CLI shows errors
    (exit code 1)."""
    _setup_logging(verbose)
    from engine.core.errors import WednesdayError

    try:
        yield
    except WednesdayError as exc:
        _fail(exc)


def _fail(exc: Exception) -> None:
    from engine.cli.main import _fail as fail

    fail(exc)


def _progress_callback(quiet: bool) -> tuple[Callable[[str, int, int | None, str], None], Callable[[], None]]:
    """A session progress callback drawing one tqdm bar per task (none when ``quiet``), and its finish."""
    from engine.core.progress import TqdmProgress

    bar = TqdmProgress(disable=quiet)
    state: dict[str, Any] = {"task": None, "done": 0}

    def cb(task: str, done: int, total: int | None, message: str) -> None:
        if task != state["task"]:
            bar.start(task, total)
            state.update(task=task, done=0)
        if done > state["done"]:
            bar.advance(done - state["done"])
            state["done"] = done

    return cb, bar.finish


@contextmanager
def open_session(project: Path, quiet: bool | None = None, read_only: bool = False) -> Iterator[Any]:
    """A :class:`Session` on ``project`` (its work files beside the project, where ``resume`` keeps them),
    closed afterwards. Every edit made through it is written to the project when it is made; ``read_only``
    works on a snapshot of it instead (looking only, also while a GUI has it open). Reading the scans shows a
    progress bar on a terminal (``quiet``: never; default: when stderr is one); Ctrl-C stops it with nothing
    changed (exit code 130)."""
    import sys

    from engine.app.session import Session

    if quiet is None:
        quiet = not sys.stderr.isatty()
    work = project.with_name(project.stem + "_results")
    session = Session(cache_dir=lambda _folder: work, preload_display=False)  # a scan is read when needed
    cb, finish = _progress_callback(quiet)
    try:
        session.open_project(project, progress=cb, read_only=read_only)
    except KeyboardInterrupt:
        session.close()
        typer.secho("cancelled: nothing changed", fg=typer.colors.YELLOW, err=True)
        raise typer.Exit(130) from None
    finally:
        finish()
    try:
        yield session
    finally:
        session.close()


def _usage(message: str) -> None:
    """A mistake in the command line itself (exit code 2, with the usage line)."""
    raise typer.BadParameter(message)


def _pairs(scans: list[str]) -> list[tuple[str, str]]:
    if not scans or len(scans) % 2:
        _usage(f"give the edges as pairs of scan names (SOURCE TARGET ...); got {len(scans)} name(s)")
    return [(scans[i], scans[i + 1]) for i in range(0, len(scans), 2)]


def _check_scans(session: Any, a: str, b: str) -> None:
    """``EdgeError`` naming the pair when ``a`` or ``b`` is not a scan of the project."""
    from engine.core.errors import EdgeError

    for n in (a, b):
        if n not in session.scan_names:
            err = EdgeError(a, b, f"{n!r} is not a scan of this project")
            err.hint = "`wednesday edges PROJECT` lists the scans and their edges."
            raise err


def _edge_key(session: Any, a: str, b: str) -> tuple[str, str]:
    """The graph's key of the edge between ``a`` and ``b`` (either order); ``EdgeError`` names the pair."""
    _check_scans(session, a, b)
    return session.pipeline.graph.edge(a, b).key


def _state(row: Any) -> str:
    if row.enabled and row.check_link and not row.left_out_ends:
        return "check-link"
    if row.enabled and not row.used:
        return "unused"
    if row.by_hand:
        return "by-hand" if row.enabled else "by-hand, disabled"
    if row.enabled and not row.accepted:
        return "override"
    return str(row.state)


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def _edit_count(session: Any) -> int:
    return len(session.edit_records[0])


def _after_edit(session: Any, project: Path, edits_before: int | None = None) -> None:
    """What an edit left: the graph's state, the stale stages, how to undo. With ``edits_before`` (the number
    of applied edits before the command), an edit that recorded nothing says so instead."""
    if edits_before is not None and _edit_count(session) == edits_before:
        typer.echo("nothing changed")
        return
    stale = [r.name for r in session.stage_rows() if r.status.value == "stale"]
    numbers = session.global_numbers()
    typer.echo(f"enabled edges: {numbers.enabled_edges}, groups of connected scans: {numbers.components}"
               + (f", left out: {', '.join(numbers.left_out)}" if numbers.left_out else ""))
    if stale:
        typer.echo(f"stale: {', '.join(stale)}. Run `wednesday resume {project}` to re-optimise.")
    typer.echo(f"saved in {project} (undo: `wednesday edit undo {project}`)")


# ================================================================================================ edges
def _project_head(project: Path, session: Any, units: str) -> list[str]:
    numbers = session.global_numbers()
    stages = session.stage_rows()
    done = [s.name for s in stages if s.status.value == "done"]
    stale = [s.name for s in stages if s.status.value == "stale"]
    out = [f"{project}: {len(session.scan_names)} scans, {numbers.enabled_edges} enabled of "
           f"{numbers.candidate_edges} edges ({numbers.accepted_edges} accepted by pairwise verification), "
           f"reference {numbers.reference}; stages done: {', '.join(done) or 'none'}"
           + (f"; stale: {', '.join(stale)}" if stale else "")]
    if numbers.mean_rmse is not None:
        out.append(f"edge RMSE under the global poses ({numbers.rmse_stage}): mean {numbers.mean_rmse:.4g} {units}, "
                   f"max {numbers.max_rmse:.4g} {units}")
    return out


def _results_rows(folder: Path) -> tuple[list[Any], str, list[str]]:
    """The edge rows of a results folder of `wednesday align` (its graph.json; no scans are read)."""
    import json

    from engine.app.session import edge_row_of
    from engine.core.config import STAGE_NAMES
    from engine.core.errors import UsageError
    from engine.export.results import load_results_graph

    graph = load_results_graph(folder)
    try:
        units = str(json.loads((folder / "poses.json").read_text()).get("units", "m"))
    except (OSError, ValueError, AttributeError) as exc:
        raise UsageError(f"cannot read poses.json: {exc}", folder) from None
    rows = [edge_row_of(e, STAGE_NAMES, graph) for e in graph.edges]
    used = [r for r in rows if r.used]
    rmse = [v for v in (r.global_rmse for r in used) if v is not None]
    head = [f"{folder}: results of `wednesday align` ({len(graph.nodes)} scans, {len(used)} enabled of {len(rows)} "
            f"edges, {sum(r.accepted for r in rows)} accepted by pairwise verification); to edit, align with "
            "--project"]
    if rmse:
        head.append(f"edge RMSE under the global poses: mean {sum(rmse) / len(rmse):.4g} {units}, max {max(rmse):.4g} "
                    f"{units}")
    return rows, units, head


def _print_loops(project: Path, limit: int | None, verbose: bool) -> None:
    """``wednesday edges --loops``: a cycle basis of the used edges, each loop's rotation and translation
    misclosure (the edges' transforms composed round it; translation at its first scan's centroid)."""
    import json

    with _command(verbose):
        if project.is_dir():
            summary = project / "summary.json"
            try:
                doc = json.loads(summary.read_text(encoding="utf-8"))
                loops, units = doc["quality"]["loops"]["worst"], doc.get("units", "m")
            except (OSError, ValueError, KeyError, TypeError, RecursionError):
                _usage(f"{summary}: no loops recorded (written by an earlier version, or the run did not finish); "
                       "run `wednesday align` again")
        else:
            with open_session(project, read_only=True) as session:
                assert session.pipeline is not None
                loops = [lp.to_dict() for lp in session.pipeline.loops()]
                units = session.units
    typer.echo(f"{len(loops)} loops in a cycle basis of the used edges, worst first")
    shown = loops[:limit] if limit is not None else loops
    if shown:
        typer.echo(f"{'rot deg':>9}  {'trans ' + units:>12}  loop")
    for lp in shown:
        typer.echo(f"{lp['rotation_deg']:9.3f}  {lp['translation']:12.4g}  {' -> '.join(lp['scans'])}")
    if limit is not None and len(loops) > limit:
        typer.echo(f"... {len(loops) - limit} more (--limit)")


def edges_cmd(
    project: ProjectOrResults,
    state: Annotated[
        list[str] | None, typer.Option("--state", help=f"Only edges in this state (repeatable): {', '.join(STATES)}.")
    ] = None,
    sort: Annotated[
        str, typer.Option("--sort", help="worst (largest RMSE under the global poses first), weight, overlap or name.")
    ] = "worst",
    limit: Annotated[int | None, typer.Option("--limit", "-n", min=0, help="Show only the first N rows.")] = None,
    csv_path: Annotated[Path | None, typer.Option("--csv", help="Also write every listed edge to this CSV.")] = None,
    loops: Annotated[
        bool, typer.Option("--loops", help="List the loops of the used edges instead, worst misclosure first.",
                           metavar="")
    ] = False,
    verbose: Verbose = False,
) -> None:
    """The pose graph's edges with their state, trust weight, pairwise fit and residuals under the global poses."""
    if loops:
        _print_loops(project, limit, verbose)
        return
    with _command(verbose):
        bad = [s for s in state or [] if s not in STATES]
        if bad:
            _usage(f"unknown edge state(s) {bad}; known: {', '.join(STATES)}")
        if sort not in ("worst", "weight", "overlap", "name"):
            _usage(f"unknown sort {sort!r}; one of worst, weight, overlap, name")
        if project.is_dir():
            rows, units, head = _results_rows(project)
        else:
            with open_session(project, read_only=True) as session:
                rows = session.edge_rows()
                units = session.units
                head = _project_head(project, session, units)
    if state:
        rows = [r for r in rows if _state(r).split(",")[0] in state]
    keys: dict[str, Callable[[Any], Any]] = {
        "worst": lambda r: (not r.enabled, not r.used, -(r.global_rmse if r.global_rmse is not None else r.fit_rmse or 0.0)),
        "weight": lambda r: (not r.enabled, not r.used, r.weight),
        "overlap": lambda r: -(r.overlap or 0.0),
        "name": lambda r: r.key,
    }
    rows.sort(key=keys[sort])
    shown = rows[:limit] if limit is not None else rows
    for line in head:
        typer.echo(line)
    if not shown:
        typer.echo("no edges" + (f" in state {', '.join(state)}" if state else ""))
    header = ["source", "target", "state", "weight", "overlap", "inliers", f"fit RMSE {units}",
              f"global RMSE {units}", "rot deg", f"trans {units}", "method", "why"]
    table = [[r.source, r.target, _state(r), f"{r.weight:.3f}", _fmt(r.overlap, ".3f"),
              "-" if r.inliers is None else str(r.inliers), _fmt(r.fit_rmse, ".4g"), _fmt(r.global_rmse, ".4g"),
              _fmt(r.residual("rotation_deg"), ".3f"), _fmt(r.residual("translation"), ".4g"), r.method, r.why]
             for r in shown]
    widths = [max(len(h), *(len(row[i]) for row in table)) if table else len(h) for i, h in enumerate(header)]
    widths[-1] = 0  # the reason is last and not padded
    for row in [header, *table] if table else []:
        typer.echo("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
    if limit is not None and len(rows) > limit:
        typer.echo(f"... {len(rows) - limit} more (--limit)")
    if csv_path is not None:
        from engine.core.errors import ExportError
        from engine.core.fileio import atomic_open

        try:
            with atomic_open(csv_path, "w") as fh:
                w = csv.writer(fh)
                w.writerow(["source", "target", "state", "weight", "overlap", "inliers", "fit_rmse", "global_rmse",
                            "rotation_deg", "translation", "method", "why", "units"])
                for r in rows:
                    w.writerow([r.source, r.target, _state(r), r.weight, r.overlap, r.inliers, r.fit_rmse,
                                r.global_rmse, r.residual("rotation_deg"), r.residual("translation"), r.method, r.why,
                                units])
        except OSError as exc:
            _fail(ExportError(csv_path, exc.strerror or str(exc)))
        typer.echo(f"written: {csv_path}")


# ================================================================================================= edit
def _set_enabled(project: Path, scans: list[str], enabled: bool, verbose: bool) -> None:
    with _command(verbose):
        pairs = _pairs(scans)
        with open_session(project) as session:
            keys = [_edge_key(session, a, b) for a, b in pairs]
            before = {k: session.edge_row(k).enabled for k in keys}
            count = _edit_count(session)
            left_out = session.set_edges_enabled(keys, enabled)
            verb = "enabled" if enabled else "disabled"
            for k in keys:
                row = session.edge_row(k)
                note = "" if before[k] != enabled else " (it already was)"
                extra = " as an override of the verification" if enabled and not row.accepted else ""
                typer.echo(f"{verb} {k[0]} - {k[1]}{extra}{note}")
            if left_out:
                typer.secho(f"warning: the graph split; left out: {', '.join(left_out)}", fg=typer.colors.YELLOW,
                            err=True)
            _after_edit(session, project, count)


@edit_app.command("disable")
def disable_cmd(
    project: ProjectArg,
    scans: Annotated[list[str], typer.Argument(help="The edges as pairs of scan names: SOURCE TARGET [SOURCE TARGET ...].", metavar="SCANS")],
    verbose: Verbose = False,
) -> None:
    """Disable edges (one undoable edit). Refused, with nothing changed, when it would split the graph."""
    _set_enabled(project, scans, False, verbose)


@edit_app.command("enable")
def enable_cmd(
    project: ProjectArg,
    scans: Annotated[list[str], typer.Argument(help="The edges as pairs of scan names: SOURCE TARGET [SOURCE TARGET ...].", metavar="SCANS")],
    verbose: Verbose = False,
) -> None:
    """Enable edges (one undoable edit); a pair that verification rejected is enabled as your override."""
    _set_enabled(project, scans, True, verbose)


def _set_excluded(project: Path, scans: list[str], excluded: bool, verbose: bool) -> None:
    with _command(verbose):
        with open_session(project) as session:
            count = _edit_count(session)
            left_out = session.set_scans_excluded(scans, excluded)
            for n in scans:
                typer.echo(f"{'left out' if excluded else 'brought back'}: {n}")
            if left_out:
                typer.secho(f"warning: not connected to the rest, also left out: {', '.join(left_out)}",
                            fg=typer.colors.YELLOW, err=True)
            _after_edit(session, project, count)


@edit_app.command("exclude")
def exclude_cmd(
    project: ProjectArg,
    scans: Annotated[list[str], typer.Argument(help="The scans to leave out.", metavar="SCANS")],
    verbose: Verbose = False,
) -> None:
    """Leave scans out of the alignment (undoable): their pair results stay, their edges go unused, and
    exports skip them. Refused, with nothing changed, when the other scans would split."""
    _set_excluded(project, scans, True, verbose)


@edit_app.command("include")
def include_cmd(
    project: ProjectArg,
    scans: Annotated[list[str], typer.Argument(help="The scans to bring back.", metavar="SCANS")],
    verbose: Verbose = False,
) -> None:
    """Bring scans that were left out back into the alignment (undoable)."""
    _set_excluded(project, scans, False, verbose)


@edit_app.command("align")
def align_cmd(
    project: ProjectArg,
    source: Annotated[str, typer.Argument(help="The scan to move (its points go into TARGET's frame).", metavar="SOURCE")],
    target: Annotated[str, typer.Argument(help="The scan it is aligned to.", metavar="TARGET")],
    picks: Annotated[
        Path | None, typer.Option("--picks", help="Picked point pairs: one per line, source x y z, target x y z, "
                                  "each in its scan's own frame and units (at least 3, not on one line).")
    ] = None,
    from_poses: Annotated[
        bool, typer.Option("--from-poses", help="Start from where the current global poses put the two scans.", metavar="")
    ] = False,
    matrix: Annotated[
        Path | None, typer.Option("--matrix", help="Start from this 4x4 target_from_source (text or JSON).")
    ] = None,
    no_icp: Annotated[bool, typer.Option("--no-icp", help="Take the start as it is (no fine ICP).", metavar="")] = False,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Show the result; change nothing.", metavar="")] = False,
    verbose: Verbose = False,
) -> None:
    """Align one pair by hand; the result becomes the pair's edge, enabled as your decision (undoable)."""
    import numpy as np

    from engine.core.geometry import pose_errors
    from engine.matching.manual import (
        START_MATRIX,
        START_PICKS,
        START_POSES,
        read_point_pairs,
        read_transform,
    )

    with _command(verbose):
        starts = [s for s, given in ((START_PICKS, picks), (START_POSES, from_poses), (START_MATRIX, matrix)) if given]
        if len(starts) != 1:
            _usage("give exactly one start: --picks FILE, --from-poses or --matrix FILE")
        options: dict[str, Any] = {"start": starts[0], "refine": not no_icp}
        if picks is not None:
            pp = read_point_pairs(picks)
            options["source_picks"], options["target_picks"] = pp.for_pair(source, target, picks)
        if matrix is not None:
            options["matrix"] = read_transform(matrix)
        with open_session(project) as session:
            _check_scans(session, source, target)
            graph = session.pipeline.graph
            old = graph.edge(source, target) if graph.has_edge(source, target) else None
            result = session.preview_hand_alignment((source, target), **options)
            m = result.metrics
            units = session.units
            if "picks_rmse" in m:
                typer.echo(f"picks: {m['picked_pairs']} pairs, fit RMSE {m['picks_rmse']:.4g} {units}")
            if "icp_rotation_deg" in m:
                typer.echo(f"ICP moved the start {m['icp_rotation_deg']:.3f} deg, {m['icp_translation']:.4g} {units}")
            typer.echo(f"overlap {_fmt(result.metrics.get('overlap'), '.3f')}, "
                       f"inlier RMSE {_fmt(result.metrics.get('inlier_rmse'), '.4g')} {units}, "
                       f"{len(result.source_points)} correspondences; verification: {m.get('verification')}")
            if old is not None:
                T_old = old.target_from_source if old.source == source else np.linalg.inv(old.target_from_source)
                rot, trans = pose_errors(result.target_from_source, T_old)
                typer.echo(f"differs from the pair's current edge ({old.method}, "
                           f"{'enabled' if old.enabled else 'not enabled'}) by {rot:.3f} deg, {trans:.4g} {units}")
            typer.echo("target_from_source:")
            for row in np.asarray(result.target_from_source):
                typer.echo("  " + "  ".join(f"{v: .9f}" for v in row))
            if dry_run:
                typer.echo("dry run: nothing changed")
                return
            session.set_hand_alignment(result)
            typer.echo(f"the edge {source} - {target} is now this hand alignment ({result.method}), enabled")
            _after_edit(session, project)


@edit_app.command("give-back")
def give_back_cmd(
    project: ProjectArg,
    source: Annotated[str, typer.Argument(help="One scan of the pair.", metavar="SOURCE")],
    target: Annotated[str, typer.Argument(help="The other scan.", metavar="TARGET")],
    verbose: Verbose = False,
) -> None:
    """Give a pair aligned by hand its pairwise result back (undoable)."""
    with _command(verbose):
        with open_session(project) as session:
            row = session.revert_hand_alignment(_edge_key(session, source, target))
            typer.echo(f"{row.source} - {row.target}: the pairwise result again ({row.method}, {_state(row)})")
            _after_edit(session, project)


@edit_app.command("reference")
def reference_cmd(
    project: ProjectArg,
    name: Annotated[str | None, typer.Argument(help="The scan whose pose fixes the frame (none: the first scan).", metavar="NAME")] = None,
    verbose: Verbose = False,
) -> None:
    """Choose the scan that fixes the frame (undoable)."""
    with _command(verbose):
        with open_session(project) as session:
            count = _edit_count(session)
            session.set_reference(name)
            typer.echo(f"reference: {session.reference}")
            _after_edit(session, project, count)


def _step(project: Path, steps: int, undo: bool, verbose: bool) -> None:
    with _command(verbose):
        if steps < 1:
            _usage("--steps must be at least 1")
        with open_session(project) as session:
            done = 0
            for _ in range(steps):
                text = session.undo() if undo else session.redo()
                if text is None:
                    break
                done += 1
                typer.echo(f"{'undone' if undo else 'redone'}: {text}")
            if done < steps:
                typer.echo(f"nothing {'more ' if done else ''}to {'undo' if undo else 'redo'}")
            if done:
                _after_edit(session, project)


@edit_app.command("undo")
def undo_cmd(
    project: ProjectArg,
    steps: Annotated[int, typer.Option("--steps", "-n", min=1, help="How many edits to undo.")] = 1,
    verbose: Verbose = False,
) -> None:
    """Undo the last edit(s) of the project (also those made in the GUI)."""
    _step(project, steps, True, verbose)


@edit_app.command("redo")
def redo_cmd(
    project: ProjectArg,
    steps: Annotated[int, typer.Option("--steps", "-n", min=1, help="How many edits to redo.")] = 1,
    verbose: Verbose = False,
) -> None:
    """Redo the edit(s) undone last."""
    _step(project, steps, False, verbose)


@edit_app.command("history")
def history_cmd(project: ProjectArg, verbose: Verbose = False) -> None:
    """The project's edits, oldest first, and the undone ones that redo would bring back."""
    _setup_logging(verbose)
    from engine.app.project import Project
    from engine.app.session import EditRecord
    from engine.core.errors import ProjectError, WednesdayError

    try:  # the history needs no scans: read it from the file alone
        with Project.open(project, read_only=True) as proj:
            edits = proj.edits()
    except WednesdayError as exc:
        _fail(exc)
        return
    except OSError as exc:
        _fail(ProjectError(project, str(exc)))
        return
    applied = [(seq, ts, EditRecord(kind, payload)) for seq, ts, kind, payload, undone in edits if not undone]
    undone = [(seq, ts, EditRecord(kind, payload)) for seq, ts, kind, payload, was in edits if was]
    if not applied and not undone:
        typer.echo("no edits")
        return
    import datetime as _dt

    def when(ts: float) -> str:
        return _dt.datetime.fromtimestamp(ts).strftime("%Y-%m-%d %H:%M:%S")

    for i, (_seq, ts, rec) in enumerate(applied, start=1):
        typer.echo(f"{i:3d}  {when(ts)}  {rec.text}")
    for _seq, ts, rec in undone:
        typer.echo(f"  -  {when(ts)}  {rec.text}  (undone; `edit redo` brings it back)")
