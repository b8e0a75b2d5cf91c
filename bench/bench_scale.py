"""Scale of the global stages: a synthetic pose graph of 1,000 scans and 10,000 edges.

The graph (engine.synthetic.make_pose_graph_problem: 1 deg / 2 cm edge noise, 20 % outlier edges, 50
correspondences per edge with 30 % outliers) goes through the real pipeline's global stages (stand-in scans:
the stages read only the graph and the working resolution). Prints the wall time of each stage, including the
per-edge residual records, and the accuracy against the ground truth.

    python bench/bench_scale.py [--scans 1000] [--edges 10000]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import RESULTS, setup_logging, table, write_results  # noqa: E402
from engine.app.evaluation import evaluate  # noqa: E402
from engine.app.pipeline import Pipeline  # noqa: E402
from engine.core.config import PipelineConfig  # noqa: E402
from engine.core.scan import Scan  # noqa: E402
from engine.matching.resolution import Resolution  # noqa: E402
from engine.synthetic import make_pose_graph_problem  # noqa: E402

STAGES = ["spanning_tree", "rotation_averaging", "translation_reestimation", "translation_averaging"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scans", type=int, default=1000)
    ap.add_argument("--edges", type=int, default=10000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    setup_logging()
    t0 = time.perf_counter()
    prob = make_pose_graph_problem(args.scans, args.edges, args.seed, rot_noise_deg=1.0, trans_noise=0.02,
                                   outlier_fraction=0.2, scene_size=200.0, n_correspondences=50,
                                   corr_noise=0.01, corr_outlier_fraction=0.3)
    scans = [Scan(n, n, np.zeros((1, 3))) for n in prob.names]
    pipe = Pipeline(scans, PipelineConfig(stages=STAGES, units_check=False), work_dir=RESULTS / "scale")
    pipe.graph = prob.to_pose_graph()
    # working voxel as the automatic choice would make it for scans of this size (extent / 50)
    pipe.resolution = Resolution(1.0, 0.5, 0.25, 50.0, "config")
    t_build = time.perf_counter() - t0
    rows = []
    for s in STAGES:
        t = time.perf_counter()
        pipe.run_stage(s)
        rows.append({"stage": s, "seconds": time.perf_counter() - t, "stage_reported": pipe.results[s].seconds})
        if s == "spanning_tree":
            tree_poses = pipe.poses()
    rep = evaluate(pipe.poses(), prob.gt_world_from_scan, [5.0], ["1.0"])
    rep0 = evaluate(tree_poses, prob.gt_world_from_scan, [5.0], ["1.0"])
    three = sum(r["seconds"] for r in rows[1:])
    text = table(rows, [("stage", "stage", ""), ("seconds", "wall s (with residual records)", ".2f"),
                        ("stage_reported", "stage s", ".2f")])
    out = (
        f"# Global stages at scale: {args.scans} scans, {args.edges} edges (graph built in {t_build:.1f} s)\n\n```\n"
        f"{text}\n```\n\nthree global stages: {three:.1f} s (target: under 60 s)\n"
        f"accuracy over all pairs: tree RE {rep0.rotation_mean_deg:.2f} deg / TE {rep0.translation_mean:.3f}; "
        f"R+TR+TA RE {rep.rotation_mean_deg:.2f} deg / TE {rep.translation_mean:.3f} (scene 200 m)\n"
    )
    print(out)
    write_results(RESULTS / "scale.md", out, {"scans": args.scans, "edges": args.edges, "seed": args.seed,
                                              "build_s": t_build, "stages": rows, "three_s": three})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
