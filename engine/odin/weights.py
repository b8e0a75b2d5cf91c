"""Saving and loading ODIN weights.

A weights file is a ``torch.save`` of a plain dictionary (loadable with ``weights_only=True``)::

    {"format": "odin-weights-1", "model_config": {...}, "state_dict": {name: tensor}, "meta": {...}}

The shipped weights live in ``assets/odin/odin.pt`` (see ``assets/odin/README.md`` for how they were made)
and are what :func:`load_model` returns by default.
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path
from typing import Any

import torch

from engine.core.errors import WednesdayError
from engine.odin.config import ModelConfig
from engine.odin.model import OdinNet

log = logging.getLogger(__name__)

FORMAT = "odin-weights-1"

#: the shipped weights
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[2] / "assets" / "odin" / "odin.pt"


class WeightsError(WednesdayError):
    """ODIN weights are missing, unreadable or do not fit the network."""

    def __init__(self, path: str | Path, reason: str):
        self.path = Path(path)
        self.reason = reason
        self.hint = "Use the shipped assets/odin/odin.pt or train new weights with `python -m engine.odin.train`."
        super().__init__(f"ODIN weights {self.path}: {reason}")


def save_weights(net: OdinNet, path: str | Path, meta: dict[str, Any] | None = None, half: bool = False) -> Path:
    """Write ``net``'s weights (optionally as float16) with its model config."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sd = {k: (v.detach().half() if half and v.is_floating_point() else v.detach()).clone()
          for k, v in net.state_dict().items()}
    blob = {"format": FORMAT, "model_config": net.config.to_dict(), "state_dict": sd, "meta": dict(meta or {})}
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)
    return path


def read_weights(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise WeightsError(path, "file not found")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a broken file
        raise WeightsError(path, f"cannot read ({exc})") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise WeightsError(path, f"not an ODIN weights file (format {blob.get('format') if isinstance(blob, dict) else None!r})")
    return blob


def load_model(path: str | Path | None = None) -> OdinNet:
    """The network with the weights of ``path`` (default: the shipped weights), in eval mode."""
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    blob = read_weights(path)
    net = OdinNet(ModelConfig.from_dict(blob["model_config"]))
    sd = {k: v.float() if v.is_floating_point() else v for k, v in blob["state_dict"].items()}
    try:
        net.load_state_dict(sd)
    except RuntimeError as exc:
        raise WeightsError(path, f"does not fit the network: {exc}") from None
    net.eval()
    log.debug("loaded ODIN weights %s (%s)", path, blob.get("meta", {}).get("trained", "?"))
    return net


def weights_digest(path: str | Path | None = None) -> str:
    """Short content hash of a weights file (for cache keys)."""
    path = Path(path) if path is not None else DEFAULT_WEIGHTS
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]
