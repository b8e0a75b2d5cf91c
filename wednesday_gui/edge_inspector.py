"""The evidence for one edge: its numbers, its agreement with the global poses after each stage, and the
two scans overlaid in the target's frame twice: by the edge's own transform and by the global poses, each
point coloured by the distance to the nearest point of the other scan."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import pyvista as pv
from PySide6 import QtCore, QtWidgets
from pyvistaqt import QtInteractor

from engine.app.session import EdgeOverlay, EdgeRow
from engine.core.errors import WednesdayError
from engine.core.graph import EdgeKey
from wednesday_gui import fmt
from wednesday_gui.colors import RESIDUAL_CMAP
from wednesday_gui.controller import Controller
from wednesday_gui.flow_layout import FlowLayout
from wednesday_gui.view3d import BACKGROUND, BACKGROUND_TOP, camera_for

log = logging.getLogger(__name__)

SOURCE_NAN = "#7f9cc4"  # source points with no target point nearby
TARGET_NAN = "#9a9a9a"


class EdgeInspector(QtWidgets.QWidget):
    zoom_requested = QtCore.Signal(object)  # list of scan names
    show_pair_requested = QtCore.Signal(object)

    def __init__(self, controller: Controller, parent: QtWidgets.QWidget | None = None, max_points: int = 30000):
        super().__init__(parent)
        self.controller = controller
        self.session = controller.session
        self.max_points = max_points
        self.key: EdgeKey | None = None
        self.overlays: dict[str, EdgeOverlay] = {}
        self._units_shown = ""  # the unit of the pair view's colour bar

        self.title = QtWidgets.QLabel("Select an edge in the table, the graph or the 3D view.")
        self.title.setObjectName("edgeTitle")
        self.title.setWordWrap(True)
        self.title.setMinimumWidth(50)
        self.title.setTextFormat(QtCore.Qt.TextFormat.RichText)
        self.metrics = QtWidgets.QLabel("")
        self.metrics.setObjectName("edgeMetrics")
        self.metrics.setTextFormat(QtCore.Qt.TextFormat.RichText)
        self.metrics.setWordWrap(True)
        self.metrics.setMinimumWidth(50)
        self.metrics.setTextInteractionFlags(QtCore.Qt.TextInteractionFlag.TextSelectableByMouse)
        self.residuals = QtWidgets.QTableWidget(0, 4)
        self.residuals.setObjectName("edgeResiduals")
        u = fmt.length_unit(self.session.units)
        self.residuals.setHorizontalHeaderLabels(["after stage", "Δr (°)", f"Δt ({u})", f"RMSE ({u})"])
        self.residuals.verticalHeader().setVisible(False)
        self.residuals.verticalHeader().setDefaultSectionSize(20)
        self.residuals.horizontalHeader().setSectionResizeMode(QtWidgets.QHeaderView.ResizeMode.Stretch)
        self.residuals.horizontalHeader().setSectionResizeMode(0, QtWidgets.QHeaderView.ResizeMode.ResizeToContents)
        self.residuals.setEditTriggers(QtWidgets.QAbstractItemView.EditTrigger.NoEditTriggers)
        # every row shows (the last stage's is the one that matters): no scroll bars, the height fits the rows
        self.residuals.setHorizontalScrollBarPolicy(QtCore.Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        self.residuals.setVerticalScrollBarPolicy(QtCore.Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        self.residuals.horizontalHeader().setMinimumSectionSize(30)
        self._fit_residual_rows(3)
        self.residuals.setToolTip("How well the edge agrees with the global poses after each stage: rotation and "
                                  "translation difference, and the RMSE of its correspondences under the poses")
        self.toggle_btn = QtWidgets.QPushButton("Disable edge")
        self.toggle_btn.setObjectName("inspectorToggle")
        self.toggle_btn.setToolTip("Disable or enable this edge (Space); the global stages become stale")
        self.toggle_btn.clicked.connect(self._toggle)
        self.zoom_btn = QtWidgets.QPushButton("Zoom 3D")
        self.zoom_btn.setToolTip("Zoom the main 3D view to these two scans")
        self.zoom_btn.clicked.connect(lambda: self.key and self.zoom_requested.emit(list(self.key)))
        self.pair_btn = QtWidgets.QPushButton("Only these")
        self.pair_btn.setToolTip("Show only these two scans in the main 3D view")
        self.pair_btn.clicked.connect(lambda: self.key and self.show_pair_requested.emit(list(self.key)))
        self.buttons_bar = buttons = FlowLayout(spacing=6)  # wraps onto a second row in a narrow dock; kept: Qt calls it back
        for b in (self.toggle_btn, self.zoom_btn, self.pair_btn):
            buttons.addWidget(b)

        self.plotter = QtInteractor(self, shape=(1, 2), auto_update=False, border=False)
        self.plotter.setObjectName("pairView")
        self.plotter.setMinimumHeight(120)
        for col in (0, 1):
            self.plotter.subplot(0, col)
            self.plotter.set_background(BACKGROUND, top=BACKGROUND_TOP)
        self.plotter.link_views()

        top = QtWidgets.QWidget()
        tl = QtWidgets.QVBoxLayout(top)
        tl.setContentsMargins(2, 2, 2, 2)
        tl.addWidget(self.title)
        tl.addWidget(self.metrics)
        tl.addWidget(self.residuals)
        tl.addLayout(buttons)
        scroll = _FittingScrollArea()  # a short dock scrolls the numbers instead of clipping them
        scroll.setWidget(top)
        scroll.setWidgetResizable(True)
        scroll.setFrameShape(QtWidgets.QFrame.Shape.NoFrame)
        scroll.setHorizontalScrollBarPolicy(QtCore.Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        self.numbers_area = scroll
        lay = QtWidgets.QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        # the numbers take their height where the dock has it; the pair view takes the rest (at least 120 px)
        self.plotter.setSizePolicy(QtWidgets.QSizePolicy.Policy.Preferred, QtWidgets.QSizePolicy.Policy.Ignored)
        lay.addWidget(scroll)
        lay.addWidget(self.plotter, 1)
        controller.bridge.event.connect(self._on_event)
        self.show_edge(None, force=True)  # hides the buttons and tables of a selected edge

    # ---------------------------------------------------------------------------------------- events
    def _on_event(self, event: str, info: dict[str, Any]) -> None:
        if event == "selection":
            if info.get("edge") != self.key:
                self.show_edge(info.get("edge"))
        elif event in ("opened", "closed"):
            self.show_edge(None)
        elif event == "config" and self.key is not None and self._units_shown != self.session.units:
            self.show_edge(self.key, force=True)  # the pair view's colour bar is in the new unit
        elif event == "edges" and self.key is not None:
            row = next((r for r in info["rows"] if r.key == self.key), None)
            if row is not None:
                self._show_numbers(row)
        elif event in ("run_finished", "graph") and not self.session.busy and self.key is not None:
            if self.session.has_project and self.session.pipeline.graph.has_edge(*self.key):
                self.show_edge(self.key, force=True)
            else:
                self.show_edge(None)

    def show_edge(self, key: EdgeKey | None, force: bool = False) -> None:
        if key == self.key and not force:
            return
        self.key = key
        self.overlays = {}
        for col in (0, 1):
            self.plotter.subplot(0, col)
            self.plotter.clear_actors()
            for title in list(self.plotter.scalar_bars.keys()):
                self.plotter.remove_scalar_bar(title, render=False)
        has = key is not None and self.session.has_project
        for w in (self.toggle_btn, self.zoom_btn, self.pair_btn, self.residuals, self.metrics):
            w.setVisible(has)
        self.numbers_area.updateGeometry()
        if not has:
            self.title.setText("Select an edge in the table, the graph or the 3D view to see its evidence.")
            self.metrics.setText("")
            self.residuals.setRowCount(0)
            for col, text in ((0, "edge transform"), (1, "global poses")):
                self.plotter.subplot(0, col)
                self.plotter.add_text(text, position="upper_left", font_size=9, color="#d0d0d0", name="title")
            self.plotter.render()
            return
        assert key is not None
        try:
            row = self.session.edge_row(key)
            self.overlays = {f: self.session.edge_overlay(key, f, max_points=self.max_points) for f in ("edge", "global")}
        except WednesdayError as exc:
            self.controller.show_error(exc, "showing the edge")
            return
        self._show_numbers(row)
        self._show_pair()

    def _show_numbers(self, r: EdgeRow) -> None:
        units = self.session.units
        u = fmt.length_unit(units)  # the headers follow the unit (the files' or Edit > Scan units)
        self.residuals.setHorizontalHeaderLabels(["after stage", "Δr (°)", f"Δt ({u})", f"RMSE ({u})"])
        state = {"enabled": "#1e8c3a", "unused": "#707070", "disabled": "#707070", "auto-disabled": "#b5651d",
                 "rejected": "#c62828"}.get(r.state, "#000000")
        why = r.why or (r.reason if r.enabled else "")
        self.title.setText(
            f"<b>{r.source}</b> → <b>{r.target}</b> &nbsp; <span style='color:{state}'>{r.state}</span>"
            + (f" <small>({why})</small>" if why else "")
            + f"<br><small style='color:#666'>{r.method}</small>"
        )
        m = r.metrics

        def num(key: str, f: Any) -> str:
            v = m.get(key)
            return f(v) if isinstance(v, int | float) else "–"

        cells = [
            ("overlap", fmt.fraction(r.overlap) or "–"),
            ("correspondences", f"{r.inliers:,}" if r.inliers is not None else "–"),
            ("fit RMSE", fmt.length(r.fit_rmse, units)),
            ("global RMSE", fmt.length(r.global_rmse, units)),
            ("score", num("score", lambda v: f"{v:.3f}")),
            ("weight", f"{r.weight:.2f}" if r.used else "– (not used)"),
            ("free-space violation", num("free_space_violation", fmt.fraction)),
            ("feature support", num("feature_support", lambda v: f"{int(v)}")),
        ]
        html = "<table cellspacing='0' cellpadding='1'>"
        for i in range(0, len(cells), 2):
            html += "<tr>" + "".join(
                f"<td style='color:#666'>{k}&nbsp;</td><td><b>{v}</b>&nbsp;&nbsp;&nbsp;&nbsp;</td>" for k, v in cells[i:i + 2]
            ) + "</tr>"
        self.metrics.setText(html + "</table>")
        self.residuals.setRowCount(len(r.residuals))
        for i, (stage, res) in enumerate(r.residuals.items()):
            vals = [fmt.stage_title(stage), fmt.angle(res.get("rotation_deg")),
                    fmt.length_value(res.get("translation"), units),
                    fmt.length_value(res.get("inlier_rmse", res.get("rmse")), units)]
            for j, v in enumerate(vals):
                it = QtWidgets.QTableWidgetItem(v)
                if j:
                    it.setTextAlignment(QtCore.Qt.AlignmentFlag.AlignRight | QtCore.Qt.AlignmentFlag.AlignVCenter)
                self.residuals.setItem(i, j, it)
        self._fit_residual_rows(len(r.residuals))
        self.numbers_area.updateGeometry()
        self.toggle_btn.setText("Disable edge" if r.enabled else "Enable edge")
        self.toggle_btn.setEnabled(not self.session.busy)

    def _fit_residual_rows(self, rows: int) -> None:
        t = self.residuals
        t.resizeRowsToContents()
        row = max([t.rowHeight(i) for i in range(t.rowCount())] or [t.verticalHeader().defaultSectionSize()])
        t.setFixedHeight(t.horizontalHeader().sizeHint().height() + max(rows, 1) * row + 2 * t.frameWidth())

    def _show_pair(self) -> None:
        units = self.session.units
        self._units_shown = units
        scale = 1000.0 if units == "m" else 1.0
        u = fmt.length_unit(units)
        for col, frame, label in ((0, "edge", "edge transform"), (1, "global", "global poses")):
            ov = self.overlays[frame]
            self.plotter.subplot(0, col)
            clim = [0.0, ov.cap * scale]
            for pts, d, nan, name in ((ov.target_points, ov.target_distances, TARGET_NAN, "target"),
                                      (ov.source_points, ov.source_distances, SOURCE_NAN, "source")):
                mesh = pv.PolyData(pts.astype(np.float32))
                mesh["distance"] = (d * scale).astype(np.float32)
                self.plotter.add_mesh(
                    mesh, scalars="distance", cmap=RESIDUAL_CMAP, clim=clim, nan_color=nan, style="points",
                    point_size=2.0, lighting=False, reset_camera=False, render=False, name=f"{name}",
                    show_scalar_bar=col == 1 and name == "source",
                    scalar_bar_args=dict(title=f"point-to-point distance ({u})", vertical=False, position_x=0.1,
                                         position_y=0.02, width=0.8, height=0.08, title_font_size=11,
                                         label_font_size=10, n_labels=4, fmt=fmt.bar_format(clim[1], 4),
                                         color="white"),
                )
            rmse, med = ov.overlap_rmse, ov.overlap_median
            self.plotter.add_text(
                f"{label}\nmedian {fmt.length(med, units, like=rmse)} · RMSE {fmt.length(rmse, units)}",
                position="upper_left", font_size=9, color="#e0e0e0", name="title",
            )
        self.plotter.subplot(0, 0)
        ov = self.overlays["edge"]
        pts = np.concatenate([ov.target_points, ov.source_points])
        cam = camera_for(pts[:: max(1, len(pts) // 5000)], np.zeros((1, 3)), tilt_deg=20.0)
        if cam is not None:
            self.plotter.camera_position = cam
        self.plotter.reset_camera()
        self.plotter.camera.zoom(1.3)
        self.plotter.render()

    def _toggle(self) -> None:
        if self.key is not None:
            self.controller.toggle_edge(self.key)

    def close_view(self) -> None:
        self.plotter.close()


class _FittingScrollArea(QtWidgets.QScrollArea):
    """A scroll area that asks for the height of what it holds now (Qt's keeps the size of the first
    contents), so that the numbers take their height where there is room and scroll where there is not."""

    def sizeHint(self) -> QtCore.QSize:  # noqa: N802
        inner = self.widget()
        if inner is None:
            return super().sizeHint()
        f = 2 * self.frameWidth()
        return QtCore.QSize(inner.sizeHint().width() + f, inner.sizeHint().height() + f)

    def minimumSizeHint(self) -> QtCore.QSize:  # noqa: N802
        return QtCore.QSize(super().minimumSizeHint().width(), 40)
