"""Persistent settings (window geometry, recent folders and projects, view options) in QSettings.

``WEDNESDAY_GUI_SETTINGS=/path/file.ini`` puts them in that file instead of the user's own settings (the
tests and ``--screenshot`` runs use it, so they never touch the user's settings).
"""

from __future__ import annotations

import os
from pathlib import Path

from PySide6 import QtCore

SETTINGS_ENV = "WEDNESDAY_GUI_SETTINGS"
MAX_RECENT = 10


def make_settings() -> QtCore.QSettings:
    path = os.environ.get(SETTINGS_ENV)
    if path:
        return QtCore.QSettings(path, QtCore.QSettings.Format.IniFormat)
    return QtCore.QSettings("Wednesday", "wednesday-gui")


def recent_folders(settings: QtCore.QSettings) -> list[Path]:
    raw = settings.value("recent", [])
    if isinstance(raw, str):
        raw = [raw]
    return [Path(p) for p in (raw or []) if p]


def add_recent_folder(settings: QtCore.QSettings, folder: Path) -> list[Path]:
    folder = Path(folder).resolve()
    items = [folder] + [p for p in recent_folders(settings) if p != folder]
    items = items[:MAX_RECENT]
    settings.setValue("recent", [str(p) for p in items])
    return items


def clear_recent_folders(settings: QtCore.QSettings) -> None:
    settings.setValue("recent", [])


def recent_projects(settings: QtCore.QSettings) -> list[Path]:
    raw = settings.value("recentProjects", [])
    if isinstance(raw, str):
        raw = [raw]
    return [Path(p) for p in (raw or []) if p]


def add_recent_project(settings: QtCore.QSettings, path: Path) -> list[Path]:
    path = Path(path).resolve()
    items = ([path] + [p for p in recent_projects(settings) if p != path])[:MAX_RECENT]
    settings.setValue("recentProjects", [str(p) for p in items])
    return items


def clear_recent_projects(settings: QtCore.QSettings) -> None:
    settings.setValue("recentProjects", [])


def sample_folder() -> Path | None:
    """The bundled sample (``assets/sample`` next to the package, in a checkout or editable install)."""
    here = Path(__file__).resolve().parent
    for cand in (here.parent / "assets" / "sample", here / "assets" / "sample"):
        if cand.is_dir() and any(cand.iterdir()):
            return cand
    return None
