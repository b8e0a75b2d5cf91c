"""Pick georeferencing targets in the scans: choose a scan, right-click (or press P over) a target, and the
picked point of the scan (of the shown points: up to two million of the scan's, in its own frame) is listed
under the chosen target name.
The names come from the control file when one is given, so each pick lands on a surveyed point; a target
may be picked in several scans. Save writes the targets file that the georeference reads."""

from __future__ import annotations

import csv
import io
import logging
from pathlib import Path
from typing import Any

import numpy as np
from PySide6 import QtWidgets
from pyvistaqt import QtInteractor

from engine.core.fileio import atomic_write_text
from wednesday_gui.controller import Controller
from wednesday_gui.view3d import BACKGROUND, BACKGROUND_TOP

log = logging.getLogger(__name__)


class TargetPickDialog(QtWidgets.QDialog):
    """``picks`` holds ``(target, scan, xyz in the scan's frame)`` in the order they were made."""

    def __init__(self, controller: Controller, names: list[str] | None = None,
                 picks: list[tuple[str, str, np.ndarray]] | None = None, parent: QtWidgets.QWidget | None = None,
                 max_points: int = 2_000_000):
        super().__init__(parent)
        self.setWindowTitle("Pick georeferencing targets")
        self.setObjectName("targetPickDialog")
        self.controller = controller
        self.session = controller.session
        self.max_points = max_points
        self.picks: list[tuple[str, str, np.ndarray]] = list(picks or [])
        self.saved: Path | None = None
        self.resize(1000, 680)

        self.scan_box = QtWidgets.QComboBox()
        self.scan_box.setObjectName("pickScan")
        for row in self.session.scan_rows():
            if not row.excluded:
                self.scan_box.addItem(row.name)
        self.scan_box.currentTextChanged.connect(self.show_scan)
        self.name_box = QtWidgets.QComboBox()
        self.name_box.setObjectName("pickName")
        self.name_box.setEditable(True)
        self.name_box.addItems(names or [])
        if not names:
            self.name_box.setEditText("T1")
        self.name_box.setToolTip("The target the next pick is of (the names of the control file)")
        top = QtWidgets.QHBoxLayout()
        top.addWidget(QtWidgets.QLabel("Scan"))
        top.addWidget(self.scan_box, 2)
        top.addWidget(QtWidgets.QLabel("Next target"))
        top.addWidget(self.name_box, 1)

        self.view = QtInteractor(self, auto_update=False, border=False)
        self.view.setObjectName("pickView")
        self.view.set_background(BACKGROUND, top=BACKGROUND_TOP)
        self.view.enable_point_picking(callback=lambda p, *_a: self.add_pick(p), show_message=False, use_picker=True,
                                       show_point=False, left_clicking=False)
        help_ = QtWidgets.QLabel("Right-click (or press P over) the centre of a target: the scan point there is "
                                 f"picked (of the shown points: up to {max_points:,} of each scan).")
        help_.setWordWrap(True)
        self.table = QtWidgets.QTableWidget(0, 5)
        self.table.setObjectName("pickTable")
        self.table.setHorizontalHeaderLabels(["target", "scan", f"x ({self.session.units})",
                                              f"y ({self.session.units})", f"z ({self.session.units})"])
        self.table.horizontalHeader().setSectionResizeMode(QtWidgets.QHeaderView.ResizeMode.Stretch)
        self.table.setEditTriggers(QtWidgets.QAbstractItemView.EditTrigger.NoEditTriggers)
        self.table.setSelectionBehavior(QtWidgets.QAbstractItemView.SelectionBehavior.SelectRows)
        self.table.setMaximumHeight(170)
        self.table.setToolTip("Coordinates in each scan's own frame")
        self.remove_btn = QtWidgets.QPushButton("Remove selected")
        self.remove_btn.clicked.connect(self.remove_selected)
        self.save_btn = QtWidgets.QPushButton("Save targets…")
        self.save_btn.setObjectName("pickSave")
        self.save_btn.clicked.connect(lambda: self.save())
        close = QtWidgets.QPushButton("Close")
        close.clicked.connect(self.reject)
        buttons = QtWidgets.QHBoxLayout()
        buttons.addWidget(self.remove_btn)
        buttons.addStretch(1)
        buttons.addWidget(self.save_btn)
        buttons.addWidget(close)
        lay = QtWidgets.QVBoxLayout(self)
        lay.addLayout(top)
        lay.addWidget(self.view.interactor, 1)
        lay.addWidget(help_)
        lay.addWidget(self.table)
        lay.addLayout(buttons)
        if self.scan_box.count():
            self.show_scan(self.scan_box.currentText())
        self._refresh()

    def show_scan(self, name: str) -> None:
        if not name:
            return
        cloud = self.session.display_cloud(name, self.max_points)
        self.view.add_points(np.asarray(cloud.points, dtype=np.float64), color="#7a8a99", point_size=3.0,
                             render_points_as_spheres=False, name="cloud", reset_camera=True, render=False)
        self.view.reset_camera()
        self._refresh()

    def add_pick(self, point: Any, scan: str | None = None, target: str | None = None) -> bool:
        """Record a pick on ``scan`` (default: the one shown) under ``target`` (default: the chosen name), then
        move the name on to the next control point."""
        if point is None:
            return False
        p = np.asarray(point, dtype=np.float64).reshape(3)
        if not np.isfinite(p).all():
            return False
        scan = scan or self.scan_box.currentText()
        target = (target or self.name_box.currentText()).strip()
        if not scan or not target:
            return False
        self.picks = [k for k in self.picks if not (k[0] == target and k[1] == scan)]  # a re-pick replaces
        self.picks.append((target, scan, p))
        self._advance(target)
        self._refresh()
        return True

    def _advance(self, target: str) -> None:
        i = self.name_box.findText(target)
        if 0 <= i < self.name_box.count() - 1:
            self.name_box.setCurrentIndex(i + 1)
        elif i < 0 and target[:1].isalpha() and target[1:].isdigit():  # T7 -> T8 without a control list
            self.name_box.setEditText(f"{target[0]}{int(target[1:]) + 1}")

    def remove_selected(self) -> None:
        rows = sorted({i.row() for i in self.table.selectedIndexes()}, reverse=True)
        for r in rows:
            del self.picks[r]
        self._refresh()

    def text(self) -> str:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["target", "scan", "x", "y", "z"])
        for t, s, p in self.picks:
            w.writerow([t, s, *(f"{v:.17g}" for v in p)])
        return buf.getvalue()

    def save(self, path: str | Path | None = None) -> Path | None:
        """Write the targets file (asks where when ``path`` is None)."""
        if path is None:
            start = str(self.controller.settings.value("georefTargets", "targets.csv"))
            path, _ = QtWidgets.QFileDialog.getSaveFileName(self, "Save targets", start, "CSV (*.csv)")
            if not path:
                return None
        try:
            atomic_write_text(Path(path), self.text())
        except OSError as exc:
            from engine.core.errors import ExportError

            self.controller.show_error(ExportError(path, exc.strerror or str(exc)))
            return None
        self.saved = Path(path)
        self.accept()
        return self.saved

    def _refresh(self) -> None:
        self.table.setRowCount(len(self.picks))
        for r, (t, s, p) in enumerate(self.picks):
            for c, v in enumerate([t, s, *(f"{x:.4f}" for x in p)]):
                self.table.setItem(r, c, QtWidgets.QTableWidgetItem(v))
        shown = self.scan_box.currentText()
        here = [(t, p) for t, s, p in self.picks if s == shown]
        self.view.remove_actor("picks", render=False)
        if here:
            self.view.add_point_labels(np.array([p for _, p in here]), [t for t, _ in here], name="picks",
                                       point_color="#d62728", point_size=12, font_size=14,
                                       render_points_as_spheres=True, always_visible=True, render=False)
        self.view.render()
        self.save_btn.setEnabled(bool(self.picks))
        self.remove_btn.setEnabled(bool(self.picks))

    def done(self, result: int) -> None:  # noqa: D102
        self.view.close()
        super().done(result)
