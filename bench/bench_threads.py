"""open3d on one thread (the engine's default, bit-identical runs) against open3d on all cores, in the
pairwise stage: the same pairs registered from scratch both ways, side by side in one run, each way twice.

Prints the pairwise stage's wall time per way, the ratio, and whether each way's two runs gave identical
pair transforms. Data: the Stanford bunny from ../shared/data (all 45 pairs), else the shipped sample.

    python bench/bench_threads.py [--workers 0] [--only NAME]

Results: bench/results/threads.md and .json.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import log, real_datasets, results_path, setup_logging, table, write_results  # noqa: E402
from engine.app.pipeline import Pipeline  # noqa: E402
from engine.core.config import PipelineConfig  # noqa: E402
from engine.core.o3dutil import ENV  # noqa: E402
from engine.io import read_folder  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[1] / "assets" / "sample"


def _pairwise(folder: Path, workers: int, threads: int) -> tuple[float, dict]:
    """Wall time of the pairwise stage from scratch (its own cache), and the pair transforms."""
    os.environ[ENV] = str(threads)  # the worker processes inherit it
    cfg = PipelineConfig.from_dict({"pairwise": {"workers": workers}, "stages": ["pairwise"]})
    with tempfile.TemporaryDirectory(prefix="wednesday-threads-") as work:
        pipe = Pipeline(read_folder(folder).scans, cfg, work_dir=work)
        pipe.prepare()
        t0 = time.perf_counter()
        pipe.run()
        seconds = time.perf_counter() - t0
        return seconds, {e.key: e.target_from_source.copy() for e in pipe.graph.edges}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workers", type=int, default=0, help="worker processes (0 = all cores)")
    ap.add_argument("--only", default="bunny", help="dataset of ../shared/data whose name contains this")
    args = ap.parse_args()
    setup_logging()
    found = real_datasets(args.only)
    folder = found[0].folder if found else SAMPLE
    rows = []
    for label, threads in (("one thread (default)", 1), ("all cores", 0)):
        runs = [_pairwise(folder, args.workers, threads) for _ in range(2)]
        same = all(np.array_equal(T, runs[1][1][k]) for k, T in runs[0][1].items())
        rows.append({"open3d": label, "s_1": runs[0][0], "s_2": runs[1][0], "pairs": len(runs[0][1]),
                     "identical": "yes" if same else "no"})
        log.info("%s: %s", label, rows[-1])
    os.environ.pop(ENV, None)
    ratio = min(rows[0]["s_1"], rows[0]["s_2"]) / min(rows[1]["s_1"], rows[1]["s_2"])
    cols = [("open3d", "open3d", ""), ("pairs", "pairs", "d"), ("s_1", "run 1 s", ".1f"), ("s_2", "run 2 s", ".1f"),
            ("identical", "two runs identical", "")]
    text = table(rows, cols)
    head = (f"# open3d threads in the pairwise stage ({folder.name}, {args.workers or os.cpu_count()} workers, "
            f"{os.cpu_count()} cores)\n\n```\n{text}\n```\n\nratio (one thread / all cores, best of two): "
            f"{ratio:.2f}\n")
    print(head)
    write_results(results_path("threads", None), head, {"rows": rows, "ratio": ratio, "folder": folder.name})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
