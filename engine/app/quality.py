"""The quality of a finished alignment against the user's tolerances: pose sigmas, edge residuals and loop
misclosures, with a pass/fail verdict for the report, the GUI and ``wednesday align``'s exit code (4).

A tolerance left unset (``null``) is not checked. Lengths are in scan units, angles in degrees.
"""

from __future__ import annotations

import logging
from typing import Any

from engine.core.config import TolerancesConfig
from engine.core.graph import edge_rmse

log = logging.getLogger(__name__)

#: exit code of ``wednesday align`` when a tolerance fails (the alignment finished and was written)
TOLERANCE_EXIT_CODE = 4


def _residual_stats(edges: list[Any], stages: list[str]) -> dict[str, Any]:
    """Median and max rotation residual (degrees) and RMSE of ``edges`` under the final poses."""
    import numpy as np

    rot, rms = [], []
    for e in edges:
        v, stage = edge_rmse(e, stages)
        if v is not None:
            rms.append(v)
        r = e.residuals.get(stage) if stage else None
        if r and r.get("rotation_deg") is not None:
            rot.append(float(r["rotation_deg"]))
    return {"edges": len(edges),
            "rotation_median_deg": float(np.median(rot)) if rot else None, "rotation_max_deg": max(rot, default=None),
            "rmse_median": float(np.median(rms)) if rms else None, "rmse_max": max(rms, default=None)}


def _check_links(graph: Any, stages: list[str]) -> dict[str, Any]:
    """The check links' residuals under the final poses beside those of the edges that were used: the check
    links took no part in the solution, so they say how well it holds on data it did not see."""
    held = [e for e in graph.edges if e.check_link and e.enabled]
    used = [e for e in graph.edges if graph.is_used(e)]
    return {"held_out": [list(e.key) for e in held], "check": _residual_stats(held, stages),
            "used": _residual_stats(used, stages)}


def quality_document(pipeline: Any) -> dict[str, Any]:
    """Pose uncertainty, loop misclosures and the tolerance checks of ``pipeline`` (JSON-safe): what
    ``summary.json`` holds under ``quality`` and the report shows at its top."""
    tol: TolerancesConfig = pipeline.config.tolerances
    unc = pipeline.pose_uncertainty()
    if unc is None:
        return {"checked": False, "text": "not checked: the alignment did not finish", "passed": None,
                "failures": [], "uncertainty": {}, "loops": {"count": 0, "worst": []}}
    loops = pipeline.loops()
    graph = pipeline.graph
    stages = list(pipeline.stages)
    rmse = {e.key: edge_rmse(e, stages)[0] for e in graph.edges if graph.is_used(e)}
    free = [n for n, u in unc.items() if not u.reference]
    worst_rot = max(free, key=lambda n: unc[n].rotation_sigma_deg, default=None)
    worst_pos = max(free, key=lambda n: unc[n].position_sigma, default=None)
    failures: list[dict[str, Any]] = []

    def check(kind: str, what: str, value: float | None, limit: float | None) -> None:
        if limit is not None and value is not None and value > limit:
            failures.append({"kind": kind, "what": what, "value": value, "limit": limit})

    for n in free:
        check("rotation sigma (deg)", n, unc[n].rotation_sigma_deg, tol.max_rotation_sigma_deg)
        check("position sigma", n, unc[n].position_sigma, tol.max_position_sigma)
    for (s, t), v in rmse.items():
        check("edge RMSE", f"{s} -> {t}", v, tol.max_edge_rmse)
    for lp in loops:
        label = " -> ".join(lp.scans)
        check("loop rotation misclosure (deg)", label, lp.rotation_deg, tol.max_loop_rotation_deg)
        check("loop translation misclosure", label, lp.translation, tol.max_loop_translation)
    limits = {k: v for k, v in tol.model_dump().items() if v is not None}
    checks = _check_links(graph, stages)
    if not limits:
        text = "no tolerance set (config: tolerances)"
        passed: bool | None = None
    elif failures:
        text = f"FAIL: {len(failures)} value(s) beyond the tolerances"
        passed = False
    else:
        text = f"PASS: every value within the tolerances ({', '.join(f'{k} {v:g}' for k, v in limits.items())})"
        passed = True
    return {
        "checked": True, "passed": passed, "text": text, "tolerances": limits, "failures": failures,
        "uncertainty": {n: u.to_dict() for n, u in unc.items()},
        "worst_rotation_sigma": None if worst_rot is None else
        {"scan": worst_rot, "deg": unc[worst_rot].rotation_sigma_deg},
        "worst_position_sigma": None if worst_pos is None else
        {"scan": worst_pos, "value": unc[worst_pos].position_sigma},
        "loops": {"count": len(loops), "worst": [lp.to_dict() for lp in loops]},  # every loop, worst first
        "max_edge_rmse": max((v for v in rmse.values() if v is not None), default=None),
        "check_links": checks,
        # the pose graph's a posteriori variance factor: the sigmas are scaled by its square root when above 1
        "variance_factor": pipeline.variance_factor[0], "variance_dof": pipeline.variance_factor[1],
    }


__all__ = ["TOLERANCE_EXIT_CODE", "quality_document"]
