"""Tests of the synthetic dataset generator (engine.synthetic)."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from engine import synthetic as sy
from engine.core.geometry import invert, pose_errors, relative_pose, rotation_angle, transform_points
from engine.core.scan import Scan
from engine.synthetic import dataset as sy_dataset
from engine.synthetic import mesh as sy_mesh


def _connected(n: int, pairs: list[tuple[int, int]]) -> bool:
    if n <= 1:
        return True
    if not pairs:
        return False
    a = np.asarray(pairs)
    G = coo_matrix((np.ones(len(a)), (a[:, 0], a[:, 1])), shape=(n, n))
    return connected_components(G, directed=False)[0] == 1


def _read_ply(path) -> np.ndarray:
    """Minimal binary little-endian PLY reader (vertex element only) for the round-trip test."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    assert header[0] == "ply"
    assert header[1] == "format binary_little_endian 1.0"
    types = {"double": "<f8", "float": "<f4", "uchar": "u1"}
    n = None
    fields = []
    for line in header:
        parts = line.split()
        if parts[0] == "element":
            assert parts[1] == "vertex"
            n = int(parts[2])
        elif parts[0] == "property":
            fields.append((parts[2], types[parts[1]]))
    rec = np.frombuffer(data[end:], dtype=np.dtype(fields), count=n)
    assert len(data) == end + rec.nbytes
    return rec


# ----------------------------------------------------------------------------------------------- scenes


@pytest.mark.parametrize(
    "make", [sy.make_room_scene, sy.make_object_scene, sy.make_site_scene], ids=["room", "object", "site"]
)
def test_scene_meshes_valid_and_deterministic(make):
    m1 = make(np.random.default_rng(3))
    m2 = make(np.random.default_rng(3))
    m3 = make(np.random.default_rng(4))
    assert m1.vertices.ndim == 2 and m1.vertices.shape[1] == 3
    assert m1.triangles.ndim == 2 and m1.triangles.shape[1] == 3
    assert np.isfinite(m1.vertices).all()
    assert m1.triangles.min() >= 0 and m1.triangles.max() < m1.num_vertices
    assert m1.colors.shape == (m1.num_triangles, 3) and m1.colors.dtype == np.uint8
    assert m1.reflectivity.shape == (m1.num_triangles,)
    assert (m1.reflectivity > 0).all() and (m1.reflectivity <= 1).all()
    assert m1.part_ids.shape == (m1.num_triangles,)
    assert m1.triangle_areas().sum() > 0
    np.testing.assert_array_equal(m1.vertices, m2.vertices)
    np.testing.assert_array_equal(m1.triangles, m2.triangles)
    np.testing.assert_array_equal(m1.colors, m2.colors)
    assert m1.vertices.shape != m3.vertices.shape or not np.array_equal(m1.vertices, m3.vertices)
    legacy = m1.to_open3d()
    assert len(legacy.triangles) == m1.num_triangles


def test_room_scene_has_structure():
    m = sy.make_room_scene(
        np.random.default_rng(0), size=(6, 5, 2.7), n_objects=14, l_shape=True, partition=True
    )
    lo, hi = m.bounds()
    np.testing.assert_allclose(lo[2], 0.0, atol=1e-9)
    assert hi[2] == pytest.approx(2.7, abs=0.3)
    # many parts (furniture, clutter), many normal directions (not just six planes)
    assert len(np.unique(m.part_ids)) > 60
    n = m.triangle_normals()
    dirs = np.unique(np.round(n, 1), axis=0)
    assert len(dirs) > 30


def test_object_scene_is_closed_bumpy_surface():
    size = 0.15
    m = sy.make_object_scene(np.random.default_rng(1), size=size)
    r = np.linalg.norm(m.vertices, axis=1)
    assert 0.4 * size < np.median(r) < 1.6 * size
    assert r.std() / r.mean() > 0.05  # not a plain sphere
    # closed: every edge of the body is shared by exactly two triangles
    body = m.triangles[m.part_ids == m.part_ids[0]]
    e = np.sort(np.concatenate([body[:, [0, 1]], body[:, [1, 2]], body[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert (counts == 2).all()


# ---------------------------------------------------------------------------------------------- sensors


def _plane_mesh(z: float) -> sy.SceneMesh:
    v = np.array([[-50, -50, z], [50, -50, z], [50, 50, z], [-50, 50, z]], dtype=np.float64)
    t = np.array([[0, 1, 2], [0, 2, 3]])
    return sy.SceneMesh(
        v, t, np.full((2, 3), 200, np.uint8), np.full(2, 0.8, np.float32), np.zeros(2, np.int32)
    )


def test_rgbd_noise_model_on_a_plane():
    z0 = 2.0
    mesh = _plane_mesh(z0)
    T = np.eye(4)  # camera looks along +z: the plane is fronto-parallel at depth 2
    s = sy.scan_rgbd(mesh, T, 0, 160, 120, 50.0, 4.0, depth_quantization=0.0, dropout=0.0)
    assert s.num_points > 0.95 * 160 * 120
    assert s.colors is not None and s.colors.shape == (s.num_points, 3)
    sigma = 0.0012 + 0.0019 * (z0 - 0.4) ** 2
    assert np.std(s.points[:, 2]) == pytest.approx(sigma, rel=0.1)
    assert np.mean(s.points[:, 2]) == pytest.approx(z0, abs=3 * sigma / math.sqrt(s.num_points) + 1e-4)
    np.testing.assert_allclose(s.sigma, sigma, rtol=1e-5)
    # quantisation: depths take few distinct disparity levels
    q = sy.scan_rgbd(mesh, T, 0, 160, 120, 50.0, 4.0, noise_scale=0.0, depth_quantization=0.00285)
    levels = np.unique(np.round(1.0 / q.points[:, 2], 9))
    assert len(levels) <= 2
    assert np.abs(q.points[:, 2] - z0).max() <= 0.5 * 0.00285 * z0**2 * 1.05
    # noiseless: exactly on the plane
    e = sy.scan_rgbd(mesh, T, 0, 80, 60, 50.0, 4.0, noise_scale=0.0, depth_quantization=0.0)
    np.testing.assert_allclose(e.points[:, 2], z0, atol=1e-5)
    # grazing incidence: most pixels go missing
    G = np.eye(4)
    G[:3, :3] = sy_mesh._look_rotation(np.array([1.0, 0.0, 0.2]))
    kw = dict(noise_scale=0.0, depth_quantization=0.0, dropout=0.0, edge_drop=0.0, max_range=30.0)
    graze = sy.scan_rgbd(mesh, G, 0, 80, 60, 30.0, **kw)
    no_graze = sy.scan_rgbd(mesh, G, 0, 80, 60, 30.0, grazing_deg=(89.9, 90.0), **kw)
    assert graze.num_points < 0.7 * no_graze.num_points


def test_rgbd_frame_and_outliers():
    mesh = sy.make_room_scene(np.random.default_rng(2))
    Lx, Ly, H = mesh.meta["size"]
    R = sy_mesh._look_rotation(np.array([1.0, 0.3, -0.3]))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [Lx / 2, Ly / 2, 1.5]
    s = sy.scan_rgbd(mesh, T, np.random.default_rng(0), 200, 150, outlier_fraction=0.1, max_points=10000)
    assert s.num_points == 10000
    assert s.is_outlier.mean() == pytest.approx(0.1, abs=0.002)
    np.testing.assert_allclose(s.world_from_scan, T)
    inl = s.points[~s.is_outlier]
    assert (inl[:, 2] >= 0.4 * 0.99).all() and (inl[:, 2] <= 4.0 * 1.1).all()
    # within the horizontal field of view (60 degrees)
    assert np.abs(np.arctan2(inl[:, 0], inl[:, 2])).max() <= math.radians(30.5)
    r = sy.scan_rgbd(mesh, T, np.random.default_rng(0), 200, 150, random_frame=True, frame_translation=5.0)
    assert not np.allclose(r.world_from_scan, T)
    d = mesh.distance(r.world_points())
    assert np.mean(d < 4 * r.sigma + 1e-5) > 0.95


def test_terrestrial_scanner():
    mesh = sy.make_site_scene(np.random.default_rng(5))
    origin = np.array([0.0, 0.0, 0.0])
    # stand on the ground: find the ground height below the origin
    b = sy_dataset._DatasetBuilder("site", "terrestrial", mesh, np.random.default_rng(0), 1.0, 0.0, 1000, False)
    for x in np.linspace(-20, 20, 41):
        gz = b._ground_z(float(x), 0.0)
        if gz is not None and sy_mesh._footprint_free(mesh.meta["obstacles"], float(x), 0.0, 1.0):
            origin = np.array([x, 0.0, gz + 1.6])
            break
    s = sy.scan_terrestrial(mesh, origin, 0, 1.0, 1.0, (-40, 60), 40.0, 0.005, outlier_fraction=0.05)
    assert s.intensity is not None and s.intensity.dtype == np.float32
    assert (s.intensity >= 0).all() and (s.intensity <= 1).all()
    rng_ = np.linalg.norm(s.points, axis=1)
    inl = ~s.is_outlier
    assert rng_[inl].min() >= 0.5 - 0.05 and rng_[inl].max() <= 40.0 + 0.05
    assert s.is_outlier.mean() == pytest.approx(0.05, abs=0.003)
    np.testing.assert_allclose(s.world_from_scan[:3, 3], origin)
    np.testing.assert_allclose(s.world_from_scan[2, :3], [0, 0, 1], atol=1e-12)  # levelled, random heading
    d = mesh.distance(s.world_points())
    assert np.mean(d[inl] < 4 * 0.005) > 0.95
    assert np.mean(d[~inl] > 4 * 0.005) > 0.5  # outliers are mostly off the surface
    # elevation angles within the field of view
    el = np.degrees(np.arcsin(s.points[inl, 2] / rng_[inl]))
    assert el.min() > -40.5 and el.max() < 60.5


# ---------------------------------------------------------------------------------------------- datasets


def test_dataset_is_deterministic():
    kw = dict(points_per_scan=3000, outlier_fraction=0.05, random_frames=True)
    a = sy.make_dataset("room", 3, seed=7, **kw)
    b = sy.make_dataset("room", 3, seed=7, **kw)
    c = sy.make_dataset("room", 3, seed=8, **kw)
    assert a.names == b.names == ["scan_000.ply", "scan_001.ply", "scan_002.ply"]
    for sa, sb in zip(a.scans, b.scans, strict=True):
        np.testing.assert_array_equal(sa.points, sb.points)
        np.testing.assert_array_equal(sa.colors, sb.colors)
        np.testing.assert_array_equal(a.gt_world_from_scan[sa.name], b.gt_world_from_scan[sb.name])
        np.testing.assert_array_equal(a.outlier_masks[sa.name], b.outlier_masks[sb.name])
    assert not np.array_equal(a.scans[0].points, c.scans[0].points)


@pytest.fixture(scope="module")
def datasets():
    out = {}
    for key, kw in {
        "room": dict(kind="room"),
        "room_tls": dict(kind="room", sensor="terrestrial"),
        "object": dict(kind="object"),
        "site": dict(kind="site"),
    }.items():
        out[key] = sy.make_dataset(n_scans=8, seed=21, points_per_scan=5000, outlier_fraction=0.05, **kw)
    return out


@pytest.mark.parametrize("key", ["room", "room_tls", "object", "site"])
def test_gt_poses_map_scans_onto_the_surface(datasets, key):
    ds = datasets[key]
    for scan in ds.scans:
        assert isinstance(scan, Scan)
        assert scan.num_points == 5000
        assert scan.world_from_scan_prior is None
        T = ds.gt_world_from_scan[scan.name]
        assert T.shape == (4, 4)
        pw = transform_points(T, scan.points)
        inl = ~ds.outlier_masks[scan.name]
        assert inl.mean() == pytest.approx(0.95, abs=0.005)
        sig = ds.point_sigma[scan.name]
        d = ds.mesh.distance(pw)
        assert np.mean(d[inl] < 4 * sig[inl] + 1e-5) >= 0.95
        assert np.mean(d[~inl] > 4 * np.median(sig[inl])) > 0.5
        # the sensor origin stored in the dataset is where the scan was taken from
        o = ds.sensor_origins[scan.name]
        assert np.linalg.norm(pw[inl] - o, axis=1).min() > 0.1 * (0.15 if key == "object" else 1.0)


@pytest.mark.parametrize("kind", ["room", "object", "site"])
def test_noiseless_scans_lie_exactly_on_the_surface(kind):
    ds = sy.make_dataset(kind, 2, seed=3, noise=0.0, points_per_scan=2000, random_frames=True)
    for n in ds.names:
        d = ds.mesh.distance(ds.world_points(n))
        assert np.quantile(d, 0.99) < 2e-4


def test_random_frames_are_not_world_aligned():
    ds = sy.make_dataset("site", 3, seed=2, points_per_scan=2000, random_frames=True)
    for n, T in ds.gt_world_from_scan.items():
        assert rotation_angle(T[:3, :3]) > 1e-3
        # the scan frame is a rigid transform of the world: distances are preserved
        p = ds.scan(n).points[:50]
        q = ds.world_points(n)[:50]
        np.testing.assert_allclose(
            np.linalg.norm(p[1:] - p[:-1], axis=1), np.linalg.norm(q[1:] - q[:-1], axis=1), rtol=1e-9
        )
        np.testing.assert_allclose(np.linalg.det(T[:3, :3]), 1.0, atol=1e-9)


@pytest.mark.parametrize("key", ["room", "object", "site"])
def test_overlap_graph_is_connected_with_partial_overlaps(datasets, key):
    ds = datasets[key]
    M = ds.overlap_matrix()
    n = len(ds.scans)
    assert M.shape == (n, n)
    np.testing.assert_allclose(np.diag(M), 1.0)
    assert (M >= 0).all() and (M <= 1).all()
    S = np.minimum(M, M.T)
    off = S[~np.eye(n, dtype=bool)]
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n) if S[i, j] >= 0.1]
    assert _connected(n, pairs)
    # each scan overlaps the scan it was placed from, partially
    idx = {nm: i for i, nm in enumerate(ds.names)}
    for child, parent in ds.parents.items():
        if parent is None:
            continue
        o = S[idx[child], idx[parent]]
        assert 0.15 <= o <= 0.9, (child, parent, o)
    assert ((off > 0.1) & (off < 0.85)).any()
    assert (off < 0.05).any()  # some pairs do not overlap
    assert ds.overlap_graph(0.1) and all(o >= 0.1 for _, _, o in ds.overlap_graph(0.1))


@pytest.mark.parametrize("kind", ["room", "object", "site"])
def test_random_placement_is_connected(kind):
    ds = sy.make_dataset(kind, 6, seed=4, points_per_scan=2000, overlap="random")
    M = ds.overlap_matrix()
    S = np.minimum(M, M.T)
    pairs = [(i, j) for i in range(6) for j in range(i + 1, 6) if S[i, j] >= 0.1]
    assert _connected(6, pairs)


def test_save_dataset_layout(tmp_path):
    ds = sy.make_dataset("site", 2, seed=1, points_per_scan=1500)
    gt_path = sy.save_dataset(ds, tmp_path / "out")
    assert gt_path == tmp_path / "out" / "gt_world_from_scan.json"
    gt = json.loads(gt_path.read_text())
    assert list(gt) == ["convention", "units", "world_from_scan"]
    assert (
        gt["convention"]
        == "p_world = T @ [x, y, z, 1]^T (T maps scan coordinates into the common world frame)"
    )
    assert gt["units"] == "m"
    assert sorted(gt["world_from_scan"]) == ds.names
    for name, T in gt["world_from_scan"].items():
        np.testing.assert_array_equal(np.array(T), ds.gt_world_from_scan[name])
        rec = _read_ply(tmp_path / "out" / name)
        scan = ds.scan(name)
        assert rec.dtype.names[:3] == ("x", "y", "z") and rec.dtype["x"] == np.dtype("<f8")
        np.testing.assert_array_equal(np.stack([rec["x"], rec["y"], rec["z"]], 1), scan.points)
        np.testing.assert_array_equal(rec["intensity"], scan.intensity)
    # RGB-D scans carry colours
    room = sy.make_dataset("room", 1, seed=1, points_per_scan=1000)
    sy.save_dataset(room, tmp_path / "room")
    rec = _read_ply(tmp_path / "room" / "scan_000.ply")
    np.testing.assert_array_equal(np.stack([rec["red"], rec["green"], rec["blue"]], 1), room.scans[0].colors)
    assert not list((tmp_path / "room").glob("*.tmp"))


def test_make_dataset_runtime():
    t0 = time.perf_counter()
    ds = sy.make_dataset("room", 8, seed=0, points_per_scan=20000)
    dt = time.perf_counter() - t0
    assert [s.num_points for s in ds.scans] == [20000] * 8
    assert dt < 10.0, f"make_dataset took {dt:.1f} s"


def test_invalid_arguments():
    with pytest.raises(ValueError):
        sy.make_dataset("cave", 2)
    with pytest.raises(ValueError):
        sy.make_dataset("room", 2, overlap="star")
    with pytest.raises(ValueError):
        sy.make_dataset("object", 2, sensor="terrestrial")
    with pytest.raises(ValueError):
        sy.make_dataset("site", 2, scene=sy.make_object_scene(0))
    with pytest.raises(ValueError):
        sy.make_pose_graph_problem(10, 5, 0)  # fewer than n - 1 edges
    with pytest.raises(ValueError):
        sy.make_pose_graph_problem(5, 11, 0)  # more than n (n - 1) / 2


# ------------------------------------------------------------------------------------------- pose graphs


def _index_pairs(prob: sy.PoseGraphProblem) -> np.ndarray:
    idx = {n: i for i, n in enumerate(prob.names)}
    return np.array([(idx[e.source], idx[e.target]) for e in prob.edges])


def test_pose_graph_problem_structure():
    prob = sy.make_pose_graph_problem(200, 900, np.random.default_rng(0), outlier_fraction=0.2)
    gt, edges = prob  # unpacks as (poses, edges)
    assert len(gt) == 200 and len(edges) == 900
    pairs = _index_pairs(prob)
    assert (pairs[:, 0] != pairs[:, 1]).all()
    und = np.sort(pairs, axis=1)
    assert len(np.unique(und, axis=0)) == 900  # no duplicate (or reversed duplicate) edges
    assert _connected(200, [tuple(p) for p in pairs])
    inl = np.array([not e.is_outlier for e in edges])
    assert (~inl).sum() == 180
    assert _connected(200, [tuple(p) for p in pairs[inl]])  # outliers taken from the extra edges
    # prefers nearby nodes: edges are much shorter than random pairs
    pos = prob.positions
    lengths = np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=1)
    rnd = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    assert np.median(lengths) < 0.3 * np.median(rnd)
    # both edge directions occur
    assert 0.3 < np.mean(pairs[:, 0] < pairs[:, 1]) < 0.7
    for T in gt.values():
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)


def test_pose_graph_noiseless_inliers_equal_ground_truth():
    prob = sy.make_pose_graph_problem(
        60, 200, 1, rot_noise_deg=0.0, trans_noise=0.0, outlier_fraction=0.1, scene_size=(30.0, 20.0, 3.0)
    )
    gt = prob.gt_world_from_scan
    for e in prob.edges:
        T_rel = relative_pose(gt[e.target], gt[e.source])
        np.testing.assert_allclose(e.true_target_from_source, T_rel, atol=1e-9)
        if e.is_outlier:
            rot, _ = pose_errors(e.target_from_source, T_rel)
            assert rot >= 30.0 - 1e-6
        else:
            np.testing.assert_allclose(e.target_from_source, T_rel, atol=1e-9)
    assert sum(e.is_outlier for e in prob.edges) == 20


def test_pose_graph_noise_levels():
    prob = sy.make_pose_graph_problem(300, 2000, 2, rot_noise_deg=2.0, trans_noise=0.05)
    rot = np.array([pose_errors(e.target_from_source, e.true_target_from_source)[0] for e in prob.edges])
    tr = np.array([pose_errors(e.target_from_source, e.true_target_from_source)[1] for e in prob.edges])
    # per-axis N(0, sigma): RMS angle = sqrt(3) sigma, RMS translation error = sqrt(3) sigma
    assert np.sqrt(np.mean(rot**2)) == pytest.approx(2.0 * math.sqrt(3), rel=0.1)
    assert np.sqrt(np.mean(tr**2)) == pytest.approx(0.05 * math.sqrt(3), rel=0.1)


def test_pose_graph_correspondences_consistent():
    corr_noise = 0.01
    prob = sy.make_pose_graph_problem(
        50,
        150,
        3,
        rot_noise_deg=1.0,
        trans_noise=0.05,
        outlier_fraction=0.2,
        n_correspondences=40,
        corr_noise=corr_noise,
        corr_outlier_fraction=0.25,
    )
    gt = prob.gt_world_from_scan
    flags = []
    for e in prob.edges:
        assert e.source_points.shape == e.target_points.shape == (40, 3)
        co = e.correspondence_is_outlier
        flags.append(co)
        T_use = e.target_from_source if e.is_outlier else e.true_target_from_source
        res = np.linalg.norm(transform_points(T_use, e.source_points) - e.target_points, axis=1)
        assert (res[~co] < 6 * corr_noise).all()
        if co.any():
            assert np.median(res[co]) > 10 * corr_noise
        if not e.is_outlier:
            # the source points are real points seen from the source pose (world points near both nodes)
            pw = transform_points(gt[e.source], e.source_points)
            pt = transform_points(gt[e.target], e.target_points[~co])
            np.testing.assert_allclose(pw[~co], pt, atol=6 * corr_noise)
        else:
            # a wrong registration: its correspondences do not agree with the true pose
            res_true = np.linalg.norm(
                transform_points(e.true_target_from_source, e.source_points) - e.target_points, axis=1
            )
            assert np.median(res_true) > 10 * corr_noise
    assert np.mean(np.concatenate(flags)) == pytest.approx(0.25, abs=0.03)


def test_pose_graph_scales():
    t0 = time.perf_counter()
    prob = sy.make_pose_graph_problem(1000, 10000, 0, outlier_fraction=0.1)
    dt = time.perf_counter() - t0
    assert len(prob.edges) == 10000
    assert _connected(1000, [tuple(p) for p in _index_pairs(prob)])
    assert dt < 3.0, f"1000 nodes / 10000 edges took {dt:.2f} s"
    t0 = time.perf_counter()
    sy.make_pose_graph_problem(1000, 10000, 0, n_correspondences=30, corr_outlier_fraction=0.2)
    assert time.perf_counter() - t0 < 5.0


def test_pose_graph_problem_to_pose_graph():
    prob = sy.make_pose_graph_problem(20, 40, 5, n_correspondences=10)
    g = prob.to_pose_graph()
    assert sorted(g.names) == sorted(prob.names)
    assert len(g.edges) == 40
    assert g.is_connected()
    e0 = prob.edges[0]
    ge = g.edge(e0.source, e0.target)
    np.testing.assert_allclose(ge.target_from_source, e0.target_from_source, atol=1e-9)
    assert ge.num_correspondences == 10
    np.testing.assert_allclose(invert(invert(ge.target_from_source)), ge.target_from_source, atol=1e-12)
