"""Mistakes a user makes on the command line get a clear message and an exit code, never a traceback, and
what a run could not use is recorded with the results."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from engine.io import read_folder
from engine.synthetic import make_dataset, save_dataset

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "engine.cli", *args], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"}, cwd=ROOT)


@pytest.fixture(scope="module")
def scans(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("u") / "scans"
    save_dataset(make_dataset(kind="room", n_scans=3, seed=4, points_per_scan=4000, overlap="random",
                              overlap_range=(0.5, 0.9)), folder)
    return folder


def _poses(path: Path, names: list[str]) -> Path:
    eye = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]
    path.write_text(json.dumps({"world_from_scan": {n: eye for n in names}}))
    return path


def test_eval_refuses_bad_thresholds_and_unrelated_files(tmp_path: Path) -> None:
    a = _poses(tmp_path / "a.json", ["s1", "s2", "s3"])
    b = _poses(tmp_path / "b.json", ["t1", "t2"])
    for args, said in ((["--trans", "abc"], "translation threshold 'abc' is not a number"),
                       (["--rot", "-5"], "rotation threshold -5 must be a positive"),
                       (["--trans", "0"], "must be a positive number")):
        r = _cli("eval", str(a), "--gt", str(a), *args)
        assert r.returncode == 1 and said in r.stderr and "Traceback" not in r.stderr, r.stderr
    r = _cli("eval", str(a), "--gt", str(b))  # no scan in common: no pair, not a perfect score
    assert r.returncode == 1 and "share 0 scan name" in r.stderr and "Traceback" not in r.stderr
    assert "invalid configuration" not in r.stderr
    assert not (tmp_path / "eval.json").exists()


def test_align_refuses_results_folders_it_cannot_use(scans: Path, tmp_path: Path) -> None:
    afile = tmp_path / "afile"
    afile.write_text("x")
    r = _cli("align", str(scans), "-o", str(afile), "-q")
    assert r.returncode == 2 and "is a file, not a folder" in r.stderr and "Traceback" not in r.stderr
    r = _cli("align", str(scans), "-o", str(scans), "-q")
    assert r.returncode == 1 and "the results folder is the scan folder" in r.stderr
    r = _cli("align", str(tmp_path / "nope"), "-o", str(tmp_path / "out"), "-q")
    assert r.returncode == 1 and "no such folder" in r.stderr and "re-export" not in r.stderr
    r = _cli("edges", str(tmp_path / "x.wedproj"), "-n", "-1")
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_a_results_folder_inside_the_scan_folder_is_not_read_as_scans(scans: Path, tmp_path: Path) -> None:
    import shutil

    folder = tmp_path / "site"
    shutil.copytree(scans, folder)
    out = folder / "results"
    out.mkdir()
    shutil.copy(folder / "scan_000.ply", out / "merged.ply")  # what an export left there
    names = read_folder(folder, recursive=True, exclude=[out]).names
    assert names == sorted(p.name for p in scans.iterdir() if p.suffix == ".ply")
    assert "results/merged.ply" in read_folder(folder, recursive=True).names


def test_unreadable_files_are_recorded_with_the_results(scans: Path, tmp_path: Path) -> None:
    import shutil

    folder = tmp_path / "scans"
    shutil.copytree(scans, folder)
    data = (folder / "scan_002.ply").read_bytes()
    (folder / "broken.ply").write_bytes(data[: len(data) // 3])  # truncated
    out = tmp_path / "out"
    r = _cli("align", str(folder), "-o", str(out), "-q", "--workers", "1")
    assert r.returncode == 0, r.stderr
    said = "".join((r.stdout + r.stderr).split())  # the console log wraps long lines
    assert "broken.ply" in said and "continuingwithoutit" in said  # said while it runs
    unread = json.loads((out / "summary.json").read_text())["unread_files"]
    assert [Path(u["file"]).name for u in unread] == ["broken.ply"] and "truncated" in unread[0]["reason"]
    html = (out / "report.html").read_text()
    assert "files not read" in html and "broken.ply" in html


def test_a_scan_changed_since_the_alignment_is_caught_by_export_and_report(scans: Path, tmp_path: Path) -> None:
    import shutil

    import numpy as np

    from engine.io.ply import write_ply

    folder = tmp_path / "scans"
    shutil.copytree(scans, folder)
    out = tmp_path / "out"
    r = _cli("align", str(folder), "-o", str(out), "-q", "--workers", "1")
    assert r.returncode == 0, r.stderr
    assert all(s.get("fingerprint") for s in json.loads((out / "graph.json").read_text())["scans"])
    # the same number of points, one of them moved by a centimetre: only the content tells
    s = read_folder(folder).scans[1]
    pts = s.points.copy()
    pts[0] += np.array([0.01, 0.0, 0.0])
    write_ply(folder / s.name, pts, colors=s.colors)
    r = _cli("export", str(out), "--scans", str(folder), "-f", "ply", "-o", str(tmp_path / "x"), "-q")
    assert r.returncode == 1 and "changed since it was aligned" in r.stderr and s.name in r.stderr
    assert not (tmp_path / "x" / "merged.ply").exists()
    r = _cli("report", str(out), "--scans", str(folder), "--no-pdf")
    assert r.returncode == 1 and "changed since the alignment" in r.stderr and s.name in r.stderr


def test_report_of_a_project_and_align_refusing_an_existing_project_first(scans: Path, tmp_path: Path) -> None:
    project = tmp_path / "p.wedproj"
    r = _cli("align", str(scans), "-o", str(tmp_path / "out"), "-p", str(project), "-q", "--workers", "1")
    assert r.returncode == 0, r.stderr
    r = _cli("report", str(project), "--no-pdf")
    assert r.returncode == 0, r.stderr
    html = (tmp_path / "p_results" / "report.html").read_text()
    assert "Registration report" in html and "scan_000.ply" in html
    r = _cli("report", str(tmp_path / "out"), "--no-pdf")  # a results folder needs its scans
    assert r.returncode == 1 and "--scans FOLDER is needed" in r.stderr
    # an existing project is refused before any scan is read
    r = _cli("align", str(tmp_path / "nope"), "-o", str(tmp_path / "out2"), "-p", str(project), "-q")
    assert r.returncode == 1 and "already exists" in r.stderr and "nope" not in r.stderr


def test_copies_of_a_scan_are_pointed_out(scans: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    import shutil

    from engine.app.pipeline import Pipeline

    folder = tmp_path / "scans"
    shutil.copytree(scans, folder)
    shutil.copy(folder / "scan_001.ply", folder / "scan_001 copy.ply")
    with caplog.at_level("WARNING"):
        pipe = Pipeline(read_folder(folder).scans, work_dir=tmp_path / "w")
    assert "scan_001 copy.ply and scan_001.ply have the same number of points" in caplog.text
    assert len(pipe.notices) == 1 and "copies of one scan?" in pipe.notices[0]
    caplog.clear()
    with caplog.at_level("WARNING"):
        pipe = Pipeline(read_folder(scans).scans, work_dir=tmp_path / "w2")
    assert "same number of points" not in caplog.text and pipe.notices == []


def test_points_with_nan_coordinates_are_pointed_out(scans: Path, tmp_path: Path) -> None:
    from engine.app.outputs import write_results
    from engine.app.pipeline import Pipeline
    from engine.io import read_scan_file
    from engine.io.ply import write_ply

    folder = tmp_path / "scans"
    folder.mkdir()
    for p in sorted(scans.glob("*.ply")):
        pts = read_scan_file(p)[0].points.copy()
        if p.name == "scan_002.ply":
            pts[:100] = np.nan
        write_ply(folder / p.name, pts)
    pipe = Pipeline(read_folder(folder).scans, work_dir=tmp_path / "w")
    assert len(pipe.notices) == 1 and pipe.notices[0].startswith("scan_002.ply: 100 of ")
    assert "NaN or infinite coordinates" in pipe.notices[0]
    write_results(pipe, tmp_path / "out")
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["notices"] == pipe.notices


def test_align_with_units_writes_them_and_refuses_unknown_ones(scans: Path, tmp_path: Path) -> None:
    r = _cli("align", str(scans), "-o", str(tmp_path / "bad"), "-q", "--units", "furlong")
    assert r.returncode == 1 and "units" in r.stderr and "'mm'" in r.stderr and "Traceback" not in r.stderr
    r = _cli("align", str(scans), "-o", str(tmp_path / "mm"), "-q", "--units", "mm")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "mm" / "poses.json").read_text())["units"] == "mm"
    assert "units: mm" in (tmp_path / "mm" / "config.yaml").read_text()


def test_help_texts_show_flags_as_flags_and_name_the_commands() -> None:
    r = _cli("align", "--help")
    assert r.returncode == 0 and "SCAN_FOLDER" in r.stdout
    flags = [ln for ln in r.stdout.splitlines() if "--largest-component" in ln or "--per-scan" in ln]
    assert len(flags) == 2 and not any("<bool>" in ln for ln in flags), flags
    for command in (["align"], ["edit", "disable"], []):
        r = _cli(*command, "--help")
        helps = [ln for ln in r.stdout.splitlines() if "--help " in ln and "Show this message" in ln]
        assert r.returncode == 0 and len(helps) == 1 and "<bool>" not in helps[0], (command, helps)
    for model in ("odin", "diffusion"):
        r = _cli("train", model, "--help")
        assert r.returncode == 0 and r.stdout.startswith(f"usage: wednesday train {model} "), r.stdout[:200]


def test_align_into_a_folder_it_cannot_write_says_so_and_changes_nothing(scans: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "stages").write_text("mine")
    r = _cli("align", str(scans), "-o", str(out), "-q", "--workers", "1")
    assert r.returncode == 1 and "Traceback" not in r.stderr and str(out / "stages") in r.stderr, r.stderr
    assert "hint:" in r.stderr
    assert (out / "stages").read_text() == "mine" and not (out / "poses.json").exists()


def test_eval_warns_about_a_run_that_did_not_finish(scans: Path, tmp_path: Path) -> None:
    names = sorted(p.name for p in scans.iterdir() if p.suffix == ".ply")
    gt = _poses(tmp_path / "gt.json", names)
    doc = json.loads(gt.read_text())
    doc.update({"complete": False, "unfinished": "pairwise pending"})
    est = tmp_path / "est" / "poses.json"
    est.parent.mkdir()
    est.write_text(json.dumps(doc))
    r = _cli("eval", str(est), "--gt", str(gt))
    assert r.returncode == 0 and "did not finish" in r.stderr and "pairwise pending" in r.stderr, r.stderr

def test_files_that_say_different_units_are_noticed(scans: Path, tmp_path: Path) -> None:
    """A folder mixing a PLY exported in ft (its header says so) with files that say nothing gets a notice;
    with the units set in the config, none."""
    from engine.app.pipeline import Pipeline
    from engine.io import read_folder, read_scan_file

    folder = tmp_path / "mixed"
    folder.mkdir()
    for p in sorted(scans.glob("*.ply")):
        (folder / p.name).write_bytes(p.read_bytes())
    first = sorted(folder.glob("*.ply"))[0]
    text = first.read_bytes().replace(b"end_header", b"comment units: ft\nend_header", 1)
    first.write_bytes(text)
    assert read_scan_file(first)[0].metadata["units"] == "ft"
    pipe = Pipeline(read_folder(folder).scans, work_dir=tmp_path / "w")
    assert any("different units" in n and "ft" in n for n in pipe.notices), pipe.notices
    from engine.core.config import PipelineConfig

    pipe = Pipeline(read_folder(folder).scans, PipelineConfig(units="ft"), work_dir=tmp_path / "w2")
    assert not any("different units" in n for n in pipe.notices)
