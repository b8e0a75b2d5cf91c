"""The pipeline stages: status, time and summary numbers; run all / run from here / run one / skip; the
selected stage's parameters in a generated form."""

from __future__ import annotations

from typing import Any

from PySide6 import QtCore, QtGui, QtWidgets

from engine.app.session import StageRow
from engine.stages.base import StageStatus
from wednesday_gui import fmt
from wednesday_gui.config_form import ConfigForm
from wednesday_gui.controller import Controller
from wednesday_gui.flow_layout import FlowLayout

STATUS_COLORS = {
    StageStatus.PENDING: "#808080",
    StageStatus.RUNNING: "#1f6fd1",
    StageStatus.DONE: "#1e8c3a",
    StageStatus.SKIPPED: "#808080",
    StageStatus.FAILED: "#c62828",
    StageStatus.STALE: "#d9822b",
}
STATUS_TIPS = {
    StageStatus.PENDING: "not run yet",
    StageStatus.RUNNING: "running now",
    StageStatus.DONE: "up to date",
    StageStatus.SKIPPED: "skipped: its input passes through",
    StageStatus.FAILED: "failed: see the message below",
    StageStatus.STALE: "out of date (an edge, the reference or a parameter changed): run again",
}

STAGE_TIPS = {
    "pairwise": "Register every candidate pair of scans (cached per pair) and verify it: overlap, "
                "free-space consistency, feature support.",
    "spanning_tree": "Initial poses from the maximum-weight spanning tree of the verified edges.",
    "rotation_averaging": "Robust (L1 + IRLS) rotation averaging over all enabled edges; sets edge weights.",
    "translation_reestimation": "Re-estimates each edge's translation by max-consensus with the rotations fixed.",
    "translation_averaging": "Robust (truncated soft-L1) least squares over the scan positions: the final poses.",
    "diffusion_refinement": "Learned pose-graph refinement guided by the edge loss.",
}


def short_summary(stage: str, s: dict[str, Any], units: str) -> str:
    try:
        if stage == "pairwise":
            return f"{s['accepted']}/{s['candidate_pairs']} pairs accepted, {s.get('from_cache', 0)} cached"
        if stage == "spanning_tree":
            return f"{s['tree_edges']} tree edges; {s['edges_in_consistent_triangle']}/{s['edges']} in consistent triangles"
        if stage == "rotation_averaging":
            return (f"median residual {s['median_residual_deg']:.3f}°, "
                    f"{s.get('edges_weight_below_0.5', 0)} edges down-weighted")
        if stage == "translation_reestimation":
            return f"median inlier ratio {s['median_inlier_ratio']:.2f} over {s['edges']} edges"
        if stage == "translation_averaging":
            return (f"median residual {fmt.length(s['median_residual'], units)}, "
                    f"{s.get('truncated_edges', 0)} edges truncated")
        if stage == "diffusion_refinement":
            verdict = "accepted" if s["accepted"] else "NOT accepted (previous poses kept)"
            text = f"{verdict}: edge loss {s['edge_loss_before']:.4g} → {s['edge_loss_after']:.4g}"
            if s.get("dense_fit_before") is not None:
                text += f", dense fit {s['dense_fit_before']:.4g} → {s['dense_fit_after']:.4g}"
            return text
    except (KeyError, TypeError, ValueError):
        pass
    items = [f"{k} {fmt.summary_value(v)}" for k, v in s.items() if isinstance(v, int | float)][:2]
    return ", ".join(items)


class StagePanel(QtWidgets.QWidget):
    def __init__(self, controller: Controller, parent: QtWidgets.QWidget | None = None):
        super().__init__(parent)
        self.controller = controller
        self.session = controller.session
        self.table = QtWidgets.QTreeWidget()
        self.table.setObjectName("stageTable")
        self.table.setHeaderLabels(["Stage", "Status", "Time", "Summary"])
        self.table.setRootIsDecorated(False)
        self.table.setUniformRowHeights(True)
        self.table.setAlternatingRowColors(True)
        hdr = self.table.header()
        hdr.setSectionResizeMode(0, QtWidgets.QHeaderView.ResizeMode.ResizeToContents)
        hdr.setSectionResizeMode(1, QtWidgets.QHeaderView.ResizeMode.ResizeToContents)
        hdr.setSectionResizeMode(2, QtWidgets.QHeaderView.ResizeMode.ResizeToContents)
        hdr.setSectionResizeMode(3, QtWidgets.QHeaderView.ResizeMode.Stretch)
        self.table.itemSelectionChanged.connect(self._stage_selected)
        self.table.setContextMenuPolicy(QtCore.Qt.ContextMenuPolicy.CustomContextMenu)
        self.table.customContextMenuRequested.connect(self._menu)
        self.table.setMinimumHeight(130)

        self.run_all_btn = QtWidgets.QPushButton("Run all")
        self.run_all_btn.setObjectName("runAllButton")
        self.run_all_btn.setToolTip("Run every stage that is pending or stale (F5). After edge edits this "
                                    "re-optimises the global stages; pairwise results are reused.")
        self.run_all_btn.clicked.connect(lambda: self.controller.run("run_all"))
        self.run_from_btn = QtWidgets.QPushButton("From here")
        self.run_from_btn.setToolTip("Run the selected stage and every stage after it (Shift+F5)")
        self.run_from_btn.clicked.connect(lambda: self._with_stage(lambda s: self.controller.run("run_from", s)))
        self.run_one_btn = QtWidgets.QPushButton("Run one")
        self.run_one_btn.setToolTip("Run only the selected stage (Ctrl+F5); later stages become stale")
        self.run_one_btn.clicked.connect(lambda: self._with_stage(lambda s: self.controller.run("run_one", s)))
        self.skip_btn = QtWidgets.QPushButton("Skip")
        self.skip_btn.setToolTip("Skip the selected stage (its input passes through), or bring it back")
        self.skip_btn.clicked.connect(self._toggle_skip)
        self.buttons_bar = buttons = FlowLayout()  # wraps onto a second row in a narrow dock; kept: Qt calls it back
        for b in (self.run_all_btn, self.run_from_btn, self.run_one_btn, self.skip_btn):
            buttons.addWidget(b)

        self.details = QtWidgets.QLabel("")
        self.details.setObjectName("stageDetails")
        self.details.setWordWrap(True)
        self.details.setTextInteractionFlags(QtCore.Qt.TextInteractionFlag.TextSelectableByMouse)
        self.details.setAlignment(QtCore.Qt.AlignmentFlag.AlignTop | QtCore.Qt.AlignmentFlag.AlignLeft)
        self.details.setMinimumWidth(50)

        self.form = ConfigForm()
        self.form.changed.connect(self._form_changed)
        scroll = QtWidgets.QScrollArea()
        scroll.setWidgetResizable(True)
        scroll.setWidget(self.form)
        scroll.setFrameShape(QtWidgets.QFrame.Shape.NoFrame)
        self.apply_btn = QtWidgets.QPushButton("Apply")
        self.apply_btn.setObjectName("applyParameters")
        self.apply_btn.setToolTip("Use these parameters; the stage and the later ones become stale")
        self.apply_btn.clicked.connect(self.apply)
        self.reset_btn = QtWidgets.QPushButton("Defaults")
        self.reset_btn.setToolTip("Put this stage's parameters back to the defaults")
        self.reset_btn.clicked.connect(self._reset)
        self.params_box = QtWidgets.QGroupBox("Parameters")
        pl = QtWidgets.QVBoxLayout(self.params_box)
        pl.setContentsMargins(4, 4, 4, 4)
        pl.addWidget(scroll, 1)
        pb = QtWidgets.QHBoxLayout()
        pb.addStretch(1)
        pb.addWidget(self.reset_btn)
        pb.addWidget(self.apply_btn)
        pl.addLayout(pb)

        lay = QtWidgets.QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addWidget(self.table)
        lay.addLayout(buttons)
        lay.addWidget(self.details)
        lay.addWidget(self.params_box, 1)
        controller.bridge.event.connect(self._on_event)
        self._form_stage: str | None = None
        #: parameters edited and not applied yet, per stage: kept while another stage is shown, or while the
        #: form is rebuilt after another change (skip, undo), until applied or reset
        self._drafts: dict[str, dict[tuple[str, ...], Any]] = {}
        self.rebuild()

    # --------------------------------------------------------------------------------------- helpers
    @property
    def current_stage(self) -> str | None:
        items = self.table.selectedItems()
        return items[0].data(0, QtCore.Qt.ItemDataRole.UserRole) if items else None

    def select_stage(self, stage: str) -> None:
        for i in range(self.table.topLevelItemCount()):
            it = self.table.topLevelItem(i)
            if it.data(0, QtCore.Qt.ItemDataRole.UserRole) == stage:
                self.table.setCurrentItem(it)
                return

    def _with_stage(self, fn: Any) -> None:
        stage = self.current_stage
        if stage is None:
            self.controller.message.emit("Select a stage first.", 4000)
            return
        fn(stage)

    def _item(self, stage: str) -> QtWidgets.QTreeWidgetItem | None:
        for i in range(self.table.topLevelItemCount()):
            it = self.table.topLevelItem(i)
            if it.data(0, QtCore.Qt.ItemDataRole.UserRole) == stage:
                return it
        return None

    # ---------------------------------------------------------------------------------------- events
    def _on_event(self, event: str, info: dict[str, Any]) -> None:
        if event in ("opened", "closed"):
            # parameters edited and not applied belong to the folder that was open
            self._drafts.clear()
            self.form.dirty = False
            self._form_stage = None
            self.rebuild()
            self._load_form(self.current_stage, force=True)
        elif event == "stage_status":
            self._set_row(info["row"])
            self._update_buttons()
            if info["stage"] == self.current_stage:
                self._show_details(info["row"])
        elif event in ("busy", "run_finished", "history"):
            self._update_buttons()
            if event == "run_finished" and not self.session.busy:
                self.refresh()
        elif event == "config" and not self.session.busy:
            # the form shows the current configuration (after an apply, an undo or a reset)
            self.refresh()
            self._load_form(self.current_stage, force=True)

    def rebuild(self) -> None:
        current = self.current_stage
        self.table.clear()
        stages = self.session.stages
        for s in stages:
            it = QtWidgets.QTreeWidgetItem([fmt.stage_title(s), "", "", ""])
            it.setData(0, QtCore.Qt.ItemDataRole.UserRole, s)
            it.setToolTip(0, STAGE_TIPS.get(s, s))
            self.table.addTopLevelItem(it)
        self.refresh()
        if stages:
            self.select_stage(current if current in stages else stages[0])
        self._update_buttons()

    def refresh(self) -> None:
        for row in self.session.stage_rows():
            self._set_row(row)
        stage = self.current_stage
        if stage is not None and self.session.has_project:
            self._show_details(self.session.stage_row(stage))
        self._update_buttons()

    def _set_row(self, row: StageRow) -> None:
        it = self._item(row.name)
        if it is None:
            return
        color = QtGui.QColor(STATUS_COLORS.get(row.status, "#000000"))
        it.setText(1, row.status.value)
        it.setForeground(1, color)
        font = it.font(1)
        font.setBold(row.status in (StageStatus.RUNNING, StageStatus.FAILED, StageStatus.STALE))
        font.setItalic(row.status == StageStatus.SKIPPED)
        it.setFont(1, font)
        it.setToolTip(1, STATUS_TIPS.get(row.status, ""))
        skipped = row.status == StageStatus.SKIPPED  # what it shows is an earlier run's, if any
        it.setText(2, "" if skipped else fmt.seconds(row.seconds))
        summary = row.error or ("its input passes through" if skipped else
                                short_summary(row.name, row.summary, self.session.units))
        it.setText(3, summary)
        it.setToolTip(3, self._details_text(row))

    def _details_text(self, row: StageRow) -> str:
        skipped = row.status == StageStatus.SKIPPED
        lines = [f"{fmt.stage_title(row.name)}: {row.status.value}"
                 + (": its input passes through" if skipped else
                    f" in {fmt.seconds(row.seconds)}" if row.seconds is not None else "")]
        if skipped and (row.summary or row.seconds is not None):
            lines.append("Its last run" + (f" ({fmt.seconds(row.seconds)})" if row.seconds is not None else "")
                         + ", before it was skipped:")
        if row.error:
            lines.append(f"Error: {row.error}")
            if row.hint:
                lines.append(f"What to do: {row.hint}")
        items = [f"{k.replace('_', ' ')}: {fmt.summary_value(v)}" for k, v in row.summary.items()]
        if items:
            lines.append(" · ".join(items))
        return "\n".join(lines)

    def _show_details(self, row: StageRow) -> None:
        self.details.setText(self._details_text(row))
        self.details.setStyleSheet("color: #c62828;" if row.error else "")

    def _stage_selected(self) -> None:
        stage = self.current_stage
        if stage is None:
            return
        if self.session.has_project:
            self._show_details(self.session.stage_row(stage))
        self._load_form(stage)
        self._update_buttons()

    def _sections_for(self, stage: str) -> list[tuple[str, Any]]:
        cfg = self.session.config
        if stage == "pairwise":
            return [("resolution", cfg.resolution), ("pairwise", cfg.pairwise)]
        return [(stage, cfg.section(stage))]

    def _load_form(self, stage: str | None, force: bool = False) -> None:
        if stage is None:
            return
        if stage != self._form_stage or force:
            if self._form_stage is not None and self.form.dirty and self.form.edits():
                self._drafts[self._form_stage] = self.form.edits()
            self.form.set_sections(self._sections_for(stage))
            self._form_stage = stage
            draft = self._drafts.pop(stage, None)
            if draft:
                self.form.restore(draft)
        self._form_changed()

    def _form_changed(self) -> None:
        self.apply_btn.setEnabled(self.form.dirty and self.session.has_project and not self.session.busy)
        stage = self._form_stage
        if stage is not None:
            pending = ", ".join(fmt.stage_title(s) for s in self._drafts)
            self.params_box.setTitle(f"Parameters: {fmt.stage_title(stage)}"
                                     + (" (not applied)" if self.form.dirty else "")
                                     + (f" · not applied yet: {pending}" if pending else ""))

    @property
    def unapplied(self) -> list[str]:
        """The stages with parameters edited and not applied (the one shown included)."""
        shown = [self._form_stage] if self._form_stage is not None and self.form.dirty else []
        return shown + [s for s in self._drafts if s not in shown]

    def _update_buttons(self) -> None:
        idle = self.session.has_project and not self.session.busy
        stage = self.current_stage
        for b in (self.run_all_btn, self.run_from_btn, self.run_one_btn):
            b.setEnabled(idle)
        p = self.session.pipeline
        if p is not None:
            pw_done = p.status.get("pairwise") == StageStatus.DONE
            stale = any(p.status[s] in (StageStatus.STALE, StageStatus.PENDING) for s in p.stages[1:])
            self.run_all_btn.setText("Re-optimise" if pw_done and stale else "Run all")
        skipped = stage is not None and stage in self.session.config.skip
        self.skip_btn.setText("Unskip" if skipped else "Skip")
        self.skip_btn.setEnabled(idle and stage is not None and stage != "pairwise")
        self.reset_btn.setEnabled(idle)
        self._form_changed()

    # ------------------------------------------------------------------------------------------ user
    def _toggle_skip(self) -> None:
        stage = self.current_stage
        if stage is not None:
            self.controller.set_skipped(stage, stage not in self.session.config.skip)
            self._update_buttons()

    def apply(self) -> bool:
        if self._form_stage is None:
            return False
        stage = self._form_stage
        err = self.controller.apply_config(self.form.values(), fixes=[("Reset to defaults", self._reset)])
        if err is None:
            self.form.dirty = False
            self._drafts.pop(stage, None)
            self.form.set_values(self._sections_for(stage))
        else:
            self.form.mark_error(str(getattr(err, "reason", err)))
        self._form_changed()
        return err is None

    def _reset(self) -> None:
        stage = self._form_stage
        if stage is None:
            return
        for key, _ in self._sections_for(stage):
            self.controller.reset_section(key)
        self.form.dirty = False
        self._drafts.pop(stage, None)
        self._load_form(stage, force=True)

    def context_menu(self, stage: str) -> QtWidgets.QMenu:
        m = QtWidgets.QMenu(self)
        idle = self.session.has_project and not self.session.busy
        for text, fn in (
            ("Run from here", lambda: self.controller.run("run_from", stage)),
            ("Run only this stage", lambda: self.controller.run("run_one", stage)),
        ):
            a = m.addAction(text, fn)
            a.setEnabled(idle)
        skipped = stage in self.session.config.skip
        a = m.addAction("Unskip" if skipped else "Skip",
                        lambda: self.controller.set_skipped(stage, not skipped))
        a.setEnabled(idle and stage != "pairwise")
        return m

    def _menu(self, pos: QtCore.QPoint) -> None:
        it = self.table.itemAt(pos)
        if it is None:
            return
        m = self.context_menu(it.data(0, QtCore.Qt.ItemDataRole.UserRole))
        m.setAttribute(QtCore.Qt.WidgetAttribute.WA_DeleteOnClose)
        m.popup(self.table.viewport().mapToGlobal(pos))
