"""Reader registry keyed by extension, and reading a whole scan folder."""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from engine.core.errors import Cancelled, InvalidScanError, ScanReadError, UnsupportedFormatError
from engine.core.scan import Scan

if TYPE_CHECKING:
    from engine.core.progress import Progress
    from engine.io.scan_source import ScanSet

log = logging.getLogger(__name__)

#: A reader takes the file path and the scan name to use (the path relative to the scan folder) and
#: returns one or more scans. It raises ScanReadError for anything it cannot read.
ReaderFn = Callable[[Path, str], list[Scan]]

_READERS: dict[str, ReaderFn] = {}


def register_reader(*extensions: str) -> Callable[[ReaderFn], ReaderFn]:
    """Decorator registering a reader for the given extensions (lower case, with the dot)."""

    def deco(fn: ReaderFn) -> ReaderFn:
        for ext in extensions:
            _READERS[ext.lower()] = fn
        return fn

    return deco


def _ensure_builtin_readers() -> None:
    # Importing the modules registers their readers.
    from engine.io import e57, las, pcd, ply, ptx, xyz  # noqa: F401


def registered_extensions() -> list[str]:
    _ensure_builtin_readers()
    return sorted(_READERS)


@contextmanager
def _as_read_error(path: Path) -> Iterator[None]:
    """A parser failing on ``path`` (corrupt input, a huge bogus count) as a ``ScanReadError`` naming it."""
    try:
        yield
    except (ScanReadError, Cancelled):
        raise
    except MemoryError:
        raise ScanReadError(path, "not enough memory to read the file (header counts may be corrupt)") from None
    except Exception as exc:  # a third-party parser failing on corrupt input
        raise ScanReadError(path, f"{type(exc).__name__}: {exc}") from exc


def _is_broken_link(path: Path) -> bool:
    return path.is_symlink() and not path.exists()


def _check_is_file(path: Path) -> None:
    """``ScanReadError`` unless ``path`` is a file (a link whose target is gone: "broken link")."""
    if path.is_file():
        return
    if _is_broken_link(path):
        raise ScanReadError(path, f"broken link (its target {os.readlink(path)} does not exist)")
    raise ScanReadError(path, "file does not exist")


def read_scan_file(path: str | Path, name: str | None = None) -> list[Scan]:
    """Read every scan in one file.

    Raises ``UnsupportedFormatError`` for an unknown extension and ``ScanReadError`` for a file that
    cannot be read. Points with NaN/inf coordinates are dropped and counted in
    ``scan.metadata['dropped_invalid_points']``; a file with no valid point raises ``ScanReadError``.
    """
    _ensure_builtin_readers()
    path = Path(path)
    ext = path.suffix.lower()
    reader = _READERS.get(ext)
    if reader is None:
        raise UnsupportedFormatError(path, f"no reader for extension {ext!r}")
    _check_is_file(path)
    with _as_read_error(path):
        scans = reader(path, name if name is not None else path.name)
    if not scans:
        raise ScanReadError(path, "file contains no scan")
    for s in scans:
        if s.num_points == 0:
            raise ScanReadError(path, f"scan {s.name!r} has no valid points")
    return scans


@dataclass
class FolderReadResult:
    """What reading a folder gave: the scans, the files skipped as unsupported, and the read errors."""

    folder: Path
    #: the scans read (empty when they went into a ``ScanSet``)
    scans: list[Scan] = field(default_factory=list)
    #: the names of the scans read, in order (also when they went into a ``ScanSet``)
    names: list[str] = field(default_factory=list)
    skipped: list[Path] = field(default_factory=list)
    errors: list[ScanReadError] = field(default_factory=list)


# Files that commonly sit next to scans and are never scans themselves.
_IGNORED_SUFFIXES = {".txt.info", ".json", ".yaml", ".yml", ".md", ".log", ".conf", ".sha256", ".db", ".png"}


def iter_scan_file(path: str | Path, name: str | None = None, index: int | None = None,
                   progress: Progress | None = None) -> Iterator[Scan]:
    """The scans of one file, as :func:`read_scan_file` reads and checks them, one at a time where the format
    allows it (an E57 or PTX file's scans are read one by one), else all read at once. ``index``: only the scan
    at that position in the file. ``progress``: a PTX or E57 file's read reports how far it is and can be
    cancelled between its blocks (PTX) or chunks of point records (E57)."""
    path = Path(path)
    if path.suffix.lower() not in (".e57", ".ptx"):
        for s in read_scan_file(path, name):
            if index is None or s.index_in_file == index:
                yield s
        return
    _check_is_file(path)
    from engine.io.e57 import iter_e57
    from engine.io.ptx import iter_ptx

    label = name if name is not None else path.name
    scans = (iter_e57(path, label, index, progress) if path.suffix.lower() == ".e57" else
             iter_ptx(path, label, index, progress))
    found = 0
    while True:
        with _as_read_error(path):
            scan = next(scans, None)
        if scan is None:
            break
        found += 1
        yield scan
    if not found:
        raise ScanReadError(path, "none of the scans has valid points")


def _checked(scans: Iterator[Scan], progress: Progress | None) -> Iterator[Scan]:
    for s in scans:
        yield s
        if progress is not None:
            progress.check()


def _list_error(result: FolderReadResult, err: ScanReadError) -> None:
    log.error("%s -- continuing without it", err)
    result.errors.append(err)


def _registrable(scans: Iterable[Scan], path: Path, rel: str, result: FolderReadResult,
                 strict: bool) -> Iterator[Scan]:
    """The scans of the file ``path`` (read as ``rel``) that :meth:`Scan.check_geometry` passes. Each other
    one is left out and listed in ``result.errors`` under its file (its ``InvalidScanError`` raised when
    ``strict``)."""
    for s in scans:
        try:
            s.check_geometry()
        except InvalidScanError as exc:
            if strict:
                raise
            err = ScanReadError(path, exc.reason if s.name == rel else f"scan {s.name!r}: {exc.reason}")
            err.hint = exc.hint
            err.__cause__ = exc
            _list_error(result, err)
            continue
        yield s


def _is_ignorable(path: Path) -> bool:
    name = path.name.lower()
    return (
        name.startswith(".")
        or path.suffix.lower() in _IGNORED_SUFFIXES
        or name.endswith(".info.txt")
        or name in {"readme", "license", "sha256sums", "manifest.tsv"}
    )


# generic text extensions that also hold non-scan files (.xyz/.pts are always treated as scans)
_TEXT_EXTENSIONS = {".txt", ".csv"}


def list_scan_files(folder: str | Path, recursive: bool = False,
                    exclude: Sequence[str | Path] = ()) -> tuple[list[Path], list[Path]]:
    """Files in ``folder`` with a registered reader, and the other (unsupported) files, both sorted. Files
    inside a folder of ``exclude`` (a results folder written into the scan folder) are not listed.

    A ``.txt``/``.csv`` file is taken as a scan when :func:`engine.io.xyz.looks_like_point_text` says it is
    meant as one (the reader then reads it or says what is wrong with it); other text files are unsupported.
    A broken link is listed like the file it names would be (reading it says "broken link")."""
    _ensure_builtin_readers()
    from engine.io.xyz import looks_like_point_text

    folder = Path(folder)
    it = folder.rglob("*") if recursive else folder.iterdir()
    skip = [Path(x).resolve() for x in exclude]
    supported, unsupported = [], []
    for p in sorted(it):
        if not (p.is_file() or _is_broken_link(p)) or _is_ignorable(p):
            continue
        if skip and any(p.resolve().is_relative_to(x) for x in skip):
            continue
        ext = p.suffix.lower()
        if ext in _READERS and (ext not in _TEXT_EXTENSIONS or looks_like_point_text(p)):
            supported.append(p)
        else:
            unsupported.append(p)
    return supported, unsupported


def read_folder(folder: str | Path, recursive: bool = False, strict: bool = False,
                into: ScanSet | None = None, progress: Progress | None = None,
                exclude: Sequence[str | Path] = ()) -> FolderReadResult:
    """Read every scan file in a folder.

    Unsupported files are listed in ``skipped`` (with a warning). Unreadable files are collected in
    ``errors`` and the other scans still load, unless ``strict`` is set, in which case the first
    error is raised. So are scans that no registration can place (:meth:`engine.core.scan.Scan.check_geometry`:
    too few points, all at one place or on one line): each is listed under its file in ``errors`` (with
    ``strict``, its ``InvalidScanError`` is raised) and the file's other scans load. Scan names are paths
    relative to ``folder``.

    ``into``: the scans go into this :class:`engine.io.scan_source.ScanSet` one file at a time (checked,
    described, and held or released within its memory budget) instead of into ``scans``. ``progress``:
    one step per file, checked for cancellation before each (``Cancelled``: nothing is returned).
    ``exclude``: folders whose files are not scans (see :func:`list_scan_files`).
    """
    folder = Path(folder)
    if not folder.is_dir():
        err = ScanReadError(folder, "no such folder" if not folder.exists() else "a file, not a folder")
        err.hint = "Give the folder that holds the scan files."
        raise err
    supported, unsupported = list_scan_files(folder, recursive, exclude)
    result = FolderReadResult(folder=folder, skipped=unsupported)
    first = 0 if into is None else len(into.handles)
    for p in unsupported:
        if p.suffix.lower() in _TEXT_EXTENSIONS:
            log.info("skipping %s: a text file that holds no point list", p)
        else:
            log.warning("skipping %s: no reader for %r files", p, p.suffix or p.name)
    if progress is not None:
        progress.start("reading scans", len(supported))
    for p in supported:
        if progress is not None:
            progress.check()
        rel = p.relative_to(folder).as_posix()
        try:
            if into is None:
                result.scans.extend(_registrable(read_scan_file(p, rel), p, rel, result, strict))
            else:  # one scan at a time (an E57 file's scans too), a cancel checked between them
                scans = _registrable(iter_scan_file(p, rel, progress=progress), p, rel, result, strict)
                into.add_file(_checked(scans, progress), rel)
        except ScanReadError as exc:
            if strict:
                raise
            _list_error(result, exc)
        if progress is not None:
            progress.advance()
    if progress is not None:
        progress.finish()
    result.names = [s.name for s in result.scans] if into is None else [h.name for h in into.handles[first:]]
    return result

