"""The edge table: every candidate pair with its evidence (method, overlap, inliers, fit RMSE), its
agreement with the global poses after each stage, its averaging weight and an enabled checkbox. Sorted by
the global RMSE (worst first) by default; rows that disagree with the poses are tinted."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from PySide6 import QtCore, QtGui, QtWidgets

from engine.app.session import EdgeRow
from engine.core.graph import EdgeKey
from wednesday_gui import fmt
from wednesday_gui.colors import residual_fraction
from wednesday_gui.controller import Controller
from wednesday_gui.flow_layout import FlowLayout

SORT_ROLE = int(QtCore.Qt.ItemDataRole.UserRole) + 1
KEY_ROLE = int(QtCore.Qt.ItemDataRole.UserRole) + 2

#: stages whose edge residuals get their own columns (in pipeline order, when they recorded residuals)
RESIDUAL_STAGES = ("spanning_tree", "rotation_averaging", "translation_averaging", "diffusion_refinement")


@dataclass(frozen=True)
class Column:
    key: str
    title: str
    tip: str
    value: Callable[[EdgeRow], Any]  # the sort value (None = no value)
    text: Callable[[EdgeRow], str]
    align_right: bool = True


def _global_sort(r: EdgeRow) -> float | None:
    """Enabled edges by their global RMSE, then the disabled ones (also by it), then those without one."""
    v = r.global_rmse
    if v is None:
        return None
    return v if r.used else -1e200 + v


def _num(v: Any) -> float | None:
    return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else float(v)


class EdgeTableModel(QtCore.QAbstractTableModel):
    """Rows are :class:`engine.app.session.EdgeRow` snapshots; toggling the checkbox asks ``on_toggle``."""

    def __init__(self, units: str = "m", parent: QtCore.QObject | None = None):
        super().__init__(parent)
        self.rows: list[EdgeRow] = []
        self.units = units
        self.voxel: float | None = None
        self.stages: list[str] = []
        self.columns: list[Column] = self._columns([])
        self.on_toggle: Callable[[EdgeKey, bool], Any] | None = None
        self._index: dict[EdgeKey, int] = {}

    # --------------------------------------------------------------------------------------- columns
    def _columns(self, stages: list[str]) -> list[Column]:
        u = fmt.length_unit(self.units)
        L = self.units  # noqa: N806

        cols = [
            Column("enabled", "On", "Enabled: used by the global stages (Space toggles, Del disables)",
                   lambda r: int(r.enabled), lambda r: "", False),
            Column("source", "Source", "Source scan", lambda r: r.source, lambda r: fmt.short_name(r.source, 30), False),
            Column("target", "Target", "Target scan", lambda r: r.target, lambda r: fmt.short_name(r.target, 30), False),
            Column("global_rmse", f"Global RMSE ({u})",
                   "RMSE of the edge's inlier correspondences under the current global poses (after the latest "
                   "stage): large = this edge disagrees with the rest of the graph. Sorted worst first, "
                   "enabled edges before disabled ones",
                   _global_sort, lambda r: fmt.length_value(r.global_rmse, L)),
            Column("fit_rmse", f"Fit RMSE ({u})", "RMSE of the edge's inliers under its own transform",
                   lambda r: r.fit_rmse, lambda r: fmt.length_value(r.fit_rmse, L)),
            Column("overlap", "Overlap", "Fraction of the smaller scan within the inlier distance of the other",
                   lambda r: r.overlap, lambda r: fmt.fraction(r.overlap)),
            Column("inliers", "Corresp.", "Correspondences the edge keeps: point pairs within the inlier distance "
                   "under its transform, a sample of at most pairwise.max_correspondences",
                   lambda r: r.inliers, lambda r: "" if r.inliers is None else f"{r.inliers:,}"),
            Column("weight", "Weight", "Trust weight from robust rotation averaging (0..1)",
                   lambda r: r.weight if r.used else None, lambda r: f"{r.weight:.2f}" if r.used else ""),
        ]
        for s in stages:
            ab = fmt.STAGE_ABBREV.get(s, s[:2].upper())
            title = fmt.stage_title(s)
            cols.append(Column(
                f"{s}:rot", f"{ab} Δr (°)", f"Rotation difference between the edge and the global poses after {title}",
                lambda r, s=s: r.residual("rotation_deg", s), lambda r, s=s: fmt.angle(r.residual("rotation_deg", s)),
            ))
            cols.append(Column(
                f"{s}:trans", f"{ab} Δt ({u})",
                f"Translation difference between the edge and the global poses after {title}",
                lambda r, s=s: r.residual("translation", s),
                lambda r, s=s: fmt.length_value(r.residual("translation", s), L),
            ))
        cols += [
            Column("state", "State", "enabled; disabled (by you); auto-disabled (by the spanning tree's consistency "
                   "check, with its finding); rejected (by pairwise verification, with the reason)",
                   lambda r: r.state, lambda r: f"{r.state}: {r.why}" if r.why else r.state, False),
            Column("method", "Method", "Pairwise registration method", lambda r: r.method, lambda r: r.method, False),
        ]
        return cols

    def column_index(self, key: str) -> int:
        return next(i for i, c in enumerate(self.columns) if c.key == key)

    # ------------------------------------------------------------------------------------------ data
    def set_rows(self, rows: list[EdgeRow], units: str, voxel: float | None, stage_order: list[str]) -> None:
        seen = [s for s in stage_order if s in RESIDUAL_STAGES and any(s in r.residuals for r in rows)]
        if not seen:
            seen = [s for s in stage_order if s in RESIDUAL_STAGES]
        same_shape = [r.key for r in rows] == [r.key for r in self.rows] and seen == self.stages and units == self.units
        self.voxel = voxel
        if same_shape:
            self.rows = list(rows)
            if rows:
                self.dataChanged.emit(self.index(0, 0), self.index(len(rows) - 1, len(self.columns) - 1))
            return
        self.beginResetModel()
        self.rows = list(rows)
        self.units = units
        self.stages = seen
        self.columns = self._columns(seen)
        self._index = {r.key: i for i, r in enumerate(rows)}
        self.endResetModel()

    def row_of(self, key: EdgeKey) -> int | None:
        i = self._index.get(key)
        if i is None:
            i = self._index.get((key[1], key[0]))
        return i

    def rowCount(self, parent: QtCore.QModelIndex | QtCore.QPersistentModelIndex = QtCore.QModelIndex()) -> int:  # noqa: B008, N802
        return 0 if parent.isValid() else len(self.rows)

    def columnCount(self, parent: QtCore.QModelIndex | QtCore.QPersistentModelIndex = QtCore.QModelIndex()) -> int:  # noqa: B008, N802
        return 0 if parent.isValid() else len(self.columns)

    def headerData(self, section: int, orientation: QtCore.Qt.Orientation, role: int = 0) -> Any:  # noqa: N802
        if orientation != QtCore.Qt.Orientation.Horizontal or section >= len(self.columns):
            return None
        c = self.columns[section]
        if role == QtCore.Qt.ItemDataRole.DisplayRole:
            return c.title
        if role == QtCore.Qt.ItemDataRole.ToolTipRole:
            return c.tip
        return None

    def flags(self, index: QtCore.QModelIndex | QtCore.QPersistentModelIndex) -> QtCore.Qt.ItemFlag:
        f = QtCore.Qt.ItemFlag.ItemIsEnabled | QtCore.Qt.ItemFlag.ItemIsSelectable
        if index.isValid() and self.columns[index.column()].key == "enabled":
            f |= QtCore.Qt.ItemFlag.ItemIsUserCheckable
        return f

    def _bad(self, r: EdgeRow) -> float | None:
        return residual_fraction(r.global_rmse, self.voxel) if r.used else None

    def data(self, index: QtCore.QModelIndex | QtCore.QPersistentModelIndex, role: int = 0) -> Any:
        if not index.isValid():
            return None
        r = self.rows[index.row()]
        c = self.columns[index.column()]
        if role == QtCore.Qt.ItemDataRole.DisplayRole:
            return c.text(r)
        if role == SORT_ROLE:
            v = c.value(r)
            if isinstance(v, str):
                return v
            v = _num(v)
            return -1e300 if v is None else v
        if role == KEY_ROLE:
            return r.key
        if role == QtCore.Qt.ItemDataRole.CheckStateRole and c.key == "enabled":
            return QtCore.Qt.CheckState.Checked if r.enabled else QtCore.Qt.CheckState.Unchecked
        if role == QtCore.Qt.ItemDataRole.TextAlignmentRole:
            h = QtCore.Qt.AlignmentFlag.AlignRight if c.align_right else QtCore.Qt.AlignmentFlag.AlignLeft
            return int(h | QtCore.Qt.AlignmentFlag.AlignVCenter)
        if role == QtCore.Qt.ItemDataRole.ForegroundRole:
            if not r.accepted and not r.enabled:
                return QtGui.QColor("#9a9a9a")
            if r.auto_disabled and not r.enabled:
                return QtGui.QColor("#b5651d")
            if not r.used:
                return QtGui.QColor("#707070")
            return None
        if role == QtCore.Qt.ItemDataRole.FontRole and not r.used:
            f = QtGui.QFont()
            f.setItalic(True)
            return f
        if role == QtCore.Qt.ItemDataRole.BackgroundRole:
            t = self._bad(r)
            if t is not None and t > 0.5 and c.key in ("global_rmse", "source", "target"):
                return QtGui.QColor(255, 200, 200) if t >= 1.0 else QtGui.QColor(255, 228, 196)
            return None
        if role == QtCore.Qt.ItemDataRole.ToolTipRole:
            return self._tooltip(r)
        return None

    def setData(self, index: QtCore.QModelIndex | QtCore.QPersistentModelIndex, value: Any, role: int = 0) -> bool:  # noqa: N802
        if not index.isValid() or role != QtCore.Qt.ItemDataRole.CheckStateRole:
            return False
        if self.columns[index.column()].key != "enabled" or self.on_toggle is None:
            return False
        r = self.rows[index.row()]
        want = QtCore.Qt.CheckState(value) == QtCore.Qt.CheckState.Checked
        self.on_toggle(r.key, want)  # the session event updates the row
        return False

    def _tooltip(self, r: EdgeRow) -> str:
        L = self.units  # noqa: N806
        lines = [f"<b>{r.source} → {r.target}</b>", f"{r.state}" + (f" ({r.why})" if r.why else "")]
        m = r.metrics
        for k, label in (("overlap", "overlap"), ("score", "score"), ("free_space_violation", "free-space violation"),
                         ("feature_support", "feature support"), ("inlier_count", "correspondences kept")):
            if k in m and isinstance(m[k], int | float):
                v = m[k]
                lines.append(f"{label}: {fmt.fraction(v) if k in ('overlap', 'free_space_violation') else fmt.summary_value(v)}")
        lines.append(f"fit RMSE: {fmt.length(r.fit_rmse, L)}")
        for s, res in r.residuals.items():
            lines.append(f"{fmt.stage_title(s)}: Δr {fmt.angle(res.get('rotation_deg'))}°, "
                         f"Δt {fmt.length(res.get('translation'), L)}, RMSE {fmt.length(res.get('inlier_rmse', res.get('rmse')), L)}")
        return "<br>".join(lines)


class EdgeFilterProxy(QtCore.QSortFilterProxyModel):
    FILTERS = {
        "All edges": lambda r: True,
        "Accepted": lambda r: r.accepted,
        "Enabled": lambda r: r.used,
        "Unused (scan left out)": lambda r: r.enabled and not r.used,
        "Disabled": lambda r: r.accepted and not r.enabled,
        "Auto-disabled": lambda r: r.accepted and not r.enabled and r.auto_disabled,
        "Rejected": lambda r: not r.accepted,
    }

    def __init__(self, parent: QtCore.QObject | None = None):
        super().__init__(parent)
        self.setSortRole(SORT_ROLE)
        self.mode = "All edges"
        self.text = ""

    def set_mode(self, mode: str) -> None:
        self._refilter(lambda: setattr(self, "mode", mode))

    def set_text(self, text: str) -> None:
        self._refilter(lambda: setattr(self, "text", text.strip().lower()))

    def _refilter(self, change: Any) -> None:
        """Apply ``change`` to the filter and filter again (Qt 6.9's begin/endFilterChange: its
        invalidateFilter is deprecated)."""
        self.beginFilterChange()
        change()
        self.endFilterChange()

    def filterAcceptsRow(self, source_row: int, source_parent: QtCore.QModelIndex | QtCore.QPersistentModelIndex) -> bool:  # noqa: N802
        model = self.sourceModel()
        assert isinstance(model, EdgeTableModel)
        r = model.rows[source_row]
        if not self.FILTERS[self.mode](r):
            return False
        return not self.text or self.text in r.source.lower() or self.text in r.target.lower()


class EdgeTable(QtWidgets.QWidget):
    """The table with its filter bar. Selecting a row selects the edge in the session."""

    hand_align_requested = QtCore.Signal(object)  # the edge key to align by hand

    def __init__(self, controller: Controller, parent: QtWidgets.QWidget | None = None):
        super().__init__(parent)
        self.controller = controller
        self.session = controller.session
        self.model = EdgeTableModel()
        self.model.on_toggle = self._toggle_requested
        self.proxy = EdgeFilterProxy(self)
        self.proxy.setSourceModel(self.model)
        self.view = QtWidgets.QTableView()
        self.view.setObjectName("edgeTable")
        self.view.setModel(self.proxy)
        self.view.setSortingEnabled(True)
        self.view.setSelectionBehavior(QtWidgets.QAbstractItemView.SelectionBehavior.SelectRows)
        self.view.setSelectionMode(QtWidgets.QAbstractItemView.SelectionMode.SingleSelection)
        self.view.setAlternatingRowColors(True)
        self.view.verticalHeader().setVisible(False)
        self.view.verticalHeader().setDefaultSectionSize(22)
        self.view.horizontalHeader().setHighlightSections(False)
        self.view.horizontalHeader().setContextMenuPolicy(QtCore.Qt.ContextMenuPolicy.CustomContextMenu)
        self.view.horizontalHeader().customContextMenuRequested.connect(self._header_menu)
        self.view.setContextMenuPolicy(QtCore.Qt.ContextMenuPolicy.CustomContextMenu)
        self.view.customContextMenuRequested.connect(self._menu)
        self.view.selectionModel().selectionChanged.connect(self._selection_changed)
        self.view.setToolTip("")
        self.view.installEventFilter(self)

        self.filter = QtWidgets.QComboBox()
        self.filter.addItems(list(EdgeFilterProxy.FILTERS))
        self.filter.setToolTip("Which edges to list")
        self.filter.currentTextChanged.connect(lambda mode: self._filter(self.proxy.set_mode, mode))
        self.filter.setSizeAdjustPolicy(QtWidgets.QComboBox.SizeAdjustPolicy.AdjustToMinimumContentsLengthWithIcon)
        self.filter.setMinimumContentsLength(6)
        self.search = QtWidgets.QLineEdit()
        self.search.setPlaceholderText("Filter by scan name")
        self.search.setClearButtonEnabled(True)
        self.search.textChanged.connect(lambda text: self._filter(self.proxy.set_text, text))
        self.worst_btn = QtWidgets.QPushButton("Worst edge")
        self.worst_btn.setToolTip("Select the enabled edge that agrees least with the global poses (W)")
        self.worst_btn.clicked.connect(self.controller.select_worst_edge)
        self.toggle_btn = QtWidgets.QPushButton("Disable")
        self.toggle_btn.setObjectName("toggleEdgeButton")
        self.toggle_btn.setToolTip("Disable or enable the selected edge (Space); undo with Ctrl+Z")
        self.toggle_btn.clicked.connect(self.toggle_selected)
        self.legend = QtWidgets.QLabel("")
        self.legend.setObjectName("edgeLegend")
        self.legend.setMinimumWidth(20)
        self.search.setMinimumWidth(60)
        self.bar = bar = FlowLayout()  # wraps onto a second row in a narrow dock; kept: Qt calls it back
        for w in (self.filter, self.search, self.legend, self.worst_btn, self.toggle_btn):
            bar.addWidget(w)
        lay = QtWidgets.QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addLayout(bar)
        lay.addWidget(self.view)
        self._selecting = False
        controller.bridge.event.connect(self._on_event)

    # ---------------------------------------------------------------------------------------- events
    def _on_event(self, event: str, info: dict[str, Any]) -> None:
        if event in ("opened", "closed"):
            self.set_rows(self.session.edge_rows(), first=True)
        elif event in ("graph", "edges"):
            self.set_rows(info["rows"], first=event == "graph")
        elif event == "run_finished" and not self.session.busy:
            self.set_rows(self.session.edge_rows())
        elif event == "selection":
            self.show_selection(info.get("edge"))
        elif event == "busy":
            self._update_buttons()

    def set_rows(self, rows: list[EdgeRow], first: bool = False) -> None:
        selected = self.session.selected_edge
        stages = self.session.stages
        was_empty = not self.model.rows
        self.model.set_rows(rows, self.session.units, self.session.voxel or None, stages)
        if first or was_empty:
            self.view.sortByColumn(self.model.column_index("global_rmse"), QtCore.Qt.SortOrder.DescendingOrder)
            self.view.resizeColumnsToContents()
            for key in ("source", "target"):
                c = self.model.column_index(key)
                self.view.setColumnWidth(c, min(self.view.columnWidth(c), 170))
            c = self.model.column_index("state")
            self.view.setColumnWidth(c, min(self.view.columnWidth(c), 150))
        n = len(rows)
        en = sum(r.enabled for r in rows)
        rej = sum(not r.accepted and not r.enabled for r in rows)
        over = sum(r.enabled and not r.accepted for r in rows)
        auto = sum(r.accepted and not r.enabled and r.auto_disabled for r in rows)
        unused = sum(r.enabled and not r.used for r in rows)
        self.legend.setText(f"{en} on" + (f" ({over} override)" if over else "")
                            + (f" ({unused} unused: scan left out)" if unused else "") + f" · {n - en - rej} off"
                            + (f" ({auto} auto)" if auto else "") + f" · {rej} rejected")
        self.legend.setToolTip(f"{en} edges enabled ({over} of them rejected pairs enabled by hand), {n - en - rej} "
                               f"disabled ({auto} of them by the spanning tree's consistency check), {rej} pairs "
                               "rejected by pairwise verification")
        self.show_selection(selected)
        self._update_buttons()

    def show_selection(self, key: EdgeKey | None) -> None:
        self._selecting = True
        try:
            sel = self.view.selectionModel()
            i = self.model.row_of(key) if key is not None else None
            if i is None:
                sel.clearSelection()
            else:
                idx = self.proxy.mapFromSource(self.model.index(i, 0))
                if idx.isValid():
                    sel.select(idx, QtCore.QItemSelectionModel.SelectionFlag.ClearAndSelect
                               | QtCore.QItemSelectionModel.SelectionFlag.Rows)
                    self.view.scrollTo(idx)
        finally:
            self._selecting = False
        self._update_buttons()

    def _selection_changed(self, *_: Any) -> None:
        if self._selecting:
            return
        self.controller.select_edge(self.selected_key())
        self._update_buttons()

    def _filter(self, set_filter: Any, value: str) -> None:
        """Change the filter. The selected edge stays selected (in the inspector, the graph) while the filter
        hides its row, and its row is selected again once it is listed again."""
        self._selecting = True
        try:
            set_filter(value)
        finally:
            self._selecting = False
        self.show_selection(self.session.selected_edge)

    def selected_key(self) -> EdgeKey | None:
        rows = self.view.selectionModel().selectedRows()
        if not rows:
            return None
        return self.proxy.data(rows[0], KEY_ROLE)

    def _row(self, key: EdgeKey | None) -> EdgeRow | None:
        i = self.model.row_of(key) if key is not None else None
        return self.model.rows[i] if i is not None else None

    def _update_buttons(self) -> None:
        r = self._row(self.selected_key())
        self.toggle_btn.setEnabled(r is not None and not self.session.busy)
        self.toggle_btn.setText("Enable" if r is not None and not r.enabled else "Disable")
        self.worst_btn.setEnabled(bool(self.model.rows))

    # ------------------------------------------------------------------------------------------ user
    def _toggle_requested(self, key: EdgeKey, enabled: bool) -> None:
        self.controller.set_edge_enabled(key, enabled)

    def toggle_selected(self) -> None:
        key = self.selected_key()
        if key is not None:
            self.controller.toggle_edge(key)

    def eventFilter(self, obj: QtCore.QObject, ev: QtCore.QEvent) -> bool:  # noqa: N802
        if obj is self.view and ev.type() == QtCore.QEvent.Type.KeyPress:
            assert isinstance(ev, QtGui.QKeyEvent)
            key = self.selected_key()
            if key is not None and ev.key() == QtCore.Qt.Key.Key_Space:
                self.controller.toggle_edge(key)
                return True
            if key is not None and ev.key() in (QtCore.Qt.Key.Key_Delete, QtCore.Qt.Key.Key_Backspace):
                self.controller.set_edge_enabled(key, False)
                return True
            if key is not None and ev.key() == QtCore.Qt.Key.Key_Insert:
                self.controller.set_edge_enabled(key, True)
                return True
        return super().eventFilter(obj, ev)

    def context_menu(self, key: EdgeKey) -> QtWidgets.QMenu:
        r = self._row(key)
        m = QtWidgets.QMenu(self)
        if r is None:
            return m
        idle = not self.session.busy
        if r.enabled:
            a = m.addAction("Disable edge", lambda: self.controller.set_edge_enabled(r.key, False))
        else:
            a = m.addAction("Enable edge" if r.accepted else "Enable rejected edge (override verification)",
                            lambda: self.controller.set_edge_enabled(r.key, True))
        a.setEnabled(idle)
        h = m.addAction("Align by hand…", lambda: self.hand_align_requested.emit(r.key))
        h.setEnabled(idle)
        h = m.addAction("Align from the global poses (ICP)",
                        lambda: self.controller.align_pair_by_hand(r.key, start="global-poses"))
        h.setEnabled(idle)
        if r.by_hand:
            h = m.addAction("Give back the pairwise result", lambda: self.controller.revert_hand_alignment(r.key))
            h.setEnabled(idle)
        m.addSeparator()
        for name in (r.source, r.target):
            b = m.addAction(f"Set {fmt.short_name(name)} as reference",
                            lambda name=name: self.controller.set_reference(name))
            b.setEnabled(idle and self.session.reference != name)
        m.addSeparator()
        m.addAction("Copy row", lambda: QtWidgets.QApplication.clipboard().setText(self._row_text(r)))
        return m

    def _row_text(self, r: EdgeRow) -> str:
        return "\t".join(c.text(r) if c.key != "enabled" else str(r.enabled) for c in self.model.columns)

    def _menu(self, pos: QtCore.QPoint) -> None:
        idx = self.view.indexAt(pos)
        if not idx.isValid():
            return
        m = self.context_menu(self.proxy.data(idx, KEY_ROLE))
        m.setAttribute(QtCore.Qt.WidgetAttribute.WA_DeleteOnClose)
        m.popup(self.view.viewport().mapToGlobal(pos))

    def _header_menu(self, pos: QtCore.QPoint) -> None:
        hdr = self.view.horizontalHeader()
        m = QtWidgets.QMenu(self)
        m.setAttribute(QtCore.Qt.WidgetAttribute.WA_DeleteOnClose)
        for i, c in enumerate(self.model.columns):
            a = m.addAction(c.title)
            a.setCheckable(True)
            a.setChecked(not hdr.isSectionHidden(i))
            a.toggled.connect(lambda on, i=i: hdr.setSectionHidden(i, not on))
        m.popup(hdr.mapToGlobal(pos))

