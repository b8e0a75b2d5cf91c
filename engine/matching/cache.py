"""On-disk caches under a results folder: prepared scans and pairwise results keyed by their inputs.

A pair's key hashes both scans' content fingerprints, the matcher, every config value the matcher reads,
the working resolution and the seed, so a re-run registers only pairs whose inputs changed, and changing a
late-stage parameter (or disabling an edge) never re-runs pairwise registration.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from engine import __version__
from engine.core.fileio import atomic_open
from engine.core.scan import Scan
from engine.matching.level import UpEstimate
from engine.matching.preprocess import DepthMap, WorkingScan
from engine.matching.result import PairResult

log = logging.getLogger(__name__)

#: bump when the matcher changes in a way that invalidates cached results
CACHE_VERSION = 1


def scan_fingerprint(scan: Scan) -> str:
    """Content hash of a scan's name and coordinates."""
    h = hashlib.sha256()
    h.update(scan.name.encode())
    h.update(np.ascontiguousarray(scan.points).data)  # the bytes, without a copy
    return h.hexdigest()[:32]


def config_key(**parts: Any) -> str:
    blob = json.dumps({"v": CACHE_VERSION, "engine": __version__, **parts}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


class PairCache:
    """Pair results as ``<key>.npz`` files in ``folder`` (None: no cache).

    The cache only saves time: a file that cannot be written (a full disk, no permission) is logged once,
    as a WARNING naming the file and the error, and the run goes on without caching (its results are used
    as usual, only not kept for the next run)."""

    def __init__(self, folder: str | Path | None):
        self.folder = Path(folder) if folder is not None else None
        #: why caching stopped (the first write that failed), or None
        self.failed: str | None = None
        if self.folder is not None:
            try:
                self.folder.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                self._stop(self.folder, exc)

    def path(self, key: str) -> Path | None:
        return None if self.folder is None else self.folder / f"{key}.npz"

    def get(self, key: str) -> PairResult | None:
        p = self.path(key)
        if p is None or not p.is_file():
            return None
        try:
            return PairResult.load(p)
        except Exception as exc:  # a damaged cache entry is recomputed, never fatal
            log.warning("ignoring unreadable cache entry %s (%s)", p, exc)
            return None

    def put(self, key: str, result: PairResult) -> None:
        """Keep ``result`` under ``key``; never raises for a file that cannot be written (see the class)."""
        p = self.path(key)
        if p is None or self.failed is not None:
            return
        try:
            result.save(p)  # atomically: a failed write leaves no partial file
        except OSError as exc:
            self._stop(p, exc)

    def _stop(self, path: Path, exc: OSError) -> None:
        self.failed = f"{path}: {exc.strerror or exc}"
        log.warning("cannot write the pair cache, at %s (%s): going on without caching pair results; this run's "
                    "results are used as usual, a later run registers these pairs again", path, exc.strerror or exc)


_SCAN_ARRAYS = ("coarse", "coarse_normals", "features", "fine", "fine_normals")


def save_working_scan(ws: WorkingScan, path: str | Path) -> None:
    arrays: dict[str, np.ndarray] = {k: getattr(ws, k) for k in _SCAN_ARRAYS}
    meta = {
        "name": ws.name,
        "num_points": ws.num_points,
        "range_image": ws.range_image,
        "layering": ws.layering,
        "prior": None if ws.prior is None else ws.prior.tolist(),
        "sensor_origin": np.asarray(ws.sensor_origin, dtype=np.float64).tolist(),
        "up": None if ws.up is None else _up_to_json(ws.up),
        "origin_verified": bool(ws.origin_verified),
    }
    if ws.depth_map is not None:
        arrays["depth_ranges"] = ws.depth_map.ranges
        meta["depth_resolution"] = ws.depth_map.resolution
        meta["depth_width"] = ws.depth_map.width
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    with atomic_open(path, "wb") as fh:
        np.savez(fh, **arrays)  # type: ignore[arg-type]


def load_working_scan(path: str | Path) -> WorkingScan:
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(z["meta"].tobytes().decode())
        dm = None
        if "depth_ranges" in z.files:
            dm = DepthMap(meta["depth_resolution"], meta["depth_width"], z["depth_ranges"],
                          np.asarray(meta.get("sensor_origin", [0.0, 0.0, 0.0]), dtype=np.float64))
        return WorkingScan(
            name=meta["name"],
            num_points=meta["num_points"],
            coarse=z["coarse"],
            coarse_normals=z["coarse_normals"],
            features=z["features"],
            fine=z["fine"],
            fine_normals=z["fine_normals"],
            range_image=meta["range_image"],
            layering=meta["layering"],
            depth_map=dm,
            prior=None if meta["prior"] is None else np.array(meta["prior"]),
            sensor_origin=np.asarray(meta.get("sensor_origin", [0.0, 0.0, 0.0]), dtype=np.float64),
            up=None if meta.get("up") is None else _up_from_json(meta["up"]),
            origin_verified=bool(meta.get("origin_verified", False)),
        )


def _up_to_json(u: UpEstimate) -> dict:
    return {"up": None if u.up is None else np.asarray(u.up, dtype=np.float64).tolist(),
            "deviation_deg": u.deviation_deg, "walls": u.walls, "ground": u.ground, "why": u.why}


def _up_from_json(d: dict) -> UpEstimate:
    return UpEstimate(None if d["up"] is None else np.asarray(d["up"], dtype=np.float64),
                      None if d["deviation_deg"] is None else float(d["deviation_deg"]), int(d["walls"]),
                      int(d["ground"]), str(d["why"]))
