"""What the user's actions do: each one calls the session, runs long work in the worker thread, and turns
engine errors into messages with the fixes the controller can apply itself. Widgets call the controller;
they never catch engine errors on their own."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from PySide6 import QtCore, QtWidgets

from engine.app.session import (
    PROJECT_SUFFIX,
    ExportOptions,
    ExportOutcome,
    RunOutcome,
    ScansMovedError,
    Session,
    StageOrderError,
    looks_like_project,
)
from engine.core.config import PipelineConfig
from engine.core.errors import (
    Cancelled,
    DisconnectedGraphError,
    StageError,
    UnitsMismatchError,
    WednesdayError,
)
from engine.core.graph import EdgeKey
from wednesday_gui import fmt
from wednesday_gui.errors import Report, describe
from wednesday_gui.settings import add_recent_folder, add_recent_project
from wednesday_gui.worker import JobRunner, SessionBridge

log = logging.getLogger(__name__)

Fix = tuple[str, Callable[[], Any]]


class Controller(QtCore.QObject):
    #: a status bar message and how long to show it (ms, 0 = until replaced)
    message = QtCore.Signal(str, int)
    #: a Report was shown to the user (tests and the screenshot mode listen)
    error_reported = QtCore.Signal(object)
    opened = QtCore.Signal(object)  # Path
    open_failed = QtCore.Signal(object)  # exception
    run_finished = QtCore.Signal(object)  # RunOutcome
    export_finished = QtCore.Signal(object)  # ExportOutcome
    hand_aligned = QtCore.Signal(object)  # the pair's EdgeRow, or None after an error
    busy_changed = QtCore.Signal(bool)
    #: a project was created, opened (also after relocating its scans) or saved under another name (Path)
    project_opened = QtCore.Signal(object)
    #: a project could not be opened (the exception; a ScansMovedError comes with the relocate offer)
    project_failed = QtCore.Signal(object)
    #: the report was written (list of paths) or not (the exception)
    report_finished = QtCore.Signal(object)

    PROJECT_FILTER = f"Wednesday projects (*{PROJECT_SUFFIX});;All files (*)"

    def __init__(self, session: Session, settings: QtCore.QSettings, parent: QtWidgets.QWidget | None = None):
        super().__init__(parent)
        self.session = session
        self.settings = settings
        self.bridge = SessionBridge(session, self)
        self.runner = JobRunner(self)
        self.runner.started.connect(lambda _label: self.busy_changed.emit(True))
        self.runner.finished.connect(lambda *_: self.busy_changed.emit(False))
        self.window: QtWidgets.QWidget | None = parent
        self.last_box: QtWidgets.QMessageBox | None = None
        self.config_for_open: PipelineConfig | None = None
        #: show errors as dialogs (False: log them and report them through error_reported only)
        self.interactive = True
        #: the stages whose parameters were edited and not applied (the window's stage panel says)
        self.unapplied_parameters: Callable[[], list[str]] = lambda: []

    @property
    def busy(self) -> bool:
        return self.runner.busy

    # ----------------------------------------------------------------------------------------- errors
    def show_error(self, exc: BaseException, context: str = "", fixes: Sequence[Fix] = ()) -> Report:
        rep = describe(exc, context)
        if isinstance(exc, WednesdayError):
            log.warning("%s: %s", rep.title, exc)
        else:
            log.error("%s", rep.details or exc)
        self.error_reported.emit(rep)
        if rep.warning and not fixes:
            self.message.emit(f"{rep.title}: {rep.text}", 8000)
            return rep
        if self.interactive:
            self._box(rep, fixes)
        return rep

    def _box(self, rep: Report, fixes: Sequence[Fix]) -> None:
        if self.last_box is not None:
            self.last_box.close()
        box = QtWidgets.QMessageBox(self.window)
        box.setIcon(QtWidgets.QMessageBox.Icon.Warning if rep.warning else QtWidgets.QMessageBox.Icon.Critical)
        box.setWindowTitle(rep.title)
        box.setText(f"<b>{rep.title}</b>")
        box.setInformativeText(rep.text + (f"\n\nWhat to do: {rep.hint}" if rep.hint else ""))
        if rep.details:
            box.setDetailedText(rep.details)
        actions: dict[QtWidgets.QAbstractButton, Callable[[], Any]] = {}
        for label, fn in fixes:
            actions[box.addButton(label, QtWidgets.QMessageBox.ButtonRole.AcceptRole)] = fn
        box.addButton(QtWidgets.QMessageBox.StandardButton.Close)

        def clicked(button: QtWidgets.QAbstractButton) -> None:
            fn = actions.get(button)
            if fn is not None:
                QtCore.QTimer.singleShot(0, fn)

        box.buttonClicked.connect(clicked)
        box.setWindowModality(QtCore.Qt.WindowModality.WindowModal)
        box.setProperty("fixes", [label for label, _ in fixes])
        self.last_box = box
        box.open()  # never exec(): the event loop (and the window) keeps running

    def trigger_fix(self, label: str) -> bool:
        """Press a fix button of the message shown last (what a user does; tests use it)."""
        box = self.last_box
        if box is None:
            return False
        for b in box.buttons():
            if b.text() == label:
                b.click()
                return True
        return False

    def _busy_refusal(self) -> bool:
        if self.runner.busy:
            self.message.emit(f"Busy: {self.runner.label}. Wait for it, or press Cancel (Esc).", 6000)
            return True
        return False

    # ---------------------------------------------------------------------------------------- folders
    def open_path(self, path: str | Path, then_run: bool = False) -> bool:
        """A project file opens as a project, anything else as a scan folder (a scan file: its folder)."""
        path = Path(path)
        if (path.is_file() and looks_like_project(path)) or (not path.exists() and path.suffix == PROJECT_SUFFIX):
            return self.open_project(path, then_run=then_run)  # a missing project is named as such
        return self.open_folder(path, then_run=then_run)

    def open_folder(self, folder: str | Path, then_run: bool = False,
                    then: Callable[[], Any] | None = None, config: PipelineConfig | None = None) -> bool:
        """Read a folder in the worker thread; ``then_run``: run the pipeline once it is loaded; ``then``:
        call this once it is loaded; ``config``: open with it (default: :attr:`config_for_open`, else the
        default configuration)."""
        if self._busy_refusal():
            return False
        if not self.keep_unsaved_work(lambda: self.open_folder(folder, then_run, then, config)):
            return False
        cfg = config or self.config_for_open
        folder = Path(folder)
        if folder.is_file():
            folder = folder.parent
        self.message.emit(f"Reading scans in {folder} …", 0)

        def done(result: Any, error: BaseException | None) -> None:
            if isinstance(error, Cancelled):
                self.open_failed.emit(error)
                self.message.emit(f"Reading {folder.name} cancelled; nothing changed.", 8000)
                return
            if error is not None:
                self.open_failed.emit(error)
                self.message.emit(f"{folder.name} did not open; nothing changed.", 8000)
                self.show_error(error, fixes=[*self._open_fixes(folder, error, cfg),
                                              ("Open another folder…", self.ask_open_folder)])
                return
            add_recent_folder(self.settings, folder)
            n = len(self.session.scan_names)
            self.message.emit(f"Opened {folder.name}: {n} scans. Press F5 to align them.", 10000)
            self.opened.emit(folder)
            bad, notices = self.session.unreadable, self.session.notices
            if bad or notices:
                self._report_opened(bad, notices)
            if then is not None:
                then()
            elif then_run:
                self.run("run_all")

        return self.runner.start(
            f"reading {folder.name}",
            lambda: self.session.open_folder(folder, config=cfg),
            done,
        )

    def _open_fixes(self, folder: Path, error: BaseException, config: PipelineConfig | None) -> list[Fix]:
        """What the user can do about a folder that did not open: a scan in other units than the rest can
        be left out, or the check turned off for this folder."""
        if not isinstance(error, UnitsMismatchError):
            return []
        base = config or PipelineConfig()
        name = error.scan
        return [(f"Leave {name} out", lambda: self.open_folder(folder, config=base.model_copy(
                    update={"excluded_scans": [*base.excluded_scans, name]}))),
                ("Open anyway (no units check)",
                 lambda: self.open_folder(folder, config=base.model_copy(update={"units_check": False})))]

    def _report_opened(self, errors: Sequence[WednesdayError], notices: Sequence[str] = ()) -> None:
        """One message after a folder opened: the files that could not be read, and what is worth a look in
        the scans that were (``Pipeline.notices``)."""
        lines = [f"{Path(getattr(e, 'path', '?')).name}: {getattr(e, 'reason', e)}" for e in errors]
        text = ""
        if errors:
            text = ("The other scans were loaded. Unreadable:\n" + "\n".join(f"  {ln}" for ln in lines[:12])
                    + ("\n  …" if len(lines) > 12 else ""))
        if notices:
            text += ("\n\n" if text else "") + "Worth a look:\n" + "\n".join(f"  {n}" for n in notices[:12])
        n = len(errors)
        rep = Report(
            f"{n} file{'s' if n != 1 else ''} could not be read" if errors else "The scans are open, with notes",
            text,
            str(getattr(errors[0], "hint", "")) if errors else "",
            "\n".join([*(str(e) for e in errors), *notices]),
            warning=True,
        )
        log.warning("%s", rep.text)
        self.error_reported.emit(rep)
        if self.interactive:
            self._box(rep, ())

    # ---------------------------------------------------------------------------------- unsaved work
    def choose_unsaved(self, folder_name: str) -> str:
        """Ask what to do with the open folder's unsaved work: "save", "discard" or "" (cancel). Tests
        replace this, as they do the file choosers."""
        return self._ask("Unsaved work", f"The alignment of {folder_name} is not saved.",
                         "Its results and edits are only in memory. Save them in a project file first?",
                         [("save", "Save as Project…", QtWidgets.QMessageBox.ButtonRole.AcceptRole),
                          ("discard", "Discard", QtWidgets.QMessageBox.ButtonRole.DestructiveRole)])

    def confirm(self, title: str, text: str, go: str) -> bool:
        """Ask before going on with something the user should know about: True when they press ``go``.
        Without a user to ask (``interactive`` off) it goes on, with the text in the log. Tests replace this."""
        if not self.interactive:
            log.warning("%s: %s", title, text)
            return True
        return self._ask(title, title, text, [("go", go, QtWidgets.QMessageBox.ButtonRole.AcceptRole)]) == "go"

    def _ask(self, title: str, headline: str, text: str,
             choices: Sequence[tuple[str, str, QtWidgets.QMessageBox.ButtonRole]]) -> str:
        """A modal question: ``choices`` are (answer, button label, role), the first the default, plus
        Cancel; returns the answer of the button pressed, "" for Cancel."""
        box = QtWidgets.QMessageBox(self.window)
        box.setIcon(QtWidgets.QMessageBox.Icon.Warning)
        box.setWindowTitle(title)
        box.setText(f"<b>{headline}</b>")
        box.setInformativeText(text)
        buttons = {answer: box.addButton(label, role) for answer, label, role in choices}
        box.addButton(QtWidgets.QMessageBox.StandardButton.Cancel)
        box.setDefaultButton(buttons[choices[0][0]])
        box.exec()
        return next((a for a, b in buttons.items() if box.clickedButton() is b), "")

    def keep_unsaved_work(self, then: Callable[[], Any]) -> bool:
        """Before the open folder's work goes (another folder or project opens, the window closes): True to
        go on now. With unsaved work (:attr:`Session.unsaved_work`) the user chooses: save it as a project
        (``then`` runs once it is saved), discard it (go on), or cancel (nothing happens)."""
        if not self._drop_unapplied_parameters("will be lost", "Discard them"):
            return False
        if not self.session.unsaved_work:
            return True
        name = self.session.folder.name if self.session.folder is not None else "this folder"
        if not self.interactive:
            log.warning("the unsaved alignment of %s is discarded", name)
            return True
        answer = self.choose_unsaved(name)
        if answer == "discard":
            log.info("the unsaved alignment of %s is discarded", name)
            return True
        if answer == "save":
            self.ask_new_project(then=then)
        return False

    def _drop_unapplied_parameters(self, then: str, go: str) -> bool:
        """With parameters edited and not applied, ask whether to go on without them: True to go on."""
        stages = self.unapplied_parameters() if self.session.has_project else []
        if not stages:
            return True
        names = ", ".join(fmt.stage_title(s) for s in stages)
        return self.confirm("Parameters not applied",
                            f"The parameters you edited for {names} are not applied; they {then}. Press Apply "
                            "in the Parameters panel to use them.", go)

    def ask_open_folder(self) -> None:
        start = str(self.settings.value("lastDir", str(Path.home())))
        folder = self.choose_directory("Open scan folder", start)
        if folder:
            self.settings.setValue("lastDir", str(Path(folder).parent))
            self.open_folder(folder)

    # ------------------------------------------------------------------------------- file choosers
    # Every file dialog goes through these three (tests replace them to drive the workflows).
    def choose_directory(self, title: str, start: str) -> str:
        return QtWidgets.QFileDialog.getExistingDirectory(self.window, title, start)

    def choose_open_file(self, title: str, start: str, filters: str) -> str:
        return QtWidgets.QFileDialog.getOpenFileName(self.window, title, start, filters)[0]

    def choose_save_file(self, title: str, start: str, filters: str) -> str:
        """A file name to write (the dialog itself asks before replacing an existing file)."""
        return QtWidgets.QFileDialog.getSaveFileName(self.window, title, start, filters)[0]

    def _project_dir(self) -> str:
        f = self.session.project_file
        return str(f.parent if f is not None else self.settings.value("projectDir", str(Path.home())))

    # -------------------------------------------------------------------------------------- projects
    def _project_done(self, verb: str, then: Callable[[], Any] | None = None
                      ) -> Callable[[Any, BaseException | None], None]:
        def done(result: Any, error: BaseException | None) -> None:
            if error is not None:
                self.show_error(error, f"{verb} the project")
                return
            path = Path(result)
            add_recent_project(self.settings, path)
            self.settings.setValue("projectDir", str(path.parent))
            self.message.emit(f"Project {path.name}: every change is saved to it at once.", 10000)
            self.project_opened.emit(path)
            if then is not None:
                QtCore.QTimer.singleShot(0, then)

        return done

    def ask_new_project(self, then: Callable[[], Any] | None = None) -> None:
        """New Project…: for the open folder, or first choose the scan folder. ``then``: what to do once the
        project is written."""
        if self._busy_refusal():
            return
        folder: str | None = None
        if not self.session.has_project:
            start = str(self.settings.value("lastDir", str(Path.home())))
            folder = self.choose_directory("New project: choose the scan folder", start)
            if not folder:
                return
            self.settings.setValue("lastDir", str(Path(folder).parent))
        base = Path(folder) if folder else self.session.folder
        start = str(Path(self._project_dir()) / f"{base.name if base else 'project'}{PROJECT_SUFFIX}")
        path = self.choose_save_file("New project", start, self.PROJECT_FILTER)
        if not path:
            return
        if folder:
            self.open_folder(folder, then=lambda: self.new_project(path, then=then))
        else:
            self.new_project(path, then=then)

    @staticmethod
    def _with_suffix(path: str | Path) -> Path:
        path = Path(path)
        return path if path.suffix else path.with_suffix(PROJECT_SUFFIX)

    def new_project(self, path: str | Path, then: Callable[[], Any] | None = None) -> bool:
        """Record the open folder's work (and from now on every change) in a new project file (replaced if it
        exists: the file dialog has asked)."""
        if self._busy_refusal():
            return False
        path = self._with_suffix(path)
        self.message.emit(f"Creating project {path.name} …", 0)
        return self.runner.start("creating the project", lambda: self.session.new_project(path, overwrite=True),
                                 self._project_done("creating", then))

    def ask_open_project(self) -> None:
        path = self.choose_open_file("Open project", self._project_dir(), self.PROJECT_FILTER)
        if path:
            self.open_project(path)

    def open_project(self, path: str | Path, then_run: bool = False) -> bool:
        """Open a project in the worker thread (its scans are read and prepared again, with progress). Moved
        or changed scans: the message offers to relocate them."""
        if self._busy_refusal():
            return False
        if not self.keep_unsaved_work(lambda: self.open_project(path, then_run)):
            return False
        path = Path(path)
        self.message.emit(f"Opening project {path.name} …", 0)
        return self.runner.start(f"opening {path.name}", lambda: self.session.open_project(path),
                                 self._opened_project(then_run))

    def _opened_project(self, then_run: bool) -> Callable[[Any, BaseException | None], None]:
        finish = self._project_done("opening")

        def done(result: Any, error: BaseException | None) -> None:
            if error is not None:
                self.project_failed.emit(error)
                self.message.emit("The project did not open; nothing changed.", 8000)
                fixes: list[Fix] = [("Open another project…", self.ask_open_project)]
                if isinstance(error, ScansMovedError):
                    fixes.insert(0, ("Relocate scans…", self.ask_relocate))
                self.show_error(error, "opening the project", fixes)
                return
            finish(result, None)
            if self.session.notices:
                self._report_opened([], self.session.notices)
            if then_run:
                self.run("run_all")

        return done

    def ask_relocate(self) -> None:
        """Relocate Scans…: choose the folder that now holds the project's scans, then (re)open it."""
        pending = self.session.pending_relocation
        folder = pending.folder if pending is not None else self.session.folder
        start = str(folder.parent if folder is not None else Path.home())
        d = self.choose_directory("Relocate scans: the folder that now holds them", start)
        if d:
            self.relocate(d)

    def relocate(self, folder: str | Path) -> bool:
        if self._busy_refusal():
            return False
        folder = Path(folder)
        self.message.emit(f"Looking for the scans in {folder} …", 0)
        return self.runner.start("relocating the scans", lambda: self.session.relocate_project(folder),
                                 self._opened_project(False))

    def ask_save_project_as(self) -> None:
        cur = self.session.project_file
        start = str(cur) if cur is not None else str(Path(self._project_dir()) / f"project{PROJECT_SUFFIX}")
        path = self.choose_save_file("Save project as", start, self.PROJECT_FILTER)
        if path:
            self.save_project_as(path)

    def save_project_as(self, path: str | Path) -> bool:
        if self._busy_refusal():
            return False
        path = self._with_suffix(path)
        return self.runner.start("saving the project",
                                 lambda: self.session.save_project_as(path, overwrite=True),
                                 self._project_done("saving"))

    def close_project(self) -> bool:
        if self._busy_refusal():
            return False
        name = self.session.project_file.name if self.session.project_file else None
        if not self._guard(self.session.close_project):
            return False
        self.message.emit(f"Closed {name} (everything was saved)." if name else "Closed.", 6000)
        return True

    def ask_write_report(self) -> None:
        start = str(self.settings.value("reportDir", self._project_dir()))
        d = self.choose_directory("Write the registration report into", start)
        if d:
            self.settings.setValue("reportDir", d)
            self.write_report(d)

    def write_report(self, out_dir: str | Path, pdf: bool = True) -> bool:
        """The registration report (HTML, and PDF) in the worker thread."""
        if self._busy_refusal():
            return False
        if not self.session.has_project:
            self.show_error(WednesdayError("open a scan folder or a project before writing a report"))
            return False
        out_dir = Path(out_dir)
        self.message.emit(f"Writing the report into {out_dir} …", 0)

        def done(paths: Any, error: BaseException | None) -> None:
            if error is not None:
                self.show_error(error, "writing the report")
                self.report_finished.emit(error)
                return
            self.message.emit(f"Wrote {', '.join(p.name for p in paths)} to {out_dir}", 10000)
            self.report_finished.emit(list(paths))

        return self.runner.start("writing the report", lambda: self.session.write_report(out_dir, pdf=pdf), done)

    # ------------------------------------------------------------------------------------------- runs
    def run(self, kind: str = "run_all", stage: str | None = None) -> bool:
        """Start a run in the worker thread: ``run_all`` (everything pending or stale: after edge edits this
        re-optimises), ``run_from`` or ``run_one`` (``stage``)."""
        if self._busy_refusal():
            return False
        if not self._drop_unapplied_parameters("are not used by this run", "Run without them"):
            return False
        try:
            self.session.check_can_run(kind, stage)
        except StageOrderError as exc:
            first = exc.missing[0]
            self.show_error(exc, fixes=[(f"Run from {first}", lambda: self.run("run_from", first))])
            return False
        except WednesdayError as exc:
            self.show_error(exc)
            return False
        s = self.session
        if kind == "run_all":
            fn: Callable[[], RunOutcome] = s.run_all
            what = "the pipeline"
        elif kind == "run_from":
            assert stage is not None
            fn, what = (lambda: s.run_from(stage)), f"from {stage}"
        elif kind == "run_one":
            assert stage is not None
            fn, what = (lambda: s.run_one(stage)), stage
        else:
            raise ValueError(kind)
        self.message.emit(f"Running {what.replace('_', ' ')} …", 0)
        return self.runner.start(f"running {what.replace('_', ' ')}", fn, self._run_done)

    def _run_done(self, outcome: RunOutcome | None, error: BaseException | None) -> None:
        if error is not None or outcome is None:  # not an engine error: a bug; reported, the window goes on
            self.show_error(error or RuntimeError("the run returned nothing"), "running the pipeline")
            outcome = RunOutcome(kind="run", requested=None,
                                 error=WednesdayError(f"internal error: {type(error).__name__}: {error}"))
            self.message.emit("Stopped by an internal error (see the message and View > Log).", 0)
        elif outcome.error is not None:
            self.show_error(outcome.error, fixes=self._fixes_for(outcome.error))
            self.message.emit(f"Stopped: {outcome.error}", 0)
        elif outcome.cancelled:
            self.message.emit("Cancelled. Completed stages are kept, and the pairs registered so far are cached: the "
                              "next run reuses them.", 10000)
        elif not outcome.stages_run:
            self.message.emit("Everything is up to date: nothing to run.", 6000)
        else:
            ran = outcome.stages_run  # short: the status bar's right side holds the graph's numbers
            what = fmt.stage_title(ran[0]) if len(ran) == 1 else f"{len(ran)} stages"
            joins = self.session.flagged_joins()
            quality = self.session.quality()
            failed = quality.get("passed") is False
            if joins or failed:
                contested = sum(j.verdict == "contested" for j in joins)
                weak = len(joins) - contested
                said = [f"{weak} weak join{'s' if weak != 1 else ''}"] if weak else []
                said += [f"{contested} contested join{'s' if contested != 1 else ''}"] if contested else []
                said += ["tolerances FAIL"] if failed else []
                self.message.emit(f"Done: {what}, but {' and '.join(said)} (see the message)", 0)
                if joins:
                    self._report_joins(joins)
                if failed:
                    self._report_tolerances(quality)
            else:
                passed = "; tolerances pass" if quality.get("passed") else ""
                self.message.emit(f"Done: {what} in {fmt.seconds(outcome.seconds)}{passed}", 10000)
        self.run_finished.emit(outcome)

    def _report_tolerances(self, quality: dict[str, Any]) -> None:
        """Say which values are beyond the config's tolerances."""
        fails = quality["failures"]
        lines = [f"  {f['kind']} {f['what']}: {f['value']:.4g} > {f['limit']:g}" for f in fails[:10]]
        if len(fails) > 10:
            lines.append(f"  … {len(fails) - 10} more (summary.json, the report)")
        rep = Report("Tolerances not met", f"{quality['text']}:\n" + "\n".join(lines),
                     "Check the edges and scans named; tighten the alignment (disable a bad edge, add a scan) or "
                     "review the tolerances (Edit the parameters: tolerances).",
                     "\n".join(lines), warning=True)
        log.warning("%s", rep.text)
        self.error_reported.emit(rep)
        if self.interactive:
            self._box(rep, ())

    def _report_joins(self, joins: Sequence[Any]) -> None:
        """Warn about joins between groups of scans that nothing but their own edges supports, offering to
        select the first one's edge."""
        lines = [f"  {j.verdict.upper()}: {j.describe()}" for j in joins[:8]]
        if len(joins) > 8:
            lines.append(f"  … {len(joins) - 8} more (summary.json, the report)")
        contested = [j for j in joins if j.verdict == "contested"]
        why = ("these groups of scans are held to the rest only by their own edges (no other overlapping pair "
               "confirms them), or verified edges that the global stages overruled agree with each other on "
               "another place for them" if contested and len(contested) < len(joins) else
               "verified edges that the global stages overruled agree with each other on another place for these "
               "groups of scans: one of the placements is wrong" if contested else
               "these groups of scans are held to the rest only by their own edges: no other overlapping pair "
               "confirms them")
        rep = Report(
            f"{len(joins)} join{'s' if len(joins) != 1 else ''} not supported by independent evidence"
            if not contested else f"{len(joins)} join{'s' if len(joins) != 1 else ''} to check",
            f"The alignment finished, but {why}.\n" + "\n".join(lines),
            "Look at each join in the 3D view. Disable a wrong edge, leave the group out, or add a scan that "
            "overlaps both groups." + (" For a contested join, try the rival placement: its edges are enabled and "
                                       "the ones that hold the group now disabled (two edits, undoable); then run "
                                       "again and compare." if contested else ""),
            "\n".join(j.describe() for j in joins),
            warning=True,
        )
        log.warning("%s", rep.text)
        self.error_reported.emit(rep)
        if self.interactive:
            first = joins[0]
            edge = first.edges[0] if first.edges else first.rival_edges[0]
            fixes: list[Fix] = [("Select its edge", lambda: self.select_edge(edge))]
            if contested:
                rival = contested[0]

                def take() -> None:
                    if self._guard(lambda: self.session.take_rival_placement(rival)):
                        self.run("run_all")

                fixes.insert(0, (f"Try the rival placement of {len(rival.group)} scan"
                                 f"{'s' if len(rival.group) != 1 else ''}", take))
            self._box(rep, fixes)

    def _fixes_for(self, exc: WednesdayError) -> list[Fix]:
        fixes: list[Fix] = []
        if isinstance(exc, DisconnectedGraphError):
            def go_on() -> None:
                self._guard(lambda: self.session.set_disconnected_policy("largest_component"))
                self.run("run_all")

            fixes.append(("Continue with the largest group", go_on))
        elif isinstance(exc, StageError) and exc.stage in self.session.stages:
            stage = exc.stage

            def reset_and_run() -> None:
                if self._guard(lambda: self.session.reset_section(stage)):
                    self.run("run_all")

            fixes.append((f"Reset {stage.replace('_', ' ')} parameters and run again", reset_and_run))
            if stage != "pairwise":
                def skip_and_run() -> None:
                    if self._guard(lambda: self.session.set_skipped(stage, True)):
                        self.run("run_all")

                fixes.append((f"Skip {stage.replace('_', ' ')} and continue", skip_and_run))
        return fixes

    def cancel(self) -> bool:
        if self.session.cancel():
            self.message.emit("Cancelling … (finished work is kept)", 0)
            return True
        return False

    # ---------------------------------------------------------------------------------------- edits
    def _guard(self, fn: Callable[[], Any], context: str = "", fixes: Sequence[Fix] = ()) -> bool:
        try:
            fn()
        except WednesdayError as exc:
            self.show_error(exc, context, fixes)
            return False
        return True

    def set_edge_enabled(self, key: EdgeKey, enabled: bool) -> bool:
        s = self.session
        a, b = key
        try:
            left = s.set_edge_enabled(key, enabled)
        except DisconnectedGraphError as exc:
            def anyway() -> None:
                try:
                    s.set_disconnected_policy("largest_component")
                    left = s.set_edge_enabled(key, False)
                except WednesdayError as err:
                    self.show_error(err)
                    return
                self.message.emit(
                    f"Edge {a} – {b} disabled; left out: {', '.join(left)}. Press F5 to re-optimise.", 0
                )

            self.show_error(exc, f"disabling {a} – {b}",
                            [("Disable anyway and leave out the smaller group", anyway)])
            return False
        except WednesdayError as exc:
            self.show_error(exc)
            return False
        verb = "enabled" if enabled else "disabled"
        extra = f"; left out: {', '.join(left)}" if left else ""
        self.message.emit(f"Edge {a} – {b} {verb}{extra}. Global stages are stale: press F5 to re-optimise.", 0)
        return True

    def align_pair_by_hand(self, key: EdgeKey, done: Callable[[Any], None] | None = None, **options: Any) -> bool:
        """Align a pair by hand (``Session.preview_hand_alignment`` in the worker thread: its ICP takes seconds
        on large scans, then ``set_hand_alignment``) and say what came out. ``done(row)`` gets the pair's new
        edge row, or None after an error (shown). False when it could not start (busy)."""
        if self._busy_refusal():
            return False
        a, b = key
        was_enabled = self.session.edge_row(key).enabled if self.session.has_project else True

        def finished(result: Any, error: BaseException | None) -> None:
            row = None
            if error is None:
                try:
                    row = self.session.set_hand_alignment(result)
                except WednesdayError as exc:
                    error = exc
            if error is not None:
                self.show_error(error, f"aligning {a} – {b} by hand")
            else:
                verdict = str(row.metrics.get("verification", ""))
                verdict = "verification accepts it" if verdict == "accepted" else verdict.replace(
                    "rejected:", "verification would reject it:")
                self.message.emit(
                    f"{a} – {b} aligned by hand: overlap {fmt.fraction(row.overlap)}, RMSE "
                    f"{fmt.length(row.fit_rmse, self.session.units)}; {verdict}"
                    + ("; the edge, disabled before, is enabled again" if row.enabled and not was_enabled else "")
                    + ". Global stages are stale: press F5 to re-optimise.", 0)
            self.hand_aligned.emit(row)
            if done is not None:
                done(row)

        self.message.emit(f"Aligning {a} – {b} by hand …", 0)
        return self.runner.start("aligning a pair by hand",
                                 lambda: self.session.preview_hand_alignment(key, **options), finished)

    def revert_hand_alignment(self, key: EdgeKey) -> bool:
        ok = self._guard(lambda: self.session.revert_hand_alignment(key), f"giving {key[0]} – {key[1]} its pairwise "
                         "result back")
        if ok:
            self.message.emit(f"{key[0]} – {key[1]}: the pairwise result is back. Press F5 to re-optimise.", 0)
        return ok

    def toggle_edge(self, key: EdgeKey) -> bool:
        try:
            row = self.session.edge_row(key)
        except WednesdayError as exc:
            self.show_error(exc)
            return False
        return self.set_edge_enabled(row.key, not row.enabled)

    def undo(self) -> None:
        try:
            text = self.session.undo()
        except WednesdayError as exc:
            self.show_error(exc, "undo")
            return
        self.message.emit(f"Undone: {text}" if text else "Nothing to undo", 5000)

    def redo(self) -> None:
        try:
            text = self.session.redo()
        except WednesdayError as exc:
            self.show_error(exc, "redo")
            return
        self.message.emit(f"Redone: {text}" if text else "Nothing to redo", 5000)

    def set_units(self, units: str | None) -> bool:
        ok = self._guard(lambda: self.session.set_units(units))
        if ok:
            self.message.emit(f"Lengths are shown in {self.session.units}.", 6000)
        return ok

    def set_reference(self, name: str | None) -> bool:
        ok = self._guard(lambda: self.session.set_reference(name))
        if ok:
            self.message.emit(f"Reference scan: {name}. Global stages are stale: press F5 to re-optimise.", 0)
        return ok

    def set_scans_excluded(self, names: list[str], excluded: bool) -> bool:
        """Leave scans out of the alignment or bring them back (undoable); errors are shown."""
        ok = self._guard(lambda: self.session.set_scans_excluded(names, excluded))
        if ok:
            what = ", ".join(names)
            self.message.emit(f"{'Left out' if excluded else 'Brought back'}: {what}. Global stages are stale: press "
                              "F5 to re-optimise.", 0)
        return ok

    def set_skipped(self, stage: str, skipped: bool) -> bool:
        return self._guard(lambda: self.session.set_skipped(stage, skipped))

    def apply_config(self, sections: dict[str, dict[str, Any]], fixes: Sequence[Fix] = ()) -> WednesdayError | None:
        """Change parameters; returns the error shown (None when they were applied)."""
        try:
            self.session.update_config(sections)
        except WednesdayError as exc:
            self.show_error(exc, "parameters", fixes)
            return exc
        stale = self.session.global_numbers().stale_stages
        self.message.emit(f"Parameters changed; stale: {', '.join(stale) or 'nothing'}. Press F5 to run.", 8000)
        return None

    def reset_section(self, section: str) -> bool:
        return self._guard(lambda: self.session.reset_section(section))

    def select_edge(self, key: EdgeKey | None) -> None:
        self._guard(lambda: self.session.select_edge(key))

    def select_scan(self, name: str | None) -> None:
        self._guard(lambda: self.session.select_scan(name))

    def select_loop(self, edges: Sequence[EdgeKey] | None) -> None:
        self._guard(lambda: self.session.select_loop(edges))

    def select_worst_edge(self) -> EdgeKey | None:
        worst = self.session.worst_edges(1)
        if not worst:
            self.message.emit("No enabled edge yet: run the pipeline first (F5).", 5000)
            return None
        self.select_edge(worst[0].key)
        return worst[0].key

    # ----------------------------------------------------------------------------------------- export
    def export(self, options: ExportOptions, done: Callable[[ExportOutcome], None] | None = None) -> bool:
        if self._busy_refusal():
            return False
        if not self.session.has_project:
            self.show_error(WednesdayError("open a scan folder before exporting"))
            return False

        def finished(outcome: ExportOutcome | None, error: BaseException | None) -> None:
            if error is not None or outcome is None:  # a bug, reported; the window goes on
                self.show_error(error or RuntimeError("the export returned nothing"), "export")
                outcome = ExportOutcome(error=WednesdayError(f"internal error: {error}"))
            elif outcome.error is not None:
                self.show_error(outcome.error)
            elif outcome.cancelled:
                self.message.emit("Export cancelled.", 6000)
            else:
                self.message.emit(f"Exported {len(outcome.paths)} files to {options.out_dir}", 10000)
            self.export_finished.emit(outcome)
            if done is not None:
                done(outcome)

        return self.runner.start("exporting", lambda: self.session.export(options), finished)
