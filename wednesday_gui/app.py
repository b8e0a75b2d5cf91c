"""``wednesday-gui [FOLDER | PROJECT.wedproj] [--run] [--screenshot PNG]``: the desktop application.

A project file opens as a project (the scans in their poses, edge and stage states, the undo history); a
folder opens as a new, unsaved alignment of its scans. With ``--screenshot`` it opens FOLDER (or PROJECT),
runs the pipeline, selects the worst edge, waits until the 3D view
has rendered points, saves a picture of the whole main window and exits (status 0 when all of that
worked). Settings of such a run go to a temporary file, so the user's own are never touched.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from wednesday_gui.main_window import MainWindow

log = logging.getLogger("wednesday_gui")


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="wednesday-gui", description="Wednesday: align a folder of overlapping scans, inspect and prune the "
        "registration, export the result.",
    )
    p.add_argument("folder", nargs="?", type=Path, metavar="FOLDER|PROJECT",
                   help="scan folder, or project file (.wedproj), to open")
    p.add_argument("--run", action="store_true", help="run the pipeline (what is pending or stale) once loaded")
    p.add_argument("--screenshot", type=Path, metavar="PNG",
                   help="open FOLDER, run, save a screenshot of the main window once the 3D view has rendered, exit")
    p.add_argument("--config", "-c", type=Path, help="pipeline configuration (YAML, see `wednesday dump-config`)")
    p.add_argument("--color", choices=["scan", "residual", "intensity", "rgb"],
                   help="colour the points by this (default: as last time, or by scan)")
    p.add_argument("--quality", action="store_true",
                   help="--screenshot: show the pose uncertainty ellipsoids and the Loops list with its worst loop "
                        "selected, instead of the worst edge")
    p.add_argument("--size", default="1600x1000", help="window size for --screenshot (default 1600x1000)")
    p.add_argument("--timeout", type=float, default=3600.0, help="--screenshot: give up after this many seconds")
    p.add_argument("--verbose", "-v", action="store_true")
    args = p.parse_args(argv)
    if args.screenshot is not None and args.folder is None:
        p.error("--screenshot needs a FOLDER")
    return args


def _setup_logging(verbose: bool) -> None:
    root = logging.getLogger()
    if not root.handlers:
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
        h.setLevel(logging.DEBUG if verbose else logging.INFO)
        root.addHandler(h)
    root.setLevel(logging.DEBUG if verbose else logging.INFO)


class ScreenshotTaker:
    """Waits for the run to finish and the view to render, then saves the window and quits."""

    def __init__(self, window: MainWindow, path: Path, timeout: float, quality: bool = False):
        from PySide6 import QtCore

        self.window = window
        self.quality = quality
        self.path = path
        self.code: int | None = None
        self.failed_reason = ""
        self._t0 = time.monotonic()
        self._tries = 0
        c = window.controller
        c.interactive = False
        c.run_finished.connect(self._run_finished)
        c.open_failed.connect(self._open_failed)
        c.project_failed.connect(self._open_failed)
        self._deadline = QtCore.QTimer()
        self._deadline.setSingleShot(True)
        self._deadline.timeout.connect(lambda: self._finish(f"timed out after {timeout:.0f} s", 3))
        self._deadline.start(int(timeout * 1000))

    def _open_failed(self, exc: BaseException) -> None:
        self.failed_reason = f"could not open the folder: {exc}"
        self._later(1)

    def _run_finished(self, outcome: object) -> None:
        from PySide6 import QtCore

        ok = getattr(outcome, "ok", False)
        if not ok:
            self.failed_reason = f"the run did not finish: {getattr(outcome, 'error', None) or 'cancelled'}"
        elif self.quality:
            w = self.window
            w.actions["ellipsoids"].trigger()
            w.docks["loops"].raise_()
            if w.loop_list.tree.topLevelItemCount():
                w.loop_list.select_loop(0)
        else:
            self.window.controller.select_worst_edge()
        QtCore.QTimer.singleShot(300, lambda: self._later(0 if ok else 1))

    def _later(self, code: int) -> None:
        from PySide6 import QtCore, QtWidgets

        from wednesday_gui.view3d import foreground_fraction

        QtWidgets.QApplication.processEvents()
        frac = foreground_fraction(self.window.scene.screenshot())
        self._tries += 1
        if frac < 0.01 and self._tries < 20 and code == 0:
            QtCore.QTimer.singleShot(250, lambda: self._later(code))
            return
        if frac < 0.01 and code == 0:
            self.failed_reason = f"the 3D view shows no points ({100 * frac:.2f} % foreground)"
            code = 2
        self._finish(self.failed_reason, code)

    def _finish(self, reason: str, code: int) -> None:
        from PySide6 import QtWidgets

        w = self.window
        w.inspector.plotter.render()
        w.scene.plotter.render()
        QtWidgets.QApplication.processEvents()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        pm = w.grab()
        saved = pm.save(str(self.path))
        if not saved:
            reason, code = f"could not write {self.path}", 4
        if code:
            log.error("screenshot: %s", reason)
        else:
            log.info("screenshot saved: %s (%d x %d, %.1f s)", self.path, pm.width(), pm.height(),
                     time.monotonic() - self._t0)
        self.code = code
        self._deadline.stop()
        w.close()
        QtWidgets.QApplication.exit(code)


def main(argv: Sequence[str] | None = None) -> int:
    args = _parse(argv)
    _setup_logging(args.verbose)
    from wednesday_gui import qt_available

    ok, why = qt_available()
    if not ok:
        log.error("the GUI cannot start: %s (install the gui extra: pip install -e '.[gui]')", why)
        return 2
    platform = os.environ.get("QT_QPA_PLATFORM", "")
    if sys.platform.startswith("linux") and not platform and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        log.error("no display (DISPLAY and WAYLAND_DISPLAY are unset). Without a screen, run it under Xvfb: "
                  "xvfb-run -a -s '-screen 0 1600x1000x24' wednesday-gui ...; or use the `wednesday` command line")
        return 2
    if platform == "offscreen":
        log.warning("QT_QPA_PLATFORM=offscreen: the 3D views will stay empty (use Xvfb with the xcb platform)")
    from PySide6 import QtCore, QtWidgets

    from engine.app.session import Session
    from engine.core.config import PipelineConfig
    from engine.core.errors import WednesdayError
    from wednesday_gui.settings import SETTINGS_ENV

    config = None
    if args.config is not None:
        try:
            config = PipelineConfig.load(args.config)
        except WednesdayError as exc:
            log.error("%s", exc)
            return 2
    if args.screenshot is not None and not os.environ.get(SETTINGS_ENV):
        tmp = tempfile.mkdtemp(prefix="wednesday-gui-")
        os.environ[SETTINGS_ENV] = str(Path(tmp) / "settings.ini")
    QtCore.QCoreApplication.setOrganizationName("Wednesday")
    QtCore.QCoreApplication.setApplicationName("wednesday-gui")
    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication([sys.argv[0]])
    from wednesday_gui.main_window import MainWindow

    window = MainWindow(Session(config), restore=args.screenshot is None)
    if args.color is not None:
        window.set_color_mode(args.color)
    _install_excepthook(window)
    taker = None
    if args.screenshot is not None:
        w, _, h = args.size.partition("x")
        window.resize(int(w), int(h))
        taker = ScreenshotTaker(window, args.screenshot, args.timeout, args.quality)
    window.show()
    if args.folder is not None:
        window.open_folder(args.folder, run=args.run or args.screenshot is not None)
    code = app.exec()
    if taker is not None and taker.code is not None:
        return taker.code
    return int(code)


def _install_excepthook(window: MainWindow) -> None:
    """An exception escaping a slot becomes a message in the window, never a crash."""
    previous = sys.excepthook

    def hook(tp: type[BaseException], exc: BaseException, tb: TracebackType | None) -> None:
        if issubclass(tp, KeyboardInterrupt):
            previous(tp, exc, tb)
            return
        log.error("unexpected error", exc_info=(tp, exc, tb))
        try:
            window.controller.show_error(exc)
        except Exception:
            previous(tp, exc, tb)

    sys.excepthook = hook


if __name__ == "__main__":
    sys.exit(main())
