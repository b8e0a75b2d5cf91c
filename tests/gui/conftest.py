"""GUI test fixtures: real windows on real data, under Xvfb (pytest-xvfb; Qt's xcb platform, since
pyvistaqt's QtInteractor does not render under the offscreen platform).

The user's own settings and cache are never touched: a session-wide autouse fixture points QSettings
(``WEDNESDAY_GUI_SETTINGS`` and Qt's own paths) and the pipeline cache (``WEDNESDAY_CACHE_DIR``) at
temporary folders before any window exists.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "assets" / "sample"


def _qt_missing() -> str:
    try:
        from wednesday_gui import qt_available
    except ImportError as exc:  # pragma: no cover
        return str(exc)
    ok, why = qt_available()
    return "" if ok else why


QT_MISSING = _qt_missing()


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    here = Path(__file__).parent
    for item in items:
        if Path(str(item.fspath)).is_relative_to(here):
            item.add_marker(pytest.mark.gui)
            if QT_MISSING:
                item.add_marker(pytest.mark.skip(
                    reason=f"GUI tests need PySide6, VTK, pyvista and pyvistaqt ({QT_MISSING}); "
                           "install them with pip install -r requirements/gui.txt"))


@pytest.fixture(scope="session", autouse=True)
def isolated_settings(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """Keep the user's QSettings and pipeline cache out of the tests."""
    root = tmp_path_factory.mktemp("gui-settings")
    mp = pytest.MonkeyPatch()
    mp.setenv("WEDNESDAY_GUI_SETTINGS", str(root / "wednesday-gui.ini"))
    mp.setenv("WEDNESDAY_CACHE_DIR", str(root / "cache"))
    mp.setenv("XDG_CONFIG_HOME", str(root / "config"))
    mp.setenv("XDG_CACHE_HOME", str(root / "xdg-cache"))
    if os.environ.get("QT_QPA_PLATFORM") == "offscreen":
        mp.setenv("QT_QPA_PLATFORM", "xcb")  # QtInteractor renders nothing under offscreen
    if not QT_MISSING:
        from PySide6 import QtCore

        fmt = QtCore.QSettings.Format.IniFormat
        for scope in (QtCore.QSettings.Scope.UserScope, QtCore.QSettings.Scope.SystemScope):
            QtCore.QSettings.setPath(fmt, scope, str(root / "qt"))
            QtCore.QSettings.setPath(QtCore.QSettings.Format.NativeFormat, scope, str(root / "qt"))
        QtCore.QSettings.setDefaultFormat(fmt)
    yield root
    mp.undo()


@pytest.fixture(scope="module")
def ran_window(qapp, sample_folder: Path, request: pytest.FixtureRequest):  # noqa: ANN001, ANN201
    """One main window on the sample that has run the whole pipeline (shared by a module's tests)."""
    from gui_helpers import close_window, make_window
    from pytestqt.qtbot import QtBot

    w = make_window(qapp)
    bot = QtBot(request)
    with bot.waitSignal(w.controller.run_finished, timeout=600_000) as blocker:
        assert w.open_folder(sample_folder, run=True)
    outcome = blocker.args[0]
    assert outcome.ok, outcome.error
    bot.waitUntil(lambda: not w.controller.busy, timeout=10_000)
    yield w
    close_window(qapp, w)
