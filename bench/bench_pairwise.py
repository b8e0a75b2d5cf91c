"""Pairwise benchmark: ODIN against the classical matcher, with the paper's ablation, on real data.

Data: the 3DMatch test scene ``../shared/data/3dmatch_sun3d-hotel_umd-maryland_hotel3`` and its official
pair lists ``benchmark_3DMatch/gt.log`` (overlap > 30 %) and ``benchmark_3DLoMatch/gt.log`` (10-30 %).
A ``gt.log`` record is a header ``i j N`` and a 4x4 ``T`` with ``p_i = T p_j``: target fragment ``i``,
source fragment ``j``, ``T = target_from_source``.

Every fragment is prepared as the pipeline does it (one working resolution for the whole scene from
:func:`engine.matching.resolution.choose_resolution`, then :func:`engine.matching.preprocess.prepare_scan`); each pair is
registered by every method in the same run:

* classical: :func:`engine.matching.classical.register_pair` (FPFH, SC2 hypotheses, ICP, verification,
  generalized-ICP polish), and the same without its polish (``polish: none``);
* ODIN: :func:`engine.matching.odin_matcher.register_pair` with the shipped weights (overlap
  reintegration ``I = 1``, diffusion denoising, ICP, verification);
* ODIN without overlap reintegration (``I = 0``), ODIN without diffusion denoising (the paper's
  ablation; same weights, the component switched off at inference);
* ODIN network only: the network's best hypothesis (no ICP, no verification).

Metrics (GeoTransformer's): registration recall RR = fraction of pairs whose RMSE of
``|T_est p - T_gt p|`` over the source fragment's points is below 0.2 m; relative rotation error RRE (deg)
and translation error RTE (m), median over all pairs and mean over the registered ones; seconds per pair;
how many pairs each matcher's verification accepted, and how many of the accepted were correct.
Ratios are against the classical matcher.

    python bench/bench_pairwise.py [--limit N] [--methods classical,odin,...] [--out bench/results/pairwise.md]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import RESULTS, log, setup_logging, shared_data, table, write_results  # noqa: E402
from engine.core.config import ClassicalMatcherConfig, ResolutionConfig, VerificationConfig  # noqa: E402
from engine.core.geometry import pose_errors, transform_points  # noqa: E402
from engine.io import read_scan_file  # noqa: E402
from engine.matching.preprocess import prepare_scan  # noqa: E402
from engine.matching.resolution import choose_resolution  # noqa: E402

SCENE = "3dmatch_sun3d-hotel_umd-maryland_hotel3"
BENCHMARKS = {"3DMatch": "benchmark_3DMatch/gt.log", "3DLoMatch": "benchmark_3DLoMatch/gt.log"}

#: method name -> ODIN inference overrides, or {"classical": matcher config overrides}
METHODS: dict[str, dict[str, Any]] = {
    "classical": {"classical": {}},
    "classical w/o polish": {"classical": {"polish": "none"}},
    "ODIN": {},
    "ODIN w/o reintegration": {"overlap_iterations": 0},
    "ODIN w/o denoising": {"denoise": False},
    "ODIN network only": {"icp": False, "network_only": True},
}


def read_gt_log(path: Path) -> list[tuple[int, int, np.ndarray]]:
    """``(i, j, T)`` records of a 3DMatch ``gt.log`` (``p_i = T p_j``)."""
    rows = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    out = []
    for k in range(0, len(rows), 5):
        i, j = int(rows[k][0]), int(rows[k][1])
        T = np.array([[float(x) for x in r] for r in rows[k + 1 : k + 5]])
        out.append((i, j, T))
    return out


def rmse(T_est: np.ndarray, T_gt: np.ndarray, points: np.ndarray) -> float:
    d = transform_points(T_est, points) - transform_points(T_gt, points)
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def run_method(name: str, overrides: dict[str, Any], src: Any, tgt: Any, res: Any, seed: int
               ) -> tuple[np.ndarray, bool, float]:
    """``(T_est, accepted, seconds)``."""
    t0 = time.perf_counter()
    if "classical" in overrides:
        from engine.matching.classical import register_pair

        r = register_pair(src, tgt, res, ClassicalMatcherConfig(**overrides["classical"]), VerificationConfig(), seed)
        return r.target_from_source, r.accepted, time.perf_counter() - t0
    if overrides.get("network_only"):
        from engine.matching.odin_matcher import _fpfh, get_model, torch_threads
        from engine.odin.config import InferenceConfig
        from engine.odin.model import prepare_pair

        net = get_model()
        v = res.voxel
        icfg = InferenceConfig(icp=False)
        pair = prepare_pair(src.fine, src.coarse, _fpfh(src, v), tgt.fine, tgt.coarse, _fpfh(tgt, v), v, net.config)
        with torch_threads(icfg.threads):
            it = net.register(pair, icfg, seed=seed)
        H = it[-1].hypotheses
        return (H[0] if len(H) else np.eye(4)), False, time.perf_counter() - t0
    from engine.matching.odin_matcher import register_pair as odin_register

    cfg = SimpleNamespace(verification=VerificationConfig(), odin=SimpleNamespace(**overrides))
    r = odin_register(src, tgt, res, cfg, seed)
    return r.target_from_source, r.accepted, time.perf_counter() - t0


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if r["rmse"] < 0.2]
    acc = [r for r in rows if r["accepted"]]
    return {
        "pairs": len(rows),
        "RR": len(ok) / max(len(rows), 1),
        "RRE_med": float(np.median([r["rre"] for r in rows])) if rows else float("nan"),
        "RTE_med": float(np.median([r["rte"] for r in rows])) if rows else float("nan"),
        "RRE_ok": float(np.mean([r["rre"] for r in ok])) if ok else float("nan"),
        "RTE_ok": float(np.mean([r["rte"] for r in ok])) if ok else float("nan"),
        "sec": float(np.mean([r["seconds"] for r in rows])) if rows else float("nan"),
        "accepted": len(acc),
        "accepted_correct": sum(r["rmse"] < 0.2 for r in acc),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--limit", type=int, default=0, help="only the first N pairs of each benchmark")
    ap.add_argument("--methods", default=",".join(METHODS), help="comma-separated subset of: " + ", ".join(METHODS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    ap.add_argument("--out", type=Path, default=RESULTS / "pairwise.md")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    setup_logging(args.verbose)
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in METHODS]
    if bad:
        ap.error(f"unknown methods {bad}")
    root = shared_data()
    if root is None or not (root / SCENE).is_dir():
        log.error("the 3DMatch scene %s is not in ../shared/data", SCENE)
        return 2
    scene = root / SCENE
    lists = {b: read_gt_log(scene / p) for b, p in BENCHMARKS.items()}
    if args.limit:
        lists = {b: v[: args.limit] for b, v in lists.items()}
    n_frag = len(list(scene.glob("cloud_bin_*.ply")))
    scans = {i: read_scan_file(scene / f"cloud_bin_{i}.ply")[0] for i in range(n_frag)}
    res = choose_resolution([s.points for s in scans.values()], ResolutionConfig(), args.seed)
    needed = sorted({k for v in lists.values() for i, j, _ in v for k in (i, j)})
    t0 = time.perf_counter()
    ws = {k: prepare_scan(scans[k], res, ClassicalMatcherConfig(), max_layering=VerificationConfig().max_layering)
          for k in needed}
    log.info("prepared %d fragments in %.1f s (voxel %.4f m)", len(ws), time.perf_counter() - t0, res.voxel)
    if any("classical" not in METHODS[m] for m in methods):  # load the weights once, outside the timings
        from engine.matching.odin_matcher import get_model

        get_model()
    per: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for bench, pairs in lists.items():
        for n, (i, j, T_gt) in enumerate(pairs):
            src, tgt = ws[j], ws[i]
            pts = scans[j].points
            for m in methods:
                T, acc, sec = run_method(m, METHODS[m], src, tgt, res, args.seed)
                rre, rte = pose_errors(T, T_gt)
                row = {"i": i, "j": j, "rmse": rmse(T, T_gt, pts), "rre": rre, "rte": rte, "accepted": acc,
                       "seconds": sec}
                per.setdefault((bench, m), []).append(row)
            log.info("%s %d/%d (%d <- %d): %s", bench, n + 1, len(pairs), i, j,
                     ", ".join(f"{m} {per[(bench, m)][-1]['rmse']:.3f}" for m in methods))
    rows = []
    for bench in lists:
        base = summarise(per[(bench, "classical")]) if "classical" in methods else None
        for m in methods:
            s = summarise(per[(bench, m)])
            s.update(benchmark=bench, method=m)
            if base is not None:
                s["RR_ratio"] = s["RR"] / base["RR"] if base["RR"] > 0 else float("nan")
                s["sec_ratio"] = s["sec"] / base["sec"] if base["sec"] > 0 else float("nan")
            s["acc"] = f"{s['accepted_correct']}/{s['accepted']}" if not METHODS[m].get("network_only") else "-"
            rows.append(s)
    cols = [("benchmark", "benchmark", ""), ("method", "method", ""), ("pairs", "pairs", "d"), ("RR", "RR", ".3f"),
            ("RR_ratio", "RR/classical", ".2f"), ("RRE_med", "RRE med (deg)", ".2f"), ("RTE_med", "RTE med (m)", ".3f"),
            ("RRE_ok", "RRE reg. (deg)", ".2f"), ("RTE_ok", "RTE reg. (m)", ".3f"), ("sec", "s/pair", ".2f"),
            ("sec_ratio", "time/classical", ".2f"), ("acc", "accepted ok/all", "")]
    txt = table(rows, cols)
    print(txt)
    head = (f"# Pairwise benchmark ({SCENE})\n\nvoxel {res.voxel:.4f} m, seed {args.seed}, "
            f"{time.strftime('%Y-%m-%d %H:%M')}\n\n```\n")
    write_results(args.out, head + txt + "\n```\n",
                  {"summary": rows, "pairs": {f"{b}/{m}": v for (b, m), v in per.items()}}, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
