"""Georeferencing from control points (engine.app.georef, `wednesday georef`, `wednesday export --georef`)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from engine.app.georef import (
    TargetObservation,
    fit_georeference,
    read_control,
    read_site_from_world,
    read_targets,
)
from engine.core.errors import ConfigError, GeorefError, InputFileError
from engine.core.geometry import invert, make_transform, pose_errors, so3_exp, transform_points
from engine.core.graph import PoseGraph
from engine.export import ExportRequest, write_pose_tables

#: a survey grid far from the origin (UTM-like eastings / northings)
SITE_ORIGIN = np.array([512_345.678, 4_987_654.321, 231.5])


def _site(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return make_transform(so3_exp(rng.normal(size=3) * 0.6), SITE_ORIGIN + rng.normal(size=3))


def _scene(n_scans: int = 4, n_targets: int = 6, seed: int = 0, noise: float = 0.002):
    """Scan poses, target world positions, their picks (scan-local, with picking noise) and the control."""
    rng = np.random.default_rng(seed)
    poses = {f"scan_{i}.ply": make_transform(so3_exp(rng.normal(size=3) * 0.5), rng.uniform(-20, 20, 3))
             for i in range(n_scans)}
    world = {f"T{k}": rng.uniform([-30, -30, -2], [30, 30, 6]) for k in range(n_targets)}
    obs = []
    names = list(poses)
    for k, (t, p) in enumerate(world.items()):
        for s in (names[k % n_scans], names[(k + 1) % n_scans]):  # each target seen from two scans
            local = transform_points(invert(poses[s]), p[None])[0] + rng.normal(size=3) * noise
            obs.append(TargetObservation(t, s, local))
    S = _site(seed)
    control = {t: transform_points(S, p[None])[0] for t, p in world.items()}
    return poses, world, obs, control, S


def test_rigid_fit_recovers_the_site_frame_far_from_the_origin() -> None:
    poses, _, obs, control, S = _scene()
    geo = fit_georeference(obs, control, poses)
    rot, trans = pose_errors(geo.site_from_world, S)
    # 2 mm picking noise over a 60 m site: measured 0.002 deg and 1 mm
    assert rot < 0.01 and trans < 0.005, (rot, trans)
    assert 0.0005 < geo.rms < 0.004 and geo.max_error < 0.006
    assert all(p.loo_error is not None and p.loo_error < 0.01 for p in geo.points)
    assert all(len(p.scans) == 2 and 0.0 < p.spread < 0.01 for p in geo.points)
    np.testing.assert_allclose(geo.site_from_world[3], [0, 0, 0, 1])
    assert geo.exceeding(0.01) == []
    # exact picks: exact fit (the UTM offset costs no precision in float64)
    poses, _, obs, control, S = _scene(noise=0.0)
    geo = fit_georeference(obs, control, poses)
    assert geo.max_error < 1e-7
    np.testing.assert_allclose(geo.site_from_world, S, atol=1e-7)


def test_a_wrong_control_point_stands_out_in_its_leave_one_out_residual() -> None:
    poses, _, obs, control, _ = _scene(n_targets=6, seed=3)
    control = dict(control)
    control["T2"] = control["T2"] + np.array([0.0, 0.25, 0.0])  # a typo of 25 cm in one northing
    geo = fit_georeference(obs, control, poses)
    by = {p.target: p for p in geo.points}
    # the others place it where it really is: its leave-one-out residual is the typo, and the largest
    np.testing.assert_allclose(by["T2"].loo_residual, [0.0, -0.25, 0.0], atol=0.01)
    assert max(p.loo_error for t, p in by.items() if t != "T2") < by["T2"].loo_error
    assert "T2" in [p.target for p in geo.exceeding(0.05)]
    # leaving it out of the fit: the rest fit to millimetres, it is still reported (checked, not fitted)
    geo2 = fit_georeference(obs, control, poses, exclude=["T2"])
    by2 = {p.target: p for p in geo2.points}
    assert not by2["T2"].used and by2["T2"].error > 0.2
    assert geo2.rms < 0.005 and len(geo2.used) == 5


def test_level_mode_needs_two_points_and_only_turns_about_z() -> None:
    rng = np.random.default_rng(4)
    poses = {f"s{i}": make_transform(so3_exp(np.array([0.0, 0.0, rng.uniform(-3, 3)])), rng.uniform(-10, 10, 3))
             for i in range(3)}
    S = make_transform(so3_exp(np.array([0.0, 0.0, 1.1])), SITE_ORIGIN)
    world = {"A": np.array([1.0, 2.0, 0.5]), "B": np.array([-15.0, 8.0, 1.5])}
    obs = [TargetObservation(t, "s1", transform_points(invert(poses["s1"]), p[None])[0]) for t, p in world.items()]
    control = {t: transform_points(S, p[None])[0] for t, p in world.items()}
    geo = fit_georeference(obs, control, poses, mode="level")
    np.testing.assert_allclose(geo.site_from_world, S, atol=1e-8)
    assert abs(geo.site_from_world[2, 2] - 1.0) < 1e-12
    with pytest.raises(GeorefError, match="at least 3"):
        fit_georeference(obs, control, poses, mode="rigid")


def test_bad_control_is_refused_with_a_reason() -> None:
    poses, world, obs, control, S = _scene()
    # units: the control in millimetres
    mm = {t: p * 1000.0 for t, p in control.items()}
    with pytest.raises(GeorefError, match="millimetres against metres") as ei:
        fit_georeference(obs, mm, poses)
    assert "units" in ei.value.hint
    # on one line: no rotation
    line = {f"L{k}": np.array([k * 3.0, 1.0, 0.5]) for k in range(4)}
    obs_l = [TargetObservation(t, "scan_0.ply", transform_points(invert(poses["scan_0.ply"]), p[None])[0])
             for t, p in line.items()]
    with pytest.raises(GeorefError, match="one line"):
        fit_georeference(obs_l, {t: transform_points(S, p[None])[0] for t, p in line.items()}, poses)
    # names that do not match between the files
    with pytest.raises(GeorefError, match="0 control point") as ei:
        fit_georeference(obs, {f"X{t}": p for t, p in control.items()}, poses)
    assert "names" in ei.value.hint
    # a target picked in a scan outside the alignment
    with pytest.raises(GeorefError, match="scan_1.ply"):
        fit_georeference(obs, control, poses, included={"scan_1.ply": False})
    # a scan that is not aligned at all
    bad = [*obs, TargetObservation("T0", "nope.ply", np.zeros(3), line=9)]
    with pytest.raises(InputFileError, match="nope.ply") as ei2:
        fit_georeference(bad, control, poses, targets_path="t.csv")
    assert ei2.value.line == 9
    with pytest.raises(GeorefError, match="not in the control file"):
        fit_georeference(obs, control, poses, exclude=["T99"])


def test_weak_geometry_and_a_mirror_image_are_reported() -> None:
    rng = np.random.default_rng(8)
    poses = {"a": np.eye(4), "b": make_transform(np.eye(3), np.array([0.0, 20.0, 0.0]))}
    # four targets along 30 m, 5 cm off the line, scans reaching 20 m away from it
    world = {f"L{k}": np.array([10.0 * k - 15.0, 0.05 * (-1) ** k, 1.0]) for k in range(4)}
    S = _site(2)
    obs = [TargetObservation(t, "a", p) for t, p in world.items()]
    control = {t: transform_points(S, p[None])[0] + rng.normal(size=3) * 0.003 for t, p in world.items()}
    geo = fit_georeference(obs, control, poses)
    assert geo.geometry_factor > 100 and any("weak control geometry" in w for w in geo.warnings)
    # the same targets spread over the site: no warning
    spread = {f"P{k}": np.array(v) for k, v in enumerate([[-15, -10, 1], [15, -10, 2], [15, 25, 0], [-15, 25, 1.5]])}
    obs2 = [TargetObservation(t, "a", p) for t, p in spread.items()]
    geo2 = fit_georeference(obs2, {t: transform_points(S, p[None])[0] for t, p in spread.items()}, poses)
    assert geo2.geometry_factor < 2 and geo2.warnings == []
    # northing and easting swapped in the control file: a mirror image fits, and the warning says so
    swapped = {t: transform_points(S, p[None])[0][[1, 0, 2]] for t, p in spread.items()}
    geo3 = fit_georeference(obs2, swapped, poses)
    assert any("--northing-first" in w for w in geo3.warnings)
    # every control point at one place in the control file
    with pytest.raises(GeorefError, match="one place in the control file"):
        fit_georeference(obs2, {t: np.zeros(3) for t in spread}, poses)


def test_reading_targets_and_control_files(tmp_path: Path) -> None:
    t = tmp_path / "targets.csv"
    t.write_text("target,scan,x,y,z\n# picked in the viewer\nT1, Scan 001.e57, 1.5, 2, 3\nT1;x.ply;1;2;3\n"
                 "T2\ts2.ply\t4\t5\t6 # a comment\nT3,site.e57#2,7,8,9\n", encoding="utf-8")
    obs = read_targets(t)
    assert [(o.target, o.scan, o.line) for o in obs] == [("T1", "Scan 001.e57", 3), ("T1", "x.ply", 4),
                                                         ("T2", "s2.ply", 5), ("T3", "site.e57#2", 6)]
    np.testing.assert_array_equal(obs[0].local, [1.5, 2, 3])
    t.write_text('T1,"Scan #3.e57",1,2,3 # a comment\n', encoding="utf-8")  # a quoted '#' is part of the name
    assert [(o.target, o.scan) for o in read_targets(t)] == [("T1", "Scan #3.e57")]
    c = tmp_path / "control.txt"
    c.write_text("T1 512000.125 4987000.5 231.25 hub\nT2 1 2 3\n", encoding="utf-8")
    ctl = read_control(c)
    np.testing.assert_array_equal(ctl["T1"], [512000.125, 4987000.5, 231.25])
    np.testing.assert_array_equal(read_control(c, northing_first=True)["T1"], [4987000.5, 512000.125, 231.25])
    for text, line, what in [("T1,s.ply,1,2\n", 1, "found 4 value"), ("T1,s.ply,1,2,3\nT2,s.ply,1,nan,3\n", 2, "NaN"),
                             ("T1,s.ply,1,2,3\nT2,s.ply,a,b,c\n", 2, "not all numbers"),
                             ("T0,s.ply,10.0,20.O,5\nT1,s.ply,1,2,3\n", 1, "not all numbers"),
                             ("T1,s.ply,1,2,3\nT1,s.ply,4,5,6\n", 2, "twice"), ("# nothing\n", None, "no targets")]:
        t.write_text(text, encoding="utf-8")
        with pytest.raises(InputFileError, match=what) as ei:
            read_targets(t)
        assert ei.value.line == line and ei.value.path == t
    c.write_text("T1 1 2 3\nT1 4 5 6\n", encoding="utf-8")
    with pytest.raises(InputFileError, match="twice"):
        read_control(c)
    with pytest.raises(InputFileError, match="cannot read"):
        read_control(tmp_path / "missing.txt")
    # the georeference file: written, read back, a non-rigid one refused naming the file
    poses, _, obs, control, S = _scene()
    geo = fit_georeference(obs, control, poses)
    path = geo.write(tmp_path / "georef.json")
    np.testing.assert_allclose(read_site_from_world(path), geo.site_from_world, atol=1e-12)
    # against the poses it is applied to: the same poses pass; a re-aligned scan or a missing one is refused
    np.testing.assert_allclose(read_site_from_world(path, poses), geo.site_from_world, atol=1e-12)
    moved = dict(poses)
    moved["scan_2.ply"] = make_transform(np.eye(3), np.array([0.0, 0.004, 0.0])) @ poses["scan_2.ply"]
    with pytest.raises(GeorefError, match="alignment changed") as ei:
        read_site_from_world(path, moved)
    assert "georef" in ei.value.hint and ei.value.path == path
    with pytest.raises(GeorefError, match="scan_3.ply"):
        read_site_from_world(path, {n: T for n, T in poses.items() if n != "scan_3.ply"})
    doc = json.loads(path.read_text())
    assert doc["mode"] == "rigid" and len(doc["points"]) == 6 and doc["points"][0]["loo_error"] is not None
    bad = dict(doc, observations=[{"target": "T0", "scan": "scan_0.ply", "local": [1, 2]}])
    path.write_text(json.dumps(bad))
    with pytest.raises(InputFileError, match="damaged"):
        read_site_from_world(path, poses)
    doc["site_from_world"][0][0] = 2.0
    path.write_text(json.dumps(doc))
    with pytest.raises(InputFileError, match="georef.json"):
        read_site_from_world(path)
    with pytest.raises(ConfigError, match="site_from_world"):
        ExportRequest(formats=["ply"], out_dir=tmp_path / "x", site_from_world=doc["site_from_world"])


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "engine.cli", *args], capture_output=True, text=True, timeout=240,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"}, cwd=Path(__file__).resolve().parents[1])


def test_cli_georef_then_export_in_the_site_frame(tmp_path: Path) -> None:
    e57 = pytest.importorskip("e57")  # the independent reader (requirements/test.txt)
    from engine.io import read_folder
    from engine.synthetic import make_dataset, save_dataset

    ds = make_dataset(kind="room", n_scans=3, seed=1, points_per_scan=3000)
    folder = tmp_path / "scans"
    save_dataset(ds, folder)
    held = {s.name: s for s in read_folder(folder).scans}
    poses = {n: np.asarray(T, dtype=np.float64) for n, T in ds.gt_world_from_scan.items()}
    graph = PoseGraph(poses)
    graph.set_poses(poses)
    results = tmp_path / "results"
    write_pose_tables(graph, results)
    # four targets on scan points (two scans each), surveyed in the site frame
    S = _site(7)
    names = sorted(held)
    lines, control = ["target,scan,x,y,z"], []
    rng = np.random.default_rng(0)
    for k in range(4):
        s = names[k % 3]
        p = held[s].points[rng.integers(len(held[s].points))].astype(np.float64)
        w = transform_points(poses[s], p[None])[0]
        lines.append(f"P{k},{s},{p[0]:.17g},{p[1]:.17g},{p[2]:.17g}")
        o = names[(k + 1) % 3]
        q = transform_points(invert(poses[o]), w[None])[0]
        lines.append(f"P{k},{o},{q[0]:.17g},{q[1]:.17g},{q[2]:.17g}")
        X = transform_points(S, w[None])[0]
        control.append(f"P{k} {X[0]:.17g} {X[1]:.17g} {X[2]:.17g}")
    (tmp_path / "targets.csv").write_text("\n".join(lines) + "\n")
    (tmp_path / "control.txt").write_text("\n".join(control) + "\n")
    r = _cli("georef", str(results), "--targets", str(tmp_path / "targets.csv"), "--control",
             str(tmp_path / "control.txt"), "--tolerance", "0.001")
    assert r.returncode == 0, r.stderr
    assert "4 control points fitted (rigid)" in r.stdout and "every control point within" in r.stdout
    header = next(line for line in r.stdout.splitlines() if line.startswith("target"))
    assert header.split() == ["target", "in", "fit", "scans", "dX", "m", "dY", "m", "dZ", "m", "|d|", "m",
                              "leave-one-out", "m", "spread", "m"]
    row = next(line for line in r.stdout.splitlines() if line.startswith("P0 "))
    assert len(row.split()) == 9 and row.split()[3].startswith(("+", "-"))  # one cell per column, signed dX
    georef = results / "georef.json"
    np.testing.assert_allclose(read_site_from_world(georef), S, atol=1e-6)
    # the registration report adds the control-point table
    r = _cli("report", str(results), "--scans", str(folder), "--georef", str(georef))
    assert r.returncode == 0, r.stderr
    from engine.export.report import html_text

    html = (results / "report.html").read_text()
    assert "<h2>Georeference</h2>" in html and "4 control points fitted (rigid)" in html
    assert all(f"<td>P{k}</td>" in html for k in range(4)) and html_text("leave-one-out") in html
    assert (results / "report.pdf").read_bytes()[:5] == b"%PDF-"
    r = _cli("report", str(results), "--scans", str(folder), "--georef", str(tmp_path / "targets.csv"), "--no-pdf")
    assert r.returncode == 1 and "targets.csv" in r.stderr
    dest = tmp_path / "site"
    r = _cli("export", str(results), "--scans", str(folder), "--format", "ply,e57", "--out", str(dest), "--georef",
             str(georef), "-q")
    assert r.returncode == 0, r.stderr
    import open3d as o3d

    Sg = read_site_from_world(georef)
    ref = np.concatenate([transform_points(Sg @ poses[n], held[n].points) for n in names])
    np.testing.assert_allclose(np.asarray(o3d.io.read_point_cloud(str(dest / "merged.ply")).points), ref, atol=1e-6)
    # E57: scan-local coordinates under the site pose (float64 pose keeps the grid coordinates exact)
    np.testing.assert_allclose(e57.read_points(str(dest / "merged.e57")).points, ref, atol=1e-4)
    doc = json.loads((dest / "poses.json").read_text())
    assert "site_from_world" in doc and all("site_from_scan" in s for s in doc["scans"])
    got = {s["name"]: np.array(s["site_from_scan"]) for s in doc["scans"]}
    for n in names:
        np.testing.assert_allclose(got[n], Sg @ poses[n], atol=1e-9)
    man = json.loads((dest / "merged.export.json").read_text())
    assert np.allclose(man["site_from_world"], Sg) and "site_from_scan" in man["scans"][0]
    assert np.linalg.norm(np.asarray(man["offset"]) - SITE_ORIGIN) < 100.0  # the offset is chosen in the site frame
    # an alignment that changed after the fit is refused (a scan moved by 5 mm), naming what moved
    moved = tmp_path / "moved"
    shutil.copytree(results, moved)
    pdoc = json.loads((moved / "poses.json").read_text())
    pdoc["scans"][1]["world_from_scan"][0][3] += 0.005
    (moved / "poses.json").write_text(json.dumps(pdoc))
    r = _cli("export", str(moved), "--scans", str(folder), "--format", "ply", "--out", str(tmp_path / "x"),
             "--georef", str(georef), "-q")
    assert r.returncode == 1 and "alignment changed" in r.stderr and "hint:" in r.stderr
    assert not (tmp_path / "x").exists()
    # a results folder whose alignment stopped after pairwise has no global poses to georeference
    (moved / "summary.json").write_text(json.dumps({"final_stage": "pairwise"}))
    r = _cli("georef", str(moved), "-t", str(tmp_path / "targets.csv"), "-c", str(tmp_path / "control.txt"))
    assert r.returncode == 1 and "no global poses" in r.stderr
    # relative poses do not change: eval reads the georeferenced poses.json
    ev = _cli("eval", str(dest / "poses.json"), "--gt", str(results / "poses.json"))
    assert ev.returncode == 0, ev.stderr
    # one surveyed point 10 cm off and a tolerance of 2 cm: exit code 3, named, and the file still written
    bad = control[:]
    parts = bad[1].split()
    bad[1] = " ".join([parts[0], repr(float(parts[1]) + 0.1), parts[2], parts[3]])
    (tmp_path / "control_bad.txt").write_text("\n".join(bad) + "\n")
    out = tmp_path / "g2.json"
    r = _cli("georef", str(results), "-t", str(tmp_path / "targets.csv"), "-c", str(tmp_path / "control_bad.txt"),
             "--tolerance", "0.02", "--out", str(out))
    assert r.returncode == 3 and "P1" in r.stderr and out.is_file()
    # control in millimetres: refused with the hint, nothing written
    mm = [" ".join([c.split()[0], *(repr(float(v) * 1000) for v in c.split()[1:])]) for c in control]
    (tmp_path / "control_mm.txt").write_text("\n".join(mm) + "\n")
    r = _cli("georef", str(results), "-t", str(tmp_path / "targets.csv"), "-c", str(tmp_path / "control_mm.txt"),
             "--out", str(tmp_path / "g3.json"))
    assert r.returncode == 1 and "millimetres" in r.stderr and "hint:" in r.stderr
    assert not (tmp_path / "g3.json").exists()


def test_control_point_table_cells() -> None:
    from engine.app.georef import TABLE_COLUMNS, ControlPointFit, residual_cells

    p = ControlPointFit("P1", np.zeros(3), np.zeros(3), ["a", "b"], spread=0.002, used=True,
                        residual=np.array([0.001, -0.002, 0.0]), loo_residual=np.array([0.0, 0.0, 0.004]))
    cells = p.table_cells(lambda x: f"{x * 1000:.1f}")
    assert len(cells) == len(TABLE_COLUMNS) - 3
    assert cells == ["+1.0", "-2.0", "+0.0", "2.2", "4.0", "2.0"]
    # one scan: no spread; no leave-one-out fit: no residual for it
    assert residual_cells([0.0, 0.0, 0.0], 0.0, None, 0.0, 1, str, missing="–")[-2:] == ["–", "–"]
