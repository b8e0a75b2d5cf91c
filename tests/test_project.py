"""Project files: round trip, undo across restarts, moved/changed scans, migrations, crash safety."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from engine.app.pipeline import Pipeline
from engine.app.project import _SCHEMA_V1, SCHEMA_VERSION, Project, load_pipeline, new_project
from engine.core.config import PipelineConfig
from engine.core.errors import ProjectError
from engine.io import read_folder
from engine.stages.base import StageStatus


def _config() -> PipelineConfig:
    cfg = PipelineConfig()
    cfg.pairwise.workers = 1
    return cfg


def _first_removable_edge(pipe: Pipeline):
    for e in pipe.graph.enabled_edges():
        try:
            pipe.set_edge_enabled(e.source, e.target, False)
            return e
        except Exception:
            continue
    pytest.fail("no edge can be disabled without disconnecting the graph")


def test_round_trip_with_undo_after_restart(scan_folder: Path, tmp_path: Path) -> None:
    scans = read_folder(scan_folder).scans
    pipe = Pipeline(scans, _config(), work_dir=tmp_path / "w1")
    proj = new_project(tmp_path / "a.wedproj", pipe, scan_folder)
    pipe.run()
    poses = pipe.poses()
    edge = _first_removable_edge(pipe)
    assert pipe.status["rotation_averaging"] == StageStatus.STALE
    proj.close()

    proj2 = Project.open(tmp_path / "a.wedproj")
    assert proj2.meta()["schema_version"] == str(SCHEMA_VERSION)
    assert proj2.pair_count() == len(pipe.graph.edges) == 6
    q = load_pipeline(proj2, work_dir=tmp_path / "w2")
    # the user's edit and the stage states survived; no pair was registered again
    assert not q.graph.edge(*edge.key).enabled
    assert q.graph.edge(*edge.key).user_set
    assert q.status["pairwise"] == StageStatus.DONE
    assert q.status["spanning_tree"] == StageStatus.STALE
    for n, T in poses.items():
        np.testing.assert_allclose(q.poses()[n], T, atol=1e-12)
    # undo across the restart re-enables the edge, redo disables it again
    assert q.undo()
    assert q.graph.edge(*edge.key).enabled
    assert q.redo()
    assert not q.graph.edge(*edge.key).enabled
    assert q.undo()
    q.run()
    assert all(q.status[s] == StageStatus.DONE for s in q.stages)
    proj2.close()
    # ... and the undone state is what a third opening sees
    with Project.open(tmp_path / "a.wedproj") as p3:
        r = load_pipeline(p3, work_dir=tmp_path / "w3")
        assert r.graph.edge(*edge.key).enabled
        assert all(r.status[s] == StageStatus.DONE for s in r.stages)
        assert p3.can_redo() and not p3.can_undo()


def test_changed_and_moved_scans_are_reported_and_relocated(scan_folder: Path, tmp_path: Path) -> None:
    import shutil

    folder = tmp_path / "scans"
    shutil.copytree(scan_folder, folder)
    scans = read_folder(folder).scans
    pipe = Pipeline(scans, _config(), work_dir=tmp_path / "w")
    proj = new_project(tmp_path / "b.wedproj", pipe, folder)
    assert proj.check_scans() == []
    # a changed file is detected by its content
    victim = folder / "scan_001.ply"
    data = bytearray(victim.read_bytes())
    data[-5] ^= 0xFF
    victim.write_bytes(bytes(data))
    probs = proj.check_scans()
    assert [(p.name, p.problem) for p in probs] == [("scan_001.ply", "changed")]
    with pytest.raises(ProjectError, match="scan_001.ply"):
        load_pipeline(proj)
    shutil.copy(scan_folder / "scan_001.ply", victim)
    # the whole folder moved: reported as missing, then relocated by hash
    moved = tmp_path / "moved"
    folder.rename(moved)
    assert {p.problem for p in proj.check_scans()} == {"missing"}
    with pytest.raises(ProjectError, match="no such folder"):  # a mistyped folder is said, not ignored
        proj.relocate(tmp_path / "nope")
    assert proj.relocate(moved) == []
    assert proj.check_scans() == []
    assert proj.scan_folder == moved.resolve()
    proj.close()


def test_migration_from_schema_1(tmp_path: Path) -> None:
    path = tmp_path / "old.wedproj"
    conn = sqlite3.connect(path)
    conn.executescript(_SCHEMA_V1)
    conn.execute("INSERT INTO meta VALUES ('schema_version', '1')")
    conn.execute("INSERT INTO edges VALUES ('a', 'b', 0, 1.0, '{}', '{}')")
    conn.execute("INSERT INTO edges VALUES ('b', 'c', 1, 0.5, '{}', '{}')")
    conn.commit()
    conn.close()
    with Project.open(path) as proj:
        assert proj.meta()["schema_version"] == str(SCHEMA_VERSION)
        _, edges = proj.graph_state()
        assert edges[("a", "b")]["user_set"] is True and edges[("a", "b")]["enabled"] is False
        assert edges[("b", "c")]["user_set"] is False and edges[("b", "c")]["disabled_reason"] == ""


def test_newer_and_damaged_files_are_refused(tmp_path: Path) -> None:
    p = tmp_path / "new.wedproj"
    Project.create(p).close()
    conn = sqlite3.connect(p)
    conn.execute("UPDATE meta SET value = '999' WHERE key = 'schema_version'")
    conn.commit()
    conn.close()
    with pytest.raises(ProjectError, match="newer"):
        Project.open(p)
    bad = tmp_path / "bad.wedproj"
    bad.write_bytes(b"SQLite format 3\x00" + os.urandom(3000))
    with pytest.raises(ProjectError):
        Project.open(bad)
    with pytest.raises(ProjectError, match="no such project"):
        Project.open(tmp_path / "missing.wedproj")
    with pytest.raises(ProjectError, match="exists"):
        Project.create(p)


def _foreign(path: Path, wal: bool) -> Path:
    """An SQLite file of another program (rollback journal, or WAL with its log not yet checkpointed)."""
    conn = sqlite3.connect(path)
    if wal:
        conn.execute("PRAGMA journal_mode=WAL")
    conn.execute("CREATE TABLE notes (body TEXT)")
    conn.execute("INSERT INTO notes VALUES ('keep me')")
    conn.commit()
    conn.close()
    return path


@pytest.mark.parametrize("kind", ["empty", "foreign", "foreign-wal", "text", "newer", "newer-crashed"])
@pytest.mark.parametrize("read_only", [False, True])
def test_a_refused_file_is_left_as_it_was(tmp_path: Path, kind: str, read_only: bool) -> None:
    """Opening used to put the file in WAL mode before looking at it: a 0-byte file became a 4096-byte
    SQLite file, a foreign SQLite file was converted, and both were then refused."""
    path = tmp_path / "site.wedproj"
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "text":
        path.write_text("not a project\n")
    elif kind == "newer":
        Project.create(path).close()
        conn = sqlite3.connect(path)
        conn.execute("UPDATE meta SET value = '999' WHERE key = 'schema_version'")
        conn.commit()
        conn.close()
    elif kind == "newer-crashed":  # its last changes still in its -wal (a crash): closing would checkpoint them
        import shutil

        src = tmp_path / "src" / "site.wedproj"
        src.parent.mkdir()
        Project.create(src).close()
        conn = sqlite3.connect(src)
        conn.execute("UPDATE meta SET value = '999' WHERE key = 'schema_version'")
        conn.commit()
        for suffix in ("", "-wal", "-shm"):
            shutil.copy(f"{src}{suffix}", f"{path}{suffix}")
        conn.close()
        shutil.rmtree(src.parent)
        assert Path(f"{path}-wal").stat().st_size > 0
    else:
        _foreign(path, wal=kind == "foreign-wal")
    # the file and its -wal log (SQLite's shared-memory index, -shm, is no content)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir() if not p.name.endswith("-shm")}
    said = {"empty": "an empty file", "text": "not an SQLite database", "newer": "newer version",
            "newer-crashed": "newer version"}.get(
        kind, "not a Wednesday project")
    with pytest.raises(ProjectError) as info:
        Project.open(path, read_only=read_only)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir() if not p.name.endswith("-shm")} == before
    assert said in str(info.value) and str(path) in str(info.value)


def test_a_project_with_a_rollback_journal_left_by_a_crash_opens(tmp_path: Path) -> None:
    """A read-only check cannot read a file with a hot rollback journal: SQLite's own recovery rolls it back
    on the connection that opens it, then the project is checked and migrated as usual."""
    import shutil

    src = tmp_path / "src.wedproj"
    conn = sqlite3.connect(src, isolation_level=None)
    conn.executescript(_SCHEMA_V1)
    conn.execute("INSERT INTO meta VALUES ('schema_version', '1')")
    conn.execute("CREATE TABLE filler (x BLOB)")
    conn.execute("INSERT INTO filler VALUES (zeroblob(100000))")
    conn.execute("PRAGMA cache_size=1")  # the transaction spills into the file: the journal is hot
    conn.execute("BEGIN")
    conn.execute("INSERT INTO filler SELECT zeroblob(100000) FROM filler")
    conn.execute("INSERT INTO filler SELECT zeroblob(100000) FROM filler")
    crashed = tmp_path / "crashed.wedproj"
    shutil.copy(src, crashed)
    shutil.copy(f"{src}-journal", f"{crashed}-journal")
    conn.execute("ROLLBACK")
    conn.close()
    with Project.open(crashed) as proj:
        assert proj.meta()["schema_version"] == str(SCHEMA_VERSION)


_CHILD = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    from engine.core.config import PipelineConfig
    from engine.io import read_folder
    from engine.app.pipeline import Pipeline
    from engine.app.project import Project, load_pipeline, new_project

    folder, path, work = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
    cfg = PipelineConfig()
    cfg.pairwise.workers = 1
    if path.exists():
        proj = Project.open(path)
        pipe = load_pipeline(proj, work_dir=work)
    else:
        pipe = Pipeline(read_folder(folder).scans, cfg, work_dir=work)
        proj = new_project(path, pipe, folder)
    pipe.subscribe(lambda ev, info: print("EVENT", ev, info.get("stage", ""), info.get("status", ""), flush=True))
    pipe.run()
    print("RUN DONE", flush=True)
    edges = [e for e in pipe.graph.edges if e.accepted]
    n = len(proj.edits())
    for i in range(10_000):
        e = edges[i % len(edges)]
        try:
            pipe.set_edge_enabled(e.source, e.target, not e.enabled)
        except Exception:
            continue
        n += 1
        print("EDIT", n, flush=True)
    """
)


@pytest.mark.slow
def test_sigkill_at_random_moments_loses_no_edit_or_finished_stage(scan_folder: Path, tmp_path: Path) -> None:
    path = tmp_path / "crash.wedproj"
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    rng = np.random.default_rng(7)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    kills = 0
    finished_stages: set[str] = set()
    for round_ in range(8):
        proc = subprocess.Popen(
            [sys.executable, str(script), str(scan_folder), str(path), str(tmp_path / f"work{round_}")],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env,
        )
        delay = float(rng.uniform(0.5, 12.0))
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        out, _ = proc.communicate()
        kills += 1
        acked_edits = max((int(line.split()[1]) for line in out.splitlines() if line.startswith("EDIT")), default=0)
        for line in out.splitlines():
            parts = line.split()
            if len(parts) >= 4 and parts[0] == "EVENT" and parts[1] == "stage_status" and parts[3] == "done":
                finished_stages.add(parts[2])
        if not path.exists():
            continue
        with Project.open(path) as proj:  # integrity_check runs on open
            records = proj.stage_records()
            for stage in finished_stages:
                assert stage in records, f"finished stage {stage} lost after kill at {delay:.1f} s"
                status, result, _ = records[stage]
                assert status in ("done", "stale"), (stage, status)
                if status == "done":
                    assert result is not None
            assert len(proj.edits()) >= acked_edits, "an acknowledged edit was lost"
            for key_row in proj._conn.execute("SELECT key FROM pair_results"):
                assert proj.get(key_row[0]) is not None
    assert kills == 8
    # after all the kills the project still opens and completes
    with Project.open(path) as proj:
        pipe = load_pipeline(proj, work_dir=tmp_path / "final")
        pipe.run()
        assert all(pipe.status[s] == StageStatus.DONE for s in pipe.stages)
        assert json.loads(json.dumps(proj.meta()))["schema_version"] == str(SCHEMA_VERSION)
