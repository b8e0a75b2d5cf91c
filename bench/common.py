"""Shared helpers for the benchmarks: datasets with ground truth, timing, tables."""

from __future__ import annotations

import json
import logging
import os
import re
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"

log = logging.getLogger("bench")


def results_path(name: str, only: str | None = None) -> Path:
    """``bench/results/<name>.md``; for a run restricted by ``--only NAME``, ``<name>-NAME.md``, so that a
    partial run never replaces the full table."""
    if only:
        name = f"{name}-{re.sub(r'[^A-Za-z0-9._-]+', '_', only)}"
    return RESULTS / f"{name}.md"


def write_results(md_path: Path, report: str, data: object, default: Callable[[Any], Any] = str) -> Path:
    """Write a benchmark's Markdown report to ``md_path`` and its data beside it (same name, ``.json``;
    ``default`` turns what JSON cannot hold into something it can)."""
    md_path.parent.mkdir(parents=True, exist_ok=True)
    md_path.write_text(report)
    md_path.with_suffix(".json").write_text(json.dumps(data, indent=1, default=default))
    log.info("written %s and %s", md_path, md_path.with_suffix(".json").name)
    return md_path


def shared_data() -> Path | None:
    env = os.environ.get("WEDNESDAY_SHARED_DATA")
    p = Path(env) if env else REPO.parent / "shared" / "data"
    return p if p.is_dir() else None


@dataclass
class Dataset:
    name: str
    folder: Path
    gt_path: Path
    kind: str  # "real" or "synthetic"


def real_datasets(only: str | None = None) -> list[Dataset]:
    """Every folder of ../shared/data with a gt_world_from_scan.json (``only``: those whose name has it)."""
    root = shared_data()
    if root is None:
        log.warning("../shared/data not found (set WEDNESDAY_SHARED_DATA): real datasets skipped")
        return []
    out = []
    for d in sorted(root.iterdir()):
        gt = d / "gt_world_from_scan.json"
        if d.is_dir() and gt.is_file() and (not only or only in d.name):
            out.append(Dataset(d.name, d, gt, "real"))
    return out


def synthetic_datasets(specs: list[tuple[str, int, int]] | None = None) -> list[Dataset]:
    """Generate (once) synthetic sets under bench/results/synthetic_*: (kind, n_scans, seed)."""
    from engine.synthetic import make_dataset, save_dataset

    specs = specs or [("room", 10, 11), ("object", 10, 12), ("site", 8, 13)]
    out = []
    for kind, n, seed in specs:
        folder = RESULTS / f"synthetic_{kind}_{n}_s{seed}" / "scans"
        gt = folder / "gt_world_from_scan.json"
        if not gt.is_file():
            ds = make_dataset(kind=kind, n_scans=n, seed=seed, overlap="random", points_per_scan=20000)
            save_dataset(ds, folder)
        out.append(Dataset(f"synthetic-{kind}-{n}", folder, gt, "synthetic"))
    return out


@contextmanager
def stopwatch() -> Iterator[dict[str, float]]:
    box: dict[str, float] = {}
    t0 = time.perf_counter()
    try:
        yield box
    finally:
        box["s"] = time.perf_counter() - t0


def table(rows: list[dict], columns: list[tuple[str, str, str]]) -> str:
    """Plain-text table: columns are (key, header, format)."""
    cells = [[h for _, h, _ in columns]]
    for r in rows:
        line = []
        for k, _, fmt in columns:
            v = r.get(k)
            if v is None:
                line.append("-")
            elif isinstance(v, str):
                line.append(v)
            else:
                try:
                    line.append(format(v, fmt))
                except (TypeError, ValueError):
                    line.append(str(v))
        cells.append(line)
    widths = [max(len(c[i]) for c in cells) for i in range(len(columns))]
    out = []
    for j, c in enumerate(cells):
        out.append("  ".join(x.ljust(w) if i == 0 else x.rjust(w) for i, (x, w) in enumerate(zip(c, widths, strict=True))))
        if j == 0:
            out.append("  ".join("-" * w for w in widths))
    return "\n".join(out)


def setup_logging(verbose: bool = False) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    for noisy in ("engine.stages", "engine.app.pipeline", "engine.io", "engine.matching.resolution", "matplotlib", "PIL"):
        logging.getLogger(noisy).setLevel(logging.WARNING)


def mean_or_nan(v: list[float]) -> float:
    return float(np.mean(v)) if v else float("nan")


#: benchmark pair lists (3DMatch layout) that a dataset folder may carry: protocol tag -> (subfolder, label)
BENCHMARK_LOGS = {"3dm": ("benchmark_3DMatch", "3DMatch"), "3dlo": ("benchmark_3DLoMatch", "3DLoMatch")}


def protocol_metrics(folder: Path, poses: dict[str, np.ndarray]) -> dict[str, float]:
    """The 3DMatch multiview protocol for every benchmark pair list the dataset folder carries
    (:func:`engine.app.evaluation.evaluate_benchmark_pairs`), as ``{tag}_re/_te/_rr/_n`` keys."""
    from engine.app.evaluation import evaluate_benchmark_pairs

    out: dict[str, float] = {}
    for tag, (sub, _) in BENCHMARK_LOGS.items():
        log_path = folder / sub / "gt.log"
        if log_path.is_file():
            b = evaluate_benchmark_pairs(poses, log_path)
            out.update({f"{tag}_re": b.rotation_mean_deg, f"{tag}_te": b.translation_mean,
                        f"{tag}_rr": b.recall, f"{tag}_n": b.pairs})
    return out


def protocol_section(rows: list[dict]) -> str:
    """A markdown section with the protocol columns of the rows that have them ('' when none has)."""
    prows = [r for r in rows if any(f"{tag}_re" in r for tag in BENCHMARK_LOGS)]
    if not prows:
        return ""
    cols = [("dataset", "dataset", ""), ("method", "method", "")]
    for tag, (_, label) in BENCHMARK_LOGS.items():
        cols += [(f"{tag}_re", f"{label} RE", ".3f"), (f"{tag}_te", f"{label} TE", ".4f"), (f"{tag}_rr", f"{label} RR", ".3f")]
    counts = ", ".join(
        f"{r['dataset']}: " + " and ".join(f"{int(r[f'{t}_n'])} {lab}" for t, (_, lab) in BENCHMARK_LOGS.items() if f"{t}_n" in r)
        + " pairs"
        for r in {r["dataset"]: r for r in prows}.values())
    return (
        "## The 3DMatch multiview protocol (benchmark pairs only)\n\n"
        "The protocol of the multiview registration literature on 3DMatch: only the non-consecutive pairs of the "
        "benchmark's gt.log (3DMatch: overlap > 30 %; 3DLoMatch: 10-30 %), a pair counting as registered when the "
        "Redwood RMSE approximation under gt.info is at most 0.2 m (RR), errors (RE deg, TE m) averaged over the "
        f"registered pairs ({counts}). The first table averages over all pairs instead.\n\n```\n"
        + table(prows, cols) + "\n```\n\n"
    )
