"""Colours: one per scan, and the residual scale shared by the table, the graph and the 3D views."""

from __future__ import annotations

import numpy as np
from PySide6 import QtGui

# Distinct, readable on white and on dark grey (Tableau 20, reordered so neighbours differ).
_PALETTE = [
    "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22",
    "#7f7f7f", "#aec7e8", "#ffbb78", "#98df8a", "#ff9896", "#c5b0d5", "#c49c94", "#f7b6d2", "#9edae5",
    "#dbdb8d", "#393b79", "#637939", "#8c6d31", "#843c39", "#7b4173",
]

#: the colour map of distances and residuals (green = agrees, red = does not)
RESIDUAL_CMAP = "RdYlGn_r"
#: residuals at or below this many registration voxels are green, at or above GOOD+SPAN red
RESIDUAL_GOOD = 0.25
RESIDUAL_SPAN = 0.75
NO_DATA = "#b0b0b0"


def scan_color(index: int) -> str:
    return _PALETTE[index % len(_PALETTE)]


def scan_rgb(index: int) -> tuple[float, float, float]:
    c = QtGui.QColor(scan_color(index))
    return (c.redF(), c.greenF(), c.blueF())


def cmap_rgb(t: float) -> tuple[float, float, float]:
    from matplotlib import colormaps

    r, g, b, _ = colormaps[RESIDUAL_CMAP](float(np.clip(t, 0.0, 1.0)))
    return (r, g, b)


def residual_fraction(value: float | None, voxel: float | None) -> float | None:
    """Where a residual lies on the colour scale (0 good .. 1 bad), relative to the registration voxel."""
    if value is None or not voxel or not np.isfinite(value):
        return None
    return float(np.clip((value / voxel - RESIDUAL_GOOD) / RESIDUAL_SPAN, 0.0, 1.0))


def residual_qcolor(value: float | None, voxel: float | None) -> QtGui.QColor:
    t = residual_fraction(value, voxel)
    if t is None:
        return QtGui.QColor(NO_DATA)
    r, g, b = cmap_rgb(t)
    return QtGui.QColor.fromRgbF(r, g, b)


def residual_rgb(value: float | None, voxel: float | None) -> tuple[float, float, float]:
    c = residual_qcolor(value, voxel)
    return (c.redF(), c.greenF(), c.blueF())

#: the edges of the loop selected in the loop list, in the 3D view and the pose graph
LOOP_COLOR = "#ff4fd8"
