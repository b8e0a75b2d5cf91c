"""Helpers shared by test modules (importable as ``helpers``: pytest puts the tests folder on sys.path)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "assets" / "sample"
#: the global stages of the default pipeline, in order
GLOBAL = ["spanning_tree", "rotation_averaging", "translation_reestimation", "translation_averaging"]


def removable_edge(session: Any) -> Any:
    """The worst enabled edge of ``session`` (an :class:`engine.session.Session` that has run) that can be
    disabled without splitting the graph, as its row. The probe leaves no undo, redo or history behind."""
    from engine.errors import DisconnectedGraphError

    for row in session.worst_edges(100):
        try:
            session.set_edge_enabled(row.key, False)
        except DisconnectedGraphError:
            continue
        session.undo()
        session._redo.clear()
        session._history_cache = None
        return row
    raise AssertionError("every enabled edge is a bridge of the graph")
