"""How numbers are written in the GUI: lengths in mm/m (or the scan unit), angles in degrees."""

from __future__ import annotations

import math
from typing import Any


def length(value: float | None, units: str = "m", digits: int = 1, like: float | None = None) -> str:
    """A length for people: millimetres below 1 m when the scans are in metres. ``like``: choose the unit
    by this value instead (lengths side by side in one label share a unit)."""
    if value is None or not math.isfinite(value):
        return "–"
    if units == "m":
        scale = value if like is None or not math.isfinite(like) else like
        if abs(scale) < 1.0:
            return f"{value * 1000:.{digits}f} mm"
        return f"{value:.3f} m"
    return f"{fixed(value)} {units}"


def length_value(value: float | None, units: str = "m") -> str:
    """The number of :func:`length` without its unit, in :func:`length_unit`."""
    if value is None or not math.isfinite(value):
        return ""
    return f"{value * 1000:.1f}" if units == "m" else fixed(value)


def fixed(value: float, digits: int = 4, max_decimals: int = 4) -> str:
    """``value`` with about ``digits`` significant digits in plain notation (never 1.961e-16 or 1.235e+04),
    at most ``max_decimals`` decimals, without trailing zeros (as ``.4g`` writes them)."""
    if value == 0 or not math.isfinite(value):
        return "0" if value == 0 else str(value)
    decimals = min(max(digits - 1 - math.floor(math.log10(abs(value))), 0), max_decimals)
    text = f"{value:.{decimals}f}"
    text = text.rstrip("0").rstrip(".") if "." in text else text
    return "0" if text in ("-0", "") else text


def length_unit(units: str = "m") -> str:
    return "mm" if units == "m" else units


def bar_format(top: float, labels: int) -> str:
    """The printf format of a colour bar's labels from 0 to ``top`` in ``labels`` steps: enough decimals
    that neighbouring labels differ (two significant digits of the step)."""
    step = top / max(labels - 1, 1)
    if not math.isfinite(step) or step <= 0:
        return "%.0f"
    return f"%.{min(max(0, 1 - math.floor(math.log10(step))), 6)}f"


def angle(value: float | None) -> str:
    if value is None or not math.isfinite(value):
        return ""
    return f"{value:.3f}" if value < 10 else f"{value:.1f}"


def fraction(value: float | None) -> str:
    if value is None or not math.isfinite(value):
        return ""
    return f"{100 * value:.0f} %"


def seconds(value: float | None) -> str:
    if value is None:
        return ""
    if value < 1:
        return f"{value * 1000:.0f} ms"
    if value < 120:
        return f"{value:.1f} s"
    return f"{value / 60:.1f} min"


def summary_value(v: Any) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if v == 0 or not math.isfinite(v):
            return str(v)
        return f"{v:.4g}"
    return str(v)


def short_name(name: str, limit: int = 22) -> str:
    """A scan name short enough for a graph node: the file name without a common extension."""
    base = name.rsplit("/", 1)[-1]
    for ext in (".ply", ".pcd", ".xyz", ".txt", ".csv", ".pts", ".las", ".laz", ".e57"):
        if base.lower().endswith(ext):
            base = base[: -len(ext)]
            break
    return base if len(base) <= limit else base[: limit - 1] + "…"


def stage_title(stage: str) -> str:
    """"Translation re-estimation" (the stages' names are identifiers)."""
    return stage.replace("_", " ").replace("reestimation", "re-estimation").capitalize()


STAGE_ABBREV = {
    "pairwise": "PW",
    "spanning_tree": "ST",
    "rotation_averaging": "RA",
    "translation_reestimation": "TR",
    "translation_averaging": "TA",
    "diffusion_refinement": "DR",
}


def node_labels(names: list[str], many: int = 12) -> dict[str, str]:
    """Labels for graph nodes: short names; with many scans, without the prefix they all share
    (``cloud_bin_12.ply`` -> ``12``)."""
    short = {n: short_name(n) for n in names}
    if len(names) <= many:
        return short
    import os

    prefix = os.path.commonprefix(list(short.values()))
    # keep digits whole: do not cut "cloud_bin_1" / "cloud_bin_12" inside the number
    while prefix and prefix[-1].isdigit():
        prefix = prefix[:-1]
    if len(prefix) < 3 or any(len(v) == len(prefix) for v in short.values()):
        return short
    return {n: v[len(prefix):] for n, v in short.items()}
