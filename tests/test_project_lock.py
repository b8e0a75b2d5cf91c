"""One writer per project: the lock file beside a project, held by another process, left by a dead one, shared
inside one process; what refuses to replace a project another program has open."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from helpers import SAMPLE, close_elsewhere, project_held_elsewhere

from engine.app.project import Project, lock_path_of
from engine.app.session import Session
from engine.core.errors import ProjectError, ProjectLockedError


@pytest.fixture
def project(tmp_path: Path) -> Path:
    path = tmp_path / "site.wedproj"
    Project.create(path).close()
    assert not lock_path_of(path).exists()  # closed: the lock is gone
    return path


@pytest.fixture
def held(project: Path) -> Iterator[subprocess.Popen]:  # type: ignore[type-arg]
    """Another process that has ``project`` open for writing."""
    with project_held_elsewhere(project) as proc:
        yield proc


def test_a_project_open_elsewhere_is_refused_for_writing(project: Path, held: subprocess.Popen) -> None:  # type: ignore[type-arg]
    with pytest.raises(ProjectLockedError, match=f"open in another Wednesday \\(pid {held.pid} on ") as info:
        Project.open(project)
    assert str(lock_path_of(project)) in info.value.hint
    assert info.value.holder["pid"] == held.pid
    with Project.open(project, read_only=True) as p:  # looking is fine
        assert p.meta()["schema_version"]
    # nothing replaces it either: a new project at that path, or a copy saved over it
    before = project.read_bytes()
    with pytest.raises(ProjectLockedError):
        Project.create(project, overwrite=True)
    other = project.with_name("other.wedproj")
    with Project.create(other) as p, pytest.raises(ProjectLockedError):
        p.save_as(project)
    s = Session(cache_dir=project.parent / "cache")
    s.open_folder(SAMPLE)
    with pytest.raises(ProjectLockedError):
        s.new_project(project, overwrite=True)  # the GUI's New Project… / Save Project As… over it
    s.close()
    assert project.read_bytes() == before
    # once the other program closes it, it opens
    close_elsewhere(held)
    assert not lock_path_of(project).exists()
    with Project.open(project) as p:
        assert p.locked and json.loads(lock_path_of(project).read_text())["pid"] == os.getpid()
    assert not lock_path_of(project).exists()


def test_a_lock_left_by_a_killed_process_is_taken_over(project: Path, held: subprocess.Popen,  # type: ignore[type-arg]
                                                       caplog: pytest.LogCaptureFixture) -> None:
    os.kill(held.pid, signal.SIGKILL)
    held.wait(timeout=30)
    assert json.loads(lock_path_of(project).read_text())["pid"] == held.pid  # it could not clean up
    with caplog.at_level(logging.INFO, logger="engine.app.project"), Project.open(project) as p:
        assert p.locked  # the kernel dropped the dead process's lock: the file alone does not count
        assert json.loads(lock_path_of(project).read_text())["pid"] == os.getpid()
    assert f"lock file of pid {held.pid}" in caplog.text and "taken over" in caplog.text
    assert not lock_path_of(project).exists()


def test_the_lock_is_shared_inside_one_process(project: Path) -> None:
    a = Project.open(project)
    b = Project.open(project)  # e.g. the GUI reopening the open project
    a.close()
    assert lock_path_of(project).exists()  # b still holds it
    a.close()  # closing twice releases nothing more
    assert lock_path_of(project).exists()
    b.close()
    assert not lock_path_of(project).exists()


def test_an_unreadable_lock_file_that_nobody_holds_is_taken_over(project: Path) -> None:
    lock = lock_path_of(project)
    lock.write_text("{not json")
    with Project.open(project) as p:
        assert p.locked and json.loads(lock.read_text())["pid"] == os.getpid()
    assert not lock.exists()


def test_saving_over_a_project_open_here_or_elsewhere_is_refused(project: Path, held: subprocess.Popen,  # type: ignore[type-arg]
                                                                 tmp_path: Path) -> None:
    s = Session(cache_dir=tmp_path / "cache")
    s.open_folder(SAMPLE)
    s.new_project(tmp_path / "mine.wedproj")
    before = project.read_bytes()
    with pytest.raises(ProjectLockedError, match=f"pid {held.pid}"):
        s.save_project_as(project, overwrite=True)  # Save Project As… over the other program's project
    assert project.read_bytes() == before
    assert s.project is not None and s.project.path == tmp_path / "mine.wedproj"
    other = Project.create(tmp_path / "other.wedproj")  # open in this process
    with pytest.raises(ProjectError, match="is open in this program"):
        s.save_project_as(tmp_path / "other.wedproj", overwrite=True)
    with pytest.raises(ProjectError, match="is open in this program"):
        Project.create(tmp_path / "other.wedproj", overwrite=True)
    assert other.meta()["schema_version"]
    other.close()
    s.close()
    assert not lock_path_of(tmp_path / "mine.wedproj").exists()


def test_a_read_only_snapshot_writes_nothing(project: Path, held: subprocess.Popen) -> None:  # type: ignore[type-arg]
    before = project.read_bytes()
    with Project.open(project, read_only=True) as p:
        assert p.read_only and not p.locked
        p.push_edit("reference", {"after": {"reference_scan": "x"}})  # works on the snapshot ...
        assert len(p.edits()) == 1
    assert project.read_bytes() == before  # ... and never reaches the file
    with Project.open(project, read_only=True) as p:
        assert p.edits() == []


def test_a_read_only_snapshot_leaves_no_file_beside_the_project(project: Path) -> None:
    with Project.open(project) as p:
        p.push_edit("reference", {"after": {"reference_scan": "x"}})
    with Project.open(project, read_only=True) as p:
        assert len(p.edits()) == 1
    assert [f.name for f in project.parent.iterdir()] == [project.name]  # no -wal, -shm or lock file left


def test_a_read_only_snapshot_sees_what_a_writer_has_committed(project: Path) -> None:
    with Project.open(project) as writer:
        writer.push_edit("reference", {"after": {"reference_scan": "x"}})  # in the journal, not checkpointed
        assert Path(f"{project}-wal").exists()
        with Project.open(project, read_only=True) as p:
            assert len(p.edits()) == 1
        writer.push_edit("reference", {"after": {"reference_scan": "y"}})
    with Project.open(project, read_only=True) as p:
        assert len(p.edits()) == 2


def test_a_folder_that_takes_no_lock_file_opens_without_one(project: Path, caplog: pytest.LogCaptureFixture,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    real_open = os.open

    def refusing(path, flags, *args):  # type: ignore[no-untyped-def]  # read-only media (root ignores chmod)
        if str(path).endswith(".lock"):
            raise PermissionError(13, "Permission denied")
        return real_open(path, flags, *args)

    monkeypatch.setattr(os, "open", refusing)
    with caplog.at_level(logging.WARNING, logger="engine.app.project"), Project.open(project) as p:
        assert not p.locked
    assert "no lock file can be made beside it" in caplog.text


def test_a_lock_file_of_another_user_is_locked_through_reading(project: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    lock = lock_path_of(project)
    lock.write_text("{}")
    real_open = os.open

    def not_writable(path, flags, *args):  # type: ignore[no-untyped-def]  # the file belongs to a colleague
        if str(path).endswith(".lock") and flags & (os.O_RDWR | os.O_WRONLY):
            raise PermissionError(13, "Permission denied")
        return real_open(path, flags, *args)

    monkeypatch.setattr(os, "open", not_writable)
    with Project.open(project) as p:
        assert p.locked  # flock needs no write access: still one writer at a time
        # (inside this process the lock is shared, so another process tries)
        # its description could not be written into the other user's file, so the holder is not named
        assert "open in another Wednesday (its lock file does not say which)" in _other_process_opens(project)


def _other_process_opens(project: Path) -> str:
    """Another process opens ``project`` for writing: its error message ('' when it opened)."""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    r = subprocess.run([sys.executable, "-c", "import sys\nfrom engine.app.project import Project\n"
                        "Project.open(sys.argv[1]).close()", str(project)], capture_output=True, text=True, env=env,
                       timeout=120)
    return r.stderr.strip().splitlines()[-1] if r.returncode != 0 else ""


def test_a_file_system_without_locks_opens_without_one(project: Path, caplog: pytest.LogCaptureFixture,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    import errno

    import engine.app.project as module

    def no_locks(fd, op):  # type: ignore[no-untyped-def]
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(module.fcntl, "flock", no_locks)
    with caplog.at_level(logging.WARNING, logger="engine.app.project"), Project.open(project) as p:
        assert not p.locked
    assert "takes no locks (No locks available)" in caplog.text


def test_odd_characters_in_the_path(tmp_path: Path) -> None:
    folder = tmp_path / "site #3 100% done"
    folder.mkdir()
    path = folder / "p #1.wedproj"
    with Project.create(path) as p:
        p.push_edit("reference", {"after": {"reference_scan": "x"}})
    with Project.open(path, read_only=True) as p:
        assert len(p.edits()) == 1
    with Project.open(path) as p:
        assert p.locked and len(p.edits()) == 1
    assert sorted(f.name for f in folder.iterdir()) == ["p #1.wedproj"]
    assert [f.name for f in tmp_path.iterdir()] == [folder.name]  # no stray file from a half-read path


def test_a_missing_project_is_not_locked(tmp_path: Path) -> None:
    with pytest.raises(ProjectError, match="no such project file"):
        Project.open(tmp_path / "none.wedproj")
    assert not lock_path_of(tmp_path / "none.wedproj").exists()
