"""Align one pair by hand: pick the same points on the two scans (at least three, spread over the overlap), or
start from the global poses; the matcher's ICP then refines the start unless told not to. The dialog shows the
fit of the picks as they are made; Apply makes the result the pair's edge (an undoable edit)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
from PySide6 import QtCore, QtWidgets
from pyvistaqt import QtInteractor

from engine.core.errors import WednesdayError
from engine.core.graph import EdgeKey
from engine.matching.manual import (
    START_PICKS,
    START_POSES,
    fit_point_pairs,
    read_point_pairs,
    write_point_pairs,
)
from wednesday_gui import fmt
from wednesday_gui.controller import Controller
from wednesday_gui.view3d import BACKGROUND, BACKGROUND_TOP

log = logging.getLogger(__name__)

COLORS = {"source": "#2f6fb0", "target": "#c2571a"}


class HandAlignDialog(QtWidgets.QDialog):
    """Picks on two views, their fit, and the Apply buttons. ``picks`` holds the points picked on each scan,
    in that scan's own frame; pair i is the i-th pick on each side."""

    def __init__(self, controller: Controller, key: EdgeKey, parent: QtWidgets.QWidget | None = None,
                 max_points: int = 60000):
        super().__init__(parent)
        self.controller = controller
        self.session = controller.session
        self.key = key
        self.picks: dict[str, list[np.ndarray]] = {"source": [], "target": []}
        self.setWindowTitle(f"Align {fmt.short_name(key[0])} → {fmt.short_name(key[1])} by hand")
        self.setObjectName("handAlignDialog")
        self.resize(1100, 640)

        self.views: dict[str, QtInteractor] = {}
        row = QtWidgets.QHBoxLayout()
        for side, name in (("source", key[0]), ("target", key[1])):
            box = QtWidgets.QVBoxLayout()
            label = QtWidgets.QLabel(f"<b>{side}</b>: {name}")
            label.setTextFormat(QtCore.Qt.TextFormat.RichText)
            box.addWidget(label)
            view = QtInteractor(self, auto_update=False, border=False)
            view.setObjectName(f"{side}View")
            view.set_background(BACKGROUND, top=BACKGROUND_TOP)
            cloud = self.session.display_cloud(name, max_points)
            view.add_points(np.asarray(cloud.points, dtype=np.float64), color=COLORS[side], point_size=3.0,
                            render_points_as_spheres=False, name="cloud", reset_camera=True)
            view.enable_point_picking(callback=lambda p, *_picker, side=side: self.add_pick(side, p), show_message=False,
                                      use_picker=True, show_point=False, left_clicking=False)
            view.reset_camera()
            box.addWidget(view.interactor, 1)
            self.views[side] = view
            row.addLayout(box, 1)

        self.help = QtWidgets.QLabel(
            "Right-click (or press P over) a point on one scan, then the same point on the other. Three pairs or "
            "more, spread over the overlap and not on one line.")
        self.help.setWordWrap(True)
        self.table = QtWidgets.QTableWidget(0, 3)
        self.table.setObjectName("handPairs")
        u = fmt.length_unit(self.session.units)
        L = self.session.units  # noqa: N806
        self.table.setHorizontalHeaderLabels([f"source point ({L})", f"target point ({L})", f"fit residual ({u})"])
        self.table.horizontalHeader().setSectionResizeMode(QtWidgets.QHeaderView.ResizeMode.Stretch)
        self.table.setEditTriggers(QtWidgets.QAbstractItemView.EditTrigger.NoEditTriggers)
        self.table.setMaximumHeight(150)
        self.aligning = False  # a hand alignment of this dialog is running (in the worker thread)
        self.fit_label = QtWidgets.QLabel("")
        self.fit_label.setObjectName("handFit")
        self.refine = QtWidgets.QCheckBox("Refine with ICP")
        self.refine.setChecked(True)
        self.refine.setToolTip("Run the matcher's fine ICP from the picked (or global-pose) start")

        self.undo_pick = QtWidgets.QPushButton("Remove last pick")
        self.undo_pick.clicked.connect(self.remove_last_pick)
        self.clear = QtWidgets.QPushButton("Clear picks")
        self.clear.clicked.connect(self.clear_picks)
        self.save = QtWidgets.QPushButton("Save picks…")
        self.save.setObjectName("handSavePicks")
        self.save.setToolTip("Write the picked pairs to a CSV (`wednesday edit align --picks` reads it)")
        self.save.clicked.connect(self._ask_save)
        self.load = QtWidgets.QPushButton("Load picks…")
        self.load.setObjectName("handLoadPicks")
        self.load.setToolTip("Read picked pairs from a CSV: source x y z, target x y z per line, each in its "
                             "scan's own frame")
        self.load.clicked.connect(self._ask_load)
        self.from_poses = QtWidgets.QPushButton("Apply from the global poses")
        self.from_poses.setObjectName("handFromPoses")
        self.from_poses.setToolTip("Start from where the global poses put the two scans now (no picks needed)")
        self.from_poses.clicked.connect(lambda: self.apply(START_POSES))
        self.apply_picks = QtWidgets.QPushButton("Apply from the picks")
        self.apply_picks.setObjectName("handFromPicks")
        self.apply_picks.clicked.connect(lambda: self.apply(START_PICKS))
        cancel = QtWidgets.QPushButton("Close")
        cancel.clicked.connect(self.reject)
        buttons = QtWidgets.QHBoxLayout()
        for w in (self.undo_pick, self.clear, self.save, self.load, self.refine):
            buttons.addWidget(w)
        buttons.addStretch(1)
        for w in (self.from_poses, self.apply_picks, cancel):
            buttons.addWidget(w)

        lay = QtWidgets.QVBoxLayout(self)
        lay.addLayout(row, 1)
        lay.addWidget(self.help)
        lay.addWidget(self.table)
        lay.addWidget(self.fit_label)
        lay.addLayout(buttons)
        self.applied: Any = None
        self._refresh()

    # ------------------------------------------------------------------------------------------ picks
    def add_pick(self, side: str, point: Any) -> None:
        """Add a pick (a point in that scan's frame) on ``side`` (``source`` or ``target``)."""
        if point is None:
            return
        p = np.asarray(point, dtype=np.float64).reshape(3)
        if not np.isfinite(p).all():
            return
        self.picks[side].append(p)
        self._refresh()

    def remove_last_pick(self) -> None:
        s, t = self.picks["source"], self.picks["target"]
        side = "source" if len(s) > len(t) else "target" if len(t) > len(s) else ("target" if t else None)
        if side is not None:
            self.picks[side].pop()
        self._refresh()

    def clear_picks(self) -> None:
        self.picks = {"source": [], "target": []}
        self._refresh()

    def save_picks(self, path: str | Path) -> Path:
        """Write the complete pairs to ``path`` (the layout ``engine.matching.manual.read_point_pairs`` reads)."""
        S, T = self.pairs()
        return write_point_pairs(path, S, T, source=self.key[0], target=self.key[1])

    def load_picks(self, path: str | Path) -> bool:
        """Replace the picks by the pairs in ``path`` (swapped when the file names the pair the other way
        round). An unreadable file, or one for another pair, is shown and the picks stay as they were."""
        try:
            S, T = read_point_pairs(path).for_pair(self.key[0], self.key[1], path)
        except WednesdayError as exc:
            self.controller.show_error(exc, f"loading picks for {self.key[0]} – {self.key[1]}")
            return False
        self.picks = {"source": list(S), "target": list(T)}
        self._refresh()
        return True

    def _ask_save(self) -> None:
        path, _ = QtWidgets.QFileDialog.getSaveFileName(self, "Save picks", "picks.csv", "CSV (*.csv);;All files (*)")
        if path:
            try:
                self.save_picks(path)
            except (WednesdayError, OSError) as exc:
                self.controller.show_error(exc, f"saving picks to {path}")

    def _ask_load(self) -> None:
        path, _ = QtWidgets.QFileDialog.getOpenFileName(self, "Load picks", "", "CSV or text (*.csv *.txt);;All files (*)")
        if path:
            self.load_picks(path)

    def pairs(self) -> tuple[np.ndarray, np.ndarray]:
        n = min(len(self.picks["source"]), len(self.picks["target"]))
        return (np.array(self.picks["source"][:n]).reshape(-1, 3), np.array(self.picks["target"][:n]).reshape(-1, 3))

    def _refresh(self) -> None:
        S, T = self.pairs()
        residuals: np.ndarray | None = None
        self.fit_label.setText("")
        fits = False
        if len(S) >= 3:
            try:
                _, residuals = fit_point_pairs(S, T, source=self.key[0], target=self.key[1])
                rms = float(np.sqrt(np.mean(residuals**2)))
                self.fit_label.setText(f"{len(S)} pairs: fit RMS {fmt.length(rms, self.session.units)}, "
                                       f"worst pair {fmt.length(float(residuals.max()), self.session.units)}")
                fits = True
            except WednesdayError as exc:
                self.fit_label.setText(str(exc))
        n = max(len(self.picks["source"]), len(self.picks["target"]))
        self.table.setRowCount(n)
        for i in range(n):
            for c, side in enumerate(("source", "target")):
                pts = self.picks[side]
                text = "  ".join(f"{v:.3f}" for v in pts[i]) if i < len(pts) else "(pick it)"
                self.table.setItem(i, c, QtWidgets.QTableWidgetItem(text))
            r = fmt.length_value(float(residuals[i]), self.session.units) if residuals is not None and i < len(S) else ""
            self.table.setItem(i, 2, QtWidgets.QTableWidgetItem(r))
        for side, view in self.views.items():
            view.remove_actor("picks", render=False)
            pts = self.picks[side]
            if pts:
                view.add_point_labels(np.array(pts), [str(i + 1) for i in range(len(pts))], name="picks",
                                      point_color=COLORS[side], point_size=12, font_size=14,
                                      render_points_as_spheres=True, always_visible=True, render=False)
            view.render()
        self.apply_picks.setEnabled(fits and len(self.picks["source"]) == len(self.picks["target"]))
        self.undo_pick.setEnabled(bool(self.picks["source"] or self.picks["target"]))
        self.clear.setEnabled(bool(self.picks["source"] or self.picks["target"]))
        self.save.setEnabled(len(S) > 0)

    # ------------------------------------------------------------------------------------------ apply
    def apply(self, start: str) -> bool:
        """Align the pair from the picks or the global poses and make it the pair's edge (in the worker
        thread: True when it started); the dialog closes when that worked and stays open (picks kept) when
        it did not."""
        options: dict[str, Any] = {"start": start, "refine": self.refine.isChecked()}
        if start == START_PICKS:
            options["source_picks"], options["target_picks"] = self.pairs()
        self._applying(True)
        if not self.controller.align_pair_by_hand(self.key, done=self._applied, **options):
            self._applying(False)
            return False
        return True

    def _applying(self, on: bool) -> None:
        """While the alignment runs (in the worker thread) the buttons wait and the dialog says so."""
        self.aligning = on
        self.from_poses.setEnabled(not on)
        if on:
            self.apply_picks.setEnabled(False)
            self.fit_label.setText("Aligning …")
        else:
            self._refresh()

    def _applied(self, row: Any) -> None:
        self._applying(False)
        if row is None:  # the error is shown; the picks stay
            return
        self.applied = row
        self.accept()

    def done(self, result: int) -> None:  # noqa: D102
        if self.aligning and result != QtWidgets.QDialog.DialogCode.Accepted:
            # Close or Esc while the pair is being aligned: the result still comes and becomes the edge, so
            # the dialog waits for it (and closes then, when it worked)
            self.fit_label.setText("Aligning … the dialog closes when it is done")
            return
        for view in self.views.values():
            view.close()
        super().done(result)
