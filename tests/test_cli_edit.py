"""Correcting a project from the command line (`wednesday edges`, `wednesday edit ...`, engine.cli.edit), and the
files it reads: picked point pairs and 4x4 transforms (engine.matching.manual)."""

from __future__ import annotations

import csv
import json
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from helpers import close_elsewhere, logging_kept, project_held_elsewhere
from typer.testing import CliRunner

from engine.app.project import Project
from engine.app.session import Session
from engine.cli.main import app
from engine.core.errors import InputFileError, InvalidTransformError
from engine.core.geometry import invert, pose_errors, transform_points
from engine.matching.manual import read_point_pairs, read_transform, write_point_pairs
from engine.synthetic import make_dataset, save_dataset


# ------------------------------------------------------------------------------------------ files
def test_point_pairs_round_trip_and_follow_the_pair_order(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    S, T = rng.normal(size=(5, 3)) * 100, rng.normal(size=(5, 3))
    path = write_point_pairs(tmp_path / "picks.csv", S, T, source="scan (1).ply", target="b.ply")
    pp = read_point_pairs(path)
    np.testing.assert_array_equal(pp.source_points, S)  # repr(float) keeps every bit
    np.testing.assert_array_equal(pp.target_points, T)
    assert (pp.source, pp.target) == ("scan (1).ply", "b.ply")
    s, t = pp.for_pair("b.ply", "scan (1).ply")  # asked the other way round: the columns swap
    np.testing.assert_array_equal(s, T)
    np.testing.assert_array_equal(t, S)
    with pytest.raises(InputFileError, match=r"picks are for scan \(1\).ply -> b.ply, not a -> b"):
        pp.for_pair("a", "b", path)


def test_point_pairs_without_names_in_other_separators(tmp_path: Path) -> None:
    p = tmp_path / "p.txt"
    p.write_text("# picked by hand\nsx sy sz tx ty tz\n1 2 3\t4 5 6\n\n7;8;9;10;11;12\n0.5,0,0 , 1,1,1\n")
    pp = read_point_pairs(p)
    assert pp.source is None and pp.target is None
    np.testing.assert_array_equal(pp.source_points, [[1, 2, 3], [7, 8, 9], [0.5, 0, 0]])
    np.testing.assert_array_equal(pp.target_points, [[4, 5, 6], [10, 11, 12], [1, 1, 1]])
    s, _ = pp.for_pair("x", "y")
    np.testing.assert_array_equal(s, pp.source_points)


@pytest.mark.parametrize(("text", "match"), [
    ("1 2 3 4 5 6\n1 2 3 4 5\n1 2 3 4 5 6\n", r"line 2: 5 numbers; a point pair is 6"),
    ("1 2 3 4 5 6\n1 2 3 4 5 x\n1 2 3 4 5 6\n", r"line 2: not a number in '1 2 3 4 5 x'"),
    ("1 2 3 4 5 6\n1 2 3 4 5 6\n1 2 inf 4 5 6\n", r"line 3: a coordinate is NaN or inf"),
    ("1,2,3,4,5,6x\n1 2 3 4 5 6\n", r"line 1: not a number in '1,2,3,4,5,6x'"),  # not a header: it has numbers
    ("# only a comment\n", r"no point pairs in it"),
])
def test_bad_point_pair_files_name_the_file_and_line(tmp_path: Path, text: str, match: str) -> None:
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(InputFileError, match=match) as info:
        read_point_pairs(p)
    assert str(p) in str(info.value)
    with pytest.raises(InputFileError, match="cannot read it"):
        read_point_pairs(tmp_path / "missing.csv")


def test_transform_files(tmp_path: Path) -> None:
    T = np.eye(4)
    c, s = np.cos(0.3), np.sin(0.3)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [1.5, -2.0, 0.25]

    def same(A: np.ndarray, B: np.ndarray) -> None:  # the rotation comes back re-orthonormalised
        np.testing.assert_allclose(A, B, rtol=0, atol=1e-15)

    (tmp_path / "m.txt").write_text("\n".join(" ".join(repr(float(v)) for v in row) for row in T) + "\n")
    same(read_transform(tmp_path / "m.txt"), T)
    (tmp_path / "m12.txt").write_text("# top three rows\n" + "\n".join(",".join(repr(float(v)) for v in r) for r in T[:3]))
    same(read_transform(tmp_path / "m12.txt"), T)
    (tmp_path / "m.json").write_text(f'{{"target_from_source": {T.tolist()}}}')
    same(read_transform(tmp_path / "m.json"), T)
    (tmp_path / "l.json").write_text(str(T.tolist()))
    same(read_transform(tmp_path / "l.json"), T)
    (tmp_path / "short.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1\n")
    with pytest.raises(InputFileError, match="11 numbers; a 4x4 matrix has 16"):
        read_transform(tmp_path / "short.txt")
    (tmp_path / "nokey.json").write_text('{"matrix": []}')
    with pytest.raises(InputFileError, match="no 'target_from_source' entry"):
        read_transform(tmp_path / "nokey.json")
    (tmp_path / "bad.json").write_text('{"target_from_source": [1, 2,')
    with pytest.raises(InputFileError, match="not valid JSON"):
        read_transform(tmp_path / "bad.json")
    (tmp_path / "scaled.txt").write_text("2 0 0 0\n0 2 0 0\n0 0 2 0\n0 0 0 1\n")
    with pytest.raises(InvalidTransformError, match="scaled.txt"):
        read_transform(tmp_path / "scaled.txt")


# ---------------------------------------------------------------------------------------- commands


@pytest.fixture
def cli() -> Iterator[Callable[..., str]]:
    """Invoke `wednesday ...` in this process: ``cli(*args, code=0)`` -> stdout + stderr."""
    runner = CliRunner()

    def run(*args: object, code: int = 0) -> str:
        with logging_kept():
            res = runner.invoke(app, [str(a) for a in args])
        out = res.output + (res.stderr if res.stderr_bytes is not None else "")
        assert res.exit_code == code, f"{args}: exit {res.exit_code}\n{out}\n{res.exception!r}"
        return out

    yield run


@pytest.fixture(scope="module")
def aligned(tmp_path_factory: pytest.TempPathFactory) -> tuple:  # type: ignore[type-arg]
    """Five room scans along a path, aligned into a project by `wednesday align --project`; the far pairs do not
    overlap and are rejected. Each test works on its own copy of the project."""
    base = tmp_path_factory.mktemp("cliedit")
    ds = make_dataset(kind="room", n_scans=5, seed=5, points_per_scan=5000, overlap="chain", overlap_range=(0.4, 0.8))
    save_dataset(ds, base / "chain")
    cfg = base / "config.yaml"
    cfg.write_text("pairwise:\n  workers: 1\n")
    with logging_kept():
        res = CliRunner().invoke(app, ["align", str(base / "chain"), "-o", str(base / "out"), "-c", str(cfg), "-q",
                                       "--project", str(base / "chain.wedproj")])
    # the last scan of the chain hangs on one edge that nothing else checks: aligned, and flagged (exit code 3)
    assert res.exit_code == 3, res.output
    assert "scan_004.ply" in res.output and "a lone bridge" in res.output
    M = ds.overlap_matrix()
    overlap = {(a, b): float(min(M[i, j], M[j, i])) for i, a in enumerate(ds.names) for j, b in enumerate(ds.names)}
    gt = {n: np.asarray(T) for n, T in ds.gt_world_from_scan.items()}
    return base / "chain.wedproj", gt, overlap


def _copy(project: Path, dest: Path) -> Path:
    out = dest / project.name
    with Project.open(project) as p:
        p.save_as(out).close()
    return out


def _rows(project: Path, read_only: bool = False) -> dict[tuple[str, str], object]:
    s = Session(cache_dir=project.parent / "cache")
    s.open_project(project, read_only=read_only)
    try:
        return {r.key: r for r in s.edge_rows()}
    finally:
        s.close()


def _connected(edges: list[tuple[str, str]], names: list[str] | None = None) -> bool:
    """Whether ``edges`` connect ``names`` (default: the five scans of the chain)."""
    names = names or [f"scan_{i:03d}.ply" for i in range(5)]
    seen, todo = set(), [names[0]]
    while todo:
        n = todo.pop()
        if n not in seen:
            seen.add(n)
            todo += [b if a == n else a for a, b in edges if n in (a, b)]
    return seen >= set(names)


def test_edges_lists_every_edge_worst_first_and_as_csv(cli, aligned: tuple, tmp_path: Path) -> None:  # type: ignore[no-untyped-def,type-arg]
    project = _copy(aligned[0], tmp_path)
    rows = _rows(project)
    out = cli("edges", project, "--csv", tmp_path / "edges.csv")
    lines = out.splitlines()
    assert lines[0].startswith(f"{project}: 5 scans, ")
    head = next(i for i, ln in enumerate(lines) if ln.startswith("source"))
    table = [ln.split() for ln in lines[head + 1:] if not ln.startswith("written:")]
    assert len(table) == len(rows)
    enabled = [t for t in table if t[2] == "enabled"]
    rmse = [float(t[7]) for t in enabled]
    assert rmse == sorted(rmse, reverse=True) and len(enabled) == sum(r.enabled for r in rows.values())
    assert {t[2] for t in table} <= {"enabled", "rejected", "auto-disabled"}
    with open(tmp_path / "edges.csv", newline="") as fh:
        data = list(csv.DictReader(fh))
    assert len(data) == len(rows)
    for d in data:
        r = rows[(d["source"], d["target"])]
        assert float(d["weight"]) == r.weight and d["units"] == "m"
    lines = cli("edges", project, "--state", "rejected", "--sort", "name").splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.startswith("source"))
    listed = [tuple(ln.split()[:3]) for ln in lines[head + 1:]]
    expected = sorted(k for k, r in rows.items() if not r.accepted)
    assert [k[:2] for k in listed] == expected and {k[2] for k in listed} == {"rejected"}
    assert "Invalid value: unknown edge state" in cli("edges", project, "--state", "bogus", code=2)


def test_disable_undo_redo_and_resume(cli, aligned: tuple, tmp_path: Path) -> None:  # type: ignore[no-untyped-def,type-arg]
    project = _copy(aligned[0], tmp_path)
    rows = _rows(project)
    # a scan's only enabled edges cannot all go: refused, nothing changes, nothing is recorded
    first = sorted(rows)[0][0]
    of_first = [k for k, r in rows.items() if r.enabled and first in k]
    args = [n for k in of_first for n in k]
    out = cli("edit", "disable", project, *args, code=1)
    assert "disconnected" in out
    assert cli("edit", "history", project).strip() == "no edits"
    # disabling one edge that keeps the graph connected (given the other way round)
    enabled = [k for k, r in rows.items() if r.enabled]
    key = next(k for k in enabled if _connected([j for j in enabled if j != k]))
    out = cli("edit", "disable", project, key[1], key[0])
    assert f"disabled {key[0]} - {key[1]}" in out
    assert "stale: spanning_tree, rotation_averaging, translation_reestimation, translation_averaging" in out
    assert not _rows(project)[key].enabled
    history = cli("edit", "history", project).splitlines()
    assert len(history) == 1 and history[0].split()[0] == "1" and history[0].endswith(f"Disable edge {key[0]} – {key[1]}")
    assert "nothing changed" in cli("edit", "disable", project, *key)  # already disabled: no edit recorded
    assert len(cli("edit", "history", project).splitlines()) == 1
    out = cli("resume", project, "-q", "-o", tmp_path / "res", code=3)  # the chain's last scan hangs on one edge: flagged
    after = _rows(project)
    assert not after[key].enabled and after[key].why == "disabled by the user"
    # undo, then redo: the edge's state follows, the history shows the undone edit until it is redone
    assert f"undone: Disable edge {key[0]} – {key[1]}" in cli("edit", "undo", project)
    assert _rows(project)[key].enabled
    assert "(undone; `edit redo` brings it back)" in cli("edit", "history", project)
    assert "nothing to undo" in cli("edit", "undo", project)
    assert f"redone: Disable edge {key[0]} – {key[1]}" in cli("edit", "redo", project, "-n", "3")
    assert not _rows(project)[key].enabled
    assert "Invalid value: give the edges as pairs" in cli("edit", "enable", project, key[0], code=2)
    out = cli("edit", "enable", project, key[0], "nowhere.ply", code=1)
    assert "'nowhere.ply' is not a scan of this project" in out and "hint:" in out


def test_an_undone_edit_leaves_nothing_to_resume_after_a_reopen(cli, aligned: tuple, tmp_path: Path) -> None:  # type: ignore[no-untyped-def,type-arg]
    """Disable, undo (each command opens the project anew): the stages are done again, as the project says."""
    project = _copy(aligned[0], tmp_path)
    rows = _rows(project)
    enabled = [k for k, r in rows.items() if r.enabled]
    key = next(k for k in enabled if _connected([j for j in enabled if j != k]))
    assert "stale:" in cli("edit", "disable", project, *key)
    out = cli("edit", "undo", project)
    assert "undone: Disable edge" in out and "stale" not in out
    head = cli("edges", project, "-n", "0").splitlines()[0]
    assert "stale" not in head
    assert "stages done: pairwise, spanning_tree, rotation_averaging, translation_reestimation, translation_averaging" in head
    assert "stale:" in cli("edit", "redo", project)


def test_align_a_rejected_pair_from_a_picks_file(cli, aligned: tuple, tmp_path: Path) -> None:  # type: ignore[no-untyped-def,type-arg]
    project, gt, overlap = aligned
    project = _copy(project, tmp_path)
    rows = _rows(project)
    key = max((k for k, r in rows.items() if not r.accepted), key=overlap.__getitem__)
    assert overlap[key] > 0.08, "no rejected pair overlaps"
    gt_edge = invert(gt[key[1]]) @ gt[key[0]]
    # four points of the source scan as a user would pick them (off by 5 cm), written the other way round
    rng = np.random.default_rng(3)
    s = Session(cache_dir=tmp_path / "cache")
    s.open_project(project)
    pts = s.pipeline.working[key[0]].fine[rng.choice(len(s.pipeline.working[key[0]].fine), 4, replace=False)]
    voxel = s.voxel
    s.close()
    tgt = transform_points(gt_edge, pts) + rng.normal(scale=0.05, size=pts.shape)
    picks = write_point_pairs(tmp_path / "picks.csv", tgt, pts, source=key[1], target=key[0])

    out = cli("edit", "align", project, key[0], key[1], "--picks", picks, "--dry-run")
    assert "picks: 4 pairs" in out and "dry run: nothing changed" in out
    assert cli("edit", "history", project).strip() == "no edits"
    out = cli("edit", "align", project, key[0], key[1], "--picks", picks)
    assert f"the edge {key[0]} - {key[1]} is now this hand alignment (hand-point-pairs+icp), enabled" in out
    row = _rows(project)[key]
    assert row.by_hand and row.enabled
    assert f"Align {key[0]} – {key[1]} by hand" in cli("edit", "history", project)
    cli("resume", project, "-q", "-o", tmp_path / "res", code=3)  # scan_004 still hangs on one edge: flagged
    s = Session(cache_dir=tmp_path / "cache")
    s.open_project(project)
    e = s.pipeline.graph.edge(*key)
    rot, trans = pose_errors(e.target_from_source, gt_edge)
    assert rot < 1.0 and trans < voxel, (rot, trans)
    assert e.residuals["translation_averaging"]["rotation_deg"] < 1.0
    s.close()
    listed = [ln.split()[:3] for ln in cli("edges", project, "--state", "by-hand").splitlines()]
    assert [key[0], key[1], "by-hand"] in listed and sum(r[2:3] == ["by-hand"] for r in listed) == 1
    out = cli("edit", "give-back", project, key[1], key[0])
    assert f"{key[0]} - {key[1]}: the pairwise result again" in out
    assert not _rows(project)[key].by_hand

    # wrong starts are refused with the file (and line) named, and nothing changes
    bad = tmp_path / "bad.csv"
    bad.write_text("1 2 3 4 5 6\n1 2 3 4 5\n1 2 3 4 5 6\n")
    assert f"{bad}, line 2: 5 numbers" in cli("edit", "align", project, key[0], key[1], "--picks", bad, code=1)
    other = write_point_pairs(tmp_path / "o.csv", pts, tgt, source="x.ply", target="y.ply")
    assert "picks are for x.ply -> y.ply" in cli("edit", "align", project, key[0], key[1], "--picks", other, code=1)
    assert "exactly one start" in cli("edit", "align", project, key[0], key[1], code=2)
    (tmp_path / "m.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 2 0\n0 0 0 1\n")
    assert "m.txt" in cli("edit", "align", project, key[0], key[1], "--matrix", tmp_path / "m.txt", code=1)
    history = cli("edit", "history", project).splitlines()
    assert len(history) == 2 and "pairwise result back" in history[1]


def test_reference_and_a_missing_project(cli, aligned: tuple, tmp_path: Path) -> None:  # type: ignore[no-untyped-def,type-arg]
    project = _copy(aligned[0], tmp_path)
    names = sorted({n for k in _rows(project) for n in k})
    out = cli("edit", "reference", project, names[-1])
    assert f"reference: {names[-1]}" in out and "stale: spanning_tree" in out
    assert f"Reference scan {names[-1]}" in cli("edit", "history", project)
    assert "reference_scan 'nope' is not a scan" in cli("edit", "reference", project, "nope", code=1)
    out = cli("edges", tmp_path / "missing.wedproj", code=1)
    assert "no such project file" in out


def test_a_project_open_in_another_program_is_listed_but_not_edited(cli, aligned: tuple, tmp_path: Path) -> None:  # type: ignore[no-untyped-def,type-arg]
    project = _copy(aligned[0], tmp_path)
    with project_held_elsewhere(project) as proc:
        rows = _rows(project, read_only=True)
        enabled = [k for k, r in rows.items() if r.enabled]
        key = next(k for k in enabled if _connected([j for j in enabled if j != k]))
        out = cli("edit", "disable", project, *key, code=1)
        assert f"open in another Wednesday (pid {proc.pid}" in out and "hint: Close the project there first" in out
        before = _file_state(project)
        assert "5 scans" in cli("edges", project)  # looking needs no lock, and writes nothing
        assert cli("edit", "history", project).strip() == "no edits"
        assert _file_state(project) == before
        close_elsewhere(proc)
    assert f"disabled {key[0]} - {key[1]}" in cli("edit", "disable", project, *key)


def _file_state(project: Path) -> tuple:  # type: ignore[type-arg]
    """The project's database bytes and its write-ahead log's (what any write would change)."""
    import hashlib

    wal = Path(f"{project}-wal")
    return (hashlib.sha256(project.read_bytes()).hexdigest(),
            hashlib.sha256(wal.read_bytes()).hexdigest() if wal.exists() else None)


def test_exclude_and_include_scans(cli, aligned: tuple, tmp_path: Path) -> None:  # type: ignore[no-untyped-def,type-arg]
    project = _copy(aligned[0], tmp_path)
    rows = _rows(project)
    names = sorted({n for k in rows for n in k})
    enabled = [k for k, r in rows.items() if r.enabled]
    out = next(n for n in reversed(names) if _connected([k for k in enabled if n not in k], names=[m for m in names if m != n]))
    text = cli("edit", "exclude", project, out)
    assert f"left out: {out}" in text and "stale: spanning_tree" in text
    lines = cli("edges", project, "--state", "unused").splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.startswith("source"))
    listed = [ln.split()[:3] for ln in lines[head + 1:]]
    assert listed and all(out in r[:2] and r[2] == "unused" for r in listed)
    assert len(listed) == sum(rows[k].enabled for k in rows if out in k)
    assert "nothing changed" in cli("edit", "exclude", project, out)
    assert f"Leave {out} out" in cli("edit", "history", project)
    cli("resume", project, "-q", "-o", tmp_path / "res")
    poses = json.loads((tmp_path / "res" / "poses.json").read_text())
    assert {s["name"]: s["included"] for s in poses["scans"]}[out] is False
    assert f"brought back: {out}" in cli("edit", "include", project, out)
    assert "Missing argument" in cli("edit", "include", project, code=2)
    assert "'nope' is not a scan" in cli("edit", "exclude", project, "nope", code=1)


def test_align_with_a_scan_left_out(cli, aligned: tuple, tmp_path: Path) -> None:  # type: ignore[no-untyped-def,type-arg]
    project = aligned[0]
    folder = project.parent / "chain"
    names = sorted(p.name for p in folder.glob("*.ply"))
    cfg = tmp_path / "c.yaml"
    cfg.write_text("pairwise:\n  workers: 1\n")
    cli("align", folder, "-o", tmp_path / "out", "-c", cfg, "-q", "--exclude", names[-1])
    scans = {s["name"]: s for s in json.loads((tmp_path / "out" / "poses.json").read_text())["scans"]}
    assert scans[names[-1]]["included"] is False and all(scans[n]["included"] for n in names[:-1])
    assert f"- {names[-1]}" in (tmp_path / "out" / "config.yaml").read_text()
    # the results folder's edge table, read from graph.json alone
    lines = cli("edges", tmp_path / "out", "--sort", "name").splitlines()
    assert lines[0].startswith(f"{tmp_path / 'out'}: results of `wednesday align` (5 scans, ")
    head = next(i for i, ln in enumerate(lines) if ln.startswith("source"))
    rows = [ln.split()[:3] for ln in lines[head + 1:]]
    graph = json.loads((tmp_path / "out" / "graph.json").read_text())
    assert len(rows) == len(graph["edges"])
    assert all(r[2] == "unused" for r in rows if names[-1] in r[:2] and r[2] not in ("rejected", "disabled"))
    assert any(r[2] == "unused" for r in rows) and any(r[2] == "enabled" for r in rows)
    # an edge the automatic checks turned off is listed as such (graph.json says so in its state)
    edge = next(e for e in graph["edges"] if e["state"] == "enabled" and names[-1] not in (e["source"], e["target"]))
    edge.update(enabled=False, state="auto-disabled", disabled_reason="contradicts the verified spanning tree")
    (tmp_path / "out" / "graph.json").write_text(json.dumps(graph))
    out = cli("edges", tmp_path / "out", "--state", "auto-disabled")
    listed = [ln.split()[:3] for ln in out.splitlines() if ln.startswith(edge["source"])]
    assert listed == [[edge["source"], edge["target"], "auto-disabled"]], out


def test_georef_of_a_project_reads_only_its_poses(cli, aligned: tuple, tmp_path: Path) -> None:  # type: ignore[no-untyped-def,type-arg]
    from engine.app.georef import read_site_from_world
    from engine.core.geometry import make_transform, so3_exp, transform_points

    project = _copy(aligned[0], tmp_path)
    with Project.open(project, read_only=True) as p:
        nodes, _ = p.graph_state()
    names = sorted(nodes)
    S = make_transform(so3_exp(np.array([0.0, 0.0, 0.7])), np.array([401_234.5, 5_612_345.25, 88.0]))
    rng = np.random.default_rng(2)
    targets, control = [], []
    for k, n in enumerate(names[1:]):  # the end of the chain last (it can be left out)
        local = rng.uniform(-2, 2, 3)
        X = transform_points(S @ nodes[n][0], local[None])[0]
        targets.append(f"T{k}\t{n}\t{local[0]:.17g}\t{local[1]:.17g}\t{local[2]:.17g}")
        control.append(f"T{k},{X[0]:.17g},{X[1]:.17g},{X[2]:.17g}")
    (tmp_path / "targets.txt").write_text("\n".join(targets) + "\n")
    (tmp_path / "control.csv").write_text("name,E,N,H\n" + "\n".join(control) + "\n")
    before = _file_state(project)
    text = cli("georef", project, "-t", tmp_path / "targets.txt", "-c", tmp_path / "control.csv", "--tolerance",
               "1e-6")
    assert "4 control points fitted (rigid)" in text and "every control point within" in text
    out = project.with_name(project.stem + ".georef.json")
    np.testing.assert_allclose(read_site_from_world(out), S, atol=1e-6)
    assert _file_state(project) == before  # the project is only read
    # an export in the alignment's frame says that the project has a georeference, and how to use it
    text = cli("export", project, "-f", "ply", "-o", tmp_path / "plain", "-q")
    assert f"the project has a georeference, --georef {out}" in text
    assert "site_from_scan" not in (tmp_path / "plain" / "poses.json").read_text()
    # a target picked in a scan the user left out of the alignment is refused, naming the scan
    cli("edit", "exclude", project, names[-1])
    text = cli("georef", project, "-t", tmp_path / "targets.txt", "-c", tmp_path / "control.csv", code=1)
    assert names[-1] in text and "not in the alignment" in text and "hint:" in text
