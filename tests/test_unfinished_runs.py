"""A run that did not finish (a failed stage, a cancel) never passes for an alignment: its poses.json says
so, export and georef refuse it, and it never overwrites the finished alignment a results folder held."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from engine.app.outputs import alignment_unfinished, write_results
from engine.app.pipeline import Pipeline
from engine.core.config import PipelineConfig
from engine.core.errors import DisconnectedGraphError, ExportError
from engine.export import ExportRequest, check_finished, export_results
from engine.io import read_folder
from engine.synthetic import make_dataset, save_dataset

ROOT = Path(__file__).resolve().parents[1]


def _cfg() -> PipelineConfig:
    cfg = PipelineConfig()
    cfg.pairwise.workers = 1
    return cfg


@pytest.fixture(scope="module")
def folders(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Three overlapping synthetic scans, and the same with a fourth scan far from the others (no overlap)."""
    base = tmp_path_factory.mktemp("scans")
    ok = base / "ok"
    save_dataset(make_dataset(kind="room", n_scans=3, seed=4, points_per_scan=4000, overlap="random",
                              overlap_range=(0.5, 0.9)), ok)
    grown = base / "grown"
    grown.mkdir()
    for f in ok.iterdir():
        (grown / f.name).write_bytes(f.read_bytes())
    rng = np.random.default_rng(0)
    far = rng.normal(size=(3000, 3)) * 0.3 + np.array([80.0, 0.0, 0.0])
    (grown / "far.xyz").write_text("\n".join(" ".join(f"{v:.6f}" for v in p) for p in far) + "\n")
    return ok, grown


def test_a_failed_run_is_marked_and_not_exported(folders: tuple[Path, Path], tmp_path: Path) -> None:
    _, grown = folders
    pipe = Pipeline(read_folder(grown).scans, _cfg(), work_dir=tmp_path / "work")
    with pytest.raises(DisconnectedGraphError):
        pipe.run()
    assert pipe.unfinished() == "spanning_tree failed"
    out = tmp_path / "out"
    paths = write_results(pipe, out)
    doc = json.loads(paths["poses"].read_text())
    assert doc["complete"] is False and doc["unfinished"] == "spanning_tree failed"
    assert json.loads(paths["summary"].read_text())["complete"] is False
    assert alignment_unfinished(out) == "spanning_tree failed"
    with pytest.raises(ExportError, match="did not finish .spanning_tree failed."):
        export_results(out, grown, ExportRequest(formats=["ply"], out_dir=tmp_path / "x"))
    with pytest.raises(ExportError, match="did not finish"):  # what the CLI's and the GUI's exports check
        check_finished(pipe, tmp_path / "y")
    assert not (tmp_path / "x").exists()
    # pending: nothing ran yet
    fresh = Pipeline(read_folder(grown).scans, _cfg(), work_dir=tmp_path / "work")
    assert fresh.unfinished() == "pairwise pending"


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "engine.cli", *args], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"}, cwd=ROOT)


def test_a_failed_rerun_keeps_the_finished_alignment(folders: tuple[Path, Path], tmp_path: Path) -> None:
    ok, grown = folders
    out = tmp_path / "out"
    r = _cli("align", str(ok), "-o", str(out), "-q", "--workers", "1")
    assert r.returncode == 0, r.stderr
    good = json.loads((out / "poses.json").read_text())
    assert good["complete"] is True
    r = _cli("align", str(grown), "-o", str(out), "-q", "--workers", "1")  # a scan that connects to nothing
    assert r.returncode == 1 and "kept in" in r.stderr
    kept = json.loads((out / "previous" / "poses.json").read_text())
    assert kept == good  # the finished alignment, unchanged
    assert (out / "previous" / "graph.json").is_file() and (out / "previous" / "report.html").is_file()
    assert json.loads((out / "poses.json").read_text())["complete"] is False
    r = _cli("export", str(out), "--scans", str(grown), "-f", "ply", "-o", str(tmp_path / "x"), "-q")
    assert r.returncode == 1 and "did not finish" in r.stderr and not (tmp_path / "x" / "merged.ply").exists()
    # the kept alignment is a results folder of its own
    r = _cli("export", str(out / "previous"), "--scans", str(ok), "-f", "ply", "-o", str(tmp_path / "y"), "-q")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "y" / "merged.ply").is_file()
    # a second failure keeps the same finished alignment (the unfinished one is not kept over it)
    r = _cli("align", str(grown), "-o", str(out), "-q", "--workers", "1")
    assert r.returncode == 1
    assert json.loads((out / "previous" / "poses.json").read_text()) == good


def test_the_gui_session_refuses_to_export_an_unfinished_run(folders: tuple[Path, Path], tmp_path: Path) -> None:
    from engine.app.session import ExportOptions, Session

    _, grown = folders
    s = Session(_cfg(), cache_dir=lambda _f: tmp_path / "work")
    try:
        s.open_folder(grown)
        assert not s.run_all().ok
        out = s.export(ExportOptions(out_dir=tmp_path / "x", formats=("ply",)))
        assert isinstance(out.error, ExportError) and "did not finish" in str(out.error)
        assert not (tmp_path / "x" / "merged.ply").exists() and not (tmp_path / "x" / "poses.csv").exists()
        # the analysis files alone (what the run found) are written, and say it did not finish
        out = s.export(ExportOptions(out_dir=tmp_path / "d", formats=(), pose_tables=False))
        assert out.error is None and alignment_unfinished(tmp_path / "d") == "spanning_tree failed"
    finally:
        s.close()


def test_ctrl_c_leaves_the_stage_pending_says_so_and_writes_no_report(folders: tuple[Path, Path], tmp_path: Path,
                                                                     caplog: pytest.LogCaptureFixture) -> None:
    """Ctrl-C (KeyboardInterrupt) in a stage is a cancel: the stage goes back to pending (it stayed
    "running" in summary.json), the log says so, and `align` writes the results but not the report, which
    took seconds after the user asked to stop."""
    from engine.cli.main import _export_and_report
    from engine.core.progress import NullProgress

    class CtrlC(NullProgress):
        def advance(self, n: int = 1) -> None:
            raise KeyboardInterrupt

    ok, _ = folders
    pipe = Pipeline(read_folder(ok).scans, _cfg(), work_dir=tmp_path / "work")
    with caplog.at_level("WARNING"), pytest.raises(KeyboardInterrupt):
        pipe.run(CtrlC())
    assert pipe.status["pairwise"].value == "pending"
    assert any("cancelled" in r.getMessage() for r in caplog.records)
    out = tmp_path / "out"
    write_results(pipe, out)
    assert json.loads((out / "summary.json").read_text())["unfinished"] == "pairwise pending"
    assert _export_and_report(pipe, out, 130, [], False, True) == 130
    assert not list(out.glob("report.*"))
