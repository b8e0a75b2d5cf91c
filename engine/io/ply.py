"""PLY (Stanford polygon file) reader and writer.

The reader is self-contained (no open3d): it parses the header, locates the ``vertex`` element (which
need not come first) and decodes it

* in binary files (``binary_little_endian`` / ``binary_big_endian``) with one numpy structured dtype and
  a single ``np.fromfile`` at the element's byte offset; elements before it are skipped by size (fixed
  rows), by a vectorised check when their list properties have a constant length (triangle meshes), or
  by a row scan otherwise;
* in ASCII files by slicing exactly the vertex lines out of the text and parsing them in C
  (``np.loadtxt``, which checks that every line holds one value per property); everything after them
  (faces, the ``range_grid`` of the Stanford scans) is ignored.

Data after the declared vertices, when no other element follows them, means a header that understates the
vertex count: it is ignored with a warning. Binary float32 coordinates too large for their detail are
warned about (:func:`engine.io._common.warn_coarse_float`).

Recognised vertex properties: ``x y z`` (required), normals ``nx ny nz`` (or ``normal_x ..``), colours
``red green blue`` / ``r g b`` / ``diffuse_red ..`` and intensity ``intensity`` / ``scalar_intensity`` /
``reflectance``. Other properties are read past and ignored.
"""

from __future__ import annotations

import logging
import re
import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from engine.core.errors import ExportError, ScanReadError
from engine.core.scan import Scan
from engine.core.units import units_from_ply_comments
from engine.io._common import (
    MAX_HEADER_BYTES,
    NON_BLANK,
    as_attribute,
    as_points,
    atomic_write,
    build_scan,
    file_size,
    parse_rows,
    read_bytes,
    scan_reader,
    warn_coarse_float,
)
from engine.io.registry import register_reader

log = logging.getLogger(__name__)

#: PLY scalar type names (classic and sized aliases) -> numpy type codes (byte order added later).
PLY_TYPES: dict[str, str] = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}

_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")
_VERTEX_NAMES = ("vertex", "vertices", "point", "points")
_NORMAL_NAMES = (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"))
_COLOR_NAMES = (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue"))
_INTENSITY_NAMES = ("intensity", "scalar_intensity", "reflectance", "scalar_reflectance", "remission")
#: A chunk size for counting newlines in large ASCII files without per-line Python work.
_NEWLINE_CHUNK = 1 << 24


@dataclass
class PlyProperty:
    """One property of a PLY element (scalar or list)."""

    name: str
    dtype: str  # numpy code without byte order, e.g. "f4"
    count_dtype: str | None = None  # list properties only

    @property
    def is_list(self) -> bool:
        return self.count_dtype is not None


@dataclass
class PlyElement:
    """One element of a PLY header (``element <name> <count>`` and its properties)."""

    name: str
    count: int
    properties: list[PlyProperty] = field(default_factory=list)

    @property
    def has_lists(self) -> bool:
        return any(p.is_list for p in self.properties)


@dataclass
class PlyHeader:
    """A parsed PLY header."""

    format: str
    version: str
    elements: list[PlyElement]
    comments: list[str]
    obj_info: list[str]
    data_offset: int

    @property
    def byte_order(self) -> str:
        return ">" if self.format == "binary_big_endian" else "<"


def _parse_count(path: Path, token: str, what: str) -> int:
    try:
        value = int(token)
    except ValueError:
        raise ScanReadError(path, f"header: {what} {token!r} is not an integer") from None
    if value < 0:
        raise ScanReadError(path, f"header: {what} is negative ({value})")
    return value


def _ply_type(path: Path, token: str, lineno: int) -> str:
    code = PLY_TYPES.get(token)
    if code is None:
        raise ScanReadError(path, f"header line {lineno}: unknown property type {token!r}")
    return code


def read_ply_header(path: Path) -> PlyHeader:
    """Parse the header of a PLY file.

    Parameters
    ----------
    path:
        The file.

    Returns
    -------
    PlyHeader
        Format, elements with their properties, comments and the byte offset where the data starts.

    Raises
    ------
    ScanReadError
        For a missing magic, a header without ``end_header`` or any malformed header line.
    """
    head = read_bytes(path, MAX_HEADER_BYTES)
    if not head:
        raise ScanReadError(path, "empty file")
    if not head.startswith(b"ply"):
        raise ScanReadError(path, "not a PLY file (missing 'ply' magic)")
    # The data starts right after the terminator (LF, CRLF or CR) of the end_header line.
    m = re.search(rb"(?:\r\n|\n|\r)end_header[ \t]*(?:\r\n|\n|\r)?", head)
    if m is None:
        where = "within the first 1 MiB" if len(head) >= MAX_HEADER_BYTES else "(file ends in the header)"
        raise ScanReadError(path, f"header: no 'end_header' line {where}")
    data_offset = m.end()
    text = head[: m.start()].decode("latin-1")
    lines = re.split(r"\r\n|\n|\r", text)
    if lines[0].strip() != "ply":
        raise ScanReadError(path, "not a PLY file (first line is not 'ply')")
    fmt: str | None = None
    version = ""
    elements: list[PlyElement] = []
    comments: list[str] = []
    obj_info: list[str] = []
    for lineno, raw in enumerate(lines[1:], start=2):
        line = raw.strip()
        if not line:
            continue
        parts = line.split()
        key = parts[0]
        if key == "comment":
            comments.append(line[len("comment") :].strip())
        elif key == "obj_info":
            obj_info.append(line[len("obj_info") :].strip())
        elif key == "format":
            if len(parts) < 2 or parts[1] not in _FORMATS:
                raise ScanReadError(path, f"header line {lineno}: unsupported format {line!r}")
            if fmt is not None:
                raise ScanReadError(path, f"header line {lineno}: second 'format' line")
            fmt = parts[1]
            version = parts[2] if len(parts) > 2 else ""
        elif key == "element":
            if len(parts) != 3:
                raise ScanReadError(path, f"header line {lineno}: malformed element line {line!r}")
            elements.append(PlyElement(parts[1], _parse_count(path, parts[2], f"element {parts[1]!r} count")))
        elif key == "property":
            if not elements:
                raise ScanReadError(path, f"header line {lineno}: property before any element")
            if len(parts) == 5 and parts[1] == "list":
                prop = PlyProperty(
                    parts[4], _ply_type(path, parts[3], lineno), count_dtype=_ply_type(path, parts[2], lineno)
                )
                if prop.count_dtype is not None and prop.count_dtype[0] == "f":
                    raise ScanReadError(path, f"header line {lineno}: list count type must be an integer")
            elif len(parts) == 3 and parts[1] != "list":
                prop = PlyProperty(parts[2], _ply_type(path, parts[1], lineno))
            else:
                raise ScanReadError(path, f"header line {lineno}: malformed property line {line!r}")
            elements[-1].properties.append(prop)
        else:
            raise ScanReadError(path, f"header line {lineno}: unknown keyword {key!r}")
    if fmt is None:
        raise ScanReadError(path, "header: no 'format' line")
    return PlyHeader(fmt, version, elements, comments, obj_info, data_offset)


def _find_vertex_element(path: Path, header: PlyHeader) -> int:
    names = [e.name.lower() for e in header.elements]
    for candidate in _VERTEX_NAMES:
        if candidate in names:
            return names.index(candidate)
    raise ScanReadError(path, f"no vertex element (elements: {', '.join(names) or 'none'})")


def _unique_names(names: Iterable[str]) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    for n in names:
        key = n if n else "_"
        if key in seen:
            seen[key] += 1
            key = f"{key}__{seen[key]}"
            while key in seen:
                key += "_"
        seen.setdefault(key, 0)
        out.append(key)
    return out


def _row_dtype(element: PlyElement, order: str, list_counts: Sequence[int] | None) -> np.dtype:
    """Structured dtype of one row; list properties get their (constant) ``list_counts``."""
    fields: list[tuple[Any, ...]] = []
    names = _unique_names(p.name for p in element.properties)
    k = 0
    for name, p in zip(names, element.properties, strict=True):
        if p.is_list:
            assert list_counts is not None and p.count_dtype is not None
            fields.append((f"{name}__count", order + p.count_dtype))
            c = list_counts[k]
            k += 1
            if c > 0:
                fields.append((name, order + p.dtype, (c,)))
        else:
            fields.append((name, order + p.dtype))
    return np.dtype(fields)


def _first_row_list_counts(
    path: Path, element: PlyElement, order: str, buf: np.ndarray, offset: int
) -> list[int] | None:
    """The list lengths of the row starting at ``offset`` (``None`` if the buffer ends first)."""
    counts = []
    pos = offset
    for p in element.properties:
        if p.is_list:
            assert p.count_dtype is not None
            cdt = np.dtype(order + p.count_dtype)
            if pos + cdt.itemsize > buf.size:
                return None
            c = int(buf[pos : pos + cdt.itemsize].view(cdt)[0])
            if c < 0:
                raise ScanReadError(path, f"element {element.name!r}: negative list length {c}")
            counts.append(c)
            pos += cdt.itemsize + c * np.dtype(p.dtype).itemsize
        else:
            pos += np.dtype(p.dtype).itemsize
        if pos > buf.size:
            return None  # the first row alone overruns the file
    return counts


def _constant_list_dtype(
    path: Path, element: PlyElement, order: str, buf: np.ndarray, offset: int
) -> np.dtype | None:
    """Row dtype if every row of ``element`` has the same list lengths as its first row, else ``None``."""
    if element.count == 0:
        return _row_dtype(element, order, [0] * sum(p.is_list for p in element.properties))
    counts = _first_row_list_counts(path, element, order, buf, offset)
    if counts is None:
        return None
    dt = _row_dtype(element, order, counts)
    end = offset + element.count * dt.itemsize
    if end > buf.size:
        return None
    rows = buf[offset:end].view(dt)
    names = _unique_names(p.name for p in element.properties)
    k = 0
    for name, p in zip(names, element.properties, strict=True):
        if p.is_list:
            if not np.all(rows[f"{name}__count"] == counts[k]):
                return None
            k += 1
    return dt


def _scan_element_bytes(path: Path, element: PlyElement, order: str, buf: np.ndarray, offset: int) -> int:
    """Byte size of a binary element with variable-length lists, by walking its rows."""
    layout = []
    for p in element.properties:
        if p.is_list:
            assert p.count_dtype is not None
            cdt = np.dtype(order + p.count_dtype)
            layout.append((True, cdt.itemsize, order + cdt.char, np.dtype(p.dtype).itemsize))
        else:
            layout.append((False, np.dtype(p.dtype).itemsize, "", 0))
    mv = buf.data
    size = buf.size
    pos = offset
    for row in range(element.count):
        for is_list, isize, fmt, item in layout:
            if is_list:
                if pos + isize > size:
                    raise ScanReadError(
                        path, f"truncated: element {element.name!r} ends at row {row} of {element.count}"
                    )
                (c,) = struct.unpack_from(fmt, mv, pos)
                if c < 0:
                    raise ScanReadError(path, f"element {element.name!r} row {row}: negative list length {c}")
                pos += isize + c * item
            else:
                pos += isize
        if pos > size:
            raise ScanReadError(
                path, f"truncated: element {element.name!r} ends at row {row} of {element.count}"
            )
    return pos - offset


def _min_row_bytes(element: PlyElement) -> int:
    return sum(np.dtype(p.count_dtype or p.dtype).itemsize for p in element.properties)


def _skip_binary_element(
    path: Path, element: PlyElement, order: str, fsize: int, offset: int, buf_holder: list[np.ndarray]
) -> int:
    """Byte size of a binary element that precedes the vertex element."""
    available = fsize - offset
    minimum = _min_row_bytes(element)
    if element.count * minimum > available:
        raise ScanReadError(
            path,
            f"truncated: element {element.name!r} declares {element.count} rows "
            f"(at least {element.count * minimum} bytes), file holds {max(available, 0)} bytes after it starts",
        )
    if not element.has_lists:
        return element.count * minimum
    if not buf_holder:
        buf_holder.append(np.memmap(path, dtype=np.uint8, mode="r"))
    buf = buf_holder[0]
    dt = _constant_list_dtype(path, element, order, buf, offset)
    if dt is not None:
        return element.count * dt.itemsize
    log.debug("%s: element %r has variable-length lists; scanning its rows", path, element.name)
    return _scan_element_bytes(path, element, order, buf, offset)


def _position_after_lines(data: bytes, start: int, k: int) -> tuple[int, int]:
    """Offset just after the ``k``-th line starting at ``start``, and the number of lines found.

    If the data ends first, returns ``(len(data), lines_found)`` where a final line without a newline
    counts when it is not blank.
    """
    if k == 0:
        return start, 0
    pos = start
    found = 0
    n = len(data)
    while pos < n:
        end = min(pos + _NEWLINE_CHUNK, n)
        c = data.count(b"\n", pos, end)
        if found + c >= k:
            nl = np.flatnonzero(np.frombuffer(data, dtype=np.uint8, count=end - pos, offset=pos) == 10)
            return pos + int(nl[k - found - 1]) + 1, k
        found += c
        pos = end
    last_nl = data.rfind(b"\n", start)
    tail = data[last_nl + 1 :] if last_nl >= 0 else data[start:]
    if tail.strip():
        found += 1
    return n, min(found, k)


def _warn_data_after_vertices(path: Path, vertex: PlyElement, what: str) -> None:
    log.warning(
        "%s: %s after the %d vertices the header declares ignored (is its vertex count wrong?)",
        path, what, vertex.count,
    )


def _ascii_vertex_values(path: Path, header: PlyHeader, vidx: int) -> np.ndarray:
    """The vertex rows of an ASCII PLY as an ``(N, P)`` float64 array (scalar properties only). Lines after
    them when no element follows the vertices are ignored with a warning."""
    vertex = header.elements[vidx]
    data = read_bytes(path)
    skip = sum(e.count for e in header.elements[:vidx])
    start, got = _position_after_lines(data, header.data_offset, skip)
    if got < skip:
        raise ScanReadError(
            path, f"truncated: the {skip} lines of the elements before 'vertex' are incomplete"
        )
    end, lines = _position_after_lines(data, start, vertex.count)
    if lines < vertex.count:
        raise ScanReadError(path, f"truncated: header declares {vertex.count} vertices, file holds {lines}")
    if vidx == len(header.elements) - 1 and NON_BLANK.search(data, end):
        extra_lines = _position_after_lines(data, end, len(data))[1]  # (every line to the end)
        _warn_data_after_vertices(path, vertex, f"{extra_lines} lines")
    if vertex.has_lists:
        return _ascii_rows_with_lists(path, data[start:end], vertex)
    values = parse_rows(path, data, start, end, len(vertex.properties), "vertex data")
    if values.shape[0] != vertex.count:
        raise ScanReadError(
            path, f"vertex data: {vertex.count - values.shape[0]} of the {vertex.count} vertex lines are blank"
        )
    return values


def _ascii_rows_with_lists(path: Path, text: bytes, vertex: PlyElement) -> np.ndarray:
    """Vertex rows of an ASCII file whose vertex element has list properties (rare; row by row)."""
    out = np.empty((vertex.count, len(vertex.properties)), dtype=np.float64)
    rows = text.splitlines()[: vertex.count]
    if len(rows) != vertex.count:
        raise ScanReadError(path, f"vertex data: {len(rows)} lines, header declares {vertex.count} vertices")
    for row, line in enumerate(rows):
        toks = line.split()
        pos = 0
        for j, p in enumerate(vertex.properties):
            try:
                if p.is_list:
                    c = int(float(toks[pos]))
                    if c < 0:
                        raise ValueError("negative list length")
                    out[row, j] = np.nan
                    pos += 1 + c
                else:
                    out[row, j] = float(toks[pos])
                    pos += 1
            except (IndexError, ValueError) as exc:
                raise ScanReadError(path, f"vertex line {row + 1}: malformed ({exc})") from None
    return out


def _pick(columns: dict[str, int], names: Sequence[str]) -> list[int] | None:
    idx = [columns.get(n) for n in names]
    if any(i is None for i in idx):
        return None
    return [int(i) for i in idx if i is not None]


def _colors_from(values: list[np.ndarray], dtypes: list[str]) -> np.ndarray:
    """``(N, 3)`` uint8 colours from three columns of the declared PLY types."""
    out = np.empty((values[0].shape[0], 3), dtype=np.uint8)
    for j, (v, code) in enumerate(zip(values, dtypes, strict=True)):
        if code[0] == "f":
            vf = np.nan_to_num(np.asarray(v, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
            out[:, j] = np.clip(np.rint(vf * 255.0), 0, 255).astype(np.uint8)
        elif np.dtype(code).itemsize >= 2:
            out[:, j] = np.clip(np.rint(np.asarray(v, dtype=np.float64) / 257.0), 0, 255).astype(np.uint8)
        else:
            out[:, j] = np.clip(np.nan_to_num(np.asarray(v, dtype=np.float64)), 0, 255).astype(np.uint8)
    # Float colours in 0..255 instead of 0..1 are common; rescale if so.
    float_cols = [j for j, code in enumerate(dtypes) if code[0] == "f"]
    if float_cols:
        vmax = max(float(np.nanmax(values[j])) if values[j].size else 0.0 for j in float_cols)
        if vmax > 1.0:
            for j in float_cols:
                vf = np.nan_to_num(np.asarray(values[j], dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
                out[:, j] = np.clip(np.rint(vf), 0, 255).astype(np.uint8)
    return out


@register_reader(".ply")
@scan_reader
def read_ply(path: Path, name: str) -> list[Scan]:
    """Read the vertices of a PLY file as one scan.

    Parameters
    ----------
    path:
        The ``.ply`` file (ASCII or binary, either byte order).
    name:
        Name of the scan.

    Returns
    -------
    list of Scan
        One scan with points and, when present, normals, colours and intensity.

    Raises
    ------
    ScanReadError
        For a malformed header, a missing vertex element or x/y/z property, truncated data or
        non-numeric ASCII data.
    """
    header = read_ply_header(path)
    vidx = _find_vertex_element(path, header)
    vertex = header.elements[vidx]
    lower = [p.name.lower() for p in vertex.properties]
    columns: dict[str, int] = {}
    for i, pname in enumerate(lower):
        if not vertex.properties[i].is_list:
            columns.setdefault(pname, i)
    xyz = _pick(columns, ("x", "y", "z"))
    if xyz is None:
        lists = [c for c in "xyz" if c not in columns and c in lower]
        if lists:
            which = f"property {lists[0]} is a list" if len(lists) == 1 else f"properties {', '.join(lists)} are lists"
            raise ScanReadError(path, f"vertex {which}; x, y and z must be scalar properties")
        raise ScanReadError(
            path, f"vertex element has no x/y/z properties (has: {', '.join(lower) or 'none'})"
        )
    if vertex.count == 0:
        raise ScanReadError(path, "file holds no vertices (element vertex 0)")
    fsize = file_size(path)

    if header.format == "ascii":
        values = _ascii_vertex_values(path, header, vidx)
        declared = [p.dtype for p in vertex.properties]

        def column(i: int) -> np.ndarray:
            # The decimal text is kept at float64 even for `float` properties: it may carry more digits
            # (large coordinates written by tools that declare `float`).
            return values[:, i]

    else:
        order = header.byte_order
        holder: list[np.ndarray] = []
        offset = header.data_offset
        for el in header.elements[:vidx]:
            offset += _skip_binary_element(path, el, order, fsize, offset, holder)
        if vertex.has_lists:
            if not holder:
                holder.append(np.memmap(path, dtype=np.uint8, mode="r"))
            dt = _constant_list_dtype(path, vertex, order, holder[0], offset)
            if dt is None:
                raise ScanReadError(path, "vertex element has variable-length list properties (unsupported)")
        else:
            dt = _row_dtype(vertex, order, None)
        holder.clear()
        available = fsize - offset
        if vertex.count * dt.itemsize > available:
            raise ScanReadError(
                path,
                f"truncated: header declares {vertex.count} vertices, file holds {max(available, 0) // dt.itemsize}",
            )
        rows = np.fromfile(path, dtype=dt, count=vertex.count, offset=offset)
        if rows.shape[0] != vertex.count:
            raise ScanReadError(
                path, f"truncated: header declares {vertex.count} vertices, file holds {rows.shape[0]}"
            )
        extra = available - vertex.count * dt.itemsize
        if vidx == len(header.elements) - 1 and extra >= dt.itemsize:  # (less: padding, a final newline)
            _warn_data_after_vertices(path, vertex, f"{extra} bytes ({extra // dt.itemsize} vertices)")
        field_names = _unique_names(p.name for p in vertex.properties)
        declared = [p.dtype for p in vertex.properties]

        def column(i: int) -> np.ndarray:
            return rows[field_names[i]]

    n = vertex.count
    points = np.empty((n, 3), dtype=np.float64)
    for j, i in enumerate(xyz):
        points[:, j] = column(i)
    normals = None
    for names in _NORMAL_NAMES:
        idx = _pick(columns, names)
        if idx is not None:
            normals = np.empty((n, 3), dtype=np.float64)
            for j, i in enumerate(idx):
                normals[:, j] = column(i)
            break
    colors = None
    for names in _COLOR_NAMES:
        idx = _pick(columns, names)
        if idx is not None:
            colors = _colors_from([column(i) for i in idx], [declared[i] for i in idx])
            break
    intensity = None
    for iname in _INTENSITY_NAMES:
        if iname in columns:
            intensity = np.asarray(column(columns[iname]), dtype=np.float64)
            break
    metadata: dict[str, Any] = {
        "format": f"ply-{header.format}",
        "ply_version": header.version,
        "elements": [(e.name, e.count) for e in header.elements],
        "vertex_properties": [p.name for p in vertex.properties],
        "header_vertex_count": n,
    }
    if header.comments:
        metadata["comments"] = header.comments
        units = units_from_ply_comments(header.comments)  # `comment units: ft`, as Wednesday's exports write
        if units is not None:
            metadata["units"] = units
    if header.obj_info:
        metadata["obj_info"] = header.obj_info
    scan = build_scan(
        path, name, points, normals=normals, colors=colors, intensity=intensity, metadata=metadata
    )
    if header.format != "ascii":  # (decimal text is read at float64 whatever the declared type)
        warn_coarse_float(path, scan.points, min((np.dtype(declared[i]) for i in xyz), key=lambda d: d.itemsize))
    log.debug("read %s: %d points (%s)", path, scan.num_points, metadata["format"])
    return [scan]


def write_ply(
    path: str | Path,
    points: np.ndarray,
    normals: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    intensity: np.ndarray | None = None,
    binary: bool = True,
    dtype: type[np.floating] | np.dtype | str = np.float64,
    comments: Iterable[str] = (),
    big_endian: bool = False,
) -> Path:
    """Write a point cloud as PLY, atomically (temporary file in the same folder, then rename).

    Parameters
    ----------
    path:
        Output file.
    points:
        ``(N, 3)`` coordinates.
    normals:
        Optional ``(N, 3)`` normals (``nx ny nz``, same type as the coordinates).
    colors:
        Optional ``(N, 3)`` colours (``red green blue`` as ``uchar``; floats in [0, 1] are scaled).
    intensity:
        Optional ``(N,)`` intensity (``float``).
    binary:
        Binary (default) or ASCII.
    dtype:
        Coordinate type: float64 (``double``) or float32 (``float``).
    comments:
        Header comment lines.
    big_endian:
        Write ``binary_big_endian`` instead of ``binary_little_endian``.

    Returns
    -------
    pathlib.Path
        The written path.

    Raises
    ------
    ExportError
        For invalid input or a failed write (no partial file is left).
    """
    path = Path(path)
    pts = as_points(points, path)
    n = pts.shape[0]
    fdt = np.dtype(dtype)
    if fdt not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise ExportError(path, f"coordinate dtype must be float32 or float64, not {fdt}")
    ftype = "float" if fdt == np.float32 else "double"
    nrm = as_attribute(normals, n, 3, path, "normals", np.float64)
    col = as_attribute(colors, n, 3, path, "colors", np.uint8)
    inten = as_attribute(intensity, n, 1, path, "intensity", np.float32)
    order = ">" if big_endian else "<"
    fields: list[tuple[str, str]] = [(c, order + fdt.str[1:]) for c in ("x", "y", "z")]
    if nrm is not None:
        fields += [(c, order + fdt.str[1:]) for c in ("nx", "ny", "nz")]
    if col is not None:
        fields += [(c, "u1") for c in ("red", "green", "blue")]
    if inten is not None:
        fields.append(("intensity", order + "f4"))
    fmt = ("binary_big_endian" if big_endian else "binary_little_endian") if binary else "ascii"
    lines = ["ply", f"format {fmt} 1.0"]
    for c in comments:
        lines.append("comment " + " ".join(str(c).split()))
    lines.append(f"element vertex {n}")
    for fname, code in fields:
        t = {"f4": "float", "f8": "double", "u1": "uchar"}[code.lstrip("<>")]
        lines.append(f"property {t if fname not in ('x', 'y', 'z', 'nx', 'ny', 'nz') else ftype} {fname}")
    lines.append("end_header")
    head = ("\n".join(lines) + "\n").encode("ascii", "replace")
    rows = np.empty(n, dtype=np.dtype(fields))
    for j, c in enumerate("xyz"):
        rows[c] = pts[:, j]
    if nrm is not None:
        for j, c in enumerate(("nx", "ny", "nz")):
            rows[c] = nrm[:, j]
    if col is not None:
        for j, c in enumerate(("red", "green", "blue")):
            rows[c] = col[:, j]
    if inten is not None:
        rows["intensity"] = inten
    with atomic_write(path) as tmp, open(tmp, "wb") as f:
        f.write(head)
        if binary:
            rows.tofile(f)
        else:
            ffmt = "%.9g" if fdt == np.float32 else "%.17g"
            fmts = []
            for fname, code in fields:
                c = code.lstrip("<>")
                fmts.append("%d" if c == "u1" else ("%.9g" if c == "f4" and fname == "intensity" else ffmt))
            table = np.empty((n, len(fields)), dtype=np.float64)
            for j, (fname, _) in enumerate(fields):
                table[:, j] = rows[fname]
            np.savetxt(f, table, fmt=fmts, delimiter=" ", newline="\n")
    log.debug("wrote %s: %d points (%s)", path, n, fmt)
    return path
