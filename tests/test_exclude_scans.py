"""Leaving scans out of the alignment (config ``excluded_scans``, ``Session.set_scans_excluded``): the scan keeps
its pair results and its last pose, its edges go unused, connectivity is that of the others, the edit is undone
and redone, kept in the project, and refused when the rest would split."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import GLOBAL

from engine.app.outputs import write_results
from engine.app.session import Session
from engine.core.config import PipelineConfig
from engine.core.errors import ConfigError, DisconnectedGraphError
from engine.core.geometry import invert, pose_errors
from engine.synthetic import make_dataset, save_dataset

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def chain(tmp_path_factory: pytest.TempPathFactory) -> tuple:  # type: ignore[type-arg]
    folder = tmp_path_factory.mktemp("exclude") / "chain"
    ds = make_dataset(kind="room", n_scans=5, seed=5, points_per_scan=5000, overlap="chain", overlap_range=(0.4, 0.8))
    save_dataset(ds, folder)
    return folder, {n: np.asarray(T) for n, T in ds.gt_world_from_scan.items()}


def _ran(tmp: Path, folder: Path) -> Session:
    cfg = PipelineConfig()
    cfg.pairwise.workers = 1
    s = Session(cfg, cache_dir=tmp / "cache")
    s.open_folder(folder)
    assert s.run_all().ok
    return s


def _connected_without(s: Session, name: str) -> bool:
    rows = [r for r in s.edge_rows() if r.enabled and name not in r.key]
    names = [n for n in s.scan_names if n != name]
    seen, todo = set(), [names[0]]
    while todo:
        n = todo.pop()
        if n not in seen:
            seen.add(n)
            todo += [r.target if r.source == n else r.source for r in rows if n in r.key]
    return len(seen) == len(names)


def _worst_relative_error(poses: dict[str, np.ndarray], gt: dict[str, np.ndarray], names: list[str]) -> float:
    errs = [pose_errors(invert(poses[b]) @ poses[a], invert(gt[b]) @ gt[a])[0]
            for i, a in enumerate(names) for b in names[i + 1:]]
    return max(errs)


def test_a_scan_left_out_and_brought_back(chain: tuple, tmp_path: Path) -> None:  # type: ignore[type-arg]
    folder, gt = chain
    s = _ran(tmp_path, folder)
    out = next(n for n in reversed(s.scan_names) if _connected_without(s, n))
    bridge = next(n for n in s.scan_names if not _connected_without(s, n))  # the chain has one
    before = s.poses()
    used_before = s.global_numbers().enabled_edges

    assert s.set_scans_excluded([out], True) == []
    row = next(r for r in s.scan_rows() if r.name == out)
    assert row.excluded and not row.included
    assert s.undo_text == f"Leave {out} out"
    assert all(s.stage_row(st).status.value == "stale" for st in GLOBAL)
    assert s.stage_row("pairwise").status.value == "done"  # its pairs are kept, nothing is registered again
    mine = [r for r in s.edge_rows() if out in r.key]
    assert mine and all(r.left_out_ends == (out,) for r in mine)
    assert all(r.why == f"unused: {out} left out of the alignment" for r in mine if r.enabled)
    assert s.global_numbers().enabled_edges == used_before - sum(r.enabled for r in mine)
    assert all(out not in r.key for r in s.worst_edges(100))
    assert s.run_all().ok
    mine = [r for r in s.edge_rows() if out in r.key]
    assert all(r.residuals == {} and not r.used for r in mine)  # no residuals against a pose nobody solves
    assert {r.state for r in mine if r.enabled} == {"unused"}
    after = s.poses()
    np.testing.assert_array_equal(after[out], before[out])  # its last pose, untouched
    rest = [n for n in s.scan_names if n != out]
    assert _worst_relative_error(after, gt, rest) < 1.0
    assert all(out not in (e.source, e.target) for e in s.pipeline.graph.enabled_edges())
    res = tmp_path / "results"
    write_results(s.pipeline, res)
    scans = {d["name"]: d for d in json.loads((res / "poses.json").read_text())["scans"]}
    assert scans[out]["included"] is False and all(scans[n]["included"] for n in rest)
    # graph.json and summary.json count the edges as `edges` does: an edge of a scan left out is unused
    edges = json.loads((res / "graph.json").read_text())["edges"]
    unused = [e for e in edges if out in (e["source"], e["target"]) and e["enabled"]]
    assert unused and all(e["state"] == "unused" and not e["used"] for e in unused)
    counts = json.loads((res / "summary.json").read_text())["edges"]
    assert counts["used"] == sum(r.used for r in s.edge_rows()) == counts["enabled"] - len(unused)
    assert json.loads((res / "summary.json").read_text())["excluded_scans"] == [out]
    from engine.export.report import write_report

    html = next(p for p in write_report(s.pipeline, res, pdf=False) if p.suffix == ".html").read_text()
    assert f"{out}\n (by the user: {out})" in html

    # undo brings it back into the alignment, redo leaves it out again
    assert s.undo() == f"Leave {out} out"
    assert next(r for r in s.scan_rows() if r.name == out).included
    assert s.run_all().ok
    assert _worst_relative_error(s.poses(), gt, s.scan_names) < 1.0
    assert s.redo() == f"Leave {out} out"
    assert not next(r for r in s.scan_rows() if r.name == out).included
    s.set_scans_excluded([out], False)
    assert s.undo_text == f"Bring {out} back"

    # refused, with nothing changed: a scan the others hang on, an unknown scan, leaving one scan
    with pytest.raises(DisconnectedGraphError, match="after leaving out scans"):
        s.set_scans_excluded([bridge], True)
    assert s.pipeline.config.excluded_scans == [] and s.undo_text == f"Bring {out} back"
    assert all(r.included for r in s.scan_rows())
    with pytest.raises(ConfigError, match="'nope' is not a scan"):
        s.set_scans_excluded(["nope"], True)
    with pytest.raises(ConfigError, match="leaves 1 scan"):
        s.set_scans_excluded(s.scan_names[1:], True)
    assert s.pipeline.config.excluded_scans == []
    # the scan the user chose to fix the frame stays in; a scan left out cannot become the reference
    s.set_reference(out)
    with pytest.raises(ConfigError, match="is the reference scan"):
        s.set_scans_excluded([out], True)
    s.set_reference(None)
    s.set_scans_excluded([out], True)
    with pytest.raises(ConfigError, match="left out of the alignment; it cannot be the reference"):
        s.set_reference(out)
    s.close()


def test_the_project_keeps_a_scan_left_out(chain: tuple, tmp_path: Path) -> None:  # type: ignore[type-arg]
    folder, _gt = chain
    s = _ran(tmp_path, folder)
    out = next(n for n in reversed(s.scan_names) if _connected_without(s, n))
    s.set_scans_excluded([out], True)
    assert s.run_all().ok
    path = s.new_project(tmp_path / "out.wedproj")
    poses = s.poses()
    s.close()
    s2 = Session(cache_dir=tmp_path / "cache")
    s2.open_project(path)
    assert s2.pipeline.config.excluded_scans == [out]
    assert not next(r for r in s2.scan_rows() if r.name == out).included
    assert all(s2.stage_row(st).status.value == "done" for st in GLOBAL)
    for n, T in s2.poses().items():
        np.testing.assert_array_equal(T, poses[n])
    s2.close()
    # even a graph table that says otherwise (an interrupted save) does not bring it back in
    import sqlite3

    with sqlite3.connect(path) as db:
        db.execute("UPDATE nodes SET included = 1")
    s2 = Session(cache_dir=tmp_path / "cache")
    s2.open_project(path)
    assert not next(r for r in s2.scan_rows() if r.name == out).included
    assert s2.undo() == f"Leave {out} out"  # across the restart
    s2.close()
    s3 = Session(cache_dir=tmp_path / "cache")
    s3.open_project(path)
    assert s3.pipeline.config.excluded_scans == [] and all(r.included for r in s3.scan_rows())
    s3.close()


def test_a_config_naming_an_unknown_scan_is_refused(chain: tuple) -> None:  # type: ignore[type-arg]
    from engine.app.pipeline import Pipeline
    from engine.io import read_folder

    folder, _gt = chain
    scans = read_folder(folder).scans
    with pytest.raises(ConfigError, match="excluded_scans: 'missing.ply' is not a scan of this folder"):
        Pipeline(scans, PipelineConfig.from_dict({"excluded_scans": ["missing.ply"]}))
    p = Pipeline(scans, PipelineConfig.from_dict({"excluded_scans": [scans[0].name]}))
    assert p.graph.excluded == {scans[0].name} and not p.graph.nodes[scans[0].name].included
    assert p.graph.included_names() == [sc.name for sc in scans[1:]]


def test_a_scan_left_out_follows_a_change_of_reference(chain: tuple, tmp_path: Path) -> None:  # type: ignore[type-arg]
    """A scan left out keeps its last pose relative to the reference scan: after the reference changes, its
    pose is in the new frame like every other (it had stayed in the old one)."""
    folder, _gt = chain
    s = _ran(tmp_path, folder)
    out = next(n for n in reversed(s.scan_names) if _connected_without(s, n))
    new_ref = next(n for n in s.scan_names if n not in (out, s.reference))
    before = s.poses()
    s.set_scans_excluded([out], True)
    s.set_reference(new_ref)
    assert s.run_all().ok
    after = s.poses()
    assert not np.allclose(after[new_ref], before[new_ref])  # the frame did change
    np.testing.assert_allclose(invert(after[new_ref]) @ after[out], invert(before[new_ref]) @ before[out],
                               atol=1e-12)
