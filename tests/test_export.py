"""Exports: every format read back by an independent reader (open3d for PLY, laspy for LAS/LAZ, the ``e57``
package for E57) and compared point for point with the scans after their transform; pose tables; atomic
writes under cancellation and failure; survey coordinates; streaming memory; the CLI."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from engine.app.outputs import graph_document
from engine.app.pipeline import Pipeline
from engine.core.errors import Cancelled, ExportError
from engine.core.geometry import make_transform, so3_exp, transform_points
from engine.core.progress import RecordingProgress
from engine.core.scan import Scan
from engine.export import (
    ExportRequest,
    SpacingDecimator,
    VoxelDecimator,
    export_alignment,
    export_results,
    read_pose_csv,
    row_to_pose,
    write_pose_tables,
)
from engine.export.decimate import voxel_keys
from engine.io.ply import write_ply

UTM = np.array([512345.0, 5123456.0, 250.0])


def _scans(n_scans: int = 3, n: int = 4000, seed: int = 0, colors: bool = True, intensity: bool = True) -> list[Scan]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_scans):
        # millimetre (and finer) detail in scan-local coordinates up to 30 m from the scanner
        p = rng.uniform(-30.0, 30.0, size=(n, 3)) + rng.uniform(0, 1e-3, size=(n, 3))
        out.append(
            Scan(
                f"station_{i:02d}.ply",
                Path(f"/nonexistent/station_{i:02d}.ply"),
                p,
                colors=rng.integers(0, 256, size=(n, 3)).astype(np.uint8) if colors else None,
                intensity=rng.uniform(0, 1, size=n).astype(np.float32) if intensity else None,
            )
        )
    return out


def _poses(scans: list[Scan], origin: np.ndarray, seed: int = 1) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    poses = {}
    for s in scans:
        R = so3_exp(np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)]) + rng.normal(scale=0.02, size=3))
        poses[s.name] = make_transform(R, origin + rng.uniform(-40, 40, size=3) * [1, 1, 0.05])
    return poses


def _pipeline(scans: list[Scan], tmp_path: Path, origin: np.ndarray = UTM, keep: bool = True) -> Pipeline:
    pipe = Pipeline(scans, work_dir=tmp_path / "work", keep_scans=keep)
    pipe.graph.set_poses(_poses(scans, origin))
    return pipe


def _expected(pipe: Pipeline, scans: list[Scan]) -> np.ndarray:
    return np.concatenate([transform_points(pipe.graph.pose(s.name), s.points) for s in scans])


def _ply_offset(path: Path) -> np.ndarray:
    head = path.read_bytes()[:4096].split(b"end_header")[0].decode()
    m = re.search(r"^comment offset (\S+) (\S+) (\S+)$", head, re.M)
    assert m, head
    return np.array([float(v) for v in m.groups()])


def _listing(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


# ------------------------------------------------------------------------------------------------ PLY
def test_ply_float64_reads_back_in_open3d_exactly(tmp_path):
    import open3d as o3d

    scans = _scans()
    pipe = _pipeline(scans, tmp_path)
    out = tmp_path / "out"
    paths = export_alignment(pipe, ExportRequest(formats=["ply"], out_dir=out, chunk_points=1500))
    assert paths == [out / "merged.ply", out / "merged.export.json"]
    pc = o3d.t.io.read_point_cloud(str(out / "merged.ply"))
    pts = pc.point["positions"].numpy()
    assert pts.dtype == np.float64
    ref = _expected(pipe, scans)
    assert pts.shape == ref.shape
    np.testing.assert_allclose(pts, ref, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(pc.point["colors"].numpy(), np.concatenate([s.colors for s in scans]))
    np.testing.assert_array_equal(
        pc.point["intensity"].numpy().ravel(), np.concatenate([s.intensity for s in scans])
    )
    ids = pc.point["scan_id"].numpy().ravel()
    np.testing.assert_array_equal(ids, np.repeat(np.arange(len(scans)), [s.num_points for s in scans]))
    # the legacy reader agrees too
    legacy = o3d.io.read_point_cloud(str(out / "merged.ply"))
    np.testing.assert_allclose(np.asarray(legacy.points), ref, rtol=0, atol=1e-9)
    manifest = json.loads((out / "merged.export.json").read_text())
    assert manifest["files"][0]["points"] == len(ref)
    assert [s["name"] for s in manifest["scans"]] == [s.name for s in scans]


def test_ply_float32_with_offset_keeps_survey_precision(tmp_path):
    import open3d as o3d

    scans = _scans(colors=False, intensity=False)
    pipe = _pipeline(scans, tmp_path, origin=UTM)
    out = tmp_path / "out"
    export_alignment(pipe, ExportRequest(formats="ply", out_dir=out, ply_dtype="float32"))
    path = out / "merged.ply"
    head = path.read_bytes()[:2048].decode("latin-1")
    assert "property float x" in head and "double" not in head
    offset = _ply_offset(path)
    manifest = json.loads((out / "merged.export.json").read_text())
    np.testing.assert_array_equal(manifest["files"][0]["offset"], offset)
    assert np.all(np.abs(offset - UTM) < 100.0)  # chosen from the data
    pc = o3d.t.io.read_point_cloud(str(path))
    stored = pc.point["positions"].numpy()
    assert stored.dtype == np.float32
    world = stored.astype(np.float64) + offset
    err = np.abs(world - _expected(pipe, scans)).max()
    assert err < 1e-4, err  # well below a millimetre at UTM coordinates
    assert manifest["files"][0]["float32_max_rounding_error"] < 1e-4


def test_ply_header_count_is_patched_after_decimation(tmp_path):
    scans = _scans(n=3000)
    pipe = _pipeline(scans, tmp_path)
    out = tmp_path / "out"
    export_alignment(pipe, ExportRequest(formats=["ply"], out_dir=out, voxel=2.0, chunk_points=700))
    from engine.io import read_scan_file

    (back,) = read_scan_file(out / "merged.ply")
    manifest = json.loads((out / "merged.export.json").read_text())
    assert back.num_points == manifest["files"][0]["points"] < sum(s.num_points for s in scans)
    assert back.num_points == sum(s["points_merged"] for s in manifest["scans"])
    assert (out / "merged.ply").stat().st_size == len(
        (out / "merged.ply").read_bytes().split(b"end_header\n")[0]
    ) + len(b"end_header\n") + back.num_points * (3 * 8 + 3 + 4 + 4)


# ------------------------------------------------------------------------------------------- LAS/LAZ
@pytest.mark.parametrize("fmt", ["las", "laz"])
def test_las_laz_read_back_in_laspy_within_half_the_scale(tmp_path, fmt):
    import laspy

    scans = _scans()
    pipe = _pipeline(scans, tmp_path, origin=UTM)
    out = tmp_path / "out"
    export_alignment(pipe, ExportRequest(formats=[fmt], out_dir=out, chunk_points=1000))
    las = laspy.read(out / f"merged.{fmt}")
    assert las.header.are_points_compressed == (fmt == "laz")
    np.testing.assert_allclose(las.header.scales, [0.001] * 3)
    ref = _expected(pipe, scans)
    assert len(las.points) == len(ref)
    got = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
    err = np.abs(got - ref).max()
    assert err <= 0.0005 + 1e-9, err  # half the scale: millimetre precision at UTM coordinates
    # the offset comes from the data: integers stay small
    assert np.all(np.abs(np.asarray(las.header.offsets) - UTM) < 100.0)
    assert np.abs(np.asarray(las.X)).max() < 1e6
    np.testing.assert_array_equal(
        np.asarray(las.point_source_id), np.repeat(np.arange(len(scans)), [s.num_points for s in scans])
    )
    rgb = np.stack([np.asarray(las.red), np.asarray(las.green), np.asarray(las.blue)], axis=1)
    np.testing.assert_array_equal(rgb, np.concatenate([s.colors for s in scans]).astype(np.uint16) * 257)
    inten = np.concatenate([s.intensity for s in scans])
    np.testing.assert_array_equal(np.asarray(las.intensity), np.rint(inten * 65535.0).astype(np.uint16))
    np.testing.assert_allclose(las.header.mins, ref.min(axis=0), atol=0.0006)
    np.testing.assert_allclose(las.header.maxs, ref.max(axis=0), atol=0.0006)


def test_las_finer_scale_and_version_14(tmp_path):
    import laspy

    scans = _scans(n=2000, colors=False)
    pipe = _pipeline(scans, tmp_path, origin=UTM)
    out = tmp_path / "out"
    export_alignment(pipe, ExportRequest(formats=["las"], out_dir=out, las_scale=0.0001, las_version="1.4"))
    las = laspy.read(out / "merged.las")
    assert str(las.header.version) == "1.4" and las.header.point_format.id == 6
    got = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
    assert np.abs(got - _expected(pipe, scans)).max() <= 0.00005 + 1e-9


# ----------------------------------------------------------------------------------------------- E57
def _e57_xml(path: Path) -> str:
    e57 = pytest.importorskip("e57")

    return e57.raw_xml(str(path))


def _xml_data3d(xml: str) -> list[dict]:
    """name, recordCount and pose of every data3D (parsed from the raw XML)."""
    import xml.etree.ElementTree as ET

    ns = {"e": "http://www.astm.org/COMMIT/E57/2010-e57-v1.0"}
    root = ET.fromstring(xml)
    out = []
    for child in root.find("e:data3D", ns):
        def num(node, key):
            el = node.find(f"e:{key}", ns)
            return float(el.text) if el is not None and el.text else 0.0

        pose = child.find("e:pose", ns)
        rot, tr = pose.find("e:rotation", ns), pose.find("e:translation", ns)
        q = [num(rot, k) for k in "wxyz"]
        t = [num(tr, k) for k in "xyz"]
        out.append(
            {
                "name": child.find("e:name", ns).text,
                "count": int(child.find("e:points", ns).get("recordCount")),
                "q_wxyz": np.array(q),
                "t": np.array(t),
            }
        )
    return out


@pytest.mark.parametrize("merged_data3d", [False, True])
def test_e57_one_data3d_per_scan_with_pose_read_back_by_the_e57_package(tmp_path, merged_data3d):
    e57 = pytest.importorskip("e57")  # the independent reader (requirements/test.txt)

    from engine.core.geometry import quaternion_to_rotation

    scans = _scans()
    pipe = _pipeline(scans, tmp_path, origin=UTM)
    out = tmp_path / "out"
    export_alignment(
        pipe, ExportRequest(formats=["e57"], out_dir=out, e57_merged_data3d=merged_data3d, chunk_points=1500)
    )
    path = out / "merged.e57"
    ref = _expected(pipe, scans)
    entries = _xml_data3d(_e57_xml(path))
    assert [d["name"] for d in entries] == [s.name for s in scans] + (["merged"] if merged_data3d else [])
    assert [d["count"] for d in entries] == [s.num_points for s in scans] + ([len(ref)] if merged_data3d else [])
    for d, s in zip(entries, scans, strict=False):  # the pose of each scan (structured export)
        T = np.eye(4)
        q = d["q_wxyz"]
        T[:3, :3] = quaternion_to_rotation(np.array([q[1], q[2], q[3], q[0]]))
        T[:3, 3] = d["t"]
        np.testing.assert_allclose(T, pipe.graph.pose(s.name), atol=1e-12)
    # the e57 package applies each data3D's pose: world coordinates, double precision
    data = e57.read_points(str(path))
    n = len(ref)
    assert data.points.shape == (n * (2 if merged_data3d else 1), 3)
    np.testing.assert_allclose(data.points[:n], ref, rtol=0, atol=1e-6)
    if merged_data3d:
        np.testing.assert_allclose(data.points[n:], ref, rtol=0, atol=1e-9)
    colors = np.concatenate([s.colors for s in scans])
    np.testing.assert_allclose(data.color[:n], colors / 255.0, atol=1e-6)
    np.testing.assert_allclose(data.intensity[:n].ravel(), np.concatenate([s.intensity for s in scans]), atol=1e-6)


def test_e57_stores_scan_local_coordinates(tmp_path):
    """The per-scan data3D hold the scan-local points (checked with pye57's raw reader)."""
    import pye57

    scans = _scans(n=2500)
    pipe = _pipeline(scans, tmp_path, origin=UTM)
    out = tmp_path / "out"
    export_alignment(pipe, ExportRequest(formats=["e57"], out_dir=out))
    f = pye57.E57(str(out / "merged.e57"))
    try:
        assert f.scan_count == len(scans)
        for i, s in enumerate(scans):
            raw = f.read_scan_raw(i)
            local = np.stack([raw["cartesianX"], raw["cartesianY"], raw["cartesianZ"]], axis=1)
            np.testing.assert_array_equal(local, s.points)  # exact: double precision, no transform
    finally:
        f.close()


def test_e57_merged_only(tmp_path):
    e57 = pytest.importorskip("e57")  # the independent reader (requirements/test.txt)

    scans = _scans(n=2000, colors=False)
    pipe = _pipeline(scans, tmp_path, origin=UTM)
    out = tmp_path / "out"
    export_alignment(
        pipe, ExportRequest(formats=["e57"], out_dir=out, e57_scan_data3d=False, e57_merged_data3d=True)
    )
    entries = _xml_data3d(_e57_xml(out / "merged.e57"))
    assert [d["name"] for d in entries] == ["merged"]
    np.testing.assert_array_equal(entries[0]["q_wxyz"], [1, 0, 0, 0])
    np.testing.assert_allclose(e57.read_points(str(out / "merged.e57")).points, _expected(pipe, scans), atol=1e-9)


# ------------------------------------------------------------------------------------ per-scan files
def test_a_new_export_into_the_same_folder_replaces_the_files_of_the_one_before(tmp_path):
    """Only the files the earlier export wrote (its manifest) are removed, and only those this one does not
    write again: a scan left out since does not keep its old per-scan file beside the new ones."""
    scans = _scans(n=500)
    pipe = _pipeline(scans, tmp_path)
    out = tmp_path / "out"
    first = export_alignment(pipe, ExportRequest(formats=["ply"], out_dir=out, per_scan=True))
    old = out / "per_scan" / "station_02.ply"
    assert old in first
    (out / "notes.txt").write_text("mine")  # the user's own file in the folder
    (out / "per_scan" / "extra.ply").write_bytes(old.read_bytes())  # not written by an export
    second = export_alignment(pipe, ExportRequest(formats=["ply"], out_dir=out, per_scan=True,
                                                  scans=[scans[0].name, scans[1].name]))
    assert not old.exists() and old not in second
    assert (out / "per_scan" / "station_00.ply").is_file() and (out / "merged.ply").is_file()
    assert (out / "notes.txt").read_text() == "mine" and (out / "per_scan" / "extra.ply").is_file()
    # per-scan files no longer asked for go too (a failed or cancelled export removes nothing: it commits nothing)
    third = export_alignment(pipe, ExportRequest(formats=["ply"], out_dir=out, merged=True, per_scan=False))
    assert not (out / "per_scan" / "station_00.ply").exists() and third == [out / "merged.ply",
                                                                            out / "merged.export.json"]


def test_per_scan_files_in_every_format(tmp_path):
    e57 = pytest.importorskip("e57")  # the independent reader (requirements/test.txt)
    import laspy
    import open3d as o3d

    scans = _scans(n=1500)
    scans[1].name = "site/b.e57#2"  # a multi-scan file's scan name becomes a safe file name
    pipe = _pipeline(scans, tmp_path)
    out = tmp_path / "out"
    paths = export_alignment(
        pipe, ExportRequest(formats=["ply", "laz", "e57"], out_dir=out, merged=False, per_scan=True)
    )
    stems = ["station_00", "site__b_2", "station_02"]
    assert paths == [out / "per_scan" / f"{st}.{ext}" for st in stems for ext in ("ply", "laz", "e57")] + [
        out / "merged.export.json"
    ]
    assert not (out / "merged.ply").exists()
    for s, st in zip(scans, stems, strict=True):
        ref = transform_points(pipe.graph.pose(s.name), s.points)
        pc = o3d.io.read_point_cloud(str(out / "per_scan" / f"{st}.ply"))
        np.testing.assert_allclose(np.asarray(pc.points), ref, atol=1e-9)
        las = laspy.read(out / "per_scan" / f"{st}.laz")
        got = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
        assert np.abs(got - ref).max() <= 0.0005 + 1e-9
        np.testing.assert_allclose(e57.read_points(str(out / "per_scan" / f"{st}.e57")).points, ref, atol=1e-6)
        assert [d["name"] for d in _xml_data3d(_e57_xml(out / "per_scan" / f"{st}.e57"))] == [s.name]


def test_subset_of_scans(tmp_path):
    import open3d as o3d

    scans = _scans(n=1000)
    pipe = _pipeline(scans, tmp_path)
    out = tmp_path / "out"
    export_alignment(pipe, ExportRequest(formats=["ply"], out_dir=out, scans=[scans[2].name, scans[0].name]))
    pc = o3d.io.read_point_cloud(str(out / "merged.ply"))
    np.testing.assert_allclose(np.asarray(pc.points), _expected(pipe, [scans[0], scans[2]]), atol=1e-9)
    with pytest.raises(ExportError, match="unknown scans"):
        export_alignment(pipe, ExportRequest(formats=["ply"], out_dir=out, scans=["nope"]))


def test_left_out_scans_are_not_exported(tmp_path):
    import open3d as o3d

    scans = _scans(n=1000)
    pipe = _pipeline(scans, tmp_path)
    pipe.graph.nodes[scans[1].name].included = False
    out = tmp_path / "out"
    export_alignment(pipe, ExportRequest(formats=["ply"], out_dir=out))
    pc = o3d.io.read_point_cloud(str(out / "merged.ply"))
    np.testing.assert_allclose(np.asarray(pc.points), _expected(pipe, [scans[0], scans[2]]), atol=1e-9)


# -------------------------------------------------------------------------------------- decimation
def test_voxel_decimation_keeps_one_original_point_per_voxel_across_scans(tmp_path):
    from engine.io import read_scan_file

    scans = _scans(n=5000)
    # a second copy of scan 0 at the same place: the merged cloud must not double it
    twin = Scan("twin.ply", Path("/nonexistent/twin.ply"), scans[0].points.copy(), colors=scans[0].colors,
                intensity=scans[0].intensity)
    pipe = _pipeline([*scans, twin], tmp_path)
    pipe.graph.set_poses({"twin.ply": pipe.graph.pose(scans[0].name)})
    out = tmp_path / "out"
    v = 3.0
    export_alignment(pipe, ExportRequest(formats=["ply"], out_dir=out, voxel=v, chunk_points=1300))
    (back,) = read_scan_file(out / "merged.ply")
    offset = np.array(json.loads((out / "merged.export.json").read_text())["offset"])
    ref = _expected(pipe, [*scans, twin])
    keys_out = voxel_keys(back.points, v, offset)
    keys_in = voxel_keys(ref, v, offset)
    assert len(np.unique(keys_out)) == len(keys_out)  # one point per voxel
    assert set(keys_out.tolist()) == set(keys_in.tolist())  # every occupied voxel keeps a point
    from scipy.spatial import cKDTree

    d, _ = cKDTree(ref).query(back.points)
    assert d.max() < 1e-9  # original points, not averages
    manifest = json.loads((out / "merged.export.json").read_text())
    assert manifest["scans"][-1]["points_merged"] == 0  # the twin adds nothing


def test_spacing_decimation_guarantees_the_minimum_spacing():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 10, size=(40000, 3))
    pts[:5000] = np.linspace(0, 10, 5000)[:, None] * [1, 0.2, 0.1]  # an ordered scan line
    dec = SpacingDecimator(0.5)
    kept = [pts[i : i + 7000][dec.select(pts[i : i + 7000])] for i in range(0, len(pts), 7000)]
    out = np.concatenate(kept)
    d, _ = cKDTree(out).query(out, k=2)
    assert d[:, 1].min() >= 0.5
    d_all, _ = cKDTree(out).query(pts)
    assert d_all.max() < 2 * 0.5  # nothing is left uncovered
    assert dec.kept == len(out)
    # deterministic
    dec2 = SpacingDecimator(0.5)
    out2 = np.concatenate([pts[i : i + 7000][dec2.select(pts[i : i + 7000])] for i in range(0, len(pts), 7000)])
    np.testing.assert_array_equal(out, out2)


def test_voxel_decimator_far_from_the_origin_uses_hashed_keys():
    pts = np.array([[0.0, 0, 0], [0.01, 0, 0], [5e6, 0, 0], [5e6 + 0.01, 0, 0], [5e6 + 2.0, 0, 0]])
    dec = VoxelDecimator(1.0)
    keys = voxel_keys(pts, 1.0, np.zeros(3))
    assert keys[0] >= 0 and keys[2] < 0
    np.testing.assert_array_equal(dec.select(pts), [0, 2, 4])
    np.testing.assert_array_equal(dec.select(pts), [])


# ------------------------------------------------------------------------------------- pose tables
def test_pose_tables_round_trip(tmp_path):
    from engine.app.evaluation import load_poses
    from engine.core.graph import Edge

    scans = _scans(n=200)
    pipe = _pipeline(scans, tmp_path)
    T01 = np.linalg.inv(pipe.graph.pose(scans[1].name)) @ pipe.graph.pose(scans[0].name)
    pipe.graph.add_edge(Edge(scans[0].name, scans[1].name, T01, method="test", metrics={"overlap": 0.4}))
    paths = write_pose_tables(pipe.graph, tmp_path / "tables")
    assert [p.name for p in paths] == ["poses.json", "poses.csv", "graph.json"]
    poses, units = load_poses(paths[0])
    assert units == "m" and list(poses) == [s.name for s in scans]
    raw = {e["name"]: np.array(e["world_from_scan"]) for e in json.loads(paths[0].read_text())["scans"]}
    rows = read_pose_csv(paths[1])
    assert list(rows) == [s.name for s in scans]
    for s in scans:
        T = pipe.graph.pose(s.name)
        np.testing.assert_array_equal(raw[s.name], T)  # JSON floats round-trip exactly
        np.testing.assert_allclose(poses[s.name], T, atol=1e-12)
        np.testing.assert_array_equal(row_to_pose(rows[s.name]), T)  # 17 digits: exact
        np.testing.assert_allclose(row_to_pose(rows[s.name], use_quaternion=True), T, atol=1e-12)
        q = np.array([float(rows[s.name][k]) for k in ("qx", "qy", "qz", "qw")])
        assert abs(np.linalg.norm(q) - 1) < 1e-12 and q[3] >= 0
    assert json.loads(paths[2].read_text()) == json.loads(json.dumps(graph_document(pipe.graph)))


def test_pose_tables_unwritable_folder_raises_export_error(tmp_path):
    from engine.core.graph import PoseGraph

    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ExportError) as info:
        write_pose_tables(PoseGraph(["a"]), blocker / "sub")
    assert "poses.json" in str(info.value.path)


# -------------------------------------------------------------------- atomic writes and failures
ALL = ["ply", "las", "laz", "e57"]


def test_cancel_mid_export_leaves_no_file(tmp_path):
    scans = _scans(n=4000)
    pipe = _pipeline(scans, tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    (out / "merged.ply").write_bytes(b"previous export")  # an earlier export stays as it was
    progress = RecordingProgress(cancel_after=4)
    req = ExportRequest(formats=ALL, out_dir=out, per_scan=True, e57_merged_data3d=True, chunk_points=1000)
    with pytest.raises(Cancelled):
        export_alignment(pipe, req, progress)
    assert _listing(out) == ["merged.ply", "per_scan"]  # no temp, no spool, no new file
    assert (out / "merged.ply").read_bytes() == b"previous export"
    assert list((out / "per_scan").iterdir()) == []
    assert progress.events[-1][0] == "finish"


def test_cancel_before_the_first_point(tmp_path):
    scans = _scans(n=500)
    pipe = _pipeline(scans, tmp_path)
    progress = RecordingProgress()
    progress.token.cancel()
    with pytest.raises(Cancelled):
        export_alignment(pipe, ExportRequest(formats=ALL, out_dir=tmp_path / "out"), progress)
    assert _listing(tmp_path / "out") == []


def test_unwritable_destination_raises_export_error_naming_the_path(tmp_path):
    scans = _scans(n=500)
    pipe = _pipeline(scans, tmp_path)
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(ExportError) as info:
        export_alignment(pipe, ExportRequest(formats=["ply"], out_dir=blocker / "out"))
    assert info.value.path == blocker / "out" / "merged.ply"
    assert str(blocker / "out" / "merged.ply") in str(info.value)


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_destination_raises_export_error(tmp_path):
    scans = _scans(n=500)
    pipe = _pipeline(scans, tmp_path)
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o555)
    try:
        with pytest.raises(ExportError) as info:
            export_alignment(pipe, ExportRequest(formats=["las"], out_dir=out))
        assert info.value.path == out / "merged.las"
    finally:
        out.chmod(0o755)
    assert _listing(out) == []


@pytest.mark.parametrize("fmt", ALL)
def test_failing_write_mid_export_raises_export_error_and_cleans_up(tmp_path, monkeypatch, fmt):
    """A disk that fills up mid-export: the writer's OSError becomes an ExportError naming the file."""
    import errno

    from engine.export import writers

    scans = _scans(n=3000)
    pipe = _pipeline(scans, tmp_path)
    cls = {"ply": writers.PlyWriter, "las": writers.LasWriter, "laz": writers.LasWriter, "e57": writers.E57Writer}[fmt]
    real = cls.write
    calls = {"n": 0}

    def failing(self, chunk):
        calls["n"] += 1
        if calls["n"] == 3:
            raise writers._os_error(self.final, OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)))
        return real(self, chunk)

    monkeypatch.setattr(cls, "write", failing)
    out = tmp_path / "out"
    with pytest.raises(ExportError) as info:
        export_alignment(pipe, ExportRequest(formats=[fmt, "ply"] if fmt != "ply" else ["ply"], out_dir=out,
                                             chunk_points=1000))
    assert info.value.path == out / f"merged.{fmt}"
    assert "No space left on device" in str(info.value)
    assert _listing(out) == []


def test_bad_requests_are_config_errors(tmp_path):
    from engine.core.errors import ConfigError

    with pytest.raises(ConfigError, match="formats"):
        ExportRequest.create(formats="ply,xyz", out_dir=tmp_path)
    with pytest.raises(ConfigError, match="nothing to export"):
        ExportRequest.create(formats="ply", out_dir=tmp_path, merged=False)
    with pytest.raises(ConfigError, match="las_scale"):
        ExportRequest.create(formats="las", out_dir=tmp_path, las_scale=0.01)
    with pytest.raises(ConfigError, match="stem"):
        ExportRequest.create(formats="las", out_dir=tmp_path, stem="../x")
    with pytest.raises(ConfigError, match="voxel"):
        ExportRequest(formats="ply", out_dir=tmp_path, voxel=-1.0)  # the constructor too (the GUI uses it)
    assert ExportRequest.create(formats=" PLY, .laz e57", out_dir=tmp_path).formats == ["ply", "laz", "e57"]


# ------------------------------------------------------------------ released scans (re-read files)
def _scan_folder(tmp_path: Path, scans: list[Scan]) -> Path:
    folder = tmp_path / "scans"
    folder.mkdir(exist_ok=True)
    for s in scans:
        write_ply(folder / s.name, s.points, colors=s.colors, intensity=s.intensity)
    return folder


def test_released_scans_are_re_read_from_their_files(tmp_path):
    import laspy

    from engine.io import read_folder

    folder = _scan_folder(tmp_path, _scans(n=3000))
    scans = read_folder(folder).scans
    pipe = Pipeline(scans, work_dir=tmp_path / "work", keep_scans=False)
    assert pipe.scans == {}
    pipe.graph.set_poses(_poses(scans, UTM))
    out = tmp_path / "out"
    export_alignment(pipe, ExportRequest(formats=["laz"], out_dir=out, chunk_points=1000))
    las = laspy.read(out / "merged.laz")
    got = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
    assert np.abs(got - _expected(pipe, scans)).max() <= 0.0005 + 1e-9
    # a source file that changed after the alignment is refused, nothing is written
    s0 = scans[0]
    write_ply(s0.source_path, s0.points + 0.01, colors=s0.colors, intensity=s0.intensity)
    with pytest.raises(ExportError, match="changed since it was aligned"):
        export_alignment(pipe, ExportRequest(formats=["ply"], out_dir=tmp_path / "out2"))
    assert _listing(tmp_path / "out2") == []


# ------------------------------------------------------------------------------- streaming memory
class _RssSampler(threading.Thread):
    """Peak resident set size (from /proc/self/statm) sampled every few milliseconds."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.page = os.sysconf("SC_PAGE_SIZE")
        self.base = self.rss()
        self.peak = self.base
        self._done = threading.Event()

    def rss(self) -> int:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * self.page

    def run(self) -> None:
        while not self._done.is_set():
            self.peak = max(self.peak, self.rss())
            time.sleep(0.005)

    def stop(self) -> int:
        self._done.set()
        self.join()
        self.peak = max(self.peak, self.rss())
        return self.peak - self.base


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/statm").exists(), reason="needs /proc")
def test_streaming_export_needs_a_fraction_of_the_points_memory(tmp_path):
    """Scans of 2.5 M points written as binary PLY files, nothing kept in memory, exported to a merged PLY and
    a merged LAZ: the peak memory growth of the export stays a small fraction of the points' size.

    The peak is bounded by one scan being read plus one chunk per writer, so it does not grow with the
    number of scans: 10 scans (25 M points, 572 MiB of float64 coordinates) run here in about 35 s on two
    cores; with WEDNESDAY_STREAMING_SCANS=20 (50 M points, 1144 MiB, about 60 s, disk-bound) the measured
    peaks were the same: 193 MiB traced (numpy) and 221 MiB resident.
    """
    import gc
    import shutil

    import laspy

    from engine.core.graph import PoseGraph
    from engine.io.ply import read_ply_header

    n_scans, n = int(os.environ.get("WEDNESDAY_STREAMING_SCANS", "10")), 2_500_000
    t_gen = time.perf_counter()
    folder = tmp_path / "scans"
    folder.mkdir()
    rng = np.random.default_rng(7)
    poses = {}
    for i in range(n_scans):
        name = f"s{i:02d}.ply"
        pts = rng.uniform(-25.0, 25.0, size=(n, 3))
        write_ply(folder / name, pts)
        poses[name] = make_transform(so3_exp(np.array([0, 0, 0.3 * i])), UTM + [10.0 * i, 5.0 * i, 0.0])
        if i == 0:
            sample0 = pts[:1000].copy()
        del pts
    results = tmp_path / "results"
    graph = PoseGraph(poses)
    graph.set_poses(poses)
    for nd in graph.nodes.values():
        nd.num_points = n
    write_pose_tables(graph, results)
    gc.collect()
    t_gen = time.perf_counter() - t_gen
    all_points_bytes = n_scans * n * 3 * 8
    out = tmp_path / "out"
    try:
        sampler = _RssSampler()
        sampler.start()
        tracemalloc.start()
        t0 = time.perf_counter()
        try:
            paths = export_results(results, folder, ExportRequest(formats=["ply", "laz"], out_dir=out))
        finally:
            seconds = time.perf_counter() - t0
            _, py_peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            rss_growth = sampler.stop()
        print(
            f"\nsources written in {t_gen:.1f} s; streaming export of {n_scans * n / 1e6:.0f} M points to PLY + LAZ: "
            f"{seconds:.1f} s, peak traced (numpy) {py_peak / 2**20:.0f} MiB, peak RSS growth "
            f"{rss_growth / 2**20:.0f} MiB, all points {all_points_bytes / 2**20:.0f} MiB"
        )
        assert [p.name for p in paths] == ["merged.ply", "merged.laz", "merged.export.json"]
        # one 2.5 M-point scan is 57 MiB of coordinates; reading it costs about three times that
        assert py_peak < 250 * 2**20 and rss_growth < 320 * 2**20
        assert py_peak < 0.5 * all_points_bytes and rss_growth < 0.6 * all_points_bytes
        # the outputs hold every point; spot checks against the transformed sources
        head = read_ply_header(out / "merged.ply")
        assert head.elements[0].count == n_scans * n
        rows = np.memmap(out / "merged.ply", dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("id", "<i4")],
                         mode="r", offset=head.data_offset, shape=(n_scans * n,))
        first = np.stack([rows["x"][:1000], rows["y"][:1000], rows["z"][:1000]], axis=1)
        np.testing.assert_allclose(first, transform_points(poses["s00.ply"], sample0), atol=1e-9)
        assert rows["id"][-1] == n_scans - 1
        del rows
        with laspy.open(out / "merged.laz") as reader:
            assert reader.header.point_count == n_scans * n
            chunk = reader.read_points(1000)
            got = np.stack([np.asarray(chunk.x), np.asarray(chunk.y), np.asarray(chunk.z)], axis=1)
            assert np.abs(got - transform_points(poses["s00.ply"], sample0)).max() <= 0.0005 + 1e-9
    finally:  # gigabytes: do not leave them in pytest's kept temporary folders
        shutil.rmtree(folder, ignore_errors=True)
        shutil.rmtree(out, ignore_errors=True)


# ------------------------------------------------------------------------------------------------ CLI
def _cli(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run(
        [sys.executable, "-m", "engine.cli", *args], capture_output=True, text=True, timeout=timeout, env=env,
        cwd=Path(__file__).resolve().parents[1],
    )


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    from engine.synthetic import make_dataset, save_dataset

    ds = make_dataset(kind="room", n_scans=3, seed=1, points_per_scan=3000)
    folder = tmp_path_factory.mktemp("room")
    save_dataset(ds, folder)
    return folder, ds


def _gt_results(room, tmp_path: Path) -> tuple[Path, dict[str, np.ndarray]]:
    """A results folder holding the ground-truth poses (no registration needed)."""
    from engine.core.graph import PoseGraph

    _, ds = room
    poses = {n: np.asarray(T, dtype=np.float64) for n, T in ds.gt_world_from_scan.items()}
    graph = PoseGraph(poses)
    graph.set_poses(poses)
    results = tmp_path / "results"
    write_pose_tables(graph, results)
    return results, poses


def test_cli_export_from_a_results_folder(room, tmp_path):
    e57 = pytest.importorskip("e57")  # the independent reader (requirements/test.txt)
    import laspy
    import open3d as o3d

    folder, ds = room
    results, poses = _gt_results(room, tmp_path)
    dest = tmp_path / "deliverable"
    r = _cli("export", str(results), "--scans", str(folder), "--format", "ply,las,laz,e57", "--out", str(dest),
             "--per-scan", "-q")
    assert r.returncode == 0, r.stderr
    names = [s.name for s in ds.scans]
    ref = np.concatenate([transform_points(poses[s.name], s.points) for s in ds.scans])
    for ext in ("ply", "las", "laz", "e57"):
        assert (dest / f"merged.{ext}").is_file()
        for s in names:
            assert (dest / "per_scan" / f"{Path(s).stem}.{ext}").is_file()
    for f in ("poses.json", "poses.csv", "graph.json", "merged.export.json"):
        assert (dest / f).is_file()
    # scans were re-read from their PLY files (float32 in the synthetic files: compare to what they hold)
    from engine.io import read_folder

    held = {s.name: s for s in read_folder(folder).scans}
    ref = np.concatenate([transform_points(poses[n], held[n].points) for n in names])
    np.testing.assert_allclose(np.asarray(o3d.io.read_point_cloud(str(dest / "merged.ply")).points), ref, atol=1e-9)
    las = laspy.read(dest / "merged.laz")
    assert np.abs(np.stack([las.x, las.y, las.z], axis=1) - ref).max() <= 0.0005 + 1e-9
    np.testing.assert_allclose(e57.read_points(str(dest / "merged.e57")).points, ref, atol=1e-6)
    # a typo in the format list is an error before anything is written
    bad = _cli("export", str(results), "--scans", str(folder), "--format", "ply,xyz", "--out", str(tmp_path / "x"))
    assert bad.returncode == 1 and "xyz" in bad.stderr
    assert not (tmp_path / "x").exists()


def test_cli_report_from_a_results_folder(room, tmp_path):
    folder, ds = room
    results, _ = _gt_results(room, tmp_path)
    r = _cli("report", str(results), "--scans", str(folder))
    assert r.returncode == 0, r.stderr
    html = (results / "report.html").read_text()
    for s in ds.scans:
        assert s.name in html
    assert (results / "report.pdf").read_bytes()[:5] == b"%PDF-"
    r = _cli("report", str(results), "--scans", str(folder), "--no-pdf", "--out", str(tmp_path / "rep"))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "rep" / "report.html").is_file() and not (tmp_path / "rep" / "report.pdf").exists()


def test_cli_align_with_export_and_report(room, tmp_path):
    """`align --export ... --per-scan` writes OUT/merged.<ext>, per-scan files and the report. Every stage is
    skipped (no registration: the scans stay in their own frames), which exercises the plumbing."""
    import open3d as o3d

    folder, ds = room
    out = tmp_path / "out"
    skips = [a for s in ("pairwise", "spanning_tree", "rotation_averaging", "translation_reestimation",
                         "translation_averaging") for a in ("--skip", s)]
    r = _cli("align", str(folder), "--out", str(out), "--export", "ply,e57,laz", "--per-scan", "-q", *skips)
    assert r.returncode == 0, r.stderr
    for ext in ("ply", "e57", "laz"):
        assert (out / f"merged.{ext}").is_file()
        assert len(list((out / "per_scan").glob(f"*.{ext}"))) == 3
    for f in ("poses.json", "poses.csv", "graph.json", "report.html", "report.pdf", "merged.export.json"):
        assert (out / f).is_file(), f
    pc = o3d.io.read_point_cloud(str(out / "merged.ply"))
    assert len(pc.points) == sum(s.num_points for s in ds.scans)
    bad = _cli("align", str(folder), "--out", str(tmp_path / "bad"), "--export", "ply,obj", *skips)
    assert bad.returncode == 1 and "obj" in bad.stderr


@pytest.mark.slow
def test_cli_align_registers_then_exports(room, tmp_path):
    """A real alignment (pairwise registration included) followed by the export and the report."""
    import laspy

    folder, ds = room
    out = tmp_path / "out"
    r = _cli("align", str(folder), "--out", str(out), "--export", "laz", "--largest-component", "-q")
    assert r.returncode == 0, r.stderr
    poses = {e["name"]: np.array(e["world_from_scan"]) for e in json.loads((out / "poses.json").read_text())["scans"]}
    graph = json.loads((out / "graph.json").read_text())
    included = [s["name"] for s in graph["scans"] if s["included"]]
    las = laspy.read(out / "merged.laz")
    from engine.io import read_folder

    held = {s.name: s for s in read_folder(folder).scans}
    ref = np.concatenate([transform_points(poses[n], held[n].points) for n in included])
    assert np.abs(np.stack([las.x, las.y, las.z], axis=1) - ref).max() <= 0.0005 + 1e-9
    assert "report.html" in os.listdir(out)
