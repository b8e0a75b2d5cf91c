"""Pairwise speed on one core: Wednesday's classical matcher beside Open3D FPFH + RANSAC + ICP and KISS-Matcher.

The same pairs for all three matchers, in one run:

* the Stanford bunny: all 45 pairs of its 10 scans (RR over the pairs whose ground-truth overlap,
  ``gt_pairwise_overlap.csv``, is at least 0.3; the time over all of them, as the pipeline registers them);
* each 3DMatch scene of ../shared/data: the pairs of its ``benchmark_3DMatch/gt.log`` (overlap > 30 %).

Matchers, each at its documented settings:

* **Wednesday classical** (:func:`engine.matching.classical.register_pair`, the default config): FPFH,
  SC^2 hypotheses, point-to-plane ICP, verification, the GICP polish; the scans prepared once each as the
  pipeline prepares them (the working resolution of the scene from ``choose_resolution``);
* **Open3D FPFH + RANSAC + ICP** (Open3D's global-registration tutorial, the 3DMatch settings): voxel 5 cm
  on 3DMatch (the working voxel on the bunny), normals radius 2 v / 30 neighbours, FPFH radius 5 v / 100
  neighbours (once per scan), RANSAC with the mutual filter, 3 points, edge-length 0.9 and distance 1.5 v
  checkers, 100,000 iterations at confidence 0.999, then point-to-plane ICP at 0.4 v;
* **KISS-Matcher** (pip ``kiss-matcher``, ``KISSMatcherConfig(voxel)`` + ``estimate``: its own voxel
  sampling, FPFH, ROBIN pruning and GNC solver, done per pair as its API does; it refuses voxels of a few
  millimetres, so the bunny is scaled to a 5 cm voxel for it and its translation scaled back), then the
  same point-to-plane ICP at 0.4 v as Open3D's.

Each matcher runs in a child process pinned to one CPU (``sched_setaffinity`` and one OpenMP / BLAS thread:
KISS-Matcher's TBB pool follows the affinity mask), so the seconds are one core's; its peak resident memory
is that process's. Per matcher and dataset: median and p90 seconds per pair (the pair's work only; the
per-scan preparation of Wednesday and Open3D is reported apart), RR (RMSE of the source scan's points under
the estimated against the true pose < 0.2 m on 3DMatch, < 4 working voxels on the bunny), median RRE and
RTE, and the ratios against Open3D.

``--pipeline``: also the whole ``wednesday align`` (``engine.align``, default config, the machine's cores)
against the Open3D multiway recipe end to end (``bench.baselines.open3d_full_recipe``, its documented
variant) on the bunny (``--pipeline-scenes`` adds others), wall time and the accuracy over all pairs.

Regression guard: the accuracy is compared with ``bench/speed_reference.json`` (the accuracy before the
speed-ups, written by ``--write-reference``); a dataset whose RR drops or whose median RRE / RTE grows by
more than 10 % is flagged and the exit status is 1.

    python bench/bench_speed.py [--only bunny|hotel3|...] [--matchers wednesday,open3d,kiss] [--limit N]
                                [--pipeline] [--pipeline-scenes bunny,hotel3] [--write-reference]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.baselines import open3d_features, open3d_ransac  # noqa: E402
from bench.common import REPO, results_path, setup_logging, shared_data, table, write_results  # noqa: E402

MATCHERS = ("wednesday", "open3d", "kiss")  # the order of the report; PREPARE below builds each
LABELS = {"wednesday": "Wednesday classical", "open3d": "Open3D FPFH+RANSAC+ICP", "kiss": "KISS-Matcher + ICP"}
BUNNY = "stanford_bunny_scans"
REFERENCE = REPO / "bench" / "speed_reference.json"
#: a regression: RR lower, or median RRE / RTE more than this factor higher than the reference
TOLERANCE = 1.10


def _log() -> Any:
    import logging

    return logging.getLogger("bench.speed")


# ---- datasets -------------------------------------------------------------------------------------------

def datasets(only: str | None) -> list[tuple[str, Path]]:
    root = shared_data()
    if root is None:
        return []
    out = []
    for d in sorted(root.iterdir()):
        if not d.is_dir():
            continue
        if d.name == BUNNY or (d / "benchmark_3DMatch" / "gt.log").is_file():
            parts = d.name.split("-")
            short = "bunny" if d.name == BUNNY else parts[-1].split("_")[-1] if "hotel" in d.name else parts[1]
            if only and only not in (short, d.name):
                continue
            out.append((short, d))
    return out


def _gt_pairs(folder: Path) -> tuple[list[str], list[tuple[str, str, np.ndarray, bool]]]:
    """Scan files and ``(target, source, target_from_source, counts_for_RR)`` of a dataset."""
    from bench.bench_pairwise import read_gt_log
    from engine.core.geometry import invert

    if folder.name == BUNNY:
        gt = {k: np.asarray(v) for k, v in json.loads((folder / "gt_world_from_scan.json").read_text())
              ["world_from_scan"].items()}
        overlap: dict[tuple[str, str], float] = {}
        for ln in (folder / "gt_pairwise_overlap.csv").read_text().splitlines():
            parts = ln.split(",")
            if len(parts) == 4 and not ln.startswith(("#", "scan_a")):
                overlap[(parts[0], parts[1])] = overlap[(parts[1], parts[0])] = max(float(parts[2]), float(parts[3]))
        names = sorted(gt)
        pairs = [(a, b, invert(gt[a]) @ gt[b], overlap.get((a, b), 0.0) >= 0.3)
                 for k, a in enumerate(names) for b in names[k + 1:]]
        return names, pairs
    recs = read_gt_log(folder / "benchmark_3DMatch" / "gt.log")
    pairs = [(f"cloud_bin_{i}.ply", f"cloud_bin_{j}.ply", T, True) for i, j, T in recs]
    return sorted({n for a, b, _, _ in pairs for n in (a, b)}), pairs


# ---- one matcher, in a child process pinned to one core -------------------------------------------------

def _pin_one_core() -> None:
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    except (AttributeError, OSError):  # not Linux: the thread variables alone
        pass


#: a matcher: ``prepare(scans by name, resolution, voxel, seed)`` builds its per-scan structures (the time
#: that counts as preparation) and returns ``register(source, target) -> (target_from_source, accepted)``
Register = Callable[[str, str], tuple[np.ndarray, bool]]


def wednesday_matcher(scans: dict[str, Any], res: Any, voxel: float, seed: int) -> Register:
    """Wednesday's classical matcher at its defaults, on working copies prepared once per scan."""
    from engine.core.config import ClassicalMatcherConfig, PipelineConfig, VerificationConfig
    from engine.matching.classical import register_pair
    from engine.matching.preprocess import prepare_scan

    cfg = PipelineConfig().pairwise
    prepared = {n: prepare_scan(s, res, ClassicalMatcherConfig(), max_layering=VerificationConfig().max_layering)
                for n, s in scans.items()}

    def register(b: str, a: str) -> tuple[np.ndarray, bool]:
        r = register_pair(prepared[b], prepared[a], res, cfg.classical, cfg.verification, seed)
        return r.target_from_source, bool(r.accepted)

    return register


def _open3d_icp(source: Any, target: Any, start: np.ndarray, voxel: float) -> np.ndarray:
    """The refinement both peers get: Open3D point-to-plane ICP within 0.4 v from their coarse pose."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    return np.asarray(reg.registration_icp(source, target, 0.4 * voxel, start,
                                           reg.TransformationEstimationPointToPlane()).transformation)


def open3d_matcher(scans: dict[str, Any], res: Any, voxel: float, seed: int) -> Register:
    """Open3D FPFH + RANSAC (bench.baselines, the documented settings) + point-to-plane ICP."""
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    prepared = {n: open3d_features(s.points, voxel) for n, s in scans.items()}
    o3d.utility.random.seed(seed)

    def register(b: str, a: str) -> tuple[np.ndarray, bool]:
        (ps, fs), (pt, ft) = prepared[b], prepared[a]
        coarse = np.asarray(open3d_ransac(ps, pt, fs, ft, voxel).transformation)
        return _open3d_icp(ps, pt, coarse, voxel), True

    return register


def kiss_matcher(scans: dict[str, Any], res: Any, voxel: float, seed: int) -> Register:
    """KISS-Matcher (pip ``kiss-matcher``, ``KISSMatcherConfig(voxel)`` + ``estimate`` on the raw points),
    then the same point-to-plane ICP; accepted is its own ``valid`` flag."""
    import open3d as o3d
    from kiss_matcher import KISSMatcher, KISSMatcherConfig

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    points = {n: s.points for n, s in scans.items()}
    prepared = {n: open3d_features(p, voxel, fpfh=False)[0] for n, p in points.items()}
    # KISS-Matcher refuses voxels below a few centimetres (it is made for metre-scale scenes): small objects
    # are scaled to a 5 cm voxel and its translation scaled back
    scale = max(1.0, 0.05 / voxel)

    def register(b: str, a: str) -> tuple[np.ndarray, bool]:
        km = KISSMatcher(KISSMatcherConfig(voxel * scale))
        sol = km.estimate((points[b] * scale).astype(np.float32), (points[a] * scale).astype(np.float32))
        coarse = np.eye(4)
        coarse[:3, :3] = np.asarray(sol.rotation)
        coarse[:3, 3] = np.asarray(sol.translation).ravel() / scale
        return _open3d_icp(prepared[b], prepared[a], coarse, voxel), bool(sol.valid)

    return register


PREPARE: dict[str, Callable[[dict[str, Any], Any, float, int], Register]] = {
    "wednesday": wednesday_matcher, "open3d": open3d_matcher, "kiss": kiss_matcher}


def run_worker(matcher: str, folder: Path, limit: int, seed: int) -> dict[str, Any]:
    import resource

    from engine.core.config import ResolutionConfig
    from engine.core.geometry import pose_errors, transform_points
    from engine.io import read_scan_file
    from engine.matching.resolution import choose_resolution

    names, pairs = _gt_pairs(folder)
    if limit:
        pairs = pairs[:limit]
    scans = {n: read_scan_file(folder / n)[0] for n in names}
    res = choose_resolution([s.points for s in scans.values()], ResolutionConfig(), seed)
    is_bunny = folder.name == BUNNY
    voxel = res.voxel if is_bunny else 0.05
    threshold = 4 * res.voxel if is_bunny else 0.2
    needed = sorted({n for a, b, _, _ in pairs for n in (a, b)})
    t0 = time.perf_counter()
    register = PREPARE[matcher]({n: scans[n] for n in needed}, res, voxel, seed)
    prep_s = time.perf_counter() - t0
    rows = []
    for a, b, T_gt, counts in pairs:  # source b into target a
        t1 = time.perf_counter()
        T, accepted = register(b, a)
        sec = time.perf_counter() - t1
        pts = scans[b].points
        d = transform_points(T, pts) - transform_points(T_gt, pts)
        rre, rte = pose_errors(T, T_gt)
        rows.append({"target": a, "source": b, "seconds": sec, "rmse": float(np.sqrt((d * d).sum(axis=1).mean())),
                     "rre": rre, "rte": rte, "accepted": accepted, "counts": counts})
    return {"matcher": matcher, "voxel": voxel, "threshold": threshold, "prepare_seconds": prep_s,
            "prepared_scans": len(needed), "pairs": rows,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}


def run_matcher(matcher: str, folder: Path, limit: int, seed: int) -> dict[str, Any]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
           "PYTHONPATH": str(REPO)}
    out = results_path(f"speed-worker-{matcher}-{folder.name}").with_suffix(".json")
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", matcher, "--folder", str(folder),
           "--limit", str(limit), "--seed", str(seed), "--worker-out", str(out)]
    subprocess.run(cmd, env=env, check=True)
    return json.loads(out.read_text())


def summarise(run: dict[str, Any]) -> dict[str, Any]:
    rows = run["pairs"]
    sec = np.array([r["seconds"] for r in rows])
    scored = [r for r in rows if r["counts"]]
    return {
        "pairs": len(rows), "scored": len(scored),
        "median_s": float(np.median(sec)), "p90_s": float(np.percentile(sec, 90)), "mean_s": float(sec.mean()),
        "RR": sum(r["rmse"] < run["threshold"] for r in scored) / max(len(scored), 1),
        "RRE_med": float(np.median([r["rre"] for r in scored])),
        "RTE_med": float(np.median([r["rte"] for r in scored])),
        "prepare_s_per_scan": run["prepare_seconds"] / max(run["prepared_scans"], 1),
        "peak_mb": run["peak_rss_mb"],
    }


# ---- whole pipeline -------------------------------------------------------------------------------------

def run_pipeline(folder: Path, seed: int) -> list[dict[str, Any]]:
    import tempfile

    import engine
    from bench.baselines import FULL_RECIPE_VARIANTS, open3d_full_recipe
    from engine.app.evaluation import evaluate, load_poses
    from engine.io import read_folder

    gt, _ = load_poses(folder / "gt_world_from_scan.json")
    scans = {s.name: s.points for s in read_folder(folder).scans}

    def score(poses: dict[str, np.ndarray]) -> dict[str, float]:
        rep = evaluate(poses, gt, [5.0], ["0.3"], points=scans)
        return {"RE_mean": rep.rotation_mean_deg, "TE_mean": rep.translation_mean, "point_err": rep.point_rms_mean}

    rows = []
    with tempfile.TemporaryDirectory() as work:
        t0 = time.perf_counter()
        # a scan that joins nothing is left out, as `--largest-component` does (it scores at its last pose)
        al = engine.align(folder, {"seed": seed, "disconnected": "largest_component"}, work_dir=work)
        sec = time.perf_counter() - t0
        rows.append({"method": "wednesday align", "seconds": sec, **score(al.poses)})
        t0 = time.perf_counter()
        v = FULL_RECIPE_VARIANTS[0]
        fr = open3d_full_recipe(scans, al.pipeline.resolution.voxel, **v.kwargs())
        rows.append({"method": f"Open3D multiway recipe ({v.label})", "seconds": time.perf_counter() - t0,
                     **score(fr.poses)})
    rows[1]["ratio"] = rows[0]["seconds"] / rows[1]["seconds"]
    return rows


# ---- main -----------------------------------------------------------------------------------------------

def guard(summary: dict[str, dict[str, Any]], reference: dict[str, Any]) -> list[str]:
    bad = []
    for ds, s in summary.items():
        ref = reference.get(ds)
        if not ref:
            continue
        if s["RR"] < ref["RR"] - 1e-9:
            bad.append(f"{ds}: RR {s['RR']:.3f} < {ref['RR']:.3f}")
        for k in ("RRE_med", "RTE_med"):
            if s[k] > TOLERANCE * ref[k]:
                bad.append(f"{ds}: {k} {s[k]:.4g} > {TOLERANCE:.2f} x {ref[k]:.4g}")
    return bad


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default=None, help="one dataset: bunny, hotel3, hotel1, home_md, mit_lab_hj")
    ap.add_argument("--matchers", default=",".join(MATCHERS))
    ap.add_argument("--limit", type=int, default=0, help="the first N pairs of each dataset")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pipeline", action="store_true", help="also whole wednesday align against the Open3D recipe")
    ap.add_argument("--pipeline-scenes", default="bunny")
    ap.add_argument("--write-reference", action="store_true", help="store this run's Wednesday accuracy as the "
                    "regression guard's reference")
    ap.add_argument("--worker", choices=MATCHERS, help=argparse.SUPPRESS)
    ap.add_argument("--folder", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--worker-out", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    setup_logging(args.verbose)
    if args.worker:
        _pin_one_core()
        args.worker_out.write_text(json.dumps(run_worker(args.worker, args.folder, args.limit, args.seed)))
        return 0
    log = _log()
    sets = datasets(args.only)
    if not sets:
        log.error("no dataset: ../shared/data is not there (or --only named none of it); nothing to measure")
        return 2
    matchers = [m.strip() for m in args.matchers.split(",") if m.strip()]
    rows, summary = [], {}
    for short, folder in sets:
        runs = {}
        for m in matchers:
            log.info("%s: %s on one core ...", short, LABELS[m])
            runs[m] = summarise(run_matcher(m, folder, args.limit, args.seed))
        base = runs.get("open3d")
        for m, s in runs.items():
            s.update(dataset=short, matcher=LABELS[m])
            if base:
                s["time_ratio"] = s["median_s"] / base["median_s"]
                s["RR_ratio"] = s["RR"] / base["RR"] if base["RR"] else float("nan")
            rows.append(s)
        if "wednesday" in runs:
            summary[short] = {k: runs["wednesday"][k] for k in ("RR", "RRE_med", "RTE_med")}
    cols = [("dataset", "dataset", ""), ("matcher", "matcher", ""), ("pairs", "pairs", "d"),
            ("median_s", "median s", ".3f"), ("p90_s", "p90 s", ".3f"), ("time_ratio", "median / Open3D", ".2f"),
            ("RR", "RR", ".3f"), ("RR_ratio", "RR / Open3D", ".2f"), ("RRE_med", "RRE med (deg)", ".2f"),
            ("RTE_med", "RTE med (m)", ".4f"), ("prepare_s_per_scan", "prep s/scan", ".2f"),
            ("peak_mb", "peak MB", ".0f")]
    lines = ["# Pairwise speed on one core", "", time.strftime("%Y-%m-%d %H:%M"), "", "```", table(rows, cols), "```"]
    pipe_rows: list[dict[str, Any]] = []
    if args.pipeline:
        for short, folder in datasets(None):
            if short in args.pipeline_scenes.split(","):
                log.info("%s: whole pipeline against the Open3D recipe ...", short)
                for r in run_pipeline(folder, args.seed):
                    pipe_rows.append({"dataset": short, **r})
        lines += ["", "Whole pipeline (all cores of this machine):", "", "```", table(pipe_rows, [
            ("dataset", "dataset", ""), ("method", "method", ""), ("seconds", "wall s", ".1f"),
            ("ratio", "Wednesday / this", ".2f"), ("RE_mean", "RE mean (deg)", ".3f"),
            ("TE_mean", "TE mean (m)", ".5f"), ("point_err", "point error (m)", ".5f")]), "```"]
    status = 0
    if args.write_reference:
        old = json.loads(REFERENCE.read_text()) if REFERENCE.is_file() else {}
        REFERENCE.write_text(json.dumps({**old, **summary}, indent=1) + "\n")
        lines += ["", f"reference accuracy written to {REFERENCE.relative_to(REPO)}"]
    elif REFERENCE.is_file():
        bad = guard(summary, json.loads(REFERENCE.read_text()))
        lines += ["", "Regression guard (against bench/speed_reference.json): "
                  + ("; ".join(bad) if bad else "accuracy unchanged or better on every dataset")]
        status = 1 if bad else 0
    report = "\n".join(lines) + "\n"
    path = write_results(results_path("speed", args.only), report, {"rows": rows, "pipeline": pipe_rows})
    print(report)
    log.info("written %s", path)
    return status


if __name__ == "__main__":
    sys.exit(main())
