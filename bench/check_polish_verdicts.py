"""Does the matcher's GICP polish keep the verification verdict? Every pair of every real dataset is registered
with the classical matcher; at each polish the verification runs at the point-to-plane pose and again at the
polished pose, and the verdicts, scores and errors against the ground truth are counted.

    python bench/check_polish_verdicts.py [--only NAME] [--workers 2]
"""

from __future__ import annotations

import argparse
import itertools
import sys
from multiprocessing import Pool
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import engine.matching.classical as classical  # noqa: E402
from bench.common import real_datasets, setup_logging, table  # noqa: E402
from engine.app.evaluation import load_poses  # noqa: E402
from engine.app.pipeline import Pipeline  # noqa: E402
from engine.core.config import PipelineConfig  # noqa: E402
from engine.core.geometry import invert, pose_errors  # noqa: E402
from engine.io import read_folder  # noqa: E402
from engine.matching.verification import verify  # noqa: E402

_STATE: dict[str, Any] = {}


def _init(folder: str, gt_path: str) -> None:
    gt, _ = load_poses(Path(gt_path))
    scans = [s for s in read_folder(folder).scans if s.name in gt]
    cfg = PipelineConfig()
    pipe = Pipeline(scans, cfg, work_dir=None)
    pipe.prepare()
    _STATE.update(pipe=pipe, gt=gt, cfg=cfg)


def _pair(pair: tuple[str, str]) -> list[dict]:
    pipe, gt, cfg = _STATE["pipe"], _STATE["gt"], _STATE["cfg"]
    res, ver = pipe.resolution, cfg.pairwise.verification
    calls: list[dict] = []
    real = classical.polish

    def checked(source, target, T, voxel, config):  # noqa: ANN001, ANN202
        out = real(source, target, T, voxel, config)
        before = verify(source, target, T, res.voxel, res.fine_voxel, ver, level="fine")
        after = verify(source, target, out, res.voxel, res.fine_voxel, ver, level="fine")
        truth = invert(gt[target.name]) @ gt[source.name]
        calls.append({"before": before.accepted, "after": after.accepted, "score_before": before.score,
                      "score_after": after.score, "err_before": pose_errors(T, truth)[0],
                      "err_after": pose_errors(out, truth)[0]})
        return out

    classical.polish = checked
    try:
        s, t = pair
        classical.register_pair(pipe.working[s], pipe.working[t], res, cfg.pairwise.classical, ver, cfg.seed)
    finally:
        classical.polish = real
    return calls


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", default=None)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    setup_logging()
    rows = []
    for ds in real_datasets(args.only):
        _init(str(ds.folder), str(ds.gt_path))
        pairs = list(itertools.combinations(list(_STATE["pipe"].working), 2))
        with Pool(args.workers, initializer=_init, initargs=(str(ds.folder), str(ds.gt_path))) as pool:
            calls = [c for cs in pool.map(_pair, pairs, chunksize=4) for c in cs]
        flips = [c for c in calls if c["before"] and not c["after"]]
        rows.append({
            "dataset": ds.name, "pairs": len(pairs), "polished": len(calls),
            "kept": sum(c["before"] == c["after"] for c in calls), "pass_to_fail": len(flips),
            "fail_to_pass": sum(c["after"] and not c["before"] for c in calls),
            "flip_score": max((c["score_before"] for c in flips), default=None),
            "err_before": float(np.median([c["err_before"] for c in calls if c["err_before"] < 15] or [np.nan])),
            "err_after": float(np.median([c["err_after"] for c in calls if c["err_before"] < 15] or [np.nan])),
        })
    print(table(rows, [("dataset", "dataset", ""), ("pairs", "pairs", "d"), ("polished", "polished poses", "d"),
                       ("kept", "same verdict", "d"), ("pass_to_fail", "pass -> fail", "d"),
                       ("fail_to_pass", "fail -> pass", "d"), ("flip_score", "max score of a pass -> fail", ".3f"),
                       ("err_before", "median RE before (deg, < 15)", ".3f"),
                       ("err_after", "after", ".3f")]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
