"""Levelled registration (4 DoF: heading and translation) against 6 DoF, and how well a scan's data tells
its up axis.

In one run:

1. ``measure-up``: the up estimate the pipeline uses (:func:`engine.matching.preprocess.up_of_scan`) on
   levelled synthetic setups (three per site on six sites, two per room in six rooms; scanner noise, 0.5 %
   outliers on the sites) and on tilted ones
   (0.25°, 0.5°, 1° and 3° about a random horizontal axis): the error of the estimated up axis on the
   levelled ones (the basis of ``LEVEL_TOLERANCE_DEG``) and the estimated against the true tilt.
2. ``align``: synthetic levelled surveys (sites and rooms scanned by the virtual terrestrial scanner), each
   aligned from scratch with ``levelled: on`` and ``levelled: off`` in the same run: wall time of the
   pairwise stage and of the whole run, accepted pairs, and the errors over all pairs of scans against the
   synthetic truth (rotation, translation, recall at 1° / 5 cm), with the 4 DoF / 6 DoF ratios.

    python bench/bench_levelled.py [--only measure-up|align] [--surveys site:6:13,site:6:21,room:6:5]

Results: bench/results/levelled.md and .json (``--only``: levelled-NAME.md). All data is synthetic.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import log, results_path, setup_logging, table, write_results  # noqa: E402
from engine.app.evaluation import evaluate  # noqa: E402
from engine.app.pipeline import Pipeline  # noqa: E402
from engine.core.config import ClassicalMatcherConfig, PipelineConfig, ResolutionConfig  # noqa: E402
from engine.core.geometry import so3_exp  # noqa: E402
from engine.core.scan import Scan  # noqa: E402
from engine.matching.level import LEVEL_TOLERANCE_DEG, MEASURED_UP_ERROR_DEG  # noqa: E402
from engine.matching.preprocess import prepare_scan  # noqa: E402
from engine.matching.resolution import choose_resolution  # noqa: E402
from engine.synthetic import make_dataset  # noqa: E402
from engine.synthetic.scenes import make_room_scene, make_site_scene  # noqa: E402
from engine.synthetic.sensors import scan_terrestrial  # noqa: E402

PARTS = ("measure-up", "align")


def _up_of(scan: Scan) -> tuple[float | None, str]:
    res = choose_resolution([scan.points], ResolutionConfig())
    ws = prepare_scan(scan, res, ClassicalMatcherConfig(), with_features=False)
    u = ws.up  # as the pipeline decides (engine.matching.preprocess.up_of_scan)
    assert u is not None
    return u.deviation_deg, u.why


def measure_up() -> tuple[str, dict]:
    rows, levelled = [], []
    for seed in range(6):
        site = make_site_scene(seed, extent=50.0)
        rng = np.random.default_rng(seed)
        for k in range(3):
            pos = [*rng.uniform(-15, 15, 2), 1.6]
            s = scan_terrestrial(site, pos, seed * 10 + k, h_res_deg=0.3, v_res_deg=0.3, noise_sigma=0.004,
                                 range_noise_per_m=0.0001, outlier_fraction=0.005)
            dev, why = _up_of(s.to_scan(f"site{seed}-{k}"))
            rows.append({"scene": f"site {seed}", "setup": k, "tilt": 0.0, "estimated": dev, "why": why})
        room = make_room_scene(seed)
        for k in range(2):
            s = scan_terrestrial(room, [2.0 + k, 2.0, 1.5], seed * 10 + k, h_res_deg=0.3, v_res_deg=0.3,
                                 v_fov=(-60.0, 90.0), noise_sigma=0.002)
            dev, why = _up_of(s.to_scan(f"room{seed}-{k}"))
            rows.append({"scene": f"room {seed}", "setup": k, "tilt": 0.0, "estimated": dev, "why": why})
    levelled = [r["estimated"] for r in rows if r["estimated"] is not None]
    site = make_site_scene(1, extent=50.0)
    rng = np.random.default_rng(99)
    for tilt in (0.25, 0.5, 1.0, 3.0):
        for k in range(3):
            s = scan_terrestrial(site, [k * 3.0, 2.0, 1.6], 100 + k, h_res_deg=0.3, v_res_deg=0.3)
            axis = np.array([*rng.normal(size=2), 0.0])
            R = so3_exp(axis / np.linalg.norm(axis) * math.radians(tilt))
            sc = s.to_scan(f"tilted{tilt}-{k}")
            dev, why = _up_of(Scan(sc.name, sc.source_path, sc.points @ R.T))
            rows.append({"scene": "site 1", "setup": k, "tilt": tilt, "estimated": dev, "why": why})
    summary = {
        "levelled_setups": len(levelled), "levelled_of": sum(r["tilt"] == 0.0 for r in rows),
        "max_error_deg": float(max(levelled)), "median_error_deg": float(np.median(levelled)),
        "module_measured_error_deg": MEASURED_UP_ERROR_DEG, "tolerance_deg": LEVEL_TOLERANCE_DEG,
    }
    text = table(rows, [("scene", "scene", ""), ("setup", "setup", "d"), ("tilt", "true tilt (deg)", ".2f"),
                        ("estimated", "estimated (deg)", ".3f")])
    text += (f"\n\nLevelled setups with an up estimate: {summary['levelled_setups']} of {summary['levelled_of']}; "
             f"error max {summary['max_error_deg']:.3f}°, median {summary['median_error_deg']:.3f}° "
             f"(engine.matching.level: MEASURED_UP_ERROR_DEG {MEASURED_UP_ERROR_DEG}, tolerance "
             f"{LEVEL_TOLERANCE_DEG}°).")
    return text, {"rows": rows, "summary": summary}


def align(surveys: list[tuple[str, int, int]]) -> tuple[str, dict]:
    rows = []
    for kind, n, seed in surveys:
        kw = {"sensor": "terrestrial"} if kind == "room" else {}
        ds = make_dataset(kind, n, seed=seed, overlap="random", points_per_scan=20000, **kw)  # type: ignore[arg-type]
        per = {}
        for mode in ("on", "off"):
            with tempfile.TemporaryDirectory() as tmp:
                pl = Pipeline(ds.scans, PipelineConfig(levelled=mode), work_dir=tmp)  # type: ignore[arg-type]
                t0 = time.perf_counter()
                pl.run()
                wall = time.perf_counter() - t0
                est = {k: pl.graph.pose(k) for k in ds.gt_world_from_scan}
                ev = evaluate(est, ds.gt_world_from_scan, [1.0], ["0.05"])
                pw = pl.results["pairwise"]
                per[mode] = {
                    "survey": f"{kind}-{n}-s{seed}", "dof": "4" if mode == "on" else "6", "wall_s": wall,
                    "pairwise_s": pw.seconds, "accepted": pw.summary["accepted"], "pairs": pw.summary["candidate_pairs"],
                    "re_mean": ev.rotation_mean_deg, "re_max": ev.rotation_max_deg, "te_mean": ev.translation_mean,
                    "te_max": ev.translation_max, "recall": next(iter(ev.recall.values())),
                    "levelled": pl.level.why if pl.level else "",
                }
            log.info("%s %s: %s", kind, mode, per[mode])
        on, off = per["on"], per["off"]
        rows += [on, off, {"survey": on["survey"], "dof": "4/6",
                           "wall_s": on["wall_s"] / off["wall_s"], "pairwise_s": on["pairwise_s"] / off["pairwise_s"],
                           "re_mean": on["re_mean"] / max(off["re_mean"], 1e-12),
                           "te_mean": on["te_mean"] / max(off["te_mean"], 1e-12),
                           "recall": on["recall"] / off["recall"] if off["recall"] else float("nan")}]
    text = table(rows, [("survey", "survey", ""), ("dof", "DoF", ""), ("wall_s", "run (s | ratio)", ".3g"),
                        ("pairwise_s", "pairwise (s | ratio)", ".3g"), ("accepted", "accepted", "d"),
                        ("pairs", "pairs", "d"), ("re_mean", "RE mean (deg | ratio)", ".3g"),
                        ("re_max", "RE max", ".3g"), ("te_mean", "TE mean (m | ratio)", ".3g"),
                        ("te_max", "TE max", ".3g"), ("recall", "recall 1°/5cm", ".3f")])
    return text, {"rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=PARTS)
    ap.add_argument("--surveys", default="site:6:13,site:6:21,room:6:5",
                    help="KIND:SCANS:SEED,... synthetic levelled surveys for the align part")
    ap.add_argument("--verbose", "-v", action="store_true")
    args = ap.parse_args()
    setup_logging(args.verbose)
    surveys = [(k, int(n), int(s)) for k, n, s in (x.split(":") for x in args.surveys.split(","))]
    parts = [args.only] if args.only else list(PARTS)
    report = ["# Levelled registration (synthetic data)\n"]
    data: dict = {}
    for part in parts:
        text, d = measure_up() if part == "measure-up" else align(surveys)
        report.append(f"## {part}\n\n```\n{text}\n```\n")
        data[part] = d
        print(f"\n## {part}\n{text}", flush=True)  # noqa: T201
    write_results(results_path("levelled", args.only), "\n".join(report), data)


if __name__ == "__main__":
    main()
