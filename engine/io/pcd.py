"""PCD (Point Cloud Library) reader and writer.

Supports the three ``DATA`` encodings of PCD v0.7 (and the v0.6 header without ``COUNT``):

* ``ascii``: one point per line, parsed in C with ``np.loadtxt`` (a line with another number of values
  than the fields declare is an error naming it);
* ``binary``: array-of-structures, decoded with one structured dtype and ``np.fromfile``;
* ``binary_compressed``: ``uint32 compressed_size, uint32 uncompressed_size`` followed by an LZF stream
  whose decompressed content is structure-of-arrays (all values of the first field, then of the next).
  Only ``compressed_size`` bytes are read: old PCL writers left zero padding after the stream.

Fields used: ``x y z`` (required), ``normal_x normal_y normal_z``, ``rgb`` / ``rgba`` (packed 0xAARRGGBB,
stored as float or uint32), ``intensity``. Organised clouds (``HEIGHT > 1``) are flattened; NaN points
(invalid pixels) are dropped and counted. A non-identity ``VIEWPOINT`` becomes the scan's pose prior. Binary
float32 coordinates too large for their detail are warned about (:func:`engine.io._common.warn_coarse_float`).
"""

from __future__ import annotations

import logging
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from engine.core.errors import ExportError, ScanReadError
from engine.core.scan import Scan
from engine.io._common import (
    MAX_HEADER_BYTES,
    as_attribute,
    as_points,
    atomic_write,
    build_scan,
    file_size,
    is_identity,
    matrix_to_quaternion_wxyz,
    parse_rows,
    pose_from_quaternion,
    read_bytes,
    scan_reader,
    warn_coarse_float,
)
from engine.io.registry import register_reader

log = logging.getLogger(__name__)

_DATA_KINDS = ("ascii", "binary", "binary_compressed")
#: The longest output one LZF token can produce per input byte (a 3-byte back-reference of 264 bytes).
_LZF_MAX_RATIO = 88


class LZFError(ValueError):
    """The LZF stream is corrupt."""


def lzf_decompress(data: bytes, out_len: int) -> bytearray:
    """Decompress an LZF (liblzf) stream whose decompressed size is known.

    The loop runs per token, not per byte: a literal run and a back-reference are each one slice copy
    (an overlapping back-reference, which repeats a short pattern, is one repeated slice).

    Parameters
    ----------
    data:
        The compressed stream.
    out_len:
        The exact decompressed size.

    Returns
    -------
    bytearray
        ``out_len`` bytes.

    Raises
    ------
    LZFError
        If the stream is corrupt (reference before the start, overrun, wrong total size).
    """
    out = bytearray(out_len)
    ip = 0
    op = 0
    n = len(data)
    try:
        while ip < n:
            ctrl = data[ip]
            ip += 1
            if ctrl < 32:
                length = ctrl + 1
                if op + length > out_len or ip + length > n:
                    raise LZFError(f"literal run at input byte {ip - 1} overruns the buffer")
                out[op : op + length] = data[ip : ip + length]
                op += length
                ip += length
            else:
                length = ctrl >> 5
                if length == 7:
                    length += data[ip]
                    ip += 1
                length += 2
                ref = op - ((ctrl & 0x1F) << 8) - data[ip] - 1
                ip += 1
                if ref < 0:
                    raise LZFError(f"back-reference at input byte {ip - 2} points before the start")
                if op + length > out_len:
                    raise LZFError(f"back-reference at input byte {ip - 2} overruns the output")
                dist = op - ref
                if dist >= length:
                    out[op : op + length] = out[ref : ref + length]
                else:  # overlapping copy: the last `dist` bytes repeat
                    out[op : op + length] = (out[ref:op] * (length // dist + 1))[:length]
                op += length
    except IndexError:
        raise LZFError("stream ends inside a token") from None
    if op != out_len:
        raise LZFError(f"stream decodes to {op} bytes, expected {out_len}")
    return out


def _lzf_literals(parts: list[bytes], data: bytes, start: int, end: int) -> None:
    for s in range(start, end, 32):
        chunk = data[s : min(s + 32, end)]
        parts.append(bytes((len(chunk) - 1,)))
        parts.append(chunk)


def lzf_compress(data: bytes) -> bytes:
    """Compress ``data`` into a valid LZF stream.

    A simple, fast encoder: runs of 5 or more identical bytes become one literal byte plus distance-1
    back-references (the overlapping-copy case of the format); everything else is stored as literal
    runs. The result always decodes with any LZF decoder (liblzf, PCL, :func:`lzf_decompress`).

    Parameters
    ----------
    data:
        Bytes to compress.

    Returns
    -------
    bytes
        The LZF stream.
    """
    n = len(data)
    if n == 0:
        return b""
    arr = np.frombuffer(data, dtype=np.uint8)
    change = np.flatnonzero(arr[1:] != arr[:-1]) + 1
    starts = np.concatenate(([0], change))
    ends = np.concatenate((change, [n]))
    keep = (ends - starts) >= 5
    parts: list[bytes] = []
    lit_start = 0
    for s, e in zip(starts[keep].tolist(), ends[keep].tolist(), strict=True):
        _lzf_literals(parts, data, lit_start, s + 1)  # pending literals plus the run's first byte
        remaining = e - s - 1
        while remaining >= 3:
            length = min(remaining, 264)
            code = length - 2
            if code < 7:
                parts.append(bytes((code << 5, 0)))
            else:
                parts.append(bytes((7 << 5, code - 7, 0)))
            remaining -= length
        lit_start = e - remaining
    _lzf_literals(parts, data, lit_start, n)
    return b"".join(parts)


@dataclass
class PcdHeader:
    """A parsed PCD header."""

    version: str
    fields: list[str]
    sizes: list[int]
    types: list[str]
    counts: list[int]
    width: int
    height: int
    points: int
    viewpoint: list[float]
    data: str
    data_offset: int
    extra: dict[str, str] = field(default_factory=dict)

    def dtypes(self) -> list[np.dtype]:
        """Little-endian numpy dtype of each field's scalar."""
        return [
            np.dtype("<" + {"F": "f", "I": "i", "U": "u"}[t] + str(s))
            for t, s in zip(self.types, self.sizes, strict=True)
        ]

    @property
    def point_size(self) -> int:
        return sum(s * c for s, c in zip(self.sizes, self.counts, strict=True))


def _ints(path: Path, key: str, values: list[str]) -> list[int]:
    try:
        return [int(v) for v in values]
    except ValueError:
        raise ScanReadError(
            path, f"header: {key} has a non-integer value ({' '.join(values)[:60]!r})"
        ) from None


def read_pcd_header(path: Path) -> PcdHeader:
    """Parse and validate the header of a PCD file.

    Parameters
    ----------
    path:
        The file.

    Returns
    -------
    PcdHeader
        The header, with the byte offset where the data starts.

    Raises
    ------
    ScanReadError
        For a missing ``DATA`` line, inconsistent ``FIELDS/SIZE/TYPE/COUNT`` or bad values.
    """
    head = read_bytes(path, MAX_HEADER_BYTES)
    if not head:
        raise ScanReadError(path, "empty file")
    values: dict[str, list[str]] = {}
    pos = 0
    data_offset = -1
    data_kind = ""
    while pos < len(head):
        nl = head.find(b"\n", pos)
        end = len(head) if nl < 0 else nl + 1
        line = head[pos:end].decode("latin-1").strip()
        pos = end
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        key = parts[0].upper()
        if key == "DATA":
            if len(parts) < 2 or parts[1].lower() not in _DATA_KINDS:
                raise ScanReadError(path, f"header: unsupported DATA encoding {line[:60]!r}")
            data_kind = parts[1].lower()
            data_offset = pos if nl >= 0 else len(head)
            break
        if key not in {
            "VERSION",
            "FIELDS",
            "COLUMNS",
            "SIZE",
            "TYPE",
            "COUNT",
            "WIDTH",
            "HEIGHT",
            "VIEWPOINT",
            "POINTS",
        }:
            if not values:
                raise ScanReadError(path, "not a PCD file (unknown first header line)")
            raise ScanReadError(path, f"header: unknown line {line[:60]!r}")
        values["FIELDS" if key == "COLUMNS" else key] = parts[1:]
    if data_offset < 0:
        raise ScanReadError(
            path,
            "header: no DATA line" + (" within the first 1 MiB" if len(head) >= MAX_HEADER_BYTES else ""),
        )
    fields = values.get("FIELDS", [])
    if not fields:
        raise ScanReadError(path, "header: no FIELDS")
    nf = len(fields)
    sizes = _ints(path, "SIZE", values.get("SIZE", []))
    types = [t.upper() for t in values.get("TYPE", [])]
    counts = _ints(path, "COUNT", values["COUNT"]) if "COUNT" in values else [1] * nf
    if not (len(sizes) == len(types) == len(counts) == nf):
        raise ScanReadError(
            path,
            f"header: FIELDS/SIZE/TYPE/COUNT lengths differ ({nf}/{len(sizes)}/{len(types)}/{len(counts)})",
        )
    for f_, s, t, c in zip(fields, sizes, types, counts, strict=True):
        if t not in ("F", "I", "U"):
            raise ScanReadError(path, f"header: field {f_!r} has unknown TYPE {t!r}")
        if s not in ((2, 4, 8) if t == "F" else (1, 2, 4, 8)):
            raise ScanReadError(path, f"header: field {f_!r} has invalid SIZE {s} for TYPE {t}")
        if c < 1:
            raise ScanReadError(path, f"header: field {f_!r} has invalid COUNT {c}")
    height = _ints(path, "HEIGHT", values.get("HEIGHT", ["1"]))
    if "WIDTH" not in values and "POINTS" not in values:
        raise ScanReadError(path, "header: neither WIDTH nor POINTS")
    width = _ints(path, "WIDTH", values["WIDTH"]) if "WIDTH" in values else None
    npts_list = _ints(path, "POINTS", values["POINTS"]) if "POINTS" in values else None
    if (
        len(height) != 1
        or (width is not None and len(width) != 1)
        or (npts_list is not None and len(npts_list) != 1)
    ):
        raise ScanReadError(path, "header: WIDTH, HEIGHT and POINTS take one value each")
    h = height[0]
    w = width[0] if width is not None else npts_list[0] // max(h, 1) if npts_list is not None else 0
    npts = npts_list[0] if npts_list is not None else w * h
    if npts < 0 or w < 0 or h < 0:
        raise ScanReadError(path, f"header: negative size (WIDTH {w}, HEIGHT {h}, POINTS {npts})")
    if w * h != npts:
        raise ScanReadError(path, f"header: WIDTH x HEIGHT = {w} x {h} != POINTS {npts}")
    vp_raw = values.get("VIEWPOINT", ["0", "0", "0", "1", "0", "0", "0"])
    try:
        viewpoint = [float(v) for v in vp_raw]
    except ValueError:
        raise ScanReadError(path, f"header: VIEWPOINT is not numeric ({' '.join(vp_raw)[:60]!r})") from None
    if len(viewpoint) != 7:
        raise ScanReadError(path, f"header: VIEWPOINT has {len(viewpoint)} values, expected 7")
    return PcdHeader(
        version=" ".join(values.get("VERSION", [])),
        fields=fields,
        sizes=sizes,
        types=types,
        counts=counts,
        width=w,
        height=h,
        points=npts,
        viewpoint=viewpoint,
        data=data_kind,
        data_offset=data_offset,
    )


def _unique(names: list[str]) -> list[str]:
    out: list[str] = []
    for n in names:
        key = n or "_"
        k = 0
        while key in out:
            k += 1
            key = f"{n or '_'}__{k}"
        out.append(key)
    return out


def _decode_fields(path: Path, header: PcdHeader) -> dict[str, np.ndarray]:
    """Decode the data into one ``(POINTS, COUNT)`` array per (unique) field name."""
    n = header.points
    names = _unique(header.fields)
    dts = header.dtypes()
    fsize = file_size(path)
    available = fsize - header.data_offset
    out: dict[str, np.ndarray] = {}
    if header.data == "binary":
        if n * header.point_size > available:
            raise ScanReadError(
                path,
                f"truncated: header declares {n} points, file holds {max(available, 0) // header.point_size}",
            )
        dt = np.dtype([(nm, d, (c,)) for nm, d, c in zip(names, dts, header.counts, strict=True)])
        if n * dt.itemsize > available:
            raise ScanReadError(
                path,
                f"truncated: header declares {n} points, file holds {max(available, 0) // max(dt.itemsize, 1)}",
            )
        rows = np.fromfile(path, dtype=dt, count=n, offset=header.data_offset)
        if rows.shape[0] != n:
            raise ScanReadError(path, f"truncated: header declares {n} points, file holds {rows.shape[0]}")
        for nm in names:
            out[nm] = rows[nm].reshape(n, -1)
    elif header.data == "binary_compressed":
        if available < 8:
            raise ScanReadError(path, "truncated: no compressed-size fields after the header")
        cs, us = struct.unpack("<II", read_bytes(path, 8, header.data_offset))
        expected = n * header.point_size
        if us != expected:
            raise ScanReadError(
                path,
                f"binary_compressed: uncompressed size {us} != POINTS {n} x point size {header.point_size}",
            )
        if cs > available - 8:
            raise ScanReadError(path, f"truncated: compressed size {cs} bytes, file holds {available - 8}")
        if us > cs * _LZF_MAX_RATIO + 32:
            raise ScanReadError(
                path, f"binary_compressed: sizes {cs} -> {us} are impossible for LZF (corrupt header)"
            )
        if us == 0:
            raw = bytearray()
        else:
            try:
                raw = lzf_decompress(read_bytes(path, cs, header.data_offset + 8), us)
            except LZFError as exc:
                raise ScanReadError(path, f"binary_compressed: corrupt LZF stream ({exc})") from None
        pos = 0
        for nm, d, c in zip(names, dts, header.counts, strict=True):
            nbytes = n * c * d.itemsize
            out[nm] = np.frombuffer(raw, dtype=d, count=n * c, offset=pos).reshape(n, c)
            pos += nbytes
    else:
        table = parse_rows(path, read_bytes(path), header.data_offset, None, sum(header.counts), "ascii data")
        if table.shape[0] < n:
            raise ScanReadError(path, f"truncated: header declares {n} points, file holds {table.shape[0]}")
        if table.shape[0] > n:
            log.warning("%s: %d rows after the %d declared points ignored", path, table.shape[0] - n, n)
        table = table[:n]
        col = 0
        for nm, c, f_ in zip(names, header.counts, header.fields, strict=True):
            v = table[:, col : col + c]
            col += c
            if f_ in ("rgb", "rgba"):
                out[nm] = _ascii_rgb(v)
            else:
                out[nm] = v  # decimal text kept at float64 (it may carry more digits than SIZE 4)
    return out


def _ascii_rgb(v: np.ndarray) -> np.ndarray:
    """Packed colours from ASCII: PCL writes the uint32 value; old writers the float with those bits."""
    finite = np.isfinite(v)
    vf = np.where(finite, v, 0.0)
    integral = bool(np.all((vf == np.floor(vf)) & (vf >= 0) & (vf < 2**32)))
    if integral:
        return vf.astype(np.uint32)
    return v.astype(np.float32).view(np.uint32)


def _unpack_rgb(col: np.ndarray) -> np.ndarray:
    """``(N, 3)`` uint8 colours from a packed 0xAARRGGBB field (float bits or integer)."""
    v = col[:, 0]
    if v.dtype == np.float32:
        u = v.view(np.uint32)
    elif v.dtype.kind == "f":
        u = v.astype(np.float32).view(np.uint32)
    else:
        u = v.astype(np.uint64).astype(np.uint32)
    return np.stack([(u >> 16) & 0xFF, (u >> 8) & 0xFF, u & 0xFF], axis=1).astype(np.uint8)


@register_reader(".pcd")
@scan_reader
def read_pcd(path: Path, name: str) -> list[Scan]:
    """Read a PCD file as one scan.

    Parameters
    ----------
    path:
        The ``.pcd`` file.
    name:
        Name of the scan.

    Returns
    -------
    list of Scan
        One scan; NaN points dropped and counted, a non-identity viewpoint as pose prior.

    Raises
    ------
    ScanReadError
        For a malformed header, missing x/y/z, truncated data or a corrupt LZF stream.
    """
    header = read_pcd_header(path)
    lower = [f_.lower() for f_ in header.fields]
    for c in ("x", "y", "z"):
        if c not in lower:
            raise ScanReadError(path, f"no {c!r} field (FIELDS {' '.join(header.fields)})")
        if header.counts[lower.index(c)] != 1:
            raise ScanReadError(path, f"field {c!r} has COUNT {header.counts[lower.index(c)]}, expected 1")
    if header.points == 0:
        raise ScanReadError(path, "file holds no points (POINTS 0)")
    cols = _decode_fields(path, header)
    names = _unique(header.fields)
    by_lower = {f_.lower(): names[i] for i, f_ in reversed(list(enumerate(header.fields)))}
    n = header.points
    points = np.empty((n, 3), dtype=np.float64)
    for j, c in enumerate("xyz"):
        points[:, j] = cols[by_lower[c]][:, 0]
    normals = None
    if all(k in by_lower for k in ("normal_x", "normal_y", "normal_z")):
        normals = np.stack(
            [cols[by_lower[k]][:, 0].astype(np.float64) for k in ("normal_x", "normal_y", "normal_z")], 1
        )
    colors = None
    for k in ("rgb", "rgba"):
        if k in by_lower and header.sizes[lower.index(k)] == 4:
            colors = _unpack_rgb(cols[by_lower[k]])
            break
    if colors is None and all(k in by_lower for k in ("r", "g", "b")):
        colors = np.stack([cols[by_lower[k]][:, 0] for k in ("r", "g", "b")], 1)
    intensity = None
    for k in ("intensity", "reflectance"):
        if k in by_lower:
            intensity = cols[by_lower[k]][:, 0].astype(np.float64)
            break
    tx, ty, tz, qw, qx, qy, qz = header.viewpoint
    prior = pose_from_quaternion([qw, qx, qy, qz], [tx, ty, tz], what=f"{path}: VIEWPOINT")
    if is_identity(prior):
        prior = None
    metadata: dict[str, Any] = {
        "format": f"pcd-{header.data}",
        "pcd_version": header.version,
        "fields": list(header.fields),
        "width": header.width,
        "height": header.height,
        "organized": header.height > 1,
        "header_point_count": n,
        "viewpoint": list(header.viewpoint),
    }
    scan = build_scan(
        path,
        name,
        points,
        normals=normals,
        colors=colors,
        intensity=intensity,
        world_from_scan_prior=prior,
        metadata=metadata,
    )
    if header.data != "ascii":  # (decimal text is read at float64 whatever SIZE says)
        warn_coarse_float(path, scan.points, min((cols[by_lower[c]].dtype for c in "xyz"), key=lambda d: d.itemsize))
    log.debug("read %s: %d of %d points (%s)", path, scan.num_points, n, metadata["format"])
    return [scan]


def write_pcd(
    path: str | Path,
    points: np.ndarray,
    normals: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    intensity: np.ndarray | None = None,
    data: Literal["ascii", "binary", "binary_compressed"] = "binary",
    dtype: type[np.floating] | np.dtype | str = np.float32,
    viewpoint: np.ndarray | None = None,
    width: int | None = None,
    height: int | None = None,
) -> Path:
    """Write a point cloud as PCD v0.7, atomically.

    Parameters
    ----------
    path:
        Output file.
    points:
        ``(N, 3)`` coordinates; NaN rows are allowed (invalid pixels of an organised cloud).
    normals, colors, intensity:
        Optional ``normal_x..`` (same type as the coordinates), packed ``rgb`` (float bits, PCL style)
        and ``intensity`` (float32).
    data:
        Encoding: ``"ascii"``, ``"binary"`` or ``"binary_compressed"`` (LZF, structure-of-arrays).
    dtype:
        Coordinate type, float32 (default, PCL's) or float64.
    viewpoint:
        Optional 4x4 sensor pose written as ``VIEWPOINT tx ty tz qw qx qy qz``.
    width, height:
        Organised layout; default ``N x 1``. ``width * height`` must equal N.

    Returns
    -------
    pathlib.Path
        The written path.

    Raises
    ------
    ExportError
        For invalid input or a failed write.
    """
    path = Path(path)
    pts = as_points(points, path)
    n = pts.shape[0]
    if data not in _DATA_KINDS:
        raise ExportError(path, f"unknown PCD DATA encoding {data!r}")
    fdt = np.dtype(dtype)
    if fdt not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise ExportError(path, f"coordinate dtype must be float32 or float64, not {fdt}")
    w = n if width is None else int(width)
    h = 1 if height is None else int(height)
    if width is not None and height is None:
        h = n // w if w else 0
    if w * h != n:
        raise ExportError(path, f"width x height = {w} x {h} != {n} points")
    nrm = as_attribute(normals, n, 3, path, "normals", np.float64)
    col = as_attribute(colors, n, 3, path, "colors", np.uint8)
    inten = as_attribute(intensity, n, 1, path, "intensity", np.float32)
    fdt = fdt.newbyteorder("<")
    columns: list[tuple[str, np.ndarray]] = [(c, pts[:, j].astype(fdt)) for j, c in enumerate("xyz")]
    if nrm is not None:
        columns += [(c, nrm[:, j].astype(fdt)) for j, c in enumerate(("normal_x", "normal_y", "normal_z"))]
    if col is not None:
        packed = (
            (col[:, 0].astype(np.uint32) << 16)
            | (col[:, 1].astype(np.uint32) << 8)
            | col[:, 2].astype(np.uint32)
        )
        columns.append(("rgb", packed.astype("<u4").view("<f4")))
    if inten is not None:
        columns.append(("intensity", inten.astype("<f4")))
    q = np.array([1.0, 0.0, 0.0, 0.0])
    t = np.zeros(3)
    if viewpoint is not None:
        try:
            q, t = matrix_to_quaternion_wxyz(np.asarray(viewpoint, dtype=np.float64))
        except Exception as exc:
            raise ExportError(path, f"invalid viewpoint: {exc}") from None
    vp = " ".join(repr(float(v)) for v in (*t, *q))
    header = "\n".join(
        [
            "# .PCD v0.7 - Point Cloud Data file format",
            "VERSION 0.7",
            "FIELDS " + " ".join(c for c, _ in columns),
            "SIZE " + " ".join(str(a.dtype.itemsize) for _, a in columns),
            "TYPE " + " ".join("F" for _ in columns),
            "COUNT " + " ".join("1" for _ in columns),
            f"WIDTH {w}",
            f"HEIGHT {h}",
            f"VIEWPOINT {vp}",
            f"POINTS {n}",
            f"DATA {data}",
            "",
        ]
    ).encode("ascii")
    with atomic_write(path) as tmp, open(tmp, "wb") as f:
        f.write(header)
        if data == "binary":
            rows = np.empty(n, dtype=np.dtype([(c, a.dtype) for c, a in columns]))
            for c, a in columns:
                rows[c] = a
            rows.tofile(f)
        elif data == "binary_compressed":
            raw = b"".join(a.tobytes() for _, a in columns)
            comp = lzf_compress(raw)
            f.write(struct.pack("<II", len(comp), len(raw)))
            f.write(comp)
        else:
            table = np.empty((n, len(columns)), dtype=np.float64)
            fmts = []
            for j, (c, a) in enumerate(columns):
                if c == "rgb":
                    table[:, j] = a.view("<u4")
                    fmts.append("%d")
                else:
                    table[:, j] = a
                    fmts.append("%.9g" if a.dtype.itemsize == 4 else "%.17g")
            np.savetxt(f, table, fmt=fmts, delimiter=" ", newline="\n")
    log.debug("wrote %s: %d points (pcd %s)", path, n, data)
    return path
