"""Shared helpers for the benchmarks: datasets with ground truth, timing, tables."""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"

log = logging.getLogger("bench")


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


def real_datasets() -> list[Dataset]:
    """Every folder of ../shared/data with a gt_world_from_scan.json."""
    root = shared_data()
    if root is None:
        log.warning("../shared/data not found (set WEDNESDAY_SHARED_DATA): real datasets skipped")
        return []
    out = []
    for d in sorted(root.iterdir()):
        gt = d / "gt_world_from_scan.json"
        if d.is_dir() and gt.is_file():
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
    for noisy in ("engine.stages", "engine.pipeline", "engine.io", "engine.resolution", "matplotlib", "PIL"):
        logging.getLogger(noisy).setLevel(logging.WARNING)


def mean_or_nan(v: list[float]) -> float:
    return float(np.mean(v)) if v else float("nan")
