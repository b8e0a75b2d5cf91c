"""What to export: :class:`ExportRequest` (formats, merged / per-scan files, decimation, precision)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from engine.core.errors import ConfigError

ExportFormat = Literal["ply", "las", "laz", "e57"]
#: every format :func:`engine.export.export_alignment` writes, in the order files are listed
FORMATS: tuple[str, ...] = ("ply", "las", "laz", "e57")

_STEM = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


def parse_formats(text: str | list[str] | tuple[str, ...]) -> list[str]:
    """``"ply,e57 laz"`` (or a list of such strings) -> ``["ply", "e57", "laz"]`` (lower case, no repeats).

    Parameters
    ----------
    text:
        Format names separated by commas and/or spaces; a leading dot is allowed (``".laz"``).

    Returns
    -------
    list of str
        The names in the given order, without duplicates (not validated here).
    """
    parts = [text] if isinstance(text, str) else list(text)
    out: list[str] = []
    for part in parts:
        for tok in re.split(r"[,\s]+", str(part)):
            tok = tok.strip().lower().lstrip(".")
            if tok and tok not in out:
                out.append(tok)
    return out


class ExportRequest(BaseModel):
    """An export of the aligned scans.

    Attributes
    ----------
    formats:
        Any of ``"ply"`` (binary little endian), ``"las"``, ``"laz"``, ``"e57"``; a comma-separated string
        is accepted too.
    out_dir:
        Destination folder (created). Merged files are ``out_dir/<stem>.<ext>``, per-scan files
        ``out_dir/per_scan/<scan>.<ext>``, and ``out_dir/<stem>.export.json`` records what was written.
    merged:
        Write one merged cloud per format (world coordinates).
    per_scan:
        Also write one transformed (world coordinates) file per scan and format; a per-scan E57 holds the
        scan's single ``data3D`` (scan-local coordinates + pose; world coordinates when only merged
        ``data3D`` are requested).
    e57_scan_data3d:
        E57: one ``data3D`` per scan with scan-local coordinates and the scan's pose (structured export).
    e57_merged_data3d:
        E57: a single merged ``data3D`` in world coordinates (identity pose), after the per-scan ones;
        with ``e57_scan_data3d=False`` it is the only one.
    voxel:
        Decimation size in scene units (``None``: every point). ``decimation="voxel"`` keeps the first point
        of every occupied voxel of that size (original coordinates, never averaged);
        ``decimation="spacing"`` keeps points so that no two kept points are closer than ``voxel``
        (minimum spacing). Merged outputs are decimated across scans (overlaps are not doubled; the per-scan
        ``data3D`` of the E57 file hold each scan's share of that decimation), per-scan files each on their
        own.
    decimation:
        ``"voxel"`` or ``"spacing"`` (see ``voxel``).
    ply_dtype:
        ``"float64"``: absolute coordinates as ``double``; ``"float32"``: ``float`` coordinates relative to
        an offset chosen from the data (written in a ``comment offset X Y Z`` header line and the export
        manifest), so survey coordinates keep sub-millimetre precision.
    las_scale:
        LAS/LAZ coordinate resolution (0.001 or finer); the offset is chosen from the data.
    las_version:
        ``"1.2"`` (point formats 0/2) or ``"1.4"`` (6/7).
    scans:
        Names of the scans to export (default: every scan included in the aligned pose graph).
    stem:
        Base name of the merged files.
    colors, intensity:
        Write the attribute (``None``: when a scan kept in memory, or else the first scan, has it; a scan
        without it gets zeros).
    chunk_points:
        Points transformed and written per step (bounds the working memory besides the scan being read).
    verify_sources:
        When a scan is re-read from its file, check that its content still matches the aligned scan.
    site_from_world:
        A georeference (:mod:`engine.app.georef`): every pose becomes ``site_from_world @ world_from_scan``, so
        the files are in the site's coordinate system. ``None``: the alignment's world frame.
    """

    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)

    formats: list[ExportFormat] = Field(min_length=1)
    out_dir: Path
    merged: bool = True
    per_scan: bool = False
    e57_scan_data3d: bool = True
    e57_merged_data3d: bool = False
    voxel: float | None = Field(None, gt=0)
    decimation: Literal["voxel", "spacing"] = "voxel"
    ply_dtype: Literal["float64", "float32"] = "float64"
    las_scale: float = Field(0.001, gt=0, le=0.001)
    las_version: Literal["1.2", "1.4"] = "1.2"
    scans: list[str] | None = None
    stem: str = "merged"
    colors: bool | None = None
    intensity: bool | None = None
    chunk_points: int = Field(500_000, ge=1)
    verify_sources: bool = True
    site_from_world: list[list[float]] | None = None

    @field_validator("formats", mode="before")
    @classmethod
    def _split(cls, v: Any) -> Any:
        if isinstance(v, str | list | tuple):
            return parse_formats(v)
        return v

    @field_validator("stem")
    @classmethod
    def _stem(cls, v: str) -> str:
        if not _STEM.match(v):
            raise ValueError(f"stem {v!r} must be a plain file name (letters, digits, '.', '_', '-')")
        return v

    @field_validator("site_from_world")
    @classmethod
    def _rigid(cls, v: Any) -> Any:
        if v is None:
            return v
        from engine.core.errors import InvalidTransformError
        from engine.core.geometry import validate_transform

        try:
            return validate_transform(v, name="site_from_world").tolist()
        except InvalidTransformError as exc:
            raise ValueError(str(exc)) from None

    @model_validator(mode="after")
    def _something(self) -> ExportRequest:
        if not (self.merged or self.per_scan):
            raise ValueError("nothing to export: set merged and/or per_scan")
        if "e57" in self.formats and not (self.e57_scan_data3d or self.e57_merged_data3d):
            raise ValueError("E57: set e57_scan_data3d and/or e57_merged_data3d")
        return self

    def __init__(self, **values: Any) -> None:
        """Validate the values; a bad one raises :class:`~engine.core.errors.ConfigError` (not pydantic's error),
        so callers handle it like every other engine error."""
        try:
            super().__init__(**values)
        except ValidationError as exc:
            msgs = "; ".join(
                f"{'.'.join(str(p) for p in e['loc']) or 'request'}: {e['msg']}" for e in exc.errors()
            )
            err = ConfigError(f"export settings: {msgs}")
            err.hint = "Correct the export settings (folder, formats, merged or per scan, voxel) and export again."
            raise err from None

    @classmethod
    def create(cls, **values: Any) -> ExportRequest:
        """Same as ``ExportRequest(**values)`` (kept for readability at call sites that build from options)."""
        return cls(**values)

    def ordered_formats(self) -> list[str]:
        """The requested formats in the canonical order ``ply, las, laz, e57``."""
        return [f for f in FORMATS if f in self.formats]
