"""The 3D view: every scan in its current global pose (decimated for display), coloured by scan, by the
distance to the nearest other scan, by intensity or by RGB; the pose graph overlaid at the scan positions.
Clicking an edge line or a node selects it.

Points are uploaded once in each scan's own frame; a pose change only updates the actor's matrix, so the
view follows the optimisation instantly.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import pyvista as pv
from PySide6 import QtCore, QtWidgets
from pyvistaqt import QtInteractor

from engine.app.session import EdgeRow
from engine.core.geometry import transform_points
from engine.core.graph import EdgeKey
from wednesday_gui import fmt
from wednesday_gui.colors import LOOP_COLOR, RESIDUAL_CMAP, residual_rgb, scan_rgb
from wednesday_gui.controller import Controller

log = logging.getLogger(__name__)

BACKGROUND = "#24272c"
BACKGROUND_TOP = "#3a3f47"
NAN_COLOR = "#7d7d7d"
SELECTED = "#00e5ff"
COLOR_MODES = {
    "scan": "Scan",
    "residual": "Residual (nearest other scan)",
    "intensity": "Intensity",
    "rgb": "RGB",
}


def camera_for(points: np.ndarray, origins: np.ndarray, tilt_deg: float = 35.0) -> list[Any] | None:
    """An overview camera: looking along the scene's least-spread direction, from the side where the
    sensors were, tilted so depth shows. ``points``: (n, 3) world points, ``origins``: scan positions."""
    if len(points) < 10:
        return None
    c = points.mean(axis=0)
    _, s, vt = np.linalg.svd(points - c, full_matrices=False)
    if s[0] <= 0:
        return None
    n, e2 = vt[2], vt[1]
    side = float(np.dot(origins.mean(axis=0) - c, n)) if len(origins) else 1.0
    if side < 0:
        n = -n
    t = np.radians(tilt_deg)
    v = np.cos(t) * n - np.sin(t) * e2
    v /= np.linalg.norm(v)
    up = n - np.dot(n, v) * v
    up /= max(np.linalg.norm(up), 1e-12)
    radius = float(np.percentile(np.linalg.norm(points - c, axis=1), 95)) or 1.0
    return [tuple(c + v * radius * 3.0), tuple(c), tuple(up)]


def foreground_fraction(img: np.ndarray, background: tuple[int, int, int] | None = None, tol: int = 40) -> float:
    """Fraction of pixels that differ from the background (sampled at the image corners if not given)."""
    rgb = img[..., :3].astype(int)
    if background is None:
        corners = np.array([rgb[2, 2], rgb[2, -3], rgb[-3, 2], rgb[-3, -3]])
        background = tuple(np.median(corners, axis=0).astype(int))
    diff = np.abs(rgb - np.array(background)).sum(axis=-1)
    # the background is a vertical gradient: compare each row with its own edge pixel too
    edge = rgb[:, :1, :]
    diff_row = np.abs(rgb - edge).sum(axis=-1)
    return float(np.mean((diff > tol) & (diff_row > tol)))


def ellipsoid_magnification(largest: float, wanted: float) -> float:
    """The round factor (1, 2 or 5 times a power of ten, at least 1) that draws an ellipsoid of semi-axis
    ``largest`` at most about ``wanted`` long: uncertainties are far smaller than a survey."""
    import math

    if largest <= 0 or wanted <= largest:
        return 1.0
    raw = wanted / largest
    p = 10.0 ** math.floor(math.log10(raw))
    return float(max(m * p for m in (1, 2, 5) if m * p <= raw))


class SceneView(QtWidgets.QWidget):
    edge_picked = QtCore.Signal(object)
    scan_picked = QtCore.Signal(str)
    #: after a (re)build has been rendered
    rendered = QtCore.Signal()
    #: the residual colours for the current poses are shown
    residuals_ready = QtCore.Signal()

    def __init__(self, controller: Controller, parent: QtWidgets.QWidget | None = None,
                 point_budget: int = 1_500_000):
        super().__init__(parent)
        self.controller = controller
        self.session = controller.session
        self.point_budget = point_budget
        self.plotter = QtInteractor(self, auto_update=False)
        self.plotter.setObjectName("sceneView")
        self.plotter.set_background(BACKGROUND, top=BACKGROUND_TOP)
        lay = QtWidgets.QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.addWidget(self.plotter)
        self.color_mode = "scan"
        self.point_size = 2.0
        self.show_graph = True
        self.show_labels = True
        self.show_ellipsoids = False
        self.ellipsoid_actor: Any = None
        #: the scanner symbols at the setups' sensor positions (None: no scan has one)
        self.scanner_actor: Any = None
        #: how much the ellipsoids are magnified (None: none drawn), and the note saying so
        self.ellipsoid_scale: float | None = None
        self.ellipsoid_note = ""
        self.visible: dict[str, bool] = {}
        self.scan_actors: dict[str, Any] = {}
        self.scan_meshes: dict[str, pv.PolyData] = {}
        self.edge_actors: dict[EdgeKey, Any] = {}
        self._actor_edge: dict[int, EdgeKey] = {}
        self.node_actor: Any = None
        self.label_actor: Any = None
        self._node_names: list[str] = []
        self.rows: list[EdgeRow] = []
        self.poses: dict[str, np.ndarray] = {}
        self._camera_done = False
        #: the camera was placed before the global stages gave the scans their poses
        self._camera_identity = True
        self._residuals_dirty = False
        self._residuals: dict[str, np.ndarray] | None = None
        self._residuals_for: tuple[Any, ...] | None = None
        self._residual_thread: Any = None
        self._press: tuple[int, int] | None = None
        self.info_text = ""
        # the pose graph is drawn in a second renderer layer on top of the points (always visible), with
        # the same camera
        from vtkmodules.vtkRenderingCore import vtkRenderer

        self.overlay = vtkRenderer()
        self.overlay.SetLayer(1)
        self.overlay.InteractiveOff()
        rw = self.plotter.render_window
        rw.SetNumberOfLayers(2)
        rw.AddRenderer(self.overlay)
        self.overlay.SetActiveCamera(self.plotter.renderer.GetActiveCamera())
        self.plotter.renderer.AddObserver("StartEvent", self._sync_overlay)
        self.plotter.iren.add_observer("LeftButtonPressEvent", self._on_press)
        self.plotter.iren.add_observer("LeftButtonReleaseEvent", self._on_release)
        self._units_shown = ""  # the unit the colour bar was made in
        controller.bridge.event.connect(self._on_event)

    # ---------------------------------------------------------------------------------------- events
    def _on_event(self, event: str, info: dict[str, Any]) -> None:
        if event in ("opened", "closed"):
            self._camera_done = False
            self.rows = self.session.edge_rows()
            self.poses = self.session.poses()
            self.visible = {n: True for n in self.session.scan_names}
            self.rebuild()
        elif event == "poses":
            self.poses = dict(info["poses"])
            self.update_poses()
        elif event in ("graph", "edges"):
            self.rows = list(info["rows"])
            self.update_graph()
        elif event in ("selection", "reference"):
            self.update_graph()
        elif event == "config" and self._units_shown != self.session.units:  # the bar's unit and labels
            self.rebuild()
        elif event == "run_finished" and not self.session.busy:
            self.rows = self.session.edge_rows()
            self.poses = self.session.poses()
            first = not self._camera_done or self._camera_identity
            self.update_poses()
            if self.color_mode == "residual":
                self.refresh_colors()
            if first and self.session.global_numbers().rmse_stage not in (None, "pairwise"):
                self.reset_camera()

    # ---------------------------------------------------------------------------------------- scene
    @property
    def per_scan_budget(self) -> int:
        return self.session.display_budget(total_points=self.point_budget)

    def rebuild(self) -> None:
        """Re-create every actor (after opening a folder or changing the colour mode)."""
        cam = self.plotter.camera_position if self._camera_done else None
        self._units_shown = self.session.units
        self.plotter.clear_actors()
        for title in list(self.plotter.scalar_bars.keys()):
            self.plotter.remove_scalar_bar(title, render=False)
        self.scan_actors.clear()
        self.scan_meshes.clear()
        self.edge_actors.clear()
        self._actor_edge.clear()
        self.node_actor = None
        if not self.session.has_project:
            self.plotter.render()
            return
        self._add_scans()
        self.update_graph(render=False)
        if cam is not None:
            self.plotter.camera_position = cam
        else:
            self.reset_camera(render=False)
        self._update_info()
        self.plotter.render()
        self.rendered.emit()

    def _add_scans(self) -> None:
        budget = self.per_scan_budget
        mode = self.color_mode
        names = self.session.scan_names
        residuals = self._residuals if mode == "residual" and self._residuals_for == self._residual_key() else None
        if mode == "residual" and residuals is None:
            QtCore.QTimer.singleShot(0, self.refresh_colors)  # computed off the GUI thread, then applied
        cap = 2.0 * self.session.length_scale()
        inten_clim = self._intensity_clim(budget) if mode == "intensity" else None
        bar_shown = False
        units = self.session.units
        for i, name in enumerate(names):
            cloud = self.session.display_cloud(name, budget)
            mesh = pv.PolyData(cloud.points)
            kw: dict[str, Any] = dict(
                style="points", point_size=self.point_size, lighting=False, pickable=False,
                name=f"scan:{name}", reset_camera=False, render=False, render_points_as_spheres=False,
            )
            if mode == "residual":
                d = residuals.get(name) if residuals is not None else None
                mesh["residual"] = (d if d is not None else np.full(mesh.n_points, np.nan)).astype(np.float32)
                shown = 1000.0 if units == "m" else 1.0  # metres are shown in mm
                mesh["residual"] = mesh["residual"] * shown
                kw.update(scalars="residual", cmap=RESIDUAL_CMAP, clim=[0.0, cap * shown], nan_color=NAN_COLOR,
                          show_scalar_bar=not bar_shown,
                          scalar_bar_args=self._bar_args(f"distance to nearest other scan ({fmt.length_unit(units)})",
                                                         cap * shown))
                bar_shown = True
            elif mode == "rgb" and cloud.colors is not None:
                mesh["rgb"] = cloud.colors
                kw.update(scalars="rgb", rgb=True)
            elif mode == "intensity" and cloud.intensity is not None:
                mesh["intensity"] = cloud.intensity
                kw.update(scalars="intensity", cmap="gray", clim=inten_clim, show_scalar_bar=not bar_shown,
                          scalar_bar_args=self._bar_args("intensity", inten_clim[1] if inten_clim else 1.0))
                bar_shown = True
            else:
                kw.update(color=scan_rgb(i))
            actor = self.plotter.add_mesh(mesh, **kw)
            actor.user_matrix = self.poses.get(name, np.eye(4))
            actor.SetVisibility(self.visible.get(name, True))
            self.scan_actors[name] = actor
            self.scan_meshes[name] = mesh

    def _bar_args(self, title: str, top: float) -> dict[str, Any]:
        return dict(title=title, vertical=False, position_x=0.25, position_y=0.02, width=0.5, height=0.06,
                    title_font_size=12, label_font_size=11, n_labels=5, fmt=fmt.bar_format(top, 5), color="white")

    def _intensity_clim(self, budget: int) -> list[float] | None:
        vals = [c.intensity for n in self.session.scan_names
                if (c := self.session.display_cloud(n, budget)).intensity is not None]
        if not vals:
            return None
        v = np.concatenate(vals)
        lo, hi = np.percentile(v, [2, 98])
        return [float(lo), float(hi if hi > lo else lo + 1)]

    def _residual_key(self) -> tuple[Any, ...]:
        return (id(self.session.pipeline), self.per_scan_budget,
                tuple(tuple(np.round(T[:3, 3], 9)) + tuple(np.round(T[:3, :3].ravel(), 9)) for T in self.poses.values()))

    def refresh_colors(self) -> None:
        """Recompute the residual colours for the current poses (they depend on every scan's pose) in a
        background thread; ``residuals_ready`` when they are shown."""
        if self.color_mode != "residual" or not self.scan_meshes or not self.session.has_project:
            return
        if self.session.busy:
            self._residuals_dirty = True
            return
        if self._residual_thread is not None:
            self._residuals_dirty = True  # once more when this one is done
            return
        from wednesday_gui.worker import _JobThread

        budget, key = self.per_scan_budget, self._residual_key()
        self.controller.message.emit("Computing the distances between the scans …", 0)
        th = _JobThread(lambda: (key, self.session.scan_residuals(budget)), self)
        th.done.connect(self._residuals_done)
        self._residual_thread = th
        self._residuals_dirty = False
        th.start()

    def _residuals_done(self, result: Any, error: BaseException | None) -> None:
        th, self._residual_thread = self._residual_thread, None
        if th is not None:
            th.wait()
            th.deleteLater()
        if error is not None:
            log.warning("residual colours failed: %s", error)
            self.controller.message.emit(f"Could not compute the residual colours: {error}", 8000)
            return
        key, res = result
        self._residuals, self._residuals_for = res, key
        if self._residuals_dirty or key != self._residual_key():
            self.refresh_colors()
            return
        scale = 1000.0 if self.session.units == "m" else 1.0
        for name, mesh in self.scan_meshes.items():
            if name in res and "residual" in mesh.point_data and len(res[name]) == mesh.n_points:
                mesh["residual"] = (res[name] * scale).astype(np.float32)
                mesh.Modified()
        self.controller.message.emit("Colour: distance of each point to the nearest point of another scan "
                                     "(grey: no other scan within 2 voxels).", 8000)
        self.plotter.render()
        self.residuals_ready.emit()

    def update_poses(self) -> None:
        for name, actor in self.scan_actors.items():
            if name in self.poses:
                actor.user_matrix = self.poses[name]
        self.update_graph(render=False)
        self._residuals_dirty = self.color_mode == "residual"
        self.plotter.render()

    def set_color_mode(self, mode: str) -> None:
        if mode not in COLOR_MODES:
            raise ValueError(mode)
        if mode == self.color_mode:
            return
        self.color_mode = mode
        missing = self._missing_attribute(mode)
        if missing:
            self.controller.message.emit(missing, 6000)
        self.rebuild()

    def _missing_attribute(self, mode: str) -> str:
        rows = self.session.scan_rows()
        if mode == "rgb" and not any(r.has_colors for r in rows):
            return "No scan has RGB colours: showing scan colours instead."
        if mode == "intensity" and not any(r.has_intensity for r in rows):
            return "No scan has intensity: showing scan colours instead."
        return ""

    def set_point_size(self, size: float) -> None:
        self.point_size = float(size)
        for actor in self.scan_actors.values():
            actor.prop.point_size = self.point_size
        self.plotter.render()

    def set_point_budget(self, total: int) -> None:
        self.point_budget = int(total)
        self.rebuild()

    def set_scan_visible(self, name: str, visible: bool) -> None:
        self.visible[name] = visible
        actor = self.scan_actors.get(name)
        if actor is not None:
            actor.SetVisibility(visible)
        self._update_info()
        self.plotter.render()

    def set_graph_visible(self, visible: bool) -> None:
        self.show_graph = visible
        self.update_graph()

    def set_ellipsoids_visible(self, visible: bool) -> None:
        self.show_ellipsoids = visible
        self.update_graph()
        if visible and self.ellipsoid_scale is None:
            self.controller.message.emit("No pose uncertainty yet: run the alignment first (F5).", 6000)

    # ---------------------------------------------------------------------------------- graph overlay
    def _sync_overlay(self, *_: Any) -> None:
        cam = self.plotter.renderer.GetActiveCamera()
        if self.overlay.GetActiveCamera() is not cam:
            self.overlay.SetActiveCamera(cam)

    def _overlay_actor(self, mesh: pv.PolyData, color: Any = None, width: float = 1.0, opacity: float = 1.0,
                       point_size: float | None = None) -> Any:
        mapper = pv.DataSetMapper(mesh)
        if color is None and "color" in mesh.point_data:  # per-point RGB
            mapper.SetScalarModeToUsePointFieldData()
            mapper.SelectColorArray("color")
            mapper.SetColorModeToDirectScalars()
            mapper.ScalarVisibilityOn()
        else:
            mapper.ScalarVisibilityOff()
        actor = pv.Actor(mapper=mapper)
        prop = actor.prop
        if color is not None:
            prop.color = color
        prop.opacity = opacity
        prop.lighting = False
        if point_size is not None:
            prop.point_size = point_size
            prop.render_points_as_spheres = True
            prop.lighting = True
        else:
            prop.line_width = width
            prop.render_lines_as_tubes = True
        self.overlay.AddActor(actor)
        return actor

    def update_graph(self, render: bool = True) -> None:
        for actor in list(self.edge_actors.values()):
            self.overlay.RemoveActor(actor)
        if self.node_actor is not None:
            self.overlay.RemoveActor(self.node_actor)
        self.edge_actors.clear()
        self._actor_edge.clear()
        if self.ellipsoid_actor is not None:
            self.overlay.RemoveActor(self.ellipsoid_actor)
            self.ellipsoid_actor = None
        if self.scanner_actor is not None:
            self.overlay.RemoveActor(self.scanner_actor)
            self.scanner_actor = None
        self.plotter.remove_actor("ellipsoid_note", render=False)
        self.ellipsoid_scale = None
        if self.label_actor is not None:
            self.overlay.RemoveViewProp(self.label_actor)
            self.label_actor = None
        self.node_actor = None
        if not self.show_graph or not self.session.has_project:
            if render:
                self.plotter.render()
            return
        names = self.session.scan_names
        pos = {n: self.poses.get(n, np.eye(4))[:3, 3] for n in names}
        voxel = self.session.voxel
        sel = self.session.selected_edge
        loop = set(self.session.selected_loop or ())
        for r in self.rows:
            if not r.accepted and not r.enabled:
                continue
            a, b = pos[r.source], pos[r.target]
            if np.linalg.norm(a - b) < 1e-9:
                continue
            selected = r.key == sel
            if selected:
                color, width, opacity = SELECTED, 7.0, 1.0
            elif r.key in loop:  # an edge of the loop selected in the loop list
                color, width, opacity = LOOP_COLOR, 6.0, 1.0
            elif r.used:
                val = r.global_rmse if r.global_rmse is not None else r.fit_rmse
                color, width, opacity = residual_rgb(val, voxel), 2.0 + 4.0 * float(np.clip(r.weight, 0, 1)), 0.95
            else:
                color = (0.82, 0.54, 0.24) if r.auto_disabled else (0.6, 0.6, 0.6)
                width, opacity = 1.5, 0.5
            actor = self._overlay_actor(pv.Line(a, b), color, width, opacity)
            self.edge_actors[r.key] = actor
            self._actor_edge[id(actor)] = r.key
        self._node_names = names
        pts = np.array([pos[n] for n in names])
        nodes = pv.PolyData(pts)
        nodes["color"] = np.array([np.array(scan_rgb(i)) * 255 for i in range(len(names))], np.uint8)
        self.node_actor = self._overlay_actor(nodes, point_size=max(10.0, 3 * self.point_size))
        self._add_scanners(names)
        if self.show_ellipsoids:
            self._add_ellipsoids(names, pos)
        if self.show_labels:
            ref = self.session.reference
            crowded = self._crowded(pts)
            keep = [i for i, n in enumerate(names)
                    if not crowded or n == ref or (sel is not None and n in sel)]
            if keep:
                short = fmt.node_labels(names)
                labels = [short[names[i]] + (" ★" if names[i] == ref else "") for i in keep]
                label_actor = self.plotter.add_point_labels(
                    pts[keep], labels, font_size=11, text_color="white", shape=None, show_points=False,
                    always_visible=True, name="graph:labels", render=False, pickable=False, shadow=True,
                )
                # on the overlay layer too, above the nodes
                self.plotter.renderer.remove_actor(label_actor, render=False)
                self.overlay.AddViewProp(label_actor)
                self.label_actor = label_actor
        if render:
            self.plotter.render()

    def _add_scanners(self, names: list[str]) -> None:
        """A scanner symbol (a head on a tripod cone, along the setup's own z axis) at each setup's sensor
        position, for the scans whose file or config gives it, in the scan's colour."""
        known = self.session.scanner_positions()
        if not known:
            return
        size = 0.6 * 50.0 * self.session.length_scale() / 20.0  # a few percent of a scan's extent
        parts = []
        for i, n in enumerate(names):
            if n not in known:
                continue
            T = self.poses.get(n, np.eye(4))
            o = T[:3, :3] @ known[n] + T[:3, 3]
            up = T[:3, 2]
            head = pv.Cylinder(center=o + 0.25 * size * up, direction=up, radius=0.3 * size, height=0.5 * size,
                               resolution=16)
            legs = pv.Cone(center=o - 0.5 * size * up, direction=up, height=size, radius=0.45 * size,
                           resolution=3)
            for m in (head, legs):
                m = m.triangulate()
                m["color"] = np.tile(np.array(scan_rgb(i)) * 255, (m.n_points, 1)).astype(np.uint8)
                parts.append(m)
        if parts:
            mesh = parts[0].merge(parts[1:]) if len(parts) > 1 else parts[0]
            self.scanner_actor = self._overlay_actor(mesh, opacity=0.9)
            self.scanner_actor.prop.lighting = True

    def _add_ellipsoids(self, names: list[str], pos: dict[str, np.ndarray]) -> None:
        """Each scan's 95 % position ellipsoid at its origin, in its colour, magnified by one factor for all
        (a round number that makes the largest about 4 % of the survey's size) and said in the view."""
        from engine.app.uncertainty import CHI3_95

        if self.session.busy:
            return
        unc = {r.name: r.uncertainty for r in self.session.scan_rows() if r.uncertainty is not None}
        shapes = []
        for i, n in enumerate(names):
            u = unc.get(n)
            if u is None or u.reference or n not in self.poses:
                continue
            axes, dirs = u.ellipsoid_at(pos[n])
            if np.all(np.isfinite(axes)) and axes[0] > 0:
                shapes.append((i, pos[n], CHI3_95 * axes, dirs))
        if not shapes:
            return
        pts = np.array([pos[n] for n in names])
        size = max(float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0))), 50.0 * self.session.length_scale())
        largest = max(float(a[0]) for _, _, a, _ in shapes)
        scale = ellipsoid_magnification(largest, 0.04 * size)
        blobs = []
        for i, centre, axes, dirs in shapes:
            sphere = pv.Sphere(radius=1.0, theta_resolution=24, phi_resolution=12)
            M = np.eye(4)
            M[:3, :3] = dirs @ np.diag(np.maximum(axes * scale, 1e-6 * size))
            M[:3, 3] = centre
            sphere = sphere.transform(M, inplace=False)
            sphere["color"] = np.tile(np.array(scan_rgb(i)) * 255, (sphere.n_points, 1)).astype(np.uint8)
            blobs.append(sphere)
        mesh = blobs[0].merge(blobs[1:]) if len(blobs) > 1 else blobs[0]
        self.ellipsoid_actor = self._overlay_actor(mesh, opacity=0.55)
        self.ellipsoid_actor.prop.lighting = True
        self.ellipsoid_scale = scale
        self.ellipsoid_note = (f"95 % position ellipsoids at the scan origins, drawn ×{scale:g}"
                               f" (largest {fmt.length(largest, self.session.units)})")
        self.plotter.add_text(self.ellipsoid_note, position="lower_left", font_size=9, color="#d0d0d0",
                              name="ellipsoid_note", render=False)

    def _crowded(self, pts: np.ndarray) -> bool:
        """Whether the scan positions are too close together (relative to the scans' size) for a label each."""
        if len(pts) < 2 or len(pts) > 40:
            return len(pts) > 40
        d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
        d[np.diag_indices(len(pts))] = np.inf
        extent = 50.0 * self.session.length_scale()  # the median scan extent
        return float(d.min()) < 0.08 * extent

    # --------------------------------------------------------------------------------------- camera
    def reset_camera(self, render: bool = True) -> None:
        pts, origins = [], []
        for name in self.scan_actors:
            if not self.visible.get(name, True):
                continue
            cloud = self.session.display_cloud(name, self.per_scan_budget).points[::50].astype(np.float64)
            T = self.poses.get(name, np.eye(4))  # noqa: N806
            pts.append(transform_points(T, cloud))
            origins.append(T[:3, 3])
        self._camera_done = True
        self._camera_identity = self.session.global_numbers().rmse_stage in (None, "pairwise")
        cam = camera_for(np.concatenate(pts), np.array(origins)) if pts else None
        if cam is not None:
            self.plotter.camera_position = cam
            if self.show_graph:  # the scan positions (graph nodes) in view too
                pts = [*pts, np.repeat(np.array(origins), 20, axis=0)]
            self.plotter.reset_camera(bounds=self._bounds(pts))
            self.plotter.camera.zoom(1.25)
        else:
            self.plotter.reset_camera()
        if render:
            self.plotter.render()

    @staticmethod
    def _bounds(pts: list[np.ndarray]) -> tuple[float, ...]:
        P = np.concatenate(pts)  # noqa: N806
        lo, hi = np.percentile(P, 1, axis=0), np.percentile(P, 99, axis=0)
        return (lo[0], hi[0], lo[1], hi[1], lo[2], hi[2])

    def zoom_to(self, names: list[str]) -> None:
        pts = []
        for n in names:
            cloud = self.session.display_cloud(n, self.per_scan_budget).points[::20].astype(np.float64)
            pts.append(transform_points(self.poses.get(n, np.eye(4)), cloud))
        if pts:
            self.plotter.reset_camera(bounds=self._bounds(pts))
            self.plotter.render()

    # -------------------------------------------------------------------------------------- picking
    def _on_press(self, *_: Any) -> None:
        self._press = tuple(self.plotter.iren.get_event_position())

    def _on_release(self, *_: Any) -> None:
        pos = tuple(self.plotter.iren.get_event_position())
        press, self._press = self._press, None
        if press is None or abs(pos[0] - press[0]) + abs(pos[1] - press[1]) > 4:
            return  # a drag (camera move), not a click
        self.pick(int(pos[0]), int(pos[1]))

    def pick(self, x: int, y: int) -> EdgeKey | str | None:
        """Select what is under display position (x, y) (VTK coordinates: origin bottom-left)."""
        from vtkmodules.vtkRenderingCore import vtkCellPicker

        picker = vtkCellPicker()
        picker.SetTolerance(0.008)
        self._sync_overlay()
        picker.Pick(x, y, 0, self.overlay)
        actor = picker.GetActor()
        if actor is None:
            return None
        key = self._actor_edge.get(id(actor))
        if key is None:
            for k, a in self.edge_actors.items():
                if a is actor or a.GetAddressAsString("vtkActor") == actor.GetAddressAsString("vtkActor"):
                    key = k
                    break
        if key is not None:
            self.controller.select_edge(key)
            self.edge_picked.emit(key)
            return key
        if self.node_actor is not None and actor.GetAddressAsString("vtkActor") == \
                self.node_actor.GetAddressAsString("vtkActor"):
            i = picker.GetPointId()
            if 0 <= i < len(self._node_names):
                name = self._node_names[i]
                self.controller.select_scan(name)
                self.scan_picked.emit(name)
                return name
        return None

    def display_position(self, world: np.ndarray) -> tuple[int, int]:
        """Display coordinates (VTK, origin bottom-left) of a world point (tests click there)."""
        r = self.plotter.renderer
        r.SetWorldPoint(float(world[0]), float(world[1]), float(world[2]), 1.0)
        r.WorldToDisplay()
        x, y, _ = r.GetDisplayPoint()
        return int(round(x)), int(round(y))

    # ----------------------------------------------------------------------------------------- misc
    def _update_info(self) -> None:
        names = [n for n in self.scan_actors if self.visible.get(n, True)]
        shown = sum(self.scan_meshes[n].n_points for n in names)
        total = sum(self.session.display_cloud(n, self.per_scan_budget).total_points for n in names)
        dec = f" (of {total:,}; decimated for display)" if shown < total else ""
        self.info_text = f"{len(names)} scans · {shown:,} points shown{dec}"
        self.plotter.add_text(self.info_text, position="upper_left", font_size=9, color="#d0d0d0",
                              name="info", render=False)

    def screenshot(self) -> np.ndarray:
        self.plotter.render()
        return np.asarray(self.plotter.screenshot(return_img=True))

    def close_view(self) -> None:
        if self._residual_thread is not None:
            self._residual_thread.wait(30000)
        self.plotter.close()
