"""Where the classical matcher spends its time, step by step, on the candidate pairs the pipeline registers.

For each dataset (the Stanford bunny: all 45 pairs; a 3DMatch scene: a seeded sample of its candidate pairs,
chosen by the pipeline's own rule, ``engine.matching.pairs.select_pairs``), the scans are prepared as the
pipeline prepares them (one working resolution, ``prepare_scan``), then every pair is registered by
:func:`engine.matching.classical.register_pair` with its per-step timings on: features (FPFH matching),
SC^2 hypotheses, coarse ICP and verification of the distinct hypotheses, fine ICP and verification of the best
ones, the decision, the GICP polish and the stored correspondences. Rows for accepted and rejected pairs
separately, each step's share of the total; one process, one thread.

    .venv/bin/python bench/bench_profile.py [--only bunny|3dmatch] [--max-pairs 80]
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.common import results_path, setup_logging, shared_data, table, write_results  # noqa: E402
from engine.core.config import ClassicalMatcherConfig, PipelineConfig, ResolutionConfig, VerificationConfig  # noqa: E402
from engine.io import read_folder  # noqa: E402
from engine.matching.classical import register_pair  # noqa: E402
from engine.matching.pairs import select_pairs  # noqa: E402
from engine.matching.preprocess import prepare_scan  # noqa: E402
from engine.matching.resolution import choose_resolution  # noqa: E402

log = logging.getLogger("bench.profile")

STEPS = ["features", "hypotheses", "coarse_icp", "coarse_verify", "fine_icp", "fine_verify", "decision", "polish",
         "correspondences"]
DATASETS = {"bunny": "stanford_bunny_scans", "3dmatch": "3dmatch_sun3d-hotel_umd-maryland_hotel3"}


def profile(folder: Path, max_pairs: int, seed: int) -> tuple[list[dict], dict]:
    scans = read_folder(folder).scans
    cfg = PipelineConfig()
    res = choose_resolution([s.points for s in scans], ResolutionConfig(), seed)
    t0 = time.perf_counter()
    ws = [prepare_scan(s, res, ClassicalMatcherConfig(), max_layering=VerificationConfig().max_layering) for s in scans]
    prep = time.perf_counter() - t0
    pairs, how = select_pairs(ws, cfg.pairwise.candidates)
    chosen = pairs
    if len(pairs) > max_pairs:
        idx = np.sort(np.random.default_rng(seed).choice(len(pairs), size=max_pairs, replace=False))
        chosen = [pairs[i] for i in idx]
    by = {w.name: w for w in ws}
    rows = []
    for a, b in chosen:
        timings: dict[str, float] = {}
        r = register_pair(by[b], by[a], res, cfg.pairwise.classical, cfg.pairwise.verification, seed, timings=timings)
        rows.append({"pair": f"{b}->{a}", "accepted": bool(r.accepted), "seconds": r.seconds,
                     "hypotheses": int(r.metrics.get("hypotheses", 0)), **{s: timings.get(s, 0.0) for s in STEPS}})
    meta = {"scans": len(ws), "candidates": len(pairs), "profiled": len(chosen), "rule": how, "voxel": res.voxel,
            "prepare_seconds": prep, "prepare_seconds_per_scan": prep / len(ws)}
    return rows, meta


def summary_rows(name: str, rows: list[dict]) -> list[dict]:
    out = []
    for label, sel in (("all", rows), ("accepted", [r for r in rows if r["accepted"]]),
                       ("rejected", [r for r in rows if not r["accepted"]])):
        if not sel:
            continue
        total = sum(r["seconds"] for r in sel)
        row = {"dataset": name, "pairs": f"{label} ({len(sel)})", "s/pair": total / len(sel),
               "median s": float(np.median([r["seconds"] for r in sel]))}
        for s in STEPS:
            row[s] = 100.0 * sum(r[s] for r in sel) / total if total else 0.0
        out.append(row)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=sorted(DATASETS), default=None)
    ap.add_argument("--max-pairs", type=int, default=80, help="candidate pairs profiled per dataset (seeded sample)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    setup_logging(args.verbose)
    root = shared_data()
    if root is None:
        log.error("../shared/data is not there: nothing to profile")
        return 2
    all_rows, summary, metas = {}, [], {}
    for key, folder in DATASETS.items():
        if args.only and key != args.only:
            continue
        if not (root / folder).is_dir():
            log.warning("skipping %s: %s not found", key, root / folder)
            continue
        rows, meta = profile(root / folder, args.max_pairs, args.seed)
        all_rows[key], metas[key] = rows, meta
        summary += summary_rows(key, rows)
        log.info("%s: %d pairs profiled", key, len(rows))
    cols = [("dataset", "dataset", "s"), ("pairs", "pairs", "s"), ("s/pair", "s/pair", ".3f"),
            ("median s", "median s", ".3f")] + [(s, f"{s} %", ".1f") for s in STEPS]
    lines = ["# Classical matcher: time per step", "",
             "Each row: the pairs' mean seconds per pair, the median, and each step's share of the total (%). One "
             "process, one thread; the scans prepared as the pipeline prepares them (preparation is per scan, "
             "not per pair: below).", "", "```", table(summary, cols), "```", ""]
    for key, m in metas.items():
        lines.append(f"* {key}: {m['scans']} scans, {m['candidates']} candidate pairs ({m['rule']}), "
                     f"{m['profiled']} profiled; voxel {m['voxel']:.4g}; preparation {m['prepare_seconds']:.1f} s "
                     f"({m['prepare_seconds_per_scan']:.2f} s per scan)")
    path = write_results(results_path("profile", args.only), "\n".join(lines) + "\n",
                         {"summary": summary, "meta": metas, "pairs": all_rows})
    print("\n".join(lines))
    print(f"written: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
