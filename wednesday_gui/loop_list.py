"""The loops of the pose graph after a run: a cycle basis of the used edges, each with how far the composition
of its edges' transforms is from the identity (rotation and translation misclosure), worst first. Selecting a
loop highlights its edges in the 3D view and the pose graph; double-clicking one selects its worst edge."""

from __future__ import annotations

from typing import Any

from PySide6 import QtCore, QtWidgets

from engine.core.graph import EdgeKey
from wednesday_gui import fmt
from wednesday_gui.controller import Controller


class LoopList(QtWidgets.QWidget):
    def __init__(self, controller: Controller, parent: QtWidgets.QWidget | None = None):
        super().__init__(parent)
        self.controller = controller
        self.session = controller.session
        self.tree = QtWidgets.QTreeWidget()
        self.tree.setObjectName("loopList")
        self.tree.setColumnCount(5)
        self.tree.setHeaderLabels(["#", "Rotation", "Translation", "Edges", "Scans"])
        self.tree.headerItem().setToolTip(1, "Rotation misclosure: the angle of the composition of the loop's edges")
        self.tree.headerItem().setToolTip(2, "Translation misclosure: how far the composition moves the first "
                                             "scan's centroid")
        self.tree.setRootIsDecorated(False)
        self.tree.setUniformRowHeights(True)
        self.tree.setAlternatingRowColors(True)
        self.tree.setSelectionMode(QtWidgets.QAbstractItemView.SelectionMode.SingleSelection)
        self.tree.setToolTip("The loops of the used edges, worst first: select one to highlight its edges in the "
                             "3D view and the pose graph; double-click to select the loop's edge with the "
                             "largest residual.")
        hdr = self.tree.header()
        for c in range(4):
            hdr.setSectionResizeMode(c, QtWidgets.QHeaderView.ResizeMode.ResizeToContents)
        hdr.setStretchLastSection(True)
        self.tree.itemSelectionChanged.connect(self._selection_changed)
        self.tree.itemDoubleClicked.connect(self._double_clicked)
        self.summary = QtWidgets.QLabel("")
        self.summary.setWordWrap(True)
        lay = QtWidgets.QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addWidget(self.summary)
        lay.addWidget(self.tree)
        self.loops: list[Any] = []
        self._updating = False
        controller.bridge.event.connect(self._on_event)
        self.rebuild()

    def _on_event(self, event: str, info: dict[str, Any]) -> None:
        if event in ("opened", "closed", "run_finished", "graph", "edges", "config"):
            if not self.session.busy:
                self.rebuild()
        elif event == "selection" and "loop" in info:
            self._show_selection(info["loop"])

    def rebuild(self) -> None:
        self._updating = True
        try:
            self.tree.clear()
            self.loops = self.session.loops() if self.session.has_project else []
            units = self.session.units if self.session.has_project else "m"
            short = fmt.node_labels(self.session.scan_names) if self.loops else {}
            for i, lp in enumerate(self.loops):
                it = QtWidgets.QTreeWidgetItem([
                    str(i + 1), f"{fmt.angle(lp.rotation_deg)}°", fmt.length(lp.translation, units),
                    str(len(lp.edges)), " → ".join(short.get(n, n) for n in lp.scans),
                ])
                it.setData(0, QtCore.Qt.ItemDataRole.UserRole, i)
                it.setToolTip(4, " → ".join(lp.scans))
                for c in (0, 1, 2, 3):
                    it.setTextAlignment(c, QtCore.Qt.AlignmentFlag.AlignRight | QtCore.Qt.AlignmentFlag.AlignVCenter)
                self.tree.addTopLevelItem(it)
            if not self.session.has_project:
                self.summary.setText("")
            elif not self.loops:
                self.summary.setText("No loops: the alignment has not finished, or its used edges form a tree "
                                     "(no loop to check them against).")
            else:
                worst = self.loops[0]
                self.summary.setText(f"{len(self.loops)} loops of used edges, worst first: the worst misses "
                                     f"{fmt.angle(worst.rotation_deg)}° and {fmt.length(worst.translation, units)}.")
        finally:
            self._updating = False
        selected = self.session.selected_loop if self.session.has_project else None
        if selected is not None and not any(tuple(lp.edges) == selected for lp in self.loops):
            self.controller.select_loop(None)  # its loop is gone (edges changed, or re-run)
        else:
            self._show_selection(selected)

    def _selection_changed(self) -> None:
        if self._updating:
            return
        items = self.tree.selectedItems()
        if not items:
            self.controller.select_loop(None)
            return
        self.controller.select_loop(self.loops[int(items[0].data(0, QtCore.Qt.ItemDataRole.UserRole))].edges)

    def _double_clicked(self, item: QtWidgets.QTreeWidgetItem, _column: int) -> None:
        lp = self.loops[int(item.data(0, QtCore.Qt.ItemDataRole.UserRole))]
        rows = {r.key: r for r in self.session.edge_rows()}

        def residual(k: EdgeKey) -> float:
            r = rows.get(k)
            v = None if r is None else (r.global_rmse if r.global_rmse is not None else r.fit_rmse)
            return -1.0 if v is None else float(v)

        self.controller.select_edge(max(lp.edges, key=residual))

    def select_loop(self, index: int) -> None:
        """Select the ``index``-th loop (0: the worst), as a click on its row does."""
        self.tree.setCurrentItem(self.tree.topLevelItem(index))

    def _show_selection(self, keys: tuple[EdgeKey, ...] | None) -> None:
        self._updating = True
        try:
            for i in range(self.tree.topLevelItemCount()):
                it = self.tree.topLevelItem(i)
                lp = self.loops[int(it.data(0, QtCore.Qt.ItemDataRole.UserRole))]
                it.setSelected(keys is not None and tuple(lp.edges) == tuple(keys))
        finally:
            self._updating = False
