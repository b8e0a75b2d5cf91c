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


def converged_atol(loss_scale: float) -> float:
    """How closely two runs agree whose inputs differ only in their last bits, for positions from translation
    averaging with soft-L1 scale ``loss_scale``.

    Runs on one machine are bit-identical (``tests/test_determinism.py``). Two computations of the same poses by
    different routes (an edge left out of the spanning tree's triangles, say), or on another CPU, where BLAS and
    libm kernels round differently (Intel against AMD), start the solvers from inputs that differ by ~1e-15.
    Translation averaging's Levenberg-Marquardt stops once a step lowers the cost by less than 1e-12 of it, which
    fixes the positions to about sqrt(1e-12) = 1e-6 of the loss scale, not to the bit: on an AMD EPYC, rotations
    1e-15 apart gave positions 4e-8 apart with scale 0.2 (on an Intel machine 2e-15). So such comparisons allow
    1e-6 of the loss scale."""
    return 1e-6 * loss_scale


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
