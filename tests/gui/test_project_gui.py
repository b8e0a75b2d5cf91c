"""Projects in the window: create one from the sample, run, disable an edge, close the window; a new window
opens the project with everything as it was (edge and stage states, poses, undo history); moved scans are
offered for relocation; the report; ``wednesday-gui PROJECT.wedproj``."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("PySide6.QtWidgets", reason="GUI tests need PySide6 (pip install -r requirements/gui.txt)")
pytest.importorskip("pyvistaqt", reason="GUI tests need pyvistaqt (pip install -r requirements/gui.txt)")

from gui_helpers import REPO, close_window, make_window, stage_texts  # noqa: E402
from helpers import GLOBAL, close_elsewhere, project_held_elsewhere  # noqa: E402
from PySide6 import QtGui  # noqa: E402

from engine.app.session import ScansMovedError, Session  # noqa: E402
from engine.stages.base import StageStatus  # noqa: E402


def removable_edge(s: Session) -> tuple[str, str]:
    """The worst enabled edge whose removal keeps the graph connected (found without changing anything)."""
    g = s.pipeline.graph
    enabled = [e for e in g.edges if e.enabled]
    for row in s.worst_edges(100):
        others = [e for e in enabled if e.key != row.key]
        if len(g.components(others)) == 1:
            return row.key
    pytest.skip("every edge of the sample is a bridge")


def answer_dialogs(w, directory: Path | None = None, open_file: Path | None = None,  # noqa: ANN001
                   save_file: Path | None = None) -> None:
    """What the user picks in the file dialogs (the controller asks through these three methods)."""
    c = w.controller
    c.choose_directory = lambda *_a: str(directory) if directory else ""
    c.choose_open_file = lambda *_a: str(open_file) if open_file else ""
    c.choose_save_file = lambda *_a: str(save_file) if save_file else ""


def test_project_survives_closing_the_window(qapp, qtbot, sample_folder: Path, tmp_path: Path) -> None:  # noqa: ANN001
    path = tmp_path / "survey.wedproj"
    w = make_window(qapp)
    try:
        assert w.saved.text() == "" and not w.actions["close_project"].isEnabled()
        # New Project… with nothing open: the scan folder first, then the project file
        answer_dialogs(w, directory=sample_folder, save_file=path)
        with qtbot.waitSignal(w.controller.project_opened, timeout=300_000):
            w.actions["new_project"].trigger()
        s = w.session
        assert s.project_file == path and path.is_file()
        assert path.name in w.windowTitle() and "saved" in w.saved.text()
        assert w.actions["close_project"].isEnabled() and w.actions["relocate"].isEnabled()
        with qtbot.waitSignal(w.controller.run_finished, timeout=600_000) as blocker:
            w.actions["run_all"].trigger()
        assert blocker.args[0].ok, blocker.args[0].error
        qtbot.waitUntil(lambda: not w.controller.busy, timeout=10_000)
        key = removable_edge(s)
        assert w.controller.set_edge_enabled(key, False)
        assert w.controller.set_reference(s.scan_names[1])
        assert "saved" in w.saved.text()
        assert w.actions["undo"].isEnabled() and "Reference scan" in w.actions["undo"].text()
        texts = stage_texts(w)
        assert texts["pairwise"] == "done" and all(texts[st] == "stale" for st in GLOBAL)
        poses = s.poses()
        edges = {r.key: r.enabled for r in s.edge_rows()}
        history = s.history
    finally:
        close_window(qapp, w)  # closes the project: nothing to save, it is all in the file

    w2 = make_window(qapp)
    try:
        answer_dialogs(w2, open_file=path)
        with qtbot.waitSignal(w2.controller.project_opened, timeout=300_000):
            w2.actions["open_project"].trigger()
        s2 = w2.session
        assert s2.project_file == path and path.name in w2.windowTitle() and "saved" in w2.saved.text()
        # everything came back: edge states, stage states, poses, the undo history
        assert {r.key: r.enabled for r in s2.edge_rows()} == edges and not s2.edge_row(key).enabled
        assert stage_texts(w2) == texts
        assert s2.history == history and s2.reference == s2.scan_names[1]
        for n, T in poses.items():
            np.testing.assert_allclose(s2.poses()[n], T, atol=1e-12)
        assert w2.edge_table.model.rowCount() == len(edges)
        assert len(w2.scene.scan_actors) == len(poses)
        row = next(i for i, r in enumerate(w2.edge_table.model.rows) if r.key == key)
        assert w2.edge_table.model.rows[row].state == "disabled"
        # undo across the restart, from the Edit menu
        assert w2.actions["undo"].isEnabled() and "Reference scan" in w2.actions["undo"].text()
        w2.actions["undo"].trigger()
        assert s2.reference == s2.scan_names[0]
        assert "Disable edge" in w2.actions["undo"].text()
        w2.actions["undo"].trigger()
        assert s2.edge_row(key).enabled
        assert w2.actions["redo"].isEnabled()
        w2.actions["redo"].trigger()
        assert not s2.edge_row(key).enabled
        # re-optimise: pairwise is not registered again
        with qtbot.waitSignal(w2.controller.run_finished, timeout=600_000) as blocker:
            w2.actions["run_all"].trigger()
        out = blocker.args[0]
        assert out.ok and out.stages_run == GLOBAL, out.stages_run
        qtbot.waitUntil(lambda: not w2.controller.busy, timeout=10_000)
        assert set(stage_texts(w2).values()) == {"done"}
        # the report, from the File menu (in the worker thread)
        report = tmp_path / "report"
        answer_dialogs(w2, directory=report)
        with qtbot.waitSignal(w2.controller.report_finished, timeout=300_000) as blocker:
            w2.actions["report"].trigger()
        paths = blocker.args[0]
        assert [p.name for p in paths] == ["report.html", "report.pdf"]
        assert all(p.is_file() and p.stat().st_size > 1000 for p in paths)
        assert "report.html" in w2.statusBar().currentMessage()
        # the project is in the recent list
        w2._fill_recent_projects()
        assert any(a.text() == str(path.resolve()) for a in w2.recent_projects_menu.actions())
        # Save Project As… goes on in the copy; Close Project empties the window
        copy = tmp_path / "copy.wedproj"
        answer_dialogs(w2, save_file=copy)
        with qtbot.waitSignal(w2.controller.project_opened, timeout=60_000):
            w2.actions["save_project_as"].trigger()
        assert s2.project_file == copy and copy.name in w2.windowTitle()
        w2.actions["close_project"].trigger()
        assert s2.project_file is None and not s2.has_project and w2.windowTitle() == "Wednesday"
        assert w2.saved.text() == "" and not w2.actions["close_project"].isEnabled()
    finally:
        close_window(qapp, w2)

    # the command line opens a project file like a folder: wednesday-gui PROJECT.wedproj
    png = tmp_path / "shot.png"
    env = dict(os.environ)
    env.pop("WEDNESDAY_GUI_SETTINGS", None)
    proc = subprocess.run(
        [sys.executable, "-m", "wednesday_gui.app", str(path), "--screenshot", str(png), "--size", "1280x800"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "opened project" in proc.stderr and png.is_file()
    assert QtGui.QImage(str(png)).width() == 1280


def test_moved_scans_are_offered_for_relocation(qapp, qtbot, sample_folder: Path, tmp_path: Path) -> None:  # noqa: ANN001
    folder = tmp_path / "scans"
    shutil.copytree(sample_folder, folder)
    path = tmp_path / "moved.wedproj"
    s = Session(cache_dir=tmp_path / "cache")
    s.open_folder(folder)
    s.new_project(path)
    s.set_reference(s.scan_names[2])
    s.close_project()
    moved = tmp_path / "moved-scans"
    folder.rename(moved)

    w = make_window(qapp, cache_dir=tmp_path / "cache")
    try:
        with qtbot.waitSignal(w.controller.project_failed, timeout=120_000) as blocker:
            assert w.open_folder(path)  # what `wednesday-gui PROJECT` calls: a project file opens as a project
        err = blocker.args[0]
        assert isinstance(err, ScansMovedError) and {p.problem for p in err.problems} == {"missing"}
        box = w.controller.last_box
        assert box is not None and box.isVisible()
        assert box.property("fixes")[0] == "Relocate scans…"
        assert "moved or changed" in box.text() and err.problems[0].name in box.informativeText()
        assert w.actions["relocate"].isEnabled() and not w.session.has_project
        # the user presses Relocate scans… and picks the folder the scans are in now
        answer_dialogs(w, directory=moved)
        with qtbot.waitSignal(w.controller.project_opened, timeout=300_000):
            assert w.controller.trigger_fix("Relocate scans…")
        s2 = w.session
        assert s2.project_file == path and s2.folder == moved.resolve() and s2.pending_relocation is None
        assert all(Path(r.source_path).parent == moved.resolve() for r in s2.scan_rows())
        assert s2.reference == s2.scan_names[2] and "Reference scan" in w.actions["undo"].text()
        assert all(r.status == StageStatus.PENDING for r in s2.stage_rows())
        assert w.scan_list.tree.topLevelItemCount() == len(s2.scan_names)
        assert path.name in w.windowTitle()
        # a project that cannot be relocated there says so again, with the same offer
        with qtbot.waitSignal(w.controller.project_failed, timeout=120_000) as blocker:
            w.controller.relocate(tmp_path / "cache")
        assert isinstance(blocker.args[0], ScansMovedError)
        assert w.controller.last_box.property("fixes")[0] == "Relocate scans…"
        assert s2.project_file == path  # the open project is kept
    finally:
        close_window(qapp, w)


def test_a_project_open_in_another_program_is_refused_by_name(qapp, qtbot, sample_folder: Path,  # noqa: ANN001
                                                               tmp_path: Path) -> None:
    from engine.core.errors import ProjectLockedError

    path = tmp_path / "shared.wedproj"
    s = Session(cache_dir=tmp_path / "cache")
    s.open_folder(sample_folder)
    s.new_project(path)
    s.close_project()
    w = make_window(qapp, cache_dir=tmp_path / "cache")
    try:
        with project_held_elsewhere(path) as other:
            with qtbot.waitSignal(w.controller.project_failed, timeout=120_000) as blocker:
                assert w.open_folder(path)
            assert isinstance(blocker.args[0], ProjectLockedError)
            box = w.controller.last_box
            assert box is not None and box.isVisible()
            text = box.text() + box.informativeText()
            assert f"open in another Wednesday (pid {other.pid}" in text and "Close the project there first" in text
            assert not w.session.has_project
            box.close()
            close_elsewhere(other)  # the other program closes it: now it opens here
        with qtbot.waitSignal(w.controller.project_opened, timeout=300_000):
            assert w.open_folder(path)
        assert w.session.project_file == path
    finally:
        close_window(qapp, w)


def test_unsaved_work_is_not_dropped_without_asking(qapp, qtbot, sample_folder: Path, tmp_path: Path) -> None:  # noqa: ANN001
    """An aligned folder with an edit and no project: opening another folder or closing the window asks
    first. Cancel keeps everything; Save as Project… writes the project, then goes on."""
    w = make_window(qapp)
    asked: list[str] = []
    answer = [""]

    def choose(name: str) -> str:
        asked.append(name)
        return answer[0]

    try:
        with qtbot.waitSignal(w.controller.opened, timeout=300_000):
            w.open_folder(sample_folder)
        assert not w.session.unsaved_work  # read, nothing run: nothing to lose
        with qtbot.waitSignal(w.controller.run_finished, timeout=600_000):
            w.actions["run_all"].trigger()
        qtbot.waitUntil(lambda: not w.controller.busy, timeout=10_000)
        key = removable_edge(w.session)
        assert w.controller.set_edge_enabled(key, False)
        assert w.session.unsaved_work
        w.controller.choose_unsaved = choose
        # cancel: another folder does not open, the window does not close, the edit is still there
        assert not w.open_folder(tmp_path)
        assert not w.close() and w.isVisible()
        assert asked == [sample_folder.name] * 2
        assert w.session.folder == sample_folder and not w.session.edge_row(key).enabled
        # save: the project file is written (the file dialog's answer), then the window closes
        path = tmp_path / "kept.wedproj"
        answer_dialogs(w, save_file=path)
        answer[0] = "save"
        with qtbot.waitSignal(w.controller.project_opened, timeout=300_000):
            assert not w.close()
        qtbot.waitUntil(lambda: not w.isVisible(), timeout=30_000)
        assert len(asked) == 3
    finally:
        close_window(qapp, w)
    s = Session(cache_dir=tmp_path / "c")
    s.open_project(path, read_only=True)
    try:
        assert not s.edge_row(key).enabled and s.history
    finally:
        s.close()
