"""LAS / LAZ reader and writer (via ``laspy``; LAZ through its ``lazrs`` backend).

Coordinates are the scaled values (``X * scale + offset``) as float64, so survey coordinates (UTM
eastings of 500 000 m, northings of 5 000 000 m) keep their millimetre digits; the header scales and
offsets are recorded in ``metadata``. Intensity and RGB (16-bit in LAS, also 8-bit values written by
some tools; see :func:`engine.io._common.colors_to_uint8`) are kept when the point format has them.
Points are read in chunks, so a corrupt point count never allocates more than the data holds.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from engine.core.errors import ExportError, ScanReadError
from engine.core.scan import Scan
from engine.core.units import units_from_las_vlrs
from engine.io._common import as_attribute, as_points, atomic_write, build_scan, file_size, scan_reader
from engine.io.registry import register_reader

log = logging.getLogger(__name__)

#: Points decoded per chunk.
_CHUNK_POINTS = 2_000_000


def _laspy() -> Any:
    try:
        import laspy
    except ImportError as exc:  # pragma: no cover - laspy is a hard dependency
        raise RuntimeError("laspy is not installed") from exc
    return laspy


#: Size of a VLR header (the record data follows it).
_VLR_HEADER_BYTES = 54


#: Smallest possible compressed LAZ chunk: its first point is stored raw (point format 0: 20 bytes).
_MIN_CHUNK_BYTES = 20
_LASZIP_USER_ID = b"laszip encoded"
_LASZIP_RECORD_ID = 22204


def _precheck_header(path: Path, fsize: int) -> bool:
    """Check the header fields that laspy and lazrs trust blindly; return whether LAZ may run in parallel.

    laspy loops over the declared number of VLRs even past the end of the file, so a corrupt count
    (up to 2**32) would hang; the VLRs must fit between the header and the point data. lazrs allocates
    the LAZ chunk table from its declared chunk count before reading it, and a failed Rust allocation
    aborts the whole process, so the count is bounded by the bytes the chunks can occupy; the parallel
    decompressor also allocates each chunk's declared byte count, so it is only used when the chunk
    table has been read and is consistent with the file.
    """
    with open(path, "rb") as f:
        head = f.read(227)
        if head[:4] != b"LASF":
            raise ScanReadError(path, "not a LAS file (missing 'LASF' signature)")
        if len(head) < 227:
            raise ScanReadError(path, f"truncated: LAS header needs 227 bytes, file holds {len(head)}")
        _check_header_block(path, head, fsize)
        header_size, offset_to_points, n_vlrs = struct.unpack_from("<HII", head, 94)
        if not head[104] & 0xC0:
            return False  # uncompressed points
        laszip_vlr = _find_laszip_vlr(f, header_size, n_vlrs, offset_to_points)
        return _check_chunk_table(path, f, fsize, offset_to_points, laszip_vlr)


def _find_laszip_vlr(f: Any, header_size: int, n_vlrs: int, end: int) -> bytes | None:
    pos = header_size
    for _ in range(n_vlrs):
        f.seek(pos)
        vh = f.read(_VLR_HEADER_BYTES)
        if len(vh) < _VLR_HEADER_BYTES:
            return None
        user_id = vh[2:18].split(b"\0")[0]
        record_id, length = struct.unpack_from("<HH", vh, 18)
        if user_id == _LASZIP_USER_ID and record_id == _LASZIP_RECORD_ID:
            data = f.read(length)
            return data if len(data) == length else None
        pos += _VLR_HEADER_BYTES + length
        if pos > end:
            return None
    return None


def _check_chunk_table(
    path: Path, f: Any, fsize: int, offset_to_points: int, laszip_vlr: bytes | None
) -> bool:
    if offset_to_points + 8 > fsize:
        raise ScanReadError(path, "truncated: LAZ point data missing")
    f.seek(offset_to_points)
    (table_offset,) = struct.unpack("<q", f.read(8))
    if table_offset == -1 and fsize >= 8:  # written by a streaming writer: the offset is at the end
        f.seek(fsize - 8)
        (table_offset,) = struct.unpack("<q", f.read(8))
    if not offset_to_points + 8 <= table_offset <= fsize - 8:
        raise ScanReadError(path, f"corrupt LAZ: chunk table offset {table_offset} outside the file")
    f.seek(table_offset)
    _version, n_chunks = struct.unpack("<II", f.read(8))
    data_start = offset_to_points + 8
    region = table_offset - data_start
    max_chunks = region // _MIN_CHUNK_BYTES + 1
    if n_chunks > max_chunks:
        raise ScanReadError(
            path, f"corrupt LAZ: chunk table declares {n_chunks} chunks, at most {max_chunks} fit"
        )
    if laszip_vlr is None:
        return False
    import lazrs

    try:
        vlr = lazrs.LazVlr(laszip_vlr)
        f.seek(offset_to_points)
        table = lazrs.read_chunk_table(f, vlr)
    except Exception as exc:
        raise ScanReadError(path, f"corrupt LAZ chunk table ({exc})") from exc
    items = _laszip_items(laszip_vlr)
    starts = [data_start]
    if table is not None:
        total = 0
        for _points, nbytes in table:
            if nbytes <= 0 or total + nbytes > region:
                raise ScanReadError(path, "corrupt LAZ: chunk table byte counts exceed the point data")
            total += nbytes
            starts.append(data_start + total)
        starts.pop()
        sizes = [int(nb) for _, nb in table]
    else:
        sizes = [region]
    layers = _layer_count(items)
    if layers:
        record = sum(size for _, size in items)
        for chunk_start, chunk_bytes in zip(starts, sizes, strict=False):
            _check_layers(path, f, chunk_start, chunk_bytes, record, layers)
    return table is not None


def _laszip_items(record_data: bytes) -> list[tuple[int, int]]:
    """``(item type, item size)`` of the laszip VLR (``[]`` if it is too short)."""
    if len(record_data) < 34:
        return []
    (n_items,) = struct.unpack_from("<H", record_data, 32)
    items = []
    for k in range(n_items):
        off = 34 + 6 * k
        if off + 6 > len(record_data):
            break
        typ, size, _ver = struct.unpack_from("<HHH", record_data, off)
        items.append((typ, size))
    return items


#: Layers per item of the LAS 1.4 "layered" compression (point formats 6-10); Byte14 has one per byte.
_LAYERS = {10: 9, 11: 1, 12: 2, 13: 1}


def _layer_count(items: list[tuple[int, int]]) -> int:
    if not any(typ in _LAYERS or typ == 14 for typ, _ in items):
        return 0
    return sum(_LAYERS.get(typ, size if typ == 14 else 0) for typ, size in items)


def _check_layers(path: Path, f: Any, chunk_start: int, chunk_bytes: int, record: int, layers: int) -> None:
    """Check that a layered chunk's declared layer sizes fit in the chunk (lazrs allocates them first)."""
    f.seek(chunk_start + record)
    head = f.read(4 + 4 * layers)
    if len(head) < 4 + 4 * layers:
        raise ScanReadError(path, "truncated: LAZ chunk header incomplete")
    sizes = struct.unpack_from(f"<{layers}I", head, 4)
    if record + len(head) + sum(sizes) > chunk_bytes:
        raise ScanReadError(
            path, f"corrupt LAZ: layer sizes ({sum(sizes)} bytes) exceed the {chunk_bytes}-byte chunk"
        )


def _check_header_block(path: Path, head: bytes, fsize: int) -> None:
    major, minor = head[24], head[25]
    if major != 1 or minor > 4:
        raise ScanReadError(path, f"unsupported LAS version {major}.{minor}")
    header_size, offset_to_points, n_vlrs = struct.unpack_from("<HII", head, 94)
    point_format = head[104] & 0x3F
    if point_format > 10:
        raise ScanReadError(path, f"unsupported LAS point format {point_format}")
    if header_size < 227 or header_size > fsize:
        raise ScanReadError(path, f"corrupt header: header size {header_size} (file {fsize} bytes)")
    if offset_to_points < header_size or offset_to_points > fsize:
        raise ScanReadError(
            path, f"corrupt header: offset to point data {offset_to_points} (file {fsize} bytes)"
        )
    if header_size + n_vlrs * _VLR_HEADER_BYTES > offset_to_points:
        raise ScanReadError(
            path,
            f"corrupt header: {n_vlrs} VLRs cannot fit in the {offset_to_points - header_size} bytes before the points",
        )


@register_reader(".las", ".laz")
@scan_reader
def read_las(path: Path, name: str) -> list[Scan]:
    """Read a LAS or LAZ file as one scan.

    Parameters
    ----------
    path:
        The ``.las``/``.laz`` file.
    name:
        Name of the scan.

    Returns
    -------
    list of Scan
        One scan with float64 points and, when present, intensity and colours.

    Raises
    ------
    ScanReadError
        For a file that is not LAS, a truncated point block or a corrupt LAZ stream.
    """
    laspy = _laspy()
    fsize = file_size(path)
    if fsize < 4:
        raise ScanReadError(path, "empty file" if fsize == 0 else "file too short for a LAS header")
    parallel = _precheck_header(path, fsize)
    backend = laspy.LazBackend.LazrsParallel if parallel else laspy.LazBackend.Lazrs
    try:
        xs, intens, rgbs, metadata = _decode(path, laspy, backend, fsize)
    except UnicodeDecodeError:
        raise ScanReadError(path, "corrupt header: a VLR name is not text") from None
    except ValueError as exc:
        if "multiple of element size" in str(exc):
            raise ScanReadError(
                path, "corrupt header: point record length does not match the point format"
            ) from None
        raise
    except Exception as exc:
        if type(exc).__name__ == "LazrsError":
            raise ScanReadError(path, f"corrupt LAZ point data ({exc})") from exc
        raise
    points = np.concatenate(xs) if xs else np.empty((0, 3))
    intensity = np.concatenate(intens) if intens else None
    colors = np.concatenate(rgbs) if rgbs else None
    scan = build_scan(path, name, points, colors=colors, intensity=intensity, metadata=metadata)
    log.debug("read %s: %d points (%s)", path, scan.num_points, metadata["format"])
    return [scan]


def _decode(
    path: Path, laspy: Any, backend: Any, fsize: int
) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray], dict[str, Any]]:
    """Decode the points chunk by chunk: ``(xyz chunks, intensity chunks, rgb chunks, metadata)``."""
    with laspy.open(path, read_evlrs=False, laz_backend=backend, encoding_errors="replace") as reader:
        header = reader.header
        count = int(header.point_count)
        fmt = header.point_format
        compressed = bool(getattr(header, "are_points_compressed", path.suffix.lower() == ".laz"))
        if count < 0:
            raise ScanReadError(path, f"header: negative point count {count}")
        if not compressed:
            needed = int(header.offset_to_point_data) + count * int(fmt.size)
            if needed > fsize:
                holds = max(fsize - int(header.offset_to_point_data), 0) // max(int(fmt.size), 1)
                raise ScanReadError(path, f"truncated: header declares {count} points, file holds {holds}")
        dims = set(fmt.dimension_names)
        has_rgb = {"red", "green", "blue"} <= dims
        xs: list[np.ndarray] = []
        intens: list[np.ndarray] = []
        rgbs: list[np.ndarray] = []
        got = 0
        while got < count:
            want = min(_CHUNK_POINTS, count - got)
            chunk = reader.read_points(want)
            m = len(chunk)
            if m == 0:
                break
            xyz = np.empty((m, 3), dtype=np.float64)
            xyz[:, 0] = chunk.x
            xyz[:, 1] = chunk.y
            xyz[:, 2] = chunk.z
            xs.append(xyz)
            intens.append(np.asarray(chunk.intensity, dtype=np.float32))
            if has_rgb:
                rgbs.append(np.stack([np.asarray(chunk[c]) for c in ("red", "green", "blue")], axis=1))
            got += m
            if m < want:
                break
        if got < count:
            raise ScanReadError(path, f"truncated: header declares {count} points, file holds {got}")
        kind = "laz" if compressed else "las"
        metadata: dict[str, Any] = {
            "format": f"{kind}-{header.version}",
            "las_version": str(header.version),
            "point_format": int(fmt.id),
            "header_point_count": count,
            "scales": [float(v) for v in header.scales],
            "offsets": [float(v) for v in header.offsets],
            "header_mins": [float(v) for v in header.mins],
            "header_maxs": [float(v) for v in header.maxs],
        }
        units = units_from_las_vlrs(header.vlrs)  # the linear unit of the file's coordinate reference system
        if units is not None:
            metadata["units"] = units
    return xs, intens, rgbs, metadata


def write_las(
    path: str | Path,
    points: np.ndarray,
    intensity: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    point_source_id: int | np.ndarray | None = None,
    scale: float | Sequence[float] = 0.001,
    offset: Sequence[float] | None = None,
    version: str = "1.2",
    compress: bool | None = None,
) -> Path:
    """Write a LAS/LAZ file, atomically.

    Parameters
    ----------
    path:
        Output file; ``.laz`` compresses unless ``compress`` says otherwise.
    points:
        ``(N, 3)`` coordinates (stored as ``int32 * scale + offset``).
    intensity:
        Optional ``(N,)`` intensity, clipped to 0..65535.
    colors:
        Optional ``(N, 3)`` colours (8-bit, written as 16-bit ``c * 257``); selects point format 2
        (LAS 1.2) or 7 (LAS 1.4), else 0 or 6.
    point_source_id:
        Optional scalar or ``(N,)`` point source id.
    scale:
        Coordinate resolution (default 1 mm), scalar or per axis.
    offset:
        Coordinate offset; default the floor of the minimum (keeps big survey coordinates in range).
    version:
        ``"1.2"`` or ``"1.4"``.
    compress:
        Force LAZ compression on or off.

    Returns
    -------
    pathlib.Path
        The written path.

    Raises
    ------
    ExportError
        For invalid input, coordinates outside the int32 range of the scale/offset, or a failed write.
    """
    laspy = _laspy()
    path = Path(path)
    pts = as_points(points, path)
    n = pts.shape[0]
    if not np.isfinite(pts).all():
        raise ExportError(path, "LAS cannot store NaN/inf coordinates")
    col = as_attribute(colors, n, 3, path, "colors", np.uint8)
    inten = as_attribute(intensity, n, 1, path, "intensity", np.float64)
    if version not in ("1.2", "1.4"):
        raise ExportError(path, f"unsupported LAS version {version!r}")
    point_format = (2 if version == "1.2" else 7) if col is not None else (0 if version == "1.2" else 6)
    header = laspy.LasHeader(point_format=point_format, version=version)
    scales = np.broadcast_to(np.asarray(scale, dtype=np.float64), (3,)).copy()
    if not (np.isfinite(scales).all() and (scales > 0).all()):
        raise ExportError(path, f"invalid scale {scale!r}")
    if offset is not None:
        offs = np.asarray(offset, dtype=np.float64).reshape(3)
    else:
        offs = np.floor(pts.min(axis=0)) if n else np.zeros(3)
    ints = np.rint((pts - offs) / scales)
    if n and (ints.min() < -(2**31) or ints.max() > 2**31 - 1):
        raise ExportError(path, "coordinates do not fit int32 with this scale/offset")
    header.scales = scales
    header.offsets = offs
    las = laspy.LasData(header)
    las.x = pts[:, 0]
    las.y = pts[:, 1]
    las.z = pts[:, 2]
    if inten is not None:
        las.intensity = np.clip(np.rint(inten), 0, 65535).astype(np.uint16)
    if col is not None:
        c16 = col.astype(np.uint16) * 257
        las.red = c16[:, 0]
        las.green = c16[:, 1]
        las.blue = c16[:, 2]
    if point_source_id is not None:
        psid = np.broadcast_to(np.asarray(point_source_id), (n,))
        las.point_source_id = psid.astype(np.uint16)
    do_compress = path.suffix.lower() == ".laz" if compress is None else bool(compress)
    with atomic_write(path) as tmp:
        try:
            las.write(str(tmp), do_compress=do_compress)
        except OSError:
            raise
        except Exception as exc:
            raise ExportError(path, f"laspy failed: {exc}") from exc
    log.debug("wrote %s: %d points (LAS %s, format %d)", path, n, version, point_format)
    return path
