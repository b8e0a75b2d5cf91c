"""Flagged joins reach the user: stderr, summary.json, the report and the exit code of ``wednesday align``."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from helpers import REPO, SAMPLE

from engine.app.joins import FLAGGED_EXIT_CODE

pytestmark = pytest.mark.slow


def _align(out, *args):
    return subprocess.run([sys.executable, "-m", "engine.cli", "align", str(SAMPLE), "-o", str(out), "-q",
                           "--workers", "1", *args], capture_output=True, text=True, timeout=900, cwd=REPO,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"})


def test_flagged_joins_are_reported_and_set_the_exit_code(tmp_path):
    out = tmp_path / "out"
    r = _align(out)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["joins"]["checked"] is True
    # the five captures form one well-connected group: nothing to flag
    assert r.returncode == 0, r.stderr
    assert summary["joins"]["flagged"] == []
    # a demanding check on a sparse graph: 60 % of the edges held out as check links leave a spanning tree,
    # each of its edges a bridge, and every bridge must be confirmed by ten other pairs across it (there are
    # at most six)
    cfg = tmp_path / "strict.yaml"
    cfg.write_text("check_links: 0.6\njoins:\n  min_support: 10\n")
    r = _align(out, "--config", str(cfg))  # the pairs come from the folder's cache
    assert r.returncode == FLAGGED_EXIT_CODE, r.stderr
    assert "not supported by independent evidence" in r.stderr and "unverified" in r.stderr
    summary = json.loads((out / "summary.json").read_text())
    flagged = summary["joins"]["flagged"]
    assert len(flagged) == 4 and all(j["verdict"] == "unverified" and len(j["edges"]) == 1 for j in flagged)
    assert all(j["pairs_checked"] <= 6 for j in flagged) and "a lone bridge" in flagged[0]["text"]
    assert (out / "poses.json").is_file()  # the alignment is written all the same
    html = (out / "report.html").read_text()
    assert "UNVERIFIED" in html and flagged[0]["group"][0] in html
