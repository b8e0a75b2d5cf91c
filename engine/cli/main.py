"""``wednesday`` command line: align a scan folder, evaluate poses against ground truth, print the config.

Heavy libraries are imported inside the commands, so ``wednesday --help`` is instant.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Annotated

import typer

from engine import __version__

app = typer.Typer(
    name="wednesday",
    help="Multiway point cloud registration: align a folder of overlapping scans into one frame.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

log = logging.getLogger("engine.cli.main")


def _library_status() -> str:
    parts = []
    for mod in ("open3d", "torch", "gtsam"):
        try:
            from importlib.metadata import PackageNotFoundError, version

            m = __import__(mod)
            ver = getattr(m, "__version__", "")
            if not ver:
                try:
                    ver = version(mod)
                except PackageNotFoundError:
                    ver = "?"
            parts.append(f"{mod} {ver}: ok")
        except Exception as exc:  # report, never crash, on a broken native library
            parts.append(f"{mod}: not loadable ({type(exc).__name__}: {exc})")
    return ", ".join(parts)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"wednesday {__version__} ({_library_status()})")
        raise typer.Exit()


@app.callback()
def main_callback(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Show versions and exit.", metavar="")
    ] = False,
) -> None:
    """Wednesday: multiway point cloud mosaicking."""


def _setup_logging(verbose: bool, log_file: Path | None = None, level: int = logging.INFO,
                   stderr: bool = False) -> None:
    """Log to the console at ``level`` (DEBUG with ``verbose``), to stderr when ``stderr`` (commands whose
    stdout is their result), and everything to ``log_file``."""
    root = logging.getLogger()
    root.setLevel(logging.DEBUG)
    for h in list(root.handlers):
        root.removeHandler(h)
    try:
        from rich.console import Console
        from rich.logging import RichHandler

        console: logging.Handler = RichHandler(show_path=False, show_time=False, markup=False,
                                               console=Console(stderr=True) if stderr else None)
    except ImportError:  # pragma: no cover
        console = logging.StreamHandler(sys.stderr)
    console.setLevel(logging.DEBUG if verbose else level)
    root.addHandler(console)
    if log_file is not None:
        try:
            if log_file.parent.exists() and not log_file.parent.is_dir():
                raise NotADirectoryError(f"{log_file.parent} is a file, not a folder")
            log_file.parent.mkdir(parents=True, exist_ok=True)
            fh = logging.FileHandler(log_file, mode="a")
        except OSError as exc:
            reason = exc.strerror or str(exc)
            typer.secho(f"error: cannot write into the results folder {log_file.parent}: {reason}",
                        fg=typer.colors.RED, err=True)
            typer.secho("hint: choose another folder with --out", fg=typer.colors.YELLOW, err=True)
            raise typer.Exit(2) from None
        fh.setLevel(logging.DEBUG)
        fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        root.addHandler(fh)
    for noisy in ("matplotlib", "PIL", "numba"):
        logging.getLogger(noisy).setLevel(logging.WARNING)


def _fail(exc: Exception, code: int = 1) -> None:
    from engine.core.errors import WednesdayError

    typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
    hint = getattr(exc, "hint", "") if isinstance(exc, WednesdayError) else ""
    if hint:
        typer.secho(f"hint: {hint}", fg=typer.colors.YELLOW, err=True)
    raise typer.Exit(code)


def _load_config(config: Path | None):  # type: ignore[no-untyped-def]
    from engine.core.config import PipelineConfig

    return PipelineConfig.load(config) if config is not None else PipelineConfig()


_SCHEDULER_HELP = ("Dask scheduler that registers the pairs: tcp://HOST:PORT, local:N (a local cluster of N worker "
                   "processes) or pool (the local process pool). Default: the config's pairwise.scheduler, else "
                   "$WEDNESDAY_SCHEDULER, else the local pool. The results are the same.")
_SHIP_HELP = ("With a scheduler: send the working copies to the workers instead of having them read the files "
              "(automatic when a worker cannot read them).")


def _with_dispatch(cfg, scheduler: str | None, ship_scans: bool):  # type: ignore[no-untyped-def]
    """The config with ``--scheduler`` and ``--ship-scans`` applied (validated)."""
    if scheduler is None and not ship_scans:
        return cfg
    pw = cfg.pairwise.model_dump()
    if scheduler is not None:
        pw["scheduler"] = scheduler
    if ship_scans:
        pw["ship_scans"] = True
    return cfg.from_dict({**cfg.model_dump(), "pairwise": pw})


@app.command()
def align(
    scan_folder: Annotated[Path, typer.Argument(help="Folder of scans (PLY, PCD, XYZ/TXT/CSV/PTS, LAS/LAZ, E57, PTX).", metavar="SCAN_FOLDER")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Results folder (created).")],
    config: Annotated[Path | None, typer.Option("--config", "-c", help="YAML config (see dump-config).")] = None,
    skip: Annotated[list[str] | None, typer.Option("--skip", help="Stage to skip (repeatable).")] = None,
    pairwise: Annotated[str | None, typer.Option("--pairwise", help="Pairwise matcher: classical or odin.")] = None,
    workers: Annotated[int | None, typer.Option("--workers", help="Worker processes (0 = all cores).")] = None,
    reference: Annotated[str | None, typer.Option("--reference", help="Scan that fixes the frame.")] = None,
    exclude: Annotated[
        list[str] | None, typer.Option("--exclude", help="Leave this scan out of the alignment (repeatable).")
    ] = None,
    units: Annotated[
        str | None, typer.Option("--units", help="Length unit of the scans' coordinates for labels and files: m, "
                                 "cm, mm, ft, us-ft or in (default: what the files say, else m).")
    ] = None,
    largest_component: Annotated[
        bool, typer.Option("--largest-component", help="Continue with the largest connected group of scans.", metavar="")
    ] = False,
    recursive: Annotated[bool, typer.Option("--recursive", help="Also read scans in sub-folders.", metavar="")] = False,
    check_links: Annotated[
        float | None, typer.Option("--check-links", min=0.0, max=0.99, metavar="FRACTION",
                                   help="Hold this share of the enabled edges out of the global stages (seeded, "
                                   "never a bridge) and report their residuals as an independent check.")
    ] = None,
    levelled: Annotated[
        str | None, typer.Option("--levelled", metavar="auto|on|off",
                                 help="Register heading and translation only (4 DoF) for setups levelled by the "
                                 "scanner's compensator: on refuses a scan off level, auto decides from the "
                                 "poses and the data (default: the config's, auto).")
    ] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug messages on the console (the log file always has them).", metavar="")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars.", metavar="")] = False,
    export: Annotated[
        str | None, typer.Option("--export", help="Also export OUT/merged.<ext>, e.g. ply,e57,laz (or las).")
    ] = None,
    per_scan: Annotated[bool, typer.Option("--per-scan", help="With --export: also one file per scan.", metavar="")] = False,
    project: Annotated[
        Path | None, typer.Option("--project", "-p", help="Also record everything in this project file (new).")
    ] = None,
    scan_memory: Annotated[
        str | None, typer.Option("--scan-memory", help="Memory for the full-resolution scans held at once, e.g. "
                                 "8G (default: $WEDNESDAY_SCAN_MEMORY, else 30% of the RAM); the other scans are "
                                 "read again from their files when needed. The results are the same.")
    ] = None,
    scheduler: Annotated[str | None, typer.Option("--scheduler", help=_SCHEDULER_HELP, metavar="ADDRESS")] = None,
    ship_scans: Annotated[bool, typer.Option("--ship-scans", help=_SHIP_HELP, metavar="")] = False,
) -> None:
    """Register all scans of SCAN_FOLDER into one frame; write poses.json, graph.json, config.yaml.

    Exit codes: 0 aligned; 1 an error (named); 3 aligned and written, but a join between groups of scans is
    not supported by independent evidence (listed on stderr, in summary.json and in the report); 4 aligned
    and written, but a value is beyond the config's tolerances (listed); 130 cancelled."""
    _setup_logging(verbose, out / "wednesday.log")
    from engine.app.pipeline import Pipeline
    from engine.core.errors import UsageError, WednesdayError
    from engine.core.progress import TqdmProgress
    from engine.io import read_folder
    from engine.io.scan_source import ScanSet, parse_bytes

    try:
        cfg = _load_config(config)
        export_formats = _export_formats(export)  # checked before aligning
        updates: dict = {}
        if skip:
            updates["skip"] = sorted(set(cfg.skip) | set(skip))
        if reference is not None:
            updates["reference_scan"] = reference
        if largest_component:
            updates["disconnected"] = "largest_component"
        if check_links is not None:
            updates["check_links"] = check_links
        if levelled is not None:
            if levelled not in ("auto", "on", "off"):
                raise UsageError(f"--levelled {levelled}: use auto, on or off")
            updates["levelled"] = levelled
        if units is not None:
            updates["units"] = units
        if exclude:
            updates["excluded_scans"] = list(dict.fromkeys([*cfg.excluded_scans, *exclude]))
        if updates:
            cfg = cfg.from_dict({**cfg.model_dump(), **updates})
        if pairwise is not None or workers is not None:
            pw = cfg.pairwise.model_dump()
            if pairwise is not None:
                pw["matcher"] = pairwise
            if workers is not None:
                pw["workers"] = workers
            cfg = cfg.from_dict({**cfg.model_dump(), "pairwise": pw})
        cfg = _with_dispatch(cfg, scheduler, ship_scans)
        if project is not None and project.exists():  # said before any scan is read
            from engine.core.errors import ProjectError

            perr = ProjectError(project, "already exists")
            perr.hint = f"continue it with `wednesday resume {project}`, or choose another file"
            raise perr
        if scan_folder.is_dir() and out.resolve() == scan_folder.resolve():
            raise UsageError("the results folder is the scan folder: what a run writes there (an export's "
                             "merged.ply, say) would be read as a scan by the next run; choose another --out",
                             out)
        scan_set = ScanSet.start(cfg.seed, None if scan_memory is None else parse_bytes(scan_memory))
        reading = TqdmProgress(disable=quiet)
        try:
            # a results folder inside the scan folder holds no scans (its exports, its work copies)
            folder = read_folder(scan_folder, recursive=recursive, into=scan_set, progress=reading, exclude=[out])
        except KeyboardInterrupt:
            reading.finish()
            typer.secho("cancelled while reading the scans: nothing was written", fg=typer.colors.YELLOW, err=True)
            raise typer.Exit(130) from None
        n = len(scan_set.handles)
        if n < 2:
            raise WednesdayError(f"{scan_folder}: need at least two readable scans, found {n}")
        log.info("read %d scans from %s", n, scan_folder)
        scan_set.log_summary(str(scan_folder))
        pipe = Pipeline(scan_set, cfg, work_dir=out)
        pipe.unread_files = [{"file": str(e.path), "reason": e.reason} for e in folder.errors]
        if project is not None:
            from engine.app.project import new_project

            new_project(project, pipe, scan_folder)
            log.info("recording into project %s", project)
    except WednesdayError as exc:
        _fail(exc)
        return
    _run_and_write(pipe, out, export_formats, per_scan, quiet)


def _run_and_write(pipe, out: Path, export_formats: list[str], per_scan: bool, quiet: bool) -> None:  # type: ignore[no-untyped-def]
    """Run the pending/stale stages, write the results (also after a failure or Ctrl-C), exit."""
    from engine.app.outputs import write_results
    from engine.core.errors import Cancelled, WednesdayError
    from engine.core.progress import TqdmProgress

    progress = TqdmProgress(disable=quiet)
    code = 0
    try:
        try:
            pipe.run(progress)
        except KeyboardInterrupt:
            progress.finish()
            typer.secho("cancelled: results of the finished stages are kept", fg=typer.colors.YELLOW, err=True)
            code = 130
        except Cancelled:
            code = 130
        except WednesdayError as exc:
            progress.finish()
            typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
            if getattr(exc, "hint", ""):
                typer.secho(f"hint: {exc.hint}", fg=typer.colors.YELLOW, err=True)
            code = 1
        finally:
            progress.finish()
        try:
            paths = write_results(pipe, out)
        except WednesdayError as exc:  # ExportError naming the file; the folder keeps its earlier results
            typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
            kept = (f"the project {pipe.project.path} keeps this run's results: `wednesday resume "
                    f"{pipe.project.path} --out FOLDER` writes them") if pipe.project is not None else (
                    f"run the command again: the pair results cached in {out} are reused")
            typer.secho(f"hint: free some space or choose another folder with --out; {kept}",
                        fg=typer.colors.YELLOW, err=True)
            raise typer.Exit(code or 1) from None
        code = _export_and_report(pipe, out, code, export_formats, per_scan, quiet)
        code = _flag_joins(pipe, code)
        code = _check_tolerances(pipe, code)
        for s in pipe.stages:
            res = pipe.results.get(s)
            secs = f"{res.seconds:8.2f} s" if res is not None else " " * 10
            log.info("  %-26s %-8s %s", s, pipe.status[s].value, secs)
        if "previous" in paths:
            typer.secho(f"the finished alignment this folder held is kept in {paths['previous']}",
                        fg=typer.colors.YELLOW, err=True)
        typer.echo(f"poses: {paths['poses']}")
        typer.echo(f"graph: {paths['graph']}")
        typer.echo(f"config: {paths['config']}")
        if pipe.project is not None:
            typer.echo(f"project: {pipe.project.path}")
    finally:
        if pipe.project is not None:
            pipe.project.close()  # and its lock
    raise typer.Exit(code)


@app.command()
def resume(
    project: Annotated[Path, typer.Argument(help="Project file written by `align --project` or the GUI.", metavar="PROJECT")],
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Results folder (default: next to PROJECT).")] = None,
    relocate: Annotated[
        Path | None, typer.Option("--relocate", help="The scans moved: their folder is now this one.")
    ] = None,
    export: Annotated[str | None, typer.Option("--export", help="Also export merged.<ext>, e.g. ply,e57.")] = None,
    per_scan: Annotated[bool, typer.Option("--per-scan", help="With --export: also one file per scan.", metavar="")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug messages on the console (the log file always has them).", metavar="")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars.", metavar="")] = False,
    scheduler: Annotated[str | None, typer.Option("--scheduler", help=_SCHEDULER_HELP, metavar="ADDRESS")] = None,
    ship_scans: Annotated[bool, typer.Option("--ship-scans", help=_SHIP_HELP, metavar="")] = False,
) -> None:
    """Open a project, run what is pending or stale (finished stages and pair results are reused)."""
    out = out or project.with_name(project.stem + "_results")
    _setup_logging(verbose, out / "wednesday.log")
    from engine.app.project import Project, load_pipeline
    from engine.core.errors import WednesdayError
    from engine.core.progress import TqdmProgress

    try:
        export_formats = _export_formats(export)
        proj = Project.open(project)
        try:
            if relocate is not None:
                left = proj.relocate(relocate)
                for p in left:
                    typer.secho(f"warning: {p.name}: {p.problem} at {p.path}", fg=typer.colors.YELLOW, err=True)
            # the caches of the project's work folder where it still is, else the output folder
            pipe = load_pipeline(proj, work_dir=proj.work_folder() or out, progress=TqdmProgress(disable=quiet))
            # for this run only: the project keeps its own setting (a cluster is seldom there for good)
            pipe.config = _with_dispatch(pipe.config, scheduler, ship_scans)
        except BaseException:
            proj.close()  # and its lock
            raise
    except WednesdayError as exc:
        _fail(exc)
        return
    done = [s for s in pipe.stages if pipe.status[s].value == "done"]
    log.info("project %s: %d pair results, stages done: %s", project, proj.pair_count(), ", ".join(done) or "none")
    _run_and_write(pipe, out, export_formats, per_scan, quiet)


@app.command("eval")
def eval_cmd(
    poses: Annotated[Path, typer.Argument(help="poses.json written by `wednesday align`.", metavar="POSES")],
    gt: Annotated[Path, typer.Option("--gt", help="Ground truth (gt_world_from_scan.json layout).")],
    scans: Annotated[
        Path | None, typer.Option("--scans", help="Scan folder: scene size from the scans under the GT poses, "
                                  "and the point error (RMS displacement of the scans' points) of every pair.")
    ] = None,
    scene_size: Annotated[float | None, typer.Option("--scene-size", help="Scene size for relative thresholds.")] = None,
    rot: Annotated[list[float] | None, typer.Option("--rot", help="Rotation threshold(s), degrees.")] = None,
    trans: Annotated[
        list[str] | None, typer.Option("--trans", help="Translation threshold(s): absolute, or '2%' of scene size.")
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Where to write eval.json (default: next to POSES).")] = None,
    benchmark_log: Annotated[
        list[Path] | None,
        typer.Option("--benchmark-log", help="A 3DMatch-style gt.log (with its gt.info beside it): also report "
                     "the errors over its non-consecutive pairs that register (RMSE <= 0.2), the multiview "
                     "protocol of the 3DMatch literature. Repeatable."),
    ] = None,
) -> None:
    """Relative-pose errors over all scan pairs and registration recall."""
    _setup_logging(False)
    import json

    from engine.app.evaluation import (
        evaluate,
        evaluate_benchmark_pairs,
        load_poses,
        read_poses,
        scene_size_of,
    )
    from engine.core.errors import WednesdayError
    from engine.core.fileio import atomic_write_json
    from engine.core.geometry import transform_points

    try:
        estimate = read_poses(poses)
        est, units = estimate.poses, estimate.units
        ref, _ = load_poses(gt)
        size = scene_size
        local_points = None
        if scans is not None:
            from engine.io import read_folder

            folder = read_folder(scans)
            local_points = {s.name: s.points for s in folder.scans}
            if size is None:
                pts = [transform_points(ref[s.name], s.points) for s in folder.scans if s.name in ref]
                size = scene_size_of(pts) if pts else None
        if size is None:
            summary = poses.parent / "summary.json"
            if summary.is_file():
                try:
                    size = json.loads(summary.read_text(encoding="utf-8")).get("scene_size")
                except (OSError, ValueError, RecursionError, AttributeError):
                    size = None  # an unreadable summary: no scene size (relative thresholds are then refused)
                if not isinstance(size, int | float) or isinstance(size, bool):
                    size = None
                if size:
                    log.info("scene size %.4g from %s (the estimate); pass --scans for the GT one", size, summary)
        report = evaluate(est, ref, rot or [5.0], trans, size, units, unfinished=estimate.unfinished,
                          points=local_points)
        bench = [evaluate_benchmark_pairs(est, p) for p in benchmark_log or []]
        edges_doc = _wrong_edges(poses.parent, ref, (rot or [5.0])[0], trans or [])
    except WednesdayError as exc:
        _fail(exc)
        return
    if estimate.unfinished is not None:
        typer.secho(f"warning: {poses} is from a run that did not finish ({estimate.unfinished}): its poses are not "
                    "an alignment, so these numbers do not score one", fg=typer.colors.YELLOW, err=True)
    for line in report.lines() + [ln for b in bench for ln in b.lines()]:
        typer.echo(line)
    outside = [n for n in estimate.left_out if n in ref]
    if outside:
        typer.secho(f"note: {len(outside)} scan(s) were not in the alignment ({', '.join(outside)}); they count "
                    "with their last poses", fg=typer.colors.YELLOW, err=True)
    if edges_doc is not None and edges_doc["wrong"]:
        w = edges_doc["wrong"]
        typer.secho(f"{len(w)} of {edges_doc['scored']} used edges are wrong against the ground truth "
                    f"(> {edges_doc['rotation_deg']:g} deg or > {edges_doc['translation']:g} {units}):",
                    fg=typer.colors.YELLOW, err=True)
        for e in w[:20]:
            typer.secho(f"  {e['source']} -> {e['target']}: {e['rotation_error_deg']:.1f} deg / "
                        f"{e['translation_error']:.3g} {units}; passed {', '.join(e['passed']) or 'no recorded check'}"
                        + ("; its join was flagged" if e["flagged_join"] else "; its join was NOT flagged"),
                        fg=typer.colors.YELLOW, err=True)
        if len(w) > 20:
            typer.secho(f"  ... {len(w) - 20} more in eval.json", fg=typer.colors.YELLOW, err=True)
    dest = out or poses.parent / "eval.json"
    data = report.to_dict()
    if edges_doc is not None:
        data["edges"] = edges_doc
    if bench:
        data["benchmark_pairs"] = [b.to_dict() for b in bench]
    atomic_write_json(dest, data)
    typer.echo(f"written: {dest}")


def _wrong_edges(results: Path, gt: dict, rotation_deg: float, trans: list[str]) -> dict | None:
    """The used edges of the results folder's graph.json that the ground truth says are wrong (None without a
    readable graph.json); the translation threshold is the evaluation's first absolute one (else 0.3 in the
    scans' units, the recall threshold of the 3DMatch literature)."""
    import json

    from engine.app.evaluation import parse_threshold, wrong_edges

    graph = results / "graph.json"
    if not graph.is_file():
        return None
    try:
        doc = json.loads(graph.read_text(encoding="utf-8"))
        summary = results / "summary.json"
        joins = json.loads(summary.read_text(encoding="utf-8")).get("joins", {}) if summary.is_file() else {}
    except (OSError, ValueError, RecursionError, AttributeError):
        log.warning("%s: unreadable, the edges are not scored", graph)
        return None
    if not isinstance(doc, dict):
        return None
    flagged = {(str(k[0]), str(k[1])) for j in (joins.get("flagged") or []) if isinstance(j, dict)
               for k in j.get("edges", []) if isinstance(k, list) and len(k) == 2}
    absolute = [v for v, rel in map(parse_threshold, trans) if not rel]
    limit = absolute[0] if absolute else 0.3
    scored, wrong = wrong_edges(doc, gt, rotation_deg, limit, flagged)
    return {"scored": scored, "rotation_deg": rotation_deg, "translation": limit, "wrong": wrong}


@app.command("dump-config")
def dump_config(
    config: Annotated[Path | None, typer.Option("--config", "-c", help="Print this config merged with defaults.")] = None,
) -> None:
    """Print the default (or the given, completed) pipeline configuration as YAML."""
    from engine.core.errors import WednesdayError

    try:
        typer.echo(_load_config(config).to_yaml(), nl=False)
    except WednesdayError as exc:
        _fail(exc)


# ==========================================================================================================
# Exports and the registration report (engine.export, engine.export.report): `align --export/--per-scan`, the
# report written after every align, `wednesday export` and `wednesday report`.
# ==========================================================================================================
def _export_formats(text: str | None) -> list[str]:
    """``--export ply,e57,laz`` -> validated format names (``ConfigError`` for an unknown one)."""
    from engine.core.errors import UsageError
    from engine.export import FORMATS, parse_formats

    if text is None:
        return []
    formats = parse_formats(text)
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise UsageError(f"unknown export format(s) {bad or [text]}; known: {', '.join(FORMATS)}")
    return formats


def _flag_joins(pipe, code: int) -> int:  # type: ignore[no-untyped-def]
    """After a finished run: name the joins that nothing but their own edges supports; exit code 3 for them."""
    from engine.app.joins import FLAGGED_EXIT_CODE

    if code != 0:
        return code
    flagged = [j for j in pipe.check_joins() or [] if j.flagged]
    if not flagged:
        return code
    typer.secho(f"warning: {len(flagged)} join(s) between groups of scans are not supported by independent "
                "evidence, or are contested by a rival placement:", fg=typer.colors.YELLOW, err=True)
    for j in flagged:
        typer.secho(f"  {j.verdict}: {j.describe()}", fg=typer.colors.YELLOW, err=True)
    typer.secho(f"hint: the alignment is written, but check these joins in the GUI or the report; disable a "
                f"wrong edge with `wednesday edit`, or leave the group out with --exclude (exit code "
                f"{FLAGGED_EXIT_CODE})", fg=typer.colors.YELLOW, err=True)
    rival = next((j for j in flagged if j.verdict == "contested"), None)
    if rival is not None:
        take = " ".join(f"{s} {t}" for s, t in rival.rival_edges)
        drop = " ".join(f"{s} {t}" for s, t in rival.edges)
        typer.secho(f"hint: to try the rival placement of {rival.group[0]}'s group in a project: `wednesday edit "
                    f"enable PROJECT {take}`" + (f", then `wednesday edit disable PROJECT {drop}`" if drop else "")
                    + ", then `wednesday resume PROJECT`", fg=typer.colors.YELLOW, err=True)
    return FLAGGED_EXIT_CODE


def _check_tolerances(pipe, code: int) -> int:  # type: ignore[no-untyped-def]
    """After a finished run: the tolerance checks (config ``tolerances``); exit code 4 when one fails."""
    from engine.app.quality import TOLERANCE_EXIT_CODE, quality_document

    if code not in (0, 3):
        return code
    q = quality_document(pipe)
    if q.get("passed") is None:
        return code
    if q["passed"]:
        typer.echo(f"tolerances: {q['text']}")
        return code
    typer.secho(f"tolerances: {q['text']}:", fg=typer.colors.RED, err=True)
    for f in q["failures"][:20]:
        typer.secho(f"  {f['kind']} {f['what']}: {f['value']:.4g} > {f['limit']:g}", fg=typer.colors.RED, err=True)
    if len(q["failures"]) > 20:
        typer.secho(f"  ... {len(q['failures']) - 20} more in summary.json (quality)", fg=typer.colors.RED, err=True)
    return TOLERANCE_EXIT_CODE


def _export_and_report(  # type: ignore[no-untyped-def]
    pipe, out: Path, code: int, formats: list[str], per_scan: bool, quiet: bool
) -> int:
    """After `align`: the pose tables, the requested exports (only when the alignment finished) and the
    report (also after a failure; not after a cancel). Returns the exit code."""
    from engine.core.errors import Cancelled, WednesdayError
    from engine.core.progress import TqdmProgress
    from engine.export import ExportRequest, export_alignment, write_pose_tables
    from engine.export.report import write_report

    units = pipe.units
    try:
        write_pose_tables(pipe.graph, out, units, unfinished=pipe.unfinished(), uncertainty=pipe.pose_uncertainty())
    except WednesdayError as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        code = code or 1
    if formats and code != 0:
        typer.secho("export skipped: the alignment did not finish", fg=typer.colors.YELLOW, err=True)
    elif formats:
        progress = TqdmProgress(disable=quiet)
        try:
            req = ExportRequest.create(formats=formats, out_dir=out, per_scan=per_scan)
            for p in export_alignment(pipe, req, progress):
                typer.echo(f"export: {p}")
        except (KeyboardInterrupt, Cancelled):
            typer.secho("export cancelled: no export file was written", fg=typer.colors.YELLOW, err=True)
            code = 130
        except WednesdayError as exc:
            typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
            code = 1
        finally:
            progress.finish()
    if code == 130:  # cancelled: out at once (the report takes seconds); it can be written later
        typer.secho(f"report not written (cancelled): `wednesday report {out} --scans SCAN_FOLDER` writes it",
                    fg=typer.colors.YELLOW, err=True)
        return code
    try:
        for p in write_report(pipe, out):
            typer.echo(f"report: {p}")
    except WednesdayError as exc:
        typer.secho(f"error: report not written: {exc}", fg=typer.colors.RED, err=True)
        code = code or 1
    return code


@app.command("export")
def export_cmd(
    results: Annotated[
        Path, typer.Argument(help="A project file, or the results folder of `wednesday align` (its poses.json).", metavar="RESULTS")
    ],
    fmt: Annotated[str, typer.Option("--format", "-f", help="Formats, e.g. ply,las,laz,e57.")],
    dest: Annotated[Path, typer.Option("--out", "-o", help="Destination folder (created).")],
    per_scan: Annotated[bool, typer.Option("--per-scan", help="Also one transformed file per scan.", metavar="")] = False,
    no_merged: Annotated[bool, typer.Option("--no-merged", help="Only the per-scan files.", metavar="")] = False,
    only: Annotated[list[str] | None, typer.Option("--scan", help="Export only this scan (repeatable).")] = None,
    voxel: Annotated[float | None, typer.Option("--voxel", help="Decimate: first point per voxel.")] = None,
    spacing: Annotated[float | None, typer.Option("--spacing", help="Decimate: minimum point spacing.")] = None,
    float32: Annotated[bool, typer.Option("--ply-float32", help="PLY float coordinates + offset.", metavar="")] = False,
    e57_merged: Annotated[
        bool, typer.Option("--e57-merged", help="E57: also a single merged data3D after the per-scan ones.", metavar="")
    ] = False,
    e57_merged_only: Annotated[bool, typer.Option("--e57-merged-only", help="E57: only a merged data3D.", metavar="")] = False,
    scans: Annotated[
        Path | None, typer.Option("--scans", help="The scan folder that was aligned (for a results folder).")
    ] = None,
    las_scale: Annotated[float, typer.Option("--las-scale", help="LAS/LAZ resolution (<= 0.001).")] = 0.001,
    stem: Annotated[str, typer.Option("--stem", help="Base name of the merged files.")] = "merged",
    georef: Annotated[
        Path | None, typer.Option("--georef", help="A georeference file of `wednesday georef`: clouds and pose "
                                  "tables in the site frame.")
    ] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug messages on the console (the log file always has them).", metavar="")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.", metavar="")] = False,
) -> None:
    """Export a finished alignment (RESULTS + its scan folder) as merged / per-scan clouds and pose tables."""
    _setup_logging(verbose)
    from engine.core.errors import Cancelled, UsageError, WednesdayError
    from engine.core.progress import TqdmProgress
    from engine.export import ExportRequest, check_finished, export_results, write_pose_tables
    from engine.export.results import load_results_graph

    progress = TqdmProgress(disable=quiet)
    try:
        if voxel is not None and spacing is not None:
            raise UsageError("use either --voxel or --spacing")
        site, offered = None, None
        if georef is not None:  # checked against the poses it will be applied to
            from engine.app.georef import read_site_from_world
            from engine.cli.georef import alignment_poses

            site = read_site_from_world(georef, alignment_poses(results)[0])
        req = ExportRequest.create(
            site_from_world=None if site is None else site.tolist(),
            formats=_export_formats(fmt), out_dir=dest, merged=not no_merged, per_scan=per_scan or no_merged,
            scans=only or None, voxel=voxel if voxel is not None else spacing,
            decimation="spacing" if spacing is not None else "voxel",
            ply_dtype="float32" if float32 else "float64", las_scale=las_scale, stem=stem,
            e57_merged_data3d=e57_merged or e57_merged_only, e57_scan_data3d=not e57_merged_only,
        )
        if results.is_file():  # a project
            import tempfile

            from engine.app.project import Project, load_pipeline
            from engine.export import export_alignment

            with Project.open(results, read_only=True) as proj:  # a snapshot: exporting writes nothing to it
                offered = proj.georeference_file() if georef is None else None
                # the working copies from the project's work folder where it still is (nothing prepared again)
                work = proj.work_folder() or Path(tempfile.mkdtemp(prefix="wednesday-export-"))
                pipe = load_pipeline(proj, work_dir=work)
                check_finished(pipe, dest)
                files = export_alignment(pipe, req, progress)
                units = pipe.units
                files += write_pose_tables(pipe.graph, dest, units=units, site_from_world=site)
        else:
            if scans is None:
                raise UsageError("--scans FOLDER is needed to export a results folder")
            files = export_results(results, scans, req, progress)
            from engine.app.evaluation import load_poses

            units = load_poses(results / "poses.json")[1]
            files += write_pose_tables(load_results_graph(results), dest, units=units, site_from_world=site)
    except (KeyboardInterrupt, Cancelled):
        progress.finish()
        typer.secho("export cancelled: no export file was written", fg=typer.colors.YELLOW, err=True)
        raise typer.Exit(130) from None
    except WednesdayError as exc:
        progress.finish()
        _fail(exc)
        return
    for p in files:
        typer.echo(f"written: {p}")
    if offered is not None:
        typer.echo(f"note: in the alignment's frame; the project has a georeference, --georef {offered} "
                   "exports in the site frame", err=True)


@app.command("report")
def report_cmd(
    results: Annotated[Path, typer.Argument(help="Results folder of `wednesday align`, or a project file.", metavar="RESULTS")],
    scans: Annotated[
        Path | None, typer.Option("--scans", help="The scan folder that was aligned (for a results folder).")
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Where to write (default: RESULTS; for a "
                                             "project PROJECT_results beside it).")] = None,
    pdf: Annotated[bool, typer.Option("--pdf/--no-pdf", help="Also write report.pdf.", metavar="")] = True,
    georef: Annotated[
        Path | None, typer.Option("--georef", help="A georeference file of `wednesday georef`: add its "
                                  "control-point table.")
    ] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Debug messages on the console (the log file always has them).", metavar="")] = False,
) -> None:
    """(Re)write the registration report (report.html, report.pdf) of a finished alignment."""
    _setup_logging(verbose)
    from engine.core.errors import UsageError, WednesdayError
    from engine.export.report import write_report
    from engine.export.results import load_results_pipeline

    try:
        if results.is_file():  # a project: a snapshot, its scans known from it (none read)
            from engine.app.project import Project, load_pipeline

            with Project.open(results, read_only=True) as proj:
                pipe = load_pipeline(proj)  # the project's work folder: its working copies, none prepared
                paths = write_report(pipe, out or results.with_name(results.stem + "_results"), pdf=pdf,
                                     georef=georef)
        else:
            if scans is None:
                raise UsageError("--scans FOLDER is needed for the report of a results folder")
            pipe = load_results_pipeline(results, scans)
            paths = write_report(pipe, out or results, pdf=pdf, georef=georef)
    except WednesdayError as exc:
        _fail(exc)
        return
    for p in paths:
        typer.echo(f"report: {p}")


# ============================================================================ end of exports and report


@app.command(
    "train",
    context_settings={"allow_extra_args": True, "ignore_unknown_options": True, "help_option_names": []},
)
def train_cmd(
    ctx: typer.Context,
    model: Annotated[str, typer.Argument(help="odin (pairwise matcher) or diffusion (pose-graph refinement).", metavar="MODEL")],
) -> None:
    """Train a model: `wednesday train odin --help`, `wednesday train diffusion --help` for its options."""
    import importlib

    modules = {"odin": "engine.odin.train", "diffusion": "engine.diffusion.train"}
    if model in ("--help", "-h"):
        typer.echo("Usage: wednesday train {odin|diffusion} [OPTIONS]\n\n"
                   "Train a model. `wednesday train odin --help` and `wednesday train diffusion --help` list the "
                   "options of each.")
        raise typer.Exit(0)
    if model not in modules:
        typer.secho(f"error: unknown model {model!r}; choose one of {', '.join(modules)}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2)
    _setup_logging("--verbose" in ctx.args or "-v" in ctx.args)
    try:
        mod = importlib.import_module(modules[model])
    except ImportError as exc:
        typer.secho(f"error: training for {model!r} is not available ({exc})", fg=typer.colors.RED, err=True)
        raise typer.Exit(1) from None
    raise typer.Exit(int(mod.main(list(ctx.args), prog=f"wednesday train {model}") or 0))


# Inspecting and correcting a project (engine.cli.edit): `wednesday edges`, `wednesday edit ...`
def _register_edit_commands() -> None:
    from engine.cli.edit import edges_cmd, edit_app

    app.command("edges")(edges_cmd)
    app.add_typer(edit_app, name="edit")

    from engine.cli.georef import georef_cmd

    app.command("georef")(georef_cmd)


_register_edit_commands()


class _PlainHelpFlag:
    """Shows ``--help`` with no value type (typer shows its flag as ``<bool>``)."""

    def get_help_option(self, ctx):  # type: ignore[no-untyped-def]
        option = super().get_help_option(ctx)  # type: ignore[misc]
        if option is not None:
            option.metavar = ""
        return option


class _Command(_PlainHelpFlag, typer.core.TyperCommand):
    pass


class _Group(_PlainHelpFlag, typer.core.TyperGroup):
    pass


def _plain_help_flags(typer_app: typer.Typer) -> None:
    typer_app.info.cls = _Group
    for info in typer_app.registered_commands:
        if info.cls in (None, typer.core.TyperCommand):
            info.cls = _Command
    for group in typer_app.registered_groups:
        if group.typer_instance is not None:
            _plain_help_flags(group.typer_instance)


_plain_help_flags(app)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
