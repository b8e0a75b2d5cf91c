"""Typed errors raised by the engine.

Every error carries the context a user needs to act on it (the file, the scan, the edge or the stage), so
the command line and the GUI can each present it in their own way. The engine never turns an error into a
dialog, a ``print`` or ``sys.exit``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path


class WednesdayError(Exception):
    """Base class of every error the engine raises on purpose."""

    #: a short suggestion of what the user can do about it (shown by the CLI and the GUI)
    hint: str = ""


class ScanReadError(WednesdayError):
    """A scan file could not be read (missing, corrupt, truncated, unsupported content)."""

    def __init__(self, path: str | Path, reason: str):
        self.path = Path(path)
        self.reason = reason
        self.hint = "Check the file, re-export it from the scanner software, or remove it from the folder."
        super().__init__(f"cannot read scan {self.path}: {reason}")


class UnsupportedFormatError(ScanReadError):
    """No reader is registered for the file's extension."""


class InvalidScanError(WednesdayError):
    """A scan's content fails validation (shape, finiteness, emptiness, units)."""

    def __init__(self, scan: str, reason: str):
        self.scan = scan
        self.reason = reason
        self.hint = "Inspect the scan; empty or degenerate scans can be removed from the folder."
        super().__init__(f"scan {scan!r}: {reason}")


class UnitsMismatchError(InvalidScanError):
    """A scan's size is off from the others' by a units-like factor (``units_check``): leaving it out, or
    turning the check off, lets the others open."""


class InvalidTransformError(WednesdayError):
    """A 4x4 transform is not a finite rigid transform (orthonormal rotation, det +1, last row 0 0 0 1)."""

    def __init__(self, name: str, reason: str):
        self.name = name
        self.reason = reason
        super().__init__(f"{name}: not a valid rigid transform: {reason}")


class DisconnectedGraphError(WednesdayError):
    """The enabled edges of the pose graph do not connect all scans.

    ``components``: the groups, largest first; ``cut_off``: the scans of every group but the largest, which
    the message names (the largest group is only counted: with 65 scans in it, its names say nothing)."""

    def __init__(self, components: Sequence[Sequence[str]], context: str = ""):
        self.components = [sorted(c) for c in sorted(components, key=lambda c: (-len(c), sorted(c)))]
        self.context = context
        self.cut_off = [n for c in self.components[1:] for n in c]
        self.hint = (
            "Re-enable an edge between the groups, add a scan that bridges them, or continue with the largest "
            "group and leave the cut-off scans out: `--largest-component` on the command line "
            "(`disconnected: largest_component` in the config)."
        )
        big = self.components[0] if self.components else []
        shown = ", ".join(big[:3]) + (f" and {len(big) - 3} more" if len(big) > 3 else "")
        groups = self.components[1:]
        listed = "; ".join("{" + ", ".join(c) + "}" for c in groups[:20])
        if len(groups) > 20:
            listed += f"; and {len(groups) - 20} more groups ({sum(len(c) for c in groups[20:])} scans)"
        prefix = f"{context}: " if context else ""
        what = "scan" if len(self.cut_off) == 1 else "scans"
        super().__init__(
            f"{prefix}pose graph is disconnected into {len(self.components)} groups: {len(self.cut_off)} {what} "
            f"cut off from the largest group ({len(big)} scan{'' if len(big) == 1 else 's'}: {shown}): {listed}"
        )


class EdgeError(WednesdayError):
    """An operation on an edge that does not exist or is invalid."""

    def __init__(self, source: str, target: str, reason: str):
        self.source = source
        self.target = target
        self.reason = reason
        super().__init__(f"edge {source} -> {target}: {reason}")


class ConfigError(WednesdayError):
    """A configuration file or value is invalid."""

    def __init__(self, reason: str, path: str | Path | None = None):
        self.path = Path(path) if path is not None else None
        self.reason = reason
        where = f" in {self.path}" if self.path else ""
        super().__init__(f"invalid configuration{where}: {reason}")


class UsageError(ConfigError):
    """A command's argument or value cannot be used: a threshold, a missing option, a file handed in that is
    not what the command reads. A ``ConfigError`` (handled alike), worded without "invalid configuration"."""

    def __init__(self, reason: str, path: str | Path | None = None):
        super().__init__(reason, path)
        self.args = (f"{self.path}: {reason}" if self.path else reason,)


class StageError(WednesdayError):
    """A pipeline stage failed; wraps the underlying cause."""

    def __init__(self, stage: str, reason: str):
        self.stage = stage
        self.reason = reason
        super().__init__(f"stage {stage!r} failed: {reason}")


class Cancelled(WednesdayError):
    """The user cancelled a long-running operation. Completed work is kept."""

    def __init__(self, what: str = "operation"):
        self.what = what
        super().__init__(f"{what} cancelled")


class ExportError(WednesdayError):
    """Writing an export file failed; no partial file is left behind."""

    def __init__(self, path: str | Path, reason: str):
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"cannot export {self.path}: {reason}")


class InputFileError(WednesdayError):
    """A file the user handed in besides the scans (picked point pairs, a transform) cannot be used."""

    def __init__(self, path: str | Path, reason: str, line: int | None = None):
        self.path = Path(path)
        self.reason = reason
        self.line = line
        where = f"{self.path}, line {line}" if line is not None else str(self.path)
        super().__init__(f"{where}: {reason}")


class GeorefError(WednesdayError):
    """Control points cannot place the alignment in the site frame: too few, on one line, in other units, or
    picked in scans outside the alignment. ``hint`` says what to do."""

    def __init__(self, reason: str, path: str | Path | None = None, hint: str | None = None):
        self.reason = reason
        self.path = None if path is None else Path(path)
        if hint:
            self.hint = hint
        super().__init__(f"georeference{f' ({self.path})' if self.path else ''}: {reason}")


class ProjectError(WednesdayError):
    """A project file cannot be opened, migrated or written."""

    def __init__(self, path: str | Path, reason: str):
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"project {self.path}: {reason}")


class ProjectLockedError(ProjectError):
    """The project is open for writing in another running Wednesday (its lock file names that program)."""

    def __init__(self, path: str | Path, holder: dict[str, object], lock_path: str | Path):
        self.holder = dict(holder)
        self.lock_path = Path(lock_path)
        if holder.get("pid") in (None, "?"):
            who = "its lock file does not say which"
        else:
            who = f"pid {holder.get('pid')} on {holder.get('host', '?')}"
            if holder.get("since_text"):
                who += f", since {holder['since_text']}"
        super().__init__(path, f"open in another Wednesday ({who})")
        self.hint = (f"Close the project there first. If that program is no longer running, delete {self.lock_path} "
                     "and open the project again.")


class SchedulerError(WednesdayError):
    """The Dask scheduler given for pairwise registration (``pairwise.scheduler``, ``--scheduler``,
    ``WEDNESDAY_SCHEDULER``) cannot be used: unreachable, its workers run other versions, or a worker died
    under a task. ``address`` is the scheduler's; ``hint`` says what to do."""

    def __init__(self, address: str, reason: str, hint: str = ""):
        self.address = address
        self.reason = reason
        self.hint = hint or (
            "Check that the scheduler runs (`dask scheduler`) and that this machine can reach it, or run without "
            "it: `--scheduler pool` (the local process pool)."
        )
        super().__init__(f"Dask scheduler {address}: {reason}")
