"""The Qt-free session model: every GUI workflow, headless, on the shipped sample (assets/sample).

One module-scoped session runs the pipeline once; the tests that change it restore what they changed
(undo) or work on a session of their own.
"""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from helpers import GLOBAL, REPO, SAMPLE, removable_edge

from engine.app.session import (
    ExportOptions,
    ExportUnavailableError,
    NoProjectError,
    NotEnoughScansError,
    Session,
    SessionBusyError,
    StageOrderError,
    export_available,
)
from engine.core.errors import ConfigError, DisconnectedGraphError, ScanReadError
from engine.stages.base import StageStatus

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def folder(sample_folder: Path) -> Path:
    return sample_folder


class Recorder:
    def __init__(self) -> None:
        self.events: list[tuple[str, dict]] = []
        self.lock = threading.Lock()

    def __call__(self, event: str, info: dict) -> None:
        with self.lock:
            self.events.append((event, info))

    def names(self) -> list[str]:
        return [e for e, _ in self.events]

    def of(self, name: str) -> list[dict]:
        return [i for e, i in self.events if e == name]

    def clear(self) -> None:
        self.events.clear()


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One pipeline cache for the module: sessions after the first reuse its registered pairs."""
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def ran(folder: Path, cache_dir: Path) -> tuple[Session, Recorder]:
    s = Session(cache_dir=cache_dir)
    rec = Recorder()
    s.subscribe(rec)
    s.open_folder(folder)
    out = s.run_all()
    assert out.ok, out.error
    return s, rec


# ------------------------------------------------------------------------------------------- loading
def test_open_folder_lists_scans_and_other_files(ran: tuple[Session, Recorder], folder: Path) -> None:
    s, rec = ran
    assert s.folder == folder
    assert len(s.scan_names) >= 4
    assert s.unreadable == []
    opened = rec.of("opened")[0]
    assert opened["scans"] == s.scan_names
    if folder == SAMPLE:
        assert any(p.name.startswith("LICENSE") for p in opened["skipped"])
    rows = s.scan_rows()
    assert [r.name for r in rows] == s.scan_names
    assert sum(r.is_reference for r in rows) == 1
    assert all(r.num_points > 1000 for r in rows)


def test_unreadable_files_are_listed_and_the_rest_loads(folder: Path, tmp_path: Path) -> None:
    import shutil

    for p in sorted(folder.iterdir())[:10]:
        if p.is_file():
            shutil.copy(p, tmp_path / p.name)
    (tmp_path / "broken.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\nend_header\n")
    s = Session(cache_dir=tmp_path / "cache")
    result = s.open_folder(tmp_path)
    assert [Path(e.path).name for e in s.unreadable] == ["broken.ply"]
    assert all(isinstance(e, ScanReadError) and e.hint for e in s.unreadable)
    assert len(result.names) >= 2 and result.names == s.scan_names
    assert "broken.ply" not in s.scan_names


def test_folder_without_two_scans_is_a_clear_error(tmp_path: Path) -> None:
    (tmp_path / "notes.md").write_text("nothing here")
    s = Session(cache_dir=tmp_path / "cache")
    with pytest.raises(NotEnoughScansError) as info:
        s.open_folder(tmp_path)
    assert "found 0" in str(info.value) and info.value.hint
    assert not s.has_project and not s.busy
    with pytest.raises(ScanReadError):
        s.open_folder(tmp_path / "missing")
    with pytest.raises(NoProjectError):
        s.run_all()


# ---------------------------------------------------------------------------------------------- runs
def test_run_all_finishes_every_stage(ran: tuple[Session, Recorder]) -> None:
    s, rec = ran
    assert all(r.status == StageStatus.DONE for r in s.stage_rows())
    assert all(r.seconds is not None and r.summary for r in s.stage_rows())
    names = rec.names()
    assert "run_started" in names and "run_finished" in names and "poses" in names and "graph" in names
    started = [i["stage"] for i in rec.of("stage_status") if i["status"] == StageStatus.RUNNING]
    assert started[: len(s.stages)] == s.stages
    outcome = rec.of("run_finished")[0]["outcome"]
    assert outcome.ok and outcome.stages_run == s.stages
    assert rec.of("progress"), "progress events reach subscribers"
    g = s.global_numbers()
    assert g.connected and g.components == 1
    assert g.enabled_edges == g.accepted_edges > 0
    assert g.rmse_stage == "translation_averaging"
    assert g.mean_rmse is not None and 0 < g.mean_rmse < 2 * s.voxel
    assert g.final_stage == s.stages[-1] and g.stale_stages == ()


def test_worst_edges_are_sorted_by_global_residual(ran: tuple[Session, Recorder]) -> None:
    s, _ = ran
    worst = s.worst_edges(100)
    vals = [r.global_rmse for r in worst]
    assert all(v is not None for v in vals)
    assert vals == sorted(vals, reverse=True)
    assert all(r.enabled and r.accepted for r in worst)
    assert list(worst[0].residuals) == [st for st in s.stages if st in worst[0].residuals]
    rot = s.worst_edges(3, metric="rotation_deg")
    assert [r.residual("rotation_deg") for r in rot] == sorted((r.residual("rotation_deg") for r in rot), reverse=True)


def test_disable_worst_edge_then_reoptimise_without_pairwise(ran: tuple[Session, Recorder]) -> None:
    s, rec = ran
    row = removable_edge(s)
    pairwise_seconds = s.stage_row("pairwise").seconds
    before = s.poses()
    rec.clear()
    s.set_edge_enabled(row.key, False)
    assert not s.edge_row(row.key).enabled
    assert s.stage_row("pairwise").status == StageStatus.DONE
    assert [s.stage_row(st).status for st in GLOBAL] == [StageStatus.STALE] * 4
    assert s.global_numbers().enabled_edges == s.global_numbers().accepted_edges - 1
    edges_ev = rec.of("edges")[-1]
    assert row.key in edges_ev["keys"] and not next(r for r in edges_ev["rows"] if r.key == row.key).enabled
    assert s.can_undo and "Disable edge" in s.undo_text

    out = s.run_all()
    assert out.ok and out.stages_run == GLOBAL, out.stages_run
    assert s.stage_row("pairwise").seconds == pairwise_seconds  # not re-run
    assert all(r.status == StageStatus.DONE for r in s.stage_rows())
    after = s.poses()
    assert any(not np.allclose(before[n], after[n]) for n in before)  # re-optimised without the edge
    assert not s.edge_row(row.key).enabled

    # undo: the edge is back and the global stages are stale again; redo disables it again
    assert s.undo() is not None
    assert s.edge_row(row.key).enabled
    assert s.stage_row("spanning_tree").status == StageStatus.STALE
    assert s.can_redo
    s.redo()
    assert not s.edge_row(row.key).enabled
    s.undo()
    assert s.run_all().ok
    assert s.edge_row(row.key).enabled


def test_an_edit_undone_or_reverted_by_hand_leaves_the_stages_done(ran: tuple[Session, Recorder]) -> None:
    """Staleness follows the inputs: an edit undone, or a parameter changed and changed back, brings the
    stages back to done, with the poses of the run; a new run has nothing to do. Turning an edge off and on
    again by hand is a change: the user's decision on it is kept (the spanning tree keeps such an edge)."""
    s, _ = ran
    assert s.run_all().ok
    before = s.poses()
    row = removable_edge(s)
    s.set_edge_enabled(row.key, False)
    assert [s.stage_row(st).status for st in GLOBAL] == [StageStatus.STALE] * 4
    s.undo()
    assert [s.stage_row(st).status for st in GLOBAL] == [StageStatus.DONE] * 4
    s.redo()
    assert [s.stage_row(st).status for st in GLOBAL] == [StageStatus.STALE] * 4
    s.undo()
    assert [s.stage_row(st).status for st in GLOBAL] == [StageStatus.DONE] * 4
    assert s.run_all().stages_run == []
    after = s.poses()
    assert all(np.array_equal(before[n], after[n]) for n in before)
    # a parameter of one stage: that stage and the later ones, then back
    cfg = s.config
    ta = cfg.translation_averaging
    s.set_config(cfg.model_copy(update={"translation_averaging": ta.model_copy(
        update={"max_iterations": ta.max_iterations + 1})}))
    assert s.stage_row("translation_averaging").status == StageStatus.STALE
    assert s.stage_row("rotation_averaging").status == StageStatus.DONE
    s.undo()
    assert s.stage_row("translation_averaging").status == StageStatus.DONE
    s.set_edge_enabled(row.key, False)
    s.set_edge_enabled(row.key, True)  # by hand: now the user's decision
    assert s.edge_row(row.key).enabled
    assert [s.stage_row(st).status for st in GLOBAL] == [StageStatus.STALE] * 4
    s.undo()
    s.undo()
    assert [s.stage_row(st).status for st in GLOBAL] == [StageStatus.DONE] * 4
    # an edit whose stages then ran is not undone by the undo: the run used other inputs
    s.set_edge_enabled(row.key, False)
    assert s.run_all().ok
    s.undo()
    assert [s.stage_row(st).status for st in GLOBAL] == [StageStatus.STALE] * 4
    assert s.run_all().ok


def test_disconnecting_edit_is_refused_and_leaves_everything_unchanged(ran: tuple[Session, Recorder]) -> None:
    s, _ = ran
    name = s.scan_names[-1]
    keys = [r.key for r in s.edge_rows() if r.enabled and name in r.key]
    history = list(s.history)
    status = {r.name: r.status for r in s.stage_rows()}
    with pytest.raises(DisconnectedGraphError) as info:
        s.set_edges_enabled(keys, False)
    assert [name] in info.value.components and info.value.hint
    assert all(s.edge_row(k).enabled for k in keys)  # all or nothing
    assert s.history == history
    assert {r.name: r.status for r in s.stage_rows()} == status


def test_largest_component_policy_leaves_a_scan_out(folder: Path, cache_dir: Path,
                                                   ran: tuple[Session, Recorder]) -> None:
    s = Session(cache_dir=cache_dir)  # a session of its own, with the pairs registered by `ran`
    s.open_folder(folder)
    assert s.run_all().ok
    assert s.stage_row("pairwise").summary["from_cache"] == s.stage_row("pairwise").summary["candidate_pairs"]
    name = s.scan_names[-1]
    keys = [r.key for r in s.edge_rows() if r.enabled and name in r.key]
    s.set_disconnected_policy("largest_component")
    assert s.stage_row("pairwise").status == StageStatus.DONE
    left = s.set_edges_enabled(keys, False)
    assert left == [name]
    out = s.run_all()
    assert out.ok and "pairwise" not in out.stages_run
    g = s.global_numbers()
    assert g.left_out == (name,) and not g.connected
    assert not next(r for r in s.scan_rows() if r.name == name).included
    # one undo brings the edges back, the next the policy
    s.undo()
    assert all(s.edge_row(k).enabled for k in keys)
    s.undo()
    assert s.config.disconnected == "error"


def test_reference_scan_fixes_the_frame(ran: tuple[Session, Recorder]) -> None:
    s, rec = ran
    first, other = s.scan_names[0], s.scan_names[2]
    assert s.reference == first
    rec.clear()
    s.set_reference(other)
    assert s.reference == other and rec.of("reference")[0]["reference"] == other
    assert s.stage_row("pairwise").status == StageStatus.DONE
    assert s.stage_row("spanning_tree").status == StageStatus.STALE
    out = s.run_all()
    assert out.ok and "pairwise" not in out.stages_run
    prior = s.pipeline.info[other].prior
    np.testing.assert_allclose(s.poses()[other], prior if prior is not None else np.eye(4), atol=1e-9)
    assert next(r for r in s.scan_rows() if r.is_reference).name == other
    s.undo()
    assert s.reference == first
    with pytest.raises(ConfigError):
        s.set_reference("no such scan")
    assert s.run_all().ok


def test_parameters_skip_and_stage_order(ran: tuple[Session, Recorder]) -> None:
    s, _ = ran
    with pytest.raises(ConfigError) as info:
        s.update_config({"rotation_averaging": {"kernel_scale_deg": -1}})
    assert "kernel_scale_deg" in str(info.value)
    s.update_config({"rotation_averaging": {"kernel": "huber"}})
    assert s.config.rotation_averaging.kernel == "huber"
    assert s.stage_row("spanning_tree").status == StageStatus.DONE
    assert s.stage_row("rotation_averaging").status == StageStatus.STALE
    s.undo()
    assert s.config.rotation_averaging.kernel == "cauchy"

    s.set_skipped("translation_reestimation", True)
    assert s.stage_row("translation_reestimation").status == StageStatus.SKIPPED
    out = s.run_all()
    assert out.ok and "translation_reestimation" not in out.stages_run
    s.undo()
    assert s.stage_row("translation_reestimation").status != StageStatus.SKIPPED
    with pytest.raises(ConfigError):
        s.set_skipped("pairwise", True)
    out = s.run_one("translation_reestimation")
    assert out.ok and out.stages_run == ["translation_reestimation"]
    assert s.stage_row("translation_averaging").status == StageStatus.STALE
    out = s.run_from("rotation_averaging")
    assert out.stages_run == GLOBAL[1:]
    assert all(r.status == StageStatus.DONE for r in s.stage_rows())


def test_run_one_before_pairwise_is_refused(folder: Path, tmp_path: Path) -> None:
    s = Session(cache_dir=tmp_path)
    s.open_folder(folder)
    with pytest.raises(StageOrderError) as info:
        s.run_one("rotation_averaging")
    assert info.value.missing[0] == "pairwise" and "pairwise" in info.value.hint
    with pytest.raises(StageOrderError):
        s.run_from("translation_averaging")
    with pytest.raises(ConfigError):
        s.run_one("no_such_stage")


def test_cancel_keeps_finished_pairs_and_a_consistent_state(folder: Path, tmp_path: Path) -> None:
    s = Session(cache_dir=tmp_path)
    s.open_folder(folder)
    pairs_done = threading.Event()

    def watch(event: str, info: dict) -> None:
        if event == "progress" and info["task"] == "pairwise" and info["done"] >= 1:
            pairs_done.set()

    s.subscribe(watch)
    box = {}
    t = threading.Thread(target=lambda: box.setdefault("out", s.run_all()))
    t.start()
    assert pairs_done.wait(300)
    assert s.busy
    with pytest.raises(SessionBusyError):
        s.set_reference(s.scan_names[1])
    assert s.cancel()
    t.join(120)
    assert not t.is_alive()
    out = box["out"]
    assert out.cancelled and not out.ok and out.error is None
    assert not s.busy
    statuses = {r.name: r.status for r in s.stage_rows()}
    assert StageStatus.RUNNING not in statuses.values()
    assert statuses["pairwise"] == StageStatus.PENDING
    # the next run reuses the pairs finished before the cancel
    out = s.run_all()
    assert out.ok
    assert s.stage_row("pairwise").summary["from_cache"] >= 1


# -------------------------------------------------------------------------------- display and export
def test_display_clouds_residuals_and_edge_overlay(ran: tuple[Session, Recorder]) -> None:
    s, _ = ran
    name = s.scan_names[0]
    a = s.display_cloud(name, 5000)
    assert a.points.shape == (5000, 3) and a.points.dtype == np.float32
    assert a is s.display_cloud(name, 5000)
    np.testing.assert_array_equal(Session.display_cloud(s, name, 5000).points, a.points)
    assert s.display_budget(total_points=1_000_000) >= 1000
    res = s.scan_residuals(5000)
    assert set(res) == set(s.scan_names)
    d = res[name]
    assert d.shape == (5000,)
    finite = d[np.isfinite(d)]
    assert len(finite) > 500  # the scans overlap
    assert np.median(finite) < s.voxel
    row = s.worst_edges(100)[-1]  # the best edge
    own = s.edge_overlay(row.key, "edge", max_points=5000)
    glob = s.edge_overlay(row.key, "global", max_points=5000)
    assert own.source_points.shape == (5000, 3) and own.source_distances.shape == (5000,)
    assert own.overlap_median is not None and own.overlap_median < s.voxel
    assert glob.overlap_median is not None and glob.overlap_median < s.voxel
    with pytest.raises(ValueError):
        s.edge_overlay(row.key, "sideways")


def test_selection_events(ran: tuple[Session, Recorder]) -> None:
    s, rec = ran
    rec.clear()
    row = s.edge_rows()[0]
    s.select_edge((row.target, row.source))  # either direction
    assert s.selected_edge == row.key
    s.select_scan(s.scan_names[1])
    assert rec.of("selection")[-1] == {"edge": row.key, "scan": s.scan_names[1]}
    s.select_edge(None)
    assert s.selected_edge is None


def test_export_writes_results_and_clouds(ran: tuple[Session, Recorder], tmp_path: Path) -> None:
    s, _ = ran
    ok, _ = export_available()
    out = s.export(ExportOptions(out_dir=tmp_path, formats=("ply",), pose_tables=ok))
    names = {p.name for p in out.paths}
    assert {"poses.json", "graph.json", "summary.json"} <= names
    if ok:
        assert out.ok, out.error
        assert any(p.suffix == ".ply" for p in out.paths)
        assert all(p.exists() for p in out.paths)
    else:
        assert isinstance(out.error, ExportUnavailableError) and out.error.hint


def test_engine_session_does_not_import_qt() -> None:
    code = (
        "import sys, engine.app.session, engine.app.pipeline; "
        "bad = [m for m in sys.modules if m.split('.')[0] in ('PySide6', 'pyvista', 'pyvistaqt', 'vtk', "
        "'wednesday_gui')]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)


def test_georeference_needs_global_poses(folder: Path, cache_dir: Path, tmp_path: Path) -> None:
    from engine.core.errors import GeorefError

    s = Session(cache_dir=cache_dir)
    s.open_folder(folder)
    (tmp_path / "t.csv").write_text(f"A,{s.scan_names[0]},0,0,1\nB,{s.scan_names[0]},1,0,1\nC,{s.scan_names[1]},0,1,1\n")
    (tmp_path / "c.txt").write_text("A 0 0 1\nB 1 0 1\nC 0 1 1\n")
    with pytest.raises(GeorefError, match="no global poses") as ei:
        s.georeference(tmp_path / "t.csv", tmp_path / "c.txt")
    assert "Run" in ei.value.hint


def test_export_settings_are_checked_before_anything_is_written(ran: tuple[Session, Recorder], tmp_path: Path) -> None:
    s, _ = ran
    for opts, what in [
        (ExportOptions(out_dir=tmp_path / "inf", formats=("ply",), voxel=float("inf")), "voxel"),
        (ExportOptions(out_dir=tmp_path / "nan", formats=("ply",), voxel=float("nan")), "voxel"),
        (ExportOptions(out_dir=tmp_path / "neither", formats=("ply",), merged=False, per_scan=False), "nothing to export"),
        (ExportOptions(out_dir=tmp_path / "none", formats=(), pose_tables=False, analysis_files=False), "nothing to export"),
    ]:
        out = s.export(opts)
        assert isinstance(out.error, ConfigError) and what in str(out.error), (opts, out.error)
        assert out.error.hint
        assert not opts.out_dir.exists()  # refused before the folder or any analysis file was made


def test_export_warnings_name_an_out_of_date_alignment_and_an_earlier_export(ran: tuple[Session, Recorder],
                                                                            tmp_path: Path) -> None:
    s, _ = ran
    assert s.run_all().ok
    opts = ExportOptions(out_dir=tmp_path / "x", formats=("ply",))
    assert s.export_warnings(opts) == []
    if not export_available()[0]:
        pytest.skip("export not available")
    assert s.export(opts).ok
    warnings = s.export_warnings(opts)
    assert len(warnings) == 1 and "earlier export" in warnings[0] and "merged.ply" in warnings[0]
    row = removable_edge(s)
    s.set_edge_enabled(row.key, False)
    try:
        warnings = s.export_warnings(ExportOptions(out_dir=tmp_path / "y", formats=("ply",)))
        assert len(warnings) == 1 and "out of date" in warnings[0] and "(stale: spanning tree, rotation averaging" in warnings[0]
        # the analysis files alone describe the graph as it is: nothing to warn about
        assert s.export_warnings(ExportOptions(out_dir=tmp_path / "y", formats=(), pose_tables=False)) == []
    finally:
        s.undo()
    assert s.export_warnings(ExportOptions(out_dir=tmp_path / "y", formats=("ply",))) == []


def test_scan_units_are_a_label_that_changes_no_result(ran: tuple[Session, Recorder], tmp_path: Path) -> None:
    s, rec = ran
    assert s.run_all().ok
    status = {r.name: r.status for r in s.stage_rows()}
    poses = s.poses()
    rec.clear()
    s.set_units("mm")
    assert s.units == "mm" and s.config.units == "mm"
    assert {r.name: r.status for r in s.stage_rows()} == status  # nothing to re-run
    assert rec.of("graph"), "the views are told to redraw their lengths"
    import json

    s.write_results(tmp_path)
    assert json.loads((tmp_path / "poses.json").read_text())["units"] == "mm"
    assert "Scan units: mm" in s.undo_text
    s.undo()
    assert s.units == "m" and s.config.units is None
    assert all(np.array_equal(poses[n], s.poses()[n]) for n in poses)
    with pytest.raises(ConfigError, match="units"):
        s.set_units("furlong")


def _fresh(folder: Path, cache_dir: Path, skip: tuple[str, ...] = ()) -> Session:
    s = Session(cache_dir=cache_dir)  # pairs come from the module's cache: no registration runs again
    s.open_folder(folder)
    for stage in skip:
        s.set_skipped(stage, True)
    assert s.run_all().ok
    return s


def _same_poses(a: Session, b: Session) -> bool:
    pa, pb = a.poses(), b.poses()
    return pa.keys() == pb.keys() and all(np.array_equal(pa[n], pb[n]) for n in pa)


def test_a_stage_run_again_or_after_a_skip_gets_the_input_of_a_fresh_run(folder: Path, cache_dir: Path) -> None:
    """The graph's poses from an earlier run never leak into a stage: skipping rotation averaging after a
    full run gives the poses of a run that skipped it from the start, and a stage run again alone gives the
    poses it gave before, bit for bit."""
    s = _fresh(folder, cache_dir)
    full = s.poses()
    s.run_one("translation_averaging")
    assert all(np.array_equal(full[n], s.poses()[n]) for n in full)
    s.set_skipped("rotation_averaging", True)
    assert s.run_all().ok
    assert _same_poses(s, _fresh(folder, cache_dir, skip=("rotation_averaging",)))
    assert not all(np.array_equal(full[n], s.poses()[n]) for n in full)  # the skip changed something
    s.set_skipped("rotation_averaging", False)
    assert s.run_all().ok
    assert all(np.array_equal(full[n], s.poses()[n]) for n in full)
    s.close()


def test_after_pairwise_runs_again_no_edit_brings_the_global_stages_back(folder: Path, cache_dir: Path) -> None:
    s = _fresh(folder, cache_dir)
    s.run_one("pairwise")  # rebuilds the graph: the global stages' results were made from the one before
    row = removable_edge(s)
    s.set_edge_enabled(row.key, False)
    s.undo()
    assert [s.stage_row(st).status for st in GLOBAL] == [StageStatus.STALE] * 4
    s.close()


def test_an_undo_after_saving_the_work_as_a_project_and_reopening_it(folder: Path, cache_dir: Path,
                                                                    tmp_path: Path) -> None:
    s = _fresh(folder, cache_dir)
    path = tmp_path / "kept.wedproj"
    s.new_project(path)
    row = removable_edge(s)
    s.set_edge_enabled(row.key, False)
    s.close()
    s = Session(cache_dir=cache_dir)
    s.open_project(path)
    try:
        assert [s.stage_row(st).status for st in GLOBAL] == [StageStatus.STALE] * 4
        s.undo()
        assert [s.stage_row(st).status for st in GLOBAL] == [StageStatus.DONE] * 4
    finally:
        s.close()


def test_taking_a_rival_placement_enables_its_edges_and_disables_the_cut_as_two_undoable_edits(
        folder: Path, cache_dir: Path) -> None:
    """A contested join's action (the GUI's "Try the rival placement"): its rival edges on as the user's
    decision, the used edges that hold the group now off; undo brings both back."""
    from engine.app.joins import Join

    s = _fresh(folder, cache_dir)
    off = []  # two edges a global stage might have overruled: off for the test
    for _ in range(2):
        off.append(removable_edge(s).key)
        s.set_edge_enabled(off[-1], False)
    cut = removable_edge(s).key  # a used edge that holds the "group" now
    join = Join([cut[0]], [n for n in s.scan_names if n != cut[0]], [cut], "contested", rival_edges=off)
    history = len(s.history)
    s.take_rival_placement(join)
    assert all(s.edge_row(k).enabled and s.edge_row(k).user_set for k in off)
    assert not s.edge_row(cut).enabled
    assert len(s.history) == history + 2
    assert [s.stage_row(st).status for st in GLOBAL] == [StageStatus.STALE] * 4
    s.undo()
    s.undo()
    assert s.edge_row(cut).enabled and not any(s.edge_row(k).enabled for k in off)
    with pytest.raises(ValueError, match="contested"):
        s.take_rival_placement(Join([cut[0]], [], [cut], "unverified"))
