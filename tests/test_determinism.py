"""The same scans and config give the same poses, to the last bit: two runs from scratch (no shared cache),
in two programs running at the same time, write the same poses and pair results."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from helpers import REPO, SAMPLE


def test_two_runs_from_scratch_write_identical_poses(tmp_path: Path) -> None:
    outs = [tmp_path / "a", tmp_path / "b"]
    procs = [subprocess.Popen([sys.executable, "-m", "engine.cli", "align", str(SAMPLE), "--out", str(o), "-q"],
                              cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for o in outs]
    for p in procs:
        out, _ = p.communicate(timeout=600)
        assert p.returncode == 0, out
    a, b = (json.loads((o / "poses.json").read_text()) for o in outs)
    assert a["complete"] and len(a["scans"]) == 5
    assert a["scans"] == b["scans"]  # bit for bit (JSON floats round-trip), not close
    ga, gb = (json.loads((o / "graph.json").read_text()) for o in outs)
    assert [e["target_from_source"] for e in ga["edges"]] == [e["target_from_source"] for e in gb["edges"]]


def test_open3d_thread_limit(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from engine.core.o3dutil import ENV, open3d, threads

    monkeypatch.delenv(ENV, raising=False)
    assert threads() == 1 and open3d().utility.get_max_threads() == 1
    monkeypatch.setenv(ENV, "0")
    assert threads() == 0 and open3d().utility.get_max_threads() >= 1  # open3d's own default
    monkeypatch.setenv(ENV, "many")
    assert threads() == 1
    monkeypatch.delenv(ENV)
    assert open3d().utility.get_max_threads() == 1
