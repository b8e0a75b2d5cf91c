"""The main window: the 3D view in the middle, scans and stages on the left, the pose graph and the selected
edge's evidence on the right, the edge table (and the log) at the bottom; menus, toolbar, shortcuts, a
status bar with the global numbers, a progress bar with Cancel. Built from a :class:`engine.app.session.Session`
it only shows and edits; the session does the work."""

from __future__ import annotations

import contextlib
import logging
import time
from pathlib import Path
from typing import Any

from PySide6 import QtCore, QtGui, QtWidgets

from engine.app.session import PROJECT_SUFFIX, Session, looks_like_project
from engine.core.errors import WednesdayError
from engine.core.graph import EdgeKey
from engine.stages.base import StageStatus
from wednesday_gui import fmt
from wednesday_gui.controller import Controller
from wednesday_gui.edge_inspector import EdgeInspector
from wednesday_gui.edge_table import EdgeTable
from wednesday_gui.export_dialog import ExportDialog
from wednesday_gui.georef_dialog import GeorefDialog
from wednesday_gui.graph_view import PoseGraphView
from wednesday_gui.hand_align import HandAlignDialog
from wednesday_gui.log_view import LogView
from wednesday_gui.loop_list import LoopList
from wednesday_gui.scan_list import ScanList
from wednesday_gui.settings import (
    clear_recent_folders,
    clear_recent_projects,
    make_settings,
    recent_folders,
    recent_projects,
    sample_folder,
)
from wednesday_gui.stage_panel import StagePanel
from wednesday_gui.view3d import COLOR_MODES, SceneView

log = logging.getLogger(__name__)

POINT_BUDGETS = {"0.5 million": 500_000, "1.5 million": 1_500_000, "3 million": 3_000_000, "6 million": 6_000_000}
UNITS = {"From the files (else metres)": None, "Metres": "m", "Centimetres": "cm", "Millimetres": "mm",
         "International feet": "ft", "US survey feet": "us-ft", "Inches": "in"}

SHORTCUTS_HELP = """
<table cellpadding='3'>
<tr><td><b>Ctrl+O</b></td><td>open a scan folder (or drop one on the window)</td></tr>
<tr><td><b>Ctrl+N</b>, <b>Ctrl+Shift+O</b></td><td>new project, open a project (every change is saved to it at
once)</td></tr>
<tr><td><b>Ctrl+S</b></td><td>save: a new project for the open folder (with a project, every change is saved
already)</td></tr>
<tr><td><b>Ctrl+Shift+S</b>, <b>Ctrl+W</b></td><td>save the project as, close the project</td></tr>
<tr><td><b>Ctrl+Alt+S</b>, <b>Ctrl+R</b></td><td>save the results files into a folder, write the report</td></tr>
<tr><td><b>F5</b></td><td>run all / re-optimise (only what is pending or stale)</td></tr>
<tr><td><b>Shift+F5</b></td><td>run from the selected stage</td></tr>
<tr><td><b>Ctrl+F5</b></td><td>run only the selected stage</td></tr>
<tr><td><b>Esc</b></td><td>cancel the running work (finished work is kept)</td></tr>
<tr><td><b>W</b></td><td>select the worst edge; again: the next worst</td></tr>
<tr><td><b>Space</b></td><td>disable / enable the selected edge (edge table)</td></tr>
<tr><td><b>Del</b>, <b>Ins</b></td><td>disable, enable the selected edge</td></tr>
<tr><td><b>Ctrl+Z</b>, <b>Ctrl+Shift+Z</b></td><td>undo, redo (edges, reference, parameters, skips)</td></tr>
<tr><td><b>Ctrl+1 … Ctrl+4</b></td><td>colour by scan, residual, intensity, RGB</td></tr>
<tr><td><b>+</b>, <b>-</b></td><td>point size</td></tr>
<tr><td><b>G</b></td><td>pose graph in 3D on/off</td></tr>
<tr><td><b>R</b></td><td>reset the 3D camera</td></tr>
<tr><td><b>Ctrl+E</b></td><td>export</td></tr>
<tr><td><b>Ctrl+H</b>, <b>Ctrl+L</b></td><td>align the selected pair by hand, leave the selected scan out / bring
it back</td></tr>
<tr><td><b>Ctrl+Q</b></td><td>quit (asks first when the work is in no project)</td></tr>
</table>
"""


class MainWindow(QtWidgets.QMainWindow):
    def __init__(self, session: Session | None = None, settings: QtCore.QSettings | None = None,
                 point_budget: int | None = None, restore: bool = True):
        super().__init__()
        self.session = session or Session()
        self.settings = settings or make_settings()
        self.controller = Controller(self.session, self.settings, self)
        self.setObjectName("mainWindow")
        self.setWindowTitle("Wednesday")
        self.setAcceptDrops(True)
        self.setDockNestingEnabled(True)
        budget = point_budget or int(self.settings.value("pointBudget", 1_500_000))

        # ------------------------------------------------------------------------------ widgets
        self.scene = SceneView(self.controller, self, point_budget=budget)
        self.setCentralWidget(self.scene)
        self.scan_list = ScanList(self.controller)
        self.stage_panel = StagePanel(self.controller)
        self.controller.unapplied_parameters = lambda: self.stage_panel.unapplied
        self.graph_view = PoseGraphView(self.controller)
        self.inspector = EdgeInspector(self.controller)
        self.edge_table = EdgeTable(self.controller)
        self.loop_list = LoopList(self.controller)
        self.log_view = LogView()

        self.docks: dict[str, QtWidgets.QDockWidget] = {}
        area = QtCore.Qt.DockWidgetArea
        self._dock("scans", "Scans", self.scan_list, area.LeftDockWidgetArea)
        self._dock("stages", "Stages", self.stage_panel, area.LeftDockWidgetArea)
        self._dock("graph", "Pose graph", self.graph_view, area.RightDockWidgetArea)
        self._dock("edge", "Selected edge", self.inspector, area.RightDockWidgetArea)
        self._dock("edges", "Edges", self.edge_table, area.BottomDockWidgetArea)
        self._dock("loops", "Loops", self.loop_list, area.BottomDockWidgetArea)
        self._dock("log", "Log", self.log_view, area.BottomDockWidgetArea)
        self.tabifyDockWidget(self.docks["edges"], self.docks["loops"])
        self.tabifyDockWidget(self.docks["loops"], self.docks["log"])
        self.docks["edges"].raise_()
        self.docks["edges"].raise_()
        self.setCorner(QtCore.Qt.Corner.BottomLeftCorner, area.LeftDockWidgetArea)
        self.setCorner(QtCore.Qt.Corner.BottomRightCorner, area.RightDockWidgetArea)
        self.resizeDocks([self.docks["scans"], self.docks["stages"]], [200, 520], QtCore.Qt.Orientation.Vertical)
        self.resizeDocks([self.docks["graph"], self.docks["edge"]], [340, 480], QtCore.Qt.Orientation.Vertical)
        self.resizeDocks([self.docks["edges"]], [250], QtCore.Qt.Orientation.Vertical)

        self.scan_list.visibility_changed.connect(self.scene.set_scan_visible)
        self.scan_list.zoom_requested.connect(lambda n: self.scene.zoom_to([n]))
        self.inspector.zoom_requested.connect(self.scene.zoom_to)
        self.inspector.show_pair_requested.connect(self._show_only)
        self.edge_table.hand_align_requested.connect(self.show_hand_align)

        self._build_actions()
        self._build_menus()
        self._build_toolbar()
        self._build_statusbar()

        self.controller.bridge.event.connect(self._on_event)
        self.controller.message.connect(self._message)
        self.controller.busy_changed.connect(lambda _b: self._update_actions())
        self.controller.opened.connect(self._opened)
        self.controller.project_opened.connect(lambda _p: self._update_title())
        self._update_actions()
        self._update_numbers()
        self._update_saved()
        self.resize(1500, 950)
        self._docks_sized = False  # the side docks get their share of the width when first shown
        if restore:
            self._restore()

    # ---------------------------------------------------------------------------------------- layout
    def _dock(self, key: str, title: str, widget: QtWidgets.QWidget, where: QtCore.Qt.DockWidgetArea) -> None:
        d = QtWidgets.QDockWidget(title, self)
        d.setObjectName(f"dock_{key}")
        d.setWidget(widget)
        d.setFeatures(QtWidgets.QDockWidget.DockWidgetFeature.DockWidgetMovable
                      | QtWidgets.QDockWidget.DockWidgetFeature.DockWidgetFloatable
                      | QtWidgets.QDockWidget.DockWidgetFeature.DockWidgetClosable)
        self.addDockWidget(where, d)
        self.docks[key] = d

    def _action(self, key: str, text: str, slot: Any, shortcut: Any = None, tip: str = "",
                checkable: bool = False) -> QtGui.QAction:
        a = QtGui.QAction(text, self)
        a.setObjectName(f"action_{key}")
        if shortcut is not None:
            if isinstance(shortcut, list):
                a.setShortcuts([QtGui.QKeySequence(s) for s in shortcut])
            else:
                a.setShortcut(QtGui.QKeySequence(shortcut))
        tip_text = tip or text.replace("&", "").replace("…", "")
        if a.shortcut().toString():
            tip_text += f" ({a.shortcut().toString(QtGui.QKeySequence.SequenceFormat.NativeText)})"
        a.setToolTip(tip_text)
        a.setStatusTip(tip or "")
        a.setCheckable(checkable)
        a.triggered.connect(slot)
        self.addAction(a)
        self.actions[key] = a
        return a

    def _build_actions(self) -> None:
        self.actions: dict[str, QtGui.QAction] = {}
        c = self.controller
        K = QtGui.QKeySequence.StandardKey  # noqa: N806
        self._action("open", "&Open folder…", c.ask_open_folder, K.Open, "Open a folder of scans")
        self._action("new_project", "&New Project…", c.ask_new_project, K.New,
                     "Record the open folder's work in a project file; from then on every change is saved at once")
        self._action("open_project", "Open &Project…", c.ask_open_project, "Ctrl+Shift+O",
                     "Open a project: scans in their poses, edge and stage states, undo history")
        self._action("save_project_as", "Save Project &As…", c.ask_save_project_as, K.SaveAs,
                     "Copy the project to another file and go on working there")
        self._action("close_project", "&Close Project", c.close_project, K.Close,
                     "Close the project (nothing to save: every change was saved when it was made)")
        self._action("relocate", "Re&locate Scans…", c.ask_relocate, None,
                     "The project's scans moved: choose the folder that now holds them (found by their content)")
        self._action("report", "Write Repor&t…", c.ask_write_report, "Ctrl+R",
                     "Write the registration report (HTML and PDF): pose graph, edge table, residuals, timings")
        self._action("sample", "Open the sa&mple", self.open_sample, None,
                     "Open the bundled sample scans (five Kinect captures)")
        self._action("export", "&Export…", self.show_export, "Ctrl+E",
                     "Export the aligned clouds (PLY, E57, LAZ), the poses and the analysis files")
        self._action("georef", "&Georeference…", self.show_georef, None,
                     "Fit the site frame to surveyed control points; the export can then write in it")
        self._action("save", "&Save", self.save, K.Save,
                     "Keep the work in a project file (New Project…); with a project open, every change is "
                     "saved already")
        self._action("save_results", "Save res&ults…", self.save_results, "Ctrl+Alt+S",
                     "Write poses.json, graph.json, summary.json and config.yaml into a folder")
        self._action("quit", "&Quit", self.close, K.Quit)
        self._action("undo", "&Undo", c.undo, K.Undo, "Undo the last edit")
        self._action("redo", "&Redo", c.redo, ["Ctrl+Shift+Z", "Ctrl+Y"], "Redo the edit undone last")
        self._action("run_all", "&Run all", lambda: c.run("run_all"), "F5",
                     "Run every stage that is pending or stale; after edge edits this re-optimises "
                     "the global stages (pairwise results are reused)")
        self._action("run_from", "Run &from selected stage", lambda: self._run_selected("run_from"), "Shift+F5",
                     "Run the stage selected in the Stages panel and every later stage")
        self._action("run_one", "Run selected stage &only", lambda: self._run_selected("run_one"), "Ctrl+F5",
                     "Run only the stage selected in the Stages panel")
        self._action("cancel", "&Cancel", c.cancel, "Esc", "Stop the running work; finished work is kept")
        self._action("worst", "Select &worst edge", self.select_next_worst, "W",
                     "Select the enabled edge that agrees least with the global poses; again: the next worst")
        self._action("disable_edge", "&Disable selected edge", lambda: self._edge_enabled(False), "Del",
                     "Disable the selected edge (the global stages become stale)")
        self._action("enable_edge", "E&nable selected edge", lambda: self._edge_enabled(True), "Ins",
                     "Enable the selected edge")
        self._action("hand_align", "Align selected pair by &hand…", lambda: self.show_hand_align(), "Ctrl+H",
                     "Pick the same points on the two scans of the selected edge (or start from the global "
                     "poses); ICP refines, and the result becomes the pair's edge")
        self._action("hand_revert", "Give the selected pair its &pairwise result back", self._revert_hand, None,
                     "Undo the hand alignment of the selected edge (the pairwise result comes back)")
        self._action("reference", "Selected scan as r&eference", self._reference_from_selection, None,
                     "Fix the frame to the selected scan (or the selected edge's target)")
        self._action("exclude_scan", "&Leave selected scan out / bring it back", self._toggle_excluded, "Ctrl+L",
                     "Leave the selected scan out of the alignment (its pairs stay, its edges go unused), or bring "
                     "it back")
        for i, (mode, label) in enumerate(COLOR_MODES.items()):
            name = label if label.isupper() else label.lower()  # "RGB" stays an acronym
            self._action(f"color_{mode}", f"Colour by {name}", lambda _=False, m=mode: self.set_color_mode(m),
                         f"Ctrl+{i + 1}", f"Colour the points by {name}")
        self._action("bigger", "Bigger points", lambda: self.point_size.setValue(self.point_size.value() + 1),
                     ["+", "="], "Bigger points")
        self._action("smaller", "Smaller points", lambda: self.point_size.setValue(self.point_size.value() - 1), "-",
                     "Smaller points")
        a = self._action("graph3d", "Pose graph in 3D", lambda on: self.scene.set_graph_visible(on), "G",
                         "Show the pose graph at the scan positions in the 3D view", checkable=True)
        a.setChecked(True)
        self._action("ellipsoids", "Pose uncertainty ellipsoids", lambda on: self.scene.set_ellipsoids_visible(on),
                     "U", "Show each scan's 95 % position uncertainty at its origin in the 3D view (magnified to "
                     "be seen: the view says by how much)", checkable=True)
        self._action("camera", "Reset camera", lambda: self.scene.reset_camera(), "R", "Overview of all scans")
        self._action("shortcuts", "Keyboard shortcuts", self.show_shortcuts, "F1")
        self._action("about", "About Wednesday", self.show_about)

    def _build_menus(self) -> None:
        mb = self.menuBar()
        a = self.actions
        f = mb.addMenu("&File")
        self.file_menu = f
        f.addAction(a["new_project"])
        f.addAction(a["open_project"])
        self.recent_projects_menu = f.addMenu("Recent pro&jects")
        self.recent_projects_menu.setObjectName("recentProjectsMenu")
        self.recent_projects_menu.aboutToShow.connect(self._fill_recent_projects)
        f.addAction(a["save"])
        f.addAction(a["save_project_as"])
        f.addAction(a["close_project"])
        f.addAction(a["relocate"])
        f.addSeparator()
        f.addAction(a["open"])
        self.recent_menu = f.addMenu("Open &recent")
        self.recent_menu.setObjectName("recentMenu")
        self.recent_menu.aboutToShow.connect(self._fill_recent)
        f.addAction(a["sample"])
        f.addSeparator()
        f.addAction(a["export"])
        f.addAction(a["georef"])
        f.addAction(a["save_results"])
        f.addAction(a["report"])
        f.addSeparator()
        f.addAction(a["quit"])
        e = mb.addMenu("&Edit")
        for k in ("undo", "redo"):
            e.addAction(a[k])
        e.addSeparator()
        for k in ("worst", "disable_edge", "enable_edge", "hand_align", "hand_revert", "reference", "exclude_scan"):
            e.addAction(a[k])
        e.addSeparator()
        units = e.addMenu("&Scan units")
        units.setToolTip("The length unit of the scans' coordinates: what every length is shown and written in")
        units.setObjectName("unitsMenu")
        self.units_group = QtGui.QActionGroup(self)
        for label, u in UNITS.items():
            act = units.addAction(label, lambda u=u: self.controller.set_units(u))
            act.setCheckable(True)
            act.setData(u)
            self.units_group.addAction(act)
        r = mb.addMenu("&Run")
        for k in ("run_all", "run_from", "run_one", "cancel"):
            r.addAction(a[k])
        v = mb.addMenu("&View")
        for mode in COLOR_MODES:
            v.addAction(a[f"color_{mode}"])
        v.addSeparator()
        for k in ("bigger", "smaller", "graph3d", "ellipsoids", "camera"):
            v.addAction(a[k])
        budget = v.addMenu("Display points")
        budget.setToolTip("How many points the 3D view shows at most (scans are decimated to fit)")
        group = QtGui.QActionGroup(self)
        for label, n in POINT_BUDGETS.items():
            act = budget.addAction(label, lambda n=n: self.set_point_budget(n))
            act.setCheckable(True)
            act.setChecked(n == self.scene.point_budget)
            group.addAction(act)
        v.addSeparator()
        for d in self.docks.values():
            v.addAction(d.toggleViewAction())
        h = mb.addMenu("&Help")
        h.addAction(a["shortcuts"])
        h.addAction(a["about"])

    def _build_toolbar(self) -> None:
        tb = self.addToolBar("Main")
        tb.setObjectName("mainToolbar")
        tb.setToolButtonStyle(QtCore.Qt.ToolButtonStyle.ToolButtonTextOnly)
        a = self.actions
        for k in ("open", "run_all", "cancel", "undo", "redo", "worst", "export"):
            tb.addAction(a[k])
        tb.addSeparator()
        tb.addWidget(QtWidgets.QLabel(" Colour "))
        self.color_box = QtWidgets.QComboBox()
        self.color_box.setObjectName("colorBy")
        for mode, label in COLOR_MODES.items():
            self.color_box.addItem(label, mode)
        self.color_box.setToolTip("Colour the points by scan, by the distance to the nearest other scan (how "
                                  "well the scans fit together), by intensity or by RGB")
        self.color_box.currentIndexChanged.connect(lambda i: self.set_color_mode(self.color_box.itemData(i)))
        tb.addWidget(self.color_box)
        tb.addWidget(QtWidgets.QLabel(" Point size "))
        self.point_size = QtWidgets.QSpinBox()
        self.point_size.setObjectName("pointSize")
        self.point_size.setRange(1, 12)
        self.point_size.setValue(int(float(self.settings.value("pointSize", 2))))
        self.point_size.setToolTip("Point size in pixels (+ / -)")
        self.point_size.valueChanged.connect(lambda v: self.scene.set_point_size(v))
        self.scene.point_size = float(self.point_size.value())
        tb.addWidget(self.point_size)
        tb.addSeparator()
        tb.addAction(a["graph3d"])
        tb.addAction(a["camera"])

    def _build_statusbar(self) -> None:
        sb = self.statusBar()
        self.numbers = QtWidgets.QLabel("")
        self.numbers.setObjectName("globalNumbers")
        self.numbers.setTextFormat(QtCore.Qt.TextFormat.RichText)
        self.numbers.setMinimumWidth(120)
        self.numbers.setToolTip("Mean (max) global RMSE over the enabled edges, enabled edges, connectivity "
                                "and the reference scan")
        self.task = QtWidgets.QLabel("")
        self.progress = QtWidgets.QProgressBar()
        self.progress.setObjectName("progressBar")
        self.progress.setMaximumWidth(220)
        self.progress.setTextVisible(True)
        self.progress.setVisible(False)
        self.cancel_btn = QtWidgets.QPushButton("Cancel")
        self.cancel_btn.setObjectName("cancelButton")
        self.cancel_btn.setToolTip("Stop the running work (Esc); finished work is kept")
        self.cancel_btn.clicked.connect(self.controller.cancel)
        self.cancel_btn.setVisible(False)
        self.saved = QtWidgets.QLabel("")
        self.saved.setObjectName("savedIndicator")
        self.saved.setTextFormat(QtCore.Qt.TextFormat.RichText)
        sb.addPermanentWidget(self.numbers)
        sb.addPermanentWidget(self.saved)
        sb.addPermanentWidget(self.task)
        sb.addPermanentWidget(self.progress)
        sb.addPermanentWidget(self.cancel_btn)

    # ---------------------------------------------------------------------------------------- events
    def _on_event(self, event: str, info: dict[str, Any]) -> None:
        if event == "progress":
            total = info.get("total")
            task = str(info.get("task", "")).replace("_", " ")
            self.task.setText(f"{task} {info.get('message', '')}".strip())
            if total:
                self.progress.setRange(0, int(total))
                self.progress.setValue(int(info.get("done", 0)))
                self.progress.setFormat("%v / %m")
            else:
                self.progress.setRange(0, 0)
        elif event == "busy":
            busy = bool(info["busy"])
            self.progress.setVisible(busy)
            self.cancel_btn.setVisible(busy)
            if busy:
                self.progress.setRange(0, 0)
                self.task.setText(str(info.get("kind", "")).replace("_", " "))
            else:
                self.task.setText("")
            self._update_actions()
        elif event in ("history", "opened", "closed", "selection", "run_finished", "config", "reference"):
            self._update_actions()
            if event != "selection":
                self._update_numbers()
        elif event in ("edges", "stage_status"):
            if not self.session.busy:
                self._update_numbers()
            self._update_actions()
        elif event in ("project", "saved"):
            self._update_saved()
            if event == "project":
                self._update_title()
                self._update_actions()
        if event in ("opened", "closed"):
            self._update_title()
            self._update_saved()
            # a hand alignment belongs to a pair of the scans that were open
            dlg = getattr(self, "hand_dialog", None)
            if dlg is not None:
                self.hand_dialog = None
                with contextlib.suppress(RuntimeError):  # already closed (and deleted)
                    dlg.reject()

    def _opened(self, folder: Path) -> None:
        self._update_title()
        self._update_actions()

    def _update_title(self) -> None:
        s = self.session
        if s.project_file is not None:
            where = f" ({s.folder.name})" if s.folder is not None else ""
            self.setWindowTitle(f"Wednesday — {s.project_file.name}{where} — {s.project_file.parent}")
        elif s.folder is not None:
            self.setWindowTitle(f"Wednesday — {s.folder.name}")
        else:
            self.setWindowTitle("Wednesday")

    def _update_saved(self) -> None:
        """The project indicator: every change is saved at once, so it says "saved" and when."""
        s = self.session
        if s.project_file is not None:
            at = time.strftime("%H:%M:%S", time.localtime(s.saved_at or time.time()))
            self.saved.setText(f"· <span style='color:#1e8c3a'>✔ saved</span> {at}")
            self.saved.setToolTip(f"Every change is saved at once to {s.project_file} (last write {at})")
        elif s.has_project:
            self.saved.setText("· <span style='color:#d9822b'>not saved</span>")
            self.saved.setToolTip("This folder's work is only in memory: File > New Project… keeps it (and every "
                                  "later change) in a project file")
        else:
            self.saved.setText("")
            self.saved.setToolTip("")

    def _message(self, text: str, timeout: int) -> None:
        self.statusBar().showMessage(text, timeout)

    def _update_numbers(self) -> None:
        s = self.session
        if not s.has_project:
            self.numbers.setText("No folder open: Ctrl+O, or drop a folder here")
            return
        g = s.global_numbers()
        units = g.units
        if g.mean_rmse is not None:
            src = " (pairwise fit)" if g.rmse_stage == "pairwise" else ""
            rmse = f"mean edge RMSE <b>{fmt.length(g.mean_rmse, units)}</b> (max {fmt.length(g.max_rmse, units, like=g.mean_rmse)}){src}"
        else:
            rmse = "mean edge RMSE –"
        edges = f"<b>{g.enabled_edges}</b>/{g.accepted_edges} edges enabled"
        if g.accepted_edges == 0:
            conn = "not aligned yet"
        elif g.connected:
            conn = "<span style='color:#1e8c3a'>connected</span>"
        else:
            left = f"; left out: {', '.join(g.left_out)}" if g.left_out else ""
            conn = f"<span style='color:#c62828'>{g.components} groups{left}</span>"
        ref = f"reference {fmt.short_name(g.reference or '–')}"
        stale = (" · <span style='color:#d9822b'>stale: press F5</span>" if g.stale_stages else "")
        self.numbers.setText(f"{rmse} · {edges} · {conn} · {ref}{stale}")

    def _update_actions(self) -> None:
        s = self.session
        busy = self.controller.busy or s.busy
        has = s.has_project
        a = self.actions
        chosen = s.config.units if has else None
        for act in self.units_group.actions():
            act.setChecked(act.data() == chosen)
            act.setEnabled(has and not busy)
        a["undo"].setEnabled(s.can_undo and not busy)
        a["redo"].setEnabled(s.can_redo and not busy)
        a["undo"].setText(f"&Undo {s.undo_text}" if s.undo_text else "&Undo")
        a["redo"].setText(f"&Redo {s.redo_text}" if s.redo_text else "&Redo")
        a["undo"].setIconText("Undo")  # the tool bar keeps its width; the menu and the tooltip say what
        a["redo"].setIconText("Redo")
        a["undo"].setToolTip(f"Undo: {s.undo_text} (Ctrl+Z)" if s.undo_text else "Nothing to undo")
        a["redo"].setToolTip(f"Redo: {s.redo_text} (Ctrl+Shift+Z)" if s.redo_text else "Nothing to redo")
        for k in ("run_all", "run_from", "run_one", "export", "georef", "save_results", "reference", "report"):
            a[k].setEnabled(has and not busy)
        for k in ("open", "sample", "open_project", "new_project"):
            a[k].setEnabled(not busy)
        a["save_project_as"].setEnabled(has and not busy)
        a["close_project"].setEnabled(s.project_file is not None and not busy)
        a["relocate"].setEnabled((s.project_file is not None or s.pending_relocation is not None) and not busy)
        a["sample"].setEnabled(not busy and sample_folder() is not None)
        a["cancel"].setEnabled(busy)
        sel = s.selected_edge is not None
        a["disable_edge"].setEnabled(sel and not busy)
        a["enable_edge"].setEnabled(sel and not busy)
        a["hand_align"].setEnabled(sel and not busy)
        by_hand = False
        if sel and has:
            try:
                by_hand = s.edge_row(s.selected_edge).by_hand
            except WednesdayError:
                by_hand = False
        a["hand_revert"].setEnabled(by_hand and not busy)
        a["exclude_scan"].setEnabled(has and s.selected_scan is not None and not busy)
        a["worst"].setEnabled(has)
        p = s.pipeline
        label = "&Run all"
        if p is not None and p.status.get("pairwise") == StageStatus.DONE and any(
            p.status[st] in (StageStatus.STALE, StageStatus.PENDING) for st in p.stages[1:]
        ):
            label = "&Re-optimise"
        a["run_all"].setText(label)

    # ------------------------------------------------------------------------------------------ user
    def open_folder(self, folder: str | Path, run: bool = False) -> bool:
        """A scan folder, or a project file (``wednesday-gui PROJECT.wedproj``)."""
        return self.controller.open_path(folder, then_run=run)

    def open_project(self, path: str | Path, run: bool = False) -> bool:
        return self.controller.open_project(path, then_run=run)

    def open_sample(self) -> None:
        folder = sample_folder()
        if folder is None:
            self._message("The sample (assets/sample) is not part of this installation.", 6000)
            return
        self.open_folder(folder)

    def _fill_recent(self) -> None:
        m = self.recent_menu
        m.clear()
        items = recent_folders(self.settings)
        for p in items:
            act = m.addAction(str(p), lambda p=p: self.open_folder(p))
            act.setEnabled(p.is_dir() and not self.controller.busy)
        if not items:
            m.addAction("(none)").setEnabled(False)
        m.addSeparator()
        m.addAction("Clear list", lambda: clear_recent_folders(self.settings))

    def _fill_recent_projects(self) -> None:
        m = self.recent_projects_menu
        m.clear()
        items = recent_projects(self.settings)
        for p in items:
            act = m.addAction(str(p), lambda p=p: self.controller.open_project(p))
            act.setEnabled(p.is_file() and not self.controller.busy)
        if not items:
            m.addAction("(none)").setEnabled(False)
        m.addSeparator()
        m.addAction("Clear list", lambda: clear_recent_projects(self.settings))

    def _run_selected(self, kind: str) -> None:
        stage = self.stage_panel.current_stage
        if stage is None:
            self._message("Select a stage in the Stages panel first.", 5000)
            return
        self.controller.run(kind, stage)

    def _edge_enabled(self, enabled: bool) -> None:
        key = self.session.selected_edge
        if key is None:
            self._message("Select an edge first (W selects the worst).", 5000)
            return
        self.controller.set_edge_enabled(key, enabled)

    def select_next_worst(self) -> None:
        worst = self.session.worst_edges(10_000)
        if not worst:
            self._message("No enabled edge yet: run the pipeline first (F5).", 5000)
            return
        keys = [r.key for r in worst]
        cur = self.session.selected_edge
        nxt = keys[(keys.index(cur) + 1) % len(keys)] if cur in keys else keys[0]
        self.controller.select_edge(nxt)
        r = worst[keys.index(nxt)]
        self._message(f"Edge {keys.index(nxt) + 1} of {len(keys)} by global RMSE: {r.source} – {r.target}, "
                      f"{fmt.length(r.global_rmse if r.global_rmse is not None else r.fit_rmse, self.session.units)}",
                      8000)

    def _reference_from_selection(self) -> None:
        s = self.session
        name = s.selected_scan or (s.selected_edge[1] if s.selected_edge else None)
        if name is None:
            self._message("Select a scan (or an edge) first.", 5000)
            return
        self.controller.set_reference(name)

    def _toggle_excluded(self) -> None:
        s = self.session
        name = s.selected_scan
        if name is None:
            self._message("Select a scan in the scan list first.", 5000)
            return
        self.controller.set_scans_excluded([name], name not in s.config.excluded_scans)

    def _show_only(self, names: list[str]) -> None:
        for n in self.session.scan_names:
            self.scan_list.set_visible(n, n in names)

    def set_color_mode(self, mode: str) -> None:
        i = self.color_box.findData(mode)
        if i >= 0 and i != self.color_box.currentIndex():
            self.color_box.setCurrentIndex(i)  # comes back here through the signal
            return
        self.scene.set_color_mode(mode)

    def set_point_budget(self, n: int) -> None:
        self.settings.setValue("pointBudget", n)
        self.scene.set_point_budget(n)

    def show_hand_align(self, key: EdgeKey | None = None) -> HandAlignDialog | None:
        """The hand alignment dialog for ``key`` (default: the selected edge)."""
        key = key or self.session.selected_edge
        if key is None:
            self._message("Select an edge (a pair of scans) to align by hand.", 5000)
            return None
        try:
            dlg = HandAlignDialog(self.controller, key, self)
        except WednesdayError as exc:
            self.controller.show_error(exc, "opening the hand alignment")
            return None
        dlg.setAttribute(QtCore.Qt.WidgetAttribute.WA_DeleteOnClose)
        dlg.show()
        self.hand_dialog = dlg
        return dlg

    def _revert_hand(self) -> None:
        if self.session.selected_edge is not None:
            self.controller.revert_hand_alignment(self.session.selected_edge)

    def show_georef(self) -> GeorefDialog:
        dlg = GeorefDialog(self.controller, self)
        dlg.setAttribute(QtCore.Qt.WidgetAttribute.WA_DeleteOnClose)
        dlg.show()
        self.georef_dialog = dlg
        return dlg

    def show_export(self) -> ExportDialog:
        # the georeference saved for these scans (in this window, or recorded by the project) is offered
        dlg = ExportDialog(self.controller, self, georef=self.session.remembered_georeference())
        dlg.setAttribute(QtCore.Qt.WidgetAttribute.WA_DeleteOnClose)
        dlg.show()
        self.export_dialog = dlg
        return dlg

    def save(self) -> None:
        if self.session.project_file is not None:
            self._message(f"Every change is saved to {self.session.project_file} already.", 6000)
        elif self.session.has_project:
            self.controller.ask_new_project()
        else:
            self._message("Open a scan folder first.", 5000)

    def save_results(self) -> None:
        start = str(self.settings.value("resultsDir", str(Path.home())))
        d = QtWidgets.QFileDialog.getExistingDirectory(self, "Save results into", start)
        if not d:
            return
        self.settings.setValue("resultsDir", d)
        try:
            paths = self.session.write_results(d)
        except Exception as exc:  # engine error or file system error: a message, never a crash
            self.controller.show_error(exc, "saving the results")
            return
        self._message(f"Wrote {', '.join(p.name for p in paths.values())} to {d}", 8000)

    def show_shortcuts(self) -> None:
        box = QtWidgets.QMessageBox(self)
        box.setWindowTitle("Keyboard shortcuts")
        box.setTextFormat(QtCore.Qt.TextFormat.RichText)
        box.setText(SHORTCUTS_HELP)
        box.open()

    def show_about(self) -> None:
        from engine import __version__

        QtWidgets.QMessageBox.about(
            self, "About Wednesday",
            f"<b>Wednesday</b> {__version__}<br>Multiway point cloud registration: pairwise registration, robust "
            "pose-graph averaging, inspection and export.",
        )

    # ------------------------------------------------------------------------------ drag and drop
    @staticmethod
    def _dropped_folder(mime: QtCore.QMimeData) -> Path | None:
        """The folder (or project file) dropped on the window; a scan file stands for its folder."""
        if not mime.hasUrls():
            return None
        for url in mime.urls():
            if url.isLocalFile():
                p = Path(url.toLocalFile())
                if p.is_dir():
                    return p
                if p.is_file():
                    return p if p.suffix.lower() == PROJECT_SUFFIX or looks_like_project(p) else p.parent
        return None

    def dragEnterEvent(self, ev: QtGui.QDragEnterEvent) -> None:  # noqa: N802
        if self._dropped_folder(ev.mimeData()) is not None and not self.controller.busy:
            ev.acceptProposedAction()
        else:
            ev.ignore()

    def dropEvent(self, ev: QtGui.QDropEvent) -> None:  # noqa: N802
        folder = self._dropped_folder(ev.mimeData())
        if folder is not None:
            ev.acceptProposedAction()
            self.open_folder(folder)  # a project file opens as a project

    # --------------------------------------------------------------------------------- persistence
    def showEvent(self, ev: QtGui.QShowEvent) -> None:  # noqa: N802
        super().showEvent(ev)
        if not self._docks_sized:
            self._docks_sized = True
            self.share_width()

    def share_width(self) -> None:
        """Give the side docks their default share of the window's width (27 % left, 31 % right;
        the 3D view the rest), whatever the window's size."""
        width = max(self.width(), 1)
        self.resizeDocks([self.docks["scans"], self.docks["graph"]], [width * 27 // 100, width * 31 // 100],
                         QtCore.Qt.Orientation.Horizontal)

    def _restore(self) -> None:
        geo = self.settings.value("geometry")
        if geo is not None:
            self.restoreGeometry(geo)
        state = self.settings.value("windowState")
        if state is not None:
            self._docks_sized = bool(self.restoreState(state))  # the user's own layout
        mode = str(self.settings.value("colorBy", "scan"))
        if mode in COLOR_MODES:
            self.set_color_mode(mode)

    def save_settings(self) -> None:
        self.settings.setValue("geometry", self.saveGeometry())
        self.settings.setValue("windowState", self.saveState())
        self.settings.setValue("colorBy", self.scene.color_mode)
        self.settings.setValue("pointSize", self.point_size.value())
        self.settings.sync()

    def closeEvent(self, ev: QtGui.QCloseEvent) -> None:  # noqa: N802
        if not self.controller.keep_unsaved_work(self.close):
            ev.ignore()
            return
        if self.controller.busy:
            self.session.cancel()
            if not self.controller.runner.wait(60000):
                log.warning("the running work did not stop within a minute; closing anyway")
        self.save_settings()
        self.scene.close_view()
        self.inspector.close_view()
        self.log_view.detach()
        self.controller.bridge.detach()
        if self.session.project_file is not None and not self.session.busy:
            self.session.close_project()  # everything is in the file already; this checkpoints and closes it
        super().closeEvent(ev)
