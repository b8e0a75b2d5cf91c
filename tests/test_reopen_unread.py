"""A project reopens without reading its scans: each scan's description and the resolution survey are in the
project, the working copies and previews in the work folder. What is not there is read from the files when it
is needed, and the results are the same as when every scan is read."""

from __future__ import annotations

import json
import shutil
import sqlite3
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import engine.io as io_mod
from engine.app.project import Project
from engine.app.session import ExportOptions, Session
from engine.core.config import PipelineConfig
from engine.core.errors import ScanReadError


def _config() -> PipelineConfig:
    cfg = PipelineConfig.model_validate({})
    cfg.pairwise.workers = 1
    cfg.skip = ["diffusion_refinement"]
    return cfg


@pytest.fixture()
def reads(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The scans read from their files from now on (every reader goes through ``engine.io.iter_scan_file``)."""
    real = io_mod.iter_scan_file
    seen: list[str] = []

    def counted(path, *a, **k) -> Iterator:  # noqa: ANN001, ANN002, ANN003
        for s in real(path, *a, **k):
            seen.append(s.name)
            yield s

    monkeypatch.setattr(io_mod, "iter_scan_file", counted)
    return seen


def _make_project(folder: Path, tmp_path: Path) -> tuple[Path, Path, dict[str, np.ndarray]]:
    """A project of the scans of ``folder`` with every stage run: (project, work folder, poses)."""
    work = tmp_path / "work"
    s = Session(_config(), cache_dir=lambda _f: work)
    s.open_folder(folder)
    assert s.run_all().ok
    project = tmp_path / "p.wedproj"
    s.new_project(project)
    poses = s.poses()
    s.close()
    return project, work, poses


@pytest.fixture()
def made(scan_folder: Path, tmp_path: Path) -> tuple[Path, Path, dict[str, np.ndarray]]:
    """A project of the four scans with every stage run: (project, work folder, poses)."""
    return _make_project(scan_folder, tmp_path)


def _meta(project: Path, key: str) -> str | None:
    with sqlite3.connect(project) as c:
        row = c.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
    return None if row is None else row[0]


def _meta_json(project: Path, key: str) -> Any:
    text = _meta(project, key)
    assert text is not None, f"the project keeps no {key}"
    return json.loads(text)


def _set_meta(project: Path, key: str, value: str | None) -> None:
    with sqlite3.connect(project) as c:
        if value is None:
            c.execute("DELETE FROM meta WHERE key = ?", (key,))
        else:
            c.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, value))


def _as_an_earlier_version(project: Path) -> None:
    """The project as written before projects kept their scans' descriptions."""
    _set_meta(project, "scan_descriptions", None)
    _set_meta(project, "resolution_survey", None)


def test_a_project_reopens_and_lists_its_edges_without_reading_a_scan(
    made: tuple[Path, Path, dict[str, np.ndarray]], reads: list[str]
) -> None:
    project, work, poses = made
    s = Session(_config(), cache_dir=lambda _f: work, preload_display=False)
    s.open_project(project, read_only=True)
    try:
        assert reads == []  # known from the project; working copies from the work folder
        assert len(s.edge_rows()) > 0 and s.global_numbers().connected
        for n, T in poses.items():
            np.testing.assert_allclose(s.poses()[n], T, rtol=0, atol=1e-12)
        assert s.voxel is not None and not s.pipeline.scans
        rows = {r.name: r for r in s.scan_rows()}
        assert all(r.has_colors for r in rows.values())  # the synthetic scans have colours: known unread
        name = s.scan_names[1]
        s.display_cloud(name, 500)
        assert reads == []  # its preview, from the work folder
        # without the previews: a scan is read the first time it is shown, only that one, and its preview kept
        for f in (work / "cache" / "previews").glob("*.npz"):
            f.unlink()
        other = s.scan_names[2]
        s.display_cloud(other, 500)
        assert reads == [other] and len(list((work / "cache" / "previews").glob("*.npz"))) == 1
    finally:
        s.close()


def test_a_viewer_session_shows_every_scan_from_the_previews_as_if_it_had_read_them(
    made: tuple[Path, Path, dict[str, np.ndarray]], scan_folder: Path, tmp_path: Path, reads: list[str]
) -> None:
    project, work, _poses = made
    assert len(list((work / "cache" / "previews").glob("*.npz"))) == 4  # written with the project
    fresh = Session(_config(), cache_dir=tmp_path / "other")
    fresh.open_folder(scan_folder)  # every scan read, held in memory
    want = {n: fresh.display_cloud(n, 3000) for n in fresh.scan_names}
    fresh.close()
    reads.clear()
    s = Session(_config(), cache_dir=lambda _f: work)  # preload_display: the GUI's way
    s.open_project(project, read_only=True)
    try:
        assert reads == [] and set(s.pipeline.previews) == set(s.scan_names)
        for n, c in want.items():
            got = s.display_cloud(n, 3000)
            np.testing.assert_array_equal(got.points, c.points)
            np.testing.assert_array_equal(got.colors, c.colors)
            assert got.total_points == c.total_points
    finally:
        s.close()


def test_what_the_work_folder_lacks_is_read_and_results_stay_the_same(
    made: tuple[Path, Path, dict[str, np.ndarray]], tmp_path: Path, reads: list[str],
    caplog: pytest.LogCaptureFixture,
) -> None:
    project, work, poses = made
    previews = sorted((work / "cache" / "previews").glob("*.npz"))
    previews[0].write_bytes(b"damaged")
    for f in (work / "cache" / "prepared").glob("*.npz"):
        f.unlink()  # every working copy made again from the files
    s = Session(_config(), cache_dir=lambda _f: work)
    with caplog.at_level("WARNING"):
        s.open_project(project)
    try:
        assert "preview file" in caplog.text
        # every scan read once for its working copy (restoring the pairwise stage needs them), and the one
        # whose preview was damaged once more, for display
        assert sorted(set(reads)) == sorted(s.scan_names) and len(reads) == len(s.scan_names) + 1
        assert len(list((work / "cache" / "prepared").glob("*.npz"))) == len(s.scan_names)
        reads.clear()
        assert s.run_from("pairwise").ok  # the pairs from the project, the working copies as made
        assert reads == []
        for n, T in poses.items():
            np.testing.assert_allclose(s.poses()[n], T, rtol=0, atol=1e-9)
        reads.clear()
        out = tmp_path / "export"
        done = s.export(ExportOptions(out_dir=out, formats=("ply",), merged=True, pose_tables=False,
                                      analysis_files=False))
        assert done.ok, done.error
        assert sorted(reads) == sorted(s.scan_names)  # the full scans, read for the export
    finally:
        s.close()


def test_a_project_without_descriptions_reads_its_scans_once_and_keeps_them(
    made: tuple[Path, Path, dict[str, np.ndarray]], reads: list[str]
) -> None:
    project, work, poses = made
    _as_an_earlier_version(project)
    s = Session(_config(), cache_dir=lambda _f: work, preload_display=False)
    s.open_project(project)
    s.close()
    assert sorted(reads) == sorted(poses)
    assert _meta(project, "scan_descriptions") is not None and _meta(project, "resolution_survey") is not None
    reads.clear()
    s = Session(_config(), cache_dir=lambda _f: work, preload_display=False)
    s.open_project(project)
    try:
        assert reads == []
        for n, T in poses.items():
            np.testing.assert_allclose(s.poses()[n], T, rtol=0, atol=1e-12)
    finally:
        s.close()


def test_a_read_only_open_of_a_project_without_descriptions_reads_its_scans_once(
    made: tuple[Path, Path, dict[str, np.ndarray]], reads: list[str]
) -> None:
    """A read-only snapshot cannot upgrade the project: the work folder keeps the descriptions instead."""
    project, work, poses = made
    _as_an_earlier_version(project)
    for k in range(2):
        reads.clear()
        s = Session(_config(), cache_dir=lambda _f: work, preload_display=False)
        s.open_project(project, read_only=True)
        try:
            assert sorted(reads) == (sorted(poses) if k == 0 else [])
            for n, T in poses.items():
                np.testing.assert_allclose(s.poses()[n], T, rtol=0, atol=1e-12)
            assert len(s.edge_rows()) > 0
        finally:
            s.close()
    assert _meta(project, "scan_descriptions") is None  # nothing written into the project
    kept = list((work / "cache" / "descriptions").glob("*.json"))
    assert len(kept) == 1
    # kept descriptions that no longer fit a scan are not used: that scan's project is read again
    doc = json.loads(kept[0].read_text())
    first = next(iter(doc["scan_descriptions"]))
    doc["scan_descriptions"][first]["fingerprint"] = "0" * 16
    kept[0].write_text(json.dumps(doc))
    reads.clear()
    s = Session(_config(), cache_dir=lambda _f: work, preload_display=False)
    s.open_project(project, read_only=True)
    s.close()
    assert sorted(reads) == sorted(poses)
    kept[0].write_text("{ not json")  # damaged: not used, and made again
    reads.clear()
    s = Session(_config(), cache_dir=lambda _f: work, preload_display=False)
    s.open_project(project, read_only=True)
    s.close()
    assert sorted(reads) == sorted(poses)
    assert json.loads(kept[0].read_text())["scan_descriptions"].keys() == doc["scan_descriptions"].keys()


def test_damaged_or_stale_descriptions_are_not_trusted(
    made: tuple[Path, Path, dict[str, np.ndarray]], reads: list[str], caplog: pytest.LogCaptureFixture
) -> None:
    project, work, poses = made
    descriptions = _meta_json(project, "scan_descriptions")
    name = sorted(descriptions)[0]
    stale = {**descriptions, name: {**descriptions[name], "fingerprint": "0" * 32}}
    _set_meta(project, "scan_descriptions", json.dumps(stale))
    s = Session(_config(), cache_dir=lambda _f: work, preload_display=False)
    s.open_project(project, read_only=True)
    s.close()
    assert sorted(reads) == sorted(poses)  # a description that does not fit its record: every scan read
    reads.clear()
    # what that read-only open kept in the work folder would be used next (it fits): the project's own here
    shutil.rmtree(work / "cache" / "descriptions")
    broken = {**descriptions, name: {"fingerprint": descriptions[name]["fingerprint"]}}
    _set_meta(project, "scan_descriptions", json.dumps(broken))
    _set_meta(project, "resolution_survey", "{not json")
    s = Session(_config(), cache_dir=lambda _f: work, preload_display=False)
    with caplog.at_level("WARNING"):
        s.open_project(project, read_only=True)
    try:
        assert "description unreadable" in caplog.text
        assert sorted(reads) == sorted(poses)
        for n, T in poses.items():
            np.testing.assert_allclose(s.poses()[n], T, rtol=0, atol=1e-12)
    finally:
        s.close()


def test_a_scan_changed_behind_the_project_is_still_caught(
    made: tuple[Path, Path, dict[str, np.ndarray]], scan_folder: Path
) -> None:
    project, work, _poses = made
    with Project.open(project) as p:
        rec = p.scans()[0]
    # same size, same time: only the points are different (the project's quick check cannot see it)
    data = bytearray(rec.path.read_bytes())
    backup = bytes(data)
    st = rec.path.stat()
    data[-20] ^= 0xFF
    try:
        rec.path.write_bytes(bytes(data))
        import os

        os.utime(rec.path, ns=(st.st_atime_ns, st.st_mtime_ns))
        for f in (work / "cache" / "previews").glob("*.npz"):
            f.unlink()
        s = Session(_config(), cache_dir=lambda _f: work, preload_display=False)
        s.open_project(project, read_only=True)
        try:
            with pytest.raises(ScanReadError, match="changed since"):
                s.pipeline.display_scan(rec.name)
            cloud = s.display_cloud(rec.name, 100)  # the display shows the working copy instead
            assert cloud.colors is None and len(cloud.points) == 100
        finally:
            s.close()
    finally:
        rec.path.write_bytes(backup)
        os.utime(rec.path, ns=(st.st_atime_ns, st.st_mtime_ns))


def test_what_is_shown_does_not_depend_on_the_scans_held(tmp_path: Path, reads: list[str]) -> None:
    """Scans larger than a preview: the display is drawn from the preview whether the scan is held in full,
    released, or reopened from a project (before, a held scan was subsampled from its full points)."""
    from engine.io.scan_source import PREVIEW_POINTS
    from engine.synthetic import write_ply

    folder = tmp_path / "big"
    folder.mkdir()
    rng = np.random.default_rng(0)
    n = PREVIEW_POINTS + 50_000
    for i in range(2):
        pts = rng.normal(size=(n, 3)) * (3.0, 2.0, 1.0)
        write_ply(folder / f"s{i}.ply", pts, None, rng.integers(0, 255, size=(n, 3), dtype=np.uint8))
    shown = {}
    for memory in (1 << 40, 0):
        s = Session(_config(), cache_dir=tmp_path / "c", scan_memory=memory)
        s.open_folder(folder)
        assert bool(s.pipeline.scans) == (memory > 0)
        shown[memory] = {(nm, k): s.display_cloud(nm, k) for nm in s.scan_names for k in (1000, PREVIEW_POINTS)}
        s.close()
        if memory:
            s.open_folder(folder)
            s.new_project(tmp_path / "big.wedproj")  # previews of the held scans written with the project
            s.close()
    reads.clear()
    s = Session(_config(), cache_dir=tmp_path / "c")
    s.open_project(tmp_path / "big.wedproj")
    assert reads == []  # the previews from the work folder: 2,000,000 of the 2,050,000 points of each scan
    shown["reopened"] = {(nm, k): s.display_cloud(nm, k) for nm in s.scan_names for k in (1000, PREVIEW_POINTS)}
    s.close()
    for other in (shown[0], shown["reopened"]):
        for a, b in zip(shown[1 << 40].values(), other.values(), strict=True):
            np.testing.assert_array_equal(a.points, b.points)
            np.testing.assert_array_equal(a.colors, b.colors)
            assert a.total_points == b.total_points == n


def test_the_project_finds_its_own_work_folder(
    made: tuple[Path, Path, dict[str, np.ndarray]], tmp_path: Path, reads: list[str]
) -> None:
    """A session whose own work folder for the scans is elsewhere (the GUI's for a project `align` made, or
    the other way round) uses the one recorded in the project while it exists, else its own."""
    project, work, poses = made
    with Project.open(project, read_only=True) as p:
        assert p.work_folder() == work.resolve()
    elsewhere = tmp_path / "elsewhere"
    s = Session(_config(), cache_dir=lambda _f: elsewhere)
    s.open_project(project)
    s.close()
    assert reads == [] and not elsewhere.exists()

    shutil.rmtree(work)  # gone: this session's own folder, where every scan is read and prepared again
    s = Session(_config(), cache_dir=lambda _f: elsewhere)
    s.open_project(project)
    try:
        # each scan read once: its preview is kept when it is read to be prepared
        assert sorted(reads) == sorted(poses) and (elsewhere / "cache" / "prepared").is_dir()
        assert len(list((elsewhere / "cache" / "previews").glob("*.npz"))) == len(poses)
        for n, T in poses.items():
            np.testing.assert_allclose(s.poses()[n], T, rtol=0, atol=1e-12)
    finally:
        s.close()
    with Project.open(project, read_only=True) as p:
        assert p.work_folder() == elsewhere.resolve()  # recorded from now on


def test_an_export_after_a_reopen_is_the_export_of_the_scans_read(
    made: tuple[Path, Path, dict[str, np.ndarray]], scan_folder: Path, tmp_path: Path
) -> None:
    """Bounds, offsets and attributes come from the descriptions: the merged file must be the one the session
    that read every scan writes."""
    from engine.io.ply import read_ply

    project, work, _poses = made

    def merged(s: Session, out: Path) -> Any:
        done = s.export(ExportOptions(out_dir=out, formats=("ply",), merged=True, pose_tables=False,
                                      analysis_files=False))
        assert done.ok, done.error
        (f,) = [f for f in done.paths if f.suffix == ".ply"]
        return read_ply(f, "m")[0]

    held = Session(_config(), cache_dir=lambda _f: tmp_path / "held")  # every scan read and held
    held.open_folder(scan_folder)
    assert held.run_all().ok
    a = merged(held, tmp_path / "a")
    held.close()
    reopened = Session(_config(), cache_dir=lambda _f: work, preload_display=False)
    reopened.open_project(project, read_only=True)
    try:
        assert not reopened.pipeline.scans
        b = merged(reopened, tmp_path / "b")
    finally:
        reopened.close()
    np.testing.assert_allclose(b.points, a.points, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(b.colors, a.colors)


def test_previews_are_named_by_their_attributes_and_odd_files_are_not_used(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    from engine.core.scan import Scan
    from engine.io.scan_source import PreviewStore, ScanHandle

    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3))
    grey = Scan("a.ply", tmp_path / "a.ply", pts, colors=np.full((500, 3), 200, np.uint8))
    dark = Scan("a.ply", tmp_path / "a.ply", pts, colors=np.full((500, 3), 10, np.uint8))
    hg, hd = ScanHandle.of(grey), ScanHandle.of(dark)
    assert hg.fingerprint == hd.fingerprint and hg.attributes != hd.attributes  # same points, other colours
    store = PreviewStore(tmp_path / "previews")
    store.put(hg, grey)
    assert store.get(hd) is None  # not the grey one
    got = store.get(hg)
    assert got is not None and int(got.colors[0, 0]) == 200
    np.testing.assert_array_equal(got.points.astype(np.float32), pts.astype(np.float32))
    path = store.path(hg)
    odd = {
        "a plain array": lambda f: np.save(f, pts),
        "a count that is not a number": lambda f: np.savez(f, points=pts.astype(np.float32), of=np.arange(3),
                                                           colors=grey.colors),
        "two columns": lambda f: np.savez(f, points=pts[:, :2].astype(np.float32), of=np.array(500),
                                          colors=grey.colors),
        "float colours": lambda f: np.savez(f, points=pts.astype(np.float32), of=np.array(500),
                                            colors=grey.colors / 255.0),
        "no colours": lambda f: np.savez(f, points=pts.astype(np.float32), of=np.array(500)),
        "NaN points": lambda f: np.savez(f, points=np.full((500, 3), np.nan, np.float32), of=np.array(500),
                                         colors=grey.colors),
    }
    for what, write in odd.items():
        with open(path, "wb") as f:
            write(f)
        caplog.clear()
        with caplog.at_level("WARNING"):
            assert store.get(hg) is None, what
        assert "unreadable" in caplog.text, what


def test_a_damaged_survey_is_made_again_and_one_from_other_code_is_not_trusted(
    made: tuple[Path, Path, dict[str, np.ndarray]], reads: list[str], caplog: pytest.LogCaptureFixture
) -> None:
    project, work, poses = made
    state = _meta_json(project, "resolution_survey")
    (key, chosen), = state["chosen"].items()
    # chosen by other code: chosen again, which needs the points of the median-sized scan only
    _set_meta(project, "resolution_survey", json.dumps({**state, "code": "other"}))
    s = Session(_config(), cache_dir=lambda _f: work, preload_display=False)
    s.open_project(project, read_only=True)
    try:
        assert len(reads) == 1 and s.pipeline.resolution.voxel == chosen["voxel"]
    finally:
        s.close()
    reads.clear()
    # a damaged memo (a resolution without its fields): the survey is made again from every scan, with a warning
    _set_meta(project, "resolution_survey", json.dumps({**state, "chosen": {key: {"voxel": 1.0}}}))
    s = Session(_config(), cache_dir=lambda _f: work, preload_display=False)
    with caplog.at_level("WARNING"):
        s.open_project(project, read_only=True)
    try:
        assert "resolution survey unreadable" in caplog.text
        assert sorted(set(reads)) == sorted(poses) and s.pipeline.resolution.voxel == chosen["voxel"]
        for n, T in poses.items():
            np.testing.assert_allclose(s.poses()[n], T, rtol=0, atol=1e-12)
    finally:
        s.close()


def test_a_scan_whose_file_is_gone_shows_nothing_and_is_not_read_again(
    made: tuple[Path, Path, dict[str, np.ndarray]], scan_folder: Path, tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture,
) -> None:

    from engine.io.scan_source import ScanHandle

    tries: list[str] = []
    real_load = ScanHandle.load

    def load(self: ScanHandle) -> Any:
        tries.append(self.name)
        return real_load(self)

    monkeypatch.setattr(ScanHandle, "load", load)

    project, work, _poses = made
    folder = tmp_path / "copy"
    shutil.copytree(scan_folder, folder)
    with Project.open(project) as p:
        assert p.relocate(folder) == []
    for f in (work / "cache" / "previews").glob("*.npz"):
        f.unlink()
    s = Session(_config(), cache_dir=lambda _f: work, preload_display=False)
    s.open_project(project, read_only=True)
    try:
        name = s.scan_names[0]
        (folder / name).unlink()  # gone while the project is open
        s.pipeline.working.pop(name)  # and no working copy to show instead
        with caplog.at_level("WARNING"):
            cloud = s.display_cloud(name, 100)
        assert len(cloud.points) == 0 and "showing nothing of it" in caplog.text
        s.display_cloud(name, 200)
        with pytest.raises(ScanReadError):
            s.pipeline.display_scan(name)
        assert tries == [name]  # tried once, not on every redraw
    finally:
        s.close()


def test_pipelines_sharing_a_work_folder_never_load_each_others_working_copies(
    scan_folder: Path, tmp_path: Path
) -> None:
    """Without the prepared-scan cache, a working copy's file for the workers is named by its content key
    (before, by its position: a second project in the same work folder overwrote the first one's)."""
    from engine.app.pipeline import Pipeline
    from engine.io import read_folder
    from engine.matching.cache import load_working_scan
    from engine.synthetic import make_dataset, save_dataset

    other = tmp_path / "other"
    save_dataset(make_dataset(kind="room", n_scans=4, seed=8, points_per_scan=3000), other)
    cfg = _config()
    cfg.pairwise.cache = False
    work = tmp_path / "shared"
    a = Pipeline(read_folder(scan_folder).scans, cfg, work_dir=work)
    b = Pipeline(read_folder(other).scans, cfg, work_dir=work)
    a.prepare()
    b.prepare()
    assert not (work / "cache" / "prepared").exists() or not any((work / "cache" / "prepared").iterdir())
    for p in (a, b):
        assert set(p.working_files) == set(p.info)
        for n, f in p.working_files.items():
            ws = load_working_scan(f)
            assert ws.name == n
            np.testing.assert_array_equal(ws.fine, p.working[n].fine)
    assert not set(a.working_files.values()) & set(b.working_files.values())


def test_the_command_line_uses_the_project_work_folder(
    made: tuple[Path, Path, dict[str, np.ndarray]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    reads: list[str],
) -> None:
    """`edges`, `export` and `resume` on a project the GUI made: its working copies come from the work folder
    the project records (before, `export` prepared every scan again in a temporary folder, and `edges` and
    `resume` in PROJECT_results)."""
    from helpers import logging_kept
    from typer.testing import CliRunner

    import engine.app.pipeline as pipeline_mod
    from engine.cli.main import app

    project, work, _poses = made
    prepared: list[str] = []
    real = pipeline_mod.prepare_scan

    def counted(scan, *a, **k):  # noqa: ANN001, ANN002, ANN003, ANN202
        prepared.append(scan.name)
        return real(scan, *a, **k)

    monkeypatch.setattr(pipeline_mod, "prepare_scan", counted)
    runner = CliRunner()
    for args in (["edges", project], ["resume", project, "-q", "--out", tmp_path / "res"],
                 ["export", project, "-f", "ply", "-o", tmp_path / "exp", "-q"]):
        with logging_kept():
            res = runner.invoke(app, [str(a) for a in args])
        assert res.exit_code == 0, res.output
        assert prepared == [], args
    assert not (tmp_path / "res" / "cache").exists()  # the results there, the caches where they were
    assert sorted(reads) == sorted(_poses)  # read once each: by the export, for their full points
    assert list((tmp_path / "exp").glob("*.ply"))


def test_an_edit_of_edges_writes_those_edges_and_the_scans_it_leaves_out(
    made: tuple[Path, Path, dict[str, np.ndarray]], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Not the whole graph table (0.23 s per edit on 10,000 edges), but the nodes' inclusion with the edges:
    before, disabling a single edge did not record the scan it left out."""
    project, work, _poses = made
    s = Session(_config(), cache_dir=lambda _f: work, preload_display=False)
    s.open_project(project)
    try:
        s.set_disconnected_policy("largest_component")
        lone = s.scan_names[3]
        keys = [r.key for r in s.edge_rows() if lone in r.key]
        assert len(keys) == 3

        def rewritten(*_a: Any, **_k: Any) -> None:
            pytest.fail("the whole graph table rewritten for an edit of edges")

        monkeypatch.setattr(Project, "save_graph", rewritten)
        s.set_edges_enabled(keys[1:], False)  # several at once
        s.set_edge_enabled(keys[0], False)  # the last one alone: it leaves the scan out
        assert not s.pipeline.graph.nodes[lone].included
    finally:
        s.close()
    with Project.open(project, read_only=True) as p:
        nodes, edges = p.graph_state()
    assert nodes[lone][1] is False
    assert all(edges[k]["enabled"] is False and edges[k]["user_set"] for k in keys)
    assert sum(e["enabled"] for e in edges.values()) == len(edges) - 3


def test_a_missing_scan_file_does_not_lock_the_project(scan_folder: Path, tmp_path: Path) -> None:
    """One scan file gone (not the whole folder moved): the project still lists, edits and exports the
    other scans; what needs the missing scan's points says which scan. A changed file still stops writing."""
    from engine.app.session import ExportOptions
    from engine.core.errors import ProjectError, WednesdayError

    folder = tmp_path / "scans"
    shutil.copytree(scan_folder, folder)
    project, work, poses = _make_project(folder, tmp_path)
    names = sorted(poses)
    gone = folder / names[-1]
    data = gone.read_bytes()
    gone.unlink()
    s = Session(_config(), cache_dir=lambda _f: work, preload_display=False)
    s.open_project(project)  # for writing: opens, with a warning naming the scan
    try:
        assert len(s.edge_rows()) > 0
        out = s.export(ExportOptions(out_dir=tmp_path / "x", formats=("ply",)))
        assert isinstance(out.error, WednesdayError) and names[-1] in str(out.error)
        s.set_scans_excluded([names[-1]], True)  # the way out: leave it out of the alignment, and run again
        assert s.run_all().ok
        out = s.export(ExportOptions(out_dir=tmp_path / "y", formats=("ply",)))
        assert out.error is None and (tmp_path / "y" / "merged.ply").is_file()
    finally:
        s.close()
    # a changed file (same name, other content) still stops an open for writing, not a look
    gone.write_bytes(data[:-64] + bytes(64))
    s = Session(_config(), cache_dir=lambda _f: work, preload_display=False)
    try:
        with pytest.raises(ProjectError, match="changed"):
            s.open_project(project)
        s.open_project(project, read_only=True)
        assert len(s.edge_rows()) > 0
    finally:
        s.close()
