"""Per-scan features of the diffusion refinement (engine.diffusion.features)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from engine.core.config import ClassicalMatcherConfig, ResolutionConfig
from engine.core.errors import StageError
from engine.core.geometry import make_transform, random_rotation, transform_points
from engine.diffusion import features as ft
from engine.matching.preprocess import prepare_scan
from engine.matching.resolution import choose_resolution
from engine.synthetic import make_dataset


@pytest.fixture(scope="module")
def working():
    ds = make_dataset("object", 2, seed=5, points_per_scan=4000)
    res = choose_resolution([s.points for s in ds.scans], ResolutionConfig(), 0)
    return [prepare_scan(s, res, ClassicalMatcherConfig()) for s in ds.scans], res


def test_descriptor_shape_and_determinism(working):
    scans, res = working
    ex = ft.DescriptorFeatures()
    a = ex(scans[0], res.median_extent, res.voxel)
    b = ex(scans[0], res.median_extent, res.voxel)
    assert a.shape == (ex.dim,) == (ft.FPFH_DIM + ft.SHAPE_DIM,)
    assert a.dtype == np.float32 and np.isfinite(a).all()
    np.testing.assert_array_equal(a, b)
    # each 11-bin block of the squared FPFH part sums to 1
    np.testing.assert_allclose((a[:33].astype(np.float64) ** 2).reshape(3, 11).sum(1), 1.0, atol=1e-5)
    assert not np.allclose(a, ex(scans[1], res.median_extent, res.voxel))


def test_shape_statistics_follow_the_frame():
    rng = np.random.default_rng(0)
    p = rng.uniform(-1, 1, (2000, 3)) * [2.0, 1.0, 0.5]
    s0 = ft.shape_statistics(p, 4.0, False)
    T = make_transform(random_rotation(rng), [3.0, 0.0, 1.0])
    s1 = ft.shape_statistics(transform_points(T, p), 4.0, False)
    np.testing.assert_allclose(s1[:3], (T[:3, :3] @ p.mean(0) + T[:3, 3]) / 4.0, atol=1e-5)
    # principal extents are frame invariant, the centroid and moments are not
    np.testing.assert_allclose(s0[9:12], s1[9:12], atol=1e-5)
    assert not np.allclose(s0[:9], s1[:9])
    # point order does not matter
    np.testing.assert_allclose(ft.shape_statistics(p[::-1], 4.0, False), s0, atol=1e-6)
    assert ft.shape_statistics(np.zeros((0, 3)), 1.0, False).shape == (ft.SHAPE_DIM,)


def test_mean_fpfh_of_bad_input_is_zero():
    assert not ft.mean_fpfh(np.zeros((0, 33))).any()
    assert not ft.mean_fpfh(np.ones((5, 7))).any()


def test_make_extractor_errors():
    assert isinstance(ft.make_extractor("descriptor"), ft.DescriptorFeatures)
    with pytest.raises(StageError, match="unknown feature extractor"):
        ft.make_extractor("pointnet")
    with pytest.raises(StageError, match="weights expect 7"):
        ft.make_extractor("descriptor", 7)


def test_odin_unavailable_with_missing_weights(tmp_path: Path):
    ok, why = ft.odin_available(tmp_path / "nope.pt")
    assert not ok and ("not found" in why or "does not import" in why)
    with pytest.raises(StageError, match="not available"):
        ft.OdinFeatures(tmp_path / "nope.pt")


def test_scan_features_rejects_non_finite(working):
    scans, res = working

    class Bad:
        name, dim = "bad", 3

        def __call__(self, scan, scale, voxel):
            return np.array([0.0, np.nan, 1.0])

    with pytest.raises(StageError, match="not finite"):
        ft.scan_features(Bad(), scans, res.median_extent, res.voxel)


@pytest.mark.skipif(not ft.odin_available()[0], reason="engine.odin or its weights are not available")
def test_odin_adapter_pools_superpoint_features(working):
    scans, res = working
    ex = ft.OdinFeatures()
    f = ex(scans[0], res.median_extent, res.voxel)
    assert f.shape == (ex.dim,) and np.isfinite(f).all()
    np.testing.assert_array_equal(f[-ft.SHAPE_DIM:], ft.shape_statistics(scans[0].coarse, res.median_extent,
                                                                          scans[0].range_image))

