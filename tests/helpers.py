"""Helpers shared by test modules (importable as ``helpers``: pytest puts the tests folder on sys.path)."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "assets" / "sample"
#: the global stages of the default pipeline, in order
GLOBAL = ["spanning_tree", "rotation_averaging", "translation_reestimation", "translation_averaging"]


def removable_edge(session: Any) -> Any:
    """The worst enabled edge of ``session`` (an :class:`engine.app.session.Session` that has run) that can be
    disabled without splitting the graph, as its row. The probe leaves no undo, redo or history behind."""
    from engine.core.errors import DisconnectedGraphError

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


_HOLD = """
import sys
from engine.app.project import Project
p = Project.open(sys.argv[1])
print("ready", flush=True)
sys.stdin.read()
p.close()
"""


@contextmanager
def project_held_elsewhere(path: Path) -> Iterator[subprocess.Popen]:  # type: ignore[type-arg]
    """Another process that has the project at ``path`` open for writing (its lock held) until
    :func:`close_elsewhere` or the end of the block."""
    proc = subprocess.Popen([sys.executable, "-c", _HOLD, str(path)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)


def close_elsewhere(proc: subprocess.Popen) -> None:  # type: ignore[type-arg]
    """The other process closes its project and exits."""
    proc.communicate("", timeout=30)
    assert proc.returncode == 0


@contextmanager
def logging_kept() -> Iterator[None]:
    """The commands set up the root logger for a terminal; put pytest's handlers back afterwards."""
    import logging

    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    try:
        yield
    finally:
        for h in list(root.handlers):
            root.removeHandler(h)
        for h in handlers:
            root.addHandler(h)
        root.setLevel(level)
