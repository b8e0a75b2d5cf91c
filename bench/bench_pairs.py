"""Candidate-pair prior: how many registrations it saves and which true overlaps it keeps.

On every dataset with ground truth in ../shared/data (and synthetic sets), compare the ``knn`` candidate
strategy (shape-descriptor neighbours + acquisition order + prior poses) with all pairs: number of pairs,
and recall of the truly overlapping pairs (overlap >= 10 % under the ground-truth poses, on the working
copies). Then the whole pipeline with ``knn`` candidates (k = 4 and 10, with the spatial rounds) against
all pairs on the real datasets, side by side: pairs registered and the final errors over all pairs of
scans. Pair results are shared with ``bench_global.py`` (the cache under bench/results/<dataset>), so
after it this part only runs the global stages.

    python bench/bench_pairs.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import RESULTS, real_datasets, setup_logging, table, write_results  # noqa: E402
from engine.app.evaluation import evaluate, load_poses, scene_size_of  # noqa: E402
from engine.app.pipeline import Pipeline  # noqa: E402
from engine.core.config import CandidatePairsConfig, PipelineConfig  # noqa: E402
from engine.core.geometry import transform_points  # noqa: E402
from engine.io import read_folder  # noqa: E402
from engine.matching.pairs import select_pairs  # noqa: E402


def true_overlaps(pipe: Pipeline, gt: dict, thr_factor: float = 1.0) -> set[tuple[str, str]]:
    tau = thr_factor * pipe.resolution.voxel
    world = {n: transform_points(gt[n], w.coarse) for n, w in pipe.working.items()}
    trees = {n: cKDTree(p) for n, p in world.items()}
    names = list(world)
    out = set()
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            d1, _ = trees[b].query(world[a], distance_upper_bound=tau)
            d2, _ = trees[a].query(world[b], distance_upper_bound=tau)
            if max(np.mean(d1 < tau), np.mean(d2 < tau)) >= 0.10:
                out.add((a, b))
    return out


def main() -> int:
    setup_logging()
    rows = []
    for k in (4, 6, 10):
        for ds in real_datasets():
            gt, _ = load_poses(ds.gt_path)
            scans = [s for s in read_folder(ds.folder).scans if s.name in gt]
            pipe = Pipeline(scans, PipelineConfig(), work_dir=RESULTS / ds.name)
            pipe.prepare()
            truth = true_overlaps(pipe, gt)
            ordered = [pipe.working[n] for n in pipe.info]
            pairs, _ = select_pairs(ordered, CandidatePairsConfig(strategy="knn", neighbours=k))
            chosen = {tuple(sorted(p)) for p in pairs}
            truth_s = {tuple(sorted(p)) for p in truth}
            n = len(scans)
            rows.append({
                "dataset": ds.name, "k": k, "scans": n, "all_pairs": n * (n - 1) // 2, "knn_pairs": len(pairs),
                "pairs_per_scan": len(pairs) / n, "true_overlaps": len(truth_s),
                "recall": len(chosen & truth_s) / max(len(truth_s), 1),
            })
    cols = [("dataset", "dataset", ""), ("k", "k", "d"), ("scans", "scans", "d"), ("all_pairs", "all pairs", "d"),
            ("knn_pairs", "knn pairs", "d"), ("pairs_per_scan", "pairs/scan", ".1f"),
            ("true_overlaps", "true overlaps", "d"), ("recall", "recall of true overlaps", ".3f")]
    text = table(rows, cols)
    print(text)
    final = final_accuracy()
    ftext = table(final, [("dataset", "dataset", ""), ("candidates", "candidates", ""),
                          ("registered", "pairs registered", "d"), ("accepted", "accepted", "d"),
                          ("re_mean", "RE mean deg", ".3f"), ("te_mean", "TE mean", ".4f"),
                          ("recall", "recall", ".3f"), ("re_ratio", "RE/all pairs", ".2f"),
                          ("te_ratio", "TE/all pairs", ".2f")])
    print(ftext)
    write_results(
        RESULTS / "pairs.md",
        "# Candidate pairs\n\n```\n" + text + "\n```\n\n## The whole pipeline: knn candidates against all pairs\n\n"
        "Errors over all pairs of scans, recall at 5 deg / 2 % of the scene size, translations in scene units.\n\n"
        "```\n" + ftext + "\n```\n", {"candidates": rows, "pipeline": final})
    return 0


def final_accuracy() -> list[dict]:
    """R+TR+TA with ``knn`` candidates (k = 4, 10; spatial rounds on) and with all pairs, in one run."""
    rows: list[dict] = []
    for ds in real_datasets():
        gt, units = load_poses(ds.gt_path)
        scans = [s for s in read_folder(ds.folder).scans if s.name in gt]
        size = scene_size_of([transform_points(gt[s.name], s.points) for s in scans])
        base = None
        for label, cand in (("all pairs", CandidatePairsConfig(strategy="all")),
                            ("knn k=4", CandidatePairsConfig(strategy="knn", neighbours=4)),
                            ("knn k=10", CandidatePairsConfig(strategy="knn", neighbours=10))):
            cfg = PipelineConfig()
            cfg.pairwise.candidates = cand
            pipe = Pipeline(scans, cfg, work_dir=RESULTS / ds.name)
            pipe.run()
            rep = evaluate(pipe.poses(), gt, [5.0], ["2%"], size, units)
            row = {"dataset": ds.name, "candidates": label, "registered": len(pipe.graph.edges),
                   "accepted": sum(e.accepted for e in pipe.graph.edges), "re_mean": rep.rotation_mean_deg,
                   "te_mean": rep.translation_mean, "recall": next(iter(rep.recall.values()))}
            base = base or row
            row["re_ratio"] = row["re_mean"] / max(base["re_mean"], 1e-12)
            row["te_ratio"] = row["te_mean"] / max(base["te_mean"], 1e-12)
            rows.append(row)
    return rows


if __name__ == "__main__":
    raise SystemExit(main())
