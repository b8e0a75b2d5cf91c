"""The benchmarks' dense multi-view ICP diagnostic (bench.baselines.dense_multiview_icp) on synthetic
ground truth: started near the truth it returns to it, and the reference scan does not move."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from bench.baselines import dense_multiview_icp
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
