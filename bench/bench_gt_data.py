"""How far the ground truth is from the data: the level of error that scoring against it cannot go below per pair.

For each real scene with ground truth, the pairs scored (3DMatch scenes: the pairs of their
``benchmark_3DMatch`` and ``benchmark_3DLoMatch`` lists; other scenes: every pair whose ground-truth overlap
is at least 0.3) are each aligned from the *ground-truth* pose by the classical matcher's own fine
refinement and polish, on the working copies the pipeline prepares. Where the ground truth is exact, that
local optimum stays on it (the bunny: a few hundredths of a degree). Where it moves, the data disagree with
the ground truth there, and no method that aligns the data can score better than that move on that pair.

Printed for each scene, in one run:

* the move of the data's optimum from the ground truth (median, 90th percentile, share over 2 deg / 10 cm);
* the overlap (fraction of points within the fine inlier distance) and the free-space violation under the
  ground truth and under the data's optimum;
* Wednesday's result (the pipeline with the default config, on the cached pairs of ``bench_global``) on the
  same pairs: its error against the ground truth and against the data's optimum, and the protocol's mean
  errors over the pairs that register (RMSE < 0.2 m) for Wednesday and for the data's optimum.

A multiway result can end closer to the ground truth than each pair's optimum, since it averages over many
pairs; a pairwise matcher scored pair by pair cannot, except by chance.

    python bench/bench_gt_data.py [--only NAME] [--workers 2]

Results: bench/results/gt_data.md and .json.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import (  # noqa: E402
    BENCHMARK_LOGS,
    RESULTS,
    log,
    real_datasets,
    results_path,
    setup_logging,
    table,
    write_results,
)
from engine.core.geometry import invert, pose_errors, transform_points  # noqa: E402

#: pairs of a scene without benchmark lists are scored where their ground-truth overlap reaches this
MIN_GT_OVERLAP = 0.3
#: the 3DMatch protocol's registration threshold (RMSE of the fragment's points, metres)
PROTOCOL_RMSE = 0.2


def _pairs_of(ds, names: list[str], gt: dict, working: dict, resolution, verification) -> list[tuple[str, str, str]]:
    """(source, target, list) pairs scored on ``ds``: its benchmark lists, else the pairs of enough GT overlap."""
    from bench.bench_pairwise import read_gt_log
    from engine.matching.verification import verify

    out: list[tuple[str, str, str]] = []
    for sub, label in BENCHMARK_LOGS.values():
        p = ds.folder / sub / "gt.log"
        if p.is_file():
            for i, j, _T in read_gt_log(p):  # p_i = T p_j: target i, source j
                a, b = f"cloud_bin_{j}.ply", f"cloud_bin_{i}.ply"
                if a in working and b in working:
                    out.append((a, b, label))
    if out:
        return out
    for a_i, a in enumerate(names):
        for b in names[a_i + 1:]:
            T = invert(gt[b]) @ gt[a]
            v = verify(working[a], working[b], T, resolution.voxel, resolution.fine_voxel, verification)
            if v.overlap >= MIN_GT_OVERLAP:
                out.append((a, b, f"GT overlap >= {MIN_GT_OVERLAP}"))
    return out


def _rmse(T: np.ndarray, G: np.ndarray, pts: np.ndarray) -> float:
    d = transform_points(T, pts) - transform_points(G, pts)
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def run_dataset(ds, workers: int) -> tuple[list[dict], list[dict]]:  # noqa: ANN001
    from engine.app.evaluation import load_poses
    from engine.app.pipeline import Pipeline
    from engine.core.config import PipelineConfig
    from engine.io import read_folder
    from engine.matching.classical import polish, refine_fine
    from engine.matching.verification import verify

    gt, _ = load_poses(ds.gt_path)
    scans = [s for s in read_folder(ds.folder).scans if s.name in gt]
    cfg = PipelineConfig()
    cfg.pairwise.workers = workers
    cfg.disconnected = "largest_component"  # as bench_global: a scan that joins nothing does not stop the run
    pipe = Pipeline(scans, cfg, work_dir=RESULTS / ds.name)
    t0 = time.perf_counter()
    pipe.run()
    t_pipe = time.perf_counter() - t0
    est = pipe.poses()
    W, res = pipe.working, pipe.resolution
    cc, vc = cfg.pairwise.classical, cfg.pairwise.verification
    names = sorted(W)
    pairs = _pairs_of(ds, names, gt, W, res, vc)
    points = {s.name: s.points for s in scans}
    rows = []
    t0 = time.perf_counter()
    for a, b, kind in pairs:
        G = invert(gt[b]) @ gt[a]  # b_from_a, the ground truth
        D = polish(W[a], W[b], refine_fine(W[a], W[b], G, res.fine_voxel, cc), res.fine_voxel, cc)  # data optimum
        E = invert(est[b]) @ est[a]  # Wednesday's result
        vg = verify(W[a], W[b], G, res.voxel, res.fine_voxel, vc)
        vd = verify(W[a], W[b], D, res.voxel, res.fine_voxel, vc)
        pts = points[a]
        dr, dt = pose_errors(D, G)
        er, et = pose_errors(E, G)
        xr, xt = pose_errors(E, D)
        rows.append({"dataset": ds.name, "list": kind, "source": a, "target": b, "move_re": dr, "move_te": dt,
                     "ov_gt": vg.overlap, "ov_data": vd.overlap, "viol_gt": vg.violation, "viol_data": vd.violation,
                     "w_re": er, "w_te": et, "w_data_re": xr, "w_data_te": xt,
                     "w_rmse": _rmse(E, G, pts), "data_rmse": _rmse(D, G, pts)})
    t_pairs = time.perf_counter() - t0
    summaries = [_summary(ds.name, kind, [r for r in rows if r["list"] == kind])
                 for kind in dict.fromkeys(r["list"] for r in rows)]
    for s in summaries:
        s.update(seconds_pipeline=t_pipe, seconds_pairs=t_pairs)
        log.info("%s, %s: %d pairs, data optimum moves median %.2f deg / %.1f cm from the ground truth", ds.name,
                 s["list"], s["pairs"], s["move_re_med"], 100 * s["move_te_med"])
    return summaries, rows


def _summary(name: str, kind: str, rows: list[dict]) -> dict:
    mv = np.array([[r["move_re"], r["move_te"]] for r in rows])
    w = np.array([[r["w_re"], r["w_te"], r["w_data_re"], r["w_data_te"]] for r in rows])
    reg_w = [r for r in rows if r["w_rmse"] < PROTOCOL_RMSE]
    reg_d = [r for r in rows if r["data_rmse"] < PROTOCOL_RMSE]

    def viol(key: str) -> float:
        v = [r[key] for r in rows if r[key] is not None]
        return float(np.median(v)) if v else float("nan")

    return {
        "dataset": name, "list": kind, "pairs": len(rows),
        "move_re_med": float(np.median(mv[:, 0])), "move_re_p90": float(np.percentile(mv[:, 0], 90)),
        "move_te_med": float(np.median(mv[:, 1])), "move_te_p90": float(np.percentile(mv[:, 1], 90)),
        "move_over": float(np.mean((mv[:, 0] > 2.0) | (mv[:, 1] > 0.10))),
        "ov_gt": float(np.median([r["ov_gt"] for r in rows])), "ov_data": float(np.median([r["ov_data"] for r in rows])),
        "viol_gt": viol("viol_gt"), "viol_data": viol("viol_data"),
        "w_re_med": float(np.median(w[:, 0])), "w_te_med": float(np.median(w[:, 1])),
        "w_data_re_med": float(np.median(w[:, 2])), "w_data_te_med": float(np.median(w[:, 3])),
        "closer_to_data": float(np.mean(w[:, 2] < w[:, 0])),
        "w_proto_re": float(np.mean([r["w_re"] for r in reg_w])) if reg_w else float("nan"),
        "w_proto_te": float(np.mean([r["w_te"] for r in reg_w])) if reg_w else float("nan"),
        "w_proto_rr": len(reg_w) / len(rows),
        "data_proto_re": float(np.mean([r["move_re"] for r in reg_d])) if reg_d else float("nan"),
        "data_proto_te": float(np.mean([r["move_te"] for r in reg_d])) if reg_d else float("nan"),
        "data_proto_rr": len(reg_d) / len(rows),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", help="run only datasets whose name contains this")
    ap.add_argument("--workers", type=int, default=0)
    args = ap.parse_args()
    setup_logging()
    datasets = real_datasets(args.only)
    if not datasets:
        log.error("no real dataset with ground truth found (../shared/data): nothing to measure")
        return 1
    summaries, rows = [], []
    for ds in datasets:
        s, r = run_dataset(ds, args.workers)
        summaries += s
        rows += r
    t1 = table(summaries, [
        ("dataset", "scene", ""), ("list", "pairs of", ""), ("pairs", "pairs", "d"),
        ("move_re_med", "move RE med (deg)", ".3f"), ("move_re_p90", "p90", ".3f"),
        ("move_te_med", "move TE med (m)", ".4f"), ("move_te_p90", "p90", ".4f"),
        ("move_over", "share > 2 deg or 10 cm", ".3f"),
        ("ov_gt", "overlap GT", ".3f"), ("ov_data", "overlap data", ".3f"),
        ("viol_gt", "free-space viol. GT", ".3f"), ("viol_data", "data", ".3f")])
    t2 = table(summaries, [
        ("dataset", "scene", ""), ("list", "pairs of", ""),
        ("w_re_med", "Wednesday vs GT: RE med", ".3f"), ("w_te_med", "TE med", ".4f"),
        ("w_data_re_med", "Wednesday vs data: RE med", ".3f"), ("w_data_te_med", "TE med", ".4f"),
        ("closer_to_data", "share closer to data", ".3f"),
        ("w_proto_re", "protocol RE Wednesday", ".3f"), ("data_proto_re", "data optimum", ".3f"),
        ("w_proto_te", "protocol TE Wednesday", ".4f"), ("data_proto_te", "data optimum", ".4f"),
        ("w_proto_rr", "RR Wednesday", ".3f"), ("data_proto_rr", "data optimum", ".3f")])
    report = (
        "# The ground truth against the data\n\n"
        "Each scored pair aligned from its ground-truth pose by the matcher's fine refinement and polish (the "
        "data's optimum next to the ground truth). 'move': how far that optimum lies from the ground truth. "
        "The protocol columns average over the pairs that register (RMSE < 0.2 m) as the 3DMatch protocol "
        "does; 'data optimum': the same for the data's optimum of each pair, against the ground truth. A multiway "
        "result can be closer to the ground truth than each pair's optimum: it averages over many pairs.\n\n"
        f"## The data's optimum against the ground truth\n\n```\n{t1}\n```\n\n"
        f"## Wednesday's result on the same pairs\n\n```\n{t2}\n```\n")
    log.info("\n%s\n\n%s", t1, t2)
    write_results(results_path("gt_data", args.only), report, {"summaries": summaries, "pairs": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
