"""Memory of large scans: `wednesday align` with every scan held in memory against scans read one at a time.

A folder of dense synthetic terrestrial scans (a site scene; each scan densified to ``--points`` points by
jittered copies of its raycast points, with intensity and colour, written as binary PLY) is aligned twice,
in the same run, by the real CLI in a child process:

* held: ``--scan-memory 1T``, every scan held (the behaviour of earlier versions);
* one at a time: ``--scan-memory 0`` (each scan is read, measured and released; read again to prepare it).

Prints each run's peak resident memory (the largest process), wall time, the ratio of the two, and the
largest difference between the two runs' poses (the results are meant to be the same), and writes them to
bench/results/memory.md and .json (memory-<scans>x<points>.md/.json, or memory-<folder name>.md/.json, for
other --scans, --points or --folder).

    python bench/bench_memory.py [--scans 12] [--points 6000000] [--folder DIR]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import RESULTS, results_path, setup_logging, table, write_results  # noqa: E402

_MEASURE = (
    "import resource, subprocess, sys; r = subprocess.run(sys.argv[1:]);"
    "print('MAXRSS_KB', resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss); sys.exit(r.returncode)"
)


def make_folder(folder: Path, n_scans: int, points: int, seed: int = 5) -> None:
    from engine.synthetic import make_dataset, write_ply

    base = 150_000
    ds = make_dataset("site", n_scans=n_scans, seed=seed, points_per_scan=base)
    rng = np.random.default_rng(seed)
    for i, s in enumerate(ds.scans):
        k = int(np.ceil(points / len(s.points)))
        idx = np.tile(np.arange(len(s.points)), k)[:points]
        pts = s.points[idx] + rng.normal(scale=0.002, size=(points, 3))  # 2 mm: within the scanner's noise
        inten = None if getattr(s, "intensity", None) is None else s.intensity[idx]
        col = rng.integers(0, 255, size=(points, 3), dtype=np.uint8)
        write_ply(folder / f"scan_{i:03d}.ply", pts, inten, col)


def site_folder(args: argparse.Namespace) -> Path:
    """``--folder``, else the folder of ``--scans`` dense scans of ``--points`` points, made on first use."""
    if args.folder is not None:
        return Path(args.folder)
    folder = RESULTS / f"memory-{args.scans}x{args.points}"
    if not any(folder.glob("*.ply")):
        folder.mkdir(parents=True, exist_ok=True)
        make_folder(folder, args.scans, args.points)
    return folder


def align(folder: Path, out: Path, memory: str) -> dict:
    cmd = [sys.executable, "-m", "engine.cli", "align", str(folder), "-o", str(out), "-q"]
    cmd += ["--scan-memory", memory]
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", _MEASURE, *cmd], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"align failed ({r.returncode}):\n{r.stderr[-3000:]}")
    kb = int(next(ln.split()[1] for ln in r.stdout.splitlines() if ln.startswith("MAXRSS_KB")))
    return {"peak_gb": kb * 1024 / 1e9, "wall_s": wall}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scans", type=int, default=12)
    ap.add_argument("--points", type=int, default=6_000_000)
    ap.add_argument("--folder", type=Path, default=None, help="An existing folder of scans instead.")
    args = ap.parse_args()
    setup_logging()
    folder = site_folder(args)
    files = sorted(folder.glob("*.ply"))
    total_mb = sum(f.stat().st_size for f in files) / 1e6
    from engine.app.evaluation import load_poses

    rows = []
    poses = {}
    for label, mem in (("every scan held (--scan-memory 1T)", "1T"), ("one at a time (--scan-memory 0)", "0")):
        out = RESULTS / "memory-runs" / ("held" if mem != "0" else "released")
        shutil.rmtree(out, ignore_errors=True)  # no cached pair results or prepared scans: both from scratch
        row = align(folder, out, mem)
        poses[label] = load_poses(out / "poses.json")[0]
        rows.append({"mode": label, **row})
    a, b = (poses[r["mode"]] for r in rows)
    diff = max(float(np.abs(a[n] - b[n]).max()) for n in a)
    text = table(rows, [("mode", "mode", ""), ("peak_gb", "peak RSS GB", ".2f"), ("wall_s", "wall s", ".1f")])
    peak_ratio, wall_ratio = rows[1]["peak_gb"] / rows[0]["peak_gb"], rows[1]["wall_s"] / rows[0]["wall_s"]
    report = (
        f"# Memory of large scans: `wednesday align` with every scan held against one at a time\n\n"
        f"{len(files)} scans, {total_mb:.0f} MB of PLY in {folder}\n\n```\n{text}\n```\n\n"
        f"peak memory ratio (one at a time / held): {peak_ratio:.3f}; wall time ratio: {wall_ratio:.3f}; "
        f"largest pose difference: {diff:.3g}\n"
    )
    print(report)
    default = args.folder is None and (args.scans, args.points) == (12, 6_000_000)
    write_results(results_path("memory", None if default else folder.name.removeprefix("memory-")), report,
                  {"folder": str(folder), "scans": len(files), "ply_mb": total_mb, "rows": rows,
                   "peak_ratio": peak_ratio, "wall_ratio": wall_ratio, "max_pose_difference": diff})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
