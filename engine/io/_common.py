"""Helpers shared by the scan readers and writers.

* :func:`scan_reader` wraps a reader so that anything it raises reaches the caller as a
  :class:`~engine.core.errors.ScanReadError` (third-party parsers fail on corrupt input with all kinds of
  exceptions, some of them, like the Rust panics of ``lazrs``, not even derived from ``Exception``);
* :func:`build_scan` turns the arrays a reader decoded into a :class:`~engine.core.scan.Scan`: it drops the
  points with NaN/inf coordinates (counting them in ``metadata['dropped_invalid_points']``), converts
  colours to ``uint8`` and sanitises normals and intensity;
* :func:`atomic_write` is the temp-file-and-rename pattern the writers use so that no partial file is
  ever left behind;
* small parsing helpers (byte budgets, quaternion poses, rows of numeric text checked line by line);
* :func:`warn_coarse_float`: the warning for float32 coordinates too large for their detail.
"""

from __future__ import annotations

import contextlib
import functools
import io
import logging
import os
import re
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from engine.core.errors import ExportError, InvalidTransformError, ScanReadError
from engine.core.fileio import file_mode
from engine.core.geometry import quaternion_to_rotation, rotation_to_quaternion, validate_transform
from engine.core.scan import Scan, drop_invalid_points

log = logging.getLogger(__name__)

ReaderImpl = Callable[[Path, str], list[Scan]]

#: Largest header/preamble the text-header formats (PLY, PCD) may have before the data starts.
MAX_HEADER_BYTES = 1 << 20
#: Files from this size on show how far their read is (the streaming readers: PTX, E57).
PROGRESS_BYTES = 64 << 20


def _is_foreign_panic(exc: BaseException) -> bool:
    """Whether ``exc`` is a Rust panic surfaced by a PyO3 extension (``pyo3_runtime.PanicException``)."""
    return type(exc).__name__ == "PanicException"


def scan_reader(fn: ReaderImpl) -> ReaderImpl:
    """Decorator making a reader raise only :class:`ScanReadError`.

    ``ScanReadError`` passes through unchanged; ``MemoryError`` and every other exception (including
    the ``BaseException``-derived panics of Rust extensions) are wrapped with the original as cause.
    ``KeyboardInterrupt`` and ``SystemExit`` are never swallowed.

    Parameters
    ----------
    fn:
        The reader, ``fn(path, name) -> list[Scan]``.

    Returns
    -------
    ReaderImpl
        The wrapped reader.
    """

    @functools.wraps(fn)
    def wrapper(path: Path, name: str) -> list[Scan]:
        path = Path(path)
        try:
            with np.errstate(all="ignore"):  # overflowing casts of corrupt values are handled later
                return fn(path, name)
        except ScanReadError:
            raise
        except MemoryError:
            raise ScanReadError(
                path, "not enough memory to read the file (header counts may be corrupt)"
            ) from None
        except (KeyboardInterrupt, SystemExit):
            raise
        except Exception as exc:
            log.debug("reader %s failed on %s", fn.__qualname__, path, exc_info=True)
            raise ScanReadError(
                path, f"corrupt or unsupported content ({type(exc).__name__}: {exc})"
            ) from exc
        except BaseException as exc:
            if _is_foreign_panic(exc):
                raise ScanReadError(path, f"corrupt content (decoder panic: {exc})") from exc
            raise

    return wrapper


def colors_to_uint8(colors: np.ndarray | None) -> np.ndarray | None:
    """Convert an ``(N, 3)`` colour array of any numeric type to ``uint8``.

    Floating colours with maximum <= 1 are taken as ``[0, 1]``; integer colours with maximum > 255 as
    16-bit (divided by 257); anything else is clipped to ``[0, 255]``. Non-finite values become 0.

    Parameters
    ----------
    colors:
        ``(N, 3)`` array or ``None``.

    Returns
    -------
    numpy.ndarray or None
        ``(N, 3)`` ``uint8`` array, or ``None`` when ``colors`` is ``None``.
    """
    if colors is None:
        return None
    c = np.asarray(colors)
    if c.dtype == np.uint8:
        return np.ascontiguousarray(c)
    if c.size == 0:
        return np.zeros(c.shape, dtype=np.uint8)
    if np.issubdtype(c.dtype, np.floating):
        c = np.nan_to_num(c.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        if float(c.max()) <= 1.0:
            c = c * 255.0
        return np.clip(np.rint(c), 0, 255).astype(np.uint8)
    c = c.astype(np.int64)
    if int(c.max()) > 255:
        return np.clip(np.rint(c / 257.0), 0, 255).astype(np.uint8)
    return np.clip(c, 0, 255).astype(np.uint8)


def build_scan(
    path: Path,
    name: str,
    points: np.ndarray,
    *,
    normals: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    intensity: np.ndarray | None = None,
    world_from_scan_prior: np.ndarray | None = None,
    index_in_file: int = 0,
    metadata: dict[str, Any] | None = None,
    already_dropped: int = 0,
    grid: np.ndarray | None = None,
) -> Scan:
    """Make a :class:`Scan` from decoded arrays, dropping the points with NaN/inf coordinates.

    Parameters
    ----------
    path, name:
        Source file and scan name.
    points:
        ``(N, 3)`` coordinates (any float type; converted to float64).
    normals, colors, intensity:
        Optional per-point attributes (``(N, 3)``, ``(N, 3)``, ``(N,)``). Normals with non-finite
        values after the drop are discarded (with a log message); non-finite intensities become 0.
    world_from_scan_prior:
        Optional pose stored in the file.
    index_in_file:
        Position of the scan in a multi-scan file.
    metadata:
        Reader metadata; ``'dropped_invalid_points'`` is set here.
    already_dropped:
        Points the reader already dropped for format-specific reasons (E57 invalid state), added to
        the count.
    grid:
        Optional ``(N, 2)`` (row, column) of each point in the scanner's grid, kept in step.

    Returns
    -------
    Scan
        The scan (possibly with zero points; the registry rejects those).

    Raises
    ------
    ScanReadError
        If the arrays do not have matching shapes.
    """
    md: dict[str, Any] = dict(metadata or {})
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ScanReadError(path, f"decoded points have shape {pts.shape}, expected (N, 3)")
    n = pts.shape[0]
    arrays: dict[str, np.ndarray | None] = {
        "points": pts,
        "normals": None if normals is None else np.asarray(normals, dtype=np.float64).reshape(n, 3),
        "colors": colors_to_uint8(None if colors is None else np.asarray(colors).reshape(n, 3)),
        "intensity": None if intensity is None else np.asarray(intensity, dtype=np.float64).reshape(n),
        "grid": None if grid is None else np.asarray(grid).reshape(n, 2),
    }
    arrays, dropped = drop_invalid_points(name, arrays)
    md["dropped_invalid_points"] = int(dropped + already_dropped)
    nrm = arrays["normals"]
    if nrm is not None and not np.isfinite(nrm).all():
        log.info("scan %s: normals contain NaN/inf; normals discarded", name)
        md["normals_discarded"] = "non-finite values"
        nrm = None
    inten = arrays["intensity"]
    if inten is not None:
        inten = np.nan_to_num(inten, nan=0.0, posinf=0.0, neginf=0.0)
        big = np.finfo(np.float32).max
        inten = np.clip(inten, -big, big).astype(np.float32)
    kept = arrays["points"]
    assert kept is not None
    return Scan(
        name=name,
        source_path=path,
        points=kept,
        normals=nrm,
        colors=arrays["colors"],
        intensity=inten,
        world_from_scan_prior=world_from_scan_prior,
        index_in_file=index_in_file,
        metadata=md,
        grid=arrays["grid"],
    )


def pose_from_quaternion(
    q_wxyz: np.ndarray | list[float], t: np.ndarray | list[float], what: str = "pose"
) -> np.ndarray | None:
    """4x4 ``world_from_scan`` from a quaternion ``(w, x, y, z)`` and a translation.

    Parameters
    ----------
    q_wxyz:
        Rotation quaternion, scalar first; normalised here.
    t:
        Translation ``(3,)``.
    what:
        Description used in the log message when the pose is unusable.

    Returns
    -------
    numpy.ndarray or None
        The transform, or ``None`` (with a warning) when the values are not finite or the quaternion
        has (near) zero norm.
    """
    q = np.asarray(q_wxyz, dtype=np.float64).reshape(-1)
    tt = np.asarray(t, dtype=np.float64).reshape(-1)
    if q.size != 4 or tt.size != 3 or not (np.isfinite(q).all() and np.isfinite(tt).all()):
        log.warning("%s ignored: not 4 + 3 finite numbers", what)
        return None
    norm = float(np.linalg.norm(q))
    if not np.isfinite(norm) or norm < 1e-9:
        log.warning("%s ignored: zero quaternion", what)
        return None
    if abs(norm - 1.0) > 1e-3:
        log.info("%s: quaternion norm %.6g normalised", what, norm)
    q = q / norm
    T = np.eye(4)
    T[:3, :3] = quaternion_to_rotation(np.array([q[1], q[2], q[3], q[0]]))
    T[:3, 3] = tt
    try:
        return validate_transform(T, name=what)
    except InvalidTransformError as exc:
        log.warning("%s ignored: %s", what, exc.reason)
        return None


def is_identity(T: np.ndarray | None, tol: float = 1e-12) -> bool:
    """Whether ``T`` is ``None`` or the 4x4 identity (within ``tol``)."""
    return T is None or bool(np.allclose(T, np.eye(4), atol=tol, rtol=0.0))


def matrix_to_quaternion_wxyz(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a rigid 4x4 transform into a unit quaternion ``(w, x, y, z)`` and a translation.

    Parameters
    ----------
    T:
        ``(4, 4)`` rigid transform.

    Returns
    -------
    tuple of numpy.ndarray
        ``(q_wxyz, t)``.
    """
    A = validate_transform(T, name="pose")
    qx, qy, qz, qw = rotation_to_quaternion(A[:3, :3])
    return np.array([qw, qx, qy, qz]), A[:3, 3].copy()


def file_size(path: Path) -> int:
    """Size of ``path`` in bytes; :class:`ScanReadError` if it cannot be stat'ed."""
    try:
        return path.stat().st_size
    except OSError as exc:
        raise ScanReadError(path, f"cannot stat file: {exc.strerror or exc}") from None


def read_bytes(path: Path, limit: int | None = None, offset: int = 0) -> bytes:
    """Read (part of) a file as bytes, turning ``OSError`` into :class:`ScanReadError`."""
    try:
        with open(path, "rb") as f:
            if offset:
                f.seek(offset)
            return f.read() if limit is None else f.read(limit)
    except OSError as exc:
        raise ScanReadError(path, f"cannot read file: {exc.strerror or exc}") from None


#: Matches a byte that is not whitespace (``NON_BLANK.search(data, pos)``: is there more than blank text?).
NON_BLANK = re.compile(rb"\S")


def parse_rows(path: Path, data: bytes, start: int, end: int | None, ncols: int, what: str) -> np.ndarray:
    """Parse the text ``data[start:end]``, ``ncols`` whitespace-separated numbers (``nan``/``inf`` allowed) on
    every non-blank line, into an ``(N, ncols)`` float64 array.

    The text is parsed in C by ``np.loadtxt``, which checks each line's count as it goes: a file whose lines
    are well formed costs no Python work per line. Only when the parse fails are the lines walked in Python,
    to name the first bad one by its line number in the file.

    Parameters
    ----------
    path:
        File, for the error message.
    data:
        The file's bytes (or a transformation of them that keeps the line breaks where they are).
    start, end:
        The byte range holding the rows (``end=None``: to the end of ``data``).
    ncols:
        Numbers each line must hold.
    what:
        What is being parsed, for the error message.

    Returns
    -------
    numpy.ndarray
        ``(N, ncols)`` float64 array, ``N`` the number of non-blank lines (0 for blank text).

    Raises
    ------
    ScanReadError
        Naming the line: one with a non-numeric value, or with another number of values than ``ncols``.
    """
    stop = len(data) if end is None else end
    if not NON_BLANK.search(data, start, stop):
        return np.empty((0, ncols), dtype=np.float64)
    if data.find(b"\x00", start, stop) >= 0:
        raise ScanReadError(path, f"{what}: NUL byte in text data")
    text = io.BytesIO(memoryview(data)[start:stop])
    try:
        table = np.loadtxt(text, dtype=np.float64, comments=None, encoding="latin-1", ndmin=2)
    except ValueError as exc:
        problem = str(exc)
    else:
        if table.shape[1] == ncols:
            return table
        problem = f"{table.shape[1]} values per line"
    # Name the first bad line (only on the error path).
    lineno = data.count(b"\n", 0, start) + 1
    for line in data[start:stop].split(b"\n"):
        tokens = line.split()
        for tok in tokens:
            try:
                float(tok)
            except ValueError:
                shown = tok[:40].decode("latin-1")
                raise ScanReadError(path, f"{what}: non-numeric value {shown!r} on line {lineno}") from None
        if tokens and len(tokens) != ncols:
            raise ScanReadError(path, f"{what}: line {lineno} has {len(tokens)} values, expected {ncols}")
        lineno += 1
    raise ScanReadError(path, f"{what}: cannot parse the numbers ({problem})")


def warn_coarse_float(path: Path, points: np.ndarray, dtype: np.dtype | str) -> None:
    """Warn when the file stores the coordinates as a float type too short for their magnitude.

    A float of ``p`` mantissa bits resolves a value ``v`` only to ``np.spacing(v)``, about ``v * 2**-p``: float32
    coordinates far from the origin (a UTM northing of 5e6 as a PLY ``float``) are rounded to 0.5, and the
    detail of the scan is lost in the file. The rule: warn when that step, at the largest coordinate, is
    coarser than a tenth of the scan's point spacing, where the rounding starts to show in the normals, the
    features and the fine alignment (all of which work at the scale of the point spacing). The spacing is
    taken as ``extent / sqrt(N)``, the spacing of the ``N`` points spread evenly over a square the size of
    the scan (measured on some 10,000 of its points, evenly strided): a read needs no neighbour search over
    millions of points, and real surfaces are sampled at about that spacing (a factor of a few either way,
    which the tenth leaves room for).

    Parameters
    ----------
    path:
        File, named in the warning.
    points:
        ``(N, 3)`` finite coordinates as read (any float type).
    dtype:
        The type the file stores them in; nothing is checked for types of 8 bytes or more, or integers.
    """
    dt = np.dtype(dtype)
    n = len(points)
    if dt.kind != "f" or dt.itemsize >= 8 or n < 2:
        return
    max_abs = max(float(points.max()), -float(points.min()))
    sample = points[:: max(1, n // 10_000)]  # (the extent of some 10,000 points spread through the scan)
    extent = float(np.max(sample.max(axis=0) - sample.min(axis=0)))
    step = float(np.spacing(dt.type(max_abs)))
    spacing = extent / np.sqrt(n)
    if spacing > 0 and step > 0.1 * spacing:  # (no extent: nothing to resolve; such scans are rejected later)
        log.warning(
            "%s: %s coordinates as large as %.6g resolve only to about %.3g, coarser than a tenth of the points' "
            "spacing (about %.3g): detail is lost in the file; export double coordinates, or coordinates "
            "near the origin", path, dt.name, max_abs, step, spacing,
        )


def check_fits(path: Path, needed: int, available: int, what: str) -> None:
    """Raise :class:`ScanReadError` if ``needed`` bytes exceed the ``available`` ones."""
    if needed > available:
        raise ScanReadError(path, f"truncated: {what} needs {needed} bytes, file holds {max(available, 0)}")


@contextlib.contextmanager
def atomic_write(path: str | Path, suffix: str | None = None) -> Iterator[Path]:
    """Context manager yielding a temporary path next to ``path``; renamed onto it on success.

    On any exception the temporary file is removed and the error is raised (an ``OSError`` as
    :class:`~engine.core.errors.ExportError`), so a partial file never replaces ``path``.

    Parameters
    ----------
    path:
        Final file.
    suffix:
        Suffix of the temporary file (some libraries look at the extension); default: that of ``path``.

    Yields
    ------
    pathlib.Path
        The temporary path to write.
    """
    final = Path(path)
    folder = final.parent if str(final.parent) else Path(".")
    try:
        fd, tmp_name = tempfile.mkstemp(
            prefix=f".{final.stem}.tmp-", suffix=final.suffix if suffix is None else suffix, dir=folder
        )
    except OSError as exc:
        raise ExportError(
            final, f"cannot create a temporary file in {folder}: {exc.strerror or exc}"
        ) from None
    os.close(fd)
    tmp = Path(tmp_name)
    with contextlib.suppress(OSError):  # mkstemp creates 0600 files: the usual permissions instead
        os.chmod(tmp, file_mode())
    try:
        yield tmp
        os.replace(tmp, final)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise ExportError(final, exc.strerror or str(exc)) from exc
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def as_points(points: object, path: Path) -> np.ndarray:
    """Validate writer input points: an ``(N, 3)`` float64 array (:class:`ExportError` otherwise)."""
    try:
        p = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ExportError(path, f"points are not numeric: {exc}") from None
    if p.ndim != 2 or p.shape[1] != 3:
        raise ExportError(path, f"points have shape {p.shape}, expected (N, 3)")
    return p


def as_attribute(values: object, n: int, cols: int, path: Path, what: str, dtype: Any) -> np.ndarray | None:
    """Validate an optional writer attribute of shape ``(n, cols)`` (or ``(n,)`` when ``cols == 1``)."""
    if values is None:
        return None
    a = np.asarray(values)
    shape = (n,) if cols == 1 else (n, cols)
    if a.shape != shape:
        raise ExportError(path, f"{what} have shape {a.shape}, expected {shape}")
    if dtype is np.uint8:
        return colors_to_uint8(a)
    return a.astype(dtype)
