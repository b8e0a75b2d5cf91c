"""Helpers shared by the GUI tests (importable as ``gui_helpers``: pytest puts this folder on sys.path)."""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def stage_texts(w) -> dict[str, str]:  # noqa: ANN001
    """Stage name -> the status text the stage panel shows."""
    from PySide6 import QtCore

    t = w.stage_panel.table
    return {t.topLevelItem(i).data(0, QtCore.Qt.ItemDataRole.UserRole): t.topLevelItem(i).text(1)
            for i in range(t.topLevelItemCount())}


def make_window(qapp, budget: int = 400_000, cache_dir: Path | None = None, restore: bool = False):  # noqa: ANN001, ANN201
    from engine.app.session import Session
    from wednesday_gui.main_window import MainWindow

    w = MainWindow(Session(cache_dir=cache_dir), point_budget=budget, restore=restore)
    w.controller.interactive = True
    w.controller.choose_unsaved = lambda _name: "discard"  # tests that ask set their own answers
    w.controller.confirm = lambda *_a: True
    if not restore:
        w.resize(1280, 860)
    w.show()
    qapp.processEvents()
    return w


def close_window(qapp, w) -> None:  # noqa: ANN001
    if w.controller.last_box is not None:
        w.controller.last_box.close()
    w.close()
    w.deleteLater()
    qapp.processEvents()
