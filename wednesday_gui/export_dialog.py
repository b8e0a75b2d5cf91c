"""Export: the aligned clouds (merged and/or per scan; PLY, E57, LAZ through ``engine.export``), the pose
tables and the analysis files, with progress and Cancel. Runs in the worker thread."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from PySide6 import QtCore, QtGui, QtWidgets

from engine.app.session import ExportOptions, ExportOutcome, export_available
from wednesday_gui.controller import Controller

FORMATS = (("ply", "PLY"), ("e57", "E57"), ("laz", "LAZ"), ("las", "LAS"))


class ExportDialog(QtWidgets.QDialog):
    def __init__(self, controller: Controller, parent: QtWidgets.QWidget | None = None,
                 georef: Path | None = None):
        super().__init__(parent)
        self.setWindowTitle("Export alignment")
        self.setObjectName("exportDialog")
        self.controller = controller
        self.session = controller.session
        self.outcome: ExportOutcome | None = None
        available, why = export_available()
        self.available = available

        default = controller.settings.value("exportDir", "")
        if not default and self.session.folder is not None:
            default = str(self.session.folder.parent / f"{self.session.folder.name}-aligned")
        self.out_edit = QtWidgets.QLineEdit(str(default))
        self.out_edit.setToolTip("Folder the files are written into (created if needed)")
        browse = QtWidgets.QPushButton("Browse…")
        browse.clicked.connect(self._browse)
        out_row = QtWidgets.QHBoxLayout()
        out_row.addWidget(self.out_edit, 1)
        out_row.addWidget(browse)

        self.format_boxes: dict[str, QtWidgets.QCheckBox] = {}
        fmt_row = QtWidgets.QHBoxLayout()
        for key, label in FORMATS:
            cb = QtWidgets.QCheckBox(label)
            cb.setChecked(key in ("ply", "e57"))
            cb.setEnabled(available)
            self.format_boxes[key] = cb
            fmt_row.addWidget(cb)
        fmt_row.addStretch(1)
        self.merged = QtWidgets.QCheckBox("one merged cloud")
        self.merged.setChecked(True)
        self.per_scan = QtWidgets.QCheckBox("one file per scan (with its pose)")
        self.voxel = QtWidgets.QLineEdit()
        self.voxel.setPlaceholderText("full resolution")
        self.voxel.setToolTip(f"Thin the merged cloud to one point per voxel of this size ({self.session.units}); "
                              "empty = every point")
        self.poses = QtWidgets.QCheckBox("pose tables (4×4 per scan)")
        self.poses.setChecked(available)
        self.poses.setEnabled(available)
        self.analysis = QtWidgets.QCheckBox("analysis files (poses.json, graph.json, summary.json, config.yaml)")
        self.analysis.setChecked(True)
        self.georef = QtWidgets.QLineEdit("" if georef is None else str(georef))
        self.georef.setObjectName("exportGeoref")
        self.georef.setPlaceholderText("none: the alignment's frame")
        self.georef.setToolTip("A georeference file (File > Georeference…, or `wednesday georef`): the clouds and "
                               "pose tables are written in the site frame")
        georef_browse = QtWidgets.QPushButton("Browse…")
        georef_browse.clicked.connect(self._browse_georef)
        georef_row = QtWidgets.QHBoxLayout()
        georef_row.addWidget(self.georef, 1)
        georef_row.addWidget(georef_browse)

        form = QtWidgets.QFormLayout()
        form.addRow("Folder", out_row)
        form.addRow("Formats", fmt_row)
        form.addRow("", self.merged)
        form.addRow("", self.per_scan)
        self.voxel_label = QtWidgets.QLabel(f"Voxel ({self.session.units})")
        form.addRow(self.voxel_label, self.voxel)
        form.addRow("Site frame", georef_row)
        form.addRow("Also", self.poses)
        form.addRow("", self.analysis)
        self.note = QtWidgets.QLabel("" if available else
                                     f"Point cloud export is not available in this installation ({why}). "
                                     "The analysis files can still be written.")
        self.note.setWordWrap(True)
        self.note.setStyleSheet("color: #b26a00;")
        self.progress = QtWidgets.QProgressBar()
        self.progress.setRange(0, 1)
        self.progress.setValue(0)
        self.status = QtWidgets.QLabel("")
        self.status.setWordWrap(True)
        self.status.setTextInteractionFlags(QtCore.Qt.TextInteractionFlag.TextSelectableByMouse)
        self.buttons = QtWidgets.QDialogButtonBox()
        self.export_btn = self.buttons.addButton("Export", QtWidgets.QDialogButtonBox.ButtonRole.AcceptRole)
        self.cancel_btn = self.buttons.addButton("Cancel", QtWidgets.QDialogButtonBox.ButtonRole.RejectRole)
        self.close_btn = self.buttons.addButton(QtWidgets.QDialogButtonBox.StandardButton.Close)
        self.export_btn.clicked.connect(self.start)
        self.cancel_btn.clicked.connect(self.controller.cancel)
        self.cancel_btn.setEnabled(False)
        self.close_btn.clicked.connect(self.close)
        lay = QtWidgets.QVBoxLayout(self)
        lay.addLayout(form)
        lay.addWidget(self.note)
        lay.addWidget(self.progress)
        lay.addWidget(self.status)
        lay.addWidget(self.buttons)
        self.resize(560, 360)
        self._close_when_done = False
        controller.bridge.event.connect(self._on_event)

    def options(self) -> ExportOptions:
        formats = tuple(k for k, cb in self.format_boxes.items() if cb.isChecked() and cb.isEnabled())
        text = self.voxel.text().strip()
        voxel = float(text) if text else None
        return ExportOptions(
            out_dir=Path(self.out_edit.text()).expanduser().absolute(), formats=formats, merged=self.merged.isChecked(),
            per_scan=self.per_scan.isChecked(), voxel=voxel, pose_tables=self.poses.isChecked() and self.available,
            analysis_files=self.analysis.isChecked(),
            georef=Path(self.georef.text().strip()).expanduser() if self.georef.text().strip() else None,
        )

    def _browse_georef(self) -> None:
        f, _ = QtWidgets.QFileDialog.getOpenFileName(self, "Georeference file", self.georef.text(),
                                                     "Georeference (*.json);;All files (*)")
        if f:
            self.georef.setText(f)

    def _browse(self) -> None:
        d = QtWidgets.QFileDialog.getExistingDirectory(self, "Export into", self.out_edit.text())
        if d:
            self.out_edit.setText(d)

    def start(self) -> bool:
        try:
            opts = self.options()
        except ValueError:
            self.status.setText("The voxel must be a number (or empty for full resolution).")
            return False
        if not self.out_edit.text().strip():
            self.status.setText("Choose an output folder.")
            return False
        warnings = self.session.export_warnings(opts)
        if warnings and not self.controller.confirm("Before exporting", "\n\n".join(warnings), "Export anyway"):
            self.status.setText("Not exported.")
            return False
        self.controller.settings.setValue("exportDir", str(opts.out_dir))
        self.outcome = None
        self.status.setText("Exporting …")
        self.progress.setRange(0, 0)
        ok = self.controller.export(opts, self._done)
        self.export_btn.setEnabled(not ok)
        self.cancel_btn.setEnabled(ok)
        return ok

    def _on_event(self, event: str, info: dict[str, Any]) -> None:
        if event == "config":  # the scan units may have changed: the voxel is read in them
            self.voxel_label.setText(f"Voxel ({self.session.units})")
        if event == "progress" and self.cancel_btn.isEnabled():
            total = info.get("total")
            if total:
                self.progress.setRange(0, int(total))
                self.progress.setValue(int(info.get("done", 0)))
            self.status.setText(f"{info.get('task', '')} {info.get('message', '')}".strip())

    @property
    def exporting(self) -> bool:
        return self.cancel_btn.isEnabled()

    def closeEvent(self, ev: QtGui.QCloseEvent) -> None:  # noqa: N802
        """Closing the dialog (Close, Esc, the window's button) while it exports cancels the export; the
        dialog closes once the export has stopped (it reports to the dialog until then)."""
        if self.exporting:
            self._close_when_done = True
            self.status.setText("Cancelling the export …")
            self._request_cancel()
            ev.ignore()
            return
        super().closeEvent(ev)

    def _request_cancel(self) -> None:
        """Cancel the export; asked again shortly when it has not yet started to listen (just started)."""
        if self._close_when_done and not self.controller.cancel():
            QtCore.QTimer.singleShot(50, self._request_cancel)

    def reject(self) -> None:  # Esc
        if self.exporting:
            self.close()
        else:
            super().reject()

    def _done(self, outcome: ExportOutcome) -> None:
        self.outcome = outcome
        if self._close_when_done:
            self._close_when_done = False
            self.cancel_btn.setEnabled(False)
            self.close()
            return
        self.progress.setRange(0, 1)
        self.progress.setValue(1 if outcome.ok else 0)
        self.export_btn.setEnabled(True)
        self.cancel_btn.setEnabled(False)
        if outcome.ok:
            names = "\n".join(f"  {p.name}" for p in outcome.paths[:14])
            more = f"\n  … {len(outcome.paths) - 14} more" if len(outcome.paths) > 14 else ""
            self.status.setText(f"Wrote {len(outcome.paths)} files into {Path(self.out_edit.text()).expanduser().absolute()}:"
                                f"\n{names}{more}")
        elif outcome.cancelled:
            self.status.setText("Cancelled.")
        else:
            self.status.setText(f"Failed: {outcome.error}")
