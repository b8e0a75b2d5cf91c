"""A file that cannot be written is named as itself (never as the temporary file beside it), and a project
that cannot be created says so (not "damaged"). Simulated: the tests run as root, who may write anywhere."""

from __future__ import annotations

import errno
import tempfile
from pathlib import Path

import pytest

from engine.errors import ProjectError
from engine.fileio import atomic_open
from engine.project import Project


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
