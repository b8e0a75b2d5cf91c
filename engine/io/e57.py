"""E57 (ASTM E2807) reader and writer, via ``pye57`` / libE57.

Every ``data3D`` entry becomes one scan, named ``name`` for the first and ``name#i`` for the others.
Points are returned in the scan's own frame (the raw ``cartesianX/Y/Z`` or spherical coordinates,
never transformed); the stored ``pose`` (quaternion ``w x y z`` plus translation) becomes
``world_from_scan_prior``. Points flagged by ``cartesianInvalidState`` / ``sphericalInvalidState`` are
dropped and counted with the NaN ones. Before anything is allocated the declared record count is
checked against the smallest number of bits a record can occupy, so a corrupt count fails fast.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from engine.core.errors import ExportError, ScanReadError
from engine.core.scan import Scan
from engine.io._common import (
    PROGRESS_BYTES,
    as_attribute,
    as_points,
    atomic_write,
    build_scan,
    file_size,
    matrix_to_quaternion_wxyz,
    pose_from_quaternion,
    scan_reader,
)
from engine.io.registry import register_reader

if TYPE_CHECKING:
    from engine.core.progress import Progress

log = logging.getLogger(__name__)

_CARTESIAN = ("cartesianX", "cartesianY", "cartesianZ")
_SPHERICAL = ("sphericalRange", "sphericalAzimuth", "sphericalElevation")
_COLORS = ("colorRed", "colorGreen", "colorBlue")
#: numpy buffer type of every field read.
_BUFFER_TYPES = {
    **dict.fromkeys(_CARTESIAN, "d"),
    **dict.fromkeys(_SPHERICAL, "d"),
    "intensity": "f",
    **dict.fromkeys(_COLORS, "d"),  # integer (8/16-bit) or float (0..1) nodes alike
    "cartesianInvalidState": "b",
    "sphericalInvalidState": "b",
    "rowIndex": "q",  # int64 (pye57 reads integers into b, B, h, H, l, L or q buffers; q holds any index)
    "columnIndex": "q",
}
_GRID = ("rowIndex", "columnIndex")
#: point records read per call into libE57's buffers (a chunk's copy is the memory beyond the scan's arrays)
CHUNK_RECORDS = 1 << 20


def _pye57() -> tuple[Any, Any]:
    import pye57
    from pye57 import libe57

    return pye57, libe57


def _min_record_bits(prototype: Any, libe57: Any) -> int:
    """A lower bound of the bits one point record occupies in the binary section."""
    from pye57.utils import get_node

    proto = libe57.StructureNode(prototype)
    bits = 0
    for i in range(proto.childCount()):
        child_name = proto.get(i).elementName()
        try:
            node = get_node(proto, child_name)
        except Exception:  # an unusual node type: count nothing for it
            continue
        if isinstance(node, libe57.FloatNode):
            bits += 32 if node.precision() == libe57.E57_SINGLE else 64
        elif isinstance(node, libe57.IntegerNode | libe57.ScaledIntegerNode):
            span = int(node.maximum()) - int(node.minimum())
            bits += max(span, 0).bit_length()
    return bits


def _scalar(node: Any, key: str) -> float | None:
    try:
        if not node.isDefined(key):
            return None
        return float(node[key].value())
    except Exception:
        return None


def _read_pose(header_node: Any, what: str) -> tuple[np.ndarray | None, dict[str, Any]]:
    if not header_node.isDefined("pose"):
        return None, {}
    pose = header_node["pose"]
    q = [1.0, 0.0, 0.0, 0.0]
    t = [0.0, 0.0, 0.0]
    if pose.isDefined("rotation"):
        rot = pose["rotation"]
        q = [_scalar(rot, k) for k in ("w", "x", "y", "z")]  # type: ignore[misc]
    if pose.isDefined("translation"):
        tr = pose["translation"]
        t = [_scalar(tr, k) for k in ("x", "y", "z")]  # type: ignore[misc]
    if any(v is None for v in (*q, *t)):
        log.warning("%s: incomplete pose ignored", what)
        return None, {"pose_ignored": "incomplete"}
    T = pose_from_quaternion(q, t, what=what)
    md: dict[str, Any] = {"e57_pose_quaternion_wxyz": q, "e57_pose_translation": t}
    if T is None:
        md["pose_ignored"] = "invalid"
    return T, md


def _color_max(header_node: Any) -> float | None:
    if not header_node.isDefined("colorLimits"):
        return None
    lim = header_node["colorLimits"]
    vals = [_scalar(lim, k) for k in ("colorRedMaximum", "colorGreenMaximum", "colorBlueMaximum")]
    finite = [v for v in vals if v is not None and math.isfinite(v)]
    return max(finite) if finite else None


@register_reader(".e57")
@scan_reader
def read_e57(path: Path, name: str) -> list[Scan]:
    """Read every scan of an E57 file.

    Parameters
    ----------
    path:
        The ``.e57`` file.
    name:
        Base name: the first scan gets it, scan ``i > 0`` gets ``f"{name}#{i}"``.

    Returns
    -------
    list of Scan
        One scan per ``data3D`` entry that has valid points (empty ones are skipped with a warning),
        with scan-local points and the stored pose as ``world_from_scan_prior``.

    Raises
    ------
    ScanReadError
        For a file libE57 rejects (bad signature, checksum, XML), no scans, a scan without cartesian or
        spherical coordinates, a corrupt record count or no valid points at all.
    """
    scans = list(iter_e57(path, name))
    if not scans:
        raise ScanReadError(path, "none of the scans has valid points")
    return scans


def iter_e57(path: Path, name: str, index: int | None = None, progress: Progress | None = None) -> Iterator[Scan]:
    """The scans of an E57 file one at a time, as :func:`read_e57` names and checks them (only the scan at
    position ``index`` when given), so that a file of many large scans never needs to fit in memory.
    ``progress``: the read of a big file reports each scan's progress and can be cancelled between chunks.
    Exceptions other than ``ScanReadError`` are the caller's to wrap (``engine.io.iter_scan_file``)."""
    pye57, libe57 = _pye57()
    fsize = file_size(path)
    if fsize == 0:
        raise ScanReadError(path, "empty file")
    with open(path, "rb") as f:
        if f.read(8) != b"ASTM-E57":
            raise ScanReadError(path, "not an E57 file (missing 'ASTM-E57' signature)")
    try:
        e57 = pye57.E57(str(path))
    except Exception as exc:
        raise ScanReadError(path, f"libE57 cannot open the file ({exc})") from exc
    try:
        count = e57.scan_count
        if count == 0:
            raise ScanReadError(path, "file holds no data3D scans")
        if index is not None and not 0 <= index < count:
            raise ScanReadError(path, f"the file holds {count} scans, none at position {index}")
        for i in range(count) if index is None else [index]:
            scan_name = name if i == 0 else f"{name}#{i}"
            scan = _read_one(path, scan_name, i, e57, libe57, fsize, progress)
            if scan.num_points == 0:
                log.warning("%s: scan %d (%s) has no valid points; skipped", path, i, scan_name)
                continue
            yield scan
    finally:
        e57.close()


def _read_records(path: Path, index: int, scan_name: str, e57: Any, libe57: Any, header: Any, wanted: list[str],
                  n: int, progress: Progress | None, fsize: int) -> dict[str, np.ndarray]:
    """The ``wanted`` fields of a scan's ``n`` point records, read :data:`CHUNK_RECORDS` at a time: a file of
    at least :data:`PROGRESS_BYTES` shows how far the scan's read is, and a cancel stops it between chunks."""
    chunk = min(n, CHUNK_RECORDS)
    data = {fld: np.empty(n, dtype=_BUFFER_TYPES[fld]) for fld in wanted}
    bufs = {fld: np.empty(chunk, dtype=_BUFFER_TYPES[fld]) for fld in wanted}
    buffers = libe57.VectorSourceDestBuffer()
    for fld in wanted:
        buffers.append(libe57.SourceDestBuffer(e57.image_file, fld, bufs[fld], chunk, True, True))
    reader = header.points.reader(buffers)
    done, shown = 0, -1
    try:
        while done < n:
            got = int(reader.read())
            if got <= 0:
                break
            if done + got > n:
                raise ScanReadError(path, f"scan {index} declares {n} points but holds more (corrupt)")
            for fld in wanted:
                data[fld][done:done + got] = bufs[fld][:got]
            done += got
            if progress is not None:
                progress.check()
                if fsize >= PROGRESS_BYTES and 100 * done // n > shown:
                    shown = int(100 * done // n)
                    progress.message(f"{path.name}: {scan_name} {shown} %")
    finally:
        reader.close()
    if done != n:
        raise ScanReadError(path, f"truncated: scan {index} declares {n} points, file holds {done}")
    return data


def _read_one(path: Path, scan_name: str, index: int, e57: Any, libe57: Any, fsize: int,
              progress: Progress | None = None) -> Scan:
    header = e57.get_header(index)
    node = header.node
    fields = set(header.point_fields)
    n = int(header.point_count)
    if n < 0:
        raise ScanReadError(path, f"scan {index}: negative point count")
    if set(_CARTESIAN) <= fields:
        coords, invalid_field = _CARTESIAN, "cartesianInvalidState"
    elif set(_SPHERICAL) <= fields:
        coords, invalid_field = _SPHERICAL, "sphericalInvalidState"
    else:
        raise ScanReadError(
            path, f"scan {index}: no cartesian or spherical coordinates (fields {sorted(fields)})"
        )
    bits = _min_record_bits(header.points.prototype(), libe57)
    limit = fsize * 8 // bits if bits else fsize * 64
    if n > limit:
        raise ScanReadError(path, f"scan {index}: declares {n} points, more than the file can hold (corrupt)")
    wanted = [*coords]
    if "intensity" in fields:
        wanted.append("intensity")
    has_colors = set(_COLORS) <= fields
    if has_colors:
        wanted += list(_COLORS)
    if invalid_field in fields:
        wanted.append(invalid_field)
    gridded = set(_GRID) <= fields
    if gridded:
        wanted += list(_GRID)
    data: dict[str, np.ndarray] = {}
    if n:
        data = _read_records(path, index, scan_name, e57, libe57, header, wanted, n, progress, fsize)
    else:
        data = {fld: np.empty(0, dtype=_BUFFER_TYPES[fld]) for fld in wanted}
    if coords is _CARTESIAN:
        points = np.stack([data[c] for c in _CARTESIAN], axis=1)
    else:
        from pye57.utils import convert_spherical_to_cartesian

        points = convert_spherical_to_cartesian(np.stack([data[c] for c in _SPHERICAL], axis=1))
    invalid_count = 0
    if invalid_field in data:
        valid = data[invalid_field] == 0
        invalid_count = int(valid.size - int(valid.sum()))
        if invalid_count:
            points = np.where(valid[:, None], points, np.nan)  # dropped (and counted) by build_scan
    colors = None
    if has_colors:
        c = np.nan_to_num(np.stack([data[k] for k in _COLORS], axis=1), nan=0.0, posinf=0.0, neginf=0.0)
        cmax = _color_max(node)
        if cmax is None or cmax <= 0:  # no colorLimits: guess the range from the values
            vmax = float(c.max()) if c.size else 0.0
            cmax = 1.0 if vmax <= 1.0 else (255.0 if vmax <= 255.0 else 65535.0)
        colors = np.clip(np.rint(c * (255.0 / cmax)), 0, 255).astype(np.uint8)
    prior, pose_md = _read_pose(node, f"{path} scan {index} pose")
    grid = None
    grid_md: dict[str, Any] = {}
    if gridded:
        grid = np.stack([data["rowIndex"], data["columnIndex"]], axis=1)
        if grid.size and (grid.min() < 0 or grid.max() > 10_000_000):
            log.warning("%s scan %d: row/column indices out of range; grid ignored", path, index)
            grid = None
        elif grid.size:
            shape = [int(grid[:, 0].max()) + 1, int(grid[:, 1].max()) + 1]
            bounds = node["indexBounds"] if node.isDefined("indexBounds") else None
            for j, k in enumerate(("rowMaximum", "columnMaximum")):
                v = None if bounds is None else _scalar(bounds, k)
                if v is not None and shape[j] <= v + 1 <= 10_000_001:
                    shape[j] = int(v) + 1  # the grid's size, with its empty rows and columns
            grid_md["grid_shape"] = shape
    metadata: dict[str, Any] = {
        "format": "e57",
        "header_point_count": n,
        "e57_fields": sorted(fields),
        "coordinates": "cartesian" if coords is _CARTESIAN else "spherical",
        "e57_invalid_state_points": invalid_count,
        **pose_md,
        **grid_md,
    }
    for key in ("name", "guid", "description"):
        try:
            if node.isDefined(key):
                metadata[f"e57_{key}"] = str(node[key].value())
        except Exception:
            pass
    scan = build_scan(
        path,
        scan_name,
        points,
        colors=colors,
        intensity=data.get("intensity"),
        world_from_scan_prior=prior,
        index_in_file=index,
        metadata=metadata,
        grid=grid,
    )
    # build_scan counted the invalid-state points among the NaN ones.
    log.debug("read %s scan %d: %d of %d points", path, index, scan.num_points, n)
    return scan


def write_e57(path: str | Path, scans: Sequence[Sequence[Any]]) -> Path:
    """Write several scans with their poses into one E57 file, atomically.

    pye57 stores coordinates as float32, so pass scan-local coordinates (small numbers) and the pose.

    Parameters
    ----------
    path:
        Output file.
    scans:
        One entry per scan: ``(points_local, world_from_scan, colors, intensity, name)``; trailing items
        may be omitted and any of the last four may be ``None`` (identity pose, no colours, no intensity,
        ``"scan <i>"``). An optional sixth item, a boolean ``(N,)`` mask, marks invalid points (written
        with ``cartesianInvalidState = 2``); an optional seventh, ``(N, 2)`` (row, column) indices, makes the
        scan structured (``rowIndex``/``columnIndex``, with its ``indexBounds``).

    Returns
    -------
    pathlib.Path
        The written path.

    Raises
    ------
    ExportError
        For invalid input or a failed write.
    """
    pye57, _ = _pye57()
    path = Path(path)
    if not scans:
        raise ExportError(path, "no scans to write")
    prepared = []
    for i, entry in enumerate(scans):
        items = list(entry) + [None] * (7 - len(entry))
        pts_in, pose, colors, intensity, scan_name, invalid, grid = items[:7]
        pts = as_points(pts_in, path)
        n = pts.shape[0]
        if n == 0:
            raise ExportError(path, f"scan {i} has no points")
        mask = None if invalid is None else np.asarray(invalid, dtype=bool).reshape(n)
        good = np.ones(n, dtype=bool) if mask is None else ~mask
        if not good.any():
            raise ExportError(path, f"scan {i} has no valid point")
        if not np.isfinite(pts[good]).all():
            raise ExportError(path, f"scan {i} has NaN/inf coordinates not flagged invalid")
        if mask is not None and mask.any():
            pts = pts.copy()
            pts[mask] = pts[good][0]  # keep invalid records inside the valid bounds
        data: dict[str, np.ndarray] = {
            "cartesianX": pts[:, 0].copy(),
            "cartesianY": pts[:, 1].copy(),
            "cartesianZ": pts[:, 2].copy(),
        }
        col = as_attribute(colors, n, 3, path, "colors", np.uint8)
        if col is not None:
            data["colorRed"], data["colorGreen"], data["colorBlue"] = (col[:, j].copy() for j in range(3))
        inten = as_attribute(intensity, n, 1, path, "intensity", np.float64)
        if inten is not None:
            data["intensity"] = inten
        if mask is not None:
            data["cartesianInvalidState"] = np.where(mask, 2, 0).astype(np.int8)
        if grid is not None:
            g = np.asarray(grid)
            if g.shape != (n, 2) or not np.issubdtype(g.dtype, np.integer) or (g.size and (g.min() < 0 or g.max() > 65535)):
                raise ExportError(path, f"scan {i}: grid indices must be ({n}, 2) integers in 0..65535")
            data["rowIndex"], data["columnIndex"] = (g[:, j].astype(np.uint16) for j in range(2))
        if pose is None:
            q, t = np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3)
        else:
            try:
                q, t = matrix_to_quaternion_wxyz(np.asarray(pose, dtype=np.float64))
            except Exception as exc:
                raise ExportError(path, f"scan {i}: invalid pose ({exc})") from None
        prepared.append((data, q, t, str(scan_name) if scan_name is not None else f"scan {i}"))
    with atomic_write(path) as tmp:
        tmp.unlink()  # libE57 creates the file itself
        writer = pye57.E57(str(tmp), mode="w")
        try:
            for data, q, t, scan_name in prepared:
                writer.write_scan_raw(data, name=scan_name, rotation=q, translation=t)
        except Exception as exc:
            raise ExportError(path, f"pye57 failed: {exc}") from exc
        finally:
            writer.close()
    log.debug("wrote %s: %d scans", path, len(prepared))
    return path
