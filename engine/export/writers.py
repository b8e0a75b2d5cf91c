"""Streaming writers: each takes the points scan by scan, chunk by chunk, into a temporary file that
:class:`Staging` renames onto the final name only when the whole export succeeded.

* :class:`PlyWriter`: binary little-endian PLY. The header is written first with a fixed size; the vertex
  count (unknown while decimating) is patched in at the end, the header's last comment line absorbing the
  difference in digits, so the vertex data is written once, in one pass. The scans' unit is the header
  comment ``units: <label>``.
* :class:`LasWriter`: LAS/LAZ through laspy's chunked writer (``laspy.open(..., mode="w")``), scan id in
  ``point_source_id``, integer coordinates with the request's scale and an offset chosen from the data.
  The scans' unit is recorded as a local CRS (GeoTIFF keys for LAS 1.2, WKT for LAS 1.4).
* :class:`E57Writer`: libE57 (through pye57's bindings) with double-precision coordinates: one ``data3D``
  per scan in scan-local coordinates with the scan's pose, and optionally one merged ``data3D`` in world
  coordinates (spooled to a scratch file while the per-scan ones are written: libE57 allows a single open
  writer per file). Coordinates and pose translations are in metres (ASTM E2807), converted from the
  scans' unit.

See :mod:`engine.core.units` for how each format records the unit.
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from engine import __version__
from engine.core.errors import ExportError
from engine.core.fileio import file_mode
from engine.core.units import LengthUnit, las_crs_vlrs, local_cs_wkt, ply_units_comment

log = logging.getLogger(__name__)

SOFTWARE = f"Wednesday {__version__}"


@dataclass
class Chunk:
    """A run of points of one scan: world and scan-local coordinates and the attributes in step."""

    scan_id: int
    world: np.ndarray  # (n, 3) float64
    local: np.ndarray  # (n, 3) float64
    colors: np.ndarray | None  # (n, 3) uint8
    intensity: np.ndarray | None  # (n,) float32
    #: (n, 2) row and column in the scanner's grid (structured scans), or None
    grid: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.world.shape[0])


@dataclass
class ScanStart:
    """What a writer learns when a scan begins."""

    name: str
    scan_id: int
    world_from_scan: np.ndarray
    #: LAS intensity = round(intensity * factor), clipped to 0..65535 (65535 for scans with values in 0..1)
    intensity_factor: float = 1.0
    #: (rows, columns) of a structured scan's grid (its chunks carry each point's cell), or None
    grid_shape: tuple[int, int] | None = None


class Staging:
    """Temporary files next to their final names; :meth:`commit` renames them all, :meth:`discard` removes
    them. Scratch files (never renamed) are removed either way."""

    def __init__(self) -> None:
        self._pending: list[tuple[Path, Path]] = []
        self._scratch: list[Path] = []

    def temp_for(self, final: Path, scratch: bool = False) -> Path:
        """Create an empty temporary file in ``final``'s folder (``.<name>.tmp-XXXX<suffix>``).

        Raises
        ------
        ExportError
            When the folder cannot be created or written.
        """
        folder = final.parent
        try:
            folder.mkdir(parents=True, exist_ok=True)
            fd, name = tempfile.mkstemp(prefix=f".{final.name}.tmp-", suffix=final.suffix, dir=folder)
        except OSError as exc:
            raise ExportError(final, f"cannot write in {folder}: {exc.strerror or exc}") from None
        os.close(fd)
        tmp = Path(name)
        if scratch:
            self._scratch.append(tmp)
        else:
            self._pending.append((tmp, final))
        return tmp

    @property
    def finals(self) -> list[Path]:
        return [f for _, f in self._pending]

    def commit(self) -> list[Path]:
        """Rename every temporary file onto its final name (each rename is atomic)."""
        done = []
        try:
            mode = file_mode()
            for tmp, final in self._pending:
                try:
                    os.chmod(tmp, mode)
                    os.replace(tmp, final)
                except OSError as exc:
                    raise ExportError(final, f"cannot rename the finished file: {exc.strerror or exc}") from None
                done.append(final)
        finally:
            self._remove(self._scratch)
            self._remove([t for t, f in self._pending if f not in done])
        self._pending, self._scratch = [], []
        return done

    def discard(self) -> None:
        """Remove every temporary and scratch file (the final names are never touched)."""
        self._remove([t for t, _ in self._pending] + self._scratch)
        self._pending, self._scratch = [], []

    @staticmethod
    def _remove(paths: list[Path]) -> None:
        for p in paths:
            with contextlib.suppress(OSError):
                p.unlink()


def _os_error(final: Path, exc: OSError) -> ExportError:
    return ExportError(final, f"write failed: {exc.strerror or exc}")


class Writer:
    """Interface of the streaming writers (all methods may raise :class:`ExportError`)."""

    final: Path
    tmp: Path
    points: int = 0

    def begin_scan(self, start: ScanStart, scan_points: int) -> None:
        """A scan starts (its chunks follow)."""

    def write(self, chunk: Chunk) -> None:
        raise NotImplementedError

    def end_scan(self) -> None:
        """The current scan is complete."""

    def close(self) -> None:
        """Finish the temporary file (flushed and synced; :class:`Staging` renames it)."""

    def abort(self) -> None:
        """Release resources after a failure (the temporary file is removed by :class:`Staging`)."""

    def describe(self) -> dict[str, Any]:
        """What the manifest records about the file."""
        return {}


# ----------------------------------------------------------------------------------------------- PLY
_PLY_COUNT_WIDTH = 20
_PLY_PAD = "comment header padded to a fixed size"


class PlyWriter(Writer):
    """Binary little-endian PLY: ``x y z`` (double, or float relative to ``offset``), optional
    ``red green blue`` (uchar) and ``intensity`` (float), and ``scan_id`` (int).

    Parameters
    ----------
    tmp, final:
        Temporary file written, final name (for messages).
    dtype:
        ``"float64"`` or ``"float32"``.
    offset:
        Subtracted from world coordinates (``float32``; zero for ``float64``).
    colors, intensity:
        Whether the file has these properties.
    comments:
        Extra header comments.
    units:
        The coordinates' unit, recorded as the header comment ``units: <label>`` (``None``: no comment).
    """

    def __init__(
        self,
        tmp: Path,
        final: Path,
        dtype: str = "float64",
        offset: np.ndarray | None = None,
        colors: bool = False,
        intensity: bool = False,
        comments: list[str] | None = None,
        units: LengthUnit | None = None,
    ):
        self.tmp, self.final = tmp, final
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
            raise ExportError(final, f"PLY coordinates must be float32 or float64, not {dtype}")
        self.offset = np.zeros(3) if offset is None or self.dtype == np.float64 else np.asarray(offset, float)
        self.colors, self.intensity = colors, intensity
        self.units = units
        self.comments = [f"generated by {SOFTWARE}"]
        if units is not None:
            self.comments.append(ply_units_comment(units))
        self.comments += list(comments or [])
        if self.dtype == np.float32:
            o = self.offset
            self.comments += [
                f"offset {o[0]:.17g} {o[1]:.17g} {o[2]:.17g}",
                "coordinates are relative to the offset: world = (x, y, z) + offset",
            ]
        fields = [(c, "<" + self.dtype.str[1:]) for c in "xyz"]
        if colors:
            fields += [(c, "u1") for c in ("red", "green", "blue")]
        if intensity:
            fields.append(("intensity", "<f4"))
        fields.append(("scan_id", "<i4"))  # `int`: read by every PLY reader (open3d skips `ushort`)
        self.row = np.dtype(fields)
        self.max_abs = 0.0
        self._size = len(self._header(10**_PLY_COUNT_WIDTH - 1, pad=0))
        try:
            self._fh = open(tmp, "wb")  # noqa: SIM115 - closed in close()/abort()
            self._fh.write(self._header(0))
        except OSError as exc:
            raise _os_error(final, exc) from None

    def _header(self, count: int, pad: int | None = None) -> bytes:
        ptype = {"f4": "float", "f8": "double", "u1": "uchar", "i4": "int"}
        lines = ["ply", "format binary_little_endian 1.0"]
        lines += ["comment " + " ".join(c.split()) for c in self.comments]
        lines.append(f"element vertex {count}")
        for name in self.row.names or ():
            lines.append(f"property {ptype[self.row[name].str[1:]]} {name}")
        body = "\n".join(lines) + "\n"
        tail = "end_header\n"
        if pad is None:  # fill up to the fixed size with the padding comment
            pad = self._size - len(body) - len(tail) - len(_PLY_PAD) - 1
        text = body + _PLY_PAD + " " * pad + "\n" + tail
        return text.encode("ascii", "replace")

    def write(self, chunk: Chunk) -> None:
        n = len(chunk)
        if n == 0:
            return
        rows = np.empty(n, dtype=self.row)
        rel = chunk.world - self.offset if self.dtype == np.float32 else chunk.world
        if self.dtype == np.float32 and n:
            self.max_abs = max(self.max_abs, float(np.abs(rel).max()))
        for j, c in enumerate("xyz"):
            rows[c] = rel[:, j]
        if self.colors:
            col = chunk.colors if chunk.colors is not None else np.zeros((n, 3), np.uint8)
            for j, c in enumerate(("red", "green", "blue")):
                rows[c] = col[:, j]
        if self.intensity:
            rows["intensity"] = chunk.intensity if chunk.intensity is not None else 0.0
        rows["scan_id"] = chunk.scan_id
        try:
            rows.tofile(self._fh)
        except OSError as exc:
            raise _os_error(self.final, exc) from None
        self.points += n

    def close(self) -> None:
        try:
            self._fh.seek(0)
            head = self._header(self.points)
            if len(head) != self._size:  # pragma: no cover - guarded by construction
                raise ExportError(self.final, "internal error: PLY header size changed")
            self._fh.write(head)
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()
        except OSError as exc:
            raise _os_error(self.final, exc) from None

    def abort(self) -> None:
        with contextlib.suppress(OSError):
            self._fh.close()

    def describe(self) -> dict[str, Any]:
        d: dict[str, Any] = {"coordinates": "double" if self.dtype == np.float64 else "float"}
        if self.units is not None:
            d["units"] = self.units.label
        if self.dtype == np.float32:
            d["offset"] = self.offset.tolist()
            d["max_abs_relative_coordinate"] = self.max_abs
            d["float32_max_rounding_error"] = float(np.spacing(np.float32(self.max_abs))) / 2.0
        return d


# ----------------------------------------------------------------------------------------------- LAS
class LasWriter(Writer):
    """LAS/LAZ through laspy's chunked writer.

    Parameters
    ----------
    tmp, final:
        Temporary file written, final name.
    scale:
        Coordinate resolution (all axes).
    offset:
        Coordinate offset (chosen from the data so the integers stay small).
    version:
        ``"1.2"`` or ``"1.4"``.
    colors:
        Point format with RGB (2 / 7) or without (0 / 6).
    compress:
        LAZ (lazrs backend, parallel when available).
    units:
        The coordinates' unit, recorded as a local coordinate reference system: GeoTIFF keys
        (``ProjLinearUnitsGeoKey``/``VerticalUnitsGeoKey``) in LAS 1.2, a WKT ``LOCAL_CS`` (and the WKT bit
        of the global encoding) in LAS 1.4, whose point formats 6 to 10 must use WKT. ``None``: no CRS record.
    """

    def __init__(
        self,
        tmp: Path,
        final: Path,
        scale: float,
        offset: np.ndarray,
        version: str = "1.2",
        colors: bool = False,
        compress: bool = False,
        units: LengthUnit | None = None,
    ):
        import laspy

        self.tmp, self.final = tmp, final
        self._laspy = laspy
        self.scale = float(scale)
        self.offset = np.asarray(offset, dtype=np.float64).reshape(3)
        self.colors, self.compress = colors, compress
        fmt = (2 if version == "1.2" else 7) if colors else (0 if version == "1.2" else 6)
        header = laspy.LasHeader(point_format=fmt, version=version)
        header.scales = np.full(3, self.scale)
        header.offsets = self.offset
        header.generating_software = SOFTWARE[:32]
        header.system_identifier = "Wednesday export"[:32]
        self.units = units
        self.crs_record = ""
        if units is not None:
            wkt = header.point_format.id >= 6  # LAS 1.4 R15: point formats 6-10 must use WKT
            header.vlrs.extend(las_crs_vlrs(units, wkt=wkt))
            if wkt:
                header.global_encoding.wkt = True
                self.crs_record = f"OGC WKT (LASF_Projection 2112): {local_cs_wkt(units)}"
            elif units.epsg is not None:
                self.crs_record = (f"GeoTIFF keys (LASF_Projection 34735): ProjLinearUnitsGeoKey = "
                                   f"VerticalUnitsGeoKey = {units.epsg} (EPSG {units.name})")
            else:
                self.crs_record = (f"GeoTIFF keys (LASF_Projection 34735): ProjLinearUnitsGeoKey = 32767 "
                                   f"(user-defined), ProjLinearUnitSizeGeoKey = {units.metres!r} m ({units.name})")
        self.header = header
        self._intensity_factor = 1.0
        self._fh = None
        self._w = None
        try:
            self._fh = open(tmp, "wb")  # noqa: SIM115 - closed in close()/abort()
            backend = None
            if compress:
                backend = (
                    laspy.LazBackend.LazrsParallel
                    if laspy.LazBackend.LazrsParallel.is_available()
                    else laspy.LazBackend.Lazrs
                )
            self._w = laspy.open(
                self._fh, mode="w", header=header, do_compress=compress, laz_backend=backend, closefd=False
            )
        except OSError as exc:
            self.abort()
            raise _os_error(final, exc) from None
        except Exception as exc:
            self.abort()
            raise ExportError(final, f"laspy cannot start the file: {exc}") from exc

    def begin_scan(self, start: ScanStart, scan_points: int) -> None:
        if start.scan_id > 65535:
            raise ExportError(self.final, f"scan id {start.scan_id} does not fit point_source_id (0..65535)")
        self._intensity_factor = start.intensity_factor

    def write(self, chunk: Chunk) -> None:
        n = len(chunk)
        if n == 0:
            return
        ints = np.rint((chunk.world - self.offset) / self.scale)
        if ints.min() < -(2**31) or ints.max() > 2**31 - 1:
            raise ExportError(
                self.final,
                f"coordinates do not fit LAS int32 with scale {self.scale} and offset {self.offset.tolist()}",
            )
        rec = self._laspy.ScaleAwarePointRecord.zeros(n, header=self.header)
        rec.X = ints[:, 0].astype(np.int32)
        rec.Y = ints[:, 1].astype(np.int32)
        rec.Z = ints[:, 2].astype(np.int32)
        rec.point_source_id = np.full(n, chunk.scan_id, dtype=np.uint16)
        if chunk.intensity is not None:
            rec.intensity = np.clip(np.rint(chunk.intensity * self._intensity_factor), 0, 65535).astype(np.uint16)
        if self.colors and chunk.colors is not None:
            c16 = chunk.colors.astype(np.uint16) * 257
            rec.red, rec.green, rec.blue = c16[:, 0], c16[:, 1], c16[:, 2]
        try:
            assert self._w is not None
            self._w.write_points(rec)
        except OSError as exc:
            raise _os_error(self.final, exc) from None
        except ExportError:
            raise
        except Exception as exc:
            raise ExportError(self.final, f"laspy failed: {exc}") from exc
        self.points += n

    def close(self) -> None:
        try:
            if self._w is not None:
                self._w.close()
                self._w = None
            if self._fh is not None:
                self._fh.flush()
                os.fsync(self._fh.fileno())
                self._fh.close()
                self._fh = None
        except OSError as exc:
            raise _os_error(self.final, exc) from None
        except Exception as exc:
            raise ExportError(self.final, f"laspy failed to finish the file: {exc}") from exc

    def abort(self) -> None:
        self._w = None  # closing laspy's writer would write a header: just drop it
        if self._fh is not None:
            with contextlib.suppress(OSError):
                self._fh.close()
            self._fh = None

    def describe(self) -> dict[str, Any]:
        return {
            "scale": [self.scale] * 3,
            "offset": self.offset.tolist(),
            "point_format": int(self.header.point_format.id),
            "version": str(self.header.version),
            "point_source_id": "scan_id",
            **({"units": self.units.label, "crs": self.crs_record} if self.units is not None else {}),
        }


# ----------------------------------------------------------------------------------------------- E57
_XYZ = ("cartesianX", "cartesianY", "cartesianZ")
_RGB = ("colorRed", "colorGreen", "colorBlue")
_GRID = ("rowIndex", "columnIndex")
_SPOOL = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("r", "u1"), ("g", "u1"), ("b", "u1"), ("i", "<f4")])


def _quaternion_wxyz(T: np.ndarray) -> np.ndarray:
    from engine.core.geometry import rotation_to_quaternion

    qx, qy, qz, qw = rotation_to_quaternion(T[:3, :3])
    return np.array([qw, qx, qy, qz])


class _Data3D:
    """One ``data3D`` being written: its node, buffers, open writer and running bounds."""

    def __init__(
        self, imf: Any, libe57: Any, name: str, pose: np.ndarray | None, colors: bool, intensity: bool, cap: int,
        description: str = f"exported by {SOFTWARE}", grid_shape: tuple[int, int] | None = None,
    ):
        self.imf, self.lib = imf, libe57
        node = libe57.StructureNode(imf)
        node.set("guid", libe57.StringNode(imf, f"{{{uuid.uuid4()}}}"))
        node.set("name", libe57.StringNode(imf, name))
        node.set("description", libe57.StringNode(imf, description))
        T = np.eye(4) if pose is None else pose
        pose_node = libe57.StructureNode(imf)
        rot = libe57.StructureNode(imf)
        for k, v in zip("wxyz", _quaternion_wxyz(T), strict=True):
            rot.set(k, libe57.FloatNode(imf, float(v)))
        tr = libe57.StructureNode(imf)
        for k, v in zip("xyz", T[:3, 3], strict=True):
            tr.set(k, libe57.FloatNode(imf, float(v)))
        pose_node.set("rotation", rot)
        pose_node.set("translation", tr)
        node.set("pose", pose_node)
        proto = libe57.StructureNode(imf)
        for c in _XYZ:
            proto.set(c, libe57.FloatNode(imf, 0.0, libe57.E57_DOUBLE, libe57.E57_DOUBLE_MIN, libe57.E57_DOUBLE_MAX))
        self.arrays: dict[str, np.ndarray] = {c: np.empty(cap, dtype="d") for c in _XYZ}
        self.colors, self.intensity = colors, intensity
        if colors:
            for c in _RGB:
                proto.set(c, libe57.IntegerNode(imf, 0, 0, 255))
                self.arrays[c] = np.empty(cap, dtype="u1")
        if intensity:
            proto.set(
                "intensity", libe57.FloatNode(imf, 0.0, libe57.E57_SINGLE, libe57.E57_FLOAT_MIN, libe57.E57_FLOAT_MAX)
            )
            self.arrays["intensity"] = np.empty(cap, dtype="f")
        self.grid_shape = grid_shape
        if grid_shape is not None:  # a structured scan: each point's row and column, and the grid's bounds
            for c, size in zip(_GRID, grid_shape, strict=True):
                proto.set(c, libe57.IntegerNode(imf, 0, 0, max(int(size) - 1, 0)))
                self.arrays[c] = np.empty(cap, dtype="q")
            ib = libe57.StructureNode(imf)
            for k, size in (("row", grid_shape[0]), ("column", grid_shape[1])):
                ib.set(f"{k}Minimum", libe57.IntegerNode(imf, 0))
                ib.set(f"{k}Maximum", libe57.IntegerNode(imf, max(int(size) - 1, 0)))
            node.set("indexBounds", ib)
        points = libe57.CompressedVectorNode(imf, proto, libe57.VectorNode(imf, True))
        node.set("points", points)
        imf.root()["data3D"].append(node)
        self.node = node
        self.cap = cap
        buffers = libe57.VectorSourceDestBuffer()
        for f, a in self.arrays.items():
            buffers.append(libe57.SourceDestBuffer(imf, f, a, cap, True, True))
        self._buffers = buffers
        self.writer = points.writer(buffers)
        self.lo = np.full(3, np.inf)
        self.hi = np.full(3, -np.inf)
        self.imin, self.imax = np.inf, -np.inf
        self.count = 0

    def write(self, xyz: np.ndarray, colors: np.ndarray | None, intensity: np.ndarray | None,
              grid: np.ndarray | None = None) -> None:
        n = len(xyz)
        if n == 0:
            return
        self.lo = np.minimum(self.lo, xyz.min(axis=0))
        self.hi = np.maximum(self.hi, xyz.max(axis=0))
        if self.intensity and intensity is not None:
            self.imin = min(self.imin, float(intensity.min()))
            self.imax = max(self.imax, float(intensity.max()))
        for s in range(0, n, self.cap):
            e = min(s + self.cap, n)
            m = e - s
            for j, c in enumerate(_XYZ):
                self.arrays[c][:m] = xyz[s:e, j]
            if self.colors:
                for j, c in enumerate(_RGB):
                    self.arrays[c][:m] = colors[s:e, j] if colors is not None else 0
            if self.intensity:
                self.arrays["intensity"][:m] = intensity[s:e] if intensity is not None else 0.0
            if self.grid_shape is not None:
                for j, c in enumerate(_GRID):
                    self.arrays[c][:m] = grid[s:e, j] if grid is not None else 0
            self.writer.write(m)
        self.count += n

    def finish(self) -> None:
        lib, imf = self.lib, self.imf
        self.writer.close()
        self.writer = None
        if self.count:
            bb = lib.StructureNode(imf)
            for j, ax in enumerate("xyz"):
                bb.set(f"{ax}Minimum", lib.FloatNode(imf, float(self.lo[j])))
                bb.set(f"{ax}Maximum", lib.FloatNode(imf, float(self.hi[j])))
            self.node.set("cartesianBounds", bb)
        if self.colors:
            cl = lib.StructureNode(imf)
            for c in ("Red", "Green", "Blue"):
                cl.set(f"color{c}Minimum", lib.IntegerNode(imf, 0))
                cl.set(f"color{c}Maximum", lib.IntegerNode(imf, 255))
            self.node.set("colorLimits", cl)
        if self.intensity:
            lo, hi = (self.imin, self.imax) if self.imin <= self.imax else (0.0, 0.0)
            il = lib.StructureNode(imf)
            il.set("intensityMinimum", lib.FloatNode(imf, float(lo)))
            il.set("intensityMaximum", lib.FloatNode(imf, float(hi)))
            self.node.set("intensityLimits", il)

    def abort(self) -> None:
        if self.writer is not None:
            with contextlib.suppress(Exception):
                self.writer.close()
            self.writer = None


class E57Writer(Writer):
    """E57 with double-precision coordinates: per-scan ``data3D`` (scan-local + pose) and/or one merged
    ``data3D`` (world coordinates, identity pose). Coordinates and pose translations are in metres, as ASTM
    E2807 defines them: the points and poses given in ``units`` are multiplied by ``units.metres``.

    Parameters
    ----------
    tmp, final:
        Temporary file written, final name.
    scan_data3d, merged_data3d:
        Which ``data3D`` entries to write.
    colors, intensity:
        Whether the points carry these fields.
    spool:
        Scratch file for the merged points (needed when both kinds are written).
    merged_name:
        Name of the merged ``data3D``.
    units:
        The unit of the points and poses given (``None``: metres); the file holds metres.
    """

    def __init__(
        self,
        tmp: Path,
        final: Path,
        scan_data3d: bool = True,
        merged_data3d: bool = False,
        colors: bool = False,
        intensity: bool = False,
        spool: Path | None = None,
        merged_name: str = "merged",
        buffer_points: int = 262_144,
        units: LengthUnit | None = None,
    ):
        from pye57 import libe57

        self.tmp, self.final, self.lib = tmp, final, libe57
        self.units = units
        #: metres per unit of the points and poses given (ASTM E2807 coordinates are in metres)
        self.to_metres = 1.0 if units is None else float(units.metres)
        self._description = f"exported by {SOFTWARE}"
        if units is not None and self.to_metres != 1.0:
            self._description += f"; coordinates in metres, converted from {units.label} (x {self.to_metres!r})"
        self.scan_data3d, self.merged_data3d = scan_data3d, merged_data3d
        self.colors, self.intensity = colors, intensity
        self.merged_name = merged_name
        self.cap = int(buffer_points)
        self.spool = spool
        self._spool_fh = None
        self._current: _Data3D | None = None
        self._merged: _Data3D | None = None
        self.scans = 0
        if scan_data3d and merged_data3d and spool is None:
            raise ExportError(final, "internal error: a merged data3D after per-scan ones needs a spool file")
        with contextlib.suppress(OSError):
            tmp.unlink()  # libE57 creates the file itself
        try:
            self.imf = libe57.ImageFile(str(tmp), "w")
            imf, root = self.imf, self.imf.root()
            imf.extensionsAdd("", libe57.E57_V1_0_URI)
            root.set("formatName", libe57.StringNode(imf, "ASTM E57 3D Imaging Data File"))
            root.set("guid", libe57.StringNode(imf, f"{{{uuid.uuid4()}}}"))
            root.set("versionMajor", libe57.IntegerNode(imf, libe57.E57_FORMAT_MAJOR))
            root.set("versionMinor", libe57.IntegerNode(imf, libe57.E57_FORMAT_MINOR))
            root.set("e57LibraryVersion", libe57.StringNode(imf, libe57.E57_LIBRARY_ID))
            root.set("coordinateMetadata", libe57.StringNode(imf, ""))
            root.set("data3D", libe57.VectorNode(imf, True))
            root.set("images2D", libe57.VectorNode(imf, True))
            if spool is not None and scan_data3d and merged_data3d:
                self._spool_fh = open(spool, "wb")  # noqa: SIM115 - closed in close()/abort()
            if merged_data3d and not scan_data3d:
                self._merged = _Data3D(imf, libe57, merged_name, None, colors, intensity, self.cap,
                                       self._description)
        except OSError as exc:
            self.abort()
            raise _os_error(final, exc) from None
        except Exception as exc:
            self.abort()
            raise ExportError(final, f"libE57 cannot start the file: {exc}") from exc

    def _fail(self, exc: Exception) -> ExportError:
        if isinstance(exc, ExportError):
            return exc
        if isinstance(exc, OSError):
            return _os_error(self.final, exc)
        return ExportError(self.final, f"libE57 failed: {exc}")

    def begin_scan(self, start: ScanStart, scan_points: int) -> None:
        if not self.scan_data3d:
            return
        pose = np.array(start.world_from_scan, dtype=np.float64)
        if self.to_metres != 1.0:
            pose[:3, 3] *= self.to_metres  # the rotation is unit-free
        try:
            self._current = _Data3D(
                self.imf, self.lib, start.name, pose, self.colors, self.intensity,
                max(1, min(self.cap, scan_points)), self._description, start.grid_shape,
            )
        except Exception as exc:
            raise self._fail(exc) from exc

    def write(self, chunk: Chunk) -> None:
        n = len(chunk)
        f = self.to_metres
        try:
            if self._current is not None:
                self._current.write(chunk.local * f if f != 1.0 else chunk.local, chunk.colors, chunk.intensity,
                                    chunk.grid)
            world = chunk.world
            if f != 1.0 and (self._merged is not None or self._spool_fh is not None):
                world = world * f
            if self._merged is not None:
                self._merged.write(world, chunk.colors, chunk.intensity)
            elif self._spool_fh is not None:
                rows = np.zeros(n, dtype=_SPOOL)
                rows["x"], rows["y"], rows["z"] = world[:, 0], world[:, 1], world[:, 2]
                if chunk.colors is not None:
                    rows["r"], rows["g"], rows["b"] = chunk.colors[:, 0], chunk.colors[:, 1], chunk.colors[:, 2]
                if chunk.intensity is not None:
                    rows["i"] = chunk.intensity
                rows.tofile(self._spool_fh)
        except Exception as exc:
            raise self._fail(exc) from exc
        self.points += n

    def end_scan(self) -> None:
        if self._current is None:
            return
        try:
            self._current.finish()
        except Exception as exc:
            raise self._fail(exc) from exc
        self._current = None
        self.scans += 1

    def close(self) -> None:
        try:
            if self._spool_fh is not None:
                self._spool_fh.close()
                self._spool_fh = None
                self._write_spooled()
            if self._merged is not None:
                self._merged.finish()
                self._merged = None
            self.imf.close()
        except Exception as exc:
            raise self._fail(exc) from exc

    def _write_spooled(self) -> None:
        assert self.spool is not None
        total = self.spool.stat().st_size // _SPOOL.itemsize
        merged = _Data3D(self.imf, self.lib, self.merged_name, None, self.colors, self.intensity,
                         max(1, min(self.cap, total)), self._description)
        self._merged = merged
        step = 1_000_000
        for s in range(0, total, step):
            rows = np.fromfile(self.spool, dtype=_SPOOL, count=min(step, total - s), offset=s * _SPOOL.itemsize)
            xyz = np.stack([rows["x"], rows["y"], rows["z"]], axis=1)
            col = np.stack([rows["r"], rows["g"], rows["b"]], axis=1) if self.colors else None
            merged.write(xyz, col, rows["i"] if self.intensity else None)

    def abort(self) -> None:
        for d in (self._current, self._merged):
            if d is not None:
                d.abort()
        self._current = self._merged = None
        if self._spool_fh is not None:
            with contextlib.suppress(OSError):
                self._spool_fh.close()
            self._spool_fh = None
        imf = getattr(self, "imf", None)
        if imf is not None:
            with contextlib.suppress(Exception):
                if imf.isOpen():
                    imf.cancel()
            self.imf = None

    def describe(self) -> dict[str, Any]:
        kinds = (["one data3D per scan (scan-local coordinates + pose)"] if self.scan_data3d else []) + (
            ["one merged data3D (world coordinates)"] if self.merged_data3d else []
        )
        d: dict[str, Any] = {"coordinates": "double", "data3D": kinds}
        if self.units is not None:
            d["units"] = "m"
            if self.to_metres != 1.0:
                d["converted_from"] = self.units.label
                d["metres_per_unit"] = self.to_metres
        return d
