"""Global stages benchmark: Wednesday's multiway stages against baselines on the same pairwise input.

For every dataset with ground truth in ../shared/data and for synthetic sets, pairwise registration runs
once (cached under bench/results/<dataset>/), then each multiway method runs on the same edges:

* spanning tree only (initialisation baseline)
* R+TA: rotation averaging + translation averaging (translation re-estimation skipped)
* R+TR+TA: Wednesday (rotation averaging, translation re-estimation, translation averaging)
* Shonan+TR+TA: gtsam Shonan averaging instead of L1+IRLS rotation averaging
* Open3D multiway: pose graph + global_optimization (LM, line process) from the spanning-tree poses
* the Open3D recipe end to end with its own FPFH + RANSAC + ICP pairs (bench.baselines.open3d_full_recipe),
  in every variant of bench.baselines.FULL_RECIPE_VARIANTS (start, overlap filter), each labelled with its
  settings, the best first; the pairs are computed once per dataset (cached) and shared by the variants
* diagnostics that use the ground truth: the global stages on GT-started edges, and a dense multi-view
  point-to-plane ICP of all pairs (bench.baselines.dense_multiview_icp) started at the ground truth and at
  Wednesday's poses: where the scans' own optimum lies relative to the ground truth

Metrics: mean/median rotation and translation errors over all pairs derived from the absolute poses,
registration recall (5 deg / 2 % of the scene size), and wall time per stage. A micro-benchmark compares
translation re-estimation (grid branch-and-bound) with exhaustive RANSAC on the real edges.

    python bench/bench_global.py [--only NAME] [--no-synthetic] [--out bench/results/global.md]

With ``--only NAME`` the results go to bench/results/global-NAME.md and .json (unless ``--out`` says
otherwise), so the full table in global.md stays as it is.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.baselines import (  # noqa: E402
    FULL_RECIPE_VARIANTS,
    dense_multiview_icp,
    ground_truth_started_edges,
    open3d_full_recipe,
    open3d_multiway,
)
from bench.common import (  # noqa: E402
    RESULTS,
    Dataset,
    log,
    protocol_metrics,
    protocol_section,
    real_datasets,
    results_path,
    setup_logging,
    stopwatch,
    synthetic_datasets,
    table,
    write_results,
)
from engine.app.evaluation import evaluate, load_poses, scene_size_of  # noqa: E402
from engine.app.pipeline import Pipeline  # noqa: E402
from engine.core.config import PipelineConfig  # noqa: E402
from engine.core.errors import WednesdayError  # noqa: E402
from engine.core.geometry import invert, pose_errors, transform_points  # noqa: E402
from engine.io import read_folder  # noqa: E402
from engine.stages.translation_reestimation import (  # noqa: E402
    exhaustive_ransac,
    implied_displacements,
    max_consensus_translation,
)

GLOBAL = ["rotation_averaging", "translation_reestimation", "translation_averaging"]
WEDNESDAY = "R+TR+TA (Wednesday)"
O3D_SAME = "Open3D multiway (LM + line process)"
UNPOLISHED = "R+TR+TA, edges without the GICP polish"
O3D_UNPOLISHED = "Open3D multiway on the edges without the polish"
O3D_FULL = "Open3D full recipe"  # the rows of its variants: f"{O3D_FULL}: {variant.label}"


def variants(base: PipelineConfig) -> dict[str, PipelineConfig]:
    d = base.model_dump()

    def cfg(**upd: object) -> PipelineConfig:
        return PipelineConfig.from_dict({**d, **upd})

    ra = dict(d["rotation_averaging"])
    return {
        "spanning tree": cfg(stages=["pairwise", "spanning_tree"]),
        "R+TA": cfg(skip=["translation_reestimation"]),
        WEDNESDAY: cfg(),
        "R+TR+TA, TR without bias correction": cfg(
            translation_reestimation={**d["translation_reestimation"], "bias_correction": False}),
        "Shonan+TR+TA": cfg(rotation_averaging={**ra, "method": "shonan"}),
    }


def edge_accuracy(dataset: str, label: str, pipe: Pipeline, gt: dict) -> dict:
    """Mean/median error against the ground truth of the enabled edges' own transforms."""
    err = np.array([pose_errors(e.target_from_source, invert(gt[e.target]) @ gt[e.source])
                    for e in pipe.graph.enabled_edges()])
    return {"dataset": dataset, "edges": label, "n": len(err),
            "re_mean": float(err[:, 0].mean()), "re_med": float(np.median(err[:, 0])),
            "te_mean": float(err[:, 1].mean()), "te_med": float(np.median(err[:, 1]))}


def run_dataset(ds: Dataset, workers: int, full_recipe: bool = True) -> tuple[list[dict], list[dict], list[dict]]:
    folder = read_folder(ds.folder)
    gt, units = load_poses(ds.gt_path)
    scans = [s for s in folder.scans if s.name in gt]
    size = scene_size_of([transform_points(gt[s.name], s.points) for s in scans])
    base = PipelineConfig()
    base.pairwise.workers = workers
    work = RESULTS / ds.name
    pipe = Pipeline(scans, base, work_dir=work)
    with stopwatch() as tp:
        pipe.run(only=["pairwise"])
    pw = pipe.results["pairwise"]
    log.info("%s: pairwise %.1f s (%s)", ds.name, tp["s"], pw.summary)
    rows = []

    # pairwise compute time: the per-pair times over the workers (a cached run takes seconds)
    n_workers = workers or (os.cpu_count() or 1)
    t_pair_compute = sum(r.seconds for r in pw.results) / n_workers

    def record(method: str, poses: dict, stage_times: dict[str, float], note: str = "",
               t_pairwise: float | None = None) -> None:
        rep = evaluate(poses, gt, [5.0], ["2%"], size, units)
        three = sum(stage_times.get(s, 0.0) for s in GLOBAL)
        rows.append({
            **protocol_metrics(ds.folder, poses),
            "dataset": ds.name, "method": method,
            "re_mean": rep.rotation_mean_deg, "re_med": rep.rotation_median_deg,
            "te_mean": rep.translation_mean, "te_med": rep.translation_median,
            "recall": next(iter(rep.recall.values())),
            "t_tree": stage_times.get("spanning_tree"), "t_three": three if three else None,
            "t_pairwise": t_pair_compute if t_pairwise is None else t_pairwise, "times": stage_times, "note": note,
        })

    def stage_times(q: Pipeline) -> dict[str, float]:
        return {s: q.results[s].seconds for s in q.stages if s in q.results}

    ran: dict[str, Pipeline] = {}
    for method, cfg in variants(base).items():
        q = pipe.branch(cfg)
        try:
            q.run()
        except WednesdayError as exc:
            rows.append({"dataset": ds.name, "method": method, "note": f"failed: {exc}"[:120]})
            continue
        record(method, q.poses(), stage_times(q))
        ran[method] = q
    # ablation: the same matcher without its last step, the GICP polish (its own pairwise run, cached),
    # and the Open3D pose graph on those edges, side by side with the rows above
    d = base.model_dump()
    d["pairwise"]["classical"]["polish"] = "none"
    raw = Pipeline(scans, PipelineConfig.from_dict(d), work_dir=work)
    try:
        raw.run()
        record(UNPOLISHED, raw.poses(), stage_times(raw))
        raw_tree = raw.branch(PipelineConfig.from_dict({**d, "stages": ["pairwise", "spanning_tree"]}))
        raw_tree.run()
        poses, secs = open3d_multiway(raw_tree, raw_tree.poses(), raw_tree._reference())
        record(O3D_UNPOLISHED, poses,
               {"spanning_tree": raw_tree.results["spanning_tree"].seconds, "open3d_global_optimization": secs})
    except Exception as exc:  # noqa: BLE001 - a failing ablation is a result
        rows.append({"dataset": ds.name, "method": "edges without the GICP polish", "note": f"failed: {exc}"[:120]})
    # diagnostic floor: the same global stages on edges ICP-refined from the ground truth
    oracle = ground_truth_started_edges(pipe, gt, base.seed)
    oracle.run()
    record("R+TR+TA on GT-started edges (diagnostic)", oracle.poses(), stage_times(oracle),
           note=f"every pair: the matcher's ICP from the GT pose, verified; {len(oracle.graph.enabled_edges())} accepted")
    # diagnostic of the ground truth itself: joint point-to-plane ICP of all pairs of the fine clouds,
    # from the ground truth and from Wednesday's poses: where the scans' own optimum lies
    clouds = {n: (pipe.working[n].fine, pipe.working[n].fine_normals) for n in pipe.graph.included_names()}
    starts = [("GT", gt)] + ([(WEDNESDAY, ran[WEDNESDAY].poses())] if WEDNESDAY in ran else [])
    for label, start in starts:
        with stopwatch() as tm:
            poses, info = dense_multiview_icp(clouds, start, pipe._reference(), pipe.resolution.fine_voxel)
        state = "converged" if info["last_step"] < 1e-7 else f"not converged, last step {info['last_step']:.1e}"
        record(f"dense multi-view ICP from {label.split(' (')[0]} (diagnostic)", poses,
               {"dense_multiview_icp": tm["s"]},
               note=f"all pairs, fine clouds, within 1 fine voxel; {info['iterations']} iterations, {state}")
    edge_rows = [edge_accuracy(ds.name, "Wednesday: accepted by the matcher", pipe, gt)]
    if WEDNESDAY in ran:
        edge_rows.append(edge_accuracy(ds.name, "Wednesday: enabled after R+TR+TA", ran[WEDNESDAY], gt))
    if "translation_averaging" in raw.results:
        edge_rows.append(edge_accuracy(ds.name, "without the polish: enabled after R+TR+TA", raw, gt))
    edge_rows.append(edge_accuracy(ds.name, "the matcher's ICP from GT, accepted", oracle, gt))
    # Open3D multiway recipe from the same spanning-tree poses
    try:
        tree_pipe = ran["spanning tree"]
        ref = tree_pipe._reference()
        poses, secs = open3d_multiway(tree_pipe, tree_pipe.poses(), ref)
        times = {"spanning_tree": tree_pipe.results["spanning_tree"].seconds, "open3d_global_optimization": secs}
        record(O3D_SAME, poses, times)
    except Exception as exc:  # a baseline failing is a result, not a crash
        rows.append({"dataset": ds.name, "method": O3D_SAME, "note": f"failed: {exc}"})
    # the full Open3D recipe with its own pairwise registration (RANSAC + ICP on all pairs, cached), in each
    # of its variants; the rows go in best first (ties at the table's precision keep the declared order)
    if full_recipe:
        pts = {s.name: s.points for s in scans}
        n_pairs = len(pts) * (len(pts) - 1) // 2
        first = len(rows)
        for k, variant in enumerate(FULL_RECIPE_VARIANTS):
            method = f"{O3D_FULL}: {variant.label}"
            try:
                res = open3d_full_recipe(pts, pipe.resolution.voxel, cache=str(work / "open3d_pairs.npz"),
                                         **variant.kwargs())
            except Exception as exc:  # noqa: BLE001 - a baseline failing is a result, not a crash
                rows.append({"dataset": ds.name, "method": method, "note": f"failed: {exc}"[:120], "variant": k})
                continue
            note = (("default; " if k == 0 else "") + f"{len(res.edges)}/{n_pairs} pairs kept, "
                    f"{res.edges_after_pruning} after pruning; LM, max corr 1.4 v, prune 0.25, loop-closure pref 5")
            if res.unreached:
                note += f"; start misses {len(res.unreached)} scans"
            record(method, res.poses, {"open3d_pairwise": res.pairwise_seconds,
                                       "open3d_global_optimization": res.optimization_seconds},
                   note=note, t_pairwise=res.pairwise_seconds)
            rows[-1]["variant"] = k
            log.info("%s: %s: RE %.3f deg, %d/%d pairs kept, pairwise %.1f s%s, pose graph %.3f s", ds.name, method,
                     rows[-1]["re_mean"], len(res.edges), n_pairs, res.pairwise_seconds,
                     " (cached)" if res.cached else "", res.optimization_seconds)
        rows[first:] = sorted(rows[first:], key=lambda r: (round(r.get("re_mean", float("inf")), 3), r["variant"]))
    # translation re-estimation micro-benchmark on the real edges (rotations from rotation averaging)
    q = pipe.branch(base)
    q.run(only=["spanning_tree", "rotation_averaging"])
    R = q.gstate.rotations
    eps = base.translation_reestimation.epsilon_factor * pipe.resolution.voxel
    t_bnb = t_rs = 0.0
    n_bnb = n_rs = 0
    n_edges = 0
    worse = 0
    for e in q.graph.enabled_edges():
        if e.num_correspondences == 0:
            continue
        d = implied_displacements(e.source_points, e.target_points, R[e.source], R[e.target])
        t0 = time.perf_counter()
        a = max_consensus_translation(d, eps)
        t1 = time.perf_counter()
        b = exhaustive_ransac(d, eps)
        t2 = time.perf_counter()
        t_bnb += t1 - t0
        t_rs += t2 - t1
        n_bnb += a.count
        n_rs += b.count
        worse += a.count < b.count
        n_edges += 1
    micro = {
        "dataset": ds.name, "edges": n_edges, "bnb_s": t_bnb, "ransac_s": t_rs,
        "speedup": t_rs / t_bnb if t_bnb > 0 else float("nan"),
        "bnb_inliers": n_bnb / max(n_edges, 1), "ransac_inliers": n_rs / max(n_edges, 1),
        "edges_fewer_inliers": worse,
    }
    return rows, [micro], edge_rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", help="run only datasets whose name contains this")
    ap.add_argument("--no-synthetic", action="store_true")
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--no-full-recipe", action="store_true", help="skip the Open3D recipe with its own pairs")
    ap.add_argument("--out", type=Path, default=None,
                    help="Markdown report (default: bench/results/global.md; with --only: global-NAME.md)")
    args = ap.parse_args()
    setup_logging()
    datasets = real_datasets() + ([] if args.no_synthetic else synthetic_datasets())
    if args.only:
        datasets = [d for d in datasets if args.only in d.name]
    if not datasets:
        log.error("no dataset to run")
        return 1
    rows, micro, edges = [], [], []
    for ds in datasets:
        r, m, e = run_dataset(ds, args.workers, not args.no_full_recipe)
        rows += r
        micro += m
        edges += e
    # ratios against the Open3D recipes on the same dataset: the pose graph on the same edges (the edges
    # without the polish against the pose graph on those) and the full recipe in its best variant there
    best_full = {}
    for x in rows:
        if x["method"].startswith(O3D_FULL) and "re_mean" in x and (
                x["dataset"] not in best_full or x["re_mean"] < best_full[x["dataset"]]["re_mean"]):
            best_full[x["dataset"]] = x
    for r in rows:
        same = O3D_UNPOLISHED if r["method"] in (UNPOLISHED, O3D_UNPOLISHED) else O3D_SAME
        for tag, ref in (("same", same), ("full", None)):
            o3d = (best_full.get(r["dataset"]) if ref is None else
                   next((x for x in rows if x["dataset"] == r["dataset"] and x["method"] == ref), None))
            if o3d and "re_mean" in o3d and "re_mean" in r:
                r[f"re_{tag}"] = r["re_mean"] / max(o3d["re_mean"], 1e-12)
                r[f"te_{tag}"] = r["te_mean"] / max(o3d["te_mean"], 1e-12)
        if r.get("t_three") and r.get("t_pairwise"):
            r["global_share"] = r["t_three"] / r["t_pairwise"]
    cols = [
        ("dataset", "dataset", ""), ("method", "method", ""),
        ("re_mean", "RE mean deg", ".3f"), ("re_med", "RE med", ".3f"),
        ("te_mean", "TE mean", ".4f"), ("te_med", "TE med", ".4f"), ("recall", "recall", ".3f"),
        ("re_same", "RE/O3D-same", ".2f"), ("te_same", "TE/O3D-same", ".2f"),
        ("re_full", "RE/O3D-full", ".2f"), ("te_full", "TE/O3D-full", ".2f"),
        ("t_tree", "tree s", ".2f"), ("t_three", "R+TR+TA s", ".2f"), ("t_pairwise", "pairwise s", ".0f"),
        ("global_share", "3 stages/pairwise", ".4f"), ("note", "note", ""),
    ]
    text = table(rows, cols)
    mcols = [
        ("dataset", "dataset", ""), ("edges", "edges", "d"), ("bnb_s", "BnB s", ".4f"), ("ransac_s", "RANSAC s", ".4f"),
        ("speedup", "speed-up", ".1f"), ("bnb_inliers", "BnB inliers/edge", ".1f"),
        ("ransac_inliers", "RANSAC inliers/edge", ".1f"), ("edges_fewer_inliers", "edges BnB<RANSAC", "d"),
    ]
    mtext = table(micro, mcols)
    ecols = [("dataset", "dataset", ""), ("edges", "edges", ""), ("n", "enabled", "d"),
             ("re_mean", "RE mean deg", ".3f"), ("re_med", "RE med", ".3f"),
             ("te_mean", "TE mean", ".4f"), ("te_med", "TE med", ".4f")]
    etext = table(edges, ecols)
    stage_lines = []
    for r in rows:
        if "times" in r:
            stage_lines.append(f"{r['dataset']:<40} {r['method']:<38} " + ", ".join(f"{k} {v:.3f}s" for k, v in r["times"].items()))
    report = (
        "# Global stages benchmark\n\nErrors over all pairs of scans (relative poses from absolute poses); recall at "
        "5 deg / 2% of the scene size; translation errors in scene units (m). O3D-same: the Open3D pose graph "
        "(LM + line process) on Wednesday's pairwise edges (for the rows on the edges without the GICP polish: on "
        "those edges); O3D-full: the whole Open3D recipe with its own "
        "FPFH+RANSAC+ICP pairs, in its best variant on the dataset (the first 'Open3D full recipe' row; every "
        "variant is labelled with its start and overlap filter, all with Levenberg-Marquardt, max correspondence "
        "distance 1.4 voxel, edge prune threshold 0.25, loop-closure preference 5, as in Open3D's reconstruction "
        "system). 'pairwise s': the pairwise stage's compute time (sum of per-pair times / workers; for the "
        "Open3D full recipe its own pairwise wall time, shared by its variants); "
        "'3 stages': rotation averaging + translation re-estimation + translation averaging. The rows marked "
        "(diagnostic) use the ground truth and are not methods: 'dense multi-view ICP from GT' starts a joint "
        "point-to-plane ICP of all pairs of the fine clouds at the ground truth and shows how far from it the "
        "scans' own optimum lies.\n\n```\n"
        + text + "\n```\n\n"
        + protocol_section(rows)
        + "## Translation re-estimation vs exhaustive RANSAC (real edges, global rotations)\n\n```\n" + mtext + "\n```\n\n"
        "## Pairwise edge accuracy (each edge's own transform against the ground truth)\n\n"
        "The last row per dataset is a diagnostic that uses the ground truth: every candidate pair registered "
        "by the matcher's own ICP started at the ground-truth pose, then verified and decided by the matcher's "
        "rules (non-overlapping pairs stay rejected). Its edges converge this far from the ground truth, so the "
        "geometric optimum of a pair and the ground truth disagree by about that much; the row 'R+TR+TA on "
        "GT-started edges' in the first table shows what the global stages reach from such edges.\n\n```\n"
        + etext + "\n```\n\n"
        "## Stage times\n\n```\n" + "\n".join(stage_lines) + "\n```\n"
    )
    print(report)
    write_results(args.out or results_path("global", args.only), report, {"rows": rows, "micro": micro, "edges": edges})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
