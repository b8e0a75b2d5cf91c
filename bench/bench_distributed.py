"""Pairwise registration on Dask: the local process pool against local Dask clusters, the scheduling
overhead, and how the work grows with the number of scans.

In one run:

1. ``align``: the same alignment of a small synthetic room set, from scratch each time (its own work
   folder), with the local process pool (``--workers``), with ``LocalCluster(1)`` and with
   ``LocalCluster(2)`` (one thread per worker, on 127.0.0.1; the clusters are started, and their workers
   have imported the engine, before the timing, as a running cluster's workers have after their first run;
   the pool starts its processes in every run). Wall time of the pairwise stage, ratios to the pool, whether
   the pair transforms are the same bit for bit, and the overhead per task: ``(wall time * worker threads
   - summed pair times) / pairs``, i.e. the time per pair a worker thread spent not registering.
2. ``overhead``: trivial tasks (``abs``) through the Dask executor on ``LocalCluster(2)``: wall time per
   task, the cost of a task's round trip through the scheduler.
3. ``pairs``: synthetic sites of 100, 200 and 500 scans (``--sizes``; terrestrial scans of
   ``--site-points`` points, prepared as the pipeline prepares them): the candidate pairs of the default
   rule (``engine.matching.pairs.select_pairs``: all pairs up to 40 scans, else shape-descriptor
   neighbours and acquisition order), the growth exponent fitted to them (pairs ~ c * n^a), and the time
   per pair measured on ``--sample-pairs`` of them (registered in this process, one thread). From these,
   the wall time of the pairwise stage for 1,000 and 10,000 scans on a 32-worker cluster:
   ``pairs(n) * (pair time + overhead per task) / 32`` (the spatial rounds add the pairs that the first
   poses put next to each other; they are not counted).

    python bench/bench_distributed.py [--scans 8] [--points 6000] [--workers 2] [--sizes 100,200,500]
                                      [--only align|overhead|pairs]

Results: bench/results/distributed.md and .json (``--only``: distributed-NAME.md).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import log, results_path, setup_logging, table, write_results  # noqa: E402
from engine.app.pipeline import Pipeline  # noqa: E402
from engine.core.config import PipelineConfig  # noqa: E402
from engine.io import read_folder  # noqa: E402
from engine.synthetic import make_dataset, save_dataset  # noqa: E402

PARTS = ("align", "overhead", "pairs")
CLUSTER_WORKERS = 32
EXTRAPOLATE = (1000, 10000)


def _cluster(n: int):  # type: ignore[no-untyped-def]
    from distributed import LocalCluster

    return LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                        dashboard_address=None)


def _warm() -> None:
    """In a worker: import what the pair tasks use (a running cluster's workers have it imported after
    their first run)."""
    import engine.matching.classical  # noqa: F401
    import engine.stages.pairwise  # noqa: F401
    from engine.core.o3dutil import open3d

    open3d()


def _pairwise_run(folder: Path, workers: int, scheduler: str | None) -> dict:
    """The pairwise stage from scratch: wall time, summed pair times, pair transforms."""
    cfg = PipelineConfig.from_dict({"pairwise": {"workers": workers, "scheduler": scheduler or "pool"},
                                    "stages": ["pairwise"]})
    with tempfile.TemporaryDirectory(prefix="wednesday-dask-") as work:
        pipe = Pipeline(read_folder(folder).scans, cfg, work_dir=work)
        pipe.prepare()
        t0 = time.perf_counter()
        pipe.run_stage("pairwise")
        wall = time.perf_counter() - t0
        res = pipe.results["pairwise"]
        task = float(sum(r.seconds for r in res.results))  # type: ignore[attr-defined]
        edges = {e.key: e.target_from_source.copy() for e in pipe.graph.edges}
    return {"wall_s": wall, "task_s": task, "pairs": len(edges), "edges": edges}


def part_align(args: argparse.Namespace, out: dict) -> str:
    folder = Path(tempfile.mkdtemp(prefix="wednesday-dask-scans-")) / "scans"
    save_dataset(make_dataset(kind="room", n_scans=args.scans, seed=11, points_per_scan=args.points,
                              overlap="random", overlap_range=(0.4, 0.8)), folder)
    rows = []
    pool = _pairwise_run(folder, args.workers, None)
    rows.append({"run": f"local pool ({args.workers} processes)", "threads": args.workers, **pool})
    for n in (1, 2):
        t0 = time.perf_counter()
        from distributed import Client

        with _cluster(n) as cluster:
            with Client(cluster, set_as_default=False) as client:
                client.run(_warm)
            start = time.perf_counter() - t0
            r = _pairwise_run(folder, args.workers, cluster.scheduler_address)
        rows.append({"run": f"LocalCluster({n})", "threads": n, "start_s": start, **r})
    for r in rows:
        r["ratio"] = r["wall_s"] / pool["wall_s"]
        r["overhead_s"] = (r["wall_s"] * r["threads"] - r["task_s"]) / max(1, r["pairs"])
        r["identical"] = "yes" if all(np.array_equal(T, r["edges"][k]) for k, T in pool["edges"].items()) \
            and set(pool["edges"]) == set(r["edges"]) else "no"
        log.info("%s: %.1f s", r["run"], r["wall_s"])
    out["align"] = [{k: v for k, v in r.items() if k != "edges"} for r in rows]
    out["overhead_per_task_s"] = rows[-1]["overhead_s"]
    cols = [("run", "run", ""), ("pairs", "pairs", "d"), ("start_s", "cluster start s", ".1f"),
            ("wall_s", "pairwise wall s", ".1f"), ("ratio", "/ pool", ".2f"), ("task_s", "summed pair s", ".1f"),
            ("overhead_s", "overhead s / pair", ".3f"), ("identical", "same transforms as pool", "")]
    return (f"## Alignment: {args.scans} synthetic room scans, {args.points} points each ({os.cpu_count()} cores)\n\n"
            f"```\n{table(out['align'], cols)}\n```\n\n"
            "overhead per pair = (wall time * worker threads - summed pair times) / pairs: the time a worker "
            "thread spent per pair not registering it (start of the workers' processes and imports, sending "
            "the task and its result, waiting for the last pairs).\n\n")


def part_overhead(args: argparse.Namespace, out: dict) -> str:
    from engine.core.distributed import DaskExecutor

    n = args.trivial
    with _cluster(2) as cluster:
        ex = DaskExecutor(cluster.scheduler_address)
        list(ex.map_unordered(abs, range(8)))  # warm
        t0 = time.perf_counter()
        got = list(ex.map_unordered(abs, range(n)))
        wall = time.perf_counter() - t0
    assert len(got) == n
    out["trivial"] = {"tasks": n, "wall_s": wall, "per_task_s": wall / n}
    return (f"## Trivial tasks on LocalCluster(2)\n\n{n} tasks (`abs`) in {wall:.2f} s: {1000 * wall / n:.1f} ms "
            "per task (connect, version and file checks included), at most 8 pending at a time.\n\n")


def part_pairs(args: argparse.Namespace, out: dict) -> str:
    from engine.matching.classical import register_pair
    from engine.matching.pairs import select_pairs
    from engine.stages.pairwise import _pair_seed

    rows, sample_times = [], []
    for n in args.sizes:
        t0 = time.perf_counter()
        ds = make_dataset(kind="site", n_scans=n, seed=5, points_per_scan=args.site_points, overlap="random")
        t_make = time.perf_counter() - t0
        with tempfile.TemporaryDirectory(prefix="wednesday-dask-pairs-") as work:
            pipe = Pipeline(ds.scans, PipelineConfig(), work_dir=work)
            t0 = time.perf_counter()
            pipe.prepare()
            t_prep = time.perf_counter() - t0
            ordered = [pipe.working[s] for s in pipe.info]
            t0 = time.perf_counter()
            pairs, desc = select_pairs(ordered, pipe.config.pairwise.candidates)
            t_sel = time.perf_counter() - t0
            if not sample_times:  # the pair time, on the first size
                rng = np.random.default_rng(0)
                cfg = pipe.config.pairwise
                assert pipe.resolution is not None
                for i in rng.choice(len(pairs), size=min(args.sample_pairs, len(pairs)), replace=False):
                    s, t = pairs[int(i)]
                    r = register_pair(pipe.working[s], pipe.working[t], pipe.resolution, cfg.classical,
                                      cfg.verification, _pair_seed(0, s, t))
                    sample_times.append(r.seconds)
        rows.append({"scans": n, "pairs": len(pairs), "all_pairs": n * (n - 1) // 2, "per_scan": len(pairs) / n,
                     "make_s": t_make, "prepare_s": t_prep, "select_s": t_sel, "rule": desc})
        log.info("%d scans: %d candidate pairs (%s)", n, len(pairs), desc)
    x, y = np.log([r["scans"] for r in rows]), np.log([r["pairs"] for r in rows])
    a, logc = np.polyfit(x, y, 1) if len(rows) > 1 else (1.0, float(y[0] - x[0]))
    pair_s = float(np.mean(sample_times))
    overhead = float(out.get("overhead_per_task_s") or 0.0)
    extra = []
    for n in EXTRAPOLATE:
        p = float(np.exp(logc) * n**a)
        extra.append({"scans": n, "pairs": p, "hours": p * (pair_s + max(0.0, overhead)) / CLUSTER_WORKERS / 3600,
                      "hours_1": p * pair_s / 3600})
    out["pairs"] = {"rows": rows, "exponent": float(a), "c": float(np.exp(logc)), "pair_seconds": pair_s,
                    "pair_seconds_sample": sample_times, "overhead_per_task_s": overhead, "extrapolation": extra}
    cols = [("scans", "scans", "d"), ("pairs", "candidate pairs", "d"), ("all_pairs", "all pairs", "d"),
            ("per_scan", "pairs / scan", ".1f"), ("prepare_s", "prepare s", ".1f"), ("select_s", "select s", ".2f")]
    ecols = [("scans", "scans", "d"), ("pairs", "pairs (fit)", ".0f"), ("hours_1", "one worker h", ".2f"),
             ("hours", f"{CLUSTER_WORKERS} workers h", ".3f")]
    return (f"## Candidate pairs on synthetic sites ({args.site_points} points per scan)\n\n"
            f"```\n{table(rows, cols)}\n```\n\n"
            f"fit: pairs = {np.exp(logc):.2f} * n^{a:.3f}; time per pair {pair_s:.2f} s (mean of {len(sample_times)} "
            f"pairs of the {args.sizes[0]}-scan site, one thread); overhead per task {overhead:.3f} s "
            "(LocalCluster(2) above, 0 when not measured)\n\n"
            f"### Pairwise stage at scale, extrapolated ({CLUSTER_WORKERS} workers, one thread each)\n\n"
            f"```\n{table(extra, ecols)}\n```\n\n"
            "The time per pair grows with the working copies' size (capped by `resolution.max_points`): real "
            "scans of 25,000 working points take several times these small synthetic ones; the wall time scales "
            "with it. The spatial rounds' extra pairs are not counted.\n\n")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scans", type=int, default=8, help="scans of the alignment part")
    ap.add_argument("--points", type=int, default=6000, help="points per scan of the alignment part")
    ap.add_argument("--workers", type=int, default=2, help="processes of the local pool")
    ap.add_argument("--trivial", type=int, default=200, help="trivial tasks of the overhead part")
    ap.add_argument("--sizes", default="100,200,500", help="scans of the synthetic sites of the pairs part")
    ap.add_argument("--site-points", type=int, default=3000, help="points per scan of the synthetic sites")
    ap.add_argument("--sample-pairs", type=int, default=12, help="pairs registered to measure the time per pair")
    ap.add_argument("--only", choices=PARTS, help="run one part")
    args = ap.parse_args()
    args.sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    setup_logging()
    try:
        import distributed  # noqa: F401
    except ImportError:
        log.warning("dask[distributed] is not installed (pip install -r requirements/base.txt): skipped")
        return 0
    logging.getLogger("distributed").setLevel(logging.WARNING)  # after its import, which sets it
    out: dict = {"cores": os.cpu_count(), "args": {k: v for k, v in vars(args).items()}}
    text = "# Pairwise registration on Dask\n\n"
    for part, fn in (("align", part_align), ("overhead", part_overhead), ("pairs", part_pairs)):
        if args.only and args.only != part:
            log.info("part %s: skipped (--only %s)", part, args.only)
            continue
        t0 = time.perf_counter()
        text += fn(args, out)
        log.info("part %s: %.0f s", part, time.perf_counter() - t0)
    print(text)
    write_results(results_path("distributed", args.only), text, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
