"""Wednesday engine: headless multiway point cloud registration.

Everything that computes lives here; the GUI package only shows and edits engine state. This package
never imports Qt, pyvista or ``wednesday_gui``.

The Python API (:mod:`engine.api`) is available from here::

    import engine
    result = engine.align("scans/")
    result.save("out/"); result.export("out/", formats=["laz"]); result.report("out/")

The layers, one package each: :mod:`engine.core` (the model: scans, the pose graph, geometry, units,
errors, configs), :mod:`engine.io` (readers), :mod:`engine.matching` (pairwise registration and its
helpers), :mod:`engine.stages` (one module per pipeline stage), :mod:`engine.odin` and
:mod:`engine.diffusion` (the learned models), :mod:`engine.app` (pipeline, session, projects, results),
:mod:`engine.export` (exports and the report), :mod:`engine.cli` (the command line) and
:mod:`engine.synthetic` (synthetic scenes and scanners for tests and benchmarks).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

__all__ = ["Alignment", "__version__", "align", "evaluate", "open_project", "read_scans"]

if TYPE_CHECKING:  # pragma: no cover
    from engine.api import Alignment, align, evaluate, open_project, read_scans


def __getattr__(name: str) -> Any:
    # the API is imported on first use: ``import engine.core.geometry`` does not load the pipeline (or torch)
    if name in {"Alignment", "align", "evaluate", "open_project", "read_scans"}:
        from engine import api

        return getattr(api, name)
    raise AttributeError(f"module 'engine' has no attribute {name!r}")
