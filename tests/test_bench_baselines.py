"""The benchmarks' baselines on synthetic ground truth.

The dense multi-view ICP diagnostic (bench.baselines.dense_multiview_icp): started near the truth it
returns to it, and the reference scan does not move. The Open3D full recipe
(bench.baselines.open3d_full_recipe): its overlap filter drops a pair of scans that do not overlap, which
is an edge without the filter, and the recipe still returns the right poses; its pairwise cache is reused
by every variant and recomputed when it was written by another version."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from bench.baselines import (
    FULL_RECIPE_CACHE_VERSION,
    FULL_RECIPE_VARIANTS,
    dense_multiview_icp,
    open3d_full_recipe,
    overlap_ratio,
)
from engine.core.geometry import invert, pose_errors
from engine.synthetic import make_dataset


def _clouds(points: dict[str, np.ndarray], voxel: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for name, p in points.items():
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)).voxel_down_sample(voxel)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
        out[name] = (np.asarray(pc.points), np.asarray(pc.normals))
    return out


def _perturb(T: np.ndarray, rng: np.random.Generator, deg: float, shift: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    axis = rng.normal(size=3)
    dT = np.eye(4)
    dT[:3, :3] = Rotation.from_rotvec(np.deg2rad(deg) * axis / np.linalg.norm(axis)).as_matrix()
    dT[:3, 3] = shift * rng.normal(size=3) / np.sqrt(3)
    return dT @ T


@pytest.fixture(scope="module")
def scene():
    ds = make_dataset(kind="object", n_scans=4, seed=7, points_per_scan=8000, noise=0.0, overlap="random",
                      overlap_range=(0.5, 0.9))
    points = {s.name: s.points for s in ds.scans}
    extent = float(np.ptp(np.concatenate(list(points.values())), axis=0).max())
    return points, ds.gt_world_from_scan, extent


def _relative_errors(P: dict, gt: dict) -> np.ndarray:
    names = sorted(gt)
    return np.array([pose_errors(invert(P[a]) @ P[b], invert(gt[a]) @ gt[b])
                     for i, a in enumerate(names) for b in names[i + 1:]])


def test_returns_to_the_truth_from_a_perturbed_start(scene) -> None:
    points, gt, extent = scene
    voxel = extent / 150
    clouds = _clouds(points, voxel)
    ref = sorted(gt)[0]
    rng = np.random.default_rng(0)
    start = {n: T if n == ref else _perturb(T, rng, 1.0, 0.5 * voxel) for n, T in gt.items()}
    before = _relative_errors(start, gt)
    out, info = dense_multiview_icp(clouds, start, ref, voxel)
    after = _relative_errors(out, gt)
    assert before[:, 0].max() > 0.9  # the start is really off
    assert after[:, 0].max() < 0.05, after  # degrees, on noise-free scans of one surface
    assert after[:, 1].max() < 0.1 * voxel
    assert info["iterations"] >= 2
    np.testing.assert_array_equal(out[ref], gt[ref])


def test_the_truth_is_a_fixed_point_within_sampling(scene) -> None:
    points, gt, extent = scene
    voxel = extent / 150
    out, _ = dense_multiview_icp(_clouds(points, voxel), gt, sorted(gt)[0], voxel)
    assert _relative_errors(out, gt)[:, 0].max() < 0.05


# ------------------------------------------------------------------ the Open3D full recipe


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """Four views around a synthetic object, each overlapping the next; the first and the last do not
    overlap. The recipe's pairs are computed once, into a cache the tests share."""
    from engine.core.o3dutil import open3d as limited_open3d

    limited_open3d()  # the engine's thread limit: open3d's RANSAC and ICP give the same result every run
    ds = make_dataset(kind="object", n_scans=4, seed=7, points_per_scan=6000, noise=0.0, overlap="chain")
    points = {s.name: s.points for s in ds.scans}
    extent = float(np.ptp(np.concatenate(list(points.values())), axis=0).max())
    names = sorted(points)
    overlap = ds.overlap_matrix()
    first, last = ds.names.index(names[0]), ds.names.index(names[-1])
    assert max(overlap[first, last], overlap[last, first]) < 0.1  # the pair really does not overlap
    cache = tmp_path_factory.mktemp("open3d") / "pairs.npz"
    return points, ds.gt_world_from_scan, extent / 60, str(cache), (names[0], names[-1])


def test_overlap_ratio_counts_correspondences_over_the_smaller_cloud() -> None:
    info = np.zeros((6, 6))
    info[5, 5] = 30.0
    assert overlap_ratio(info, 100, 200) == pytest.approx(0.3)
    assert overlap_ratio(info, 200, 100) == pytest.approx(0.3)


def test_overlap_filter_drops_the_pair_that_does_not_overlap(chain) -> None:
    points, gt, voxel, cache, far = chain
    unfiltered = open3d_full_recipe(points, voxel, cache=cache, min_overlap=None)
    assert far in unfiltered.edges and not unfiltered.dropped  # without the filter, an edge of the graph
    out = open3d_full_recipe(points, voxel, cache=cache)  # the default: overlap >= 0.3, spanning-tree start
    assert out.cached  # the filter works on the cached pairs
    assert far in out.dropped and far not in out.edges
    assert len(out.edges) + len(out.dropped) == len(unfiltered.edges)
    assert not out.unreached  # the kept pairs still connect every scan
    err = _relative_errors(out.poses, gt)
    assert err[:, 0].max() < 0.5, err  # degrees
    assert err[:, 1].max() < 0.5 * voxel, err
    np.testing.assert_allclose(out.poses[far[0]], np.eye(4), atol=1e-12)  # reference node: the first scan


def test_every_variant_runs_on_the_cached_pairs(chain) -> None:
    points, gt, voxel, cache, far = chain
    open3d_full_recipe(points, voxel, cache=cache)
    for variant in FULL_RECIPE_VARIANTS:
        out = open3d_full_recipe(points, voxel, cache=cache, **variant.kwargs())
        assert out.cached, variant.label
        assert set(out.poses) == set(points)
        if variant.odometry == "name-order":  # consecutive pairs are odometry: never filtered
            names = sorted(points)
            assert not set(zip(names, names[1:], strict=False)) & set(out.dropped), variant.label
    assert FULL_RECIPE_VARIANTS[0].kwargs() == {"odometry": "spanning-tree", "min_overlap": 0.3, "overlap_info": "icp"}
    with pytest.raises(ValueError):
        open3d_full_recipe(points, voxel, cache=cache, odometry="name")


def test_a_cache_of_another_version_is_recomputed(chain, tmp_path) -> None:
    points, _, voxel, _, _ = chain
    two = dict(sorted(points.items())[:2])  # one pair: quick to register
    cache = tmp_path / "pairs.npz"
    T = np.eye(4)
    np.savez(cache, i=[0], j=[1], T=[T], info=[np.eye(6)], seconds=1.0)  # the cache before version 2
    out = open3d_full_recipe(two, voxel, cache=str(cache), min_overlap=None)
    assert not out.cached
    with np.load(cache) as z:
        assert int(z["version"]) == FULL_RECIPE_CACHE_VERSION
        assert list(z["names"]) == sorted(two)
        assert len(z["points"]) == 2
    again = open3d_full_recipe(two, voxel, cache=str(cache), min_overlap=None)
    assert again.cached
    for n in two:
        np.testing.assert_array_equal(again.poses[n], out.poses[n])
    other_voxel = open3d_full_recipe(two, voxel * 1.1, cache=str(cache), min_overlap=None)
    assert not other_voxel.cached
