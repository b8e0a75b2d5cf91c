"""Georeference: fit the site frame to surveyed control points (``engine.app.georef``), see every point's residual
(and its leave-one-out residual, where a wrong control point stands out), leave points out of the fit, and
save the georeference file that the export applies."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from PySide6 import QtCore, QtWidgets

from engine.app.georef import TABLE_COLUMNS
from engine.core.errors import WednesdayError
from wednesday_gui import fmt
from wednesday_gui.controller import Controller

COLUMNS = TABLE_COLUMNS


class GeorefDialog(QtWidgets.QDialog):
    def __init__(self, controller: Controller, parent: QtWidgets.QWidget | None = None):
        super().__init__(parent)
        self.setWindowTitle("Georeference from control points")
        self.setObjectName("georefDialog")
        self.controller = controller
        self.session = controller.session
        self.settings = controller.settings
        self.result: Any | None = None
        self.saved: Path | None = None

        self.targets = self._file_row(str(self.settings.value("georefTargets", "")),
                                      "Targets picked in the scans: lines 'target, scan, x, y, z' in each scan's "
                                      "own coordinates")
        self.control = self._file_row(str(self.settings.value("georefControl", "")),
                                      "Surveyed control points: lines 'target, X, Y, Z' in the site frame")
        self.level = QtWidgets.QCheckBox("Levelled scanners: rotation about the vertical axis only")
        self.level.setToolTip("Fit only a rotation about z and a translation (two control points suffice)")
        self.northing = QtWidgets.QCheckBox("The control file lists northing before easting (N, E, H)")
        form = QtWidgets.QFormLayout()
        form.addRow("Targets", self.targets[0])
        form.addRow("Control", self.control[0])
        form.addRow("", self.level)
        form.addRow("", self.northing)

        self.table = QtWidgets.QTableWidget(0, len(COLUMNS))
        self.table.setObjectName("georefTable")
        u = fmt.length_unit(self.session.units)
        self.table.setHorizontalHeaderLabels([c if i < 3 else f"{c} ({u})" for i, c in enumerate(COLUMNS)])
        self.table.horizontalHeader().setSectionResizeMode(QtWidgets.QHeaderView.ResizeMode.ResizeToContents)
        self.table.setEditTriggers(QtWidgets.QAbstractItemView.EditTrigger.NoEditTriggers)
        self.table.itemChanged.connect(self._toggled)
        self.summary = QtWidgets.QLabel("Choose the two files and press Fit.")
        self.summary.setObjectName("georefSummary")
        self.summary.setWordWrap(True)
        self.summary.setTextInteractionFlags(QtCore.Qt.TextInteractionFlag.TextSelectableByMouse)

        self.buttons = QtWidgets.QDialogButtonBox()
        self.pick_btn = self.buttons.addButton("Pick targets…", QtWidgets.QDialogButtonBox.ButtonRole.ActionRole)
        self.pick_btn.setToolTip("Pick the targets in the scans (names from the control file); saves a targets file")
        self.pick_btn.clicked.connect(lambda: self.pick_targets())
        self.fit_btn = self.buttons.addButton("Fit", QtWidgets.QDialogButtonBox.ButtonRole.ActionRole)
        self.save_btn = self.buttons.addButton("Save georeference…", QtWidgets.QDialogButtonBox.ButtonRole.ActionRole)
        self.save_btn.setEnabled(False)
        close = self.buttons.addButton(QtWidgets.QDialogButtonBox.StandardButton.Close)
        self.fit_btn.clicked.connect(lambda: self.fit())
        self.save_btn.clicked.connect(lambda: self.save())
        close.clicked.connect(self.close)
        lay = QtWidgets.QVBoxLayout(self)
        lay.addLayout(form)
        note = QtWidgets.QLabel("Untick 'in fit' to check a control point without fitting to it.")
        note.setWordWrap(True)
        lay.addWidget(note)
        lay.addWidget(self.table, 1)
        lay.addWidget(self.summary)
        lay.addWidget(self.buttons)
        self.resize(820, 480)
        self._filling = False
        # a fit belongs to the files and options it was made with: changing them clears it
        for edit in (self.targets[1], self.control[1]):
            edit.textChanged.connect(self._invalidate)
        for box in (self.level, self.northing):
            box.toggled.connect(self._invalidate)

    def _invalidate(self) -> None:
        self.result = None
        self.save_btn.setEnabled(False)
        self.table.setRowCount(0)
        self.summary.setText("Press Fit.")

    def _file_row(self, value: str, tip: str) -> tuple[QtWidgets.QWidget, QtWidgets.QLineEdit]:
        w = QtWidgets.QWidget()
        row = QtWidgets.QHBoxLayout(w)
        row.setContentsMargins(0, 0, 0, 0)
        edit = QtWidgets.QLineEdit(value)
        edit.setToolTip(tip)
        browse = QtWidgets.QPushButton("Browse…")
        browse.clicked.connect(lambda: self._browse(edit))
        row.addWidget(edit, 1)
        row.addWidget(browse)
        return w, edit

    def _browse(self, edit: QtWidgets.QLineEdit) -> None:
        f, _ = QtWidgets.QFileDialog.getOpenFileName(self, "Choose a file", edit.text(),
                                                     "Point lists (*.csv *.txt *.tsv);;All files (*)")
        if f:
            edit.setText(f)

    def pick_targets(self, modal: bool = True) -> Any:
        """The picking dialog, with the control file's names and the targets file's picks when they read; a
        saved targets file becomes this dialog's and is fitted. ``modal=False`` returns the open dialog."""
        from engine.app.georef import read_control, read_targets
        from wednesday_gui.target_picks import TargetPickDialog

        names: list[str] = []
        picks: list[tuple[str, str, Any]] = []
        c, t = self.control[1].text().strip(), self.targets[1].text().strip()
        try:
            names = list(read_control(c, self.northing.isChecked())) if c else []
        except WednesdayError:
            pass  # picking needs no control file; the fit will say what is wrong with it
        try:
            picks = [(o.target, o.scan, o.local) for o in read_targets(t)] if t and Path(t).is_file() else []
        except WednesdayError:
            pass
        dlg = TargetPickDialog(self.controller, names, picks, self)
        dlg.accepted.connect(lambda: self._picked(dlg))
        dlg.finished.connect(dlg.deleteLater)
        if not modal:
            dlg.show()
            return dlg
        dlg.exec()
        return dlg

    def _picked(self, dlg: Any) -> None:
        if dlg.saved is not None:
            self.targets[1].setText(str(dlg.saved))
            if self.control[1].text().strip():
                self.fit()

    def left_out(self) -> list[str]:
        out = []
        for r in range(self.table.rowCount()):
            box = self.table.item(r, 1)
            if box is not None and box.checkState() != QtCore.Qt.CheckState.Checked:
                out.append(self.table.item(r, 0).text())
        return out

    def fit(self, exclude: list[str] | None = None) -> bool:
        """Fit with the files and options shown; False (and the error in the summary) when it cannot."""
        if self.controller._busy_refusal():
            return False
        t, c = self.targets[1].text().strip(), self.control[1].text().strip()
        if not t or not c:
            self.summary.setText("Choose the targets file and the control file.")
            return False
        self.settings.setValue("georefTargets", t)
        self.settings.setValue("georefControl", c)
        try:
            geo = self.session.georeference(t, c, mode="level" if self.level.isChecked() else "rigid",
                                            northing_first=self.northing.isChecked(),
                                            exclude=self.left_out() if exclude is None else exclude)
        except WednesdayError as exc:
            # the table keeps the ticks (the user can tick a point back in), the fit is gone
            self.result = None
            self.save_btn.setEnabled(False)
            hint = getattr(exc, "hint", "")
            self.summary.setText(f"<b>Cannot fit:</b> {exc}" + (f"<br>{hint}" if hint else ""))
            return False
        self.result = geo
        self._fill(geo)
        self.save_btn.setEnabled(True)
        return True

    def _fill(self, geo: Any) -> None:
        self._filling = True
        self.table.setRowCount(len(geo.points))
        units = self.session.units

        def v(x: float) -> str:  # in the table's unit (mm for scans in metres)
            return fmt.length_value(x, units)

        for r, p in enumerate(geo.points):
            cells = [p.target, "", str(len(p.scans)), *p.table_cells(v)]
            for col, text in enumerate(cells):
                item = QtWidgets.QTableWidgetItem(text)
                if col == 1:
                    item.setFlags(item.flags() | QtCore.Qt.ItemFlag.ItemIsUserCheckable)
                    item.setCheckState(QtCore.Qt.CheckState.Checked if p.used else QtCore.Qt.CheckState.Unchecked)
                item.setToolTip(", ".join(p.scans) if col == 2 else "")
                self.table.setItem(r, col, item)
        self._filling = False
        lines = [f"<b>{len(geo.used)} control points fitted ({geo.mode})</b>: RMS {fmt.length(geo.rms, units)}, "
                 f"max {fmt.length(geo.max_error, units)}."]
        worst = max(geo.points, key=lambda p: p.loo_error or 0.0)
        if worst.loo_error is not None and len(geo.points) > 3:
            lines.append(f"Largest leave-one-out residual: {worst.target} ({fmt.length(worst.loo_error, units)}).")
        if geo.unmatched_targets:
            lines.append(f"Picked but not surveyed: {', '.join(geo.unmatched_targets)}.")
        if geo.unused_control:
            lines.append(f"Surveyed but picked in no scan: {', '.join(geo.unused_control)}.")
        lines.append(f"Geometry factor {geo.geometry_factor:.2g}.")
        lines += [f"<br><b>Check:</b> {w}." for w in geo.warnings]
        self.summary.setText(" ".join(lines))

    def _toggled(self, item: QtWidgets.QTableWidgetItem) -> None:
        # refit after the signal returns (the fit rebuilds the table, this item included)
        if not self._filling and item.column() == 1 and self.table.rowCount():
            QtCore.QTimer.singleShot(0, self.fit)

    def save(self, path: str | Path | None = None) -> Path | None:
        """Write the georeference file (asks where when ``path`` is None); the export dialog offers it next."""
        if self.result is None:
            return None
        if path is None:
            start = self.session.remembered_georeference()
            if start is None and self.session.project_file is not None:
                start = self.session.project_file.with_name(self.session.project_file.stem + ".georef.json")
            if start is None and self.session.folder is not None:
                start = self.session.folder.parent / "georef.json"
            path, _ = QtWidgets.QFileDialog.getSaveFileName(self, "Save georeference", str(start),
                                                            "Georeference (*.json)")
            if not path:
                return None
        try:
            self.saved = self.result.write(path)
            self.session.remember_georeference(self.saved)
        except WednesdayError as exc:
            self.controller.show_error(exc)
            return None
        self.controller.message.emit(f"Georeference saved to {self.saved}; Export… can use it", 8000)
        return self.saved
