"""The pose graph as a 2D schematic: scans as nodes, edges coloured by their global RMSE, line width by
weight or overlap, disabled edges dashed, rejected ones dotted (optional). Click to select, right-click
to disable/enable, hover for the numbers."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

from engine.app.session import EdgeRow
from engine.core.graph import EdgeKey
from wednesday_gui import fmt
from wednesday_gui.colors import (
    LOOP_COLOR,
    RESIDUAL_GOOD,
    RESIDUAL_SPAN,
    cmap_rgb,
    residual_qcolor,
    scan_color,
)
from wednesday_gui.controller import Controller
from wednesday_gui.flow_layout import FlowLayout

SIZE = 1000.0
NODE_R = 9.0


def plan_positions(poses: dict[str, np.ndarray]) -> dict[str, np.ndarray] | None:
    """Scan positions projected on their two main directions (a plan view), or None if they coincide."""
    names = list(poses)
    if len(names) < 2:
        return None
    P = np.array([poses[n][:3, 3] for n in names])  # noqa: N806
    c = P - P.mean(axis=0)
    _, s, vt = np.linalg.svd(c, full_matrices=False)
    if s[0] < 1e-9:
        return None
    xy = c @ vt[:2].T
    if len(s) > 1 and s[1] < 1e-3 * s[0]:
        return None  # on a line: edges would lie on top of each other
    return {n: xy[i] for i, n in enumerate(names)}


def circle_positions(names: list[str]) -> dict[str, np.ndarray]:
    n = max(len(names), 1)
    return {nm: np.array([math.cos(2 * math.pi * i / n - math.pi / 2), math.sin(2 * math.pi * i / n - math.pi / 2)])
            for i, nm in enumerate(names)}


def graph_positions(names: list[str], edges: list[EdgeKey], init: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A readable layout of the graph (Kamada-Kawai: graph distances become drawing distances), started
    from ``init`` so that it keeps the rough geography of the scans."""
    import networkx as nx

    g = nx.Graph()
    g.add_nodes_from(names)
    g.add_edges_from(edges)
    start = {n: tuple(init[n]) for n in names}
    try:
        if nx.is_connected(g):
            pos = nx.kamada_kawai_layout(g, pos=start)
        else:
            pos = nx.spring_layout(g, pos=start, seed=0, iterations=200, k=1.6 / math.sqrt(max(len(names), 1)))
    except Exception:  # a degenerate graph: keep the start
        pos = start
    return {n: np.asarray(pos[n], float) for n in names}


def normalise(pos: dict[str, np.ndarray], keep_aspect: bool = True) -> dict[str, QtCore.QPointF]:
    P = np.array(list(pos.values()), float)  # noqa: N806
    lo, hi = P.min(axis=0), P.max(axis=0)
    if keep_aspect:
        span = np.full(2, float(max(hi[0] - lo[0], hi[1] - lo[1], 1e-12)))
    else:  # fill the square (a schematic: distances are not to scale anyway)
        span = np.maximum(hi - lo, 1e-12)
    mid = (lo + hi) / 2
    return {n: QtCore.QPointF(*(((p - mid) / span) * SIZE * np.array([1.0, -1.0]))) for n, p in pos.items()}


class NodeItem(QtWidgets.QGraphicsEllipseItem):
    def __init__(self, name: str, index: int, label: str | None = None):
        super().__init__(-NODE_R, -NODE_R, 2 * NODE_R, 2 * NODE_R)
        self.name = name
        self.setFlag(QtWidgets.QGraphicsItem.GraphicsItemFlag.ItemIgnoresTransformations)
        self.setBrush(QtGui.QBrush(QtGui.QColor(scan_color(index))))
        self.setZValue(10)
        self.label = QtWidgets.QGraphicsSimpleTextItem(label or fmt.short_name(name), self)
        f = self.label.font()
        f.setPointSizeF(8.5)
        self.label.setFont(f)
        self.label.setPos(NODE_R + 2, -NODE_R - 4)
        self.label.setBrush(QtGui.QBrush(QtGui.QColor("#202020")))
        self.set_state(False, False, True)

    def set_state(self, reference: bool, selected: bool, included: bool) -> None:
        pen = QtGui.QPen(QtGui.QColor("#d4a000" if reference else ("#1565c0" if selected else "#303030")))
        pen.setWidthF(3.5 if reference or selected else 1.0)
        self.setPen(pen)
        self.setOpacity(1.0 if included else 0.4)
        tip = f"{self.name}" + ("\nreference scan (fixes the frame)" if reference else "")
        if not included:
            tip += "\nleft out: not connected to the largest group"
        self.setToolTip(tip)
        font = self.label.font()
        font.setBold(reference)
        self.label.setFont(font)


class EdgeItem(QtWidgets.QGraphicsLineItem):
    def __init__(self, row: EdgeRow, a: QtCore.QPointF, b: QtCore.QPointF):
        super().__init__(QtCore.QLineF(a, b))
        self.key = row.key
        self.selected = False
        self.hit_width = 8.0
        self.row = row

    def shape(self) -> QtGui.QPainterPath:
        path = QtGui.QPainterPath()
        path.moveTo(self.line().p1())
        path.lineTo(self.line().p2())
        stroker = QtGui.QPainterPathStroker()
        stroker.setWidth(self.hit_width)
        return stroker.createStroke(path)

    def boundingRect(self) -> QtCore.QRectF:  # noqa: N802
        m = self.hit_width
        return super().boundingRect().adjusted(-m, -m, m, m)

    def paint(self, painter: QtGui.QPainter, option: Any, widget: Any = None) -> None:
        if self.selected:
            halo = QtGui.QPen(QtGui.QColor(21, 101, 192, 110))
            halo.setCosmetic(True)
            halo.setWidthF(self.pen().widthF() + 9)
            halo.setCapStyle(QtCore.Qt.PenCapStyle.RoundCap)
            painter.setPen(halo)
            painter.drawLine(self.line())
        painter.setPen(self.pen())
        painter.drawLine(self.line())


class _View(QtWidgets.QGraphicsView):
    clicked = QtCore.Signal(object, object)  # item (or None), global pos
    context = QtCore.Signal(object, object)
    resized = QtCore.Signal()

    def mousePressEvent(self, ev: QtGui.QMouseEvent) -> None:  # noqa: N802
        if ev.button() == QtCore.Qt.MouseButton.LeftButton:
            self.clicked.emit(self.itemAt(ev.position().toPoint()), ev.globalPosition().toPoint())
        super().mousePressEvent(ev)

    def contextMenuEvent(self, ev: QtGui.QContextMenuEvent) -> None:  # noqa: N802
        self.context.emit(self.itemAt(ev.pos()), ev.globalPos())

    def resizeEvent(self, ev: QtGui.QResizeEvent) -> None:  # noqa: N802
        super().resizeEvent(ev)
        self.resized.emit()

    def wheelEvent(self, ev: QtGui.QWheelEvent) -> None:  # noqa: N802
        f = 1.15 if ev.angleDelta().y() > 0 else 1 / 1.15
        self.scale(f, f)
        self.resized.emit()


class PoseGraphView(QtWidgets.QWidget):
    def __init__(self, controller: Controller, parent: QtWidgets.QWidget | None = None):
        super().__init__(parent)
        self.controller = controller
        self.session = controller.session
        self.scene = QtWidgets.QGraphicsScene(self)
        self.view = _View(self.scene)
        self.view.setObjectName("poseGraphView")
        self.view.setRenderHint(QtGui.QPainter.RenderHint.Antialiasing)
        self.view.setDragMode(QtWidgets.QGraphicsView.DragMode.ScrollHandDrag)
        self.view.setBackgroundBrush(QtGui.QColor("#fbfbfb"))
        self.view.setMinimumSize(120, 100)
        self.view.clicked.connect(self._clicked)
        self.view.context.connect(self._context)
        self.view.resized.connect(self._update_hit_width)
        self.layout_box = QtWidgets.QComboBox()
        self.layout_box.addItems(["auto", "plan", "circle"])
        self.layout_box.setToolTip("Node layout. Auto: spread out, starting from the plan view of the scan positions; "
                                   "Plan: the scan positions seen along their least spread direction; Circle")
        self.layout_box.currentIndexChanged.connect(lambda _i: self.relayout())
        self.width_box = QtWidgets.QComboBox()
        self.width_box.addItems(["weight", "overlap"])
        self.width_box.setToolTip("Line width: the edge's averaging weight (from robust rotation averaging), "
                                  "or its overlap")
        self.width_box.currentIndexChanged.connect(lambda _i: self.restyle())
        self.rejected_box = QtWidgets.QCheckBox("rejected")
        self.rejected_box.setToolTip("Also draw the pairs that verification rejected (dotted)")
        self.rejected_box.toggled.connect(lambda _on: self.rebuild())
        fit = QtWidgets.QToolButton(text="Fit")
        fit.setToolTip("Fit the graph into the view")
        fit.clicked.connect(self.fit)
        self.bar = bar = FlowLayout()  # wraps onto a second row in a narrow dock; kept: Qt calls it back
        for label, box in (("Layout", self.layout_box), ("Width", self.width_box)):
            box.setSizeAdjustPolicy(QtWidgets.QComboBox.SizeAdjustPolicy.AdjustToMinimumContentsLengthWithIcon)
            box.setMinimumContentsLength(6)
            pair = QtWidgets.QWidget()  # a label stays on the row of its box
            pl = QtWidgets.QHBoxLayout(pair)
            pl.setContentsMargins(0, 0, 0, 0)
            pl.setSpacing(3)
            pl.addWidget(QtWidgets.QLabel(label))
            pl.addWidget(box)
            pair.setSizePolicy(QtWidgets.QSizePolicy.Policy.Fixed, QtWidgets.QSizePolicy.Policy.Fixed)
            bar.addWidget(pair)
        bar.addWidget(self.rejected_box)
        bar.addWidget(fit)
        self.legend = QtWidgets.QLabel()
        self.legend.setObjectName("graphLegend")
        self.legend.setWordWrap(True)
        self.legend.setMinimumWidth(50)
        lay = QtWidgets.QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addLayout(bar)
        lay.addWidget(self.view, 1)
        lay.addWidget(self.legend)
        self.nodes: dict[str, NodeItem] = {}
        self.edges: dict[EdgeKey, EdgeItem] = {}
        self.rows: list[EdgeRow] = []
        self._positions: dict[str, QtCore.QPointF] = {}
        self._layout_has_poses = False
        controller.bridge.event.connect(self._on_event)
        self._update_legend()

    # ---------------------------------------------------------------------------------------- events
    def _on_event(self, event: str, info: dict[str, Any]) -> None:
        if event in ("opened", "closed"):
            self.rows = self.session.edge_rows()
            self._layout_has_poses = False
            self.relayout()
        elif event == "graph":
            self.rows = list(info["rows"])
            self.rebuild()
        elif event == "edges":
            self.rows = list(info["rows"])
            if [r.key for r in self.rows] == list(self.edges) or not self.rejected_box.isChecked():
                self.restyle()
            else:
                self.rebuild()
        elif event == "run_finished" and not self.session.busy:
            self.rows = self.session.edge_rows()
            if not self._layout_has_poses and self.session.global_numbers().rmse_stage not in (None, "pairwise"):
                self.relayout()
            else:
                self.rebuild()
        elif event in ("selection", "reference"):
            self.restyle()

    # ---------------------------------------------------------------------------------------- layout
    def relayout(self) -> None:
        names = self.session.scan_names
        if not names:
            self._positions = {}
            self.rebuild()
            return
        poses = self.session.poses()
        mode = ("Auto", "Plan", "Circle")[max(self.layout_box.currentIndex(), 0)]
        plan = plan_positions(poses)
        self._layout_has_poses = plan is not None and self.session.global_numbers().rmse_stage not in (None, "pairwise")
        if mode == "Circle" or (mode == "Plan" and plan is None):
            pos = circle_positions(names)
        elif mode == "Plan":
            assert plan is not None
            pos = plan
        else:
            init = plan if plan is not None else circle_positions(names)
            if plan is not None:
                P = np.array(list(plan.values()))  # noqa: N806
                span = float(np.ptp(P, axis=0).max()) or 1.0
                init = {n: (p - P.mean(axis=0)) / span for n, p in plan.items()}
            keys = [r.key for r in self.rows if r.enabled]
            pos = graph_positions(names, keys, init) if len(names) > 2 else init
        self._positions = normalise(pos, keep_aspect=mode == "Plan")
        self.rebuild()

    def rebuild(self) -> None:
        self.scene.clear()
        self.nodes, self.edges = {}, {}
        if not self._positions:
            self._update_legend()
            return
        show_rejected = self.rejected_box.isChecked()
        for r in self.rows:
            if not r.accepted and not r.enabled and not show_rejected:
                continue
            a, b = self._positions.get(r.source), self._positions.get(r.target)
            if a is None or b is None:
                continue
            it = EdgeItem(r, a, b)
            self.scene.addItem(it)
            self.edges[r.key] = it
        labels = fmt.node_labels(self.session.scan_names)
        for i, n in enumerate(self.session.scan_names):
            node = NodeItem(n, i, labels[n])
            node.setPos(self._positions[n])
            self.scene.addItem(node)
            self.nodes[n] = node
        m = SIZE * 0.12
        self.scene.setSceneRect(QtCore.QRectF(-SIZE / 2 - m, -SIZE / 2 - m, SIZE + 2 * m + SIZE * 0.15, SIZE + 2 * m))
        self.restyle()
        self.fit()

    def fit(self) -> None:
        if self.scene.items():
            self.view.fitInView(self.scene.sceneRect(), QtCore.Qt.AspectRatioMode.KeepAspectRatio)
        self._update_hit_width()

    def _update_hit_width(self) -> None:
        scale = self.view.transform().m11() or 1.0
        for it in self.edges.values():
            it.prepareGeometryChange()
            it.hit_width = 10.0 / scale

    def resizeEvent(self, ev: QtGui.QResizeEvent) -> None:  # noqa: N802
        super().resizeEvent(ev)
        self.fit()

    # ----------------------------------------------------------------------------------------- style
    def restyle(self) -> None:
        voxel = self.session.voxel
        rows = {r.key: r for r in self.rows}
        by_overlap = self.width_box.currentIndex() == 1
        sel = self.session.selected_edge
        loop = set(self.session.selected_loop or ())
        units = self.session.units
        for key, it in self.edges.items():
            r = rows.get(key, it.row)
            it.row = r
            val = r.global_rmse if r.global_rmse is not None else r.fit_rmse
            if not r.accepted and not r.enabled:
                color = QtGui.QColor("#c0c0c0")
            elif r.check_link and r.enabled and not r.left_out_ends:  # held out: coloured by its residual
                color = residual_qcolor(val, voxel)
            elif not r.used:
                color = QtGui.QColor("#d08a3c" if r.auto_disabled else "#8a8a8a")
            else:
                color = residual_qcolor(val, voxel)
            w = (r.overlap or 0.0) / 0.6 if by_overlap else r.weight
            width = 1.2 + 5.0 * float(np.clip(w, 0.0, 1.0)) if r.used else 1.4
            pen = QtGui.QPen(color)
            pen.setCosmetic(True)
            pen.setWidthF(width)
            pen.setCapStyle(QtCore.Qt.PenCapStyle.RoundCap)
            if not r.accepted:  # rejected; enabled, it is the user's override of the verification
                pen.setStyle(QtCore.Qt.PenStyle.DashDotLine if r.enabled else QtCore.Qt.PenStyle.DotLine)
            elif r.check_link and r.enabled:  # a check link: its own style, dash-dot-dot
                pen.setStyle(QtCore.Qt.PenStyle.DashDotDotLine)
                pen.setWidthF(2.0)
            elif not r.used:
                pen.setStyle(QtCore.Qt.PenStyle.DashLine)
            if key in loop:  # an edge of the loop selected in the loop list
                pen.setColor(QtGui.QColor(LOOP_COLOR))
                pen.setWidthF(max(pen.widthF(), 4.0))
            it.setPen(pen)
            it.selected = key == sel
            it.setZValue(5 if it.selected else (4 if key in loop else (2 if r.used else 1)))
            it.setToolTip(
                f"{r.source} – {r.target}\n{r.state}" + (f" ({r.why})" if r.why else "")
                + f"\nglobal RMSE {fmt.length(r.global_rmse, units)} · fit RMSE {fmt.length(r.fit_rmse, units)}"
                + f"\noverlap {fmt.fraction(r.overlap)} · weight {r.weight:.2f}"
                + "\nclick: select · right-click: disable/enable"
            )
            it.update()
        ref = self.session.reference
        ends = set(sel) if sel else set()
        included = {r.name: r.included for r in self.session.scan_rows()} if self.session.has_project else {}
        for n, node in self.nodes.items():
            node.set_state(n == ref, n in ends or n == self.session.selected_scan, included.get(n, True))
        self._update_legend()

    def _update_legend(self) -> None:
        voxel = self.session.voxel
        units = self.session.units
        stops = []
        for t in np.linspace(0, 1, 6):
            r, g, b = cmap_rgb(float(t))
            stops.append(f"<span style='color: rgb({int(r * 255)},{int(g * 255)},{int(b * 255)})'>■</span>")
        if voxel:
            scale = (f"{fmt.length(RESIDUAL_GOOD * voxel, units, like=(RESIDUAL_GOOD + RESIDUAL_SPAN) * voxel)} "
                     f"{''.join(stops)} "
                     f"{fmt.length((RESIDUAL_GOOD + RESIDUAL_SPAN) * voxel, units)}")
        else:
            scale = "".join(stops)
        width = "overlap" if self.width_box.currentIndex() == 1 else "weight"
        self.legend.setText(
            f"<small>colour: global RMSE {scale} · width: {width} · dashed: disabled (orange: automatically)"
            f"{' · dotted: rejected' if self.rejected_box.isChecked() else ''} · gold ring: reference"
            f"{' · magenta: the selected loop' if self.session.selected_loop else ''}</small>"
        )

    # ------------------------------------------------------------------------------------------ user
    def _clicked(self, item: Any, _pos: Any) -> None:
        while item is not None and not isinstance(item, NodeItem | EdgeItem):
            item = item.parentItem()
        if isinstance(item, EdgeItem):
            self.controller.select_edge(item.key)
        elif isinstance(item, NodeItem):
            self.controller.select_scan(item.name)

    def context_menu_for(self, item: Any) -> QtWidgets.QMenu | None:
        while item is not None and not isinstance(item, NodeItem | EdgeItem):
            item = item.parentItem()
        idle = not self.session.busy
        m = QtWidgets.QMenu(self)
        if isinstance(item, EdgeItem):
            r = item.row
            self.controller.select_edge(r.key)
            if r.enabled:
                a = m.addAction("Disable edge", lambda: self.controller.set_edge_enabled(r.key, False))
            else:
                a = m.addAction("Enable edge", lambda: self.controller.set_edge_enabled(r.key, True))
            a.setEnabled(idle)
            return m
        if isinstance(item, NodeItem):
            name = item.name
            a = m.addAction("Set as reference scan", lambda: self.controller.set_reference(name))
            a.setEnabled(idle and self.session.reference != name)
            return m
        return None

    def _context(self, item: Any, pos: QtCore.QPoint) -> None:
        m = self.context_menu_for(item)
        if m is not None:
            m.setAttribute(QtCore.Qt.WidgetAttribute.WA_DeleteOnClose)
            m.popup(pos)

    def scene_pos_of_edge(self, key: EdgeKey) -> QtCore.QPoint:
        """The view coordinates of an edge's midpoint (tests click there)."""
        it = self.edges[key]
        return self.view.mapFromScene(it.line().center())
