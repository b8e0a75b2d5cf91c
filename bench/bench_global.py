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

Metrics: mean/median rotation and translation errors over all pairs derived from the absolute poses, the
point error (RMS displacement of both scans' points under the estimated against the true relative pose,
which does not depend on where the frame origins lie), registration recall (5 deg / 2 % of the scene size,
and 15 deg / 0.3 m), the 3DMatch multiview protocol on the scenes that carry gt.log pair lists, and wall time
per stage. For Wednesday's row also the flagged joins and the used edges that are wrong against the ground
truth (5 deg / 2 %), and how many of those sit in a flagged join. The mean over the 3DMatch scenes is set
beside the paper's numbers. A micro-benchmark compares
translation re-estimation (grid branch-and-bound) with exhaustive RANSAC on the real edges.

    python bench/bench_global.py [--only NAME] [--no-synthetic] [--light] [--out bench/results/global.md]

``--light`` keeps the rows that need no extra pairwise run: the multiway variants, the Open3D pose graph on
the same edges, and the Open3D full recipe only on datasets of at most 15 scans (its all-pairs RANSAC takes
about 15 min per 60-fragment scene on two cores); it leaves out the ablation without the polish and the
diagnostics (GT-started edges, dense multi-view ICP). That is what fits all five real scenes in one run.

With ``--only NAME`` the results go to bench/results/global-NAME.md and .json (unless ``--out`` says
otherwise), so the full table in global.md stays as it is.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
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
#: datasets with at most this many scans get the Open3D full recipe under --light
LIGHT_FULL_RECIPE_SCANS = 15
#: the paper's multiway results on 3DMatch / 3DLoMatch (its Table: RR %, RE deg, TE cm), mean over the
#: eight 3DMatch test scenes; the shared data hold four of them
PAPER = {
    "paper: ODIN + Wednesday": {"3dm": (97.3, 2.32, 8.4), "3dlo": (87.1, 6.44, 26.5)},
    "paper: PEAL + Wednesday": {"3dm": (96.8, 2.58, 9.4), "3dlo": (86.4, 7.21, 29.1)},
    "paper: PEAL + Open3D": {"3dm": (81.8, 4.72, 15.8), "3dlo": (68.9, 14.23, 45.1)},
}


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


def join_and_edge_note(q: Pipeline, gt: dict, translation: float) -> dict:
    """Wednesday's own warnings against the truth: the flagged joins, and the used edges that are wrong
    (beyond 5 deg or ``translation``), with how many of those a flagged join holds."""
    joins = q.check_joins() or []
    flagged = [j for j in joins if j.flagged]
    in_flagged = {k for j in flagged for k in j.edges}
    wrong = []
    for e in q.graph.enabled_edges():
        r, t = pose_errors(e.target_from_source, invert(gt[e.target]) @ gt[e.source])
        if r > 5.0 or t > translation:
            wrong.append((e.source, e.target, r, t))
    unflagged = [w for w in wrong if (w[0], w[1]) not in in_flagged and (w[1], w[0]) not in in_flagged]
    return {"joins": len(joins), "flagged_joins": len(flagged),
            "contested_joins": sum(j.verdict == "contested" for j in flagged), "used_edges": len(q.graph.enabled_edges()),
            "wrong_edges": len(wrong), "wrong_unflagged": len(unflagged),
            "wrong_list": [f"{a}->{b} {r:.1f} deg/{t:.3g}" for a, b, r, t in sorted(wrong, key=lambda w: -w[2])][:8]}


def _stage_times(q: Pipeline) -> dict[str, float]:
    return {s: q.results[s].seconds for s in q.stages if s in q.results}


def _ablation_and_diagnostics(ds: Dataset, scans: list, base: PipelineConfig, work: Path, pipe: Pipeline,
                              gt: dict, ran: dict[str, Pipeline], record: Callable[..., None],
                              rows: list[dict]) -> list[dict]:
    """The rows that need more pairwise work: the matcher without its GICP polish (and the Open3D pose graph
    on those edges), and the diagnostics from the ground truth; returns their edge-accuracy rows."""
    # ablation: the same matcher without its last step, the GICP polish (its own pairwise run, cached),
    # and the Open3D pose graph on those edges, side by side with the rows above
    d = base.model_dump()
    d["pairwise"]["classical"]["polish"] = "none"
    raw = Pipeline(scans, PipelineConfig.from_dict(d), work_dir=work)
    try:
        raw.run()
        record(UNPOLISHED, raw.poses(), _stage_times(raw))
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
    record("R+TR+TA on GT-started edges (diagnostic)", oracle.poses(), _stage_times(oracle),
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
    edge_rows = []
    if "translation_averaging" in raw.results:
        edge_rows.append(edge_accuracy(ds.name, "without the polish: enabled after R+TR+TA", raw, gt))
    edge_rows.append(edge_accuracy(ds.name, "the matcher's ICP from GT, accepted", oracle, gt))
    return edge_rows


def run_dataset(ds: Dataset, workers: int, full_recipe: bool = True,
                light: bool = False) -> tuple[list[dict], list[dict], list[dict]]:
    folder = read_folder(ds.folder)
    gt, units = load_poses(ds.gt_path)
    scans = [s for s in folder.scans if s.name in gt]
    size = scene_size_of([transform_points(gt[s.name], s.points) for s in scans])
    local_points = {s.name: s.points for s in scans}
    base = PipelineConfig()
    base.pairwise.workers = workers
    # a scan that joins nothing must not stop the benchmark: the rest is aligned, and the left-out scans
    # count as failures in the recall (their pairs score with the poses they were left at)
    base.disconnected = "largest_component"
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
        rep = evaluate(poses, gt, [5.0, 15.0], ["2%", "0.3"], size, units, points=local_points)
        three = sum(stage_times.get(s, 0.0) for s in GLOBAL)
        recalls = list(rep.recall.values())  # 5/2%, 5/0.3, 15/2%, 15/0.3
        rows.append({
            **protocol_metrics(ds.folder, poses),
            "dataset": ds.name, "method": method,
            "re_mean": rep.rotation_mean_deg, "re_med": rep.rotation_median_deg,
            "te_mean": rep.translation_mean, "te_med": rep.translation_median,
            "pe_mean": rep.point_rms_mean, "pe_med": rep.point_rms_median,
            "recall": recalls[0], "recall15": recalls[3], "scans_missing": len(rep.missing),
            "t_tree": stage_times.get("spanning_tree"), "t_three": three if three else None,
            "t_pairwise": t_pair_compute if t_pairwise is None else t_pairwise, "times": stage_times, "note": note,
        })

    ran: dict[str, Pipeline] = {}
    for method, cfg in variants(base).items():
        q = pipe.branch(cfg)
        try:
            q.run()
        except WednesdayError as exc:
            rows.append({"dataset": ds.name, "method": method, "note": f"failed: {exc}"[:120]})
            continue
        record(method, q.poses(), _stage_times(q))
        ran[method] = q
        if method == WEDNESDAY:
            rows[-1].update(join_and_edge_note(q, gt, 0.02 * size))
            left = list(q.left_out)
            rows[-1]["left_out"] = len(left)
            if left:
                rows[-1]["note"] = f"{len(left)} scan(s) not joined, scored at their last poses: {', '.join(left[:4])}"
    if light:
        full_recipe = full_recipe and len(scans) <= LIGHT_FULL_RECIPE_SCANS
    edge_rows = [edge_accuracy(ds.name, "Wednesday: accepted by the matcher", pipe, gt)]
    if WEDNESDAY in ran:
        edge_rows.append(edge_accuracy(ds.name, "Wednesday: enabled after R+TR+TA", ran[WEDNESDAY], gt))
    if not light:
        edge_rows += _ablation_and_diagnostics(ds, scans, base, work, pipe, gt, ran, record, rows)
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


def scene_mean_section(rows: list[dict]) -> str:
    """The mean over the 3DMatch scenes of every method that ran on all of them, beside the paper's numbers
    (the paper's are the multiview protocol's means over the eight 3DMatch test scenes)."""
    scenes = sorted({r["dataset"] for r in rows if "3dm_re" in r})
    if not scenes:
        return ""
    methods = list(dict.fromkeys(r["method"] for r in rows if r["dataset"] in scenes and "re_mean" in r))
    keys = ["re_mean", "te_mean", "pe_mean", "recall15", "3dm_re", "3dm_te", "3dm_rr", "3dlo_re", "3dlo_te", "3dlo_rr"]
    out = []
    for m in methods:
        got = [r for r in rows if r["method"] == m and r["dataset"] in scenes and "re_mean" in r]
        if len(got) != len(scenes):
            continue
        row = {"method": m, "recall15_min": min(r["recall15"] for r in got)}
        for k in keys:
            v = [r[k] for r in got if r.get(k) is not None]
            row[k] = float(np.mean(v)) if len(v) == len(got) else None
        out.append(row)
    for name, vals in PAPER.items():
        out.append({"method": name, "3dm_rr": vals["3dm"][0] / 100, "3dm_re": vals["3dm"][1], "3dm_te": vals["3dm"][2] / 100,
                    "3dlo_rr": vals["3dlo"][0] / 100, "3dlo_re": vals["3dlo"][1], "3dlo_te": vals["3dlo"][2] / 100})
    cols = [("method", "method", ""), ("re_mean", "all pairs RE", ".3f"), ("te_mean", "TE", ".4f"),
            ("pe_mean", "point err", ".5f"), ("recall15", "recall 15/0.3", ".3f"), ("recall15_min", "min over scenes", ".3f"),
            ("3dm_re", "3DMatch RE", ".3f"), ("3dm_te", "TE", ".4f"), ("3dm_rr", "RR", ".3f"),
            ("3dlo_re", "3DLoMatch RE", ".3f"), ("3dlo_te", "TE", ".4f"), ("3dlo_rr", "RR", ".3f")]
    return (f"## Mean over the {len(scenes)} 3DMatch scenes ({', '.join(scenes)})\n\n"
            "Each measure averaged over the scenes (all pairs: RE deg, TE m, point error m, recall at 15 deg / "
            "0.3 m and its lowest scene; the multiview protocol: RE, TE over the registered benchmark pairs, RR). "
            "The paper's rows are its multiview results, means over the eight 3DMatch test scenes (four of them "
            "here), so they compare with the protocol columns only.\n\n```\n" + table(out, cols) + "\n```\n\n")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", help="run only datasets whose name contains this")
    ap.add_argument("--no-synthetic", action="store_true")
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--no-full-recipe", action="store_true", help="skip the Open3D recipe with its own pairs")
    ap.add_argument("--light", action="store_true",
                    help="no extra pairwise runs: leave out the ablation without the polish and the diagnostics, "
                         f"and run the Open3D full recipe only on datasets of at most {LIGHT_FULL_RECIPE_SCANS} scans")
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
        r, m, e = run_dataset(ds, args.workers, not args.no_full_recipe, args.light)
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
        ("te_mean", "TE mean", ".4f"), ("te_med", "TE med", ".4f"),
        ("pe_mean", "point err mean", ".5f"), ("pe_med", "point err med", ".5f"), ("recall", "recall", ".3f"),
        ("recall15", "recall 15/0.3", ".3f"), ("re_same", "RE/O3D-same", ".2f"), ("te_same", "TE/O3D-same", ".2f"),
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
    wcols = [("dataset", "dataset", ""), ("left_out", "scans left out", "d"), ("joins", "joins", "d"),
             ("flagged_joins", "flagged", "d"), ("contested_joins", "contested", "d"), ("used_edges", "used edges", "d"), ("wrong_edges", "wrong", "d"),
             ("wrong_unflagged", "wrong outside flagged joins", "d")]
    wrows = [r for r in rows if r.get("method") == WEDNESDAY and "joins" in r]
    wtext = table(wrows, wcols) + "\n" + "\n".join(
        f"{r['dataset']}: {'; '.join(r['wrong_list'])}" for r in wrows if r.get("wrong_list"))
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
        + scene_mean_section(rows)
        + "## What Wednesday flagged, against the truth\n\nPer scene: scans the graph could not join (left out, "
        "scored at their last poses), joins between groups of scans checked and flagged (not supported by "
        "independent evidence, or contested by a rival placement that overruled verified edges agree on: log, report, GUI "
        "and exit code 3), the used edges, those wrong against the ground "
        "truth (beyond 5 deg or 2 % of the scene size), and how many of the wrong ones no flagged join holds "
        "(the silent ones).\n\n```\n" + wtext + "\n```\n\n"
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
