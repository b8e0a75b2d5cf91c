"""Plain-text point clouds: ``.xyz``, ``.txt``, ``.csv`` and Leica ``.pts``.

One point per line, columns separated by whitespace, commas or semicolons (with semicolons, commas are
decimal marks). The first three columns are ``x y z`` unless a header line names the columns (``x,y,z,
r,g,b``, ``//X Y Z R G B``, ``# x y z intensity`` ...). Without a header, extra columns are interpreted
by their count and content:

====  ==========================================================================
cols  meaning
====  ==========================================================================
3     x y z
4     x y z intensity
6     x y z r g b (integers 0..255), else x y z nx ny nz (unit vectors)
7     x y z intensity r g b (the PTS layout), or x y z r g b intensity
8+    x y z, then r g b / nx ny nz recognised by content; the rest ignored
====  ==========================================================================

A first line holding a single integer is a point count (PTS); fewer points than it declares is an
error. PTS intensities (often -2048..2047) are kept as they are. The whole file is parsed in C
(``np.loadtxt``, which checks that every line has the first data line's number of columns): no per-line
Python work, so millions of lines take seconds.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Any

import numpy as np

from engine.core.errors import ExportError, ScanReadError
from engine.core.fileio import is_number
from engine.core.scan import Scan
from engine.io._common import (
    as_attribute,
    as_points,
    atomic_write,
    build_scan,
    parse_rows,
    read_bytes,
    scan_reader,
)
from engine.io.registry import register_reader

log = logging.getLogger(__name__)

#: Lines before the first data line (comments, header, count) tolerated.
_MAX_PREAMBLE_LINES = 200
_COMMENT_PREFIXES = (b"#", b"//", b"%", b"!")
_ALIASES = {
    "x": "x",
    "y": "y",
    "z": "z",
    "r": "r",
    "g": "g",
    "b": "b",
    "red": "r",
    "green": "g",
    "blue": "b",
    "i": "intensity",
    "intensity": "intensity",
    "inten": "intensity",
    "reflectance": "intensity",
    "remission": "intensity",
    "amplitude": "intensity",
    "nx": "nx",
    "ny": "ny",
    "nz": "nz",
    "normal_x": "nx",
    "normal_y": "ny",
    "normal_z": "nz",
    "normalx": "nx",
    "normaly": "ny",
    "normalz": "nz",
}
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.\[\]()/-]*$")


def _canonical(name: str) -> str:
    n = name.strip().strip("\"'").lower()
    for prefix in ("scalar_", "sf_"):
        if n.startswith(prefix):
            n = n[len(prefix) :]
    if n.endswith("_coord") or n.endswith("_coordinate"):
        n = n.split("_")[0]
    return _ALIASES.get(n, n)


def _split(line: bytes, sep: bytes | None) -> list[bytes]:
    if sep is None:
        return line.split()
    if sep == b";":  # commas are decimal marks
        line = line.replace(b",", b".")
    tokens = [t.strip() for t in line.split(sep)]
    if len(tokens) > 1 and not tokens[-1]:  # a separator ending the row (spreadsheet exports) adds no column
        tokens.pop()
    return tokens


def _sep_of(line: bytes) -> bytes | None:
    if b";" in line:
        return b";"
    if b"," in line:
        return b","
    return None


def _header_names(tokens: list[bytes]) -> list[str] | None:
    """Column names if every token looks like a name, else ``None``."""
    try:
        names = [t.decode("ascii").strip("\"'") for t in tokens if t]
    except UnicodeDecodeError:
        return None
    if names and all(_NAME_RE.match(n) and not is_number(n) for n in names):
        return names
    return None


def _integral_0_255(a: np.ndarray) -> bool:
    return bool(a.size) and bool(np.all((a == np.rint(a)) & (a >= 0) & (a <= 255)))


def _unit_vectors(a: np.ndarray) -> bool:
    if not a.size or not np.isfinite(a).all():
        return False
    nrm = np.linalg.norm(a, axis=1)
    return bool(np.all(np.abs(nrm - 1.0) < 1e-2))


def _layout_by_content(table: np.ndarray) -> list[str]:
    """Column roles of a header-less table (see the module docstring)."""
    ncol = table.shape[1]
    roles = ["x", "y", "z"] + ["?"] * (ncol - 3)
    if ncol == 4:
        roles[3] = "intensity"
    elif ncol == 6:
        if _integral_0_255(table[:, 3:6]):
            roles[3:6] = ["r", "g", "b"]
        elif _unit_vectors(table[:, 3:6]):
            roles[3:6] = ["nx", "ny", "nz"]
    elif ncol == 7:
        if _integral_0_255(table[:, 4:7]):
            roles[3:7] = ["intensity", "r", "g", "b"]
        elif _integral_0_255(table[:, 3:6]):
            roles[3:7] = ["r", "g", "b", "intensity"]
        else:
            roles[3] = "intensity"
    elif ncol >= 9:
        if _integral_0_255(table[:, 3:6]) and _unit_vectors(table[:, 6:9]):
            roles[3:9] = ["r", "g", "b", "nx", "ny", "nz"]
        elif _unit_vectors(table[:, 3:6]) and _integral_0_255(table[:, 6:9]):
            roles[3:9] = ["nx", "ny", "nz", "r", "g", "b"]
        elif _integral_0_255(table[:, 3:6]):
            roles[3:6] = ["r", "g", "b"]
        elif _unit_vectors(table[:, 3:6]):
            roles[3:6] = ["nx", "ny", "nz"]
    elif ncol == 8 and _integral_0_255(table[:, 4:7]):
        roles[3:7] = ["intensity", "r", "g", "b"]
    return roles


def _preamble(path: Path, data: bytes) -> tuple[int, list[str] | None, int | None, bytes]:
    """Find where the numeric rows start.

    Returns
    -------
    tuple
        ``(offset of the first data line, header names or None, declared count or None, first data line)``.
    """
    pos = 0
    names: list[str] | None = None
    count: int | None = None
    seen_lines = 0
    n = len(data)
    while pos < n:
        nl = data.find(b"\n", pos)
        end = n if nl < 0 else nl + 1
        line = data[pos:end].strip()
        start = pos
        pos = end
        if not line:
            continue
        seen_lines += 1
        if seen_lines > _MAX_PREAMBLE_LINES:
            break
        if line.startswith(_COMMENT_PREFIXES):
            body = line.lstrip(b"#/%! \t")
            cand = _header_names(_split(body, _sep_of(body)))
            if cand and names is None and {"x", "y", "z"} <= {_canonical(c) for c in cand}:
                names = cand
            continue
        tokens = _split(line, _sep_of(line))
        if all(is_number(t) for t in tokens if t) and any(tokens):
            if len(tokens) == 1 and count is None and names is None and re.fullmatch(rb"[+]?\d+", tokens[0]):
                count = int(tokens[0])
                continue
            return start, names, count, line
        cand = _header_names(tokens)
        if cand is not None and names is None:
            names = cand
            continue
        bad = next((t for t in tokens if t and not is_number(t)), line)
        raise ScanReadError(
            path,
            f"non-numeric value {bad[:40].decode('ascii', 'replace')!r} on line {seen_lines} (not a header)",
        )
    raise ScanReadError(path, "no numeric point data found" + (" in the first lines" if pos < n else ""))


def _leading_numbers(line: bytes) -> int:
    """How many numbers a line starts with, its columns split as the reader splits them."""
    k = 0
    for tok in (t for t in _split(line, _sep_of(line)) if t):
        if not is_number(tok):
            break
        k += 1
    return k


def _names_xyz(line: bytes) -> bool:
    """Whether a (possibly commented) line is a header naming x, y and z columns."""
    body = line.lstrip(b"#/%! \t")
    names = _header_names(_split(body, _sep_of(body)))
    return names is not None and {"x", "y", "z"} <= {_canonical(n) for n in names}


def looks_like_point_text(path: Path, probe_bytes: int = 65536) -> bool:
    """Whether a text file (``.txt``, ``.csv``) is meant as a point list, judged on its first 40 lines.

    It is when a header line names x, y and z columns, or when nearly all of its lines (90 %) start with at
    least two numbers and at least half of them with three (x y z); a first line of column names or a point
    count is left out of the count, and columns are split as :func:`read_xyz` splits them (with semicolons,
    commas are decimal marks). Such a file goes to the reader, which reads it or says what is wrong with it
    (a row that lacks a value, a label column), so a broken scan is reported, not skipped. Other text files
    (READMEs, notes, logs, two-column tables, pose tables that put scan names between the matrix rows) are
    not scans: a scan folder may hold them.
    """
    try:
        with open(path, "rb") as fh:
            head = fh.read(probe_bytes)
    except OSError:
        return True  # let the reader report the real error
    if b"\x00" in head[:4096]:
        return True  # binary content under a text extension: the reader will say what is wrong
    lines = [ln.strip() for ln in head.removeprefix(b"\xef\xbb\xbf").splitlines()[:60]]
    if len(lines) > 1 and len(head) == probe_bytes:
        lines = lines[:-1]  # the last line may be cut by the probe
    lines = [ln for ln in lines if ln][:40]
    if any(_names_xyz(ln) for ln in lines):
        return True
    rows = [ln for ln in lines if not ln.startswith(_COMMENT_PREFIXES)]
    if rows:
        names = _header_names(_split(rows[0], _sep_of(rows[0])))
        if re.fullmatch(rb"[+]?\d+", rows[0]) or (names is not None and len(names) > 1):
            rows = rows[1:]  # a point count (PTS) or a line of column names
    lead = [_leading_numbers(ln) for ln in rows]
    n = len(lead)
    return n > 0 and sum(k >= 2 for k in lead) >= 0.9 * n and sum(k >= 3 for k in lead) >= 0.5 * n


@register_reader(".xyz", ".txt", ".csv", ".pts")
@scan_reader
def read_xyz(path: Path, name: str) -> list[Scan]:
    """Read a text point cloud (``.xyz``, ``.txt``, ``.csv``, ``.pts``) as one scan.

    Parameters
    ----------
    path:
        The file.
    name:
        Name of the scan.

    Returns
    -------
    list of Scan
        One scan with points and, when recognised, colours, normals and intensity.

    Raises
    ------
    ScanReadError
        For binary content, non-numeric values, inconsistent column counts, fewer than three columns or
        fewer points than a PTS count line declares.
    """
    data = read_bytes(path)
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]
    if not data or data.isspace():
        raise ScanReadError(path, "empty file")
    if b"\x00" in data[:65536]:
        raise ScanReadError(path, "binary content in a text point file")
    start, names, count, first = _preamble(path, data)
    sep = _sep_of(first)
    ncol = len(_split(first, sep))
    if ncol < 3:
        raise ScanReadError(path, f"the first data line has {ncol} column(s); x y z need 3")
    text = data  # separators made blanks, byte for byte (the line numbers of errors stay the file's)
    if sep == b";":
        text = data.replace(b",", b".").replace(b";", b" ")
    elif sep == b",":
        text = data.replace(b",", b" ")
    table = parse_rows(path, text, start, None, ncol, "point data")
    rows = table.shape[0]
    if count is not None:
        if rows < count:
            raise ScanReadError(path, f"truncated: header declares {count} points, file holds {rows}")
        if rows > count:
            log.warning("%s: %d rows after the declared %d points read as well", path, rows - count, count)
    if names is not None:
        roles = [_canonical(c) for c in names][:ncol]
        roles += ["?"] * (ncol - len(roles))
        if len(names) != ncol:
            log.warning("%s: header names %d columns, data has %d", path, len(names), ncol)
        if not {"x", "y", "z"} <= set(roles):
            log.warning("%s: header %s has no x/y/z; using the first three columns", path, names)
            roles = ["x", "y", "z"] + roles[3:]
    else:
        roles = _layout_by_content(table)

    def col(role: str) -> np.ndarray:
        return table[:, roles.index(role)]

    points = np.stack([col("x"), col("y"), col("z")], axis=1)
    colors = None
    if {"r", "g", "b"} <= set(roles):
        c = np.stack([col("r"), col("g"), col("b")], axis=1)
        finite = np.where(np.isfinite(c), c, 0.0)
        if np.all(finite == np.rint(finite)) and (np.abs(finite) < 2**31).all():
            colors = finite.astype(np.int64)
        else:
            colors = c
    normals = (
        np.stack([col("nx"), col("ny"), col("nz")], axis=1) if {"nx", "ny", "nz"} <= set(roles) else None
    )
    intensity = col("intensity") if "intensity" in roles else None
    suffix = path.suffix.lower().lstrip(".") or "xyz"
    metadata: dict[str, Any] = {
        "format": suffix,
        "columns": roles,
        "delimiter": {None: "whitespace", b",": "comma", b";": "semicolon"}[sep],
        "header_names": names,
    }
    if count is not None:
        metadata["header_point_count"] = count
    if intensity is not None and intensity.size:
        finite_i = intensity[np.isfinite(intensity)]
        if finite_i.size:
            metadata["intensity_range"] = [float(finite_i.min()), float(finite_i.max())]
    scan = build_scan(
        path, name, points, normals=normals, colors=colors, intensity=intensity, metadata=metadata
    )
    log.debug("read %s: %d points, columns %s", path, scan.num_points, roles)
    return [scan]


def write_xyz(
    path: str | Path,
    points: np.ndarray,
    colors: np.ndarray | None = None,
    intensity: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    delimiter: str = " ",
    header: bool = False,
    pts_count: bool | None = None,
    precision: int = 17,
) -> Path:
    """Write a text point cloud, atomically.

    Columns are ``x y z [intensity] [r g b] [nx ny nz]``. With ``pts_count`` (default: for ``.pts``
    files) the first line is the point count, as in Leica PTS.

    Parameters
    ----------
    path:
        Output file.
    points:
        ``(N, 3)`` coordinates.
    colors, intensity, normals:
        Optional attributes.
    delimiter:
        Column separator (``" "``, ``","``, ``";"``, ``"\\t"``).
    header:
        Write a column-name line first (``x,y,z,...``).
    pts_count:
        Write the point count line; default ``True`` for ``.pts``.
    precision:
        Significant digits of the float columns (17 round-trips float64 exactly).

    Returns
    -------
    pathlib.Path
        The written path.
    """
    path = Path(path)
    pts = as_points(points, path)
    n = pts.shape[0]
    if delimiter == ";":
        raise ExportError(path, "';' would make commas decimal marks on reading; use ' ', ',' or tab")
    cols: list[np.ndarray] = [pts]
    names = ["x", "y", "z"]
    fmts = [f"%.{precision}g"] * 3
    inten = as_attribute(intensity, n, 1, path, "intensity", np.float64)
    if inten is not None:
        cols.append(inten.reshape(n, 1))
        names.append("intensity")
        fmts.append(f"%.{precision}g")
    col = as_attribute(colors, n, 3, path, "colors", np.uint8)
    if col is not None:
        cols.append(col.astype(np.float64))
        names += ["r", "g", "b"]
        fmts += ["%d"] * 3
    nrm = as_attribute(normals, n, 3, path, "normals", np.float64)
    if nrm is not None:
        cols.append(nrm)
        names += ["nx", "ny", "nz"]
        fmts += [f"%.{precision}g"] * 3
    table = np.concatenate(cols, axis=1)
    if pts_count is None:
        pts_count = path.suffix.lower() == ".pts"
    with atomic_write(path) as tmp, open(tmp, "wb") as f:
        if pts_count:
            f.write(f"{n}\n".encode())
        if header:
            f.write((delimiter.join(names) + "\n").encode())
        np.savetxt(f, table, fmt=fmts, delimiter=delimiter, newline="\n")
    return path
