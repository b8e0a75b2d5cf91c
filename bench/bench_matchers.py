"""Multiway with each pairwise matcher: the whole pipeline with ODIN edges against the same with classical
edges, on every dataset with ground truth in ../shared/data.

Each run goes on with the largest connected group of scans (``disconnected: largest_component``), so a
matcher whose accepted edges leave the graph in pieces is still measured: the table gives the groups, the
scans aligned, the accepted edges that are wrong (more than 5 deg or 2% of the scene size from the ground
truth), and the errors over the pairs of aligned scans.

Pair results are cached per matcher under bench/results/<dataset>/ (classical) and
bench/results/<dataset>-odin/ (ODIN), so a second run only re-runs the global stages.

    python bench/bench_matchers.py [--only NAME]

Results: bench/results/matchers.md and .json; with ``--only NAME``, matchers-NAME.md and .json.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import (  # noqa: E402
    RESULTS,
    log,
    real_datasets,
    results_path,
    setup_logging,
    stopwatch,
    table,
    write_results,
)
from engine.app.evaluation import evaluate, load_poses, scene_size_of  # noqa: E402
from engine.app.pipeline import Pipeline  # noqa: E402
from engine.core.config import PipelineConfig  # noqa: E402
from engine.core.errors import WednesdayError  # noqa: E402
from engine.core.geometry import invert, pose_errors, transform_points  # noqa: E402
from engine.io import read_folder  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", help="run only datasets whose name contains this (results: matchers-NAME.md)")
    ap.add_argument("--workers", type=int, default=0)
    args = ap.parse_args()
    setup_logging()
    rows = []
    for ds in real_datasets(args.only):
        gt, units = load_poses(ds.gt_path)
        scans = [s for s in read_folder(ds.folder).scans if s.name in gt]
        size = scene_size_of([transform_points(gt[s.name], s.points) for s in scans])
        for matcher in ("classical", "odin"):
            cfg = PipelineConfig(disconnected="largest_component")
            cfg.pairwise.matcher = matcher
            cfg.pairwise.workers = args.workers
            work = RESULTS / (ds.name if matcher == "classical" else f"{ds.name}-odin")
            pipe = Pipeline(scans, cfg, work_dir=work)
            with stopwatch() as sw:
                try:
                    pipe.run()
                except WednesdayError as exc:
                    rows.append({"dataset": ds.name, "matcher": matcher, "note": f"failed: {exc}"[:100]})
                    continue
            pw = pipe.results["pairwise"]
            n_w = args.workers or (os.cpu_count() or 1)
            graph = pipe.graph
            aligned = graph.included_names()
            rep = evaluate({n: T for n, T in pipe.poses().items() if n in aligned}, gt, [5.0], ["2%"], size, units)
            wrong = 0
            for e in graph.edges:
                if e.accepted:
                    re, te = pose_errors(e.target_from_source, invert(gt[e.target]) @ gt[e.source])
                    wrong += int(re > 5.0 or te > 0.02 * size)
            rows.append({
                "dataset": ds.name, "matcher": matcher, "accepted": pw.summary["accepted"], "wrong": wrong,
                "groups": len(graph.components()), "aligned": f"{len(aligned)}/{len(scans)}",
                "pairs": pw.summary["candidate_pairs"],
                "pair_s": sum(r.seconds for r in pw.results) / max(len(pw.results), 1),
                "pairwise_s": sum(r.seconds for r in pw.results) / n_w,
                "re_mean": rep.rotation_mean_deg, "re_med": rep.rotation_median_deg,
                "te_mean": rep.translation_mean, "te_med": rep.translation_median,
                "recall": next(iter(rep.recall.values())), "wall_s": sw["s"],
            })
            log.info("%s / %s: %s", ds.name, matcher, rows[-1])
    cols = [("dataset", "dataset", ""), ("matcher", "matcher", ""), ("pairs", "pairs", "d"),
            ("accepted", "accepted", "d"), ("wrong", "wrong", "d"), ("groups", "groups", "d"),
            ("aligned", "aligned", ""), ("pair_s", "s/pair", ".2f"), ("pairwise_s", "pairwise s", ".0f"),
            ("re_mean", "RE mean deg", ".3f"), ("re_med", "RE med", ".3f"), ("te_mean", "TE mean", ".4f"),
            ("te_med", "TE med", ".4f"), ("recall", "recall", ".3f"), ("note", "note", "")]
    text = table(rows, cols)
    print(text)
    write_results(results_path("matchers", args.only),
                  "# Multiway with each pairwise matcher (full pipeline, R+TR+TA)\n\nRecall at 5 deg / 2% of the scene "
                  "size; errors over all pairs of the aligned scans (the largest connected group); 'wrong': "
                  "accepted edges more than 5 deg or 2% of the scene size from the ground truth; 'groups': "
                  "connected groups of the enabled edges.\n\n```\n" + text + "\n```\n", {"rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
