"""Saving and loading the denoiser's weights.

A weights file is a ``torch.save`` of a plain dictionary (loadable with ``weights_only=True``)::

    {"format": "wednesday-diffusion-1", "denoiser": {...}, "schedule": {...},
     "features": {"name": "descriptor", "dim": 50}, "state_dict": {name: tensor}, "meta": {...}}

The shipped weights are ``assets/diffusion/diffusion.pt`` (``assets/diffusion/README.md`` has the command
and the data recipe that made them); :func:`load_model` returns them by default.
"""

from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from engine.core.errors import StageError
from engine.diffusion.denoiser import DenoiserConfig, PoseDenoiser
from engine.diffusion.diffuser import NoiseSchedule, ScheduleConfig

log = logging.getLogger(__name__)

FORMAT = "wednesday-diffusion-1"
STAGE = "diffusion_refinement"

#: the shipped weights
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[2] / "assets" / "diffusion" / "diffusion.pt"


class DiffusionWeightsError(StageError):
    """The denoiser's weights are missing, unreadable or do not fit the network."""

    def __init__(self, path: str | Path, reason: str):
        self.path = Path(path)
        super().__init__(STAGE, f"diffusion weights {self.path}: {reason}")
        self.hint = (
            "Use the shipped assets/diffusion/diffusion.pt (see assets/diffusion/README.md), train weights with "
            "`python -m engine.diffusion.train`, or set diffusion_refinement.weights to a weights file."
        )


@dataclass
class DiffusionModel:
    """A loaded denoiser with everything needed to use it."""

    net: PoseDenoiser
    schedule: NoiseSchedule
    features: str
    feature_dim: int
    path: Path
    digest: str
    meta: dict[str, Any] = field(default_factory=dict)


def save_weights(
    net: PoseDenoiser, schedule: ScheduleConfig, features: str, path: str | Path, meta: dict[str, Any] | None = None
) -> Path:
    """Write ``net``'s weights with its architecture, schedule and feature extractor (atomic)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {
        "format": FORMAT,
        "denoiser": net.config.to_dict(),
        "schedule": schedule.to_dict(),
        "features": {"name": features, "dim": net.config.feature_dim},
        "state_dict": {k: v.detach().clone().float() for k, v in net.state_dict().items()},
        "meta": dict(meta or {}),
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)
    return path


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


_CACHE: dict[tuple[str, int, int], DiffusionModel] = {}


def load_model(path: str | Path | None = None) -> DiffusionModel:
    """The denoiser of ``path`` (default: the shipped weights) in eval mode (cached per file version).

    Raises
    ------
    DiffusionWeightsError
        (a :class:`engine.core.errors.StageError`) if the file is missing, unreadable or does not fit.
    """
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    if not path.is_file():
        raise DiffusionWeightsError(path, "file not found")
    st = os.stat(path)
    key = (str(path.resolve()), st.st_mtime_ns, st.st_size)
    if key in _CACHE:
        return _CACHE[key]
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a broken file
        raise DiffusionWeightsError(path, f"cannot read ({type(exc).__name__}: {exc})") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        fmt = blob.get("format") if isinstance(blob, dict) else None
        raise DiffusionWeightsError(path, f"not a diffusion weights file (format {fmt!r}, expected {FORMAT!r})")
    try:
        cfg = DenoiserConfig.from_dict(blob["denoiser"])
        sched = NoiseSchedule(ScheduleConfig.from_dict(blob["schedule"]))
        feats = blob["features"]
        net = PoseDenoiser(cfg)
        net.load_state_dict(blob["state_dict"])
    except Exception as exc:  # noqa: BLE001
        raise DiffusionWeightsError(path, f"does not fit the network ({type(exc).__name__}: {exc})") from None
    net.eval()
    model = DiffusionModel(net, sched, str(feats["name"]), int(feats["dim"]), path, _digest(path),
                           dict(blob.get("meta", {})))
    _CACHE.clear()
    _CACHE[key] = model
    log.debug("loaded diffusion weights %s (%s features)", path, model.features)
    return model
