"""JSON-safe encoding of the engine's result dataclasses (no pickle: project files stay readable, safe to
open and independent of Python object layouts).

Numpy arrays become ``{"__nd__": [...], "dtype": ...}``; tuple dictionary keys (edge keys) become
``"source\\x1ftarget"`` strings; dataclasses become dictionaries with a ``"__type__"`` name resolved against
an allow-list of the engine's own result types.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

_SEP = "\x1f"


def _registry() -> dict[str, type]:
    from engine.stages.base import StageResult
    from engine.stages.pairwise import PairwiseResult
    from engine.stages.rotation_averaging import RotationResult
    from engine.stages.spanning_tree import TreeResult
    from engine.stages.translation_averaging import PositionResult
    from engine.stages.translation_reestimation import TranslationResult

    types: list[type] = [StageResult, PairwiseResult, RotationResult, TreeResult, PositionResult, TranslationResult]
    try:
        from engine.stages.diffusion_refinement import DiffusionResult

        types.append(DiffusionResult)
    except ImportError:  # the stage is optional
        pass
    return {t.__name__: t for t in types}


def encode(obj: Any) -> Any:
    """Encode into JSON-compatible values."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        if type(obj).__name__ == "PairwiseResult":
            # pair results live in their own table; keep only the summary part here
            fields = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj) if f.name != "results"}
        else:
            fields = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
        return {"__type__": type(obj).__name__, **{k: encode(v) for k, v in fields.items()}}
    if isinstance(obj, np.ndarray):
        return {"__nd__": obj.tolist(), "dtype": str(obj.dtype)}
    if isinstance(obj, np.generic):
        return encode(obj.item())
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            key = _SEP.join(str(x) for x in k) if isinstance(k, tuple) else str(k)
            out[key] = encode(v)
        if any(isinstance(k, tuple) for k in obj):
            out["__tuple_keys__"] = True
        return out
    if isinstance(obj, list | tuple):
        return [encode(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return {"__float__": repr(obj)}
    if hasattr(obj, "value") and type(obj).__module__.startswith("engine"):
        return obj.value  # enums
    return obj


def _edge_lists(v: Any) -> Any:
    """Lists of [source, target] pairs come back as lists of tuples (edge keys are tuples)."""
    if isinstance(v, list) and v and all(
        isinstance(x, list) and len(x) == 2 and all(isinstance(y, str) for y in x) for x in v
    ):
        return [tuple(x) for x in v]
    return v


def decode(data: Any) -> Any:
    """Inverse of :func:`encode`."""
    if isinstance(data, list):
        return [decode(v) for v in data]
    if not isinstance(data, dict):
        return data
    if "__nd__" in data:
        return np.asarray(data["__nd__"], dtype=data.get("dtype", "float64"))
    if "__float__" in data:
        return float(data["__float__"])
    if "__type__" in data:
        types = _registry()
        name = data["__type__"]
        if name not in types:
            raise ValueError(f"unknown result type {name!r}")
        cls = types[name]
        names = {f.name for f in dataclasses.fields(cls)}
        kwargs = {k: _edge_lists(decode(v)) for k, v in data.items() if k in names}
        return cls(**kwargs)
    tuple_keys = data.get("__tuple_keys__", False)
    out: dict[Any, Any] = {}
    for k, v in data.items():
        if k == "__tuple_keys__":
            continue
        key: Any = tuple(k.split(_SEP)) if tuple_keys and _SEP in k else k
        out[key] = decode(v)
    return out
