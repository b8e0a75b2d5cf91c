"""Leica PTX reader and writer: gridded terrestrial laser setups, one or many per file.

Each setup is a header of ten lines and then ``columns x rows`` point lines, column after column::

    columns
    rows
    st1 st2 st3          scanner registered position
    sx1 sx2 sx3          scanner registered axis X
    sy1 sy2 sy3          scanner registered axis Y
    sz1 sz2 sz3          scanner registered axis Z
    r11 r12 r13 0        transformation matrix (row-vector convention:
    r21 r22 r23 0          [x y z 1] @ M is the transformed point,
    r31 r32 r33 0          so world_from_scan = M^T)
    tr1 tr2 tr3 1
    x y z intensity [r g b]

A ``0 0 0`` point is a missing return: it is dropped, and the grid index of every other point is kept
(``Scan.grid``, row and column). Intensity is kept as read (usually 0..1); RGB ``0 0 0`` means no colour.

Two conventions are in use for the points, and a file does not say which it follows:

* **scanner frame** (Leica Cyclone, CloudCompare, LAStools ``-iptx_transform``): the points are in the
  scanner's own frame and the matrix moves them into the registered frame. The sensor is at the origin;
  ``world_from_scan_prior`` is the matrix (when it is not the identity).
* **registered frame** (exports that transform the points, e.g. PhoXi): the points are already in the
  registered frame, the matrix is the identity or was applied already, and the scanner sits at the
  header's position with the header's axes. The sensor origin is that position; the prior is the identity.

The reader tells them apart from the points: a scanner measures each column as a fan of rays at one
azimuth about its vertical axis, so, seen from the right origin and axes, the points of a column share one
azimuth (up to the half-turn where a column crosses the zenith). The convention whose columns are the
tighter fans wins (``metadata['ptx_points']`` says which and by how much); when the header's position
and axes are the identity there is nothing to decide.

Files are read in blocks of :data:`BLOCK_BYTES`, so memory beyond the scan's own arrays does not grow with
the file; big files log their progress. Bad input raises :class:`ScanReadError` naming the file and the
line: a short or non-numeric header, counts that are not positive integers, a truncated file, a row with
the wrong number of values or a non-numeric one, NaN or infinite values.
"""

from __future__ import annotations

import logging
import math
import os
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np

from engine.core.errors import ExportError, ScanReadError
from engine.core.scan import Scan
from engine.io._common import PROGRESS_BYTES, atomic_write, build_scan, scan_reader
from engine.io.registry import register_reader

if TYPE_CHECKING:
    from engine.core.progress import Progress

log = logging.getLogger(__name__)

#: bytes parsed at a time
BLOCK_BYTES = 16 << 20
#: a setup larger than this many grid cells is refused as a corrupt header (a 50 M point scan is 5e7)
MAX_CELLS = 2_000_000_000
#: the shortest point line ("0 0 0 0" and its newline)
MIN_LINE_BYTES = 8
#: the winning convention's columns must be this many times tighter fans than the other's
FAN_MARGIN = 4.0


@dataclass
class PtxHeader:
    """One setup's header (the registered scanner pose and the transformation matrix, both 4x4, column
    convention)."""

    columns: int
    rows: int
    scanner_pose: np.ndarray  # registered position and axes: [sx sy sz | st]
    world_from_scan: np.ndarray  # the transformation matrix, transposed into column convention
    line: int  # 1-based line of the header's first line


class _Reader:
    """Lines of a PTX file with their numbers, in blocks."""

    def __init__(self, f: IO[bytes], path: Path, size: int, progress: Progress | None = None):
        self.f, self.path, self.size = f, path, size
        self.progress = progress
        self.buf = b""
        self.line = 0  # lines consumed so far
        self.eof = False
        self._logged = 0
        self._shown = 0

    def _fill(self) -> bool:
        if self.eof:
            return False
        data = self.f.read(BLOCK_BYTES)
        if not data:
            self.eof = True
            if self.buf and not self.buf.endswith(b"\n"):
                self.buf += b"\n"  # a last line without its newline
            return False
        self.buf += data
        done = self.f.tell()
        if self.size >= PROGRESS_BYTES and done * 10 // self.size > self._logged:
            self._logged = int(done * 10 // self.size)
            log.info("reading %s: %d %%", self.path.name, 100 * done // self.size)
        if self.progress is not None:  # the bar's text for big files; a cancel stops the read at the next block
            self.progress.check()
            if self.size >= PROGRESS_BYTES and 100 * done // self.size > self._shown:
                self._shown = int(100 * done // self.size)
                self.progress.message(f"{self.path.name}: {self._shown} %")
        return True

    def next_nonblank(self) -> bytes | None:
        """The next line that is not blank (stripped), or None at the end of the file."""
        while True:
            i = self.buf.find(b"\n")
            while i < 0 and self._fill():
                i = self.buf.find(b"\n")
            if i < 0:
                if self.buf.strip():
                    self.line += 1
                    out, self.buf = self.buf, b""
                    return out.strip()
                return None
            out, self.buf = self.buf[:i], self.buf[i + 1:]
            self.line += 1
            if out.strip():
                return out.strip()

    def lines(self, count: int) -> Iterator[tuple[bytes, int, int]]:
        """``count`` lines in blocks: (text, number of lines, 1-based number of its first line)."""
        left = count
        while left > 0:
            nl = np.flatnonzero(np.frombuffer(self.buf, dtype=np.uint8) == 10)
            while len(nl) < min(left, 1) and self._fill():
                nl = np.flatnonzero(np.frombuffer(self.buf, dtype=np.uint8) == 10)
            if len(nl) == 0:
                raise ScanReadError(self.path, f"truncated: the file ends at line {self.line}, "
                                                f"{left:,} point lines short of the header's count")
            k = min(left, len(nl))
            end = int(nl[k - 1]) + 1
            block, self.buf = self.buf[:end], self.buf[end:]
            first = self.line + 1
            self.line += k
            left -= k
            yield block, k, first
            if left and len(self.buf) < BLOCK_BYTES // 2:
                self._fill()


def _numbers(r: _Reader, count: int, what: str, line: bytes | None = None) -> np.ndarray:
    if line is None:
        line = r.next_nonblank()
    if line is None:
        raise ScanReadError(r.path, f"header ends at line {r.line}: {what} missing")
    try:
        vals = np.array([float(t) for t in line.split()], dtype=np.float64)
    except ValueError:
        raise ScanReadError(r.path, f"line {r.line}: {what} is not numeric: {line[:60]!r}") from None
    if len(vals) != count:
        raise ScanReadError(r.path, f"line {r.line}: {what} has {len(vals)} values, expected {count}")
    if not np.isfinite(vals).all():
        raise ScanReadError(r.path, f"line {r.line}: {what} is not finite: {line[:60]!r}")
    return vals


def _count(r: _Reader, what: str, line: bytes | None = None) -> int:
    v = _numbers(r, 1, what, line)[0]
    if v != math.floor(v) or v < 1 or v > MAX_CELLS:
        raise ScanReadError(r.path, f"line {r.line}: {what} {v:g} is not a positive whole number of points")
    return int(v)


def _header(r: _Reader) -> PtxHeader | None:
    first = r.next_nonblank()
    if first is None:
        return None
    start = r.line
    cols = _count(r, "number of columns", first)
    rows = _count(r, "number of rows")
    if cols * rows > MAX_CELLS:
        raise ScanReadError(r.path, f"line {start}: {cols:,} x {rows:,} points is more than any scanner measures")
    st = _numbers(r, 3, "scanner position")
    axes = [_numbers(r, 3, f"scanner axis {a}") for a in "XYZ"]
    M = np.stack([_numbers(r, 4, f"transformation matrix row {i + 1}") for i in range(4)])
    S = np.eye(4)
    S[:3, :3] = np.stack(axes, axis=1)
    S[:3, 3] = st
    T = M.T.copy()
    for what, R, at in (("scanner axes are", S[:3, :3], start + 3),
                        ("transformation matrix's rotation is", T[:3, :3], start + 6)):
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise ScanReadError(r.path, f"lines {at}-{at + 2}: the {what} not a rotation (orthonormal, "
                                        "right-handed)")
    if not np.allclose(M[:, 3], [0, 0, 0, 1], atol=1e-9):
        raise ScanReadError(r.path, f"line {start + 6}: the transformation matrix's last column is "
                                    f"{M[:, 3].tolist()}, expected 0 0 0 1")
    return PtxHeader(cols, rows, S, T, start)


def _bad_line(block: bytes, first: int, ncol: int) -> tuple[int, str]:
    """The first line of ``block`` that is not ``ncol`` finite numbers, and what is wrong with it."""
    for i, line in enumerate(block.split(b"\n")):
        toks = line.split()
        try:
            vals = [float(t) for t in toks]
        except ValueError:
            return first + i, f"not numeric: {line[:60]!r}"
        if len(vals) != ncol:
            return first + i, f"{len(vals)} values, expected {ncol} (as on the setup's first point line)"
        if not all(math.isfinite(v) for v in vals):
            return first + i, f"NaN or infinite value: {line[:60]!r}"
    return first, "unreadable block"


def _parse(block: bytes, lines: int, first: int, ncol: int, path: Path) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            vals = np.fromstring(block, dtype=np.float64, sep=" ")  # noqa: NPY201 (text mode is supported)
        except (ValueError, DeprecationWarning):
            vals = None
    if vals is None or vals.size != lines * ncol or not np.isfinite(vals).all():
        at, why = _bad_line(block, first, ncol)
        raise ScanReadError(path, f"line {at}: {why}")
    return vals.reshape(lines, ncol)


def _sampled_columns(points: np.ndarray, grid: np.ndarray, columns: int, origin: np.ndarray, axes: np.ndarray,
                     samples: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Up to ``samples`` evenly spread columns of at least 5 points: each column's points in the scanner
    coordinates of ``origin`` and ``axes``, with their row indices."""
    q = (points - origin) @ axes
    for c in np.unique(np.linspace(0, columns - 1, min(samples, columns)).astype(np.int64)):
        sel = grid[:, 1] == c
        if sel.sum() >= 5:
            yield q[sel], grid[sel, 0]


def _column_fan_spread(points: np.ndarray, grid: np.ndarray, columns: int, origin: np.ndarray,
                       axes: np.ndarray, samples: int = 200) -> float:
    """How far the points of a column are from one azimuth about ``axes``' Z through ``origin``: the median
    over some columns of the axial circular variance (``1 - |mean exp(2i az)|``, 0 for a perfect fan)."""
    out = []
    for qc, _ in _sampled_columns(points, grid, columns, origin, axes, samples):
        keep = np.hypot(qc[:, 0], qc[:, 1]) > 1e-6 * (np.linalg.norm(qc, axis=1).max() + 1e-12)
        if keep.sum() < 5:
            continue
        az = np.arctan2(qc[keep, 1], qc[keep, 0])
        out.append(1.0 - abs(np.exp(2j * az).mean()))
    return float(np.median(out)) if out else float("nan")


def _row_elevation_spread(points: np.ndarray, grid: np.ndarray, columns: int, origin: np.ndarray,
                          axes: np.ndarray, samples: int = 200) -> float:
    """How far the elevations of a column's points, seen from ``origin``, are from a straight line in the row
    index (a scanner steps its vertical angle evenly): the median over some columns of the RMS residual of
    that line (radians). It tells a shift along the scanner's vertical axis, which leaves azimuths alone."""
    out = []
    for qc, row_index in _sampled_columns(points, grid, columns, origin, axes, samples):
        rows = row_index.astype(np.float64)
        el = np.arctan2(qc[:, 2], np.hypot(qc[:, 0], qc[:, 1]))
        A = np.stack([np.ones_like(rows), rows], axis=1)
        coef, *_ = np.linalg.lstsq(A, el, rcond=None)
        out.append(float(np.sqrt(np.mean((A @ coef - el) ** 2))))
    return float(np.median(out)) if out else float("nan")


def _decide_convention(h: PtxHeader, points: np.ndarray, grid: np.ndarray) -> dict[str, Any]:
    """Which frame the points are in (see the module docstring), with the evidence."""
    S = h.scanner_pose
    if np.allclose(S, np.eye(4), atol=1e-9) or len(points) < 20:
        return {"ptx_points": "scanner frame", "ptx_points_why": "the header's scanner pose is the identity"
                if len(points) >= 20 else "too few points to tell; assumed"}
    local = _column_fan_spread(points, grid, h.columns, np.zeros(3), np.eye(3))
    registered = _column_fan_spread(points, grid, h.columns, S[:3, 3], S[:3, :3])
    why = f"column fan spread {local:.3g} from the origin, {registered:.3g} from the header's scanner pose"
    if np.isfinite(registered) and registered * FAN_MARGIN < local:
        return {"ptx_points": "registered frame", "ptx_points_why": why}
    if not (np.isfinite(local) and local * FAN_MARGIN < registered):  # the fans cannot tell: the rows can
        el_local = _row_elevation_spread(points, grid, h.columns, np.zeros(3), np.eye(3))
        el_reg = _row_elevation_spread(points, grid, h.columns, S[:3, 3], S[:3, :3])
        why += f"; row elevation spread {el_local:.3g} from the origin, {el_reg:.3g} from the header's pose"
        if np.isfinite(el_reg) and el_reg * FAN_MARGIN < el_local:
            return {"ptx_points": "registered frame", "ptx_points_why": why}
        if np.isfinite(el_local) and el_local * FAN_MARGIN < el_reg:
            return {"ptx_points": "scanner frame", "ptx_points_why": why}
        log.warning("PTX setup at line %d: cannot tell which frame the points are in (%s); assuming the "
                    "scanner's", h.line, why)
        why += "; no clear winner, scanner frame assumed"
    return {"ptx_points": "scanner frame", "ptx_points_why": why}


def _check_fits(r: _Reader, h: PtxHeader) -> None:
    """A header whose count cannot fit in the rest of the file fails before anything is allocated."""
    left = r.size - (r.f.tell() - len(r.buf))
    n = h.columns * h.rows
    if n * MIN_LINE_BYTES > left:
        raise ScanReadError(r.path, f"truncated: the header at line {h.line} counts {h.columns:,} x {h.rows:,} "
                                    f"= {n:,} points, more than the {left:,} bytes left can hold")


def _read_setup(r: _Reader, h: PtxHeader, name: str, index: int) -> Scan:
    _check_fits(r, h)
    n = h.columns * h.rows
    pts = np.empty((n, 3), dtype=np.float64)
    inten: np.ndarray | None = None
    rgb: np.ndarray | None = None
    ncol = 0
    k = 0
    for block, lines, first in r.lines(n):
        if ncol == 0:
            toks = block[: block.find(b"\n")].split()
            ncol = len(toks)
            if ncol not in (4, 7):
                raise ScanReadError(r.path, f"line {first}: {ncol} values on the setup's first point line, expected "
                                            "4 (x y z intensity) or 7 (x y z intensity r g b)")
            inten = np.empty(n, dtype=np.float32)
            if ncol == 7:
                rgb = np.empty((n, 3), dtype=np.float64)
        vals = _parse(block, lines, first, ncol, r.path)
        pts[k:k + lines] = vals[:, :3]
        assert inten is not None
        inten[k:k + lines] = vals[:, 3]
        if rgb is not None:
            rgb[k:k + lines] = vals[:, 4:7]
        k += lines
    idx = np.arange(n, dtype=np.int64)
    grid = np.stack([idx % h.rows, idx // h.rows], axis=1).astype(np.int32)  # column after column
    valid = np.any(pts != 0.0, axis=1)
    missing = int(n - valid.sum())
    pts, grid = pts[valid], grid[valid]
    inten = None if inten is None else inten[valid]
    colors = None
    if rgb is not None:
        rgb = rgb[valid]
        if rgb.size and float(rgb.max()) <= 1.0 and not np.all(rgb == np.round(rgb)):
            rgb = rgb * 255.0
        colors = np.clip(np.round(rgb), 0, 255).astype(np.uint8)
        if not colors.any():
            colors = None  # every point "no colour"
    conv = _decide_convention(h, pts, grid)
    S, T = h.scanner_pose, h.world_from_scan
    identity = np.allclose(T, np.eye(4), atol=1e-12)
    if conv["ptx_points"] == "scanner frame":
        origin = np.zeros(3)
        prior = None if identity else T
    else:
        origin = S[:3, 3].copy()
        prior = np.eye(4)
    md: dict[str, Any] = {
        "format": "ptx", "grid_shape": [h.rows, h.columns], "missing_returns": missing,
        "sensor_origin": origin.tolist(), "header_line": h.line,
        "ptx_scanner_pose": S.tolist(), "ptx_transform": T.tolist(), **conv,
    }
    label = name if index == 0 else f"{name}#{index}"
    scan = build_scan(r.path, label, pts, colors=colors, intensity=inten, world_from_scan_prior=prior,
                      index_in_file=index, metadata=md, grid=grid)
    log.info("%s: %d x %d grid, %d points (%d missing returns), points in the %s", label, h.rows, h.columns,
             scan.num_points, missing, conv["ptx_points"])
    return scan


def iter_ptx(path: str | Path, name: str, index: int | None = None,
             progress: Progress | None = None) -> Iterator[Scan]:
    """The setups of a PTX file one at a time (``index``: only that one; the others are parsed past).
    ``progress``: told how far into a big file the read is (its message), and checked for a cancel at
    every block."""
    path = Path(path)
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        r = _Reader(f, path, size, progress)
        i = 0
        while True:
            h = _header(r)
            if h is None:
                break
            if index is not None and i != index:
                _check_fits(r, h)
                for _ in r.lines(h.columns * h.rows):
                    pass
            else:
                yield _read_setup(r, h, name, i)
                if index is not None:
                    return
            i += 1
        if i == 0:
            raise ScanReadError(path, "empty file: no PTX header")


@register_reader(".ptx")
@scan_reader
def read_ptx(path: Path, name: str) -> list[Scan]:
    """Every setup of a PTX file (see the module docstring)."""
    return list(iter_ptx(path, name))


@dataclass
class PtxSetup:
    """One setup to write: the grid of points (``(rows, columns, 3)``, NaN or 0 for missing returns) in the
    frame the file is to hold them in, intensity ``(rows, columns)``, optional colours, the registered
    scanner pose (header lines 3-6) and ``world_from_scan`` (written as the transformation matrix)."""

    points: np.ndarray
    intensity: np.ndarray | None = None
    colors: np.ndarray | None = None
    scanner_pose: np.ndarray | None = None
    world_from_scan: np.ndarray | None = None


def _header_text(s: PtxSetup, rows: int, cols: int) -> str:
    S = np.eye(4) if s.scanner_pose is None else np.asarray(s.scanner_pose, dtype=np.float64)
    T = np.eye(4) if s.world_from_scan is None else np.asarray(s.world_from_scan, dtype=np.float64)
    lines = [str(cols), str(rows), " ".join(f"{v:.10g}" for v in S[:3, 3])]
    lines += [" ".join(f"{v:.10g}" for v in S[:3, j]) for j in range(3)]
    lines += [" ".join(f"{v:.10g}" for v in row) for row in T.T]
    return "\n".join(lines) + "\n"


#: rows of text formatted at once by write_ptx (bounds its memory to some 100 MB)
_WRITE_BLOCK_ROWS = 1 << 19


def write_ptx(path: str | Path, setups: Sequence[PtxSetup], decimals: int = 5) -> Path:
    """Write ``setups`` to one PTX file (atomically), column after column, missing returns as ``0 0 0``."""
    path = Path(path)
    if not setups:
        raise ExportError(path, "no setup to write")

    with atomic_write(path) as tmp, open(tmp, "wb") as f:
        for s in setups:
            P = np.asarray(s.points, dtype=np.float64)
            if P.ndim != 3 or P.shape[2] != 3:
                raise ExportError(path, f"grid points have shape {P.shape}, expected (rows, columns, 3)")
            rows, cols = P.shape[:2]
            f.write(_header_text(s, rows, cols).encode())
            inten = np.full((rows, cols), 0.5) if s.intensity is None else np.asarray(s.intensity, np.float64)
            C = None if s.colors is None else np.asarray(s.colors, dtype=np.float64)
            fmt = " ".join([f"%.{decimals}f"] * 3 + ["%.4f"] + ([] if C is None else ["%d"] * 3)) + "\n"
            step = max(1, _WRITE_BLOCK_ROWS // max(rows, 1))
            for c0 in range(0, cols, step):  # column after column, a block of columns at a time
                c1 = min(cols, c0 + step)
                table = [np.nan_to_num(P[:, c0:c1], nan=0.0).transpose(1, 0, 2).reshape(-1, 3),
                         inten[:, c0:c1].T.reshape(-1, 1)]
                if C is not None:
                    table.append(np.rint(C[:, c0:c1]).transpose(1, 0, 2).reshape(-1, 3))
                block = np.hstack(table)
                # one %-format of the whole block: the same text as numpy.savetxt, about 3x faster
                f.write(((fmt * len(block)) % tuple(block.ravel().tolist())).encode())
    return path


__all__ = ["PtxHeader", "PtxSetup", "iter_ptx", "read_ptx", "write_ptx"]
