"""Wednesday desktop application (PySide6 + pyvistaqt).

The GUI only shows and edits engine state: it drives an :class:`engine.app.session.Session` (scans, pose
graph, stage states, selection, undo history) and redraws when the session announces a change. All
computation runs in the engine, off the GUI thread. Start it with ``wednesday-gui [FOLDER]``.
"""

from __future__ import annotations


def qt_available() -> tuple[bool, str]:
    """Whether the GUI's libraries (PySide6, VTK, pyvista, pyvistaqt) import, and if not, why."""
    try:
        import PySide6.QtWidgets  # noqa: F401
        import pyvista  # noqa: F401
        import pyvistaqt  # noqa: F401
        import vtk  # noqa: F401
    except Exception as exc:  # a missing package or a missing system library (libGL, libxcb-*)
        return False, f"{type(exc).__name__}: {exc}"
    return True, ""
