"""Accuracy of estimated poses against ground truth.

For every pair of scans ``(a, b)`` present in both files, the relative pose derived from the absolute
poses, ``inv(T_a) @ T_b``, is compared with the ground truth one: rotation error (degrees, angle of the
difference) and translation error (scan units). Registration recall at a threshold pair is the fraction of
pairs within both thresholds. Gauge and world frame do not matter.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from engine.errors import ConfigError
from engine.geometry import invert, pose_errors, validate_transform


@dataclass
class PairError:
    a: str
    b: str
    rotation_deg: float
    translation: float


@dataclass
class EvalReport:
    pairs: int
    scans: int
    missing: list[str]
    rotation_mean_deg: float
    rotation_median_deg: float
    rotation_max_deg: float
    translation_mean: float
    translation_median: float
    translation_max: float
    scene_size: float | None
    recall: dict[str, float] = field(default_factory=dict)
    units: str = "m"
    errors: list[PairError] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["errors"] = [asdict(e) for e in self.errors]
        return d

    def lines(self) -> list[str]:
        u = self.units
        out = [
            f"scans: {self.scans} (pairs: {self.pairs})" + (f", missing from estimate: {self.missing}" if self.missing else ""),
            f"rotation error    mean {self.rotation_mean_deg:8.3f} deg   median {self.rotation_median_deg:8.3f} deg"
            f"   max {self.rotation_max_deg:8.3f} deg",
            f"translation error mean {self.translation_mean:8.4f} {u}     median {self.translation_median:8.4f} {u}"
            f"     max {self.translation_max:8.4f} {u}",
        ]
        if self.scene_size:
            out.append(f"scene size (bounding-box diagonal): {self.scene_size:.4f} {u}")
        for k, v in self.recall.items():
            out.append(f"registration recall @ {k}: {v:.3f}")
        return out


def load_poses(path: str | Path) -> tuple[dict[str, np.ndarray], str]:
    """Read ``poses.json`` (``{"scans": [{"name", "world_from_scan"}]}``) or a GT file
    (``{"world_from_scan": {name: 4x4}}``). Returns the poses and the units."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"cannot read poses: {exc}", path) from None
    units = str(data.get("units", "m")) if isinstance(data, dict) else "m"
    poses: dict[str, np.ndarray] = {}
    if isinstance(data, dict) and isinstance(data.get("scans"), list):
        for entry in data["scans"]:
            poses[str(entry["name"])] = validate_transform(entry["world_from_scan"], f"{path.name}: {entry['name']}")
    elif isinstance(data, dict) and isinstance(data.get("world_from_scan"), dict):
        for name, T in data["world_from_scan"].items():
            poses[str(name)] = validate_transform(T, f"{path.name}: {name}", tol=1e-3)
    else:
        raise ConfigError("expected {'scans': [...]} or {'world_from_scan': {...}}", path)
    return poses, units


def parse_threshold(text: str) -> tuple[float, bool]:
    """``"0.05"`` -> (0.05, absolute); ``"2%"`` -> (0.02, fraction of the scene size)."""
    t = text.strip()
    if t.endswith("%"):
        return float(t[:-1]) / 100.0, True
    return float(t), False


def evaluate(
    estimate: dict[str, np.ndarray],
    gt: dict[str, np.ndarray],
    rotation_thresholds: list[float] | None = None,
    translation_thresholds: list[str] | None = None,
    scene_size: float | None = None,
    units: str = "m",
) -> EvalReport:
    """Compare all pairwise relative poses; recall for every (rotation, translation) threshold pair."""
    rotation_thresholds = rotation_thresholds or [5.0]
    translation_thresholds = translation_thresholds or (["2%"] if scene_size else ["0.1"])
    names = [n for n in gt if n in estimate]
    missing = [n for n in gt if n not in estimate]
    errs: list[PairError] = []
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            r, t = pose_errors(invert(estimate[a]) @ estimate[b], invert(gt[a]) @ gt[b])
            errs.append(PairError(a, b, r, t))
    R = np.array([e.rotation_deg for e in errs]) if errs else np.zeros(1)
    Tr = np.array([e.translation for e in errs]) if errs else np.zeros(1)
    recall: dict[str, float] = {}
    for rt in rotation_thresholds:
        for tt in translation_thresholds:
            val, rel = parse_threshold(tt)
            if rel and not scene_size:
                raise ConfigError(f"threshold {tt} is relative to the scene size, which is unknown")
            thr = val * scene_size if rel and scene_size else val
            label = f"{rt:g} deg / {tt}" + (f" ({thr:.4g} {units})" if rel else f" {units}")
            ok = (R <= rt) & (Tr <= thr)
            recall[label] = float(ok.mean()) if errs else 0.0
    return EvalReport(
        pairs=len(errs), scans=len(names), missing=missing,
        rotation_mean_deg=float(R.mean()), rotation_median_deg=float(np.median(R)), rotation_max_deg=float(R.max()),
        translation_mean=float(Tr.mean()), translation_median=float(np.median(Tr)), translation_max=float(Tr.max()),
        scene_size=scene_size, recall=recall, units=units, errors=errs,
    )


def scene_size_of(points_world: list[np.ndarray]) -> float:
    """Diagonal of the 1st-99th percentile bounding box of the union of (world-frame) points."""
    allp = np.concatenate([p for p in points_world if len(p)], axis=0)
    lo, hi = np.percentile(allp, [1, 99], axis=0)
    return float(np.linalg.norm(hi - lo))
