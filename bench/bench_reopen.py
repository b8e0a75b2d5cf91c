"""Reopening a large project: the scans known from the project against the scans read again.

A project of dense synthetic terrestrial scans (the folder of ``bench_memory.py``) is made once by
``wednesday align --project``. Then, in the same run, side by side, each twice (the best time is kept; the scan
files are in the page cache for both):

* ``wednesday edges PROJECT`` on a copy of the project without the scan descriptions and resolution survey
  (a project as earlier versions wrote it: every scan is read again), against the project as written now
  (no scan is read);
* a viewer's open (``Session.open_project`` with every scan made displayable, as the GUI does) of the same two:
  the previews read from every scan file, against the previews kept in the work folder.

Both copies share the work folder, so neither prepares a working copy again. Prints the wall times, their
ratios, and whether the two listings and the two sets of display points are the same, and writes them to
bench/results/reopen.md and .json (reopen-<scans>x<points>.md/.json, or reopen-<folder name>.md/.json, for
other --scans, --points or --folder).

    python bench/bench_reopen.py [--scans 12] [--points 6000000] [--folder DIR] [--fresh]
"""

from __future__ import annotations

import argparse
import shutil
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.bench_memory import site_folder  # noqa: E402
from bench.common import RESULTS, results_path, setup_logging, table, write_results  # noqa: E402

_VIEWER = """
import hashlib, sys, time
import numpy as np
from pathlib import Path
from engine.app.session import Session
work = Path(sys.argv[2])
t0 = time.perf_counter()
s = Session(cache_dir=lambda _f: work)
s.open_project(sys.argv[1], read_only=True)
wall = time.perf_counter() - t0
h = hashlib.sha256()
for n in s.scan_names:
    c = s.display_cloud(n, s.display_budget())
    h.update(c.points.tobytes()); h.update(b"" if c.colors is None else c.colors.tobytes())
print("WALL", wall); print("DIGEST", h.hexdigest())
"""


def _timed(cmd: list[str]) -> tuple[float, str]:
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd[:4])} failed ({r.returncode}):\n{r.stderr[-3000:]}")
    return wall, r.stdout


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scans", type=int, default=12)
    ap.add_argument("--points", type=int, default=6_000_000)
    ap.add_argument("--folder", type=Path, default=None, help="An existing folder of scans instead.")
    ap.add_argument("--fresh", action="store_true", help="Align again (else a project from an earlier run is kept).")
    args = ap.parse_args()
    setup_logging()
    folder = site_folder(args)
    runs = RESULTS / "reopen-runs" / folder.name
    project, work = runs / "site.wedproj", runs / "site_results"
    if args.fresh or not project.is_file():
        shutil.rmtree(runs, ignore_errors=True)
        runs.mkdir(parents=True)
        wall, _ = _timed([sys.executable, "-m", "engine.cli", "align", str(folder), "-o", str(work), "-q",
                          "--project", str(project)])
        print(f"aligned {folder} into {project} in {wall:.1f} s")
    # the same project as earlier versions wrote it, sharing the work folder (its working copies)
    old = runs / "site_old.wedproj"
    shutil.copyfile(project, old)
    with sqlite3.connect(old) as c:
        c.execute("DELETE FROM meta WHERE key IN ('scan_descriptions', 'resolution_survey')")
    old_work = runs / "site_old_results"
    if not old_work.exists():
        old_work.symlink_to(work.name)

    rows = []
    outputs: dict[str, list[str]] = {}
    for what, cmd_of in (
        ("wednesday edges", lambda p: [sys.executable, "-m", "engine.cli", "edges", str(p)]),
        ("viewer open (GUI)", lambda p: [sys.executable, "-c", _VIEWER, str(p), str(work)]),
    ):
        best: dict[str, float] = {}
        for _ in range(2):
            for label, p in (("scans read again", old), ("known from the project", project)):
                # a read-only open keeps the scan descriptions it had to make in the work folder
                # (cache/descriptions/), and the next open of the same copy uses them: remove them, so that
                # every open of the old copy reads its scans again, as earlier versions did
                shutil.rmtree(work / "cache" / "descriptions", ignore_errors=True)
                wall, out = _timed(cmd_of(p))
                out = out.replace(str(p), "PROJECT").replace(p.stem, "PROJECT")
                if what.startswith("viewer"):
                    wall = float(next(ln.split()[1] for ln in out.splitlines() if ln.startswith("WALL")))
                    out = next(ln for ln in out.splitlines() if ln.startswith("DIGEST"))
                best[label] = min(best.get(label, float("inf")), wall)
                outputs.setdefault(f"{what}/{label}", []).append(out)
        same = outputs[f"{what}/scans read again"][-1] == outputs[f"{what}/known from the project"][-1]
        rows.append({"what": what, "old": best["scans read again"], "new": best["known from the project"],
                     "ratio": best["known from the project"] / best["scans read again"],
                     "same": "yes" if same else "NO"})
    files = sorted(folder.glob("*.ply"))
    total_mb = sum(f.stat().st_size for f in files) / 1e6
    text = table(rows, [("what", "command", ""), ("old", "scans read again s", ".2f"),
                        ("new", "known from the project s", ".2f"), ("ratio", "ratio", ".3f"),
                        ("same", "same output", "")])
    report = (
        f"# Reopening a large project: the scans known from the project against the scans read again\n\n"
        f"{len(files)} scans, {total_mb:.0f} MB of PLY in {folder}; best of two\n\n```\n{text}\n```\n"
    )
    print(report)
    default = args.folder is None and (args.scans, args.points) == (12, 6_000_000)
    write_results(results_path("reopen", None if default else folder.name.removeprefix("memory-")), report,
                  {"folder": str(folder), "scans": len(files), "ply_mb": total_mb, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
