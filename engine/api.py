"""The Python API: align a folder of scans, export and report, score against a ground truth.

Everything here is re-exported at the top of the package, so ``import engine`` is all it takes:

>>> import engine
>>> result = engine.align("assets/sample")                        # doctest: +SKIP
>>> result.poses["scan_000.ply"]                                   # 4x4 world_from_scan  # doctest: +SKIP
>>> result.save("out/sample")                                      # poses.json, graph.json, ...  # doctest: +SKIP
>>> result.export("out/sample", formats=["ply", "laz"])            # doctest: +SKIP
>>> result.report("out/sample")                                    # report.html, report.pdf  # doctest: +SKIP

The functions raise the engine's typed errors (:mod:`engine.core.errors`): ``ScanReadError`` naming the file,
``DisconnectedGraphError`` naming the scans cut off, ``ConfigError`` naming the setting, ``Cancelled`` when
the progress' token was cancelled, all subclasses of :class:`~engine.core.errors.WednesdayError`.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from engine.core.config import PipelineConfig
from engine.core.errors import WednesdayError
from engine.core.graph import PoseGraph
from engine.core.progress import NullProgress, Progress

log = logging.getLogger(__name__)

__all__ = ["Alignment", "align", "evaluate", "open_project", "read_scans"]

PathLike = str | Path


def _config(config: PipelineConfig | Mapping[str, Any] | PathLike | None) -> PipelineConfig:
    if config is None:
        return PipelineConfig()
    if isinstance(config, PipelineConfig):
        return config
    if isinstance(config, Mapping):
        return PipelineConfig.from_dict(dict(config))
    return PipelineConfig.load(Path(config))


def read_scans(source: PathLike | Sequence[PathLike], *, recursive: bool = False, scan_memory: int | None = None,
               seed: int = 0, progress: Progress | None = None) -> Any:
    """Read the scans of a folder, or of a list of files, one file at a time.

    Parameters
    ----------
    source
        A folder of scan files (PLY, PCD, XYZ/TXT/CSV/PTS, LAS/LAZ, E57), or a list of files.
    recursive
        Also read the folder's sub-folders.
    scan_memory
        Bytes of full-resolution scans held in memory at once (default: ``$WEDNESDAY_SCAN_MEMORY``, else 30 %
        of the RAM); the others are read again from their files when needed.
    seed
        Seed of the resolution survey (the same seed gives the same working copies).
    progress
        Progress and cancellation (:class:`engine.core.progress.Progress`), one step per file.

    Returns
    -------
    engine.io.scan_source.ScanSet
        ``handles`` lists every scan read (name, file, point count, prior pose); files that could not be read
        are in its ``unread`` attribute as ``(path, reason)``.

    Raises
    ------
    ScanReadError
        The folder does not exist, or a file of an explicit list cannot be read (a folder's unreadable files
        are listed in ``unread`` instead, as ``wednesday align`` lists them).
    """
    from engine.io import iter_scan_file, read_folder
    from engine.io.scan_source import ScanSet

    scans = ScanSet.start(seed, scan_memory)
    if isinstance(source, (str, Path)):
        folder = read_folder(source, recursive=recursive, into=scans, progress=progress)
        scans.unread = [(e.path, e.reason) for e in folder.errors]
        return scans
    paths = [Path(p) for p in source]
    progress = progress or NullProgress()
    progress.start("reading scans", len(paths))
    for p in paths:
        progress.check()
        scans.add_file(iter_scan_file(p, p.name, progress=progress), p.name)
        progress.advance()
    progress.finish()
    scans.unread = []
    return scans


class Alignment:
    """The result of :func:`align` or :func:`open_project`: poses, the pose graph, the run's summary, and what
    writes them out.

    Attributes
    ----------
    pipeline : engine.app.pipeline.Pipeline
        The pipeline that computed it (for everything the CLI and the GUI do: edits, re-runs, stage results).
    """

    def __init__(self, pipeline: Any):
        self.pipeline = pipeline

    @property
    def poses(self) -> dict[str, np.ndarray]:
        """``world_from_scan`` (4x4) of every scan in the alignment, by scan name."""
        return dict(self.pipeline.poses())

    @property
    def graph(self) -> PoseGraph:
        """The pose graph: scans, edges (with their metrics and residuals), and which are enabled."""
        graph: PoseGraph = self.pipeline.graph
        return graph

    @property
    def summary(self) -> dict[str, Any]:
        """What ``summary.json`` holds: scans, units, resolution, the edge counts and the stage table."""
        from engine.app.outputs import summary_document

        return summary_document(self.pipeline)

    @property
    def complete(self) -> bool:
        """Whether every stage finished (not failed, not cancelled)."""
        return bool(self.pipeline.unfinished() is None)

    def save(self, out_dir: PathLike) -> dict[str, Path]:
        """Write the results folder (``poses.json``, ``poses.csv``, ``graph.json``, ``config.yaml``,
        ``summary.json``, ``stages/``), as ``wednesday align --out`` does. Returns the paths by kind."""
        from engine.app.outputs import write_results
        from engine.export import write_pose_tables

        paths = write_results(self.pipeline, out_dir)
        write_pose_tables(self.pipeline.graph, out_dir, self.pipeline.units, unfinished=self.pipeline.unfinished(),
                          uncertainty=self.pipeline.pose_uncertainty())
        return paths

    def export(self, out_dir: PathLike, formats: Iterable[str] | str = ("ply",), *, per_scan: bool = False,
               voxel: float | None = None, progress: Progress | None = None) -> list[Path]:
        """Export the aligned scans: ``out_dir/merged.<ext>`` per format (``ply``, ``las``, ``laz``, ``e57``),
        and one file per scan with ``per_scan``; ``voxel`` decimates (scan units). Returns the files written.

        Raises ``ExportError`` when the alignment did not finish or a file cannot be written (nothing is left
        half-written)."""
        from engine.export import ExportRequest, export_alignment

        fmts = [formats] if isinstance(formats, str) else list(formats)
        request = ExportRequest.create(formats=fmts, out_dir=out_dir, per_scan=per_scan, voxel=voxel)
        return list(export_alignment(self.pipeline, request, progress))

    def report(self, out_dir: PathLike, *, pdf: bool = True, title: str | None = None) -> list[Path]:
        """Write ``report.html`` (and ``report.pdf``) into ``out_dir``. Returns the files written."""
        from engine.export.report import write_report

        return list(write_report(self.pipeline, out_dir, pdf=pdf, title=title))

    def close(self) -> None:
        """Release the project (and its lock) when the alignment came from one."""
        if self.pipeline.project is not None:
            self.pipeline.project.close()

    def __enter__(self) -> Alignment:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "complete" if self.complete else f"unfinished ({self.pipeline.unfinished()})"
        return f"<Alignment of {len(self.pipeline.info)} scans, {state}>"


def align(source: PathLike | Sequence[PathLike] | Any,
          config: PipelineConfig | Mapping[str, Any] | PathLike | None = None,
          progress: Progress | None = None, *, work_dir: PathLike | None = None) -> Alignment:
    """Register scans into one frame: pairwise registration, the pose graph and the global stages.

    Parameters
    ----------
    source
        A folder of scans, a list of scan files, the result of :func:`read_scans`, or a list of
        :class:`engine.core.scan.Scan`.
    config
        A :class:`engine.core.config.PipelineConfig`, a mapping of its fields (``{"pairwise": {"workers": 2}}``)
        or a YAML file (``wednesday dump-config`` writes one). Default: the defaults.
    progress
        Progress and cancellation (:class:`engine.core.progress.Progress`); cancelling its token stops the
        run at the next check and raises ``Cancelled``.
    work_dir
        Where pair results and working copies are cached (default: a temporary folder); a second run with
        the same folder reuses every finished pair.

    Returns
    -------
    Alignment

    Raises
    ------
    WednesdayError
        Its subclasses name what went wrong: ``ScanReadError`` (a file), ``DisconnectedGraphError`` (the scans
        cut off, with ``disconnected: largest_component`` or ``--largest-component`` as the way on),
        ``ConfigError`` (a setting); a stage that fails raises its error after the earlier stages' results
        are kept in the pipeline.

    Examples
    --------
    >>> import engine
    >>> result = engine.align("assets/sample", {"pairwise": {"workers": 1}})  # doctest: +SKIP
    >>> sorted(result.poses)[:2]                                              # doctest: +SKIP
    ['scan_000.ply', 'scan_001.ply']
    """
    import tempfile

    from engine.app.pipeline import Pipeline
    from engine.io.scan_source import ScanSet

    cfg = _config(config)
    scans: Any = source
    if isinstance(source, (str, Path)) or (
            isinstance(source, Sequence) and source and isinstance(source[0], (str, Path))):
        scans = read_scans(source, seed=cfg.seed, progress=progress)
    count = len(scans.handles) if isinstance(scans, ScanSet) else len(scans)
    if count < 2:
        raise WednesdayError(f"{source}: need at least two readable scans, found {count}")
    if work_dir is None:
        work_dir = tempfile.mkdtemp(prefix="wednesday-")
    pipe = Pipeline(scans, cfg, work_dir=work_dir)
    if isinstance(scans, ScanSet):
        pipe.unread_files = [{"file": str(p), "reason": r} for p, r in scans.unread]
    pipe.run(progress)
    return Alignment(pipe)


def open_project(path: PathLike, *, read_only: bool = False, work_dir: PathLike | None = None,
                 progress: Progress | None = None) -> Alignment:
    """Open a ``.wedproj`` project (written by ``wednesday align --project`` or the desktop application) with
    its scans, pair results, edits and stage results. ``read_only``: a snapshot, without the project's lock;
    nothing reaches the file. Run what is pending with ``alignment.pipeline.run()``; close with
    :meth:`Alignment.close` (or use ``with``)."""
    from engine.app.project import Project, load_pipeline

    project = Project.open(path, read_only=read_only)
    try:
        pipe = load_pipeline(project, work_dir=work_dir or project.work_folder(), progress=progress)
    except BaseException:
        project.close()
        raise
    return Alignment(pipe)


def evaluate(poses: Mapping[str, np.ndarray] | PathLike | Alignment, ground_truth: Mapping[str, np.ndarray] | PathLike,
             *, rotation_threshold_deg: float = 5.0, translation_threshold: str = "0.3",
             scene_size: float | None = None, points: Mapping[str, np.ndarray] | None = None) -> Any:
    """Score poses against a ground truth over all pairs of scans (relative poses, so the frames need not
    agree): rotation error (degrees), translation error and recall at the thresholds, and with ``points``
    the point error.

    Parameters
    ----------
    poses
        ``world_from_scan`` by name, a ``poses.json`` file, or an :class:`Alignment`.
    ground_truth
        ``world_from_scan`` by name, or a ``gt_world_from_scan.json`` file.
    rotation_threshold_deg, translation_threshold
        The recall thresholds; the translation one in scan units, or ``"2%"`` of ``scene_size``.
    points
        Scan-local points by name (``Scan.points`` of :func:`read_scans`): adds the point error, the RMS
        displacement of both scans' points under the estimated against the true relative pose, which does
        not depend on where the scans' frame origins lie (``point_rms_mean`` and the pairs' ``point_rms``).

    Returns
    -------
    engine.app.evaluation.EvalReport
        ``to_dict()`` has the mean, median and max errors and the recall; ``lines()`` a printable summary.
    """
    from engine.app.evaluation import evaluate as _evaluate
    from engine.app.evaluation import load_poses

    units = "m"
    if isinstance(poses, Alignment):
        units = poses.pipeline.units
        est = poses.poses
    elif isinstance(poses, (str, Path)):
        est, units = load_poses(poses)
    else:
        est = dict(poses)
    gt = load_poses(ground_truth)[0] if isinstance(ground_truth, (str, Path)) else dict(ground_truth)
    return _evaluate(est, gt, [rotation_threshold_deg], [translation_threshold], scene_size=scene_size, units=units,
                     points=dict(points) if points is not None else None)
