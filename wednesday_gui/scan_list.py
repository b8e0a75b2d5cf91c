"""The scans: visibility checkbox, colour, point count, reference marker; selecting one selects it in the
session, the context menu fixes the reference or leaves the scan out of the alignment."""

from __future__ import annotations

from typing import Any

from PySide6 import QtCore, QtGui, QtWidgets

from wednesday_gui import fmt
from wednesday_gui.colors import scan_color
from wednesday_gui.controller import Controller

REF_MARK = "★"


class ScanList(QtWidgets.QWidget):
    visibility_changed = QtCore.Signal(str, bool)
    zoom_requested = QtCore.Signal(str)

    def __init__(self, controller: Controller, parent: QtWidgets.QWidget | None = None):
        super().__init__(parent)
        self.controller = controller
        self.session = controller.session
        self.tree = QtWidgets.QTreeWidget()
        self.tree.setObjectName("scanList")
        self.tree.setColumnCount(4)
        self.tree.setHeaderLabels(["Scan", "Points", "", "σ pos."])
        self.tree.headerItem().setToolTip(3, "Pose uncertainty after a run: the largest 1-sigma position error at the "
                                             "scan's centroid (the tooltip has the rotation and the 95 % bounds)")
        self.tree.setRootIsDecorated(False)
        self.tree.setUniformRowHeights(True)
        self.tree.setAlternatingRowColors(True)
        self.tree.setContextMenuPolicy(QtCore.Qt.ContextMenuPolicy.CustomContextMenu)
        self.tree.customContextMenuRequested.connect(self._menu)
        self.tree.itemChanged.connect(self._item_changed)
        self.tree.itemSelectionChanged.connect(self._selection_changed)
        self.tree.itemDoubleClicked.connect(lambda it, _c: self.zoom_requested.emit(it.data(0, QtCore.Qt.ItemDataRole.UserRole)))
        self.tree.setToolTip("Tick to show a scan in the 3D view; right-click to make it the reference scan "
                             "(the one whose pose fixes the frame); double-click to zoom to it.")
        hdr = self.tree.header()
        hdr.setSectionResizeMode(0, QtWidgets.QHeaderView.ResizeMode.Stretch)
        hdr.setSectionResizeMode(1, QtWidgets.QHeaderView.ResizeMode.ResizeToContents)
        hdr.setSectionResizeMode(2, QtWidgets.QHeaderView.ResizeMode.ResizeToContents)
        hdr.setSectionResizeMode(3, QtWidgets.QHeaderView.ResizeMode.ResizeToContents)
        hdr.setStretchLastSection(False)
        bar = QtWidgets.QHBoxLayout()
        self.all_btn = QtWidgets.QToolButton(text="All")
        self.all_btn.setToolTip("Show all scans")
        self.all_btn.clicked.connect(lambda: self.set_all_visible(True))
        self.none_btn = QtWidgets.QToolButton(text="None")
        self.none_btn.setToolTip("Hide all scans")
        self.none_btn.clicked.connect(lambda: self.set_all_visible(False))
        self.count = QtWidgets.QLabel("")
        bar.addWidget(self.all_btn)
        bar.addWidget(self.none_btn)
        bar.addStretch(1)
        bar.addWidget(self.count)
        lay = QtWidgets.QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addLayout(bar)
        lay.addWidget(self.tree)
        self._updating = False
        controller.bridge.event.connect(self._on_event)

    # ---------------------------------------------------------------------------------------- events
    def _on_event(self, event: str, info: dict[str, Any]) -> None:
        if event in ("opened", "closed"):
            self.rebuild()
        elif event in ("reference", "run_finished", "edges", "config"):
            if not self.session.busy:
                self.refresh_flags()
        elif event == "selection":
            self._show_selection(info.get("scan"))

    def rebuild(self) -> None:
        self._updating = True
        self.tree.clear()
        for row in self.session.scan_rows():
            it = QtWidgets.QTreeWidgetItem([row.name, f"{row.num_points:,}", "", ""])
            it.setData(0, QtCore.Qt.ItemDataRole.UserRole, row.name)
            it.setFlags(it.flags() | QtCore.Qt.ItemFlag.ItemIsUserCheckable)
            it.setCheckState(0, QtCore.Qt.CheckState.Checked)
            pm = QtGui.QPixmap(12, 12)
            pm.fill(QtGui.QColor(scan_color(row.index)))
            it.setIcon(0, QtGui.QIcon(pm))
            it.setTextAlignment(1, QtCore.Qt.AlignmentFlag.AlignRight | QtCore.Qt.AlignmentFlag.AlignVCenter)
            it.setTextAlignment(3, QtCore.Qt.AlignmentFlag.AlignRight | QtCore.Qt.AlignmentFlag.AlignVCenter)
            it.setToolTip(0, str(row.source_path))
            self.tree.addTopLevelItem(it)
        self._updating = False
        self.refresh_flags()

    def refresh_flags(self) -> None:
        rows = {r.name: r for r in self.session.scan_rows()}
        self._updating = True
        for i in range(self.tree.topLevelItemCount()):
            it = self.tree.topLevelItem(i)
            r = rows.get(it.data(0, QtCore.Qt.ItemDataRole.UserRole))
            if r is None:
                continue
            flags = []
            if r.is_reference:
                flags.append(REF_MARK)
            if r.has_colors:
                flags.append("RGB")
            if r.has_intensity:
                flags.append("I")
            if r.excluded:
                flags.append("out")
            it.setText(2, " ".join(flags))
            left = ("left out by you: its edges are unused (right-click to bring it back)" if r.excluded
                    else "left out: not connected to the largest group")
            tips = ["reference scan (fixes the frame)" if r.is_reference else "",
                    "" if r.included else left,
                    "has colours" if r.has_colors else "", "has intensity" if r.has_intensity else ""]
            it.setToolTip(2, "\n".join(t for t in tips if t) or "")
            u = r.uncertainty
            if u is None or not r.included:
                it.setText(3, "")
                it.setToolTip(3, "no uncertainty: the alignment has not finished" if r.included else "")
            elif u.reference:
                it.setText(3, "ref.")
                it.setToolTip(3, "the reference scan fixes the frame: the others' uncertainty is relative to it")
            else:
                it.setText(3, fmt.length(u.position_sigma, r.units))
                it.setToolTip(3, f"pose uncertainty (1 sigma, at the scan's centroid): position "
                                 f"{fmt.length(u.position_sigma, r.units)}, rotation {u.rotation_sigma_deg:.3g}°\n"
                                 f"95 %: position {fmt.length(u.position_95, r.units)}, rotation "
                                 f"{u.rotation_95_deg:.3g}°")
            font = it.font(0)
            font.setBold(r.is_reference)
            font.setStrikeOut(not r.included)
            it.setFont(0, font)
        self._updating = False
        vis = len(self.visible_scans())
        self.count.setText(f"{vis}/{self.tree.topLevelItemCount()} shown")

    def _show_selection(self, name: str | None) -> None:
        self._updating = True
        for i in range(self.tree.topLevelItemCount()):
            it = self.tree.topLevelItem(i)
            it.setSelected(it.data(0, QtCore.Qt.ItemDataRole.UserRole) == name)
        self._updating = False

    # ------------------------------------------------------------------------------------------ user
    def _item_changed(self, item: QtWidgets.QTreeWidgetItem, column: int) -> None:
        if self._updating or column != 0:
            return
        name = item.data(0, QtCore.Qt.ItemDataRole.UserRole)
        self.visibility_changed.emit(name, item.checkState(0) == QtCore.Qt.CheckState.Checked)
        self.count.setText(f"{len(self.visible_scans())}/{self.tree.topLevelItemCount()} shown")

    def _selection_changed(self) -> None:
        if self._updating:
            return
        items = self.tree.selectedItems()
        self.controller.select_scan(items[0].data(0, QtCore.Qt.ItemDataRole.UserRole) if items else None)

    def visible_scans(self) -> list[str]:
        out = []
        for i in range(self.tree.topLevelItemCount()):
            it = self.tree.topLevelItem(i)
            if it.checkState(0) == QtCore.Qt.CheckState.Checked:
                out.append(it.data(0, QtCore.Qt.ItemDataRole.UserRole))
        return out

    def set_visible(self, name: str, visible: bool) -> None:
        for i in range(self.tree.topLevelItemCount()):
            it = self.tree.topLevelItem(i)
            if it.data(0, QtCore.Qt.ItemDataRole.UserRole) == name:
                it.setCheckState(0, QtCore.Qt.CheckState.Checked if visible else QtCore.Qt.CheckState.Unchecked)

    def set_all_visible(self, visible: bool, only: str | None = None) -> None:
        for i in range(self.tree.topLevelItemCount()):
            it = self.tree.topLevelItem(i)
            name = it.data(0, QtCore.Qt.ItemDataRole.UserRole)
            on = visible if only is None else name == only
            it.setCheckState(0, QtCore.Qt.CheckState.Checked if on else QtCore.Qt.CheckState.Unchecked)

    def context_menu(self, name: str) -> QtWidgets.QMenu:
        """The context menu of a scan (built without showing it, so tests can trigger its actions)."""
        m = QtWidgets.QMenu(self)
        ref = m.addAction("Set as reference scan", lambda: self.controller.set_reference(name))
        ref.setToolTip("This scan keeps its pose (its prior, or the identity); the others are placed relative to it")
        ref.setEnabled(not self.session.busy and self.session.reference != name)
        row = next((r for r in self.session.scan_rows() if r.name == name), None)
        if row is not None and row.excluded:
            out = m.addAction("Bring back into the alignment",
                              lambda: self.controller.set_scans_excluded([name], False))
        else:
            out = m.addAction("Leave out of the alignment", lambda: self.controller.set_scans_excluded([name], True))
            out.setToolTip("Its pair results stay; its edges go unused and exports skip it (undoable)")
        out.setEnabled(not self.session.busy)
        m.addSeparator()
        m.addAction("Show only this scan", lambda: self.set_all_visible(True, only=name))
        m.addAction("Show all scans", lambda: self.set_all_visible(True))
        m.addAction("Zoom to scan", lambda: self.zoom_requested.emit(name))
        return m

    def _menu(self, pos: QtCore.QPoint) -> None:
        it = self.tree.itemAt(pos)
        if it is None:
            return
        m = self.context_menu(it.data(0, QtCore.Qt.ItemDataRole.UserRole))
        m.setAttribute(QtCore.Qt.WidgetAttribute.WA_DeleteOnClose)
        m.popup(self.tree.viewport().mapToGlobal(pos))
