"""Window-level workflows on fresh windows: cancel a run (and keep working), folders that cannot be used,
drag and drop, remembered geometry, and the ``--screenshot`` command line."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("PySide6.QtWidgets", reason="GUI tests need PySide6 (pip install -r requirements/gui.txt)")
pytest.importorskip("pyvistaqt", reason="GUI tests need pyvistaqt (pip install -r requirements/gui.txt)")

from gui_helpers import REPO, close_window, make_window  # noqa: E402
from PySide6 import QtCore, QtGui, QtWidgets  # noqa: E402

from engine.stages.base import StageStatus  # noqa: E402


def test_cancel_a_run_and_keep_working(qapp, qtbot, sample_folder: Path, tmp_path: Path) -> None:  # noqa: ANN001
    w = make_window(qapp, cache_dir=tmp_path)  # a cache of its own: pairwise really runs
    try:
        with qtbot.waitSignal(w.controller.opened, timeout=120_000):
            w.open_folder(sample_folder)
        seen: dict[str, int] = {}

        def on_event(event: str, info: dict) -> None:
            if event == "progress" and info["task"] == "pairwise":
                seen["done"] = max(seen.get("done", 0), int(info["done"]))

        w.controller.bridge.event.connect(on_event)
        w.actions["run_all"].trigger()
        assert w.controller.busy
        qtbot.waitUntil(lambda: w.cancel_btn.isVisible() and w.progress.isVisible(), timeout=10_000)
        assert not w.actions["run_all"].isEnabled() and w.actions["cancel"].isEnabled()
        # the window stays responsive while the worker runs: timers fire, views react
        t0 = time.monotonic()
        fired = []
        QtCore.QTimer.singleShot(0, lambda: fired.append(time.monotonic() - t0))
        qtbot.waitUntil(lambda: bool(fired), timeout=2000)
        assert fired[0] < 1.0
        w.controller.select_scan(w.session.scan_names[1])
        assert w.scan_list.tree.selectedItems()[0].text(0) == w.session.scan_names[1]
        # edits are refused while running, with a message instead of a crash
        assert not w.controller.set_edge_enabled(("a", "b"), False)
        qtbot.waitUntil(lambda: seen.get("done", 0) >= 1, timeout=300_000)
        with qtbot.waitSignal(w.controller.run_finished, timeout=120_000) as blocker:
            qtbot.mouseClick(w.cancel_btn, QtCore.Qt.MouseButton.LeftButton)
        out = blocker.args[0]
        assert out.cancelled and out.error is None
        qtbot.waitUntil(lambda: not w.cancel_btn.isVisible(), timeout=5000)
        assert not w.progress.isVisible()
        assert "Cancelled" in w.statusBar().currentMessage()
        statuses = {r.name: r.status for r in w.session.stage_rows()}
        assert StageStatus.RUNNING not in statuses.values() and statuses["pairwise"] == StageStatus.PENDING
        assert w.actions["run_all"].isEnabled() and not w.actions["cancel"].isEnabled()
        # still works: another run finishes and reuses the pairs registered before the cancel
        w.set_color_mode("residual")
        with qtbot.waitSignal(w.controller.run_finished, timeout=600_000) as blocker:
            w.actions["run_all"].trigger()
        assert blocker.args[0].ok
        assert w.session.stage_row("pairwise").summary["from_cache"] >= 1
    finally:
        close_window(qapp, w)


def test_folders_that_cannot_be_aligned(qapp, qtbot, sample_folder: Path, tmp_path: Path) -> None:  # noqa: ANN001
    w = make_window(qapp, cache_dir=tmp_path / "cache")
    try:
        scans = sorted(p for p in sample_folder.iterdir() if p.suffix in (".pcd", ".ply"))
        one = tmp_path / "one"
        one.mkdir()
        shutil.copy(scans[0], one)
        with qtbot.waitSignal(w.controller.error_reported, timeout=60_000) as blocker:
            w.open_folder(one)
        rep = blocker.args[0]
        assert rep.title == "Not enough scans" and "found 1" in rep.text and rep.hint
        assert "Open another folder…" in w.controller.last_box.property("fixes")
        w.controller.last_box.close()
        assert not w.session.has_project and w.actions["open"].isEnabled()

        # one unreadable file among good ones: a warning naming it, the others load
        mixed = tmp_path / "mixed"
        mixed.mkdir()
        for p in scans[:2]:
            shutil.copy(p, mixed)
        (mixed / "broken.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nend_header\n1\n")
        with qtbot.waitSignal(w.controller.opened, timeout=60_000):
            # drag and drop: the folder dropped on the window opens
            mime = QtCore.QMimeData()
            mime.setUrls([QtCore.QUrl.fromLocalFile(str(mixed))])
            assert w._dropped_folder(mime) == mixed  # what dragEnterEvent accepts
            drop = QtGui.QDropEvent(QtCore.QPointF(50, 50), QtCore.Qt.DropAction.CopyAction, mime,
                                    QtCore.Qt.MouseButton.LeftButton, QtCore.Qt.KeyboardModifier.NoModifier)
            w.dropEvent(drop)
        assert len(w.session.scan_names) == 2
        box = w.controller.last_box
        assert box is not None and "could not be read" in box.text() and "broken.ply" in box.informativeText()
        assert w.scan_list.tree.topLevelItemCount() == 2
        assert "Wednesday — mixed" == w.windowTitle()
        # the folder went into the recent list
        w._fill_recent()
        assert any(a.text() == str(mixed.resolve()) for a in w.recent_menu.actions())
    finally:
        close_window(qapp, w)


def test_window_geometry_is_remembered(qapp, qtbot) -> None:  # noqa: ANN001
    w = make_window(qapp)
    w.resize(800, 570)  # within the 800x600 screen pytest-xvfb starts by default
    w.docks["log"].raise_()
    qapp.processEvents()
    size = w.size()
    close_window(qapp, w)
    w2 = make_window(qapp, restore=True)
    try:
        assert w2.size() == size
        assert w2.docks["log"].isVisible() and not w2.docks["log"].visibleRegion().isEmpty()
    finally:
        close_window(qapp, w2)


def test_screenshot_command_line(sample_folder: Path, tmp_path: Path) -> None:
    png = tmp_path / "shot.png"
    env = dict(os.environ)
    env.pop("WEDNESDAY_GUI_SETTINGS", None)  # --screenshot picks a temporary settings file itself
    proc = subprocess.run(
        [sys.executable, "-m", "wednesday_gui.app", str(sample_folder), "--run", "--screenshot", str(png),
         "--size", "1280x800"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert png.is_file()
    img = QtGui.QImage(str(png))
    assert (img.width(), img.height()) == (1280, 800)
    assert "screenshot saved" in proc.stderr


def test_app_reports_missing_folder_argument() -> None:
    proc = subprocess.run([sys.executable, "-m", "wednesday_gui.app", "--screenshot", "x.png"],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "needs a FOLDER" in proc.stderr


_ = QtWidgets  # the QApplication comes from pytest-qt's qapp fixture


def _three_scans_of(sample_folder: Path, folder: Path) -> list[Path]:
    """``folder`` made with the first three scans of the sample; returns all the sample's scans."""
    scans = sorted(p for p in sample_folder.iterdir() if p.suffix in (".pcd", ".ply"))
    folder.mkdir()
    for p in scans[:3]:
        shutil.copy(p, folder)
    return scans


def test_a_scan_in_other_units_can_be_left_out_or_kept(qapp, qtbot, sample_folder: Path, tmp_path: Path) -> None:  # noqa: ANN001
    from engine.io import read_scan_file
    from engine.io.ply import write_ply

    folder = tmp_path / "units"
    scans = _three_scans_of(sample_folder, folder)
    mm = read_scan_file(scans[3])[0]
    write_ply(folder / "in_mm.ply", mm.points * 1000.0)
    w = make_window(qapp, cache_dir=tmp_path / "cache")
    try:
        with qtbot.waitSignal(w.controller.error_reported, timeout=60_000) as blocker:
            w.open_folder(folder)
        assert "mixed units" in blocker.args[0].text
        assert "did not open" in w.statusBar().currentMessage()
        fixes = w.controller.last_box.property("fixes")
        assert fixes[:2] == ["Leave in_mm.ply out", "Open anyway (no units check)"]
        with qtbot.waitSignal(w.controller.opened, timeout=60_000):
            assert w.controller.trigger_fix("Leave in_mm.ply out")
        assert w.session.config.excluded_scans == ["in_mm.ply"] and len(w.session.scan_names) == 4
        with qtbot.waitSignal(w.controller.error_reported, timeout=60_000):
            w.open_folder(folder)
        with qtbot.waitSignal(w.controller.opened, timeout=60_000):
            assert w.controller.trigger_fix("Open anyway (no units check)")
        assert w.session.config.excluded_scans == [] and not w.session.config.units_check
        assert len(w.session.scan_names) == 4
    finally:
        close_window(qapp, w)


def _window_on(qapp, qtbot, folder: Path, tmp_path: Path):  # noqa: ANN001, ANN202
    """A window with ``folder`` open (its own work cache under ``tmp_path``)."""
    w = make_window(qapp, cache_dir=tmp_path / "cache")
    with qtbot.waitSignal(w.controller.opened, timeout=60_000):
        w.open_folder(folder)
    return w


def test_the_hand_alignment_dialog_closes_with_its_scans(qapp, qtbot, sample_folder: Path, tmp_path: Path) -> None:  # noqa: ANN001
    w = _window_on(qapp, qtbot, sample_folder, tmp_path)
    try:
        with qtbot.waitSignal(w.controller.run_finished, timeout=600_000):
            w.actions["run_all"].trigger()
        qtbot.waitUntil(lambda: not w.controller.busy, timeout=10_000)
        dlg = w.show_hand_align(w.session.worst_edges(1)[0].key)
        assert dlg is not None and dlg.isVisible()
        with qtbot.waitSignal(w.controller.opened, timeout=60_000):
            w.open_folder(sample_folder)  # the unsaved work is discarded (the tests' answer)
        assert w.hand_dialog is None
        import shiboken6

        # closed: hidden, or already deleted (it deletes itself on close, sometimes before the first look)
        qtbot.waitUntil(lambda: not shiboken6.isValid(dlg) or not dlg.isVisible(), timeout=5_000)
    finally:
        close_window(qapp, w)


def test_notes_on_the_scans_are_shown_once_the_folder_is_open(qapp, qtbot, sample_folder: Path, tmp_path: Path) -> None:  # noqa: ANN001
    folder = tmp_path / "copies"
    scans = _three_scans_of(sample_folder, folder)
    shutil.copy(scans[0], folder / f"copy of {scans[0].name}")
    w = make_window(qapp, cache_dir=tmp_path / "cache")
    try:
        with qtbot.waitSignal(w.controller.error_reported, timeout=60_000) as blocker:
            w.open_folder(folder)
        rep = blocker.args[0]
        assert rep.warning and rep.title == "The scans are open, with notes"
        assert "copies of one scan?" in rep.text and scans[0].name in rep.text
        assert len(w.session.scan_names) == 4
    finally:
        close_window(qapp, w)


def test_parameters_not_applied_stay_with_their_folder(qapp, qtbot, sample_folder: Path, tmp_path: Path) -> None:  # noqa: ANN001
    w = _window_on(qapp, qtbot, sample_folder, tmp_path)
    try:
        panel = w.stage_panel
        panel.select_stage("translation_averaging")
        field = panel.form.field("translation_averaging", "max_iterations")
        field.setValue(207)
        panel.select_stage("rotation_averaging")
        kernel = panel.form.field("rotation_averaging", "kernel")
        kernel.setCurrentIndex(kernel.findText("huber"))
        assert panel.unapplied == ["rotation_averaging", "translation_averaging"]
        with qtbot.waitSignal(w.controller.opened, timeout=60_000):
            w.open_folder(sample_folder)  # nothing ran: no question, the folder opens anew
        assert panel.unapplied == [] and not panel.form.dirty
        assert panel.form.field("rotation_averaging", "kernel").currentText() == "cauchy"
        panel.select_stage("translation_averaging")
        assert panel.form.field("translation_averaging", "max_iterations").value() == 200
    finally:
        close_window(qapp, w)
