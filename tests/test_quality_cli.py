"""Pose uncertainty, loops and tolerances reach the user: poses.json, summary.json, the report,
``wednesday edges --loops`` and the exit code of ``wednesday align`` (4 when a tolerance fails)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from helpers import REPO, SAMPLE

from engine.app.quality import TOLERANCE_EXIT_CODE

pytestmark = pytest.mark.slow


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "engine.cli", *args], capture_output=True, text=True, timeout=900,
                          cwd=REPO, env={**os.environ, "PYTHONUNBUFFERED": "1"})


def test_uncertainty_loops_and_tolerances(tmp_path):
    out = tmp_path / "out"
    r = _cli("align", str(SAMPLE), "-o", str(out), "-q", "--workers", "1")
    assert r.returncode == 0, r.stderr
    poses = json.loads((out / "poses.json").read_text())["scans"]
    unc = {p["name"]: p["uncertainty"] for p in poses}
    ref = [n for n, u in unc.items() if u["reference"]]
    assert len(ref) == 1 and unc[ref[0]]["position_sigma"] == 0.0
    others = [u for n, u in unc.items() if n != ref[0]]
    # Kinect captures of a room, registered to millimetres: sigmas well below a centimetre and a degree
    assert all(0 < u["position_sigma"] < 0.01 and 0 < u["rotation_sigma_deg"] < 1.0 for u in others)
    assert all(u["position_95"] == pytest.approx(2.7955 * u["position_sigma"], rel=1e-3) for u in others)
    quality = json.loads((out / "summary.json").read_text())["quality"]
    assert quality["checked"] and quality["passed"] is None  # no tolerance set
    assert quality["loops"]["count"] == 6  # 10 edges on 5 scans
    r = _cli("edges", str(out), "--loops")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("6 loops in a cycle basis") and " -> " in r.stdout
    html = (out / "report.html").read_text()
    assert 'id="uncertainty"' in html and 'id="loops"' in html
    worst = max(u["position_sigma"] for u in others)
    # a tolerance the sample meets, then one it does not (the pairs come from the cache)
    good = tmp_path / "good.yaml"
    good.write_text(f"tolerances:\n  max_position_sigma: {10 * worst}\n  max_loop_rotation_deg: 5.0\n")
    r = _cli("align", str(SAMPLE), "-o", str(out), "-q", "--workers", "1", "--config", str(good))
    assert r.returncode == 0, r.stderr
    assert "tolerances: PASS" in r.stdout
    bad = tmp_path / "bad.yaml"
    bad.write_text(f"tolerances:\n  max_position_sigma: {worst / 2}\n")
    r = _cli("align", str(SAMPLE), "-o", str(out), "-q", "--workers", "1", "--config", str(bad))
    assert r.returncode == TOLERANCE_EXIT_CODE, r.stderr
    assert "FAIL" in r.stderr and "position sigma" in r.stderr
    quality = json.loads((out / "summary.json").read_text())["quality"]
    assert quality["passed"] is False and quality["failures"]
    assert "FAIL" in (out / "report.html").read_text()


def test_check_links_from_the_command_line(tmp_path):
    out = tmp_path / "out"
    r = _cli("align", str(SAMPLE), "-o", str(out), "-q", "--workers", "1", "--check-links", "0.3")
    # 7 edges left on 5 scans: a scan may hang on one of them (exit 3, unless the check links support it)
    assert r.returncode in (0, 3), r.stderr
    checks = json.loads((out / "summary.json").read_text())["quality"]["check_links"]
    assert len(checks["held_out"]) == 3  # 30 % of the 10 edges
    graph = json.loads((out / "graph.json").read_text())
    states = {(e["source"], e["target"]): e["state"] for e in graph["edges"]}
    assert sorted(k for k, v in states.items() if v == "check-link") == sorted(map(tuple, checks["held_out"]))
    r = _cli("edges", str(out), "--state", "check-link")
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("check-link") == 3
    assert 'id="check-links"' in (out / "report.html").read_text()
