"""Scans too large to hold together: read, measured and released one at a time, re-read when needed.

A terrestrial survey is often tens of scans of tens of millions of points each: more than a workstation's
memory as float64 coordinates. The pipeline only needs the full points twice, to choose the working
resolution and to make each scan's working copy, and an export needs them once more. So a folder is read
into :class:`ScanHandle` objects, one scan at a time:

* every scan is checked (finite coordinates), fingerprinted and measured for the resolution survey
  (:class:`engine.matching.resolution.ResolutionSurvey`) and the units check while its points are in memory;
* scans are held in full while the held ones stay within a memory budget; past it a scan keeps only a
  preview (a fixed random subset of up to 2 million points with its colours and intensities, for display
  and picking; a smaller scan is its own preview) and its points are read again from the file when the
  pipeline prepares or exports it. The previews come on top of the budget (about 62 MB per released scan);
* a re-read scan must have the point count and fingerprint it was read with (``ScanReadError`` otherwise:
  the file changed since the folder was opened).

Held or released, the pipeline computes the same results: the survey draws from the same random stream in
the same order as :func:`engine.matching.resolution.choose_resolution` on all scans at once.

A project keeps each scan's description (:meth:`ScanHandle.describe`) and the survey's state, and the work
folder keeps the working copies and the previews (:class:`PreviewStore`). So a reopened project knows its
scans without reading them (:meth:`ScanHandle.described`); a scan is read when its points are needed and the
work folder lacks them.

The budget: ``WEDNESDAY_SCAN_MEMORY`` (bytes, with an optional K/M/G/T suffix, e.g. ``8G``) when set, else
30 % of the machine's physical memory.
"""

from __future__ import annotations

import copy
import logging
import os
import re
import zlib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from engine.core.errors import ConfigError, ScanReadError
from engine.core.fileio import atomic_open
from engine.core.scan import Scan
from engine.matching.resolution import ResolutionSurvey, robust_extent

log = logging.getLogger(__name__)

#: points kept of a released scan for display and picking
PREVIEW_POINTS = 2_000_000
ENV_BUDGET = "WEDNESDAY_SCAN_MEMORY"
_SUFFIX = {"": 1, "K": 1024, "M": 1024**2, "G": 1024**3, "T": 1024**4}


def parse_bytes(text: str) -> int:
    """``"8G"`` -> 8 GiB; a plain number is bytes. ``ConfigError`` for anything else."""
    m = re.fullmatch(r"\s*([0-9]+(?:\.[0-9]*)?)\s*([KMGT]?)i?B?\s*", str(text), flags=re.IGNORECASE)
    if not m:
        raise ConfigError(f"memory size {text!r}: expected bytes with an optional K, M, G or T suffix, e.g. 8G")
    return int(float(m.group(1)) * _SUFFIX[m.group(2).upper()])


def default_budget() -> int:
    """Bytes of full-resolution scans held in memory: ``WEDNESDAY_SCAN_MEMORY``, else 30 % of the RAM."""
    env = os.environ.get(ENV_BUDGET)
    if env:
        return parse_bytes(env)
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        total = 8 * 1024**3
    return int(0.3 * total)


def scan_bytes(scan: Scan) -> int:
    """Memory of a scan's per-point arrays."""
    return sum(int(a.nbytes) for a in (scan.points, scan.normals, scan.colors, scan.intensity) if a is not None)


def preview_of(scan: Scan, max_points: int = PREVIEW_POINTS) -> Scan:
    """A fixed random subset of ``scan`` (seeded by its name: the same every time) with its attributes."""
    n = scan.num_points
    if n <= max_points:
        return scan
    rng = np.random.default_rng(zlib.crc32(scan.name.encode()))
    idx = np.sort(rng.choice(n, size=max_points, replace=False))

    def sub(a: np.ndarray | None) -> np.ndarray | None:
        return None if a is None else np.ascontiguousarray(a[idx])

    return Scan(scan.name, scan.source_path, scan.points[idx], sub(scan.normals), sub(scan.colors),
                sub(scan.intensity), scan.world_from_scan_prior, scan.index_in_file,
                {**scan.metadata, "preview_of": n})


def attribute_digest(scan: Scan) -> str:
    """A content hash of a scan's colours and intensities ("" when it has neither)."""
    if scan.colors is None and scan.intensity is None:
        return ""
    import hashlib

    h = hashlib.sha256()
    for tag, a in ((b"c", scan.colors), (b"i", scan.intensity)):
        if a is not None:
            h.update(tag)
            h.update(np.ascontiguousarray(a).data)
    return h.hexdigest()[:16]


@dataclass
class ScanHandle:
    """One scan: what the pipeline knows of it, and its points while they are held."""

    name: str
    source_path: Path
    #: the name the file was read under (``read_scan_file(source_path, file_name)``)
    file_name: str
    index_in_file: int
    num_points: int
    fingerprint: str
    prior: np.ndarray | None
    metadata: dict[str, Any]
    #: robust extent (None for a scan of 10 points or fewer): the units check
    extent: float | None
    #: exact box of the scan-local points (export offsets), and which attributes the scan has
    bounds: tuple[np.ndarray, np.ndarray] | None = None
    has_colors: bool = False
    has_intensity: bool = False
    #: digest of the colours and intensities ("" for none): with the fingerprint, it names the preview
    attributes: str = ""
    #: the full scan while held (None: released, :meth:`load` reads it again)
    scan: Scan | None = None
    #: a subset for display when released (None while held)
    preview: Scan | None = None

    @classmethod
    def of(cls, scan: Scan, file_name: str | None = None, hold: bool = True,
           preview_points: int = PREVIEW_POINTS) -> ScanHandle:
        """Check and describe ``scan`` (``InvalidScanError`` for NaN/inf coordinates); keep its points if
        ``hold``, else only a preview of ``preview_points`` (none for 0)."""
        from engine.matching.cache import scan_fingerprint

        scan.check_finite()
        return cls(
            name=scan.name, source_path=scan.source_path,
            file_name=file_name if file_name is not None else scan.name.split("#")[0],
            index_in_file=scan.index_in_file, num_points=scan.num_points, fingerprint=scan_fingerprint(scan),
            prior=scan.world_from_scan_prior, metadata=dict(scan.metadata),
            extent=robust_extent(scan.points) if scan.num_points > 10 else None,
            bounds=(scan.points.min(axis=0), scan.points.max(axis=0)) if scan.num_points else None,
            has_colors=scan.colors is not None, has_intensity=scan.intensity is not None,
            attributes=attribute_digest(scan),
            scan=scan if hold else None,
            preview=None if hold or preview_points <= 0 else preview_of(scan, preview_points),
        )

    def describe(self) -> dict[str, Any]:
        """What is known of the scan beyond its file, JSON-safe: with it (:meth:`described`) a project's scan
        is known again without reading its points."""
        from engine.app.serialize import encode

        return {"fingerprint": self.fingerprint, "file_name": self.file_name, "attributes": self.attributes,
                **encode({"metadata": self.metadata, "extent": self.extent,
                          "bounds": None if self.bounds is None else [self.bounds[0], self.bounds[1]],
                          "has_colors": self.has_colors, "has_intensity": self.has_intensity})}

    @classmethod
    def described(cls, name: str, source_path: Path, index_in_file: int, num_points: int, prior: np.ndarray | None,
                  description: dict[str, Any]) -> ScanHandle:
        """A scan known from :meth:`describe` and its file record, its points not read (``KeyError``,
        ``TypeError`` or ``ValueError`` for a damaged description)."""
        from engine.app.serialize import decode

        if not isinstance(description, dict):
            raise TypeError(f"a description is a mapping, not {type(description).__name__}")
        d = decode(description)
        bounds = d["bounds"]
        return cls(
            name=name, source_path=Path(source_path), file_name=str(d["file_name"]), index_in_file=index_in_file,
            num_points=num_points, fingerprint=str(d["fingerprint"]), prior=prior, metadata=dict(d["metadata"]),
            extent=None if d["extent"] is None else float(d["extent"]),
            bounds=None if bounds is None else (np.asarray(bounds[0], float), np.asarray(bounds[1], float)),
            has_colors=bool(d["has_colors"]), has_intensity=bool(d["has_intensity"]),
            attributes=str(d["attributes"]),
        )

    @property
    def held(self) -> bool:
        return self.scan is not None

    @property
    def units(self) -> str:
        return str(self.metadata.get("units", "m"))

    def load(self) -> Scan:
        """The full scan: held, or read again from its file (``ScanReadError`` when the file is gone, or no
        longer holds the points it was read with)."""
        if self.scan is not None:
            return self.scan
        from engine.io import iter_scan_file
        from engine.matching.cache import scan_fingerprint

        try:
            s = next(iter(iter_scan_file(self.source_path, self.file_name, self.index_in_file)))
        except StopIteration:
            raise ScanReadError(self.source_path, f"scan {self.name!r} is no longer in the file") from None
        if s.num_points != self.num_points or scan_fingerprint(s) != self.fingerprint:
            err = ScanReadError(self.source_path, f"scan {self.name!r} changed since the folder was opened "
                                f"({s.num_points} points, {self.num_points} before)")
            err.hint = "Open the folder (or project) again."
            raise err
        return s


@dataclass
class ScanSet:
    """Scans described one at a time: the handles in order, and the resolution survey over them."""

    handles: list[ScanHandle] = field(default_factory=list)
    survey: ResolutionSurvey = field(default_factory=ResolutionSurvey)
    budget: int = 0
    held_bytes: int = 0
    #: files that could not be read, as (path, reason) (:func:`engine.api.read_scans` fills it)
    unread: list[tuple[Path, str]] = field(default_factory=list)

    @classmethod
    def start(cls, seed: int = 0, budget: int | None = None) -> ScanSet:
        return cls(survey=ResolutionSurvey(seed), budget=default_budget() if budget is None else int(budget))

    def add(self, scan: Scan, file_name: str | None = None) -> ScanHandle:
        """Describe ``scan`` and survey it; hold it while the held scans fit the budget."""
        size = scan_bytes(scan)
        hold = self.held_bytes + size <= self.budget
        h = ScanHandle.of(scan, file_name, hold=hold)
        self.survey.add(scan.points, extent=h.extent)
        if hold:
            self.held_bytes += size
        self.handles.append(h)
        return h

    def add_file(self, scans: Iterable[Scan], file_name: str) -> None:
        """Add a file's scans as they are read; a file that fails part way adds none (the error passes)."""
        before = (len(self.handles), self.held_bytes, copy.deepcopy(self.survey))
        try:
            for s in scans:
                self.add(s, file_name)
        except BaseException:
            del self.handles[before[0]:]
            self.held_bytes, self.survey = before[1], before[2]
            raise

    @property
    def released(self) -> list[str]:
        return [h.name for h in self.handles if not h.held]

    def log_summary(self, what: str) -> None:
        if self.released:
            log.info("%s: %d of %d scans held in memory (%.2f GB, budget %.2f GB); the other %d are read again "
                     "from their files when needed", what, len(self.handles) - len(self.released), len(self.handles),
                     self.held_bytes / 1e9, self.budget / 1e9, len(self.released))



class PreviewStore:
    """Previews on disk (a work folder's ``cache/previews``), so that a reopened project shows its scans
    without reading their files. One file per scan, named by its fingerprint and the digest of its colours and
    intensities: the points as float32 (what the display uses), colours and intensities. A file that is
    damaged, or does not fit its scan, is read as missing (with a warning): it is a cache."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)

    def path(self, h: ScanHandle) -> Path:
        return self.folder / f"{h.fingerprint}-{h.attributes or 'none'}-{PREVIEW_POINTS}.npz"

    def get(self, h: ScanHandle) -> Scan | None:
        path = self.path(h)
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                pts, total = z["points"], int(z["of"])
                colors = z["colors"] if "colors" in z.files else None
                inten = z["intensity"] if "intensity" in z.files else None
            m = min(h.num_points, PREVIEW_POINTS)
            if total != h.num_points or pts.shape != (m, 3) or pts.dtype != np.float32:
                raise ValueError(f"points {pts.shape} {pts.dtype} of {total}, expected ({m}, 3) float32 of "
                                 f"{h.num_points}")
            if (colors is not None) != h.has_colors or (inten is not None) != h.has_intensity:
                raise ValueError("its attributes are not the scan's")
            if colors is not None and (colors.shape != (m, 3) or colors.dtype != np.uint8):
                raise ValueError(f"colours {colors.shape} {colors.dtype}")
            if inten is not None and (inten.shape != (m,) or inten.dtype != np.float32):
                raise ValueError(f"intensities {inten.shape} {inten.dtype}")
            if not np.isfinite(pts).all():
                raise ValueError("points that are not finite")
            md = {**h.metadata, "preview_of": total} if m < total else dict(h.metadata)
            return Scan(h.name, h.source_path, pts, None, colors, inten, h.prior, h.index_in_file, md)
        except Exception as exc:  # any damage: the cache file is not used
            log.warning("scan %s: preview file %s unreadable (%s); reading the scan instead", h.name, path, exc)
            return None

    def put(self, h: ScanHandle, preview: Scan) -> None:
        """Write ``preview`` (of ``h``), best effort: a full or read-only disk only logs a warning."""
        path = self.path(h)
        arrays: dict[str, np.ndarray] = {"points": preview.points.astype(np.float32), "of": np.array(h.num_points)}
        if preview.colors is not None:
            arrays["colors"] = preview.colors
        if preview.intensity is not None:
            arrays["intensity"] = preview.intensity
        try:
            with atomic_open(path, "wb") as f:  # a concurrent reader never sees a half-written file
                np.savez(f, **arrays)  # type: ignore[arg-type]
        except OSError as exc:
            log.warning("scan %s: cannot keep its preview in %s (%s)", h.name, self.folder, exc)
