"""The stage runner: ordered stages with status, config and result; the pipeline reads like a list.

    1. pairwise                 register candidate pairs -> edges (accepted / rejected)
    2. spanning_tree            initial poses from a maximum-weight spanning tree
    3. rotation_averaging       L1 + IRLS rotation averaging -> global rotations, edge weights
    4. translation_reestimation max-consensus edge translations with the rotations fixed
    5. translation_averaging    robust (truncated soft-L1) LM over positions -> global poses
    6. diffusion_refinement     learned pose-graph refinement guided by the edge loss

A skipped stage passes its input through. Changing an edge (enable/disable) or a stage's config marks the
stages after it stale; running again recomputes only what is stale (pairwise results are also cached on
disk per pair). Every stage records its wall time, summary numbers and the edges' residuals against the
poses it produced.
"""

from __future__ import annotations

import logging
import tempfile
import threading
import time
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from engine.core.config import DISPATCH_FIELDS, STAGE_NAMES, PipelineConfig
from engine.core.errors import (
    Cancelled,
    ConfigError,
    DisconnectedGraphError,
    EdgeError,
    ScanReadError,
    StageError,
    WednesdayError,
)
from engine.core.fileio import code_digest
from engine.core.geometry import far_anchor, invert, make_transform
from engine.core.graph import Edge, PoseGraph
from engine.core.progress import NullProgress, Progress
from engine.core.scan import Scan
from engine.io.scan_source import PreviewStore, ScanHandle, ScanSet, preview_of
from engine.matching.cache import config_key, load_working_scan, save_working_scan
from engine.matching.pairs import select_pairs
from engine.matching.preprocess import WorkingScan, prepare_scan, sensor_origin_of
from engine.matching.resolution import Resolution
from engine.stages.base import GlobalState, StageResult, StageStatus, reference_name

if TYPE_CHECKING:
    from engine.app.joins import Join
    from engine.app.uncertainty import Loop, PoseUncertainty
    from engine.matching.level import LevelDecision

log = logging.getLogger(__name__)

Listener = Callable[[str, dict[str, Any]], None]

#: the config edits a user makes (payload: the changed top-level fields ``before``/``after``, ``text``)
CONFIG_EDIT_KINDS: tuple[str, ...] = ("parameters", "reference", "policy", "scans_excluded")
#: every kind of user edit the pipeline records in a project and can undo/redo. Payloads:
#: ``edge_enabled`` {source, target, enabled, before: edge state}; ``edges_enabled`` {enabled, edges: [{source,
#: target, before}]}; the config kinds {before, after, text}; ``stage_skipped`` {stage, skipped, text};
#: ``edge_by_hand`` {source, target, before, after: hand alignment records or None (the pairwise stage's own
#: result), before_state, after_state: edge states or None (no edge)}
EDIT_KINDS: tuple[str, ...] = ("edge_enabled", "edges_enabled", *CONFIG_EDIT_KINDS, "stage_skipped", "edge_by_hand")

_EDGE_STATE = ("enabled", "user_set", "auto_disabled", "disabled_reason")


def _edge_state(e: Any) -> dict[str, Any]:
    return {k: getattr(e, k) for k in _EDGE_STATE}


def _user_state(enabled: bool) -> dict[str, Any]:
    """The state of an edge the user enabled or disabled (what ``PoseGraph.set_enabled`` gives it)."""
    return {"enabled": enabled, "user_set": True, "auto_disabled": False,
            "disabled_reason": "" if enabled else "disabled by the user"}


@dataclass
class ScanInfo:
    """What the pipeline keeps of a scan once its working copy exists."""

    name: str
    source_path: Path
    index_in_file: int
    num_points: int
    fingerprint: str
    prior: np.ndarray | None
    units: str = "m"
    metadata: dict[str, Any] = field(default_factory=dict)
    #: exact box of the scan-local points, and the attributes the full scan has (known without holding it)
    bounds: tuple[np.ndarray, np.ndarray] | None = None
    has_colors: bool = False
    has_intensity: bool = False


_UNIT_FACTORS = {1000.0: "mm vs m", 100.0: "cm vs m", 3.28084: "ft vs m", 39.3701: "in vs m"}


def _scan_notices(info: dict[str, ScanInfo], units_set: bool = False) -> list[str]:
    """Points left out for NaN or infinite coordinates, likely copies of a scan (the same point count
    and exact box: a copy aligns onto itself and adds nothing), and files that say different units (unless
    the config sets them, ``units_set``: lengths are labelled in the first scan's)."""
    out = []
    said: dict[str, list[str]] = {}
    for n, i in info.items():
        said.setdefault(i.units, []).append(n)
    if len(said) > 1 and not units_set:
        first = next(iter(info.values())).units
        parts = "; ".join(f"{', '.join(names[:3])}{' …' if len(names) > 3 else ''}: {u}" for u, names in said.items())
        out.append(f"the files say different units ({parts}); lengths are labelled in {first}, the first scan's. "
                   "If the scans share one unit, set it (align --units, Edit > Scan units)")
    for n, i in info.items():
        dropped = int(i.metadata.get("dropped_invalid_points", 0) or 0)
        if dropped:
            out.append(f"{n}: {dropped:,} of {dropped + i.num_points:,} points had NaN or infinite coordinates "
                       "and were left out")
    same: dict[tuple, list[str]] = {}
    for n, i in info.items():
        if i.bounds is not None:
            same.setdefault((i.num_points, *np.asarray(i.bounds, dtype=np.float64).ravel().tolist()), []).append(n)
    out += [f"{' and '.join(twins)} have the same number of points and the same bounds: copies of one scan? Keep "
            "one of them" for twins in same.values() if len(twins) > 1]
    return out


def _far_anchors(info: dict[str, ScanInfo]) -> dict[str, np.ndarray]:
    """The centre of each scan whose box lies far from its frame's origin (georeferenced coordinates,
    :func:`engine.core.geometry.far_anchor` with the box's half-diagonal as radius); scans near it are absent."""
    out = {}
    for n, i in info.items():
        if i.bounds is not None:
            lo, hi = (np.asarray(b, dtype=np.float64) for b in i.bounds)
            a = far_anchor(0.5 * (lo + hi), 0.5 * float(np.linalg.norm(hi - lo)))
            if a.any():
                out[n] = a
    return out


def _flipped(result: Any) -> Any:
    """A PairResult the other way round (target into source)."""
    import dataclasses

    from engine.core.geometry import invert

    return dataclasses.replace(result, source=result.target, target=result.source,
                               target_from_source=invert(result.target_from_source),
                               source_points=result.target_points, target_points=result.source_points)


def _prepare_code_version() -> str:
    """A digest of the code that makes working copies: a changed ``engine/matching/preprocess.py`` (or the
    downsampling in ``engine/matching/resolution.py``) never loads working copies the old code made."""
    return code_digest("engine.matching.preprocess", "engine.matching.resolution")


def _extent(s: Scan | ScanHandle) -> float:
    if isinstance(s, ScanHandle):
        return np.nan if s.extent is None else s.extent
    from engine.matching.resolution import robust_extent

    return robust_extent(s.points) if s.num_points > 10 else np.nan


def check_units(scans: Sequence[Scan | ScanHandle], factor: float = 30.0) -> None:
    """Raise ``UnitsMismatchError`` (an ``InvalidScanError``) for a scan whose size is off from the others by a units-like factor.

    Scans of one project share their units; a scan exported in millimetres among scans in metres is
    1000 times too big and would never register. The check compares each scan's robust extent with the
    median of the others; of two scans, their ratio, when it is close to a unit conversion.
    """
    from engine.core.errors import UnitsMismatchError

    if len(scans) < 2:
        return
    ext = np.array([_extent(s) for s in scans])
    if len(scans) == 2:  # no majority: only a ratio close to a unit conversion tells (the larger one named)
        big, small = (0, 1) if ext[0] >= ext[1] else (1, 0)
        if np.isfinite(ext).all() and ext[small] > 0 and ext[big] / ext[small] > factor:
            r = float(ext[big] / ext[small])
            mix = _unit_mix(r)
            if mix is not None:
                err = UnitsMismatchError(
                    scans[big].name,
                    f"its size ({ext[big]:.4g}) is {r:.3g} times that of {scans[small].name} ({ext[small]:.4g}): "
                    f"mixed units (looks like {mix})?")
                err.hint = ("Re-export one of the two scans in the other's units, or set `units_check: false` "
                            "to align anyway.")
                raise err
        return
    med = float(np.nanmedian(ext))
    if not med > 0:
        return
    for s, e in zip(scans, ext, strict=True):
        if not np.isfinite(e) or e <= 0:
            continue
        ratio = e / med
        if ratio > factor or ratio < 1.0 / factor:
            mix = _unit_mix(ratio if ratio > 1 else 1.0 / ratio)
            likely = f" (looks like {mix})" if mix is not None else ""
            err = UnitsMismatchError(
                s.name,
                f"its size ({e:.4g}) is {ratio:.3g} times the median of the other scans ({med:.4g}): "
                f"mixed units{likely}?",
            )
            err.hint = "Re-export the scan in the project's units, or set `units_check: false` to align anyway."
            raise err



def _unit_mix(ratio: float) -> str | None:
    """The units mix-up a size ratio (> 1) looks like ("mm vs m"), or None when it is close to none."""
    guess = min(_UNIT_FACTORS, key=lambda f: abs(np.log(ratio / f)))
    return _UNIT_FACTORS[guess] if abs(np.log(ratio / guess)) < 0.5 else None


def _results_config(config: PipelineConfig, stage: str) -> Any:
    """A stage's config section without the settings of where its tasks run (they change no result)."""
    section = getattr(config, stage)
    return section.model_dump(exclude=set(DISPATCH_FIELDS)) if stage == "pairwise" else section


# ------------------------------------------------------------------ preparing on a Dask cluster
_PREPARE: dict[str, Any] = {}


def _init_prepare_worker(resolution: Resolution, classical: Any, max_layering: float) -> None:
    _PREPARE.update(resolution=resolution, classical=classical, max_layering=max_layering)


def _release_prepare_worker() -> None:
    _PREPARE.clear()


def _prepare_task(item: tuple) -> str | WorkingScan:
    """A worker's preparation of one scan: read it from its file, prepare it, write it into the cache; the
    path, or the working copy itself when the cache cannot be written from this worker."""
    from engine.io import iter_scan_file

    path, file_name, index, name, num_points, origin, out = item
    scan = next(iter(iter_scan_file(path, file_name, index)))
    if scan.name != name or scan.num_points != num_points:
        raise ScanReadError(path, f"holds {scan.name} with {scan.num_points} points, not the {num_points} of {name} "
                                  "(the file changed since it was read)")
    ws = prepare_scan(scan, _PREPARE["resolution"], _PREPARE["classical"], max_layering=_PREPARE["max_layering"],
                      sensor_origin=np.asarray(origin, dtype=np.float64))
    try:
        save_working_scan(ws, out)
    except OSError:
        return ws
    return out


def _check_excluded(config: PipelineConfig, names: list[str]) -> None:
    """``ConfigError`` when ``excluded_scans`` names a scan that is not in the folder, or leaves fewer than
    two scans to align."""
    unknown = [n for n in config.excluded_scans if n not in names]
    if unknown:
        raise ConfigError(f"excluded_scans: {', '.join(map(repr, unknown))} is not a scan of this folder")
    unknown = [n for n in config.sensor_origins if n not in names]
    if unknown:
        raise ConfigError(f"sensor_origins: {', '.join(map(repr, unknown))} is not a scan of this folder")
    left = len(set(names) - set(config.excluded_scans))
    if left < 2:
        raise ConfigError(f"excluded_scans leaves {left} scan(s) to align; at least two are needed")
    if config.reference_scan is not None and config.reference_scan in config.excluded_scans:
        err = ConfigError(f"{config.reference_scan!r} is the reference scan (it fixes the frame); it cannot be left out")
        err.hint = "Make another scan the reference first (scan list > Set as reference scan), or none."
        raise err

class Pipeline:
    """Holds the scans, the pose graph and the state of every stage of one alignment."""

    def __init__(
        self,
        scans: Sequence[Scan | ScanHandle] | ScanSet,
        config: PipelineConfig | None = None,
        work_dir: str | Path | None = None,
        keep_scans: bool = True,
        project: Any | None = None,
    ):
        """``scans``: the scans in memory, or handles of scans read one at a time (``engine.io.scan_source``:
        a :class:`ScanSet` brings its resolution survey, so the scans it released are read once more, to
        prepare them). ``keep_scans``: keep the full scans held in memory after preparation (display,
        export); else they are released and an export reads them again."""
        survey = scans.survey if isinstance(scans, ScanSet) else None
        items = scans.handles if isinstance(scans, ScanSet) else list(scans)
        if not items:
            raise WednesdayError("no scans to align")
        names = [s.name for s in items]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise WednesdayError(f"duplicate scan names: {dup}")
        self.config = config or PipelineConfig()
        if self.config.units_check:
            check_units([s for s in items if s.name not in self.config.excluded_scans])
        handles = [s if isinstance(s, ScanHandle) else ScanHandle.of(s) for s in items]
        self._handles = handles
        self._by_name = {h.name: h for h in handles}
        self._preview_locks = {h.name: threading.Lock() for h in handles}
        #: scans whose preview could not be read (:meth:`display_scan` does not try again until the project
        #: or folder is opened again)
        self._preview_failed: dict[str, ScanReadError] = {}
        self._survey = survey
        self._keep_scans = keep_scans
        #: the full scans in memory (display, export); a released scan is read again from its file
        self.scans: dict[str, Scan] = {h.name: h.scan for h in handles if h.scan is not None} if keep_scans else {}
        #: subsets of the released scans, for display
        self.previews: dict[str, Scan] = {h.name: h.preview for h in handles if h.preview is not None}
        self.info: dict[str, ScanInfo] = {
            h.name: ScanInfo(h.name, h.source_path, h.index_in_file, h.num_points, h.fingerprint, h.prior,
                             h.units, dict(h.metadata), h.bounds, h.has_colors, h.has_intensity)
            for h in handles
        }
        #: what a user should look at in the scans read (:func:`_scan_notices`), one line each; logged as
        #: warnings too, and shown by the GUI once the folder is open
        self.notices = _scan_notices(self.info, units_set=self.config.units is not None)
        for line in self.notices:
            log.warning("%s", line)
        self.work_dir = Path(work_dir) if work_dir is not None else Path(tempfile.mkdtemp(prefix="wednesday-"))
        #: files of the scan folder that could not be read, ``{"file", "reason"}`` (set by whoever read the
        #: folder; recorded in summary.json and the report, since those scans are not in the alignment)
        self.unread_files: list[dict[str, str]] = []
        _check_excluded(self.config, names)
        self.graph = PoseGraph(names, disconnected=self.config.disconnected, excluded=self.config.excluded_scans)
        self.graph.anchors = _far_anchors(self.info)
        for h in handles:
            if h.prior is not None:
                self.graph.nodes[h.name].world_from_scan = h.prior.copy()
            self.graph.nodes[h.name].num_points = h.num_points
            self.graph.nodes[h.name].fingerprint = h.fingerprint
        self.working: dict[str, WorkingScan] = {}
        #: the last join check (:meth:`check_joins`): the digest of what it read, and its joins
        self._joins: tuple[str, list[Join]] | None = None
        #: the a posteriori variance factor of the last :meth:`pose_uncertainty` and its degrees of freedom
        self.variance_factor: tuple[float | None, int] = (None, 0)
        #: whether the last pairwise run registered in 4 DoF, and why (:meth:`level_decision`)
        self.level: LevelDecision | None = None
        #: the last pose uncertainty (:meth:`pose_uncertainty`), with the digest of what it read
        self._uncertainty: tuple[str, dict[str, PoseUncertainty]] | None = None
        #: the file holding each working copy (the worker processes load them from there)
        self.working_files: dict[str, Path] = {}
        self.resolution: Resolution | None = None
        self.status: dict[str, StageStatus] = {n: StageStatus.PENDING for n in STAGE_NAMES}
        self.results: dict[str, StageResult] = {}
        self.errors: dict[str, WednesdayError] = {}
        self.left_out: list[str] = []
        #: pairs aligned by hand: the alignment record per edge key (engine.matching.manual.record_of)
        self.hand: dict[tuple[str, str], dict[str, Any]] = {}
        #: per stage after pairwise: the digest of what the user controls (config, edges, hand alignments)
        #: when it last finished (see :meth:`inputs_digest`); an edit that brings them back undoes staleness
        self.ran_with: dict[str, str] = {}
        self._listeners: list[Listener] = []
        #: an open engine.app.project.Project that records every result and change (None: not persisted)
        self.project: Any | None = None
        self._apply_skips()
        if project is not None:
            self.attach_project(project)

    # ---------------------------------------------------------------- project
    def attach_project(self, project: Any, write_all: bool = True) -> None:
        """Persist into ``project`` from now on: pair results as they arrive, each stage when it ends,
        each edge change at once. ``write_all`` first writes the current state."""
        self.project = project
        if write_all:
            project.save_ran_with(self.ran_with)
            project.set_meta("work_dir", str(self.work_dir.resolve()))  # where a reopen finds the caches
            self.store_descriptions()
            self.store_previews()
            project.save_config(self.config)
            project.save_graph(self.graph)
            for key, record in self.hand.items():
                project.save_hand(key, record)
            project.save_statuses({s: st.value for s, st in self.status.items()})

    def store_descriptions(self) -> None:
        """Write into the project what it needs to know the scans again without reading them: each scan's
        description and the resolution survey (with the resolutions chosen from it)."""
        if self.project is None:
            return
        self.project.set_scan_descriptions({h.name: h.describe() for h in self._handles})
        if self._survey is not None:
            self.project.save_survey(self._survey.state())

    @property
    def _preview_store(self) -> PreviewStore:
        return PreviewStore(self.work_dir / "cache" / "previews")

    def store_previews(self) -> None:
        """Keep the previews of the scans in memory (held in full or as a preview) in the work folder, for
        a later reopen of the project that reads no scan (best effort)."""
        store = self._preview_store
        for h in self._handles:
            src = h.scan if h.scan is not None else h.preview
            if src is not None and not store.path(h).is_file():
                store.put(h, preview_of(src))

    def display_scan(self, name: str) -> Scan:
        """The points to show of a scan: its preview, the same whether the scan is held in full (made from
        it), released (kept in memory) or not read yet (from the work folder's previews, else read from the
        scan's file, and kept in both). So what is shown and picked never depends on the memory budget.
        ``ScanReadError`` when the file must be read and cannot be (gone, or changed)."""
        held = self.scans.get(name)
        if held is not None:
            return preview_of(held)
        shown = self.previews.get(name)
        if shown is not None:
            return shown
        h = self._by_name[name]  # KeyError for a scan that is not in the pipeline
        with self._preview_locks[name]:  # the display and a worker thread may both ask: read once
            shown = self.previews.get(name)
            if shown is not None:
                return shown
            if name in self._preview_failed:
                raise self._preview_failed[name]  # not read again each time it is to be shown
            store = self._preview_store
            pv = store.get(h)
            if pv is None:
                try:
                    pv = preview_of(h.load())
                except ScanReadError as exc:
                    self._preview_failed[name] = exc
                    raise
                store.put(h, pv)
            self.previews[name] = pv
            return pv

    def load_previews(self, progress: Progress | None = None) -> list[ScanReadError]:
        """Make every scan displayable now (:meth:`display_scan`), with progress and cancel. Returns the
        errors of the scans whose file could not be read (logged; the display shows their working copy)."""
        progress = progress or NullProgress()
        todo = [n for n in self.info if n not in self.scans and n not in self.previews]
        failed: list[ScanReadError] = []
        if not todo:
            return failed
        progress.start("loading previews", len(todo))
        for n in todo:
            progress.check()
            try:
                self.display_scan(n)
            except ScanReadError as exc:
                log.warning("no preview of %s: %s", n, exc)
                failed.append(exc)
            progress.advance()
        progress.finish()
        return failed

    # ------------------------------------------------------------------ events
    def subscribe(self, fn: Listener) -> None:
        self._listeners.append(fn)

    def _emit(self, event: str, **info: Any) -> None:
        for fn in list(self._listeners):
            fn(event, info)

    def _set_status(self, stage: str, status: StageStatus) -> None:
        self.status[stage] = status
        if self.project is not None:
            if status in (StageStatus.DONE, StageStatus.FAILED):
                err = self.errors.get(stage)
                self.project.save_stage(stage, status.value, self.results.get(stage) if status == StageStatus.DONE
                                        else None, str(err) if err else None, self.graph)
            elif status != StageStatus.RUNNING:
                self.project.save_statuses({stage: status.value})
        self._emit("stage_status", stage=stage, status=status)

    def _apply_skips(self) -> None:
        for s in STAGE_NAMES:
            if s not in self.config.stages:
                continue
            if s in self.config.skip:
                self.status[s] = StageStatus.SKIPPED
            elif self.status[s] == StageStatus.SKIPPED:
                self.status[s] = StageStatus.PENDING

    @property
    def stages(self) -> list[str]:
        return [s for s in STAGE_NAMES if s in self.config.stages]

    @property
    def units(self) -> str:
        """The scans' length unit: the config's ``units``, else what the files say (all scans of a pipeline
        share one), else "m"."""
        if self.config.units is not None:
            return self.config.units
        return next(iter(self.info.values())).units if self.info else "m"

    # --------------------------------------------------------------- changes
    def set_config(self, config: PipelineConfig) -> None:
        """Replace the config; the first stage whose inputs changed, and every later one, become stale.

        The seed and the resolution feed pairwise registration; the reference scan, the disconnected-graph
        policy, the scans left out and the stage sections feed the global stages from the spanning tree on.
        Leaving out scans rechecks connectivity first: when the rest would split under the ``error`` policy,
        ``DisconnectedGraphError`` is raised and nothing changes.
        """
        old = self.config
        exclusion_changed = set(config.excluded_scans) != self.graph.excluded
        if exclusion_changed or old.sensor_origins != config.sensor_origins:
            _check_excluded(config, list(self.info))
        if exclusion_changed:
            ref = self._reference()
            if ref in config.excluded_scans:
                log.info("%s is left out: the frame is now fixed by the first scan in the alignment", ref)
            self.left_out = self.graph.set_excluded(config.excluded_scans, config.disconnected)
        self.config = config
        self.graph.disconnected = config.disconnected
        if self.project is not None:
            self.project.save_config(config)
            if exclusion_changed:
                self.project.save_graph(self.graph)  # the included flags
        first: str | None = None
        if (old.resolution != config.resolution or old.seed != config.seed
                or old.sensor_origins != config.sensor_origins or old.levelled != config.levelled):
            first = "pairwise"
        else:
            graph_level = ((old.reference_scan, old.disconnected, sorted(old.excluded_scans), old.check_links)
                           != (config.reference_scan, config.disconnected, sorted(config.excluded_scans),
                               config.check_links))
            for s in self.stages:
                if _results_config(old, s) != _results_config(config, s) or (graph_level and s == "spanning_tree"):
                    first = s
                    break
        if old.resolution != config.resolution:
            self.working, self.working_files, self.resolution = {}, {}, None
        elif old.sensor_origins != config.sensor_origins:  # those scans are prepared again, seen from there
            for n in {k for k in {*old.sensor_origins, *config.sensor_origins}
                      if old.sensor_origins.get(k) != config.sensor_origins.get(k)}:
                self.working.pop(n, None)
                self.working_files.pop(n, None)
        self._apply_skips()
        if first is not None:
            self.mark_stale(first)

    def mark_stale(self, first: str) -> None:
        """Mark ``first`` and every later stage that had run as stale; then give back their status to the
        stages whose inputs are again those they last ran with (:meth:`restore_unchanged`)."""
        hit = False
        for s in self.stages:
            hit = hit or s == first
            if hit and self.status[s] in (StageStatus.DONE, StageStatus.FAILED):
                self._set_status(s, StageStatus.STALE)
        self.restore_unchanged()

    def _forget_ran_with(self, stages: Sequence[str]) -> None:
        """Drop the recorded inputs of ``stages`` (in the project too): nothing brings them back to done."""
        if [s for s in stages if self.ran_with.pop(s, None) is not None] and self.project is not None:
            self.project.save_ran_with(self.ran_with)

    def inputs_digest(self) -> str:
        """A digest of everything the user controls that the stages after pairwise read: the whole config,
        each edge's pair transform and the user's decision on it (an edge the automatic checks turned off
        counts as on: the spanning tree takes those decisions again), and the pairs aligned by hand."""
        import hashlib
        import json

        # units is a label; units_check is read when the scans are; the join check and the tolerances read
        # the final poses: none is an input of these stages
        # where the pairs run (the Dask scheduler settings) changes no result
        cfg = self.config.model_dump(mode="json", exclude={"units": True, "units_check": True, "joins": True,
                                                           "tolerances": True, "pairwise": set(DISPATCH_FIELDS)})
        h = hashlib.sha256(json.dumps(cfg, sort_keys=True).encode())
        for e in sorted(self.graph.edges, key=lambda e: e.key):
            on = e.enabled or (e.auto_disabled and not e.user_set)
            h.update(f"{e.source}\0{e.target}\0{int(on)}{int(e.user_set)}".encode())
            h.update(np.ascontiguousarray(e.target_from_source, dtype=np.float64).tobytes())
        h.update(json.dumps(sorted(f"{a}\0{b}" for a, b in self.hand)).encode())
        return h.hexdigest()

    def restore_unchanged(self) -> None:
        """A stale stage after pairwise is done again when its inputs are back to those it last finished
        with (an edit undone, a parameter set back) and every stage before it is done or
        skipped: its result, and the poses in the graph, are those of that run."""
        if self.status.get("pairwise") != StageStatus.DONE or not self.ran_with:
            return
        digest = None
        for s in self.stages:
            if s == "pairwise":
                continue
            st = self.status[s]
            if st == StageStatus.STALE and s in self.results and self.ran_with.get(s) is not None:
                digest = digest or self.inputs_digest()
                if self.ran_with[s] == digest:
                    self._refill_residuals(s)
                    self._set_status(s, StageStatus.DONE)
                    st = StageStatus.DONE
            if st not in (StageStatus.DONE, StageStatus.SKIPPED):
                return

    def _refill_residuals(self, stage: str) -> None:
        """Give the edges that lost their residuals of ``stage`` (an edge rebuilt by an edit, e.g. a hand
        alignment undone) those of the poses the stage left, as the stage comes back to done (the project
        keeps them with the stage's status)."""
        poses = getattr(self.results.get(stage), "poses_after", None)
        graph = self.graph
        missing = [e for e in graph.edges if stage not in e.residuals and (e.accepted or e.enabled)
                   and graph.nodes[e.source].included and graph.nodes[e.target].included]
        recorded = any(stage in e.residuals for e in graph.edges)  # the stages that record residuals
        if not poses or not missing or not recorded or set(poses) != set(graph.nodes):
            return
        current = graph.poses()
        for n, T in poses.items():
            graph.nodes[n].world_from_scan = np.asarray(T, dtype=np.float64)
        try:
            for e in missing:
                e.residuals[stage] = graph.edge_consistency(e)
        finally:
            for n, T in current.items():
                graph.nodes[n].world_from_scan = T

    def set_edge_enabled(self, source: str, target: str, enabled: bool) -> list[str]:
        """Enable/disable an edge as the user's decision (connectivity rechecked); the global stages become
        stale. Automatic checks never override the user's decision."""
        edge = self.graph.edge(source, target)
        before = {"enabled": edge.enabled, "user_set": edge.user_set, "auto_disabled": edge.auto_disabled,
                  "disabled_reason": edge.disabled_reason}
        left = self.graph.set_enabled(source, target, enabled)
        self.left_out = left
        if self.project is not None:
            self.project.save_edges([edge], self.graph)
        self._record_edit(
            "edge_enabled", {"source": edge.source, "target": edge.target, "enabled": enabled, "before": before}
        )
        self.mark_stale("spanning_tree")
        self._emit("edges", keys=[(source, target)])
        return left

    def set_edges_enabled(self, keys: list[tuple[str, str]], enabled: bool) -> list[str]:
        """Enable/disable several edges as one user edit (all or nothing, connectivity checked once; one
        ``edges_enabled`` record). One edge goes through :meth:`set_edge_enabled` (an ``edge_enabled``
        record)."""
        keys = list(keys)
        if len(keys) == 1:
            return self.set_edge_enabled(keys[0][0], keys[0][1], enabled)
        edges = [self.graph.edge(a, b) for a, b in keys]
        before = [_edge_state(e) for e in edges]
        left = self.graph.set_enabled_many([e.key for e in edges], enabled)
        self.left_out = left
        if self.project is not None:
            self.project.save_edges(edges, self.graph)  # in one transaction
        self._record_edit("edges_enabled", {
            "enabled": enabled,
            "edges": [{"source": e.source, "target": e.target, "before": b} for e, b in zip(edges, before, strict=True)],
        })
        self.mark_stale("spanning_tree")
        self._emit("edges", keys=[e.key for e in edges])
        return left

    def restore_edges(self, states: dict[tuple[str, str], dict[str, Any]]) -> list[str]:
        """Put several edges back into recorded states at once (one connectivity check; on failure nothing
        changes)."""
        if len(states) == 1:
            (key, state), = states.items()
            return self.restore_edge(key[0], key[1], state)
        edges = {k: self.graph.edge(*k) for k in states}
        old = {k: _edge_state(e) for k, e in edges.items()}

        def put(values: dict[tuple[str, str], dict[str, Any]]) -> None:
            for k, e in edges.items():
                st = values[k]
                e.enabled, e.user_set = bool(st["enabled"]), bool(st["user_set"])
                e.auto_disabled, e.disabled_reason = bool(st["auto_disabled"]), str(st["disabled_reason"])

        put(states)
        try:
            self.left_out = self.graph.check_connectivity(context="after restoring edges", pending=True)
        except WednesdayError:
            put(old)
            raise
        if self.project is not None:
            self.project.save_edges(edges.values(), self.graph)
        self.mark_stale("spanning_tree")
        self._emit("edges", keys=[e.key for e in edges.values()])
        return self.left_out

    def edit_config(self, update: dict[str, Any], kind: str = "parameters", text: str = "") -> bool:
        """Change top-level config fields (``{"reference_scan": "b"}``, ``{"rotation_averaging": {...}}``
        with whole sections) as a user edit: applied with :meth:`set_config` (so the right stages become
        stale and the project saves it) and recorded as ``kind`` (``parameters``, ``reference`` or
        ``policy``) with the fields' values before and after. Returns False when nothing changed.
        Raises ``ConfigError`` for invalid values (nothing is changed)."""
        if kind not in CONFIG_EDIT_KINDS:
            raise ValueError(f"kind must be one of {CONFIG_EDIT_KINDS}, not {kind!r}")
        old = self.config.model_dump(mode="json")
        cfg = PipelineConfig.from_dict({**old, **update})
        new = cfg.model_dump(mode="json")
        changed = [k for k in new if new[k] != old.get(k)]
        if not changed:
            return False
        self.set_config(cfg)
        self._record_edit(kind, {
            "before": {k: old.get(k) for k in changed}, "after": {k: new[k] for k in changed}, "text": text,
        })
        return True

    def _record_edit(self, kind: str, payload: dict[str, Any]) -> None:
        """Record a user edit in the project (when one is attached) and announce it (``edit`` event: the
        session keeps the in-memory history of a pipeline without a project from it)."""
        if self.project is not None:
            self.project.push_edit(kind, payload)
        self._emit("edit", kind=kind, payload=payload)

    def apply_edit(self, kind: str, payload: dict[str, Any], undo: bool) -> None:
        """Replay a recorded edit: revert it (``undo``) or apply it again. Nothing is recorded.

        Every kind sets absolute states (the edge states or config values before/after), so replaying one
        twice is harmless. Raises ``ProjectError`` for a kind this version does not know (written by a
        newer one), and the errors of the change itself (e.g. ``DisconnectedGraphError``)."""
        p = payload
        if kind == "edge_enabled":
            if undo:
                self.restore_edge(p["source"], p["target"], p["before"])
            else:
                self.restore_edge(p["source"], p["target"], _user_state(bool(p["enabled"])))
        elif kind == "edges_enabled":
            if undo:
                states = {(e["source"], e["target"]): e["before"] for e in p["edges"]}
            else:
                states = {(e["source"], e["target"]): _user_state(bool(p["enabled"])) for e in p["edges"]}
            self.restore_edges(states)
        elif kind in CONFIG_EDIT_KINDS:
            values = p["before"] if undo else p["after"]
            self.set_config(PipelineConfig.from_dict({**self.config.model_dump(mode="json"), **values}))
        elif kind == "stage_skipped":
            skipped = bool(p["skipped"])
            self.set_stage_skipped(p["stage"], not skipped if undo else skipped)
        elif kind == "edge_by_hand":
            key = (p["source"], p["target"])
            if undo:
                self.put_hand_record(key, p["before"], p["before_state"])
            else:
                self.put_hand_record(key, p["after"], p["after_state"])
        else:
            from engine.core.errors import ProjectError

            where = self.project.path if self.project is not None else "(in memory)"
            err = ProjectError(where, f"cannot replay an edit of kind {kind!r} (written by a newer version?)")
            err.hint = "Update Wednesday to undo or redo this edit; the edits before it can still be undone."
            raise err

    def restore_edge(self, source: str, target: str, state: dict[str, Any]) -> list[str]:
        """Put an edge back into a recorded state (undo/redo); connectivity is rechecked."""
        edge = self.graph.edge(source, target)
        old = (edge.enabled, edge.user_set, edge.auto_disabled, edge.disabled_reason)
        edge.enabled, edge.user_set = bool(state["enabled"]), bool(state["user_set"])
        edge.auto_disabled, edge.disabled_reason = bool(state["auto_disabled"]), str(state["disabled_reason"])
        try:
            self.left_out = self.graph.check_connectivity(context="after restoring an edge", pending=True)
        except WednesdayError:
            edge.enabled, edge.user_set, edge.auto_disabled, edge.disabled_reason = old
            raise
        if self.project is not None:
            self.project.save_edges([edge], self.graph)
        self.mark_stale("spanning_tree")
        self._emit("edges", keys=[(source, target)])
        return self.left_out

    # ------------------------------------------------------------ hand alignment
    def _pairwise_result(self, key: tuple[str, str]) -> Any | None:
        pw = self.results.get("pairwise")
        for r in getattr(pw, "results", None) or []:
            if (r.source, r.target) == key:
                return r
        return None

    def set_edge_by_hand(self, result: Any) -> list[str]:
        """Make a hand alignment (``engine.matching.manual.align_pair``) the edge of its pair, enabled as the user's
        decision, whatever the verification says (an undoable ``edge_by_hand`` edit). A pair without a
        candidate edge gets one. The global stages become stale. Raises ``DisconnectedGraphError`` (nothing
        changes) only in the odd case that replacing the edge splits the graph."""
        from engine.matching.manual import record_of

        if self.graph.has_edge(result.target, result.source) and not self.graph.has_edge(result.source, result.target):
            result = _flipped(result)
        key = (result.source, result.target)
        old = self.graph.get(key)
        before_state = _edge_state(old) if old is not None else None
        after_state = _user_state(True)
        before = self.hand.get(key)
        self.put_hand_record(key, record_of(result), after_state)
        self._record_edit("edge_by_hand", {"source": key[0], "target": key[1], "before": before,
                                           "after": self.hand[key], "before_state": before_state,
                                           "after_state": after_state})
        return self.left_out

    def revert_hand(self, source: str, target: str) -> list[str]:
        """Give a pair aligned by hand its pairwise result back (an undoable ``edge_by_hand`` edit). A pair
        that had no candidate edge keeps its edge, rejected and disabled (edges are never deleted)."""
        e = self.graph.edge(source, target)
        if e.key not in self.hand:
            raise EdgeError(source, target, "was not aligned by hand")
        before_state = _edge_state(e)
        before = self.hand[e.key]
        self.put_hand_record(e.key, None, None)
        self._record_edit("edge_by_hand", {"source": e.source, "target": e.target, "before": before, "after": None,
                                           "before_state": before_state,
                                           "after_state": _edge_state(self.graph.edge(*e.key))})
        return self.left_out

    def put_hand_record(self, key: tuple[str, str], record: dict[str, Any] | None,
                        state: dict[str, Any] | None = None, save: bool = True) -> list[str]:
        """Make the pair ``key`` (in the graph's orientation) the hand alignment ``record`` (None: its
        pairwise result, or, without one, a rejected and disabled edge) with the edge ``state`` (None: the
        user's enabled state for a record, the automatic decision otherwise). Connectivity is rechecked; on
        failure nothing changes. The edge is always rebuilt from the record (``engine.matching.manual.result_of``), so
        setting it, redoing it and reopening its project give the same edge to the last bit."""
        from engine.matching.manual import result_of

        key = (str(key[0]), str(key[1]))
        old = self.graph.get(key)
        if record is not None:
            edge = result_of(self, record).to_edge()
            edge.user_set = True
        else:
            auto = self._pairwise_result(key)
            if auto is not None:
                edge = auto.to_edge()
            elif old is not None:
                edge = old.copy_as(accepted=False, enabled=False, user_set=False, auto_disabled=False,
                                   disabled_reason="", reason="no pairwise result: the hand alignment was undone")
            else:
                edge = None
        if edge is not None:
            if state is not None:
                edge.enabled, edge.user_set = bool(state["enabled"]), bool(state["user_set"])
                edge.auto_disabled, edge.disabled_reason = bool(state["auto_disabled"]), str(state["disabled_reason"])
            elif record is not None:
                edge.enabled = True
            self.graph.add_edge(edge, replace=True)
        try:
            self.left_out = self.graph.check_connectivity(context="after aligning a pair by hand", pending=True)
        except WednesdayError:
            if old is not None:
                self.graph.add_edge(old, replace=True)
            self.graph.check_connectivity(pending=True)
            raise
        if record is None:
            self.hand.pop(key, None)
        else:
            self.hand[key] = record
        if self.project is not None and save:
            self.project.save_hand(key, record)
            self.project.save_graph(self.graph)
        self.mark_stale("spanning_tree")
        self._emit("edges", keys=[key])
        return self.left_out

    def undo(self) -> bool:
        """Undo the last recorded edit of the project (edits survive restarts). False if none.

        Every kind of :data:`EDIT_KINDS` is reverted. An edit whose replay fails (its error is raised) is
        still marked undone, as the edit does not apply any more (e.g. its edge is gone); one refused because
        reverting it would split the graph (``DisconnectedGraphError``: nothing changed) stays applied."""
        if self.project is None:
            return False
        rec = self.project.undo_edit()
        if rec is None:
            return False
        try:
            self.apply_edit(rec[0], rec[1], undo=True)
        except DisconnectedGraphError:
            self.project.redo_edit()  # only marks it applied again: the edit still stands
            raise
        return True

    def redo(self) -> bool:
        """Apply again the edit undone last (False if none)."""
        if self.project is None:
            return False
        rec = self.project.redo_edit()
        if rec is None:
            return False
        try:
            self.apply_edit(rec[0], rec[1], undo=False)
        except DisconnectedGraphError:
            self.project.undo_edit()  # only marks it undone again: nothing changed
            raise
        return True

    def set_stage_skipped(self, stage: str, skipped: bool, record: bool = False, text: str = "") -> None:
        """Skip a stage (its input passes through) or bring it back; ``record``: as a user edit
        (``stage_skipped``, undoable)."""
        skip = [s for s in self.config.skip if s != stage] + ([stage] if skipped else [])
        self.set_config(self.config.model_copy(update={"skip": skip}))
        self.mark_stale(stage)
        self._set_status(stage, StageStatus.SKIPPED if skipped else StageStatus.STALE)
        self.restore_unchanged()
        if record:
            self._record_edit("stage_skipped", {"stage": stage, "skipped": skipped, "text": text})

    # -------------------------------------------------------------- preparing
    def prepare(self, progress: Progress | None = None) -> None:
        """Choose the working resolution and prepare every scan (idempotent). Scans that are not held in
        memory are read again from their files here, one at a time."""
        if self.resolution is not None and len(self.working) == len(self.info):
            return
        progress = progress or NullProgress()
        handles = self._handles
        survey = self._survey
        if survey is None or survey.seed != self.config.seed:
            from engine.matching.resolution import ResolutionSurvey

            survey = ResolutionSurvey(self.config.seed)
            for h in handles:
                progress.check()
                survey.add(h.load().points)
            self._survey = survey
        median = None
        if survey.needs_points(self.config.resolution):
            median = handles[survey.median_position()].load().points
        self.resolution = survey.choose(self.config.resolution, median)
        del median
        if self.project is not None:
            self.project.save_survey(survey.state())  # with the resolution chosen: a reopen needs no points
        progress.start("preparing scans", len(handles))
        scan_dir = self.work_dir / "scans"  # made when a copy is not cached (see _prepared)
        prepared = self.work_dir / "cache" / "prepared"
        prepared.mkdir(parents=True, exist_ok=True)
        remote = self._prepare_on_cluster(handles, prepared, progress)
        for h in handles:
            progress.check()
            ws, file = remote[h.name] if h.name in remote else self._prepared(h, prepared, scan_dir)
            self.working[h.name] = ws
            if file is not None:
                self.working_files[h.name] = file
            else:
                self.working_files.pop(h.name, None)
            if h.name not in remote:  # the cluster's were counted as they came back
                progress.advance()
        progress.finish()
        if not self._keep_scans:
            for h in handles:
                h.scan = None  # released: read again from the file when needed

    def sensor_origin(self, name: str) -> np.ndarray:
        """Scan ``name``'s sensor position in its own frame: the config's ``sensor_origins`` entry, else its
        file's (a PTX header's scanner position, ...), else the frame origin."""
        o = self.config.sensor_origins.get(name)
        return np.asarray(o, dtype=np.float64) if o is not None else sensor_origin_of(self.info[name])

    def scanner_positions(self) -> dict[str, np.ndarray]:
        """The sensor position (scan frame) of every scan whose file or config gives one (a PTX header's
        scanner position, an E57 setup's origin, ``sensor_origins``): the setups a viewer draws."""
        return {n: self.sensor_origin(n) for n, i in self.info.items()
                if n in self.config.sensor_origins or "sensor_origin" in i.metadata
                or i.metadata.get("format") == "e57" and i.prior is not None}

    def _prepared_key(self, h: ScanHandle) -> str:
        """The cache key of a scan's working copy: its points, pose prior, sensor origin, the resolution, the
        matcher's settings and the preparation code."""
        assert self.resolution is not None
        return config_key(kind="prepared", code=_prepare_code_version(), fingerprint=h.fingerprint,
                          prior=None if h.prior is None else np.asarray(h.prior).tolist(),
                          sensor_origin=self.sensor_origin(h.name).tolist(),
                          voxel=self.resolution.voxel, fine_voxel=self.resolution.fine_voxel,
                          classical=self.config.pairwise.classical.model_dump(mode="json"),
                          max_layering=self.config.pairwise.verification.max_layering)

    def _prepare_on_cluster(self, handles: list[ScanHandle], folder: Path,
                            progress: Progress) -> dict[str, tuple[WorkingScan, Path]]:
        """With a Dask scheduler (``pairwise.scheduler`` or ``$WEDNESDAY_SCHEDULER``) and the folder cache on:
        the scans whose working copies are not cached yet, prepared on the cluster. Each worker reads its scan
        from the scan file (shared storage, at the path this process reads it from) and writes the copy into
        the cache (also shared), where this process loads it; the copy comes back in the task's result when
        the worker cannot write there. When the workers cannot read the scan files they are prepared here, as
        without a scheduler (logged). The copies are the same as those prepared here."""
        from engine.core.distributed import DaskExecutor, resolve_scheduler
        from engine.core.errors import SchedulerError

        address, source = resolve_scheduler(self.config.pairwise.scheduler)
        if address is None or not self.config.pairwise.cache:
            return {}
        todo = []
        for h in handles:
            path = folder / f"{self._prepared_key(h)}.npz"
            if not path.is_file() and Path(h.source_path).is_file():
                todo.append((h, path))
        if not todo:
            return {}
        files = {h.name: str(Path(h.source_path).resolve()) for h, _ in todo}
        cfg = self.config.pairwise
        executor = DaskExecutor(address, _init_prepare_worker,
                                (self.resolution, cfg.classical, cfg.verification.max_layering), files=files,
                                finalizer=_release_prepare_worker, what="scan files")
        items = [(files[h.name], h.file_name, h.index_in_file, h.name, h.num_points,
                  self.sensor_origin(h.name).tolist(), str(path.resolve())) for h, path in todo]
        log.info("preparing %d scans on the Dask scheduler %s (%s)", len(items), address, source)
        out: dict[str, tuple[WorkingScan, Path]] = {}
        try:
            for item, result in executor.map_unordered(_prepare_task, items, progress):
                ws = load_working_scan(result) if isinstance(result, str) else result
                if not isinstance(result, str):  # the worker could not write the cache: written here
                    save_working_scan(ws, item[6])
                out[item[3]] = (ws, Path(item[6]))
                progress.advance()
        except SchedulerError as exc:
            if "cannot read" not in exc.reason:
                raise
            log.warning("Dask: %s; the scans are prepared here", exc.reason)
        return out

    def _prepared(self, h: ScanHandle, folder: Path, scan_dir: Path) -> tuple[WorkingScan, Path | None]:
        """The working copy of one scan, and the file that holds it for the worker processes: from the cache
        of prepared scans when one was made from the same points, pose prior, resolution and settings, else
        prepared (reading a released scan again) and cached. A damaged cache file is prepared again. Not
        cached (``pairwise.cache`` off, or the cache cannot be written): its file is in ``scan_dir``, named
        by the same key, so pipelines sharing a work folder never load each other's copies; None when even
        that cannot be written (the workers then get the copies in memory)."""
        assert self.resolution is not None
        origin = self.sensor_origin(h.name)
        path = folder / f"{self._prepared_key(h)}.npz"
        use_cache = self.config.pairwise.cache
        if use_cache and path.is_file():
            try:
                ws = load_working_scan(path)
                if ws.name == h.name and ws.num_points == h.num_points:
                    return ws, path
            except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
                log.warning("prepared scan %s: cache file %s unreadable (%s); preparing it again", h.name, path, exc)
        scan = h.load()
        if self.project is not None and not self._preview_store.path(h).is_file():
            self._preview_store.put(h, preview_of(scan))  # read now: a reopen need not read it for display
        ws = prepare_scan(scan, self.resolution, self.config.pairwise.classical,
                          max_layering=self.config.pairwise.verification.max_layering, sensor_origin=origin)
        del scan
        if use_cache:
            try:
                save_working_scan(ws, path)
                return ws, path
            except OSError as exc:  # a full or read-only disk: the run goes on without the cache
                log.warning("prepared scan %s: cannot cache it in %s (%s)", h.name, path, exc)
        file = scan_dir / path.name
        try:
            scan_dir.mkdir(parents=True, exist_ok=True)
            save_working_scan(ws, file)
        except OSError as exc:
            log.warning("prepared scan %s: cannot write it to %s (%s); the workers get it in memory", h.name,
                        file, exc)
            return ws, None
        return ws, file

    # ---------------------------------------------------------------- running
    def run(
        self,
        progress: Progress | None = None,
        only: list[str] | None = None,
        from_stage: str | None = None,
        force: bool = False,
    ) -> None:
        """Run the stages in order: all that are pending or stale (``force``: all), or those in ``only``,
        or everything from ``from_stage``. A skipped stage passes its input through."""
        progress = progress or NullProgress()
        started = from_stage is None
        for stage in self.stages:
            started = started or stage == from_stage
            if not started or (only is not None and stage not in only):
                continue
            if stage in self.config.skip:
                self._set_status(stage, StageStatus.SKIPPED)
                continue
            if not force and only is None and from_stage is None and self.status[stage] == StageStatus.DONE:
                continue
            self.run_stage(stage, progress)
        joins = self.check_joins(progress)
        for j in joins or []:
            if j.flagged:
                log.warning("%s join: %s", j.verdict, j.describe())
        self.pose_uncertainty()  # here, in the run's thread: the GUI's scan list shows it

    def run_stage(self, stage: str, progress: Progress | None = None) -> StageResult:
        progress = progress or NullProgress()
        if stage not in STAGE_NAMES:
            raise ConfigError(f"unknown stage {stage!r}")
        # 1. pairwise registration
        # 2. spanning tree
        # 3. rotation averaging
        # 4. translation re-estimation
        # 5. translation averaging
        # 6. diffusion refinement
        runner = getattr(self, f"_run_{stage}")
        # this stage and the later ones can no longer come back to their last results through an edit: a run
        # that does not finish leaves nothing to come back to, and one that does makes the later results
        # stale for good (they were made from the run before; pairwise, say, rebuilds the graph)
        self._forget_ran_with(self.stages[self.stages.index(stage):] if stage in self.stages else [stage])
        self._set_status(stage, StageStatus.RUNNING)
        self.errors.pop(stage, None)
        t0 = time.perf_counter()
        try:
            result = runner(progress)
        except (Cancelled, KeyboardInterrupt):  # Ctrl-C in the CLI is a cancel too
            self._set_status(stage, StageStatus.STALE if stage in self.results else StageStatus.PENDING)
            log.warning("stage %s cancelled after %.1f s; the stages that finished keep their results", stage,
                        time.perf_counter() - t0)
            raise
        except WednesdayError as exc:
            self.errors[stage] = exc
            self._set_status(stage, StageStatus.FAILED)
            raise
        except Exception as exc:
            log.exception("stage %s failed", stage)
            err = StageError(stage, f"{type(exc).__name__}: {exc}")
            self.errors[stage] = err
            self._set_status(stage, StageStatus.FAILED)
            raise err from exc
        result.seconds = result.seconds or (time.perf_counter() - t0)
        self.results[stage] = result
        if stage != "pairwise":
            result.poses_after = self.graph.poses()
            self.ran_with[stage] = self.inputs_digest()
            if self.project is not None:
                self.project.save_ran_with(self.ran_with)
        self._set_status(stage, StageStatus.DONE)
        # later stages that already ran are now out of date
        later = self.stages[self.stages.index(stage) + 1 :]
        for s in later:
            if self.status[s] in (StageStatus.DONE, StageStatus.FAILED):
                self._set_status(s, StageStatus.STALE)
        return result

    # ------------------------------------------------------------ the stages
    def _reference(self) -> str:
        return reference_name(self.graph, self.config.reference_scan)

    def _reference_pose(self, ref: str) -> np.ndarray:
        prior = self.info[ref].prior
        return prior.copy() if prior is not None else np.eye(4)

    def _run_pairwise(self, progress: Progress) -> StageResult:
        from engine.stages import pairwise

        self.prepare(progress)
        assert self.resolution is not None
        ordered = [self.working[n] for n in self.info]
        pairs, desc = select_pairs(ordered, self.config.pairwise.candidates)
        log.info("candidate pairs: %s", desc)
        level = self.level_decision()
        inputs = pairwise.PairwiseInputs(
            scans=self.working,
            pairs=pairs,
            resolution=self.resolution,
            fingerprints={n: i.fingerprint for n, i in self.info.items()},
            seed=self.config.seed,
            cache_dir=self.work_dir / "cache" / "pairwise",
            store=self.project,
            # the files, when they hold every working copy (else the copies go to the workers in memory)
            scan_files=self.working_files if set(self.working_files) >= set(self.working) else None,
            pair_description=desc,
            levelled=level.levelled,
        )
        result = pairwise.run(inputs, self.config.pairwise, progress)
        result.summary["levelled"] = level.why
        # keep the user's edge decisions across re-runs (disabled edges, and rejected pairs enabled by hand)
        user = {e.key: (e.enabled, e.disabled_reason) for e in self.graph.edges if e.user_set}
        from engine.matching.manual import result_of
        graph = PoseGraph(self.info, disconnected=self.config.disconnected, excluded=self.config.excluded_scans)
        for n, node in self.graph.nodes.items():
            graph.nodes[n].world_from_scan = node.world_from_scan
            graph.nodes[n].num_points = node.num_points
            graph.nodes[n].fingerprint = node.fingerprint
        for r in result.results:
            hand = self.hand.get((r.source, r.target))
            e = result_of(self, hand).to_edge() if hand is not None else r.to_edge()
            if e.key in user:
                e.enabled, e.disabled_reason = user[e.key]
                e.user_set = True
            graph.add_edge(e)
        for key, record in self.hand.items():  # hand alignments of pairs that are not candidates
            if not graph.has_edge(*key):
                e = result_of(self, record).to_edge()
                e.enabled, e.disabled_reason = user.get(key, (True, ""))
                e.user_set = True
                graph.add_edge(e)
        graph._listeners = self.graph._listeners
        graph.anchors = self.graph.anchors
        self.graph = graph
        self._emit("graph", graph=graph)
        return result

    def level_decision(self) -> LevelDecision:
        """Whether pairs are registered in 4 DoF (heading and translation: :mod:`engine.matching.level`), from
        ``config.levelled``, each scan's pose prior and each working copy's up axis (``ConfigError`` naming the
        scans off level under ``on``)."""
        from engine.matching.level import LevelDecision, decide_levelled, estimate_up

        mode = self.config.levelled
        d: LevelDecision
        if mode == "off":
            d = LevelDecision(False, "off (config)")
        else:
            names = [n for n in self.graph.included_names() if n in self.working]
            ups = {n: self.working[n].up or estimate_up(self.working[n].fine, self.working[n].fine_normals,
                                                        self.working[n].sensor_origin, self.working[n].range_image)
                   for n in names}
            d = decide_levelled(mode, names, {n: self.info[n].prior for n in names}, ups)
        log.info("levelled: %s", d.why)
        self.level = d
        return d

    def _check_connected(self) -> None:
        self.left_out = self.graph.check_connectivity(context="after pairwise registration")

    def _run_spanning_tree(self, progress: Progress) -> StageResult:
        from engine.stages import spanning_tree as st

        # the previous automatic decisions are taken again from scratch
        for e in self.graph.edges:
            if e.auto_disabled and not e.user_set:
                e.enabled, e.auto_disabled, e.disabled_reason = True, False, ""
        self._check_connected()
        self.graph.choose_check_links(0.0, self.config.seed)  # the tree sees every enabled edge
        ref = self._reference()
        v = self.resolution.voxel if self.resolution else 1.0
        # the tree works in the scans' frames moved to their anchors (see _anchors): its translation
        # tolerances then measure the data, not rotation errors times the distance to a far origin
        C = self._anchor_frames()
        edges = [
            st.TreeEdge(e.source, e.target, invert(C[e.target]) @ e.target_from_source @ C[e.source],
                        self._edge_base_weight(e), forced=e.user_set)
            for e in self.graph.enabled_edges()
        ]
        evidence = self._pair_evidence() if self.config.spanning_tree.verify_merges else None
        inputs = st.TreeInputs(
            names=self.graph.included_names(), edges=edges, reference=ref,
            reference_pose=self._reference_pose(ref) @ C[ref],
            cycle_rotation_deg=5.0, cycle_translation=3.0 * v,
            inconsistent_rotation_deg=self.config.spanning_tree.inconsistent_rotation_deg,
            inconsistent_translation=self.config.spanning_tree.inconsistent_translation_factor * v,
            pair_evidence=None if evidence is None else (
                lambda a, b, T: evidence(a, b, C[a] @ T @ invert(C[b]))),
        )
        result = st.run(inputs, self.config.spanning_tree, progress)
        result.poses = {n: T @ invert(C[n]) for n, T in result.poses.items()}
        for key, (c, b) in result.cycles.items():
            e = self.graph.edge(*key)
            e.metrics["consistent_triangles"] = c
            e.metrics["inconsistent_triangles"] = b
        if self.config.spanning_tree.disable_inconsistent:
            for key, why in result.inconsistent.items():
                e = self.graph.edge(*key)
                e.enabled, e.auto_disabled, e.disabled_reason = False, True, why
            self._check_connected()
        # check links: held out of the later stages, from the edges that agree with the tree (a wrong edge the
        # tree turned off checks nothing)
        held = self.graph.choose_check_links(self.config.check_links, self.config.seed)
        if self.config.check_links > 0:
            log.info("check links: %d of %d enabled edges held out of the global stages", len(held),
                     len(held) + len(self.graph.enabled_edges()))
        self.graph.set_solved_poses(result.poses, ref)
        self.graph.record_residuals("spanning_tree")
        self._emit("edges", keys=list(result.inconsistent))
        return result

    def _pair_evidence(self) -> Callable[[str, str, np.ndarray], float] | None:
        """Evidence for an implied alignment of two scans (used to choose between group merges):
        +overlap when it verifies, -overlap when the free-space check contradicts it, 0 without overlap."""
        from engine.matching.verification import verify

        if self.resolution is None or not self.working:
            return None
        pw = self.results.get("pairwise")
        fs = pw.summary.get("free_space_check", "") if pw is not None else ""
        if not str(fs).startswith("on"):
            return None
        vcfg = self.config.pairwise.verification
        v, fv = self.resolution.voxel, self.resolution.fine_voxel
        W = self.working
        boxes = {n: (w.coarse.min(axis=0), w.coarse.max(axis=0)) for n, w in W.items()}

        def evidence(a: str, b: str, a_from_b: np.ndarray) -> float:
            lo, hi = boxes[b]
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            c = corners @ a_from_b[:3, :3].T + a_from_b[:3, 3]
            alo, ahi = boxes[a]
            if np.any(c.max(axis=0) < alo - v) or np.any(c.min(axis=0) > ahi + v):
                return 0.0
            vd = verify(W[b], W[a], a_from_b, v, fv, vcfg, level="coarse")
            if vd.overlap < vcfg.min_overlap:
                return 0.0
            if vd.violation is not None and vd.violation > vcfg.max_free_space_violation:
                return -vd.overlap
            return vd.overlap

        return evidence

    def _edge_base_weight(self, e: Any) -> float:
        w = self.config.spanning_tree.weight
        if w == "inliers":
            return float(e.metrics.get("inlier_count", e.num_correspondences))
        if w == "overlap":
            return float(e.metrics.get("overlap", 0.0))
        return float(e.metrics.get("score", e.metrics.get("overlap", 0.0))) + 1e-6

    def _edge_priors(self, edges: list[Any]) -> list[float] | None:
        """The prior weight of each edge in the averaging (``rotation_averaging.edge_prior``): None for
        uniform; under ``overlap``, the edge's verified overlap over ``overlap_prior_full``, clipped to
        ``[overlap_prior_floor, 1]`` (an edge without an overlap, a hand-made one say, weighs 1)."""
        cfg = self.config.rotation_averaging
        if cfg.edge_prior == "uniform":
            return None
        out = []
        for e in edges:
            ov = e.metrics.get("overlap")
            out.append(1.0 if ov is None else float(np.clip(float(ov) / cfg.overlap_prior_full,
                                                            cfg.overlap_prior_floor, 1.0)))
        return out

    def _run_rotation_averaging(self, progress: Progress) -> StageResult:
        from engine.stages import rotation_averaging as ra

        self._check_connected()
        ref = self._reference()
        edges = self.graph.enabled_edges()
        base = self._base_poses()
        inputs = ra.RotationInputs(
            names=self.graph.included_names(),
            edges=[(e.source, e.target, e.target_from_source[:3, :3]) for e in edges],
            initial=base,
            reference=ref,
            noise_deg=self._triangle_noise(),
            prior_weights=self._edge_priors(edges),
            # edges registered in 4 DoF keep every scan's tilt: rotations about the vertical only
            levelled=bool(edges) and all(e.metrics.get("levelled") is True for e in edges),
        )
        result = ra.run(inputs, self.config.rotation_averaging, progress)
        for e in edges:
            e.weight = result.weights[e.key]
        poses = {n: make_transform(R, base[n][:3, 3]) for n, R in result.rotations.items()}
        self.graph.set_solved_poses(poses, ref)
        self.graph.record_residuals("rotation_averaging")
        return result

    def _triangle_noise(self) -> float | None:
        tree = self.results.get("spanning_tree")
        return getattr(tree, "triangle_closure_deg", None) if tree is not None else None

    @property
    def gstate(self) -> GlobalState:
        """What the global stages pass along, derived from the stages that are done (not skipped, not
        stale): a skipped or outdated stage's old output is never used."""
        ra = self.results.get("rotation_averaging")
        tr = self.results.get("translation_reestimation")
        ra_ok = ra is not None and self.status["rotation_averaging"] == StageStatus.DONE
        tr_ok = tr is not None and self.status["translation_reestimation"] == StageStatus.DONE
        return GlobalState(
            rotations=dict(ra.rotations) if ra_ok else None,  # type: ignore[union-attr]
            edge_translations=dict(tr.displacements) if tr_ok else {},  # type: ignore[union-attr]
            edge_translation_inliers=dict(tr.inliers) if tr_ok else {},  # type: ignore[union-attr]
        )

    def _rotations(self) -> dict[str, np.ndarray]:
        rot = self.gstate.rotations
        if rot is not None:
            return rot
        base = self._base_poses()
        return {n: base[n][:3, :3] for n in self.graph.included_names()}

    def _base_poses(self) -> dict[str, np.ndarray]:
        """The poses the stages after the spanning tree start from: the spanning tree's when it is done, else
        each scan's prior (identity without one). That is what a run from scratch starts from, whatever poses
        the graph holds from an earlier run: a stage run again, or run after a skipped one, gets the same
        input as in a fresh run (rotation averaging's rotations come through :attr:`gstate`)."""
        return self.poses_before("rotation_averaging")

    def poses_before(self, stage: str, default: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """The poses ``stage`` starts from: those the last done stage before it left (a skipped stage passes
        them through; the spanning tree's are its result), else ``default``, else each scan's prior
        (identity without one)."""
        order = self.stages
        for prev in reversed(order[: order.index(stage)] if stage in order else order):
            res = self.results.get(prev)
            if prev == "pairwise" or res is None or self.status.get(prev) != StageStatus.DONE:
                continue
            poses = res.poses_after or (getattr(res, "poses", None) if prev == "spanning_tree" else None)
            if poses:
                return {n: (poses[n] if n in poses else self._reference_pose(n)) for n in self.info}
        return dict(default) if default is not None else {n: self._reference_pose(n) for n in self.info}

    def _anchors(self) -> dict[str, np.ndarray]:
        """The point of each scan's frame that the translation stages place (``graph.anchors``, set from the
        scans' boxes when the pipeline is made, see :func:`_far_anchors`): the frame's origin, except for a scan
        far from it, whose centre stands in for it. Translation re-estimation and averaging work with the
        anchors' displacements ``X_s - X_t`` (``X = R c + t``), and the poses come back as ``t = X - R c``; with
        every anchor at the origin they are the frames' translations."""
        return {n: self.graph.anchors.get(n, np.zeros(3)) for n in self.info}

    def _anchor_frames(self) -> dict[str, np.ndarray]:
        """Per scan, ``C`` (a translation by its anchor, :meth:`_anchors`): the scan's frame moved to its anchor
        maps by ``C`` into the scan's own frame; an edge between such frames is ``inv(C_t) @ T @ C_s``."""
        return {n: make_transform(np.eye(3), a) for n, a in self._anchors().items()}

    def _run_translation_reestimation(self, progress: Progress) -> StageResult:
        from engine.stages import translation_reestimation as tr

        self._check_connected()
        assert self.resolution is not None
        edges = self.graph.enabled_edges()
        c, C = self._anchors(), self._anchor_frames()  # the scans' frames moved to their anchors
        inputs = tr.TranslationInputs(
            edges=[(e.source, e.target, e.source_points - c[e.source], e.target_points - c[e.target]) for e in edges],
            rotations=self._rotations(),
            eps=self.config.translation_reestimation.epsilon_factor * self.resolution.voxel,
            target_from_source={e.key: invert(C[e.target]) @ e.target_from_source @ C[e.source] for e in edges},
        )
        result = tr.run(inputs, self.config.translation_reestimation, progress)
        for e in edges:
            if e.key in result.inliers:
                e.metrics["reestimated_inliers"] = result.inliers[e.key]
        return result

    def _run_translation_averaging(self, progress: Progress) -> StageResult:
        from engine.stages import translation_averaging as ta

        self._check_connected()
        ref = self._reference()
        v = self.resolution.voxel if self.resolution else 1.0
        R = self._rotations()
        base = self._base_poses()
        edges = self.graph.enabled_edges()
        reestimated = self.gstate.edge_translations
        c = self._anchors()  # positions X = R c + t of the anchors (the frames' origins but far from them)
        obs = []
        for e in edges:
            d = reestimated.get(e.key)
            if d is None:  # no re-estimation: the edge's own, rotated into the world: X_s - X_t = R_t (T c_s - c_t)
                T = e.target_from_source
                d = R[e.target] @ (T[:3, :3] @ c[e.source] + T[:3, 3] - c[e.target])
            obs.append((e.source, e.target, d))
        names = self.graph.included_names()
        ra = self.results.get("rotation_averaging")  # its trust weights; 1 when it is skipped (as from scratch)
        w = ra.weights if ra is not None and self.status["rotation_averaging"] == StageStatus.DONE else {}  # type: ignore[attr-defined]
        inputs = ta.PositionInputs(
            names=names, edges=obs,
            initial={n: R[n] @ c[n] + base[n][:3, 3] for n in names},
            reference=ref,
            scale=self.config.translation_averaging.loss_scale_factor * v,
            truncation=self.config.translation_averaging.truncation_factor * v,
            prior_weights=[max(w.get(e.key, 1.0), 1e-3) * p
                           for e, p in zip(edges, self._edge_priors(edges) or [1.0] * len(edges), strict=True)],
            information=(self._translation_information(edges, R)
                         if self.config.translation_averaging.information == "correspondences" else None),
        )
        result = ta.run(inputs, self.config.translation_averaging, progress)
        poses = {n: make_transform(R[n], result.positions[n] - R[n] @ c[n]) for n in names}
        self.graph.set_solved_poses(poses, ref)
        self.graph.record_residuals("translation_averaging")
        return result

    def _target_normals(self, e: Edge) -> np.ndarray | None:
        """The target's working-copy normals at an edge's target points; ``None`` when the target is not loaded
        or the edge has no correspondences."""
        w = self.working.get(e.target)
        if w is None or not len(e.target_points):
            return None
        _, idx = w.tree("coarse").query(e.target_points)
        return w.coarse_normals[idx]

    def _translation_information(self, edges: list[Edge], R: dict[str, np.ndarray]) -> list[np.ndarray]:
        """Each edge's translation information metric in the world frame (translation averaging): ``sum n n^T``
        over its correspondences, with the target's normals at its target points, rotated by the target's
        global rotation, scaled to a largest eigenvalue of 1 and floored at ``information_floor``. An edge
        whose target is not loaded, or with too few correspondences, weighs every direction alike (logged)."""
        floor = self.config.translation_averaging.information_floor
        out: list[np.ndarray] = []
        alike: list[str] = []
        for e in edges:
            normals = self._target_normals(e)
            if normals is None or len(normals) < 7:
                out.append(np.eye(3))
                alike.append(f"{e.source} -> {e.target}")
                continue
            n = normals @ R[e.target].T
            vals, vecs = np.linalg.eigh(n.T @ n)
            vals = np.maximum(vals / max(float(vals[-1]), 1e-300), floor)
            out.append((vecs * vals) @ vecs.T)
        if alike:
            log.warning("translation averaging: %d edge(s) weigh every direction alike (no working copy of the "
                        "target, or fewer than 7 correspondences): %s", len(alike), ", ".join(alike[:5]))
        return out

    def _run_diffusion_refinement(self, progress: Progress) -> StageResult:
        from engine.stages import diffusion_refinement as dr

        return dr.run_in_pipeline(self, progress)

    def branch(self, config: PipelineConfig | None = None) -> Pipeline:
        """A copy sharing the prepared scans and the pairwise results, with its own graph and stage state
        (to try another configuration of the global stages without re-registering pairs)."""
        import copy

        other = copy.copy(self)
        other.graph = self.graph.copy()
        other.status = dict(self.status)
        other.results = dict(self.results)
        other.errors = dict(self.errors)
        other.hand = dict(self.hand)
        other._listeners = []
        if config is not None:
            _check_excluded(config, list(self.info))
            other.config = config
            other.graph.disconnected = config.disconnected
            if set(config.excluded_scans) != other.graph.excluded:
                other.left_out = other.graph.set_excluded(config.excluded_scans)
            other._apply_skips()
        for s in other.stages[1:]:
            if other.status[s] != StageStatus.SKIPPED:
                other.status[s] = StageStatus.PENDING
            other.results.pop(s, None)
        return other

    # ---------------------------------------------------------------- results
    def poses(self) -> dict[str, np.ndarray]:
        return self.graph.poses()

    def unfinished(self) -> str | None:
        """Why the poses are not an alignment yet: the first stage that failed, is pending or did not end
        (``"spanning_tree failed"``), or None when every stage is done or skipped. Stale stages (edits since
        the run) do not count: the poses are those of the last run (:meth:`stale_stages`)."""
        for s in self.stages:
            st = self.status[s]
            if st in (StageStatus.FAILED, StageStatus.PENDING, StageStatus.RUNNING):
                return f"{s} {'did not end' if st == StageStatus.RUNNING else st.value}"
        return None

    def stale_stages(self) -> list[str]:
        """The stages whose result predates an edit (they run again on the next run)."""
        return [s for s in self.stages if self.status[s] == StageStatus.STALE]

    def final_stage(self) -> str | None:
        done = [s for s in self.stages if self.status[s] == StageStatus.DONE]
        return done[-1] if done else None

    def _quality_key(self, *parts: str) -> str:
        """A digest of the poses and the used edges (and ``parts``): what the checks after the run read."""
        import hashlib

        h = hashlib.sha256("\0".join(parts).encode())
        for e in sorted(self.graph.edges, key=lambda e: e.key):
            if self.graph.is_used(e):
                h.update(f"{e.source}\0{e.target}\0".encode())
                h.update(np.ascontiguousarray(e.target_from_source).tobytes())
        for n in self.graph.included_names():
            h.update(n.encode() + np.ascontiguousarray(self.graph.pose(n)).tobytes())
        return h.hexdigest()

    def anchors(self) -> dict[str, np.ndarray]:
        """Each scan's anchor in its own frame: the centroid of its working copy (else of its bounds, else the
        origin). Positions are judged there: a scan's frame origin may lie far from its points."""
        out = {}
        for n, info in self.info.items():
            w = self.working.get(n)
            if w is not None and len(w.coarse):
                out[n] = w.coarse.mean(axis=0)
            elif info.bounds is not None:
                out[n] = 0.5 * (np.asarray(info.bounds[0]) + np.asarray(info.bounds[1]))
            else:
                out[n] = np.zeros(3)
        return out

    def pose_uncertainty(self) -> dict[str, PoseUncertainty] | None:
        """Each scan's pose uncertainty (:mod:`engine.app.uncertainty`): rotation and position sigmas at its
        anchor, with the reference scan as the gauge, from the information of the used edges' correspondences
        (point-to-plane with the target's normals when its working copy is loaded). ``None`` when the alignment
        did not finish. Computed once per poses and used edges."""
        from engine.app.uncertainty import describe_pose, edge_information, pose_covariances, variance_factor

        if self.unfinished() is not None:
            return None
        key = self._quality_key("uncertainty")
        if self._uncertainty is not None and self._uncertainty[0] == key:
            return self._uncertainty[1]
        names = self.graph.included_names()
        ref = self._reference()
        poses = {n: self.graph.pose(n) for n in names}
        floor = 1e-3 * (self.resolution.fine_voxel if self.resolution is not None else 1e-3)
        infos = []
        for e in self.graph.edges:
            if not self.graph.is_used(e):
                continue
            normals = self._target_normals(e)
            ei = edge_information(e.source_points, e.target_points, e.target_from_source, normals, floor)
            if ei is not None:
                infos.append((e.source, e.target, e.target_from_source, ei.information))
        # the edges err more than their correspondences say (neighbouring residuals correlate): the a posteriori
        # variance factor of the graph scales the covariances up, as a network adjustment's does
        factor, dof = variance_factor(names, ref, poses, infos)
        scale = max(1.0, factor) if factor is not None else 1.0
        cov = pose_covariances(names, ref, poses, [(s, t, L) for s, t, _, L in infos])
        anchors = self.anchors()
        out = {n: describe_pose(scale * cov[n], poses[n][:3, :3] @ anchors[n] + poses[n][:3, 3], reference=(n == ref))
               for n in names}
        self.variance_factor = (factor, dof)
        self._uncertainty = (key, out)
        return out

    def loops(self) -> list[Loop]:
        """The misclosure of each loop of a cycle basis of the used edges, worst first
        (:func:`engine.app.uncertainty.loop_misclosures`)."""
        from engine.app.uncertainty import loop_misclosures

        edges = {e.key: e.target_from_source for e in self.graph.edges if self.graph.is_used(e)}
        return loop_misclosures(edges, self.anchors(), root=self._reference() if self.graph.nodes else None)

    def check_joins(self, progress: Progress | None = None) -> list[Join] | None:
        """The joins between groups of scans that a few edges hold together, each with its verdict
        (:mod:`engine.app.joins`), and the rival placements as contested joins (:mod:`engine.app.rivals`), for
        the poses in the graph; ``None`` when they cannot be checked: the check
        is off, the alignment did not finish, or the working copies are not loaded. Computed once per poses,
        used edges and check settings."""
        import hashlib

        from engine.app.joins import check_joins, holding_edges
        from engine.app.rivals import Overruled, find_rivals

        cfg = self.config.joins
        if not cfg.enabled or self.unfinished() is not None or self.resolution is None:
            return None
        names = self.graph.included_names()
        if any(n not in self.working for n in names):
            return None
        edges = holding_edges(self.graph)  # used, and not down-weighted by the averaging
        # the verified edges a global stage disabled (not the user): the evidence for a rival placement
        overruled = sorted((e for e in self.graph.edges if e.auto_disabled and not e.enabled and not e.user_set),
                           key=lambda e: e.key)
        poses = {n: self.graph.pose(n) for n in names}
        h = hashlib.sha256(cfg.model_dump_json().encode() + repr(edges).encode() + repr([e.key for e in overruled])
                           .encode())
        for n in names:
            h.update(np.ascontiguousarray(poses[n]).tobytes())
        if self._joins is not None and self._joins[0] == h.hexdigest():
            return self._joins[1]
        pw = self.results.get("pairwise")
        free_space = str(pw.summary.get("free_space_check", "") if pw is not None else "").startswith("on")
        joins = check_joins(names, edges, poses, self.working, self.resolution.voxel, cfg, free_space=free_space,
                            max_free_space_violation=self.config.pairwise.verification.max_free_space_violation,
                            check=(progress or NullProgress()).check)
        centroids = {n: poses[n][:3, :3] @ self.working[n].coarse.mean(axis=0) + poses[n][:3, 3] for n in names}
        joins += find_rivals(names, edges, [Overruled(e.source, e.target, e.target_from_source) for e in overruled],
                             poses, centroids, self.resolution.voxel, cfg)
        self._joins = (h.hexdigest(), joins)
        return joins
