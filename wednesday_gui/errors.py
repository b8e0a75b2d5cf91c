"""How engine errors are told to the user: a title, what happened (naming the file, scan, edge or stage),
and what to do about it. The controller adds buttons for the fixes it can apply itself."""

from __future__ import annotations

import traceback
from dataclasses import dataclass
from pathlib import Path

from engine.app.session import (
    ExportUnavailableError,
    NoProjectError,
    NoProjectFileError,
    NotEnoughScansError,
    ScansMovedError,
    SessionBusyError,
    StageOrderError,
)
from engine.core.errors import (
    Cancelled,
    ConfigError,
    DisconnectedGraphError,
    EdgeError,
    ExportError,
    InvalidScanError,
    ProjectError,
    ScanReadError,
    StageError,
    WednesdayError,
)


@dataclass
class Report:
    title: str
    text: str
    hint: str = ""
    details: str = ""
    warning: bool = False  # a warning (the work went on) rather than an error


def _groups(components: list[list[str]], limit: int = 6) -> str:
    lines = []
    for i, c in enumerate(components[:limit]):
        names = ", ".join(c[:8]) + (f" and {len(c) - 8} more" if len(c) > 8 else "")
        lines.append(f"  group {i + 1} ({len(c)} scan{'s' if len(c) != 1 else ''}): {names}")
    if len(components) > limit:
        lines.append(f"  … {len(components) - limit} more groups")
    return "\n".join(lines)


def describe(exc: BaseException, context: str = "") -> Report:
    """A :class:`Report` for any exception (engine errors in their own words, others as internal errors)."""
    hint = str(getattr(exc, "hint", "") or "")
    where = f"{context}: " if context else ""
    if isinstance(exc, DisconnectedGraphError):
        n = len(exc.components)
        return Report(
            "The pose graph would fall apart",
            f"{where}the enabled edges would split the scans into {n} groups that no edge connects:\n"
            f"{_groups(exc.components)}",
            hint,
        )
    if isinstance(exc, ScansMovedError):
        lines = [f"  {p.name}: {p.problem} ({p.path})" for p in exc.problems[:12]]
        if len(exc.problems) > 12:
            lines.append(f"  … {len(exc.problems) - 12} more")
        where_was = f" in {exc.folder}" if exc.folder else ""
        return Report(
            "Scan files moved or changed",
            f"{exc.path.name}: {len(exc.problems)} scan file(s) are not where the project expects them{where_was}"
            " or their content changed:\n" + "\n".join(lines),
            hint, "\n".join(f"{p.name}: {p.problem}: {p.path}" for p in exc.problems),
        )
    if isinstance(exc, ProjectError):
        return Report(f"Project {exc.path.name}", f"{exc.path}\n\n{exc.reason}",
                      hint or "Check the file (is it a Wednesday project?), or open another one.")
    if isinstance(exc, NoProjectFileError):
        return Report("No project open", str(exc), hint, warning=True)
    if isinstance(exc, NotEnoughScansError):
        details = "\n".join(f"{Path(e.path).name}: {e.reason}" for e in (exc.result.errors if exc.result else []))
        return Report("Not enough scans", str(exc), hint, details)
    if isinstance(exc, ScanReadError):
        return Report(f"Cannot read {Path(exc.path).name}", f"{exc.path}\n\n{exc.reason}", hint)
    if isinstance(exc, InvalidScanError):
        return Report(f"Invalid scan {exc.scan}", exc.reason, hint)
    if isinstance(exc, StageOrderError):
        return Report(f"Cannot run {exc.stage} yet", str(exc), hint)
    if isinstance(exc, StageError):
        return Report(
            f"Stage {exc.stage.replace('_', ' ')} failed", exc.reason,
            hint or "Check the stage's parameters (reset them to the defaults), or skip the stage, "
            "then run again. The log (View > Log) has the details.",
        )
    if isinstance(exc, ConfigError):
        where_file = f" in {exc.path}" if exc.path else ""
        return Report(f"Invalid parameter{where_file}", exc.reason,
                      hint or "Correct the highlighted value, or reset the section to its defaults.")
    if isinstance(exc, ExportUnavailableError):
        return Report("Export not available", str(exc), hint)
    if isinstance(exc, ExportError):
        return Report(f"Cannot write {exc.path.name}", f"{exc.path}\n\n{exc.reason}",
                      hint or "Choose another output folder (with free space and write permission).")
    if isinstance(exc, SessionBusyError):
        return Report("Busy", str(exc), hint, warning=True)
    if isinstance(exc, NoProjectError):
        return Report("No scan folder open", str(exc), hint, warning=True)
    if isinstance(exc, EdgeError):
        return Report(f"Edge {exc.source} – {exc.target}", exc.reason, hint)
    if isinstance(exc, Cancelled):
        return Report("Cancelled", str(exc), "Finished work is kept.", warning=True)
    if isinstance(exc, WednesdayError):
        return Report("Error", f"{where}{exc}", hint)
    tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    return Report(
        "Unexpected error",
        f"{where}{type(exc).__name__}: {exc}",
        "This is a bug in Wednesday. The window keeps working; please report the details below.",
        tb,
    )
