"""The main window built from a real session on the shipped sample: load, run, inspect the worst edge,
disable it, re-optimise, undo/redo, errors with their fixes, parameters, export."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("PySide6.QtWidgets", reason="GUI tests need PySide6 (pip install -r requirements/gui.txt)")
pytest.importorskip("pyvistaqt", reason="GUI tests need pyvistaqt (pip install -r requirements/gui.txt)")

from gui_helpers import close_window, make_window, stage_texts  # noqa: E402
from helpers import GLOBAL  # noqa: E402
from PySide6 import QtCore, QtGui, QtWidgets  # noqa: E402


def test_settings_are_kept_out_of_the_users_home(isolated_settings: Path) -> None:
    from wednesday_gui.settings import make_settings

    assert Path(make_settings().fileName()).is_relative_to(isolated_settings)
    assert Path(QtCore.QSettings().fileName()).is_relative_to(isolated_settings)


def test_empty_window(qtbot, qapp) -> None:  # noqa: ANN001
    w = make_window(qapp)
    try:
        assert not w.actions["run_all"].isEnabled() and not w.actions["undo"].isEnabled()
        assert "No folder open" in w.numbers.text()
        assert w.actions["open"].isEnabled()
        assert w.actions["undo"].shortcut() == QtGui.QKeySequence(QtGui.QKeySequence.StandardKey.Undo)
        assert w.actions["redo"].shortcuts()[0] == QtGui.QKeySequence("Ctrl+Shift+Z")
        assert all(a.toolTip() for a in w.actions.values())
        # no edge selected: the inspector shows none of a selected edge's buttons
        assert not w.inspector.zoom_btn.isVisibleTo(w) and not w.inspector.toggle_btn.isVisibleTo(w)
        assert w.actions["save"].shortcut() == QtGui.QKeySequence(QtGui.QKeySequence.StandardKey.Save)
        assert w.actions["color_rgb"].text() == "Colour by RGB"
        # a project file that is not there is named as a project, not as a folder
        with qtbot.waitSignal(w.controller.error_reported, timeout=10_000) as blocker:
            w.open_folder("/nowhere/missing.wedproj")
        assert "folder" not in blocker.args[0].text.lower() and "missing.wedproj" in blocker.args[0].title
        assert "did not open" in w.statusBar().currentMessage()
    finally:
        close_window(qapp, w)


def test_after_the_run_every_view_shows_the_result(ran_window) -> None:  # noqa: ANN001
    w = ran_window
    s = w.session
    assert set(stage_texts(w).values()) == {"done"}
    rows = s.edge_rows()
    assert w.edge_table.model.rowCount() == len(rows) > 0
    assert len(w.graph_view.nodes) == len(s.scan_names)
    assert len(w.graph_view.edges) == sum(r.accepted for r in rows)
    assert len(w.scene.scan_actors) == len(s.scan_names)
    assert len(w.scene.edge_actors) == sum(r.accepted for r in rows)
    text = w.numbers.text()
    assert "connected" in text and "mean edge RMSE" in text
    assert f"{s.global_numbers().enabled_edges}</b>/" in text
    # poses reached the 3D view: each actor carries its scan's global pose
    for n, actor in w.scene.scan_actors.items():
        np.testing.assert_allclose(np.asarray(actor.user_matrix), s.poses()[n], atol=1e-9)
    assert w.actions["run_all"].text() == "&Run all"


def test_3d_view_renders_points(ran_window) -> None:  # noqa: ANN001
    from wednesday_gui.view3d import foreground_fraction

    img = ran_window.scene.screenshot()
    assert img.ndim == 3 and img.shape[0] > 100
    frac = foreground_fraction(img)
    assert frac > 0.05, f"only {100 * frac:.1f} % of the 3D view differs from the background"
    pair = np.asarray(ran_window.inspector.plotter.screenshot(return_img=True))
    assert pair.shape[0] > 50


def test_worst_edge_is_selected_everywhere(ran_window, qtbot) -> None:  # noqa: ANN001
    w = ran_window
    worst = w.session.worst_edges(2)
    w.actions["worst"].trigger()
    assert w.session.selected_edge == worst[0].key
    assert w.edge_table.selected_key() == worst[0].key
    assert w.graph_view.edges[worst[0].key].selected
    assert w.inspector.key == worst[0].key
    assert worst[0].source in w.inspector.title.text()
    assert set(w.inspector.overlays) == {"edge", "global"}
    assert w.inspector.overlays["global"].overlap_median < w.session.voxel
    assert w.inspector.residuals.rowCount() == 3
    w.actions["worst"].trigger()  # again: the next worst
    assert w.session.selected_edge == worst[1].key
    # the table is sorted worst first
    top = w.edge_table.proxy.index(0, 0)
    from wednesday_gui.edge_table import KEY_ROLE

    assert w.edge_table.proxy.data(top, KEY_ROLE) == worst[0].key
    # a filter that hides the selected edge keeps it selected (inspector, graph); clearing it shows it again
    key = worst[1].key
    other = next(n for n in w.session.scan_names if n not in key)
    w.edge_table.search.setText(other)
    listed = {w.edge_table.proxy.data(w.edge_table.proxy.index(i, 0), KEY_ROLE)
              for i in range(w.edge_table.proxy.rowCount())}
    assert listed and key not in listed and w.edge_table.selected_key() is None
    assert w.session.selected_edge == key and w.inspector.key == key
    w.edge_table.search.setText("")
    assert w.edge_table.selected_key() == key


def test_select_edges_in_the_graph_and_in_3d(ran_window, qtbot) -> None:  # noqa: ANN001
    w = ran_window
    rows = [r for r in w.session.edge_rows() if r.accepted]
    a, b = rows[0], rows[-1]
    w.controller.select_edge(None)
    gv = w.graph_view
    gv.fit()
    qtbot.mouseClick(gv.view.viewport(), QtCore.Qt.MouseButton.LeftButton, pos=gv.scene_pos_of_edge(a.key))
    assert w.session.selected_edge == a.key
    # 3D: click the middle of the other edge's line (on the sample the scan positions lie almost on a line,
    # so several lines can pass there: any edge whose line passes under the click is a correct pick)
    poses = w.session.poses()

    def seg_dist(key, x, y):  # noqa: ANN001, ANN202
        r = w.session.edge_row(key)
        p = np.array(w.scene.display_position(poses[r.source][:3, 3]), float)
        q = np.array(w.scene.display_position(poses[r.target][:3, 3]), float)
        c = np.array([x, y], float)
        t = np.clip(np.dot(c - p, q - p) / max(np.dot(q - p, q - p), 1e-9), 0, 1)
        return float(np.linalg.norm(p + t * (q - p) - c))

    mid = (poses[b.source][:3, 3] + poses[b.target][:3, 3]) / 2
    x, y = w.scene.display_position(mid)
    picked = w.scene.pick(x, y)
    assert picked is not None and seg_dist(picked, x, y) < 6
    assert w.session.selected_edge == picked
    # a click with the mouse on the VTK widget does the same
    w.controller.select_edge(None)
    h = w.scene.plotter.height()
    ratio = w.scene.plotter.devicePixelRatioF()
    qtbot.mouseClick(w.scene.plotter, QtCore.Qt.MouseButton.LeftButton,
                     pos=QtCore.QPoint(int(x / ratio), int(h - y / ratio)))
    qtbot.waitUntil(lambda: w.session.selected_edge == picked, timeout=3000)
    # a node: its scan is selected
    name = w.session.scan_names[0]
    assert w.scene.pick(*w.scene.display_position(poses[name][:3, 3])) in (name, *[r.key for r in rows])


def test_disable_worst_edge_and_reoptimise(ran_window, qtbot) -> None:  # noqa: ANN001
    w = ran_window
    s = w.session
    worst = s.worst_edges(1)[0]
    w.controller.select_edge(worst.key)
    before = s.poses()
    pw_seconds = s.stage_row("pairwise").seconds
    # untick the "On" checkbox of the selected row, as a user does
    model = w.edge_table.model
    idx = model.index(model.row_of(worst.key), model.column_index("enabled"))
    model.setData(idx, QtCore.Qt.CheckState.Unchecked.value, QtCore.Qt.ItemDataRole.CheckStateRole)
    qtbot.waitUntil(lambda: not model.rows[model.row_of(worst.key)].enabled, timeout=5000)
    assert not s.edge_row(worst.key).enabled
    texts = stage_texts(w)
    assert texts["pairwise"] == "done" and all(texts[st] == "stale" for st in GLOBAL)
    pen = w.graph_view.edges[worst.key].pen()
    assert pen.style() == QtCore.Qt.PenStyle.DashLine
    assert w.actions["undo"].isEnabled() and "Disable edge" in w.actions["undo"].text()
    assert w.actions["run_all"].text() == "&Re-optimise"
    assert "stale" in w.numbers.text()

    # one click re-optimises without pairwise
    with qtbot.waitSignal(w.controller.run_finished, timeout=300_000) as blocker:
        w.actions["run_all"].trigger()
        assert w.controller.busy
    out = blocker.args[0]
    assert out.ok and out.stages_run == GLOBAL
    assert s.stage_row("pairwise").seconds == pw_seconds
    assert set(stage_texts(w).values()) == {"done"}
    assert any(not np.allclose(before[n], s.poses()[n]) for n in before)
    assert not s.edge_row(worst.key).enabled
    assert f"{s.global_numbers().enabled_edges}</b>/" in w.numbers.text()

    # undo / redo from the actions (Ctrl+Z / Ctrl+Shift+Z)
    w.actions["undo"].trigger()
    assert s.edge_row(worst.key).enabled and stage_texts(w)["spanning_tree"] == "stale"
    w.actions["redo"].trigger()
    assert not s.edge_row(worst.key).enabled
    w.actions["undo"].trigger()
    with qtbot.waitSignal(w.controller.run_finished, timeout=300_000):
        w.actions["run_all"].trigger()
    assert s.edge_row(worst.key).enabled and set(stage_texts(w).values()) == {"done"}


def test_keyboard_toggles_and_undoes(ran_window, qtbot) -> None:  # noqa: ANN001
    w = ran_window
    s = w.session
    key = s.worst_edges(1)[0].key
    w.controller.select_edge(key)
    view = w.edge_table.view
    view.setFocus()
    qtbot.keyClick(view, QtCore.Qt.Key.Key_Space)
    assert not s.edge_row(key).enabled
    qtbot.keyClick(view, QtCore.Qt.Key.Key_Space)
    assert s.edge_row(key).enabled
    w.activateWindow()
    qtbot.waitUntil(lambda: w.isActiveWindow(), timeout=3000)
    qtbot.keyClick(view, QtCore.Qt.Key.Key_Z, QtCore.Qt.KeyboardModifier.ControlModifier)
    assert not s.edge_row(key).enabled  # the last toggle (enable) is undone
    qtbot.keyClick(view, QtCore.Qt.Key.Key_Z,
                   QtCore.Qt.KeyboardModifier.ControlModifier | QtCore.Qt.KeyboardModifier.ShiftModifier)
    assert s.edge_row(key).enabled
    with qtbot.waitSignal(w.controller.run_finished, timeout=300_000):
        w.actions["run_all"].trigger()


def test_disconnecting_an_edge_explains_and_offers_a_fix(ran_window, qtbot) -> None:  # noqa: ANN001
    w = ran_window
    s = w.session
    name = s.scan_names[-1]
    keys = [r.key for r in s.edge_rows() if r.enabled and name in r.key]
    s.set_edges_enabled(keys[:-1], False)  # leave one edge holding the scan
    with qtbot.waitSignal(w.controller.error_reported, timeout=5000) as blocker:
        assert not w.controller.set_edge_enabled(keys[-1], False)
    rep = blocker.args[0]
    assert "fall apart" in rep.title and name in rep.text and rep.hint
    box = w.controller.last_box
    assert box is not None and box.isVisible()
    assert s.edge_row(keys[-1]).enabled  # refused: nothing changed
    fix = "Disable anyway and leave out the smaller group"
    assert fix in box.property("fixes")
    assert w.controller.trigger_fix(fix)
    qtbot.waitUntil(lambda: not s.edge_row(keys[-1]).enabled, timeout=5000)
    assert s.config.disconnected == "largest_component"
    assert s.global_numbers().left_out == (name,)
    assert "left out" in w.numbers.text()
    with qtbot.waitSignal(w.controller.run_finished, timeout=300_000) as blocker:
        w.actions["run_all"].trigger()
    assert blocker.args[0].ok
    item = next(w.scan_list.tree.topLevelItem(i) for i in range(w.scan_list.tree.topLevelItemCount())
                if w.scan_list.tree.topLevelItem(i).text(0) == name)
    assert item.font(0).strikeOut()
    for _ in range(3):  # the fix's edge, the policy, the first edges
        w.actions["undo"].trigger()
    assert all(s.edge_row(k).enabled for k in keys) and s.config.disconnected == "error"
    with qtbot.waitSignal(w.controller.run_finished, timeout=300_000):
        w.actions["run_all"].trigger()
    assert s.global_numbers().connected


def _choose_huber(panel):  # noqa: ANN001, ANN202
    """Rotation averaging's form with the Huber kernel chosen (not applied)."""
    panel.select_stage("rotation_averaging")
    combo = panel.form.field("rotation_averaging", "kernel")
    combo.setCurrentIndex(combo.findText("huber"))


def test_unapplied_parameters_survive_showing_another_stage_and_a_skip(ran_window, qtbot) -> None:  # noqa: ANN001
    w = ran_window
    s = w.session
    panel = w.stage_panel
    _choose_huber(panel)
    scale = panel.form.field("rotation_averaging", "kernel_scale_deg")
    scale.setText("2.5")
    scale.textEdited.emit("2.5")
    assert "(not applied)" in panel.params_box.title()
    panel.select_stage("translation_averaging")
    assert panel.unapplied == ["rotation_averaging"] and "not applied yet: " in panel.params_box.title()
    # another change rebuilds the form: a skip of this stage, undone
    qtbot.mouseClick(panel.skip_btn, QtCore.Qt.MouseButton.LeftButton)
    w.actions["undo"].trigger()
    panel.select_stage("rotation_averaging")
    assert panel.form.field("rotation_averaging", "kernel").currentText() == "huber"
    assert panel.form.field("rotation_averaging", "kernel_scale_deg").text() == "2.5"
    assert panel.form.dirty and panel.apply_btn.isEnabled()
    assert s.config.rotation_averaging.kernel == "cauchy"  # not applied until Apply
    panel._reset()
    assert panel.unapplied == [] and panel.form.field("rotation_averaging", "kernel").currentText() == "cauchy"
    assert "not applied" not in panel.params_box.title()


def test_a_run_or_a_close_asks_about_parameters_not_applied(ran_window, qtbot) -> None:  # noqa: ANN001
    """F5 with parameters edited and not applied asks before running without them (it ran without a word),
    and closing the folder asks before they are lost."""
    w = ran_window
    panel = w.stage_panel
    panel.select_stage("rotation_averaging")
    scale = panel.form.field("rotation_averaging", "kernel_scale_deg")
    scale.setText("2.5")
    scale.textEdited.emit("2.5")
    asked: list[tuple[str, str]] = []
    answer = [False]
    w.controller.confirm = lambda title, text, go: asked.append((text, go)) is None and answer[0]
    try:
        w.actions["run_all"].trigger()
        assert len(asked) == 1 and "Rotation averaging" in asked[0][0] and asked[0][1] == "Run without them"
        assert not w.controller.busy  # cancelled: nothing runs
        assert not w.controller.keep_unsaved_work(lambda: None)  # closing: asked, and cancelled
        assert "will be lost" in asked[1][0]
        answer[0] = True
        assert w.controller.keep_unsaved_work(lambda: None)
        panel._reset()
        asked.clear()
        assert w.controller.keep_unsaved_work(lambda: None) and asked == []  # nothing left to ask about
    finally:
        w.controller.confirm = lambda *_a: True
        panel._reset()


def test_parameters_form_skip_and_reference(ran_window, qtbot) -> None:  # noqa: ANN001
    w = ran_window
    s = w.session
    panel = w.stage_panel
    _choose_huber(panel)
    assert panel.apply_btn.isEnabled()
    qtbot.mouseClick(panel.apply_btn, QtCore.Qt.MouseButton.LeftButton)
    assert s.config.rotation_averaging.kernel == "huber"
    texts = stage_texts(w)
    assert texts["spanning_tree"] == "done" and texts["rotation_averaging"] == "stale"
    # an invalid value is refused with the field named, and highlighted
    scale = panel.form.field("rotation_averaging", "kernel_scale_deg")
    scale.setText("-3")
    scale.textEdited.emit("-3")
    with qtbot.waitSignal(w.controller.error_reported, timeout=5000) as blocker:
        panel.apply()
    assert "kernel_scale_deg" in blocker.args[0].text
    assert "ffd6d6" in scale.styleSheet()
    w.controller.last_box.close()
    w.actions["undo"].trigger()
    assert s.config.rotation_averaging.kernel == "cauchy"
    assert panel.form.field("rotation_averaging", "kernel").currentText() == "cauchy"

    panel.select_stage("translation_reestimation")
    qtbot.mouseClick(panel.skip_btn, QtCore.Qt.MouseButton.LeftButton)
    assert stage_texts(w)["translation_reestimation"] == "skipped" and panel.skip_btn.text() == "Unskip"
    item = next(panel.table.topLevelItem(i) for i in range(panel.table.topLevelItemCount())
                if panel.table.topLevelItem(i).data(0, QtCore.Qt.ItemDataRole.UserRole) == "translation_reestimation")
    assert item.text(2) == "" and item.text(3) == "its input passes through"  # not the last run's as if it ran
    assert "skipped: its input passes through\nIts last run (" in panel.details.text()
    w.actions["undo"].trigger()
    assert stage_texts(w)["translation_reestimation"] != "skipped"

    # reference from the scan list's context menu
    other = s.scan_names[1]
    menu = w.scan_list.context_menu(other)
    next(a for a in menu.actions() if a.text() == "Set as reference scan").trigger()
    assert s.reference == other
    assert w.graph_view.nodes[other].pen().widthF() > 3
    with qtbot.waitSignal(w.controller.run_finished, timeout=300_000) as blocker:
        w.actions["run_all"].trigger()
    assert "pairwise" not in blocker.args[0].stages_run
    prior = s.pipeline.info[other].prior
    np.testing.assert_allclose(s.poses()[other], prior if prior is not None else np.eye(4), atol=1e-9)
    w.actions["undo"].trigger()
    with qtbot.waitSignal(w.controller.run_finished, timeout=300_000):
        w.actions["run_all"].trigger()
    assert set(stage_texts(w).values()) == {"done"}

    # leave a scan out of the alignment from the same menu, re-optimise without it, bring it back
    out = s.scan_names[-1]
    item = next(w.scan_list.tree.topLevelItem(i) for i in range(w.scan_list.tree.topLevelItemCount())
                if w.scan_list.tree.topLevelItem(i).text(0) == out)
    next(a for a in w.scan_list.context_menu(out).actions() if a.text() == "Leave out of the alignment").trigger()
    row = next(r for r in s.scan_rows() if r.name == out)
    assert row.excluded and not row.included
    assert item.font(0).strikeOut() and "left out by you" in item.toolTip(2)
    assert "unused: scan left out" in w.edge_table.legend.text()
    assert w.actions["undo"].text().startswith(f"&Undo Leave {out} out")
    pose = s.poses()[out].copy()
    with qtbot.waitSignal(w.controller.run_finished, timeout=300_000) as blocker:
        w.actions["run_all"].trigger()
    assert "pairwise" not in blocker.args[0].stages_run
    np.testing.assert_array_equal(s.poses()[out], pose)
    next(a for a in w.scan_list.context_menu(out).actions() if a.text() == "Bring back into the alignment").trigger()
    assert next(r for r in s.scan_rows() if r.name == out).included and not item.font(0).strikeOut()
    w.controller.select_scan(out)  # the Edit menu's toggle (Ctrl+L) on the selected scan: out, and back
    assert w.actions["exclude_scan"].isEnabled()
    w.actions["exclude_scan"].trigger()
    assert s.config.excluded_scans == [out]
    w.actions["exclude_scan"].trigger()
    assert s.config.excluded_scans == []
    with qtbot.waitSignal(w.controller.run_finished, timeout=300_000):
        w.actions["run_all"].trigger()
    assert set(stage_texts(w).values()) == {"done"}


def test_view_options(ran_window, qtbot) -> None:  # noqa: ANN001
    w = ran_window
    name = w.session.scan_names[0]
    with qtbot.waitSignal(w.scene.residuals_ready, timeout=60_000):
        w.set_color_mode("residual")  # the distances are computed off the GUI thread
    assert w.color_box.currentData() == "residual"
    mesh = w.scene.scan_meshes[name]
    assert "residual" in mesh.point_data and np.isfinite(mesh["residual"]).sum() > 100
    w.set_color_mode("scan")
    w.scan_list.set_visible(name, False)
    assert not w.scene.scan_actors[name].GetVisibility()
    w.scan_list.set_visible(name, True)
    assert w.scene.scan_actors[name].GetVisibility()
    w.point_size.setValue(5)
    assert w.scene.scan_actors[name].prop.point_size == 5
    w.point_size.setValue(2)
    w.actions["graph3d"].trigger()
    assert not w.scene.edge_actors
    w.actions["graph3d"].trigger()
    assert w.scene.edge_actors
    assert "points shown" in w.scene.info_text


def test_export_dialog(ran_window, qtbot, tmp_path: Path) -> None:  # noqa: ANN001
    from engine.app.session import export_available

    w = ran_window
    dlg = w.show_export()
    dlg.out_edit.setText(str(tmp_path / "out"))
    for key, cb in dlg.format_boxes.items():
        cb.setChecked(key == "ply")
    with qtbot.waitSignal(w.controller.export_finished, timeout=300_000) as blocker:
        assert dlg.start()
    outcome = blocker.args[0]
    names = {p.name for p in outcome.paths}
    assert {"poses.json", "graph.json", "summary.json"} <= names
    if export_available()[0]:
        assert outcome.ok, outcome.error
        assert any(p.suffix == ".ply" for p in outcome.paths)
        assert "Wrote" in dlg.status.text()
        # into the same folder again: the user is asked first, as the earlier export is replaced
        asked: list[str] = []
        w.controller.confirm = lambda title, text, go: asked.append(text) is None and False
        assert not dlg.start()
        assert "Not exported" in dlg.status.text() and "earlier export" in asked[0] and "merged.ply" in asked[0]
        assert (tmp_path / "out" / "merged.ply").is_file()
        w.controller.confirm = lambda *_a: True
    else:
        assert "not available" in dlg.note.text()
        assert outcome.error is not None
    dlg.close()


@pytest.mark.parametrize("how", ["close", "escape"])
def test_closing_the_export_dialog_while_it_exports_cancels_the_export(ran_window, qtbot, tmp_path: Path, how: str,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: ANN001
    """Close (or Esc) while exporting cancels the export, and the dialog closes once it has stopped (it was
    deleted under the running export, whose report to it then raised)."""
    import sys
    import time

    import engine.app.session

    real = engine.app.session._export_module()

    class Slow:  # the clouds' export waits (checking for a cancel) so that the close comes while it runs
        def __getattr__(self, name: str):  # noqa: ANN204
            return getattr(real, name)

        @staticmethod
        def export_alignment(p, req, pr):  # noqa: ANN001, ANN205
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                pr.check()
                time.sleep(0.01)
            return real.export_alignment(p, req, pr)

    monkeypatch.setattr(engine.app.session, "_export_module", lambda: Slow())
    w = ran_window
    errors: list[BaseException] = []
    hook, sys.excepthook = sys.excepthook, lambda tp, exc, tb: errors.append(exc)
    try:
        dlg = w.show_export()
        dlg.out_edit.setText(str(tmp_path / "out"))
        for key, cb in dlg.format_boxes.items():
            cb.setChecked(key in ("ply", "e57"))
        dlg.per_scan.setChecked(True)
        with qtbot.waitSignal(w.controller.export_finished, timeout=300_000) as blocker:
            assert dlg.start() and dlg.exporting
            if how == "close":
                dlg.close_btn.click()
            else:  # what Esc does in a dialog (a key click depends on the window having the focus)
                dlg.reject()
            assert dlg.isVisible() and "Cancelling" in dlg.status.text()  # open until the export stops
        assert blocker.args[0].cancelled
        qtbot.waitUntil(lambda: not w.controller.busy, timeout=10_000)
        qtbot.wait(50)
        assert errors == []
        assert not list((tmp_path / "out").glob("merged.*"))
    finally:
        sys.excepthook = hook


def test_georeference_dialog_then_export_in_the_site_frame(ran_window, qtbot, tmp_path: Path) -> None:  # noqa: ANN001
    import json

    from engine.core.geometry import make_transform, so3_exp, transform_points

    w = ran_window
    names = w.session.scan_names
    poses = w.session.poses()
    S = make_transform(so3_exp(np.array([0.05, -0.02, 1.2])), np.array([512_000.0, 4_987_000.0, 230.0]))
    targets, control = ["target,scan,x,y,z"], []
    for k in range(4):
        s = names[k % len(names)]
        cloud = w.session.display_cloud(s, 2000).points
        p = np.asarray(cloud[(k * 397) % len(cloud)], dtype=np.float64)  # a point of the scan, in its own frame
        X = transform_points(S @ poses[s], p[None])[0]
        targets.append(f"P{k},{s},{p[0]:.17g},{p[1]:.17g},{p[2]:.17g}")
        control.append(f"P{k} {X[0]:.17g} {X[1]:.17g} {X[2]:.17g}")
    (tmp_path / "t.csv").write_text("\n".join(targets) + "\n")
    (tmp_path / "c.txt").write_text("\n".join(control) + "\nP9 1 2 3\n")
    dlg = w.show_georef()
    dlg.targets[1].setText(str(tmp_path / "t.csv"))
    dlg.control[1].setText(str(tmp_path / "nope.txt"))
    assert not dlg.fit() and "Cannot fit" in dlg.summary.text() and "nope.txt" in dlg.summary.text()
    dlg.control[1].setText(str(tmp_path / "c.txt"))
    assert dlg.fit()
    assert dlg.table.rowCount() == 4 and "4 control points fitted (rigid)" in dlg.summary.text()
    assert "P9" in dlg.summary.text()  # surveyed but not picked
    assert float(dlg.table.item(0, 6).text()) < 1.0  # |d| in mm
    np.testing.assert_allclose(dlg.result.site_from_world, S, atol=1e-6)
    # untick a point: it is checked, not fitted
    dlg.table.item(3, 1).setCheckState(QtCore.Qt.CheckState.Unchecked)
    qtbot.waitUntil(lambda: "3 control points fitted" in dlg.summary.text(), timeout=5000)
    assert [p.used for p in dlg.result.points] == [True, True, True, False]
    # two left: the rigid fit cannot be made; ticking one back refits
    dlg.table.item(2, 1).setCheckState(QtCore.Qt.CheckState.Unchecked)
    qtbot.waitUntil(lambda: "Cannot fit" in dlg.summary.text(), timeout=5000)
    assert dlg.result is None and not dlg.save_btn.isEnabled()
    dlg.table.item(2, 1).setCheckState(QtCore.Qt.CheckState.Checked)
    qtbot.waitUntil(lambda: "3 control points fitted" in dlg.summary.text(), timeout=5000)
    # a fit belongs to its files and options: changing one clears it
    dlg.level.setChecked(True)
    assert dlg.result is None and dlg.table.rowCount() == 0 and not dlg.save_btn.isEnabled()
    dlg.level.setChecked(False)
    assert dlg.fit()
    dlg.table.item(3, 1).setCheckState(QtCore.Qt.CheckState.Unchecked)
    qtbot.waitUntil(lambda: "3 control points fitted" in dlg.summary.text(), timeout=5000)
    path = tmp_path / "georef.json"
    assert dlg.save(path) == path
    dlg.close()
    exp = w.show_export()  # the georeference saved for these scans is offered
    assert exp.georef.text() == str(path.resolve())
    exp.out_edit.setText(str(tmp_path / "site"))
    for cb in exp.format_boxes.values():
        cb.setChecked(False)
    with qtbot.waitSignal(w.controller.export_finished, timeout=300_000) as blocker:
        assert exp.start()
    assert blocker.args[0].ok, blocker.args[0].error
    doc = json.loads((tmp_path / "site" / "poses.json").read_text())
    got = {e["name"]: np.array(e["site_from_scan"]) for e in doc["scans"]}
    Sg = np.array(json.loads(path.read_text())["site_from_world"])
    for n in names:
        np.testing.assert_allclose(got[n], Sg @ poses[n], atol=1e-9)
    exp.close()


def test_picking_targets_in_the_scans_feeds_the_georeference(ran_window, qtbot, tmp_path: Path) -> None:  # noqa: ANN001
    from engine.core.geometry import make_transform, so3_exp, transform_points

    w = ran_window
    names = w.session.scan_names
    poses = w.session.poses()
    S = make_transform(so3_exp(np.array([0.0, 0.0, -0.4])), np.array([300_000.0, 6_000_000.0, 12.0]))
    clicks, control = [], []
    for k in range(4):
        s = names[k % len(names)]
        cloud = w.session.display_cloud(s, 5000).points
        p = np.asarray(cloud[(k * 911) % len(cloud)], dtype=np.float64)  # the point the picker returns
        X = transform_points(S @ poses[s], p[None])[0]
        control.append(f"CP{k} {X[0]:.17g} {X[1]:.17g} {X[2]:.17g}")
        clicks.append((s, p))
    (tmp_path / "control.txt").write_text("\n".join(control) + "\n")
    dlg = w.show_georef()
    dlg.control[1].setText(str(tmp_path / "control.txt"))
    dlg.targets[1].setText("")  # no targets file yet (the dialog remembers the last one)
    pick = dlg.pick_targets(modal=False)
    assert [pick.name_box.itemText(i) for i in range(pick.name_box.count())] == [f"CP{k}" for k in range(4)]
    for s, p in clicks:
        pick.scan_box.setCurrentText(s)
        assert pick.add_pick(p)  # under the chosen name, which then moves on to the next control point
    assert [t for t, _, _ in pick.picks] == ["CP0", "CP1", "CP2", "CP3"]
    assert pick.table.rowCount() == 4
    out = tmp_path / "targets.csv"
    assert pick.save(out) == out
    assert dlg.targets[1].text() == str(out) and dlg.result is not None  # fitted on saving
    np.testing.assert_allclose(dlg.result.site_from_world, S, atol=1e-5)
    assert dlg.result.max_error < 1e-4
    dlg.close()


def test_failed_stage_is_explained_with_fixes(ran_window, qtbot, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: ANN001
    import engine.stages.rotation_averaging as ra

    w = ran_window

    def broken(*_a, **_k):  # noqa: ANN002, ANN003, ANN202
        raise RuntimeError("solver exploded")

    monkeypatch.setattr(ra, "run", broken)
    with qtbot.waitSignal(w.controller.run_finished, timeout=300_000) as blocker:
        w.controller.run("run_from", "rotation_averaging")
    out = blocker.args[0]
    assert out.error is not None and not out.ok
    assert stage_texts(w)["rotation_averaging"] == "failed"
    box = w.controller.last_box
    assert box is not None and box.isVisible() and "Stage rotation averaging failed" in box.text()
    assert "solver exploded" in box.informativeText()
    assert "solver exploded" in w.stage_panel.table.topLevelItem(2).text(3)
    fixes = box.property("fixes")
    assert "Skip rotation averaging and continue" in fixes and "Reset rotation averaging parameters and run again" in fixes
    with qtbot.waitSignal(w.controller.run_finished, timeout=300_000) as blocker:
        assert w.controller.trigger_fix("Skip rotation averaging and continue")
    assert blocker.args[0].ok
    assert stage_texts(w)["rotation_averaging"] == "skipped"
    monkeypatch.undo()
    w.actions["undo"].trigger()
    with qtbot.waitSignal(w.controller.run_finished, timeout=300_000):
        w.actions["run_all"].trigger()
    assert set(stage_texts(w).values()) == {"done"}


def test_stage_summary_says_whether_the_refinement_was_accepted() -> None:
    from wednesday_gui.stage_panel import short_summary

    no = short_summary("diffusion_refinement", {"accepted": False, "edge_loss_before": 2.27, "edge_loss_after": 2.5}, "m")
    yes = short_summary("diffusion_refinement", {"accepted": True, "edge_loss_before": 2.27, "edge_loss_after": 2.1}, "m")
    assert no == "NOT accepted (previous poses kept): edge loss 2.27 → 2.5"
    assert yes == "accepted: edge loss 2.27 → 2.1"
    dense = short_summary("diffusion_refinement", {"accepted": False, "edge_loss_before": 2.27, "edge_loss_after": 2.1,
                                                   "dense_fit_before": 0.26, "dense_fit_after": 0.29}, "m")
    assert dense == "NOT accepted (previous poses kept): edge loss 2.27 → 2.1, dense fit 0.26 → 0.29"


def test_align_a_pair_by_hand_from_picks(ran_window, qtbot, tmp_path: Path) -> None:  # noqa: ANN001
    """The hand alignment dialog: picks on both views with their live fit, Apply makes the pair's edge (drawn,
    undoable, revertible); a failed apply keeps the dialog and its picks."""
    from engine.core.geometry import pose_errors, transform_points

    w = ran_window
    s = w.session
    key = s.worst_edges(1)[0].key
    w.controller.select_edge(key)
    edge_T = s.pipeline.graph.edge(*key).target_from_source.copy()
    w.actions["hand_align"].trigger()
    dlg = w.hand_dialog
    qtbot.waitExposed(dlg)
    assert not dlg.apply_picks.isEnabled()
    # a right click on the middle of a view picks a point of that scan
    view = dlg.views["source"]
    view.render()
    cx, cy = (int(v) // 2 for v in view.window_size)
    view.iren._mouse_right_button_click(cx, cy)
    assert len(dlg.picks["source"]) == 1
    src = s.pipeline.working[key[0]].fine
    assert np.linalg.norm(src - dlg.picks["source"][0], axis=1).min() < 0.05  # on the scan, in its frame
    dlg.clear_picks()
    # picks a user would make: four points of the source and where the edge puts them in the target
    pts = s.pipeline.working[key[0]].fine
    chosen = pts[np.linspace(0, len(pts) - 1, 4).astype(int)]
    for p in chosen:
        dlg.add_pick("source", p)
        dlg.add_pick("target", transform_points(edge_T, p[None])[0])
    dlg.add_pick("source", pts[7])
    assert not dlg.apply_picks.isEnabled()  # an unpaired pick
    dlg.remove_last_pick()
    assert dlg.apply_picks.isEnabled() and dlg.table.rowCount() == 4
    assert dlg.fit_label.text().startswith("4 pairs: fit RMS 0.0")
    # the picks go to a file and come back from it (the file `wednesday edit align --picks` reads)
    saved = [np.array(dlg.picks[side]) for side in ("source", "target")]
    dlg.save_picks(tmp_path / "picks.csv")
    dlg.clear_picks()
    assert dlg.load_picks(tmp_path / "picks.csv")
    for side, before in zip(("source", "target"), saved, strict=True):
        np.testing.assert_array_equal(np.array(dlg.picks[side]), before)
    (tmp_path / "bad.csv").write_text("1 2 3 4 5 6\n1 2 3\n")
    assert not dlg.load_picks(tmp_path / "bad.csv")
    assert "line 2: 3 numbers" in w.controller.last_box.text() + w.controller.last_box.informativeText()
    w.controller.last_box.close()
    assert len(dlg.picks["source"]) == 4 and dlg.apply_picks.isEnabled()
    dlg.grab().save(str(tmp_path / "hand_dialog.png"))
    with qtbot.waitSignal(dlg.finished, timeout=60_000):
        dlg.apply_picks.click()
        assert w.controller.busy and not dlg.apply_picks.isEnabled()  # in the worker thread, not the GUI's
        dlg.reject()  # Close / Esc meanwhile: the dialog waits for the result (it was deleted under it)
        assert dlg.isVisible() and "closes when it is done" in dlg.fit_label.text()
    row = s.edge_row(key)
    assert row.by_hand and row.enabled and row.method == "hand-point-pairs+icp"
    assert pose_errors(s.pipeline.graph.edge(*key).target_from_source, edge_T)[0] < 0.5
    assert "aligned by hand" in w.statusBar().currentMessage()
    assert w.actions["undo"].text().startswith("&Undo Align ")
    assert w.actions["hand_revert"].isEnabled()
    w.actions["hand_revert"].trigger()
    assert not s.edge_row(key).by_hand
    np.testing.assert_allclose(s.pipeline.graph.edge(*key).target_from_source, edge_T, atol=1e-12)

    # too few picks: the error is shown and the dialog stays open with its picks
    dlg = w.show_hand_align(key)
    assert dlg is not None
    for p in chosen[:2]:
        dlg.add_pick("source", p)
        dlg.add_pick("target", p)
    with qtbot.waitSignal(w.controller.hand_aligned, timeout=60_000) as blocker:
        assert dlg.apply(start="point-pairs")  # runs in the worker thread: the window stays live
    assert blocker.args[0] is None
    assert dlg.isVisible() and len(dlg.picks["source"]) == 2
    assert "2 point pairs picked; at least 3" in w.controller.last_box.informativeText()
    w.controller.last_box.close()
    # three picks on one line: the fit says so, and Apply from the picks stays off
    dlg.clear_picks()
    for t in (0.0, 0.1, 0.2):
        dlg.add_pick("source", chosen[0] + t)
        dlg.add_pick("target", chosen[0] + t)
    assert not dlg.apply_picks.isEnabled() and "line" in dlg.fit_label.text()
    dlg.reject()
    w.actions["undo"].trigger()  # the revert
    w.actions["undo"].trigger()  # the hand alignment
    assert not s.edge_row(key).by_hand
    with qtbot.waitSignal(w.controller.run_finished, timeout=300_000):
        w.actions["run_all"].trigger()


def test_scan_units_menu_relabels_every_length(ran_window, qtbot) -> None:  # noqa: ANN001
    w = ran_window
    menu = w.findChild(QtWidgets.QMenu, "unitsMenu")
    acts = {a.data(): a for a in menu.actions()}
    assert acts[None].isChecked() and w.session.units == "m"
    model = w.edge_table.model
    col = next(c for c in range(model.columnCount()) if "Global RMSE" in str(model.headerData(
        c, QtCore.Qt.Orientation.Horizontal, QtCore.Qt.ItemDataRole.DisplayRole)))
    before = float(model.data(model.index(0, col), QtCore.Qt.ItemDataRole.DisplayRole))
    acts["mm"].trigger()
    assert w.session.units == "mm" and acts["mm"].isChecked()
    after = float(model.data(model.index(0, col), QtCore.Qt.ItemDataRole.DisplayRole))
    assert after == pytest.approx(before / 1000, rel=1e-2)  # metres were shown as mm; now the numbers are mm
    assert set(stage_texts(w).values()) == {"done"}
    # the inspector's table headers, the colour bars and a dialog left open follow too
    w.actions["worst"].trigger()
    w.set_color_mode("residual")
    qtbot.waitUntil(lambda: any("(mm)" in t for t in w.scene.plotter.scalar_bars.keys()), timeout=120_000)
    dlg = w.show_export()
    acts["ft"].trigger()
    headers = [w.inspector.residuals.horizontalHeaderItem(c).text() for c in range(4)]
    assert headers[2:] == ["Δt (ft)", "RMSE (ft)"] and dlg.voxel_label.text() == "Voxel (ft)"
    qtbot.waitUntil(lambda: any("(ft)" in t for t in w.scene.plotter.scalar_bars.keys()), timeout=120_000)
    for plotter in (w.scene.plotter, w.inspector.plotter):
        (title, bar), = plotter.scalar_bars.items()
        assert title.endswith("(ft)") and bar.GetLabelFormat() != "%.0f", (title, bar.GetLabelFormat())
    dlg.close()
    w.set_color_mode("scan")
    w.actions["undo"].trigger()
    w.actions["undo"].trigger()
    assert w.session.units == "m" and acts[None].isChecked()


def test_a_small_window_shows_every_button_whole(ran_window, qtbot) -> None:  # noqa: ANN001
    """At 1024x640 the window fits (its minimum is not wider) and no button of a dock is clipped or overlaps
    another: the button bars wrap onto further rows."""
    from PySide6 import QtWidgets

    w = ran_window
    w.controller.select_worst_edge()  # the inspector's buttons show
    try:
        for size in ((1024, 640), (1280, 800)):
            w.resize(*size)
            w.share_width()
            qtbot.waitUntil(lambda size=size: (w.width(), w.height()) == size, timeout=5_000)
            qtbot.wait(50)
            assert w.minimumSizeHint().width() <= size[0]
            buttons = [b for d in w.docks.values() if d.isVisible()
                       for b in d.widget().findChildren(QtWidgets.QPushButton) if b.isVisible()]
            assert {"Run all", "From here", "Run one", "Skip", "Worst edge", "Disable", "Zoom 3D",
                    "Only these"} <= {b.text() for b in buttons}
            for b in buttons:
                assert b.width() >= b.sizeHint().width(), (size, b.text(), b.width(), b.sizeHint().width())
            table = w.inspector.residuals  # every stage's row shows, the last one included
            assert table.rowCount() >= 3
            last = table.visualItemRect(table.item(table.rowCount() - 1, 0))
            assert table.viewport().rect().contains(last), (size, last, table.viewport().rect())
            for a in buttons:
                for b in buttons:
                    if a is not b and a.parent() is b.parent():
                        assert not a.geometry().intersects(b.geometry()), (size, a.text(), b.text())
    finally:
        w.resize(1280, 860)
        w.share_width()


def test_flow_layout_wraps_and_shares_the_spare_width(qapp) -> None:  # noqa: ANN001
    from PySide6 import QtWidgets

    from wednesday_gui.flow_layout import FlowLayout

    host = QtWidgets.QWidget()
    bar = FlowLayout(host, spacing=4)
    field = QtWidgets.QLineEdit()
    field.setMinimumWidth(60)
    buttons = [QtWidgets.QPushButton(t) for t in ("Run all", "From here", "Run one")]
    for x in (field, *buttons):
        bar.addWidget(x)
    one_row = bar.sizeHint()
    tall = bar.heightForWidth(buttons[1].sizeHint().width() + 2)
    assert tall >= 4 * max(b.sizeHint().height() for b in buttons)  # one widget per row
    assert bar.heightForWidth(one_row.width() + 100) == one_row.height()  # everything on one row
    host.resize(one_row.width() + 100, one_row.height())
    bar.setGeometry(host.rect())
    assert [b.width() for b in buttons] == [b.sizeHint().width() for b in buttons]
    assert field.width() == one_row.width() + 100 - sum(b.width() for b in buttons) - 3 * 4  # the spare width
    assert bar.minimumSize().width() == max(b.sizeHint().width() for b in buttons)


def test_every_menu_has_distinct_access_keys(ran_window) -> None:  # noqa: ANN001
    """Alt+letter picks one item per menu: no two items of a menu share their underlined letter."""
    import re

    for menu_action in ran_window.menuBar().actions():
        menu = menu_action.menu()
        if menu is None:
            continue
        menu.aboutToShow.emit()  # the menus filled when shown
        keys = [m.group(1).lower() for a in menu.actions() if (m := re.search(r"&(\w)", a.text()))]
        assert len(keys) == len(set(keys)), (menu.title(), sorted(keys))


def test_a_run_with_flagged_joins_says_so(ran_window, qtbot) -> None:  # noqa: ANN001
    from engine.core.config import JoinCheckConfig

    w = ran_window
    s = w.session
    assert s.flagged_joins() == []  # the sample's scans form one well-connected group
    before = s.pipeline.config
    # a demanding check on a sparse graph: 60 % of the edges held out as check links leave a spanning tree,
    # and each of its bridges must be confirmed by ten other pairs across it
    s.pipeline.set_config(before.model_copy(update={"check_links": 0.6, "joins": JoinCheckConfig(min_support=10)}))
    try:
        reports = []
        w.controller.error_reported.connect(reports.append)
        with qtbot.waitSignal(w.controller.run_finished, timeout=300_000) as blocker:
            w.controller.run("run_all")
        assert blocker.args[0].ok
        joins = s.flagged_joins()
        assert joins and all(j.verdict == "unverified" for j in joins)
        rep = next(r for r in reports if "not supported by independent evidence" in r.title)
        assert rep.warning and joins[0].describe() in rep.text
        assert "weak join" in w.statusBar().currentMessage()
    finally:
        w.controller.error_reported.disconnect(reports.append)
        s.pipeline.set_config(before)
        with qtbot.waitSignal(w.controller.run_finished, timeout=300_000):  # every edge back in the averaging
            w.controller.run("run_all")
    assert s.flagged_joins() == [] and not any(e.check_link for e in s.pipeline.graph.edges)


def test_a_contested_join_offers_its_rival_placement(ran_window, qtbot) -> None:  # noqa: ANN001
    """A contested join (engine.app.rivals) is shown with its rival edges and a fix that tries the rival
    placement: its edges on, the edges that hold the group now off, and a run; undo brings it all back."""
    from helpers import removable_edge

    from engine.app.joins import Join

    w = ran_window
    s = w.session
    off = [removable_edge(s).key]
    s.set_edge_enabled(off[0], False)  # as a global stage would have overruled it
    cut = removable_edge(s).key
    join = Join([cut[0]], [n for n in s.scan_names if n != cut[0]], [cut], "contested", rival_edges=off,
                rival_rotation_deg=90.0, rival_shift=1.5)
    reports = []
    w.controller.error_reported.connect(reports.append)
    try:
        w.controller._report_joins([join])
    finally:
        w.controller.error_reported.disconnect(reports.append)
    assert reports and reports[0].title == "1 join to check" and "overruled" in reports[0].text
    assert join.describe() in reports[0].text
    box = w.controller.last_box
    assert box.property("fixes") == ["Try the rival placement of 1 scan", "Select its edge"]
    with qtbot.waitSignal(w.controller.run_finished, timeout=300_000) as blocker:
        assert w.controller.trigger_fix("Try the rival placement of 1 scan")
    assert blocker.args[0].ok
    assert s.edge_row(off[0]).enabled and s.edge_row(off[0]).user_set and not s.edge_row(cut).enabled
    for _ in range(3):  # the two edits of the fix and the one that stood for the overruling
        s.undo()
    assert s.edge_row(cut).enabled and s.edge_row(off[0]).enabled
    with qtbot.waitSignal(w.controller.run_finished, timeout=300_000) as blocker:
        w.controller.run("run_all")
    assert blocker.args[0].ok


def test_scan_list_shows_pose_uncertainty_and_tolerances_fail_in_the_status_bar(ran_window, qtbot) -> None:  # noqa: ANN001
    from engine.core.config import TolerancesConfig

    w = ran_window
    s = w.session
    tree = w.scan_list.tree
    assert tree.headerItem().text(3) == "σ pos."
    texts = {tree.topLevelItem(i).text(0): tree.topLevelItem(i).text(3) for i in range(tree.topLevelItemCount())}
    assert texts[s.reference] == "ref."
    assert all(t.endswith(" mm") for n, t in texts.items() if n != s.reference), texts
    before = s.pipeline.config
    s.pipeline.set_config(before.model_copy(update={"tolerances": TolerancesConfig(max_position_sigma=1e-9)}))
    try:
        reports = []
        w.controller.error_reported.connect(reports.append)
        with qtbot.waitSignal(w.controller.run_finished, timeout=300_000):
            w.controller.run("run_one", "translation_averaging")
        assert "tolerances FAIL" in w.statusBar().currentMessage()
        rep = next(r for r in reports if r.title == "Tolerances not met")
        assert "position sigma" in rep.text
    finally:
        w.controller.error_reported.disconnect(reports.append)
        s.pipeline.set_config(before)


def test_loops_list_worst_first_and_selecting_one_highlights_its_edges(ran_window, qtbot) -> None:  # noqa: ANN001
    from wednesday_gui.colors import LOOP_COLOR

    w = ran_window
    s = w.session
    loops = s.loops()
    tree = w.loop_list.tree
    assert loops and tree.topLevelItemCount() == len(loops)
    rot = [lp.rotation_deg for lp in loops]
    assert rot == sorted(rot, reverse=True)
    assert tree.topLevelItem(0).text(1) == f"{loops[0].rotation_deg:.3f}°"
    w.loop_list.select_loop(0)
    qtbot.waitUntil(lambda: s.selected_loop == tuple(loops[0].edges), timeout=5000)
    keys = set(loops[0].edges)
    # the 3D view draws the loop's edges in the loop colour, and no other edge
    import pyvista as pv

    def rgb(c: pv.Color) -> tuple[float, ...]:
        return tuple(round(v, 3) for v in c.float_rgb)

    coloured = {k for k, a in w.scene.edge_actors.items() if rgb(a.prop.color) == rgb(pv.Color(LOOP_COLOR))}
    assert coloured == keys - {s.selected_edge}
    # so does the pose graph
    magenta = {k for k, it in w.graph_view.edges.items() if it.pen().color().name() == LOOP_COLOR}
    assert magenta == keys
    # clearing the selection restores the colours
    w.loop_list.tree.clearSelection()
    qtbot.waitUntil(lambda: s.selected_loop is None, timeout=5000)
    assert not any(it.pen().color().name() == LOOP_COLOR for it in w.graph_view.edges.values())


def test_pose_uncertainty_ellipsoids_at_the_scan_origins(ran_window, qtbot) -> None:  # noqa: ANN001
    from engine.app.uncertainty import CHI3_95

    w = ran_window
    s = w.session
    w.actions["ellipsoids"].trigger()  # View > Pose uncertainty ellipsoids (U)
    assert w.actions["ellipsoids"].isChecked()
    try:
        scene = w.scene
        assert scene.ellipsoid_actor is not None and scene.ellipsoid_scale is not None
        free = [r for r in s.scan_rows() if r.included and not r.uncertainty.reference]
        mesh = scene.ellipsoid_actor.mapper.dataset
        sphere_points = mesh.n_points // len(free)
        assert mesh.n_points == sphere_points * len(free)  # one ellipsoid per scan but the reference
        assert "drawn ×" in scene.ellipsoid_note
        # the first one sits at its scan's origin, with the 95 % semi-axis magnified by the stated factor
        names = s.scan_names
        first = free[0]
        origin = s.poses()[first.name][:3, 3]
        blob = mesh.points[:sphere_points].astype(np.float64)
        np.testing.assert_allclose(blob.mean(axis=0), origin, atol=1e-3 * s.length_scale())
        axes, _ = first.uncertainty.ellipsoid_at(origin)
        radius = np.linalg.norm(blob - origin, axis=1).max()
        assert radius == pytest.approx(CHI3_95 * axes[0] * scene.ellipsoid_scale, rel=0.02)
        assert names  # the session still has its scans
    finally:
        w.actions["ellipsoids"].trigger()
    assert w.scene.ellipsoid_actor is None and not w.actions["ellipsoids"].isChecked()


def test_laser_setups_are_drawn_as_scanners_at_their_sensor_positions(qapp, qtbot, tmp_path) -> None:  # noqa: ANN001
    """PTX setups exported in the registered frame: each scanner sits at its header's position, not at the
    frame origin, and the 3D view draws it there."""
    from engine.core.geometry import make_transform, transform_points
    from engine.io.ptx import PtxSetup, write_ptx
    from engine.synthetic.scenes import make_site_scene
    from engine.synthetic.sensors import gridded, scan_terrestrial

    site = make_site_scene(2, extent=40.0)
    spots = [[0.0, 0.0, 1.6], [6.0, 3.0, 1.7]]
    for i, p in enumerate(spots):
        s = scan_terrestrial(site, p, i, h_res_deg=1.0, v_res_deg=1.0, heading_deg=20.0 * i)
        P, inten = gridded(s)
        world = transform_points(s.world_from_scan, P.reshape(-1, 3)).reshape(P.shape)
        write_ptx(tmp_path / f"setup{i}.ptx", [PtxSetup(world, inten, None, s.world_from_scan, np.eye(4))])
    w = make_window(qapp)
    try:
        with qtbot.waitSignal(w.controller.opened, timeout=120_000):
            assert w.open_folder(tmp_path)
        qtbot.waitUntil(lambda: not w.controller.busy, timeout=30_000)
        w.scene.update_graph()
        actor = w.scene.scanner_actor
        assert actor is not None
        pts = np.asarray(actor.mapper.dataset.points, dtype=np.float64)
        for p in spots:  # a symbol within half a metre of each scanner (the poses are the identity here)
            assert np.linalg.norm(pts - np.asarray(p), axis=1).min() < 0.5
        assert np.linalg.norm(pts, axis=1).min() > 0.2 or np.allclose(spots[0], 0)  # not at a frame origin
        assert make_transform(np.eye(3), np.zeros(3)).shape == (4, 4)
    finally:
        close_window(qapp, w)
