"""Projects in the session model: new/open/save-as/close, moved scans and relocation, autosave, and undo/redo of
every kind of edit across a reopen (the project's edit history is the session's undo history)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from helpers import removable_edge

from engine.app.project import Project
from engine.app.session import NoProjectFileError, ScansMovedError, Session, edit_text, looks_like_project
from engine.core.config import PipelineConfig
from engine.core.errors import ProjectError
from engine.stages.base import StageStatus

pytestmark = pytest.mark.slow



def _config() -> PipelineConfig:
    cfg = PipelineConfig()
    cfg.pairwise.workers = 1
    return cfg


_CACHE: dict[str, Path] = {}


@pytest.fixture(scope="module", autouse=True)
def shared_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One work-file cache for the module: sessions after the first reuse the registered pairs."""
    _CACHE["dir"] = tmp_path_factory.mktemp("cache")
    return _CACHE["dir"]


def _session(_tmp: Path) -> Session:
    return Session(_config(), cache_dir=_CACHE["dir"])


@pytest.fixture(scope="module")
def ran_session(scan_folder: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Session, Path]:
    """A folder session that has run every stage (module-wide; tests copy its state into projects)."""
    tmp = tmp_path_factory.mktemp("ran")
    s = _session(tmp)
    s.open_folder(scan_folder)
    assert s.run_all().ok
    return s, tmp


def _removable_edge(s: Session) -> tuple[str, str]:
    return removable_edge(s).key


def _state(s: Session) -> dict:
    return {
        "poses": s.poses(),
        "edges": {r.key: (r.enabled, r.user_set, r.auto_disabled, r.disabled_reason) for r in s.edge_rows()},
        "status": {r.name: r.status for r in s.stage_rows()},
        "config": s.config.model_dump(mode="json"),
        "history": s.history,
        "redo": s.redo_text,
    }


def _assert_same(a: dict, b: dict) -> None:
    assert a["edges"] == b["edges"]
    assert a["status"] == b["status"]
    assert a["config"] == b["config"]
    assert a["history"] == b["history"]
    assert a["redo"] == b["redo"]
    assert set(a["poses"]) == set(b["poses"])
    for n, T in a["poses"].items():
        np.testing.assert_allclose(b["poses"][n], T, atol=1e-12)


def _reopen(path: Path, tmp: Path, name: str) -> Session:
    s = _session(tmp / name)
    s.open_project(path)
    return s


# --------------------------------------------------------------------------------------- new and open
def test_new_project_after_a_run_then_reopen_restores_everything(scan_folder: Path, tmp_path: Path) -> None:
    s = _session(tmp_path / "s")
    s.open_folder(scan_folder)
    assert s.run_all().ok
    path = tmp_path / "survey.wedproj"
    events: list[str] = []
    s.subscribe(lambda ev, _info: events.append(ev))
    assert s.project_file is None and s.saved_at is None
    assert s.new_project(path) == path
    assert s.project_file == path and looks_like_project(path)
    assert "project" in events and "saved" in events and s.saved_at is not None
    with Project.open(path) as proj:  # a second connection: everything is on disk already
        assert proj.pair_count() == len(s.edge_rows())
        records = proj.stage_records()
        assert all(records[st][0] == "done" and records[st][1] is not None for st in s.stages)
    before = _state(s)
    s.close_project()
    assert s.project_file is None and not s.has_project

    r = _reopen(path, tmp_path, "a")
    try:
        _assert_same(before, _state(r))
        assert r.folder == scan_folder.resolve()
        assert all(st.status == StageStatus.DONE for st in r.stage_rows())
        pw = r.stage_row("pairwise").summary
        assert pw["from_cache"] == pw["candidate_pairs"]  # nothing registered again
        assert r.run_all().stages_run == []  # everything is up to date
    finally:
        r.close_project()
    s.open_folder(scan_folder)
    with pytest.raises(ProjectError, match="exists"):
        s.new_project(path)


def test_every_edit_kind_is_saved_at_once_and_undone_after_a_reopen(scan_folder: Path, tmp_path: Path) -> None:
    s = _session(tmp_path / "s")
    s.open_folder(scan_folder)
    assert s.run_all().ok
    key = _removable_edge(s)
    path = tmp_path / "edits.wedproj"
    s.new_project(path)
    ref = s.scan_names[2]
    s.set_edge_enabled(key, False)
    s.set_reference(ref)
    s.set_disconnected_policy("largest_component")
    s.update_config({"rotation_averaging": {"kernel": "huber"}})
    s.set_skipped("translation_reestimation", True)
    third = [k for k in (r.key for r in s.edge_rows() if r.enabled) if k != key][:2]
    s.set_edges_enabled(third, False)  # several edges: one edit
    assert len(s.history) == 6
    # autosave: another connection sees every edit, the edge states and the config at once
    with Project.open(path) as proj:
        kinds = [e[2] for e in proj.edits()]
        assert kinds == ["edge_enabled", "reference", "policy", "parameters", "stage_skipped", "edges_enabled"]
        cfg = proj.load_config()
        assert cfg.reference_scan == ref and cfg.disconnected == "largest_component"
        assert cfg.rotation_averaging.kernel == "huber" and cfg.skip == ["translation_reestimation"]
        _nodes, edges = proj.graph_state()
        assert not any(edges[k]["enabled"] for k in [key, *third] if k in edges)
    before = _state(s)
    s.close_project()

    r = _reopen(path, tmp_path, "r")
    try:
        _assert_same(before, _state(r))
        assert r.can_undo and r.undo_text == "Disable 2 edges" and not r.can_redo
        assert r.stage_row("translation_reestimation").status == StageStatus.SKIPPED
        # undo each kind, in reverse order, after the restart
        assert r.undo() == "Disable 2 edges"
        assert all(r.edge_row(k).enabled for k in third)
        assert r.undo() == "Skip translation re-estimation"
        assert r.stage_row("translation_reestimation").status != StageStatus.SKIPPED
        assert r.config.skip == []
        assert "parameters" in r.undo()
        assert r.config.rotation_averaging.kernel == "cauchy"
        assert r.undo() == "Continue with the largest group"
        assert r.config.disconnected == "error"
        assert r.undo() == f"Reference scan {ref}"
        assert r.config.reference_scan is None and r.reference == r.scan_names[0]
        assert r.undo().startswith("Disable edge")
        assert r.edge_row(key).enabled and not r.can_undo
        assert r.config.model_dump(mode="json") == _config().model_dump(mode="json")
        assert r.stage_row("pairwise").status == StageStatus.DONE
        # redo two of them, then restart again: the project holds exactly that
        assert r.redo().startswith("Disable edge")
        assert r.redo() == f"Reference scan {ref}"
        mid = _state(r)
    finally:
        r.close_project()
    q = _reopen(path, tmp_path, "q")
    try:
        _assert_same(mid, _state(q))
        assert not q.edge_row(key).enabled and q.config.reference_scan == ref
        assert q.redo_text == "Continue with the largest group"
        # a new edit drops what could be redone
        q.set_reference(None)
        assert not q.can_redo and len(q.history) == 3
        out = q.run_all()
        assert out.ok and "pairwise" not in out.stages_run
        assert all(st.status == StageStatus.DONE for st in q.stage_rows())
        done = _state(q)
    finally:
        q.close_project()
    z = _reopen(path, tmp_path, "z")
    try:
        _assert_same(done, _state(z))
    finally:
        z.close_project()


def test_memory_history_goes_into_the_new_project(scan_folder: Path, tmp_path: Path) -> None:
    s = _session(tmp_path)
    s.open_folder(scan_folder)
    assert s.run_all().ok
    key = _removable_edge(s)
    s.set_edge_enabled(key, False)
    s.set_reference(s.scan_names[1])
    s.set_skipped("translation_reestimation", True)
    s.undo()  # the skip can be redone
    assert s.history == [f"Disable edge {key[0]} – {key[1]}", f"Reference scan {s.scan_names[1]}"]
    assert s.redo_text == "Skip translation re-estimation"
    path = tmp_path / "carried.wedproj"
    s.new_project(path)
    assert s.history == [f"Disable edge {key[0]} – {key[1]}", f"Reference scan {s.scan_names[1]}"]
    assert s.redo_text == "Skip translation re-estimation"
    s.close_project()
    r = _reopen(path, tmp_path, "r")
    try:
        assert r.redo() == "Skip translation re-estimation"
        assert r.stage_row("translation_reestimation").status == StageStatus.SKIPPED
        r.undo()
        r.undo()
        assert r.undo().startswith("Disable edge") and r.edge_row(key).enabled
    finally:
        r.close_project()


# ------------------------------------------------------------------------------- moved and changed scans
def test_moved_scans_are_a_typed_error_and_relocation_reopens(scan_folder: Path, tmp_path: Path) -> None:
    folder = tmp_path / "scans"
    shutil.copytree(scan_folder, folder)
    s = _session(tmp_path / "s")
    s.open_folder(folder)
    assert s.run_all().ok
    key = _removable_edge(s)
    path = tmp_path / "moved.wedproj"
    s.new_project(path)
    s.set_edge_enabled(key, False)
    before = _state(s)
    s.close_project()
    moved = tmp_path / "elsewhere"
    folder.rename(moved)

    r = _session(tmp_path / "r")
    r.open_folder(moved)  # something open already: a failed open keeps it
    with pytest.raises(ScansMovedError) as info:
        r.open_project(path)
    err = info.value
    assert isinstance(err, ProjectError) and err.path == path and err.hint
    assert {p.problem for p in err.problems} == {"missing"} and len(err.problems) == len(before["poses"])
    assert err.folder == folder.resolve()
    assert r.folder == moved and r.project_file is None and r.pending_relocation is err
    # a folder without the scans: still missing
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ScansMovedError):
        r.relocate_project(empty)
    assert r.project_file is None
    assert r.relocate_project(moved) == path
    try:
        assert r.project_file == path and r.folder == moved.resolve() and r.pending_relocation is None
        _assert_same(before, _state(r))
        assert all(Path(row.source_path).parent == moved.resolve() for row in r.scan_rows())
        assert r.undo().startswith("Disable edge")  # the history came along
        # relocating the open project to a folder without its scans changes nothing
        with pytest.raises(ScansMovedError):
            r.relocate_project(empty)
        assert r.project_file == path and r.has_project and r.folder == moved.resolve()
        with Project.open(path) as proj:
            assert proj.scan_folder == moved.resolve()
    finally:
        r.close_project()
    # a changed file is reported as changed (put back as it was, the project opens)
    victim = sorted(moved.glob("*.ply"))[1]
    original = victim.read_bytes()
    data = bytearray(original)
    data[-5] ^= 0xFF
    victim.write_bytes(bytes(data))
    t = _session(tmp_path / "t")
    with pytest.raises(ScansMovedError) as info:
        t.open_project(path)
    assert [(p.name, p.problem) for p in info.value.problems] == [(victim.name, "changed")]
    victim.write_bytes(original)
    t.relocate_project(moved)
    assert t.project_file == path
    t.close_project()


def test_relocate_without_a_project_is_refused(tmp_path: Path) -> None:
    with pytest.raises(NoProjectFileError):
        _session(tmp_path).relocate_project(tmp_path)


# ------------------------------------------------------------------------------------ save as, errors
def test_save_as_goes_on_in_the_copy(scan_folder: Path, tmp_path: Path) -> None:
    s = _session(tmp_path / "s")
    s.open_folder(scan_folder)
    assert s.run_all().ok
    first = tmp_path / "first.wedproj"
    # without a project, save-as creates one
    assert s.save_project_as(first) == first and s.project_file == first
    s.set_reference(s.scan_names[1])
    second = tmp_path / "sub" / "second.wedproj"
    second.parent.mkdir()
    assert s.save_project_as(second) == second
    assert s.project_file == second
    s.set_reference(s.scan_names[2])
    with Project.open(first) as a, Project.open(second) as b:
        assert len(a.edits()) == 1 and len(b.edits()) == 2
        assert a.load_config().reference_scan == s.scan_names[1]
        assert b.load_config().reference_scan == s.scan_names[2]
    with pytest.raises(ProjectError, match="exists"):
        s.save_project_as(first)
    assert s.save_project_as(first, overwrite=True) == first
    with Project.open(first) as a:
        assert len(a.edits()) == 2
    assert s.save_project_as(first) == first  # itself: nothing to do, everything is saved
    s.close_project()


def test_files_that_are_not_projects_are_refused_and_the_session_keeps_its_folder(
    scan_folder: Path, tmp_path: Path
) -> None:
    s = _session(tmp_path)
    s.open_folder(scan_folder)
    bogus = tmp_path / "bogus.wedproj"
    bogus.write_text("not a database")
    with pytest.raises(ProjectError):
        s.open_project(bogus)
    with pytest.raises(ProjectError, match="no such project"):
        s.open_project(tmp_path / "nothing.wedproj")
    assert s.folder == scan_folder and s.project_file is None and not s.busy
    assert looks_like_project(bogus) and not looks_like_project(next(scan_folder.glob("*.ply")))


def test_write_report_from_the_session(ran_session, tmp_path: Path) -> None:  # noqa: ANN001
    s, _ = ran_session
    paths = s.write_report(tmp_path / "report", pdf=True)
    assert [p.name for p in paths] == ["report.html", "report.pdf"]
    html = paths[0].read_text()
    assert "translation_averaging" in html or "translation averaging" in html.lower()
    assert paths[1].stat().st_size > 1000 and not s.busy


def test_unknown_edit_kind_is_refused_by_name(scan_folder: Path, tmp_path: Path) -> None:
    r = _session(tmp_path)
    r.open_folder(scan_folder)
    path = tmp_path / "future.wedproj"
    r.new_project(path)
    r.project.push_edit("future_kind", {"x": 1})
    r._emit_history()
    assert r.undo_text == "Change future_kind"
    with pytest.raises(ProjectError, match="future_kind"):
        r.undo()
    assert not r.can_undo and r.can_redo  # consumed: the edits before it can still be undone
    r.close_project()


def test_edit_texts() -> None:
    assert edit_text("edge_enabled", {"source": "a", "target": "b", "enabled": False}) == "Disable edge a – b"
    assert edit_text("edges_enabled", {"enabled": True, "edges": [{}, {}]}) == "Enable 2 edges"
    assert edit_text("reference", {"after": {"reference_scan": None}}) == "Reference scan (first scan)"
    assert edit_text("parameters", {"text": "Reset x"}) == "Reset x"


# ------------------------------------------------------------------------- the engine side of the new kinds
def test_pipeline_undo_redo_of_every_kind_after_a_restart(scan_folder: Path, tmp_path: Path) -> None:
    """``Pipeline.undo``/``redo`` replay each recorded kind (engine level, without the session)."""
    from engine.app.pipeline import EDIT_KINDS, Pipeline
    from engine.app.project import load_pipeline, new_project
    from engine.io import read_folder

    pipe = Pipeline(read_folder(scan_folder).scans, _config(), work_dir=tmp_path / "w1")
    seen: list[str] = []
    pipe.subscribe(lambda ev, info: seen.append(info["kind"]) if ev == "edit" else None)
    proj = new_project(tmp_path / "k.wedproj", pipe, scan_folder)
    pipe.run()
    names = list(pipe.info)
    keys = [e.key for e in pipe.graph.enabled_edges()][:2]
    assert pipe.edit_config({"reference_scan": names[1]}, "reference", "ref")
    assert not pipe.edit_config({"reference_scan": names[1]}, "reference")  # no change, no edit
    assert pipe.edit_config({"disconnected": "largest_component"}, "policy")
    assert pipe.edit_config({"translation_averaging": {**pipe.config.translation_averaging.model_dump(),
                                                       "max_iterations": 7}})
    pipe.set_stage_skipped("translation_reestimation", True, record=True)
    pipe.set_edges_enabled(keys, False)
    assert [e[2] for e in proj.edits()] == ["reference", "policy", "parameters", "stage_skipped", "edges_enabled"]
    assert seen == [e[2] for e in proj.edits()] and set(seen) <= set(EDIT_KINDS)
    with pytest.raises(ValueError):
        pipe.edit_config({"seed": 1}, "no_such_kind")
    proj.close()

    with Project.open(tmp_path / "k.wedproj") as p2:
        q = load_pipeline(p2, work_dir=tmp_path / "w2")
        assert not any(q.graph.edge(*k).enabled for k in keys)
        assert q.status["translation_reestimation"] == StageStatus.SKIPPED
        assert q.undo() and all(q.graph.edge(*k).enabled for k in keys)
        assert q.undo() and q.status["translation_reestimation"] == StageStatus.STALE and q.config.skip == []
        assert q.undo() and q.config.translation_averaging.max_iterations != 7
        assert q.undo() and q.config.disconnected == "error"
        assert q.undo() and q.config.reference_scan is None
        assert not q.undo()
        assert q.redo() and q.config.reference_scan == names[1]
        assert q.redo() and q.config.disconnected == "largest_component"
        assert q.redo() and q.config.translation_averaging.max_iterations == 7
        assert q.redo() and q.status["translation_reestimation"] == StageStatus.SKIPPED
        assert q.redo() and not any(q.graph.edge(*k).enabled for k in keys)
        assert not q.redo()
        assert p2.load_config().translation_averaging.max_iterations == 7  # replays are saved too
    # without a project, undo/redo stay the session's business: the pipeline only announces edits
    free = Pipeline(read_folder(scan_folder).scans, _config(), work_dir=tmp_path / "w3")
    assert free.edit_config({"seed": 5}) and not free.undo()
    free.apply_edit("parameters", {"before": {"seed": 0}, "after": {"seed": 5}}, undo=True)
    assert free.config.seed == 0


def test_a_rejected_pair_enabled_by_hand_is_kept_everywhere(tmp_path: Path) -> None:
    """Enabling a pair that verification rejected is the user's override: it is used, gets residuals, can be
    the worst edge, and survives a branch, a pairwise re-run, a project reopen and undo/redo."""
    from engine.synthetic import make_dataset, save_dataset

    folder = tmp_path / "chain"
    save_dataset(make_dataset(kind="room", n_scans=5, seed=5, points_per_scan=5000, overlap="chain",
                              overlap_range=(0.4, 0.8)), folder)
    s = Session(_config(), cache_dir=tmp_path / "cache")
    s.open_folder(folder)
    assert s.run_all().ok
    rejected = [r for r in s.edge_rows() if not r.accepted]
    assert rejected, "the chain has no rejected pair"
    key = rejected[0].key
    s.set_edge_enabled(key, True)
    assert s.run_all().ok
    row = next(r for r in s.edge_rows() if r.key == key)
    assert row.enabled and row.state == "enabled" and row.why.startswith("override: verification rejected it")
    assert "translation_averaging" in row.residuals
    assert key in [r.key for r in s.worst_edges(100)]
    assert s.pipeline.branch().graph.edge(*key).enabled

    # a pairwise re-run keeps the user's decision
    s.pipeline.run_stage("pairwise")
    e = s.pipeline.graph.edge(*key)
    assert e.enabled and e.user_set and not e.accepted

    path = s.new_project(tmp_path / "override.wedproj")
    s.close()
    s2 = _session(tmp_path)
    s2.open_project(path)
    e = s2.pipeline.graph.edge(*key)
    assert e.enabled and e.user_set and not e.accepted
    assert s2.undo() is not None
    assert not s2.pipeline.graph.edge(*key).enabled
    assert s2.redo() is not None
    assert s2.pipeline.graph.edge(*key).enabled
    s2.close()


def test_the_georeference_file_is_remembered_for_the_scans_and_by_the_project(scan_folder: Path,
                                                                              tmp_path: Path) -> None:
    s = _session(tmp_path / "s")
    s.open_folder(scan_folder)
    assert s.remembered_georeference() is None
    geo = tmp_path / "site" / "georef.json"
    geo.parent.mkdir()
    geo.write_text("{}")  # only offered, never read here (an export checks it)
    s.remember_georeference(geo)
    assert s.remembered_georeference() == geo.resolve()
    path = tmp_path / "survey.wedproj"
    s.new_project(path)  # a folder session's georeference goes into the new project
    s.close_project()
    s.open_folder(scan_folder)  # another session on the folder: nothing is offered
    assert s.remembered_georeference() is None
    r = _reopen(path, tmp_path, "a")
    try:
        assert r.remembered_georeference() == geo.resolve()
        geo.unlink()  # a file that is gone is not offered; the CLI's default beside the project is
        assert r.remembered_georeference() is None
        beside = path.with_name("survey.georef.json")
        beside.write_text("{}")
        assert r.remembered_georeference() == beside
        other = tmp_path / "other.json"
        other.write_text("{}")
        r.remember_georeference(other)  # saved in this session: first
        assert r.remembered_georeference() == other.resolve()
    finally:
        r.close_project()
    with Project.open(path, read_only=True) as proj:
        assert proj.meta()["georef_file"] == str(other.resolve())


@pytest.mark.parametrize("with_project", [True, False])
def test_undo_is_not_refused_for_edges_the_spanning_tree_turned_off(scan_folder: Path, tmp_path: Path,
                                                                    with_project: bool) -> None:
    """The user enables an edge; the spanning tree then turns off the scan's other edges (here: set as it
    would). Undoing the enable must not be refused as "disconnected": the spanning tree decides those edges
    again when it runs. An undo that is refused (the other edges turned off by the user) changes nothing,
    the history included."""
    from engine.core.errors import DisconnectedGraphError

    s = _session(tmp_path)
    s.open_folder(scan_folder)
    assert s.run_all().ok
    if with_project:
        s.new_project(tmp_path / "p.wedproj")
    graph = s.pipeline.graph
    ref = s.pipeline._reference()
    scan = next(n for n in s.scan_names if n != ref)
    mine, *others = [e for e in graph.edges if scan in e.key]
    assert others
    s.set_edge_enabled(mine.key, False)
    s.set_edge_enabled(mine.key, True)
    for e in others:  # what the spanning tree does to edges it finds inconsistent
        e.enabled, e.auto_disabled, e.user_set, e.disabled_reason = False, True, False, "inconsistent"
    history = s.history
    assert s.undo() is not None  # refused before: "pose graph is disconnected"
    assert not graph.edge(*mine.key).enabled and s.history != history
    assert s.run_all().ok  # the spanning tree takes its decisions again: the scan stays aligned
    assert scan in graph.included_names() and any(e.enabled for e in others)

    assert s.redo() is not None and graph.edge(*mine.key).enabled
    for e in others:  # now the user's own decisions: undoing the enable would cut the scan off
        e.enabled, e.auto_disabled, e.user_set, e.disabled_reason = False, False, True, "disabled by the user"
    history, redo = s.history, s.redo_text
    with pytest.raises(DisconnectedGraphError):
        s.undo()
    assert graph.edge(*mine.key).enabled and s.history == history and s.redo_text == redo
