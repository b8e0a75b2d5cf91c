"""The session model behind the desktop application: one scan folder, its pipeline and what the user does
with it, without Qt.

A :class:`Session` holds the loaded folder (with the files that could not be read), the
:class:`~engine.app.pipeline.Pipeline`, the selection (an edge and/or a scan), and an undo/redo history of the
user's edits (edges enabled or disabled, the reference scan, stage parameters, skipped stages). Every change
is announced to subscribers as ``fn(event, info)``; the GUI subscribes and redraws, tests subscribe and
assert, and a script can drive the same workflow with no display at all::

    >>> s = Session()
    >>> s.open_folder("assets/sample")                  # doctest: +SKIP
    >>> s.run_all().ok                                    # doctest: +SKIP
    True
    >>> worst = s.worst_edges(1)[0]                       # doctest: +SKIP
    >>> s.set_edge_enabled(worst.key, False)              # global stages become stale
    >>> s.run_all()                                       # re-optimises; pairwise is not re-run
    >>> s.undo()                                          # the edge is enabled again

Threads: the long operations (:meth:`Session.open_folder`, the ``run_*`` methods, :meth:`Session.export`)
block and are meant to be called from one worker thread; while one runs the session is *busy* and every
editing method raises :class:`SessionBusyError`. :meth:`Session.cancel` may be called from any thread.
Events are sent from the thread that made the change, so their payloads carry snapshots (immutable rows,
copied poses) that a subscriber on another thread can use without reading the live pipeline.

Events (``info`` keys in brackets):

* ``opened`` [folder, scans, unreadable, skipped], ``closed``
* ``busy`` [busy, kind]
* ``run_started`` [kind, stage], ``run_finished`` [outcome], ``progress`` [task, done, total, message]
* ``stage_status`` [stage, status, row]
* ``graph`` [rows, poses] (a new pose graph, after pairwise registration)
* ``edges`` [rows, keys, left_out] (edges enabled/disabled, residuals or weights updated)
* ``poses`` [poses]
* ``selection`` [edge, scan]
* ``reference`` [reference]
* ``config`` [config]
* ``history`` [can_undo, can_redo, undo_text, redo_text]
* ``export_finished`` [outcome]
* ``project`` [path, folder] (a project file was created, opened, saved under another name or closed: path None)
* ``saved`` [path, at] (the project file was written: every change is, at once)

Projects: :meth:`Session.new_project` records the open folder's work in a project file
(:mod:`engine.app.project`), :meth:`Session.open_project` restores one (scans in their poses, the pose graph, edge
and stage states, the undo history), :meth:`Session.save_project_as` copies it, :meth:`Session.close_project`
closes it. While a project is open, every change is written at once by the pipeline, and the undo history
*is* the project's edit history (``Pipeline.undo``/``redo``), so undo survives a restart. Without a project
the same edits are kept in memory (and go into the project when one is created).
"""

from __future__ import annotations

import hashlib
import logging
import os
import sqlite3
import threading
import time
import zlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from engine.core.config import PipelineConfig
from engine.core.errors import (
    Cancelled,
    ConfigError,
    DisconnectedGraphError,
    EdgeError,
    ProjectError,
    ScanReadError,
    StageError,
    WednesdayError,
)
from engine.core.graph import Edge, EdgeKey
from engine.core.progress import CallbackProgress, CancelToken
from engine.io.registry import FolderReadResult
from engine.stages.base import StageStatus

if TYPE_CHECKING:
    from engine.app.project import Project, ScanProblem

log = logging.getLogger(__name__)

#: the file name suffix of project files
PROJECT_SUFFIX = ".wedproj"

Listener = Callable[[str, dict[str, Any]], None]
ProgressCallback = Callable[[str, int, int | None, str], None]

#: the residual metrics recorded per stage on every edge (see ``PoseGraph.edge_consistency``)
RESIDUAL_METRICS: tuple[str, ...] = ("inlier_rmse", "rmse", "rotation_deg", "translation")


# ---------------------------------------------------------------------------------------------- errors
class SessionError(WednesdayError):
    """Base class of the errors the session raises itself."""

    hint = ""


class NoProjectError(SessionError):
    """An operation needs a loaded scan folder."""

    def __init__(self, what: str = "this"):
        self.hint = "Open a scan folder first (File > Open folder, or drop a folder on the window)."
        super().__init__(f"no scan folder is open: cannot do {what}")


class SessionBusyError(SessionError):
    """An edit was attempted while a run, a load or an export is in progress."""

    def __init__(self, what: str, busy_with: str):
        self.what = what
        self.busy_with = busy_with
        self.hint = "Wait for it to finish, or press Cancel (finished work is kept)."
        super().__init__(f"cannot {what} while {busy_with} is in progress")


class NotEnoughScansError(SessionError):
    """A folder holds fewer than two readable scans."""

    def __init__(self, folder: Path, found: int, result: FolderReadResult | None = None):
        self.folder = Path(folder)
        self.found = found
        self.result = result
        unreadable = len(result.errors) if result is not None else 0
        extra = f" ({unreadable} file(s) could not be read)" if unreadable else ""
        self.hint = (
            "Choose a folder with at least two overlapping scans (PLY, PCD, XYZ/TXT/CSV/PTS, LAS/LAZ, E57)"
            + (", or fix the unreadable files listed." if unreadable else ".")
        )
        super().__init__(f"{self.folder}: need at least two readable scans, found {found}{extra}")


class StageOrderError(SessionError):
    """A stage was asked to run before the stages it depends on have results."""

    def __init__(self, stage: str, missing: Sequence[str]):
        self.stage = stage
        self.missing = list(missing)
        self.hint = f"Run from {self.missing[0]!r} instead (Run from here on that stage), or Run all."
        super().__init__(f"stage {stage!r} needs the results of {', '.join(self.missing)} first")


class ExportUnavailableError(SessionError):
    """The exporters (``engine.export``) are not part of this installation."""

    def __init__(self, reason: str):
        self.reason = reason
        self.hint = (
            "Point cloud export needs the engine.export module; update Wednesday. The poses and the analysis "
            "files (poses.json, graph.json, summary.json) can still be written."
        )
        super().__init__(f"point cloud export is not available: {reason}")


class ScansMovedError(ProjectError):
    """A project's scan files moved or changed since they were added (found by size and content hash).

    ``problems``: one :class:`engine.app.project.ScanProblem` per scan (name, path, ``missing``/``changed``);
    ``folder``: where the project expected them. :meth:`Session.relocate_project` with the folder that now
    holds them retries (the scans are recognised by their content)."""

    def __init__(self, path: str | Path, problems: Sequence[ScanProblem], folder: Path | None = None):
        self.problems = list(problems)
        self.folder = folder
        missing = sum(p.problem == "missing" for p in self.problems)
        changed = len(self.problems) - missing
        parts = [f"{missing} missing" if missing else "", f"{changed} changed" if changed else ""]
        super().__init__(path, f"scan files moved or changed ({', '.join(x for x in parts if x)}): "
                         + ", ".join(f"{p.name} ({p.problem})" for p in self.problems[:8])
                         + (f" and {len(self.problems) - 8} more" if len(self.problems) > 8 else ""))
        self.hint = (
            "Relocate the scans: choose the folder that now holds them (File > Relocate Scans…, or `wednesday "
            f"resume {self.path} --relocate FOLDER`); they are recognised by their content. A changed file has to be "
            "put back as it was."
        )


class NoProjectFileError(SessionError):
    """An operation needs an open project file (not just a scan folder)."""

    def __init__(self, what: str = "this"):
        self.hint = "Create one with File > New Project…, or open one with File > Open Project…."
        super().__init__(f"no project file is open: cannot {what}")


def looks_like_project(path: str | Path) -> bool:
    """Whether ``path`` is a project file (its suffix, or an SQLite file) rather than a scan."""
    path = Path(path)
    if path.suffix.lower() == PROJECT_SUFFIX:
        return True
    try:
        with open(path, "rb") as fh:
            return path.is_file() and fh.read(16) == b"SQLite format 3\x00"
    except OSError:
        return False


# ------------------------------------------------------------------------------------------- edits
@dataclass(frozen=True)
class EditRecord:
    """One user edit as it is recorded (in the project, or in memory without one); see
    ``engine.app.pipeline.EDIT_KINDS`` for the kinds and their payloads."""

    kind: str
    payload: dict[str, Any]

    @property
    def text(self) -> str:
        return edit_text(self.kind, self.payload)

    @property
    def edge_keys(self) -> list[EdgeKey]:
        if self.kind in ("edge_enabled", "edge_by_hand"):
            return [(self.payload["source"], self.payload["target"])]
        if self.kind == "edges_enabled":
            return [(e["source"], e["target"]) for e in self.payload["edges"]]
        return []


def stage_title(stage: str) -> str:
    """A stage as people read it: ``translation_reestimation`` -> "translation re-estimation"."""
    return STAGE_TITLES.get(stage, stage.replace("_", " "))


STAGE_TITLES = {"pairwise": "pairwise registration", "translation_reestimation": "translation re-estimation"}


def edit_text(kind: str, payload: dict[str, Any]) -> str:
    """How an edit is named in the Undo/Redo menu."""
    if payload.get("text"):
        return str(payload["text"])
    verb = "Enable" if payload.get("enabled") else "Disable"
    if kind == "edge_enabled":
        return f"{verb} edge {payload['source']} – {payload['target']}"
    if kind == "edges_enabled":
        return f"{verb} {len(payload['edges'])} edges"
    if kind == "reference":
        return f"Reference scan {payload.get('after', {}).get('reference_scan') or '(first scan)'}"
    if kind == "stage_skipped":
        return f"{'Skip' if payload.get('skipped') else 'Unskip'} {stage_title(str(payload.get('stage')))}"
    if kind == "edge_by_hand":
        pair = f"{payload['source']} – {payload['target']}"
        return f"Align {pair} by hand" if payload.get("after") else f"Give {pair} its pairwise result back"
    if kind == "policy":
        return "Change the disconnected-graph policy"
    return f"Change {', '.join(payload.get('after', {})) or kind}"


# ------------------------------------------------------------------------------------------- snapshots
@dataclass(frozen=True)
class EdgeRow:
    """One edge of the pose graph as the user sees it (a snapshot: safe to keep and pass across threads)."""

    source: str
    target: str
    method: str
    accepted: bool
    enabled: bool
    reason: str
    weight: float
    correspondences: int
    metrics: dict[str, Any]
    #: {stage: {metric: value}}, in pipeline stage order
    residuals: dict[str, dict[str, float]]
    #: disabled by an automatic global check (e.g. it contradicts the verified spanning tree)
    auto_disabled: bool = False
    #: why it is disabled (by the user, or the automatic check's finding)
    disabled_reason: str = ""
    #: the user decided this edge's state (automatic checks leave it alone)
    user_set: bool = False
    #: its scans that are not in the alignment (left out by the user, or not connected): the edge is unused
    left_out_ends: tuple[str, ...] = ()
    #: held out of the global stages to check their result (config ``check_links``)
    check_link: bool = False

    @property
    def by_hand(self) -> bool:
        """The edge is the user's hand alignment of the pair (``engine.matching.manual``)."""
        return self.method.startswith("hand-")

    @property
    def key(self) -> EdgeKey:
        return (self.source, self.target)

    @property
    def used(self) -> bool:
        """Enabled, not a check link, with both scans in the alignment: the global stages use it."""
        return self.enabled and not self.left_out_ends and not self.check_link

    @property
    def state(self) -> str:
        """``enabled``, ``unused`` (enabled, but a scan of it is left out of the alignment), ``disabled`` (by
        the user), ``auto-disabled`` (by a global consistency check) or ``rejected`` (by pairwise
        verification)."""
        if self.enabled:
            return "unused" if self.left_out_ends else ("check-link" if self.check_link else "enabled")
        if not self.accepted:
            return "rejected"
        return "auto-disabled" if self.auto_disabled else "disabled"

    @property
    def why(self) -> str:
        """The reason behind the state (verification's reason for a rejected edge; for a rejected pair the
        user enabled, that it overrides the verification)."""
        if self.enabled and self.left_out_ends:
            return f"unused: {' and '.join(self.left_out_ends)} left out of the alignment"
        if self.enabled and self.check_link:
            return "check link: held out of the global stages, its residuals check their result"
        if not self.accepted:
            return f"override: verification rejected it ({self.reason})" if self.enabled else self.reason
        return self.disabled_reason if not self.enabled else ""

    def metric(self, name: str) -> float | None:
        v = self.metrics.get(name)
        return float(v) if isinstance(v, int | float | np.number) and np.isfinite(v) else None

    @property
    def overlap(self) -> float | None:
        return self.metric("overlap")

    @property
    def inliers(self) -> int | None:
        v = self.metric("inlier_count")
        return int(v) if v is not None else None

    @property
    def fit_rmse(self) -> float | None:
        """RMSE of the edge's own inliers under its own transform (the pairwise fit)."""
        return self.metric("inlier_rmse")

    @property
    def latest_stage(self) -> str | None:
        """The last stage that recorded this edge's consistency with the global poses."""
        return next(reversed(self.residuals), None) if self.residuals else None

    def residual(self, metric: str = "inlier_rmse", stage: str | None = None) -> float | None:
        """The edge's consistency with the global poses after ``stage`` (default: the latest stage)."""
        stage = stage or self.latest_stage
        if stage is None:
            return None
        r = self.residuals.get(stage, {})
        v = r.get(metric)
        if v is None and metric == "inlier_rmse":
            v = r.get("rmse")
        return float(v) if v is not None and np.isfinite(v) else None

    @property
    def global_rmse(self) -> float | None:
        """RMSE of the edge's inlier correspondences under the current global poses."""
        return self.residual("inlier_rmse")


@dataclass(frozen=True)
class StageRow:
    name: str
    status: StageStatus
    seconds: float | None
    summary: dict[str, Any]
    error: str | None
    hint: str
    skipped: bool


@dataclass(frozen=True)
class ScanRow:
    name: str
    index: int
    num_points: int
    source_path: Path
    included: bool
    is_reference: bool
    has_colors: bool
    has_intensity: bool
    units: str
    #: the user left it out of the alignment (``excluded_scans``); ``included`` is then False too
    excluded: bool = False
    #: its pose uncertainty after a finished run (:meth:`engine.app.pipeline.Pipeline.pose_uncertainty`), or None
    uncertainty: Any = None


@dataclass(frozen=True)
class GlobalNumbers:
    """The numbers in the status bar: how good the alignment is and how the graph stands."""

    mean_rmse: float | None
    max_rmse: float | None
    #: the stage the RMSE numbers come from (``pairwise`` means the edges' own fit: no global poses yet)
    rmse_stage: str | None
    enabled_edges: int
    accepted_edges: int
    candidate_edges: int
    components: int
    left_out: tuple[str, ...]
    reference: str | None
    final_stage: str | None
    stale_stages: tuple[str, ...]
    units: str

    @property
    def connected(self) -> bool:
        return self.components <= 1


@dataclass
class RunOutcome:
    """What a run did. ``error`` is the engine error that stopped it (the session never raises those)."""

    kind: str
    requested: str | None
    stages_run: list[str] = field(default_factory=list)
    cancelled: bool = False
    error: WednesdayError | None = None
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.cancelled and self.error is None

    def raise_for_error(self) -> None:
        if self.error is not None:
            raise self.error
        if self.cancelled:
            raise Cancelled(self.kind)


@dataclass(frozen=True)
class ExportOptions:
    """What to export. ``formats``: point cloud formats for :func:`engine.export.export_alignment`."""

    out_dir: Path
    formats: tuple[str, ...] = ("ply", "e57")
    merged: bool = True
    per_scan: bool = False
    voxel: float | None = None
    pose_tables: bool = True
    analysis_files: bool = True
    #: a georeference file (``engine.app.georef``, `wednesday georef`): clouds and pose tables (poses.json,
    #: poses.csv) in the site frame; graph.json, summary.json and the stage files stay in the alignment's
    #: frame. ``None``: the alignment's frame
    georef: Path | None = None


@dataclass
class ExportOutcome:
    paths: list[Path] = field(default_factory=list)
    cancelled: bool = False
    error: WednesdayError | None = None
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.cancelled and self.error is None


@dataclass(frozen=True)
class DisplayCloud:
    """A decimated copy of a scan for display, in the scan's own frame."""

    name: str
    points: np.ndarray  # (n, 3) float32
    colors: np.ndarray | None  # (n, 3) uint8
    intensity: np.ndarray | None  # (n,) float32
    total_points: int


@dataclass(frozen=True)
class EdgeOverlay:
    """The two scans of an edge in the target's frame, under the edge's own transform or the global poses,
    with each point's distance to the nearest point of the other scan (NaN beyond ``cap``)."""

    key: EdgeKey
    frame: str  # "edge" or "global"
    source_points: np.ndarray  # (n, 3) in the target frame
    target_points: np.ndarray  # (m, 3)
    source_distances: np.ndarray  # (n,)
    target_distances: np.ndarray  # (m,)
    cap: float
    target_from_source: np.ndarray

    @property
    def overlap_rmse(self) -> float | None:
        d = np.concatenate([self.source_distances, self.target_distances])
        d = d[np.isfinite(d)]
        return float(np.sqrt(np.mean(d**2))) if len(d) else None

    @property
    def overlap_median(self) -> float | None:
        d = np.concatenate([self.source_distances, self.target_distances])
        d = d[np.isfinite(d)]
        return float(np.median(d)) if len(d) else None


# ------------------------------------------------------------------------------------------- exports
_EXPORT_API = ("ExportRequest", "check_finished", "export_alignment", "previous_export", "write_pose_tables")


def _write_error(exc: OSError, where: str | Path) -> WednesdayError:
    """A file system error while writing results or an export, as the ``ExportError`` naming the file."""
    from engine.core.errors import ExportError

    return ExportError(getattr(exc, "filename", None) or where, exc.strerror or str(exc))


def _export_module() -> Any:
    """``engine.export``, imported on first use; ``ExportUnavailableError`` when it (or a part of its API)
    is missing from this installation."""
    try:
        import engine.export as mod
    except ImportError as exc:
        raise ExportUnavailableError(str(exc)) from exc
    missing = [n for n in _EXPORT_API if not hasattr(mod, n)]
    if missing:
        raise ExportUnavailableError(f"engine.export has no {', '.join(missing)}")
    return mod


def export_available() -> tuple[bool, str]:
    """Whether the exporters can be used, and if not, why."""
    try:
        _export_module()
    except ExportUnavailableError as exc:
        return False, exc.reason
    return True, ""


def default_cache_dir(folder: Path) -> Path:
    """Where the session keeps the working copies and the pairwise cache of a folder (one per folder, so
    re-opening a folder reuses its pair results). ``WEDNESDAY_CACHE_DIR`` overrides the root."""
    root = os.environ.get("WEDNESDAY_CACHE_DIR")
    if root:
        base = Path(root)
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        base = (Path(xdg) if xdg else Path.home() / ".cache") / "wednesday"
    digest = hashlib.sha1(str(Path(folder).resolve()).encode()).hexdigest()[:16]
    return base / "sessions" / f"{Path(folder).name}-{digest}"


def _check_new_project_path(path: Path, overwrite: bool) -> None:
    """``ProjectError`` (with a hint) when a file is at ``path`` and the user did not say to replace it. The
    replacing itself happens under the path's lock (``Project.create`` / ``Project.save_as``), so a project
    another program has open is never replaced."""
    if path.exists() and not overwrite:
        err = ProjectError(path, "already exists")
        err.hint = "Choose another file name, or open that project (File > Open Project…)."
        raise err


def edge_row_of(e: Edge, stage_order: Sequence[str], graph: Any = None) -> EdgeRow:
    """The :class:`EdgeRow` of an edge (residuals in ``stage_order``; ``graph`` tells which of its scans are
    outside the alignment)."""
    res = {s: dict(e.residuals[s]) for s in stage_order if s in e.residuals}
    res.update({s: dict(r) for s, r in e.residuals.items() if s not in res})
    return EdgeRow(
        source=e.source, target=e.target, method=e.method, accepted=e.accepted, enabled=e.enabled,
        reason=e.reason, weight=float(e.weight), correspondences=e.num_correspondences,
        metrics=dict(e.metrics), residuals=res, auto_disabled=bool(getattr(e, "auto_disabled", False)),
        disabled_reason=str(getattr(e, "disabled_reason", "") or ""), user_set=bool(getattr(e, "user_set", False)),
        left_out_ends=tuple(n for n in e.key if graph is not None and not graph.nodes[n].included),
        check_link=bool(getattr(e, "check_link", False) or e.metrics.get("check_link", False)),
    )


# ------------------------------------------------------------------------------------------- session
class Session:
    """One scan folder being aligned and inspected. See the module docstring."""

    def __init__(
        self,
        config: PipelineConfig | None = None,
        cache_dir: Path | Callable[[Path], Path] | None = None,
        scan_memory: int | None = None,
        preload_display: bool = True,
    ):
        """``config``: the configuration new folders start with (default: the engine defaults).
        ``cache_dir``: a folder, or ``folder -> folder``, for the pipeline's work files
        (default :func:`default_cache_dir`). ``scan_memory``: bytes of full-resolution scans held in memory
        (default :func:`engine.io.scan_source.default_budget`); the others keep a preview for display and are
        read again from their files to prepare or export them. ``preload_display``: opening a project
        makes every scan displayable at once (from the previews in the work folder, else read from the
        files), as a viewer needs; without it a scan is read when first shown."""
        self.base_config = config or PipelineConfig.model_validate({})
        self.preload_display = preload_display
        self._cache_dir = cache_dir
        self.scan_memory = scan_memory
        self.folder: Path | None = None
        self.read_result: FolderReadResult | None = None
        self.pipeline: Any = None  # engine.app.pipeline.Pipeline (imported lazily: it pulls in open3d)
        self.selected_edge: EdgeKey | None = None
        self.selected_scan: str | None = None
        #: the edges of the loop the user selected (highlighted in the views), or None
        self.selected_loop: tuple[EdgeKey, ...] | None = None
        self._listeners: list[Listener] = []
        #: the open project file (None: the work lives in memory only)
        self.project: Project | None = None
        #: when the project file was last written (``time.time()``), None without a project
        self.saved_at: float | None = None
        #: a project that could not be opened because its scans moved (relocate_project retries it)
        self.pending_relocation: ScansMovedError | None = None
        #: the georeference file saved for these scans in this session (the project remembers it too)
        self._georef_file: Path | None = None
        # in-memory history (no project): applied edits, and the undone ones (next redo last)
        self._undo: list[EditRecord] = []
        self._redo: list[EditRecord] = []
        self._history_cache: tuple[list[EditRecord], list[EditRecord]] | None = None
        self._history_lock = threading.Lock()
        self._lock = threading.Lock()
        self._busy: str | None = None
        self._token: CancelToken | None = None
        self._stages_running: list[str] = []
        self._display_cache: dict[tuple[str, int], DisplayCloud] = {}
        self._tree_cache: dict[tuple[str, int], Any] = {}
        self._pose_version = 0
        self._residual_cache: tuple[tuple[int, int, float], dict[str, np.ndarray]] | None = None
        self._scale_estimate: float | None = None

    # ------------------------------------------------------------------------------------------- events
    def subscribe(self, fn: Listener) -> None:
        self._listeners.append(fn)

    def unsubscribe(self, fn: Listener) -> None:
        self._listeners = [f for f in self._listeners if f is not fn]

    def _emit(self, event: str, **info: Any) -> None:
        for fn in list(self._listeners):
            try:
                fn(event, info)
            except Exception:  # a broken subscriber must not break the model
                log.exception("session listener failed on %r", event)

    # ----------------------------------------------------------------------------------------- state
    @property
    def has_project(self) -> bool:
        return self.pipeline is not None

    @property
    def busy(self) -> bool:
        return self._busy is not None

    @property
    def busy_with(self) -> str | None:
        return self._busy

    def _require(self, what: str) -> Any:
        if self.pipeline is None:
            raise NoProjectError(what)
        return self.pipeline

    def _require_idle(self, what: str) -> Any:
        if self._busy is not None:
            raise SessionBusyError(what, self._busy)
        return self._require(what)

    @contextmanager
    def _claim(self, kind: str) -> Iterator[None]:
        with self._lock:
            if self._busy is not None:
                raise SessionBusyError(kind, self._busy)
            self._busy = kind
        self._emit("busy", busy=True, kind=kind)
        try:
            yield
        finally:
            with self._lock:
                self._busy = None
            self._emit("busy", busy=False, kind=kind)

    @property
    def config(self) -> PipelineConfig:
        return self.pipeline.config if self.pipeline is not None else self.base_config

    @property
    def stages(self) -> list[str]:
        return list(self.pipeline.stages) if self.pipeline is not None else list(self.base_config.stages)

    @property
    def scan_names(self) -> list[str]:
        return list(self.pipeline.info) if self.pipeline is not None else []

    @property
    def unreadable(self) -> list[WednesdayError]:
        """The files of the folder that could not be read (``ScanReadError`` with ``path``, ``reason``)."""
        return list(self.read_result.errors) if self.read_result is not None else []

    @property
    def units(self) -> str:
        return "m" if self.pipeline is None else self.pipeline.units

    # --------------------------------------------------------------------------------------- loading
    def open_folder(
        self, folder: str | Path, config: PipelineConfig | None = None, recursive: bool = False,
        progress: ProgressCallback | None = None,
    ) -> FolderReadResult:
        """Read every scan of ``folder`` and set up a new pipeline (the previous one is dropped).

        Files that cannot be read are kept in :attr:`unreadable` and the others load; fewer than two
        readable scans raise :class:`NotEnoughScansError`, a path that is not a folder ``ScanReadError``.
        Reading reports progress per file and stops at :meth:`cancel` (``Cancelled``; the session keeps
        what it had open).
        """
        from engine.app.pipeline import Pipeline
        from engine.io import read_folder
        from engine.io.scan_source import ScanSet

        folder = Path(folder)
        with self._claim("loading"):
            t0 = time.perf_counter()
            cfg = config or self.base_config
            token = CancelToken()
            self._token = token
            pr = CallbackProgress(self._progress_callback(progress), token=token)
            scans = ScanSet.start(cfg.seed, self.scan_memory)
            try:
                result = read_folder(folder, recursive=recursive, into=scans, progress=pr)
            finally:
                self._token = None
            names = result.names
            if len(names) < 2:
                raise NotEnoughScansError(folder, len(names), result)
            scans.log_summary(str(folder))
            work = self._work_dir_for(folder)
            pipeline = Pipeline(scans, cfg, work_dir=work)
            pipeline.unread_files = [{"file": str(e.path), "reason": e.reason} for e in result.errors]
            self._drop_pipeline()
            self._install(pipeline, folder, result)
            log.info(
                "opened %s: %d scans, %d unreadable, %d other files (%.2f s); work files in %s",
                folder, len(names), len(result.errors), len(result.skipped), time.perf_counter() - t0, work,
            )
        self._emit(
            "opened", folder=folder, scans=names, unreadable=list(result.errors),
            skipped=list(result.skipped),
        )
        self._emit_project()
        self._emit_history()
        return result

    def _install(self, pipeline: Any, folder: Path, result: FolderReadResult | None,
                 project: Project | None = None) -> None:
        self.folder, self.read_result, self.pipeline, self.project = folder, result, pipeline, project
        self.pending_relocation = None
        self._georef_file = None
        self.saved_at = time.time() if project is not None else None
        pipeline.subscribe(self._on_pipeline_event)
        pipeline.graph.subscribe(self._on_graph_event)

    def _work_dir_for(self, folder: Path) -> Path:
        if self._cache_dir is None:
            return default_cache_dir(folder)
        if callable(self._cache_dir):
            return Path(self._cache_dir(folder))
        digest = hashlib.sha1(str(folder.resolve()).encode()).hexdigest()[:16]
        return Path(self._cache_dir) / f"{folder.name}-{digest}"

    def _drop_pipeline(self) -> None:
        if self.pipeline is not None:
            self.pipeline.graph.unsubscribe(self._on_graph_event)
            self.pipeline.project = None
        if self.project is not None:
            log.info("closing project %s", self.project.path)
            self.project.close()
        self.project = None
        self.saved_at = None
        self.pipeline = None
        self.folder = None
        self.read_result = None
        self.selected_edge = self.selected_scan = None
        self.selected_loop = None
        self._undo.clear()
        self._redo.clear()
        self._history_cache = None
        self._display_cache.clear()
        self._tree_cache.clear()
        self._residual_cache = None
        self._scale_estimate = None
        self._pose_version += 1

    def close(self) -> None:
        """Drop the loaded folder (and close its project file: everything in it is saved already)."""
        if self._busy is not None:
            raise SessionBusyError("close the folder", self._busy)
        if self.pipeline is None:
            return
        had_project = self.project is not None
        self._drop_pipeline()
        self._emit("closed")
        if had_project:
            self._emit_project()
        self._emit_history()

    # ------------------------------------------------------------------------------------ projects
    @property
    def notices(self) -> list[str]:
        """Notes on the scans of the open folder (``Pipeline.notices``: likely copies, points dropped)."""
        return list(self.pipeline.notices) if self.pipeline is not None else []

    def quality(self) -> dict[str, Any]:
        """Pose uncertainty, loops and the tolerance checks of the alignment (:mod:`engine.app.quality`)."""
        from engine.app.quality import quality_document

        if self.pipeline is None:
            return {"checked": False, "passed": None, "failures": [], "text": "no folder open"}
        return quality_document(self.pipeline)

    def scanner_positions(self) -> dict[str, np.ndarray]:
        """Scan-frame sensor positions of the setups whose files or config give them
        (:meth:`engine.app.pipeline.Pipeline.scanner_positions`); empty without a folder."""
        return {} if self.pipeline is None else self.pipeline.scanner_positions()

    def loops(self) -> list[Any]:
        """The loops of a cycle basis of the used edges with their misclosures, worst first
        (:meth:`engine.app.pipeline.Pipeline.loops`); empty until the alignment has finished."""
        if self.pipeline is None or self.pipeline.unfinished() is not None:
            return []
        return list(self.pipeline.loops())

    def flagged_joins(self) -> list[Any]:
        """The joins of the alignment that nothing but their own edges supports (:mod:`engine.app.joins`),
        worst first; empty when there are none or they cannot be checked."""
        if self.pipeline is None:
            return []
        from engine.app.joins import flagged_worst_first

        return flagged_worst_first(self.pipeline.check_joins() or [])

    @property
    def unsaved_work(self) -> bool:
        """Whether closing the open folder would lose work: it is in no project file, and a stage has run or
        an edit was made (the pair results stay in the cache, but the stages' results and the edits go)."""
        p = self.pipeline
        if p is None or self.project is not None:
            return False
        return bool(self.history) or any(
            st in (StageStatus.DONE, StageStatus.STALE, StageStatus.FAILED) for st in p.status.values())

    @property
    def project_file(self) -> Path | None:
        """The open project file (None: no project; the work is in memory only)."""
        return self.project.path if self.project is not None else None

    def _emit_project(self) -> None:
        self._emit("project", path=self.project_file, folder=self.folder)
        if self.project is not None:
            self._mark_saved()

    def _mark_saved(self) -> None:
        """Every change is written to the project at once: announce it (the GUI shows "saved" and the time)."""
        if self.project is None:
            return
        self.saved_at = time.time()
        self._emit("saved", path=self.project.path, at=self.saved_at)

    def new_project(self, path: str | Path, overwrite: bool = False) -> Path:
        """Record the open folder's work in a new project file and keep it up to date from now on.

        Everything is written: the scans (with their hashes), the config, the pose graph with the edge
        states, the stages that are done with their results, the registered pairs (copied from the work
        folder's pair cache, so opening the project registers nothing again) and the edits made so far (their
        undo/redo history carries over). With a project already open this is :meth:`save_project_as`.
        ``ProjectError`` when ``path`` exists and not ``overwrite``.
        """
        from engine.app.project import new_project

        p = self._require_idle("create a project")
        if self.project is not None:
            return self.save_project_as(path, overwrite=overwrite)
        assert self.folder is not None
        path = Path(path)
        with self._claim("creating the project"):
            t0 = time.perf_counter()
            _check_new_project_path(path, overwrite)
            try:
                project = new_project(path, p, self.folder, overwrite=overwrite)
            except (sqlite3.Error, OSError) as exc:
                raise ProjectError(path, f"cannot create the project file: {exc}") from None
            try:
                pairs, missing = self._write_state(project)
                # the in-memory history goes into the project: applied edits, then the undone ones (undone again)
                undone = list(reversed(self._redo))
                for rec in self._undo + undone:
                    project.push_edit(rec.kind, rec.payload)
                for _ in undone:
                    project.undo_edit()
            except BaseException:
                p.project = None
                project.close()
                raise
            self.project = project
            if self._georef_file is not None:
                project.set_meta("georef_file", str(self._georef_file))
            self._undo.clear()
            self._redo.clear()
            log.info("new project %s for %s: %d stage results, %d pair results%s (%.2f s)", path, self.folder,
                     sum(1 for st in p.status.values() if st == StageStatus.DONE), pairs,
                     f", {missing} pairs not in the cache (registered again when needed)" if missing else "",
                     time.perf_counter() - t0)
        self._emit_project()
        self._emit_history()
        return path

    def _write_state(self, project: Project) -> tuple[int, int]:
        """Write what ``attach_project`` does not: the registered pairs and the finished stages' results.
        Returns (pairs written, pairs missing from the pair cache)."""
        from engine.matching.cache import PairCache
        from engine.stages.pairwise import PairwiseInputs, pair_key

        p = self.pipeline
        written = missing = 0
        pw = p.results.get("pairwise")
        if pw is not None and p.resolution is not None and p.status["pairwise"] == StageStatus.DONE:
            cfg = p.config.pairwise
            # the same keys and cache folder as Pipeline._run_pairwise uses
            inputs = PairwiseInputs(scans=p.working, pairs=[], resolution=p.resolution,
                                    fingerprints={n: i.fingerprint for n, i in p.info.items()}, seed=p.config.seed)
            cache = PairCache(p.work_dir / "cache" / "pairwise") if cfg.cache else None
            for r in getattr(pw, "results", []):
                key = pair_key(inputs, cfg, r.source, r.target)
                hit = cache.get(key) if cache is not None else None
                if hit is None:
                    missing += 1
                    continue
                project.put(key, hit)
                written += 1
        for stage in p.stages:
            st = p.status[stage]
            if st in (StageStatus.DONE, StageStatus.STALE) and stage in p.results:
                # a stale stage's result too: an undone edit can make it current again (Pipeline.ran_with)
                project.save_stage(stage, st.value, p.results[stage], None, p.graph)
            elif st == StageStatus.FAILED:
                err = p.errors.get(stage)
                project.save_stage(stage, "failed", None, str(err) if err else None, p.graph)
        return written, missing

    def open_project(self, path: str | Path, progress: ProgressCallback | None = None, *,
                     read_only: bool = False) -> Path:
        """Open a project file and restore its work: the scans (read again and prepared: seconds to
        minutes, with progress and :meth:`cancel`) in their poses, the pose graph with the edge states, the
        stage states and results, the config and the undo history. Nothing is registered again.

        Raises :class:`ScansMovedError` (a ``ProjectError``, with ``problems``) when scan files moved or
        changed: :meth:`relocate_project` retries; ``ProjectError`` for a file that is not a project or is
        damaged; ``ProjectLockedError`` when another running Wednesday has it open. On any error the session
        keeps what it had open. ``read_only`` works on a snapshot of the file in memory, without its lock (the
        command-line edge listing, while a GUI may have it open): nothing done in the session reaches the file."""
        return self._open_project(Path(path), None, progress, read_only=read_only)

    def relocate_project(self, folder: str | Path, progress: ProgressCallback | None = None) -> Path:
        """The scans of the project (the one that could not be opened because they moved, or the open one)
        are now in ``folder``: point the project at it (scans recognised by their content) and open it.
        :class:`ScansMovedError` names the scans still not found."""
        if self.pending_relocation is not None:
            path = self.pending_relocation.path
        elif self.project is not None:
            path = self.project.path
        else:
            raise NoProjectFileError("relocate scans")
        return self._open_project(path, Path(folder), progress)

    def _open_project(self, path: Path, relocate: Path | None, progress: ProgressCallback | None,
                      read_only: bool = False) -> Path:
        from engine.app.project import Project, ScanProblem, load_pipeline

        with self._claim("opening the project"):
            token = CancelToken()
            self._token = token
            pr = CallbackProgress(self._progress_callback(progress), token=token)
            t0 = time.perf_counter()
            project = Project.open(path, read_only=read_only)
            try:
                if relocate is not None:
                    records = project.scans()
                    if not any((relocate / r.rel_path).is_file() for r in records):
                        # none of them there: nothing is changed (the project keeps its folder)
                        err = ScansMovedError(
                            path, [ScanProblem(r.name, relocate / r.rel_path, "missing") for r in records], relocate
                        )
                        if self.pending_relocation is not None:
                            self.pending_relocation = err
                        raise err
                    pr.start("relocating scans", None)
                    left = project.relocate(relocate)
                    log.info("project %s: scans relocated to %s (%d not found there)", path, relocate, len(left))
                folder = project.scan_folder or path.parent
                pr.start("reading scans", None)
                try:
                    # the project's own work folder where it still is, else this session's for the folder
                    work = project.work_folder() or self._work_dir_for(folder)
                    pipeline = load_pipeline(project, work_dir=work, progress=pr, scan_memory=self.scan_memory)
                except ProjectError as exc:
                    problems = getattr(exc, "problems", None)
                    if not problems:
                        raise
                    err = ScansMovedError(path, problems, folder)
                    self.pending_relocation = err
                    raise err from None
                for stage, (status, _result, error) in project.stage_records().items():
                    if status == "failed" and error and stage in pipeline.status:
                        pipeline.errors[stage] = StageError(stage, error)
                if self.preload_display:
                    pipeline.load_previews(pr)
            except BaseException:
                project.close()
                raise
            finally:
                self._token = None
            self.pending_relocation = None
            self._drop_pipeline()
            self._install(pipeline, folder, None, project)
            log.info("opened project %s: %d scans from %s, stages done: %s (%.2f s)", path, len(pipeline.info),
                     folder, ", ".join(s for s in pipeline.stages if pipeline.status[s] == StageStatus.DONE)
                     or "none", time.perf_counter() - t0)
        self._emit("opened", folder=folder, scans=list(pipeline.info), unreadable=[], skipped=[], project=path)
        self._emit_project()
        self._emit_history()
        return path

    def save_project_as(self, path: str | Path, overwrite: bool = False) -> Path:
        """Copy the project to ``path`` and go on there (the old file stays as it was). Without a project,
        this is :meth:`new_project`. ``ProjectError`` when ``path`` exists and not ``overwrite``."""
        p = self._require_idle("save the project")
        if self.project is None:
            return self.new_project(path, overwrite=overwrite)
        path = Path(path)
        if path.resolve() == self.project.path.resolve():
            self._mark_saved()  # every change is saved already
            return path
        with self._claim("saving the project"):
            _check_new_project_path(path, overwrite)
            try:
                new = self.project.save_as(path)
            except (sqlite3.Error, OSError) as exc:
                raise ProjectError(path, f"cannot write the copy: {exc}") from None
            old, self.project = self.project, new
            p.attach_project(new, write_all=False)
            old.close()
            log.info("project saved as %s (was %s)", path, old.path)
        self._emit_project()
        self._emit_history()
        return path

    def close_project(self) -> None:
        """Close the project and its folder (nothing to save: every change was written when it was made)."""
        self.pending_relocation = None
        self.close()

    # ----------------------------------------------------------------------------- engine -> session
    def _on_pipeline_event(self, event: str, info: dict[str, Any]) -> None:
        if event == "edit":
            self._on_edit_recorded(info["kind"], info["payload"])
        elif event == "stage_status":
            stage = info["stage"]
            if info["status"] == StageStatus.RUNNING and stage not in self._stages_running:
                self._stages_running.append(stage)
            self._emit("stage_status", stage=stage, status=info["status"], row=self.stage_row(stage))
            if info["status"] != StageStatus.RUNNING:  # the pipeline wrote it to the project
                self._mark_saved()
        elif event == "graph":
            graph = self.pipeline.graph
            graph.unsubscribe(self._on_graph_event)  # the pipeline hands its listeners to the new graph
            graph.subscribe(self._on_graph_event)
            if self.selected_edge is not None and not graph.has_edge(*self.selected_edge):
                self.selected_edge = None
                self._emit("selection", edge=None, scan=self.selected_scan)
            if self.selected_loop is not None and not all(graph.has_edge(*k) for k in self.selected_loop):
                self.selected_loop = None
                self._emit("selection", edge=self.selected_edge, scan=self.selected_scan, loop=None)
            self._pose_changed()
            self._emit("graph", rows=self.edge_rows(), poses=self.poses())
        elif event == "edges" and self._busy is not None:
            # edges changed by a stage (e.g. disabled by the consistency check); the user's own edits are
            # announced by the edit itself
            self._emit_edges(info.get("keys"))

    def _on_graph_event(self, event: str, info: dict[str, Any]) -> None:
        if event == "node_pose":
            self._pose_changed()
            self._emit("poses", poses=self.poses())
        elif event == "edges_changed":  # residuals recorded
            self._emit_edges(None)

    def _emit_edges(self, keys: Iterable[EdgeKey] | None) -> None:
        self._emit("edges", rows=self.edge_rows(), keys=list(keys) if keys else None,
                   left_out=list(self.pipeline.left_out) if self.pipeline is not None else [])

    def _pose_changed(self) -> None:
        self._pose_version += 1
        self._residual_cache = None

    # ------------------------------------------------------------------------------------ snapshots
    def poses(self) -> dict[str, np.ndarray]:
        return self.pipeline.graph.poses() if self.pipeline is not None else {}

    def georeference(self, targets: str | Path, control: str | Path, *, mode: str = "rigid",
                     northing_first: bool = False, exclude: Any = ()) -> Any:
        """Fit the site frame to surveyed control points under the current poses (``engine.app.georef``): the
        targets file names scans of this session, the control file holds their site coordinates. Returns a
        :class:`~engine.app.georef.Georeference`; nothing in the session changes (``Georeference.write`` saves
        it for an export). ``GeorefError`` / ``InputFileError`` say what is wrong with the files."""
        from engine.app.georef import fit_georeference, read_control, read_targets

        p = self._require("georeference")
        # global poses exist once a stage after pairwise has a result; stale ones too (an edit since the run:
        # the poses are those of the last run, the ones an export writes)
        if not any(s in p.results for s in p.stages if s != "pairwise"):
            from engine.core.errors import GeorefError

            raise GeorefError("the scans have no global poses yet", hint="Run the alignment first (Run all).")
        return fit_georeference(
            read_targets(targets), read_control(control, northing_first), p.graph.poses(), mode=mode,  # type: ignore[arg-type]
            included={n: nd.included for n, nd in p.graph.nodes.items()}, exclude=exclude, units=self.units,
            targets_path=targets, control_path=control,
        )

    def remember_georeference(self, path: str | Path) -> None:
        """Offer the georeference file ``path`` (saved for these scans) to this session's exports; a project
        records it, so it is offered again when the project is reopened."""
        self._require("remember the georeference")
        self._georef_file = Path(path).expanduser().resolve()
        if self.project is not None:
            self.project.set_meta("georef_file", str(self._georef_file))
            self._mark_saved()

    def remembered_georeference(self) -> Path | None:
        """The georeference file to offer an export, if one exists on disk: the one saved in this session,
        else the one the project recorded, else ``NAME.georef.json`` beside the project (`wednesday georef`'s
        default). Only offered: an export applies it when asked, and refuses one fitted to other poses."""
        if self._georef_file is not None and self._georef_file.is_file():
            return self._georef_file
        return self.project.georeference_file() if self.project is not None else None

    def edge_rows(self) -> list[EdgeRow]:
        if self.pipeline is None:
            return []
        order = self.pipeline.stages
        graph = self.pipeline.graph
        return [edge_row_of(e, order, graph) for e in graph.edges]

    def edge_row(self, key: EdgeKey) -> EdgeRow:
        p = self._require("look at an edge")
        return edge_row_of(p.graph.edge(*key), p.stages, p.graph)

    def stage_row(self, stage: str) -> StageRow:
        p = self._require("look at a stage")
        res = p.results.get(stage)
        err = p.errors.get(stage)
        return StageRow(
            name=stage, status=p.status[stage], seconds=res.seconds if res is not None else None,
            summary=dict(res.summary) if res is not None else {}, error=str(err) if err is not None else None,
            hint=str(getattr(err, "hint", "") or "") if err is not None else "", skipped=stage in p.config.skip,
        )

    def stage_rows(self) -> list[StageRow]:
        return [self.stage_row(s) for s in self.stages] if self.pipeline is not None else []

    def scan_rows(self) -> list[ScanRow]:
        if self.pipeline is None:
            return []
        p = self.pipeline
        ref = self.reference
        unc = p.pose_uncertainty() or {}
        rows = []
        for i, (n, info) in enumerate(p.info.items()):
            rows.append(ScanRow(
                name=n, index=i, num_points=info.num_points, source_path=info.source_path,
                included=p.graph.nodes[n].included, is_reference=n == ref,
                has_colors=info.has_colors, has_intensity=info.has_intensity, units=info.units,
                excluded=n in p.graph.excluded, uncertainty=unc.get(n),
            ))
        return rows

    @property
    def reference(self) -> str | None:
        """The scan whose pose fixes the frame (the requested one if included, else the first included)."""
        if self.pipeline is None:
            return None
        from engine.stages.base import reference_name

        try:
            return reference_name(self.pipeline.graph, self.pipeline.config.reference_scan)
        except (ValueError, ConfigError):
            return None

    @property
    def voxel(self) -> float | None:
        """The registration voxel (known once scans are prepared)."""
        if self.pipeline is None or self.pipeline.resolution is None:
            return None
        return float(self.pipeline.resolution.voxel)

    def length_scale(self) -> float:
        """A length for colour scales and thresholds: the registration voxel, or before preparation the
        same automatic estimate (1/50 of the median scan extent)."""
        v = self.voxel
        if v is not None:
            return v
        if self._scale_estimate is None:
            from engine.matching.resolution import robust_extent

            p = self._require("estimate the scan size")
            ext = [robust_extent(self.display_cloud(n, 20000).points.astype(np.float64)) for n in p.info]
            self._scale_estimate = max(float(np.median(ext)) * p.config.resolution.extent_fraction, 1e-9)
        return self._scale_estimate

    def global_numbers(self) -> GlobalNumbers:
        if self.pipeline is None:
            return GlobalNumbers(None, None, None, 0, 0, 0, 0, (), None, None, (), "m")
        p = self.pipeline
        rows = self.edge_rows()
        used = [r for r in rows if r.used]
        stage = None
        for s in reversed(p.stages):
            if any(s in r.residuals for r in used):
                stage = s
                break
        if stage is not None:
            vals = [r.residual("inlier_rmse", stage) for r in used]
        else:
            vals = [r.fit_rmse for r in used]
            stage = "pairwise" if any(v is not None for v in vals) else None
        vals_f = [v for v in vals if v is not None]
        comps = p.graph.components()
        return GlobalNumbers(
            mean_rmse=float(np.mean(vals_f)) if vals_f else None,
            max_rmse=float(np.max(vals_f)) if vals_f else None,
            rmse_stage=stage,
            enabled_edges=len(used),
            accepted_edges=sum(r.accepted for r in rows),
            candidate_edges=len(rows),
            components=len(comps),
            left_out=tuple(p.left_out),
            reference=self.reference,
            final_stage=p.final_stage(),
            stale_stages=tuple(s for s in p.stages if p.status[s] == StageStatus.STALE),
            units=self.units,
        )

    def worst_edges(self, n: int = 5, metric: str = "inlier_rmse", enabled_only: bool = True) -> list[EdgeRow]:
        """The ``n`` edges that agree least with the global poses (largest ``metric`` at the latest stage that
        recorded residuals; before the global stages, the largest pairwise fit RMSE)."""
        rows = [r for r in self.edge_rows() if r.used or (r.accepted and not enabled_only and not r.left_out_ends)]

        def value(r: EdgeRow) -> float:
            v = r.residual(metric)
            if v is None and metric in ("inlier_rmse", "rmse"):
                v = r.fit_rmse
            return -np.inf if v is None else v

        rows.sort(key=value, reverse=True)
        return rows[:n]

    # -------------------------------------------------------------------------------------- history
    def _records(self) -> tuple[list[EditRecord], list[EditRecord]]:
        """(applied edits in order, undone edits with the next redo first): the project's edit history when a
        project is open (read once per change, in the thread that made it), else the in-memory one."""
        with self._history_lock:
            cached = self._history_cache
            if cached is None:
                if self.project is not None:
                    applied: list[EditRecord] = []
                    undone: list[EditRecord] = []
                    for _seq, _ts, kind, payload, was_undone in self.project.edits():
                        (undone if was_undone else applied).append(EditRecord(kind, payload))
                    cached = (applied, undone)
                else:
                    cached = (list(self._undo), list(reversed(self._redo)))
                self._history_cache = cached
            return cached

    @property
    def can_undo(self) -> bool:
        return self._busy is None and bool(self._records()[0])

    @property
    def can_redo(self) -> bool:
        return self._busy is None and bool(self._records()[1])

    @property
    def undo_text(self) -> str:
        applied = self._records()[0]
        return applied[-1].text if applied else ""

    @property
    def redo_text(self) -> str:
        undone = self._records()[1]
        return undone[0].text if undone else ""

    @property
    def history(self) -> list[str]:
        """The applied edits, oldest first (with a project: since it was created, across restarts)."""
        return [r.text for r in self._records()[0]]

    @property
    def edit_records(self) -> tuple[list[EditRecord], list[EditRecord]]:
        """(applied edits in order, undone edits with the next redo first)."""
        applied, undone = self._records()
        return list(applied), list(undone)

    def _emit_history(self) -> None:
        self._history_cache = None
        applied, undone = self._records()
        self._emit("history", can_undo=bool(applied), can_redo=bool(undone),
                   undo_text=self.undo_text, redo_text=self.redo_text)

    def _on_edit_recorded(self, kind: str, payload: dict[str, Any]) -> None:
        # the pipeline recorded a user edit: it is in the project already, or it goes into the memory history
        if self.pipeline is not None and self.pipeline.project is None:
            self._undo.append(EditRecord(kind, payload))
            self._redo.clear()
        self._history_cache = None
        log.info("edit: %s", edit_text(kind, payload))

    def _edited(self) -> None:
        self._emit_history()
        self._mark_saved()

    def _announce(self, rec: EditRecord) -> None:
        """The events of an edit that was undone or redone."""
        if rec.edge_keys:
            self._emit_edges(rec.edge_keys)
            return
        self._emit("config", config=self.pipeline.config)
        self._emit_edges(None)  # a config edit can change which edges are used (excluded_scans)
        if rec.kind == "reference":
            self._emit("reference", reference=self.reference)

    def undo(self) -> str | None:
        """Undo the last edit; returns its description (None if there was nothing to undo). With a project
        this is ``Pipeline.undo`` over the project's edit history, so it reaches back across restarts."""
        return self._step(undo=True)

    def redo(self) -> str | None:
        return self._step(undo=False)

    def _step(self, undo: bool) -> str | None:
        """One undo or redo: of the project's history through the pipeline, else of the in-memory stacks."""
        p = self._require_idle("undo" if undo else "redo")
        applied, undone = self._records()
        if not (applied if undo else undone):
            return None
        rec = applied[-1] if undo else undone[0]
        try:
            if p.project is not None and undo:
                p.undo()
            elif p.project is not None:
                p.redo()
            else:
                src, dst = (self._undo, self._redo) if undo else (self._redo, self._undo)
                src.pop()
                try:
                    p.apply_edit(rec.kind, rec.payload, undo=undo)
                except DisconnectedGraphError:
                    src.append(rec)  # refused, nothing changed: the edit stays where it was
                    raise
                dst.append(rec)
        except WednesdayError:
            self._edited()  # the edit no longer applies (e.g. its edge is gone): it is dropped
            raise
        log.info("%s: %s", "undo" if undo else "redo", rec.text)
        self._announce(rec)
        self._edited()
        return rec.text

    # ---------------------------------------------------------------------------------------- edges
    def _edge(self, key: EdgeKey) -> Edge:
        return self._require("change an edge").graph.edge(*key)

    def set_edge_enabled(self, key: EdgeKey, enabled: bool) -> list[str]:
        """Enable or disable one edge (undoable). The global stages become stale; pairwise stays done.

        Raises ``DisconnectedGraphError`` (edge unchanged) when disabling would split the graph under the
        ``error`` policy; returns the scans left out under ``largest_component``.
        """
        return self.set_edges_enabled([key], enabled)

    def set_edges_enabled(self, keys: Iterable[EdgeKey], enabled: bool) -> list[str]:
        """Enable or disable several edges as one undoable edit (all or nothing); one edge goes through
        ``Pipeline.set_edge_enabled``, several through ``Pipeline.set_edges_enabled`` (both record the edit
        in the project)."""
        p = self._require_idle("change edges")
        edges = [self._edge(k) for k in keys]
        change = [e.key for e in edges if e.enabled != enabled]
        if not change:
            return list(p.left_out)
        p.set_edges_enabled(change, enabled)  # raises before anything changes or is recorded
        self._emit_edges(change)
        self._edited()
        return list(p.left_out)

    def take_rival_placement(self, join: Any) -> list[str]:
        """Try a contested join's rival placement (:mod:`engine.app.rivals`): enable its rival edges as your
        decision, then disable the used edges that hold the group where it is now. Two undoable edits; the global
        stages become stale. Returns the scans left out."""
        if getattr(join, "verdict", None) != "contested":
            raise ValueError("only a contested join has a rival placement")
        left = self.set_edges_enabled(join.rival_edges, True)
        if join.edges:
            left = self.set_edges_enabled(join.edges, False)
        return left

    def toggle_edge(self, key: EdgeKey) -> bool:
        """Flip an edge; returns its new state."""
        e = self._edge(key)
        self.set_edge_enabled(e.key, not e.enabled)
        return e.enabled

    # ------------------------------------------------------------------------------ hand alignment
    def preview_hand_alignment(self, key: EdgeKey, **options: Any) -> Any:
        """A hand alignment of the pair ``key`` (``engine.matching.manual.align_pair``'s options: ``source_picks``,
        ``target_picks``, ``start``, ``matrix``, ``refine``), computed but not applied: a PairResult whose
        metrics show its overlap, RMSE and what the verification would say."""
        from engine.matching.manual import align_pair

        p = self._require_idle("align a pair by hand")
        with self._claim("align a pair by hand"):
            return align_pair(p, key[0], key[1], **options)

    def set_hand_alignment(self, result: Any) -> EdgeRow:
        """Make a hand alignment (from :meth:`preview_hand_alignment`) the edge of its pair, enabled (an
        undoable edit); the global stages become stale. Returns the edge's row."""
        p = self._require_idle("align a pair by hand")
        p.set_edge_by_hand(result)
        e = p.graph.edge(result.source, result.target)
        self._emit_edges([e.key])
        self._edited()
        return edge_row_of(e, p.stages, p.graph)

    def align_pair_by_hand(self, key: EdgeKey, **options: Any) -> EdgeRow:
        """:meth:`preview_hand_alignment`, then :meth:`set_hand_alignment`."""
        return self.set_hand_alignment(self.preview_hand_alignment(key, **options))

    def revert_hand_alignment(self, key: EdgeKey) -> EdgeRow:
        """Give a pair aligned by hand its pairwise result back (undoable)."""
        p = self._require_idle("give a pair its pairwise result back")
        p.revert_hand(*key)
        e = p.graph.edge(*key)
        self._emit_edges([e.key])
        self._edited()
        return edge_row_of(e, p.stages, p.graph)

    # ------------------------------------------------------------------------ reference and globals
    def set_reference(self, name: str | None) -> None:
        """Fix the frame to ``name``'s pose (None: the first scan). Undoable; global stages become stale."""
        p = self._require_idle("change the reference scan")
        if name is not None and name not in p.info:
            raise ConfigError(f"reference_scan {name!r} is not a scan of this folder")
        if name is not None and name in p.config.excluded_scans:
            err = ConfigError(f"{name!r} is left out of the alignment; it cannot be the reference scan")
            err.hint = "Bring it back into the alignment first."
            raise err
        if p.edit_config({"reference_scan": name}, "reference", f"Reference scan {name or '(first scan)'}"):
            self._emit("config", config=p.config)
            self._emit("reference", reference=self.reference)
            self._edited()

    def set_scans_excluded(self, names: Iterable[str], excluded: bool) -> list[str]:
        """Leave scans out of the alignment (``excluded``) or bring them back, as one undoable edit. Their
        pair results stay; their edges are unused while they are out. The global stages become stale.
        ``DisconnectedGraphError`` (nothing changes) when the other scans would split under the ``error``
        policy, ``ConfigError`` for an unknown scan or fewer than two scans left. Returns the scans left out
        because they are not connected (``largest_component``)."""
        p = self._require_idle("leave scans out" if excluded else "bring scans back")
        names = list(names)
        for n in names:
            if n not in p.info:
                raise ConfigError(f"{n!r} is not a scan of this folder")
        now = set(p.config.excluded_scans)
        new = (now | set(names)) if excluded else (now - set(names))
        if new == now:
            return list(p.left_out)
        order = [n for n in p.info if n in new]
        who = names[0] if len(names) == 1 else f"{len(names)} scans"
        text = f"Leave {who} out" if excluded else f"Bring {who} back"
        if p.edit_config({"excluded_scans": order}, "scans_excluded", text):
            self._emit("config", config=p.config)
            self._emit_edges(None)
            self._edited()
        return list(p.left_out)

    def set_disconnected_policy(self, policy: str) -> None:
        """``error`` (stop when the graph splits) or ``largest_component`` (continue, leave the rest out)."""
        p = self._require_idle("change the disconnected-graph policy")
        text = ("Continue with the largest group" if policy == "largest_component"
                else "Stop on a disconnected graph")
        if p.edit_config({"disconnected": policy}, "policy", text):
            self._emit("config", config=p.config)
            self._edited()

    # ------------------------------------------------------------------------------------- config
    def set_config(self, config: PipelineConfig, text: str = "Change parameters") -> None:
        """Replace the whole configuration (undoable); the stages whose section changed become stale."""
        p = self._require_idle("change parameters")
        if config == p.config:
            return
        units = p.units
        if p.edit_config(config.model_dump(mode="json"), "parameters", text):
            self._emit("config", config=p.config)
            if p.units != units:  # every length shown changes its label
                self._emit("graph", rows=self.edge_rows(), poses=self.poses())
            self._edited()

    def update_config(self, sections: dict[str, dict[str, Any]], text: str | None = None) -> PipelineConfig:
        """Change some config sections, e.g. ``{"rotation_averaging": {"kernel": "huber"}}`` (validated;
        ``ConfigError`` names the bad field). Nested sections merge."""
        p = self._require_idle("change parameters")
        data = p.config.model_dump()

        def merge(dst: dict[str, Any], src: dict[str, Any]) -> None:
            for k, v in src.items():
                if isinstance(v, dict) and isinstance(dst.get(k), dict):
                    merge(dst[k], v)
                else:
                    dst[k] = v

        merge(data, sections)
        cfg = PipelineConfig.from_dict(data)
        self.set_config(cfg, text or f"Change {', '.join(sections)} parameters")
        return cfg

    def set_units(self, units: str | None) -> None:
        """The length unit of the scans' coordinates, for labels and files (None: what the files say, else
        metres). Undoable; nothing becomes stale, as no computation depends on it."""
        self.update_config({"units": units}, f"Scan units: {units or 'from the files'}")  # type: ignore[dict-item]

    def reset_section(self, section: str) -> None:
        """Put one config section back to its default values (undoable)."""
        default = getattr(PipelineConfig.model_validate({}), section).model_dump()
        self.update_config({section: default}, f"Reset {section} parameters")

    def set_skipped(self, stage: str, skipped: bool) -> None:
        """Skip a stage (its input passes through) or bring it back (undoable)."""
        p = self._require_idle("skip a stage")
        if stage not in p.stages:
            raise ConfigError(f"unknown stage {stage!r}; stages: {p.stages}")
        if (stage in p.config.skip) == skipped:
            return
        if stage == "pairwise" and skipped:
            raise ConfigError("pairwise registration cannot be skipped: every later stage needs its edges")
        p.set_stage_skipped(stage, skipped, record=True, text=f"{'Skip' if skipped else 'Unskip'} {stage_title(stage)}")
        self._emit("config", config=p.config)
        self._edited()

    # ----------------------------------------------------------------------------------- selection
    def select_edge(self, key: EdgeKey | None) -> None:
        if key is not None:
            key = self._edge(key).key
        if key == self.selected_edge:
            return
        self.selected_edge = key
        self._emit("selection", edge=key, scan=self.selected_scan)

    def select_loop(self, edges: Sequence[EdgeKey] | None) -> None:
        """Highlight the edges of a loop (:meth:`loops`) in the views; ``None`` clears it."""
        keys = None if not edges else tuple(self._edge(k).key for k in edges)
        if keys == self.selected_loop:
            return
        self.selected_loop = keys
        self._emit("selection", edge=self.selected_edge, scan=self.selected_scan, loop=keys)

    def select_scan(self, name: str | None) -> None:
        if name is not None and name not in self._require("select a scan").info:
            raise EdgeError(name, name, f"unknown scan {name!r}")
        if name == self.selected_scan:
            return
        self.selected_scan = name
        self._emit("selection", edge=self.selected_edge, scan=name)

    # ----------------------------------------------------------------------------------------- runs
    def check_can_run(self, kind: str = "run_all", stage: str | None = None) -> None:
        """Raise the error a run would fail with before doing any work (no folder, busy, unknown stage,
        earlier stages without results)."""
        p = self._require_idle(kind.replace("_", " "))
        if stage is None:
            return
        if stage not in p.stages:
            raise ConfigError(f"unknown stage {stage!r}; stages: {p.stages}")
        if kind == "run_one":
            before = p.stages[: p.stages.index(stage)]
            missing = [
                s for s in before
                if s not in p.config.skip and s not in p.results and p.status[s] != StageStatus.SKIPPED
            ]
            if missing:
                raise StageOrderError(stage, missing)
        elif kind == "run_from":
            before = p.stages[: p.stages.index(stage)]
            missing = [s for s in before if s not in p.config.skip and s not in p.results]
            if missing:
                raise StageOrderError(stage, missing)

    def run_all(self, progress: ProgressCallback | None = None, force: bool = False) -> RunOutcome:
        """Run every stage that is pending or stale (``force``: all). After edge edits this re-optimises:
        pairwise is done, only the global stages run."""
        self.check_can_run("run_all")
        return self._run("run_all", None, progress, lambda pr: self.pipeline.run(pr, force=force))

    def run_from(self, stage: str, progress: ProgressCallback | None = None) -> RunOutcome:
        """Run ``stage`` and every stage after it."""
        self.check_can_run("run_from", stage)
        return self._run("run_from", stage, progress, lambda pr: self.pipeline.run(pr, from_stage=stage))

    def run_one(self, stage: str, progress: ProgressCallback | None = None) -> RunOutcome:
        """Run only ``stage`` (the later stages that had run become stale)."""
        self.check_can_run("run_one", stage)
        return self._run("run_one", stage, progress, lambda pr: self.pipeline.run(pr, only=[stage]))

    def cancel(self) -> bool:
        """Ask the running operation to stop at its next check (any thread). Finished work is kept."""
        token = self._token
        if token is None or self._busy is None:
            return False
        log.info("cancel requested (%s)", self._busy)
        token.cancel()
        return True

    def _progress_callback(self, extra: ProgressCallback | None) -> ProgressCallback:
        def cb(task: str, done: int, total: int | None, message: str) -> None:
            self._emit("progress", task=task, done=done, total=total, message=message)
            if extra is not None:
                extra(task, done, total, message)

        return cb

    def _run(
        self, kind: str, stage: str | None, progress: ProgressCallback | None, fn: Callable[[Any], None]
    ) -> RunOutcome:
        outcome = RunOutcome(kind=kind, requested=stage)
        with self._claim(kind):
            token = CancelToken()
            self._token = token
            self._stages_running = []
            pr = CallbackProgress(self._progress_callback(progress), token=token)
            self._emit("run_started", kind=kind, stage=stage)
            t0 = time.perf_counter()
            try:
                fn(pr)
            except Cancelled:
                outcome.cancelled = True
                log.info("%s cancelled; finished stages are kept", kind)
            except WednesdayError as exc:
                outcome.error = exc
                log.error("%s stopped: %s", kind, exc)
            finally:
                outcome.seconds = time.perf_counter() - t0
                outcome.stages_run = list(self._stages_running)
                self._token = None
        self._emit("run_finished", outcome=outcome)
        return outcome

    # --------------------------------------------------------------------------------------- export
    def export(self, options: ExportOptions, progress: ProgressCallback | None = None) -> ExportOutcome:
        """Write the aligned clouds (``engine.export``), the pose tables and the analysis files."""
        p = self._require_idle("export")
        out = ExportOutcome()
        with self._claim("export"):
            token = CancelToken()
            self._token = token
            pr = CallbackProgress(self._progress_callback(progress), token=token)
            t0 = time.perf_counter()
            try:
                # everything is checked before anything is written: a refused export leaves no file
                if not (options.formats or options.pose_tables or options.analysis_files):
                    err = ConfigError("export settings: nothing to export (no format, pose tables or analysis "
                                      "files chosen)")
                    err.hint = "Choose at least one format, the pose tables or the analysis files."
                    raise err
                site = None
                if options.georef is not None:
                    from engine.app.georef import read_site_from_world

                    site = read_site_from_world(options.georef, p.graph.poses())
                out_dir = Path(options.out_dir)
                mod = _export_module() if (options.pose_tables or options.formats) else None
                req = self._export_request(mod, options, out_dir, site) if options.formats else None
                if mod is not None:
                    mod.check_finished(p, out_dir)  # an unfinished run's poses are not an alignment
                out_dir.mkdir(parents=True, exist_ok=True)
                if options.analysis_files:
                    from engine.app.outputs import write_results

                    out.paths.extend(write_results(p, out_dir).values())
                if mod is not None:
                    if options.pose_tables:
                        out.paths.extend(mod.write_pose_tables(p.graph, out_dir, units=self.units,
                                                               site_from_world=site))
                    if req is not None:
                        out.paths.extend(mod.export_alignment(p, req, pr))
            except Cancelled:
                out.cancelled = True
            except WednesdayError as exc:
                out.error = exc
                log.error("export stopped: %s", exc)
            except OSError as exc:
                out.error = _write_error(exc, options.out_dir)
                log.error("export stopped: %s", exc)
            finally:
                out.seconds = time.perf_counter() - t0
                out.paths = list(dict.fromkeys(out.paths))  # poses.json/graph.json come from both writers
                self._token = None
        self._emit("export_finished", outcome=out)
        return out

    def export_warnings(self, options: ExportOptions) -> list[str]:
        """What a user should know before this export runs (none: go ahead): the alignment is out of date
        (edits since the last run), or the folder holds an earlier export whose files this one replaces
        (those it does not write again are removed)."""
        p = self.pipeline
        if p is None:
            return []
        out: list[str] = []
        stale = p.stale_stages()
        if stale and (options.formats or options.pose_tables):
            out.append(f"The alignment is out of date: edits since the last run are not in its poses (stale: "
                       f"{', '.join(stage_title(s) for s in stale)}). Re-optimise first to export them.")
        if options.formats:
            earlier = _export_module().previous_export(options.out_dir)
            if earlier:
                names = ", ".join(str(f.relative_to(Path(options.out_dir).resolve())) for f in earlier[:6])
                more = f" and {len(earlier) - 6} more" if len(earlier) > 6 else ""
                out.append(f"{options.out_dir} holds an earlier export ({len(earlier)} files: {names}{more}). This "
                           "export replaces it: the files it does not write again are removed.")
        return out

    @staticmethod
    def _export_request(mod: Any, options: ExportOptions, out_dir: Path, site: np.ndarray | None = None) -> Any:
        # a bad value raises ConfigError ("export settings: ..."), with a hint
        return mod.ExportRequest(
            formats=list(options.formats), out_dir=out_dir, merged=options.merged,
            per_scan=options.per_scan, voxel=options.voxel,
            site_from_world=None if site is None else site.tolist(),
        )

    def write_results(self, out_dir: str | Path) -> dict[str, Path]:
        """poses.json, graph.json, config.yaml, summary.json and stages/ (see ``engine.app.outputs``)."""
        from engine.app.outputs import write_results

        p = self._require_idle("write results")
        try:
            return write_results(p, out_dir)
        except OSError as exc:
            raise _write_error(exc, out_dir) from None

    def write_report(self, out_dir: str | Path, pdf: bool = True, title: str | None = None) -> list[Path]:
        """The registration report (``engine.export.report``): ``report.html`` and, with ``pdf``, ``report.pdf`` in
        ``out_dir`` (seconds: per-scan residuals are computed; the session is busy meanwhile). ``ExportError``
        when a file cannot be written (none is left half-written)."""
        from engine.export.report import write_report

        p = self._require_idle("write the report")
        if title is None and self.project is not None:
            title = f"Registration report: {self.project.path.stem} ({len(p.info)} scans)"
        with self._claim("writing the report"):
            t0 = time.perf_counter()
            self._emit("progress", task="report", done=0, total=None, message="")
            paths = write_report(p, out_dir, pdf=pdf, title=title)
            log.info("report written: %s (%.1f s)", ", ".join(str(x) for x in paths), time.perf_counter() - t0)
        return paths

    # ------------------------------------------------------------------------------ display helpers
    def display_cloud(self, name: str, max_points: int) -> DisplayCloud:
        """Up to ``max_points`` points of a scan: a fixed random subset of its preview, the same every time
        and whichever scans are held in memory (``Pipeline.display_scan``)."""
        key = (name, int(max_points))
        hit = self._display_cache.get(key)
        if hit is not None:
            return hit
        p = self._require("display a scan")
        try:
            scan = p.display_scan(name)
        except ScanReadError as exc:  # its file is gone or changed since it was opened (said in the log)
            ws = p.working.get(name)
            log.warning("%s; showing %s", exc, "the scan's working copy instead (no colours, fewer points)"
                        if ws is not None else "nothing of it")
            pts, colors, inten = (ws.fine if ws is not None else np.zeros((0, 3))), None, None
        else:
            pts, colors, inten = scan.points, scan.colors, scan.intensity
        total = p.info[name].num_points
        if len(pts) > max_points:
            rng = np.random.default_rng(zlib.crc32(name.encode()))
            idx = np.sort(rng.choice(len(pts), size=max_points, replace=False))
            pts = pts[idx]
            colors = colors[idx] if colors is not None else None
            inten = inten[idx] if inten is not None else None
        cloud = DisplayCloud(name, np.ascontiguousarray(pts, np.float32),
                             None if colors is None else np.ascontiguousarray(colors),
                             None if inten is None else np.asarray(inten, np.float32), total)
        self._display_cache[key] = cloud
        return cloud

    def display_budget(self, total_points: int = 2_000_000, per_scan: int = 250_000) -> int:
        """Points per scan so that all scans together stay within ``total_points``."""
        n = max(len(self.scan_names), 1)
        return int(max(1000, min(per_scan, total_points // n)))

    def scan_residuals(self, max_points: int, cap: float | None = None) -> dict[str, np.ndarray]:
        """For each scan's display points: the distance to the nearest point of any other included scan
        under the current poses (NaN where no other scan is within ``cap``, default 2 voxels).

        Seconds for a few hundred thousand points: a GUI calls it off its own thread."""
        from scipy.spatial import cKDTree

        from engine.core.geometry import transform_points

        p = self._require("compute residuals")
        cap = float(cap if cap is not None else 2.0 * self.length_scale())
        ckey = (self._pose_version, int(max_points), cap)
        if self._residual_cache is not None and self._residual_cache[0] == ckey:
            return self._residual_cache[1]
        poses = p.graph.poses()
        names = [n for n in p.info if p.graph.nodes[n].included]
        world = {n: transform_points(poses[n], self.display_cloud(n, max_points).points.astype(np.float64))
                 for n in names}
        boxes = {n: (w.min(axis=0) - cap, w.max(axis=0) + cap) for n, w in world.items()}
        trees = {n: cKDTree(w) for n, w in world.items()}
        out: dict[str, np.ndarray] = {}
        for n in p.info:
            if n not in world:
                out[n] = np.full(len(self.display_cloud(n, max_points).points), np.nan)
                continue
            pts = world[n]
            best = np.full(len(pts), np.inf)
            for m in names:
                if m == n:
                    continue
                lo, hi = boxes[m]
                inside = np.all((pts >= lo) & (pts <= hi), axis=1)
                if not inside.any():
                    continue
                d, _ = trees[m].query(pts[inside], distance_upper_bound=cap, workers=-1)
                best[inside] = np.minimum(best[inside], d)
            best[~np.isfinite(best)] = np.nan
            out[n] = best
        self._residual_cache = (ckey, out)
        return out

    def _dense_tree(self, name: str, max_points: int = 200_000) -> tuple[np.ndarray, Any]:
        from scipy.spatial import cKDTree

        key = (name, max_points)
        hit = self._tree_cache.get(key)
        if hit is None:
            pts = self.display_cloud(name, max_points).points.astype(np.float64)
            hit = (pts, cKDTree(pts))
            self._tree_cache[key] = hit
        return hit

    def edge_overlay(self, key: EdgeKey, frame: str = "edge", max_points: int = 30000,
                     cap: float | None = None) -> EdgeOverlay:
        """The two scans of an edge overlaid in the target's frame, by the edge's own transform
        (``frame="edge"``) or by the global poses (``"global"``), with point-to-point distances."""
        from engine.core.geometry import invert, transform_points

        p = self._require("look at an edge")
        e = p.graph.edge(*key)
        if frame == "edge":
            T = e.target_from_source
        elif frame == "global":
            T = invert(p.graph.pose(e.target)) @ p.graph.pose(e.source)
        else:
            raise ValueError(f"frame must be 'edge' or 'global', not {frame!r}")
        cap = float(cap if cap is not None else 2.0 * self.length_scale())
        src = transform_points(T, self.display_cloud(e.source, max_points).points.astype(np.float64))
        tgt = self.display_cloud(e.target, max_points).points.astype(np.float64)
        _, tgt_tree = self._dense_tree(e.target)
        src_dense, _ = self._dense_tree(e.source)
        from scipy.spatial import cKDTree

        ds, _ = tgt_tree.query(src, distance_upper_bound=cap, workers=-1)
        dt, _ = cKDTree(transform_points(T, src_dense)).query(tgt, distance_upper_bound=cap, workers=-1)
        ds[~np.isfinite(ds)] = np.nan
        dt[~np.isfinite(dt)] = np.nan
        return EdgeOverlay(e.key, frame, src, tgt, ds, dt, cap, T.copy())
