"""The length unit of an export, recorded the way each format records one.

The scans' unit (config ``units``: ``m``, ``cm``, ``mm``, ``ft``, ``us-ft``, ``in``) is a label: PLY and
LAS/LAZ keep the coordinates in it and say so, E57 converts them to metres because its standard fixes the
unit.

* **PLY**: the header comment ``comment units: <label>`` (``comment units: ft``), read back by
  :func:`units_from_ply_comments`.
* **LAS/LAZ**: a coordinate reference system in the ``LASF_Projection`` VLRs (LAS 1.4 R15, "Coordinate
  Reference System VLRs"): a local frame (no map projection is known) in the scans' unit.

  - LAS 1.2 (point formats 0 and 2): GeoTIFF keys. GeoKeyDirectoryTag (record 34735) with
    ``GTModelTypeGeoKey`` (1024) = 32767 (user-defined), ``GTCitationGeoKey`` (1026) naming the frame in
    GeoAsciiParamsTag (34737), and ``ProjLinearUnitsGeoKey`` (3076) and ``VerticalUnitsGeoKey`` (4099) =
    the EPSG unit of measure code (OGC GeoTIFF 1.1, requirement 16.5): metre 9001, foot 9002, US survey
    foot 9003, centimetre 1033, millimetre 1025. The inch has no EPSG code: ``ProjLinearUnitsGeoKey`` =
    32767 (user-defined) with ``ProjLinearUnitSizeGeoKey`` (3077) = 0.0254 (metres, in GeoDoubleParamsTag,
    34736) and ``PCSCitationGeoKey`` (3073) naming it (requirement 16.8); no ``VerticalUnitsGeoKey``, which
    may not be user-defined (requirement 16.9).
  - LAS 1.4 (point formats 6 and 7, which must use WKT): the OGC coordinate system WKT record (2112), a
    ``LOCAL_CS`` whose ``UNIT`` is the scans' unit, and the WKT bit of the global encoding.

  This is what ``laspy``'s ``LasHeader.add_crs`` writes for a CRS (GeoTIFF keys before LAS 1.4, WKT from
  1.4), built here without ``pyproj``. :func:`units_from_las_vlrs` reads both back.
* **E57**: ASTM E2807 defines Cartesian coordinates and pose translations in metres; the writer
  multiplies both by :attr:`LengthUnit.metres` (scan-local coordinates plus the scan's pose, as always).
"""

from __future__ import annotations

import ctypes
import math
import re
import struct
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class LengthUnit:
    """A length unit: the label used throughout Wednesday and what the file formats need."""

    label: str  #: ``m``, ``cm``, ``mm``, ``ft``, ``us-ft`` or ``in``
    name: str  #: the EPSG / WKT name
    metres: float  #: the unit's length in metres
    epsg: int | None  #: EPSG unit of measure code (``None``: the inch has none)


UNITS: dict[str, LengthUnit] = {
    u.label: u
    for u in (
        LengthUnit("m", "metre", 1.0, 9001),
        LengthUnit("cm", "centimetre", 0.01, 1033),
        LengthUnit("mm", "millimetre", 0.001, 1025),
        LengthUnit("ft", "foot", 0.3048, 9002),
        LengthUnit("us-ft", "US survey foot", 1200.0 / 3937.0, 9003),
        LengthUnit("in", "inch", 0.0254, None),
    )
}

#: other spellings accepted for a label (a hand-written ``poses.json``)
_ALIASES = {
    "meter": "m", "meters": "m", "metre": "m", "metres": "m",
    "centimeter": "cm", "centimeters": "cm", "centimetre": "cm", "centimetres": "cm",
    "millimeter": "mm", "millimeters": "mm", "millimetre": "mm", "millimetres": "mm",
    "foot": "ft", "feet": "ft", "international foot": "ft",
    "us_ft": "us-ft", "usft": "us-ft", "us survey foot": "us-ft", "us survey feet": "us-ft",
    "ftus": "us-ft", "us-foot": "us-ft",
    "inch": "in", "inches": "in",
}


def length_unit(label: str | None) -> LengthUnit:
    """The unit of a label (``None``: metres). Raises ``ValueError`` for an unknown one."""
    if label is None:
        return UNITS["m"]
    key = str(label).strip()
    unit = UNITS.get(key) or UNITS.get(key.lower()) or UNITS.get(_ALIASES.get(key.lower(), ""))
    if unit is None:
        raise ValueError(f"unknown length unit {label!r} (one of {', '.join(UNITS)})")
    return unit


def _unit_of_size(metres: float) -> LengthUnit | None:
    for u in UNITS.values():
        if math.isclose(u.metres, metres, rel_tol=1e-9):
            return u
    return None


# ----------------------------------------------------------------------------------------------- PLY
def ply_units_comment(unit: LengthUnit) -> str:
    """The PLY header comment (without ``comment``) that records the unit: ``units: ft``."""
    return f"units: {unit.label}"


_PLY_UNITS = re.compile(r"^\s*units\s*[:=]?\s*(\S+)\s*$", re.IGNORECASE)


def units_from_ply_comments(comments: Iterable[str]) -> str | None:
    """The unit label a PLY header's comments (``PlyHeader.comments``, the text after ``comment``) record, or
    ``None`` (no ``units: <label>`` comment, or an unknown label)."""
    for c in comments:
        m = _PLY_UNITS.match(str(c))
        if m:
            try:
                return length_unit(m.group(1)).label
            except ValueError:
                return None
    return None


# ----------------------------------------------------------------------------------------------- LAS
LASF_PROJECTION = "LASF_Projection"
WKT_RECORD_ID = 2112
GEOKEY_DIRECTORY_ID = 34735
GEO_DOUBLE_PARAMS_ID = 34736
GEO_ASCII_PARAMS_ID = 34737

GT_MODEL_TYPE = 1024
GT_CITATION = 1026
PCS_CITATION = 3073
PROJ_LINEAR_UNITS = 3076
PROJ_LINEAR_UNIT_SIZE = 3077
VERTICAL_UNITS = 4099
USER_DEFINED = 32767


def frame_name(unit: LengthUnit) -> str:
    """The name given to the local frame in the CRS records (ASCII)."""
    return f"Wednesday local frame ({unit.label})"


def local_cs_wkt(unit: LengthUnit) -> str:
    """An OGC WKT 1 (CT 1.0, as LAS 1.4 asks) ``LOCAL_CS`` in ``unit``: a local frame, no map projection."""
    size = repr(float(unit.metres)) if unit.metres != 1.0 else "1"
    auth = f',AUTHORITY["EPSG","{unit.epsg}"]' if unit.epsg is not None else ""
    return (
        f'LOCAL_CS["{frame_name(unit)}",LOCAL_DATUM["Wednesday alignment",32767],'
        f'UNIT["{unit.name}",{size}{auth}],AXIS["X",OTHER],AXIS["Y",OTHER],AXIS["Z",OTHER]]'
    )


def geokeys(unit: LengthUnit) -> tuple[list[tuple[int, int, int, int]], list[float], str]:
    """The GeoTIFF keys ``(id, location, count, value_offset)`` (sorted by id), the GeoDoubleParams and the
    GeoAsciiParams (``|``-terminated strings) that record ``unit`` for a local frame."""
    ascii_parts: list[str] = []
    doubles: list[float] = []

    def text(s: str) -> tuple[int, int]:
        offset = sum(len(p) for p in ascii_parts)
        ascii_parts.append(s + "|")
        return len(s) + 1, offset

    keys = [(GT_MODEL_TYPE, 0, 1, USER_DEFINED)]
    n, off = text(frame_name(unit))
    keys.append((GT_CITATION, GEO_ASCII_PARAMS_ID, n, off))
    if unit.epsg is not None:
        keys.append((PROJ_LINEAR_UNITS, 0, 1, unit.epsg))
        keys.append((VERTICAL_UNITS, 0, 1, unit.epsg))
    else:
        n, off = text(f"Linear units: {unit.name} ({unit.metres!r} m)")
        keys.append((PCS_CITATION, GEO_ASCII_PARAMS_ID, n, off))
        keys.append((PROJ_LINEAR_UNITS, 0, 1, USER_DEFINED))
        doubles.append(float(unit.metres))
        keys.append((PROJ_LINEAR_UNIT_SIZE, GEO_DOUBLE_PARAMS_ID, 1, len(doubles) - 1))
    keys.sort()
    return keys, doubles, "".join(ascii_parts)


def las_crs_vlrs(unit: LengthUnit, wkt: bool) -> list[Any]:
    """The laspy VLRs that record ``unit``: the WKT record (``wkt``; the caller sets the WKT bit of the global
    encoding) or the GeoTIFF key records."""
    from laspy.vlrs.known import (
        GeoAsciiParamsVlr,
        GeoDoubleParamsVlr,
        GeoKeyDirectoryVlr,
        GeoKeyEntryStruct,
        WktCoordinateSystemVlr,
    )

    if wkt:
        return [WktCoordinateSystemVlr(local_cs_wkt(unit))]
    keys, doubles, text = geokeys(unit)
    directory = GeoKeyDirectoryVlr()
    directory.geo_keys = [
        GeoKeyEntryStruct(id=k, tiff_tag_location=loc, count=n, value_offset=v) for k, loc, n, v in keys
    ]
    directory.geo_keys_header.number_of_keys = len(keys)
    out: list[Any] = [directory]
    if doubles:
        dbl = GeoDoubleParamsVlr()
        dbl.doubles = [ctypes.c_double(d) for d in doubles]
        out.append(dbl)
    asc = GeoAsciiParamsVlr()
    asc.strings = [text, ""]  # NUL-terminated
    out.append(asc)
    return out


def _vlr_bytes(vlr: Any) -> bytes:
    data = getattr(vlr, "record_data", None)
    if isinstance(data, bytes | bytearray):
        return bytes(data)
    return bytes(vlr.record_data_bytes())


def units_from_las_vlrs(vlrs: Iterable[Any]) -> str | None:
    """The unit label a LAS file's CRS records declare (laspy VLRs, known or raw), or ``None``.

    The WKT record wins over GeoTIFF keys (as ``laspy``'s ``parse_crs``). A WKT gives the unit of its
    projected or local CS; GeoTIFF keys their ``ProjLinearUnitsGeoKey`` (an EPSG code, or user-defined with
    ``ProjLinearUnitSizeGeoKey``). A CRS named only by an EPSG CRS code, or in a unit Wednesday has no label
    for, gives ``None``.
    """
    found: dict[int, bytes] = {}
    for v in vlrs:
        if str(getattr(v, "user_id", "")).rstrip("\0") != LASF_PROJECTION:
            continue
        rid = int(getattr(v, "record_id", -1))
        if rid in (WKT_RECORD_ID, GEOKEY_DIRECTORY_ID, GEO_DOUBLE_PARAMS_ID) and rid not in found:
            try:
                found[rid] = _vlr_bytes(v)
            except Exception:  # an unreadable record declares nothing
                continue
    if WKT_RECORD_ID in found:
        wkt = found[WKT_RECORD_ID].split(b"\0", 1)[0].decode("utf-8", "replace")
        label = units_from_wkt(wkt)
        if label is not None:
            return label
    if GEOKEY_DIRECTORY_ID in found:
        return _units_from_geokeys(found[GEOKEY_DIRECTORY_ID], found.get(GEO_DOUBLE_PARAMS_ID, b""))
    return None


def _units_from_geokeys(directory: bytes, doubles: bytes) -> str | None:
    shorts = struct.unpack(f"<{len(directory) // 2}H", directory[: len(directory) // 2 * 2])
    if len(shorts) < 4:
        return None
    n = min(shorts[3], (len(shorts) - 4) // 4)
    keys = {shorts[4 + 4 * i]: shorts[5 + 4 * i : 8 + 4 * i] for i in range(n)}
    entry = keys.get(PROJ_LINEAR_UNITS) or keys.get(VERTICAL_UNITS)
    if entry is None or entry[0] != 0:
        return None
    code = entry[2]
    if code == USER_DEFINED:
        size = keys.get(PROJ_LINEAR_UNIT_SIZE)
        if size is None or size[0] != GEO_DOUBLE_PARAMS_ID or len(doubles) < 8 * (size[2] + 1):
            return None
        (metres,) = struct.unpack_from("<d", doubles, 8 * size[2])
        u = _unit_of_size(metres)
        return None if u is None else u.label
    for u in UNITS.values():
        if u.epsg == code:
            return u.label
    return None


# ----------------------------------------------------------------------------------------------- WKT
_TOKEN = re.compile(r'\s*(?:"((?:[^"]|"")*)"|([\[\](),])|([^\s\[\](),"]+))')


def _parse_wkt(text: str) -> list[Any] | None:
    """A WKT as nested lists ``[KEYWORD, child, ...]`` (quoted strings as ``str``, numbers as ``float``)."""
    stack: list[list[Any]] = []
    root: list[Any] | None = None
    pending: str | None = None
    pos = 0
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if not m or m.end() == pos:
            break
        pos = m.end()
        quoted, punct, word = m.groups()
        if punct in ("[", "("):
            node: list[Any] = [(pending or "").upper()]
            pending = None
            if stack:
                stack[-1].append(node)
            elif root is None:
                root = node
            stack.append(node)
        elif punct in ("]", ")"):
            if pending is not None and stack:
                stack[-1].append(_number(pending))
            pending = None
            if stack:
                stack.pop()
        elif punct == ",":
            if pending is not None and stack:
                stack[-1].append(_number(pending))
            pending = None
        elif quoted is not None:
            if stack:
                stack[-1].append(quoted.replace('""', '"'))
        elif word is not None:
            pending = word
    return root


def _number(word: str) -> Any:
    try:
        return float(word)
    except ValueError:
        return word


def _children(node: list[Any], *keywords: str) -> list[list[Any]]:
    return [c for c in node[1:] if isinstance(c, list) and c[0] in keywords]


def units_from_wkt(wkt: str) -> str | None:
    """The unit label of a WKT (1 or 2) CRS's linear unit (``PROJCS``/``LOCAL_CS``/``GEOCCS`` ``UNIT``, WKT 2
    ``LENGTHUNIT``; the horizontal part of a compound CRS), or ``None``."""
    root = _parse_wkt(wkt)
    if root is None:
        return None
    if root[0] in ("COMPD_CS", "COMPOUNDCRS"):
        parts = [c for c in root[1:] if isinstance(c, list)]
        if not parts:
            return None
        root = parts[0]
    if root[0] in ("GEOGCS", "GEOGCRS", "GEOGRAPHICCRS"):
        return None
    units = _children(root, "UNIT", "LENGTHUNIT")
    if not units:
        for axis in _children(root, "AXIS"):
            units = _children(axis, "UNIT", "LENGTHUNIT")
            if units:
                break
    if not units:
        return None
    values = [c for c in units[0][1:] if isinstance(c, float)]
    if not values:
        return None
    u = _unit_of_size(values[0])
    return None if u is None else u.label
