"""End to end on real scans: the command line on the Stanford bunny (with ground truth) and on the shipped
Kinect sample (no ground truth: it must complete and be self-consistent)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _shared() -> Path | None:
    env = os.environ.get("WEDNESDAY_SHARED_DATA")
    p = Path(env) if env else REPO.parent / "shared" / "data"
    return p if p.is_dir() else None


def _wednesday() -> list[str]:
    exe = shutil.which("wednesday", path=str(Path(sys.executable).parent))
    return [exe] if exe else [sys.executable, "-m", "engine.cli"]


@pytest.mark.slow
def test_bunny_align_and_eval(tmp_path: Path) -> None:
    shared = _shared()
    if shared is None or not (shared / "stanford_bunny_scans").is_dir():
        pytest.skip("../shared/data/stanford_bunny_scans not found (set WEDNESDAY_SHARED_DATA): real-data test skipped")
    bunny = shared / "stanford_bunny_scans"
    out = tmp_path / "out"
    r = subprocess.run([*_wednesday(), "align", str(bunny), "--out", str(out), "-q"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    for f in ("poses.json", "graph.json", "config.yaml", "summary.json", "wednesday.log"):
        assert (out / f).is_file(), f
    r = subprocess.run(
        [*_wednesday(), "eval", str(out / "poses.json"), "--gt", str(bunny / "gt_world_from_scan.json"),
         "--scans", str(bunny)],
        capture_output=True, text=True,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads((out / "eval.json").read_text())
    assert rep["scans"] == 10 and rep["pairs"] == 45
    recall = rep["recall"]
    assert len(recall) == 1 and list(recall.values())[0] == 1.0, recall  # 5 deg / 2% of the scene size
    # measured here: 0.16 deg mean, 0.3 mm mean; the Open3D multiway recipe gets 0.44 deg / 0.66 mm
    assert rep["rotation_mean_deg"] < 0.4
    assert rep["translation_mean"] < 0.001


@pytest.mark.slow
def test_shipped_sample_aligns(tmp_path: Path) -> None:
    sample = REPO / "assets" / "sample"
    out = tmp_path / "out"
    r = subprocess.run([*_wednesday(), "align", str(sample), "--out", str(out), "-q"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scans"] == 5
    assert all(s["status"] == "done" for s in summary["stages"]), summary["stages"]
    graph = json.loads((out / "graph.json").read_text())
    enabled = [e for e in graph["edges"] if e["enabled"]]
    assert len(enabled) >= 4
    # no ground truth: the enabled edges must agree with the global poses (cycle consistency)
    for e in enabled:
        res = e["residuals"]["translation_averaging"]
        assert res["rotation_deg"] < 2.0 and res["rmse"] < 0.05, (e["source"], e["target"], res)
