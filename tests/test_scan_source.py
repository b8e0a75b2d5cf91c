"""Scans read, measured and released one at a time (engine.io.scan_source): the same results as with every scan
in memory, previews for display, exports and projects that read released scans again, and a typed error
when a file changed after it was read."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from engine.app.pipeline import Pipeline
from engine.app.session import Session
from engine.core.config import PipelineConfig, ResolutionConfig
from engine.core.errors import ConfigError, ScanReadError
from engine.io import read_folder
from engine.io.scan_source import PREVIEW_POINTS, ScanSet, parse_bytes, preview_of
from engine.matching.resolution import ResolutionSurvey, choose_resolution


def _config() -> PipelineConfig:
    cfg = PipelineConfig()
    cfg.pairwise.workers = 1
    return cfg


def test_memory_sizes_parse_and_junk_is_refused() -> None:
    assert parse_bytes("8G") == 8 * 1024**3
    assert parse_bytes("512m") == 512 * 1024**2
    assert parse_bytes("1.5GiB") == int(1.5 * 1024**3)
    assert parse_bytes("1000") == 1000
    for bad in ("", "eight", "8X", "-1G"):
        with pytest.raises(ConfigError, match="memory size"):
            parse_bytes(bad)


def test_the_survey_one_cloud_at_a_time_chooses_what_all_clouds_at_once_chose() -> None:
    rng = np.random.default_rng(1)
    clouds = [rng.normal(size=(n, 3)) * s for n, s in ((50_000, 1.0), (0, 1.0), (900_000, 2.0), (450_000, 1.5),
                                                       (600_000, 0.7), (500_000, 1.2))]
    # the values choose_resolution gave on these clouds before it was built on the survey (one call on all
    # clouds at once); the spacings pin the shared random stream, seed by seed
    pinned = {0: 0.04068342160202082, 3: 0.04109575575164717}
    for seed, spacing in pinned.items():
        want = choose_resolution(clouds, ResolutionConfig(), seed)
        assert want.voxel == pytest.approx(0.27269219268826195, rel=1e-12)
        assert want.median_extent == pytest.approx(5.584736106255605, rel=1e-12)
        assert want.point_spacing == pytest.approx(spacing, rel=1e-12)
        survey = ResolutionSurvey(seed)
        for c in clouds:
            survey.add(c)
        assert survey.median_position() == 5  # the median-sized of the non-empty clouds, counted among all
        assert survey.choose(ResolutionConfig(), clouds[5]) == want
        assert survey.choose(ResolutionConfig(), clouds[5]) == want  # repeatable
    with pytest.raises(ValueError, match="median-sized"):
        survey.choose(ResolutionConfig(), clouds[0])
    fixed = ResolutionConfig(voxel_size=0.25)
    assert not survey.needs_points(fixed)
    assert survey.choose(fixed).voxel == 0.25  # a fixed voxel needs no points
    # the state round trip: what was chosen needs no points again; another config does, and gets the same
    # value as the survey that was never saved (the random stream is restored too)
    again = ResolutionSurvey.from_state(json.loads(json.dumps(survey.state())))
    assert not again.needs_points(ResolutionConfig()) and again.choose(ResolutionConfig()) == want
    other = ResolutionConfig(max_points=9000)
    assert again.needs_points(other)
    assert again.choose(other, clouds[5]) == survey.choose(other, clouds[5])
    assert again.choose(other, clouds[5]).voxel > want.voxel  # fewer points: a coarser voxel (a different value)
    again.add(clouds[0])
    assert again.needs_points(ResolutionConfig())  # chosen from fewer clouds: forgotten
    with pytest.raises(ValueError, match="different lengths"):
        ResolutionSurvey.from_state({**survey.state(), "counts": [1]})


def test_released_scans_give_the_same_alignment_and_keep_a_preview(scan_folder: Path, tmp_path: Path) -> None:
    held, released = ScanSet.start(0), ScanSet.start(0, budget=0)
    read_folder(scan_folder, into=held)
    read_folder(scan_folder, into=released)
    assert not held.released and released.released == [h.name for h in released.handles]
    assert all(h.scan is None and h.preview is not None for h in released.handles)
    a = Pipeline(held, _config(), work_dir=tmp_path / "a")
    b = Pipeline(released, _config(), work_dir=tmp_path / "b")
    assert not b.scans and set(b.previews) == set(b.info)
    assert [i.fingerprint for i in a.info.values()] == [i.fingerprint for i in b.info.values()]
    a.run()
    b.run()
    assert a.resolution == b.resolution
    for n in a.info:  # the same working copies, bit for bit
        np.testing.assert_array_equal(b.working[n].fine, a.working[n].fine)
        np.testing.assert_array_equal(b.working[n].coarse, a.working[n].coarse)
    for n, T in a.poses().items():  # the same poses (to the run-to-run rounding of threaded solvers)
        np.testing.assert_allclose(b.poses()[n], T, rtol=0, atol=1e-9)


def test_previews_are_fixed_subsets_with_their_attributes() -> None:
    from engine.core.scan import Scan

    n = 3 * PREVIEW_POINTS // 1000
    rng = np.random.default_rng(0)
    s = Scan("a.ply", Path("a.ply"), rng.normal(size=(n, 3)), colors=rng.integers(0, 255, (n, 3), dtype=np.uint8),
             intensity=rng.random(n).astype(np.float32))
    p, q = preview_of(s, 1000), preview_of(s, 1000)
    assert p.num_points == 1000 and p.metadata["preview_of"] == n
    np.testing.assert_array_equal(p.points, q.points)
    idx = [int(np.nonzero((s.points == x).all(axis=1))[0][0]) for x in p.points[:20]]
    np.testing.assert_array_equal(s.colors[idx], p.colors[:20])
    np.testing.assert_array_equal(s.intensity[idx], p.intensity[:20])
    assert preview_of(s, n) is s


def test_a_session_with_no_scan_memory_displays_exports_and_reopens(scan_folder: Path, tmp_path: Path) -> None:
    from engine.app.session import ExportOptions
    from engine.io import read_scan_file
    from engine.io.ply import read_ply

    s = Session(_config(), cache_dir=tmp_path / "cache", scan_memory=0)
    s.open_folder(scan_folder)
    assert not s.pipeline.scans
    rows = {r.name: r for r in s.scan_rows()}
    name = s.scan_names[0]
    cloud = s.display_cloud(name, 1000)
    full = read_scan_file(scan_folder / name, name)[0]
    assert cloud.total_points == full.num_points and len(cloud.points) == 1000
    assert rows[name].has_colors == (full.colors is not None)
    assert s.run_all().ok
    out = tmp_path / "export"
    done = s.export(ExportOptions(out_dir=out, formats=("ply",), merged=True, pose_tables=False,
                                  analysis_files=False))
    assert done.ok, done.error
    merged = [f for f in done.paths if f.suffix == ".ply"]
    assert len(merged) == 1
    total = sum(read_scan_file(scan_folder / n, n)[0].num_points for n in s.scan_names)
    assert read_ply(merged[0], "m")[0].num_points == total  # every full scan, read again from its file
    project = tmp_path / "p.wedproj"
    s.new_project(project)
    poses = s.poses()
    s.close_project()
    r = Session(_config(), cache_dir=tmp_path / "cache", scan_memory=0)
    r.open_project(project)
    try:
        assert not r.pipeline.scans and set(r.pipeline.previews) == set(r.scan_names)
        for n, T in poses.items():
            np.testing.assert_allclose(r.poses()[n], T, rtol=0, atol=1e-12)
    finally:
        r.close_project()


def test_a_file_that_changed_after_it_was_read_is_a_typed_error(scan_folder: Path, tmp_path: Path) -> None:
    folder = tmp_path / "scans"
    shutil.copytree(scan_folder, folder)
    scans = ScanSet.start(0, budget=0)
    read_folder(folder, into=scans)
    h = scans.handles[1]
    other = scans.handles[0]
    shutil.copy(folder / other.file_name, folder / h.file_name)  # another scan's points under this name
    p = Pipeline(scans, _config(), work_dir=tmp_path / "w")
    with pytest.raises(ScanReadError, match="changed since the folder was opened") as ei:
        p.prepare()
    assert ei.value.path == h.source_path and "again" in ei.value.hint
    (folder / h.file_name).unlink()
    with pytest.raises(ScanReadError):
        h.load()


def test_an_e57_file_is_read_one_scan_at_a_time(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import engine.io.e57 as e57mod
    from engine.io import iter_scan_file, read_scan_file
    from engine.io.e57 import write_e57

    rng = np.random.default_rng(0)
    clouds = [rng.normal(size=(2000 + 100 * i, 3)) for i in range(3)]
    path = write_e57(tmp_path / "site.e57", [(c, None, None, None, f"station {i}") for i, c in enumerate(clouds)])
    whole = read_scan_file(path, "site.e57")
    opened: list[int | None] = []
    real = e57mod._read_one

    def spy(p, name, index, *a):  # noqa: ANN001, ANN202
        opened.append(index)
        return real(p, name, index, *a)

    monkeypatch.setattr(e57mod, "_read_one", spy)
    it = iter_scan_file(path, "site.e57")
    first = next(it)
    assert opened == [0] and first.name == "site.e57"  # the second scan is not read yet
    assert [s.name for s in [first, *it]] == [s.name for s in whole] == ["site.e57", "site.e57#1", "site.e57#2"]
    opened.clear()
    scans = ScanSet.start(0, budget=0)
    read_folder(tmp_path, into=scans)
    assert [h.name for h in scans.handles] == ["site.e57", "site.e57#1", "site.e57#2"] and opened == [0, 1, 2]
    opened.clear()
    again = scans.handles[2].load()  # only that scan is read again
    assert opened == [2]
    np.testing.assert_array_equal(again.points, whole[2].points)
    with pytest.raises(ScanReadError, match="none at position 5"):
        list(iter_scan_file(path, "site.e57", 5))


def test_a_file_that_fails_part_way_adds_nothing(scan_folder: Path) -> None:
    from engine.io import read_scan_file

    good = [read_scan_file(p, p.name)[0] for p in sorted(scan_folder.glob("*.ply"))[:3]]
    scans = ScanSet.start(0, budget=0)
    scans.add(good[0], "a")

    def broken():  # noqa: ANN202
        yield good[1]
        raise ScanReadError("b.e57", "truncated")

    with pytest.raises(ScanReadError, match="truncated"):
        scans.add_file(broken(), "b.e57")
    scans.add(good[2], "c")
    ref = ScanSet.start(0, budget=0)
    ref.add(good[0], "a")
    ref.add(good[2], "c")
    assert [h.name for h in scans.handles] == [h.name for h in ref.handles]
    assert scans.survey.spacings == ref.survey.spacings  # the survey's random stream is rewound too


def test_the_exporter_reads_an_e57_file_scan_by_scan_in_any_order(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    import engine.io.e57 as e57mod
    from engine.export.sources import ExportItem, ScanLoader
    from engine.io.e57 import write_e57

    rng = np.random.default_rng(1)
    clouds = [rng.normal(size=(1000 + 10 * i, 3)) for i in range(3)]
    path = write_e57(tmp_path / "site.e57", [(c,) for c in clouds])
    opened: list[int] = []
    real = e57mod._read_one

    def spy(p, name, index, *a):  # noqa: ANN001, ANN202
        opened.append(index)
        return real(p, name, index, *a)

    monkeypatch.setattr(e57mod, "_read_one", spy)
    names = ["site.e57", "site.e57#1", "site.e57#2"]
    items = [ExportItem(n, i, np.eye(4), path, i) for i, n in enumerate(names)]
    loader = ScanLoader()
    for i in (0, 1, 2):
        assert loader.load(items[i], tmp_path).num_points == len(clouds[i])
        assert opened == list(range(i + 1))  # the next scan is not read before it is asked for
    loader.release()
    opened.clear()
    got = [loader.load(items[i], tmp_path).num_points for i in (2, 0, 1)]
    assert got == [len(clouds[i]) for i in (2, 0, 1)] and opened == [0, 1, 2]  # read once each


def test_reading_a_folder_shows_progress_and_can_be_cancelled(scan_folder: Path, tmp_path: Path) -> None:
    from engine.core.errors import Cancelled

    s = Session(_config(), cache_dir=tmp_path / "cache")
    seen: list[tuple[str, int, int | None]] = []
    s.open_folder(scan_folder, progress=lambda task, done, total, _m: seen.append((task, done, total)))
    files = len(list(scan_folder.glob("*.ply")))
    assert seen[0] == ("reading scans", 0, files) and seen[-1] == ("reading scans", files, files)
    before = s.scan_names

    def cancel_at_start(task: str, done: int, total: int | None, _m: str) -> None:
        if done == 0:  # the press of Cancel while the first file is read
            assert s.cancel()

    other = tmp_path / "other"
    shutil.copytree(scan_folder, other)
    with pytest.raises(Cancelled):
        s.open_folder(other, progress=cancel_at_start)
    assert s.folder == scan_folder and s.scan_names == before  # what was open stays open
    assert s.open_folder(other).names == before  # and the next read is not cancelled


def test_prepared_scans_are_cached_by_content_and_settings(scan_folder: Path, tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch,
                                                           caplog: pytest.LogCaptureFixture) -> None:
    import engine.app.pipeline as pipeline_mod

    cfg = _config()
    first = Pipeline(read_folder(scan_folder).scans, cfg, work_dir=tmp_path / "w")
    first.prepare()
    cache = sorted((tmp_path / "w" / "cache" / "prepared").glob("*.npz"))
    assert len(cache) == len(first.info)
    real = pipeline_mod.prepare_scan
    calls: list[str] = []

    def counted(scan, *a, **k):  # noqa: ANN001, ANN002, ANN003, ANN202
        calls.append(scan.name)
        return real(scan, *a, **k)

    monkeypatch.setattr(pipeline_mod, "prepare_scan", counted)
    released = ScanSet.start(cfg.seed, budget=0)
    read_folder(scan_folder, into=released)
    again = Pipeline(released, cfg, work_dir=tmp_path / "w")
    again.prepare()
    assert calls == []  # every working copy from the cache
    for n, ws in first.working.items():
        np.testing.assert_array_equal(again.working[n].fine, ws.fine)
        np.testing.assert_array_equal(again.working[n].features, ws.features)
        assert again.working[n].depth_map is not None or ws.depth_map is None
    cache[0].write_bytes(b"damaged")  # prepared again, with a warning
    cache[1].write_bytes(cache[1].read_bytes()[:200])  # truncated
    other = Pipeline(read_folder(scan_folder).scans, cfg, work_dir=tmp_path / "w")
    with caplog.at_level("WARNING"):
        other.prepare()
    assert len(calls) == 2 and "preparing it again" in caplog.text
    changed = cfg.model_copy(deep=True)
    changed.pairwise.classical.feature_radius_factor = 4.0  # other features: every scan prepared again
    Pipeline(read_folder(scan_folder).scans, changed, work_dir=tmp_path / "w").prepare()
    assert len(calls) == 2 + len(first.info)


def test_exports_are_the_same_whichever_scans_are_held(scan_folder: Path, tmp_path: Path) -> None:
    """Colours of a scan that is not in memory, and exact bounds (the export offset), come from its handle."""
    from engine.export import ExportRequest, export_alignment
    from engine.io import read_scan_file
    from engine.io.ply import read_ply
    from engine.synthetic import write_ply

    folder = tmp_path / "scans"
    shutil.copytree(scan_folder, folder)
    first = sorted(folder.glob("*.ply"))[0]
    s0 = read_scan_file(first, first.name)[0]
    write_ply(first, s0.points, s0.intensity)  # the first scan without colours, the others with
    size = read_scan_file(first, first.name)[0].points.nbytes
    outs = {}
    base: Pipeline | None = None
    for label, budget in (("held", None), ("mixed", 3 * size), ("released", 0)):
        scans = ScanSet.start(0, budget)
        read_folder(folder, into=scans)
        p = Pipeline(scans, _config(), work_dir=tmp_path / "w")
        if base is None:
            p.run()
            base = p
        else:
            p.graph, p.resolution = base.graph, base.resolution  # the same poses: only the scans' source differs
        assert (label == "held") == (not scans.released) and (label == "mixed") == (0 < len(scans.released) < 4)
        out = tmp_path / label
        export_alignment(p, ExportRequest.create(formats=["ply"], out_dir=out, merged=True, per_scan=False))
        outs[label] = read_ply(next(out.glob("*.ply")), "m")[0]
    ref = outs["held"]
    assert ref.colors is not None
    for label in ("mixed", "released"):
        got = outs[label]
        assert got.colors is not None and got.metadata.get("offset") == ref.metadata.get("offset")
        np.testing.assert_array_equal(got.points, ref.points)
        np.testing.assert_array_equal(got.colors, ref.colors)
