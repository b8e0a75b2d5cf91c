"""A file that cannot be written is named as itself (never as the temporary file beside it), and a project
that cannot be created says so (not "damaged"). Results that cannot be written are an ``ExportError`` naming
the file, and leave the folder's earlier results as they were; a pair cache that cannot be written is
warned about once and the run goes on. Simulated: the tests run as root, who may write anywhere."""

from __future__ import annotations

import errno
import io
import logging
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

from engine.app.outputs import write_results
from engine.app.pipeline import Pipeline
from engine.app.project import Project
from engine.core.config import PipelineConfig
from engine.core.errors import ExportError, ProjectError
from engine.core.fileio import atomic_open
from engine.io import read_folder
from engine.matching.cache import PairCache
from engine.matching.result import PairResult
from engine.stages.base import StageStatus


def _refuse(*_a: object, **_k: object) -> object:
    raise PermissionError(errno.EACCES, "Permission denied", "/somewhere/.poses.json.x1y2.tmp")


def test_a_file_that_cannot_be_written_is_named(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(tempfile, "mkstemp", _refuse)
    with pytest.raises(OSError) as info, atomic_open(tmp_path / "poses.json", "w"):
        pass
    assert info.value.filename == str(tmp_path / "poses.json") and info.value.errno == errno.EACCES


def test_a_project_that_cannot_be_created_says_so(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(Path, "touch", _refuse)
    with pytest.raises(ProjectError) as info:
        Project.create(tmp_path / "site.wedproj")
    assert "cannot create the project file: Permission denied" in str(info.value)
    assert "damaged" not in str(info.value)


def _config() -> PipelineConfig:
    cfg = PipelineConfig()
    cfg.pairwise.workers = 1
    return cfg


@pytest.fixture(scope="module")
def finished(scan_folder: Path, tmp_path_factory: pytest.TempPathFactory) -> Pipeline:
    pipe = Pipeline(read_folder(scan_folder).scans, _config(), work_dir=tmp_path_factory.mktemp("work"))
    pipe.run()
    assert pipe.unfinished() is None
    return pipe


def _contents(folder: Path) -> dict[str, bytes | None]:
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None) for p in sorted(folder.rglob("*"))}


def _earlier_results(pipe: Pipeline, out: Path) -> dict[str, bytes | None]:
    """``out`` as an earlier run left it: every result file, each marked as that run's."""
    write_results(pipe, out)
    for p in out.rglob("*"):
        if p.is_file():
            p.write_bytes(p.read_bytes() + b"\n# earlier run\n")
    return _contents(out)


def test_results_that_cannot_be_written_leave_the_earlier_ones(finished: Pipeline, tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "out"
    _earlier_results(finished, out)
    # a file named as the stages folder: it was FileExistsError, with poses.json, graph.json and config.yaml
    # already replaced and summary.json not
    shutil.rmtree(out / "stages")
    (out / "stages").write_text("the user's file")
    before = _contents(out)
    with pytest.raises(ExportError) as info:
        write_results(finished, out)
    assert str(out / "stages") in str(info.value) and "cannot write the results" in str(info.value)
    assert _contents(out) == before

    # the disk fills up at the third file: nothing replaced, no temporary file left
    out2 = tmp_path / "out2"
    before = _earlier_results(finished, out2)
    calls = {"n": 0}
    real_fsync = os.fsync

    def full(fd: int) -> None:
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(ExportError) as info:
        write_results(finished, out2)
    assert "No space left on device" in str(info.value) and str(out2) in str(info.value)
    assert _contents(out2) == before
    monkeypatch.setattr(os, "fsync", real_fsync)

    # a folder where a result file goes: refused before any file is replaced
    (out2 / "graph.json").unlink()
    (out2 / "graph.json").mkdir()
    before = _contents(out2)
    with pytest.raises(ExportError) as info:
        write_results(finished, out2)
    assert str(out2 / "graph.json") in str(info.value)
    assert _contents(out2) == before

    # and once the folder can be written, the results are written as usual
    (out2 / "graph.json").rmdir()
    paths = write_results(finished, out2)
    assert all(b"earlier run" not in p.read_bytes() for p in paths.values())
    assert b"earlier run" not in (out2 / "stages" / "pairwise.json").read_bytes()


def _refuse_files(monkeypatch: pytest.MonkeyPatch) -> None:
    """PairResult.save fails for files (a full disk) and works for in-memory buffers."""
    real = PairResult.save

    def save(self: PairResult, path: str | Path | io.BytesIO) -> None:
        if isinstance(path, io.BytesIO):
            return real(self, path)
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(PairResult, "save", save)


def test_a_pair_cache_that_cannot_be_written_is_warned_about_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                  caplog: pytest.LogCaptureFixture) -> None:
    _refuse_files(monkeypatch)
    cache = PairCache(tmp_path / "cache")
    res = PairResult("a", "b", "classical", np.eye(4), True, "")
    with caplog.at_level(logging.WARNING, logger="engine.matching.cache"):
        for k in ("k1", "k2", "k3"):
            cache.put(k, res)
    warned = [r for r in caplog.records if r.name == "engine.matching.cache"]
    assert len(warned) == 1 and warned[0].levelno == logging.WARNING
    assert str(tmp_path / "cache" / "k1.npz") in warned[0].getMessage()
    assert "No space left on device" in warned[0].getMessage()
    assert cache.get("k1") is None and not list((tmp_path / "cache").iterdir())


def test_a_full_disk_during_pairwise_keeps_the_results(scan_folder: Path, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch,
                                                       caplog: pytest.LogCaptureFixture) -> None:
    _refuse_files(monkeypatch)
    pipe = Pipeline(read_folder(scan_folder).scans, _config(), work_dir=tmp_path / "work")
    with caplog.at_level(logging.WARNING):
        pipe.run()
    assert all(pipe.status[s] == StageStatus.DONE for s in pipe.stages), pipe.status
    assert pipe.unfinished() is None and any(e.enabled for e in pipe.graph.edges)
    warned = [r for r in caplog.records if r.name == "engine.matching.cache"]
    assert len(warned) == 1 and "No space left on device" in warned[0].getMessage()
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]
