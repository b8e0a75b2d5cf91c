"""Levelled setups (engine/matching/level.py): the 4-DoF estimators, the up axis from a scan's data, the
decision for auto/on/off, and a levelled survey aligned end to end in heading and translation only."""

from __future__ import annotations

import math

import numpy as np
import pytest

from engine.app.pipeline import Pipeline
from engine.core.config import ClassicalMatcherConfig, PipelineConfig, ResolutionConfig
from engine.core.errors import ConfigError
from engine.core.geometry import invert, make_transform, pose_errors, so3_exp, transform_points
from engine.core.scan import Scan
from engine.matching.level import (
    LEVEL_TOLERANCE_DEG,
    MEASURED_UP_ERROR_DEG,
    decide_levelled,
    estimate_up,
    kabsch_yaw,
    nearest_yaw,
    point_to_plane_icp_yaw,
    rot_z,
    tilt_deg,
)
from engine.matching.preprocess import prepare_scan
from engine.matching.resolution import Resolution, choose_resolution
from engine.synthetic import make_dataset
from engine.synthetic.scenes import make_room_scene, make_site_scene
from engine.synthetic.sensors import scan_rgbd, scan_terrestrial


def test_kabsch_yaw_recovers_heading_and_translation() -> None:
    rng = np.random.default_rng(0)
    A = rng.normal(size=(2, 40, 3)) * 5
    R, t = rot_z(np.array([0.7, -2.9])), np.array([[1.0, -2.0, 0.3], [10.0, 4.0, -1.0]])
    B = np.einsum("hij,hkj->hki", R, A) + t[:, None]
    R2, t2 = kabsch_yaw(A, B + rng.normal(scale=1e-3, size=B.shape))
    np.testing.assert_allclose(R2, R, atol=1e-3)
    np.testing.assert_allclose(t2, t, atol=5e-3)
    assert tilt_deg(R2[0]) == 0.0  # a rotation about z, exactly


def test_nearest_yaw_drops_the_tilt() -> None:
    R = rot_z(1.2) @ so3_exp(np.array([0.01, -0.02, 0.0]))
    Y = nearest_yaw(R)
    assert tilt_deg(Y) == 0.0 and tilt_deg(R) > 1.0
    assert math.isclose(math.atan2(Y[1, 0], Y[0, 0]), 1.2, abs_tol=1e-3)


@pytest.fixture(scope="module")
def site():  # noqa: ANN201
    return make_site_scene(4, extent=50.0)


def _prepared(sensor_scan, name: str = "x", tilt: float = 0.0):  # noqa: ANN001, ANN202
    sc = sensor_scan.to_scan(name)
    if tilt:  # the scanner stood tilted by ``tilt`` degrees about its x axis
        R = so3_exp(np.array([math.radians(tilt), 0.0, 0.0]))
        sc = Scan(sc.name, sc.source_path, sc.points @ R.T)
    res = choose_resolution([sc.points], ResolutionConfig())
    return prepare_scan(sc, res, ClassicalMatcherConfig(), with_features=False), res


def test_yaw_icp_converges_from_a_rough_start(site) -> None:  # noqa: ANN001
    a = scan_terrestrial(site, [0.0, 0.0, 1.6], 1, h_res_deg=0.4, v_res_deg=0.4, heading_deg=0.0)
    b = scan_terrestrial(site, [3.0, 1.0, 1.7], 2, h_res_deg=0.4, v_res_deg=0.4, heading_deg=40.0)
    wa, res = _prepared(a, "a")
    wb, _ = _prepared(b, "b")
    true = invert(b.world_from_scan) @ a.world_from_scan
    assert tilt_deg(true[:3, :3]) < 1e-9
    start = make_transform(rot_z(math.radians(2.0)) @ true[:3, :3], true[:3, 3] + [0.2, -0.15, 0.05])
    T = point_to_plane_icp_yaw(wa.fine, wb.fine, wb.fine_normals, start, 3 * res.voxel, 60)
    T = point_to_plane_icp_yaw(wa.fine, wb.fine, wb.fine_normals, T, res.voxel, 60, robust=True,
                               source_normals=wa.fine_normals)
    rot, trans = pose_errors(T, true)
    assert tilt_deg(T[:3, :3]) == 0.0
    assert rot < 0.02 and trans < 0.3 * res.voxel, (rot, trans, res.voxel)


def test_up_from_the_data_levelled_tilted_and_rgbd(site) -> None:  # noqa: ANN001
    room = make_room_scene(3)
    for mesh, pos in ((site, [2.0, -3.0, 1.6]), (room, [2.5, 2.0, 1.5])):
        w, _ = _prepared(scan_terrestrial(mesh, pos, 3, h_res_deg=0.3, v_res_deg=0.3, v_fov=(-60.0, 90.0)))
        u = w.up  # the estimate the pipeline decides by
        assert u is not None and u.deviation_deg is not None and u.deviation_deg <= MEASURED_UP_ERROR_DEG, u
        fine = estimate_up(w.fine, w.fine_normals, w.sensor_origin, w.range_image)  # the working copy agrees
        assert fine.deviation_deg is not None and fine.deviation_deg <= LEVEL_TOLERANCE_DEG, fine.why
    for tilt in (1.0, 3.0):
        w, _ = _prepared(scan_terrestrial(site, [2.0, -3.0, 1.6], 5, h_res_deg=0.3, v_res_deg=0.3), tilt=tilt)
        u = w.up
        assert u is not None and u.deviation_deg == pytest.approx(tilt, abs=MEASURED_UP_ERROR_DEG), u
        assert u.deviation_deg > LEVEL_TOLERANCE_DEG
    # an RGB-D frame looks along z: nothing below its sensor along z, so the data cannot call it levelled
    from engine.synthetic.mesh import _look_rotation

    cam = make_transform(_look_rotation(np.array([1.0, 0.2, -0.2])), np.array([1.0, 1.0, 1.4]))
    w, _ = _prepared(scan_rgbd(room, cam, 0))
    u = estimate_up(w.fine, w.fine_normals, w.sensor_origin, w.range_image)
    assert u.up is None and "ground" in u.why
    assert w.up is not None and w.up.up is None and "ground" in w.up.why


def test_up_holds_at_the_coarse_voxel_of_a_large_setup(site) -> None:  # noqa: ANN001
    """A setup of millions of points gets a working voxel of a metre or so: normals at that scale tilt where
    walls meet the ground (0.09-0.16° off on these setups), so the up axis is read at a quarter of the fine
    voxel from the full-resolution points, and stays within the measured error."""
    for pos, seed in (([2.0, -3.0, 1.6], 3), ([-8.0, 5.0, 1.6], 7)):
        sc = scan_terrestrial(site, pos, seed, h_res_deg=0.2, v_res_deg=0.2).to_scan("big")
        auto = choose_resolution([sc.points], ResolutionConfig())
        res = Resolution(voxel=1.0, fine_voxel=0.5, point_spacing=auto.point_spacing,
                         median_extent=auto.median_extent, source="config")
        w = prepare_scan(sc, res, ClassicalMatcherConfig(), with_features=False)
        assert w.up is not None and w.up.deviation_deg is not None, w.up
        assert w.up.deviation_deg <= MEASURED_UP_ERROR_DEG, (sc.num_points, w.up.why)


def test_the_decision_for_each_mode() -> None:
    from engine.matching.level import UpEstimate

    good = UpEstimate(np.array([0.0, 0.0, 1.0]), 0.05, 500, 500, "up 0.050° from z")
    tilted = UpEstimate(np.array([0.0, 0.05, 1.0]), 2.9, 500, 500, "up 2.900° from z")
    blind = UpEstimate(None, None, 0, 0, "0 ground points below the sensor facing it (too few to tell up)")
    levelled_pose = make_transform(rot_z(0.3), np.array([5.0, 1.0, 0.0]))
    tilted_pose = make_transform(so3_exp(np.array([0.02, 0.0, 0.3])), np.zeros(3))
    ups = {"a": good, "b": good, "c": tilted, "d": blind}
    priors = {"a": None, "b": levelled_pose, "c": None, "d": None}
    assert decide_levelled("auto", ["a", "b"], priors, ups).levelled
    d = decide_levelled("auto", ["a", "b", "c"], priors, ups)
    assert not d.levelled and "c is not levelled" in d.why and "2.900°" in d.why
    d = decide_levelled("auto", ["a", "d"], priors, ups)
    assert not d.levelled and "d cannot be checked" in d.why
    # the file's word counts: a levelled pose levels a scan the data cannot judge, a tilted one refuses it
    assert decide_levelled("auto", ["a", "d"], {**priors, "d": levelled_pose}, ups).levelled
    with pytest.raises(ConfigError, match=r"a: its pose is tilted 1\.14\d°"):
        decide_levelled("on", ["a", "b"], {**priors, "a": tilted_pose}, ups)
    assert decide_levelled("on", ["a", "d"], priors, ups).levelled  # on: trusted where it cannot be checked
    assert not decide_levelled("off", ["a", "c"], priors, ups).levelled


@pytest.fixture(scope="module")
def survey():  # noqa: ANN201
    """Four levelled terrestrial setups on a synthetic site (the scanners' z along gravity)."""
    return make_dataset("site", 4, seed=13, points_per_scan=15000, overlap="chain")


def test_a_levelled_survey_is_aligned_in_heading_and_translation(survey, tmp_path) -> None:  # noqa: ANN001
    pl = Pipeline(survey.scans, PipelineConfig(), work_dir=tmp_path)  # levelled: auto
    pl.run()
    assert pl.level is not None and pl.level.levelled, pl.level
    assert pl.results["pairwise"].summary["levelled"].startswith("auto: all 4 scans levelled")
    used = [e for e in pl.graph.edges if pl.graph.is_used(e)]
    assert len(used) >= 3 and all(e.metrics["levelled"] is True for e in used)
    assert all(tilt_deg(e.target_from_source[:3, :3]) < 1e-9 for e in used)
    ref = pl.graph.pose(survey.scans[0].name)
    for s in survey.scans:
        R = ref[:3, :3].T @ pl.graph.pose(s.name)[:3, :3]
        assert tilt_deg(R) < 1e-9  # rotation averaging kept every tilt
    gt = survey.gt_world_from_scan
    names = [s.name for s in survey.scans]
    for a in names[1:]:
        est = invert(pl.graph.pose(names[0])) @ pl.graph.pose(a)
        rot, trans = pose_errors(est, invert(gt[names[0]]) @ gt[a])
        assert rot < 0.05 and trans < 0.02, (a, rot, trans)


def test_the_odin_matcher_registers_levelled_setups_in_heading_and_translation(survey, tmp_path) -> None:  # noqa: ANN001
    """ODIN's hypotheses re-estimated in 4 DoF from the correspondences they explain and refined by the
    4-DoF ICP: no tilt, and on this site every chained pair right, where in 6 DoF one pair ends 4 degrees
    tilted and is rejected (measured: 3 -> 2, free-space violation 0.43)."""
    from engine.core.config import PairwiseConfig
    from engine.matching import odin_matcher

    res = choose_resolution([s.points for s in survey.scans], ResolutionConfig())
    ws = [prepare_scan(s, res, ClassicalMatcherConfig()) for s in survey.scans]
    cfg = PairwiseConfig(matcher="odin")
    six_dof_right = 0
    for a, b in [(1, 0), (2, 1), (3, 2)]:
        gt = survey.gt_target_from_source(ws[a].name, ws[b].name)
        r = odin_matcher.register_pair(ws[a], ws[b], res, cfg, 0, levelled=True)
        assert r.accepted, (a, b, r.reason)
        assert r.metrics["levelled"] is True and tilt_deg(r.target_from_source[:3, :3]) < 1e-9
        rot, trans = pose_errors(r.target_from_source, gt)
        assert rot < 0.05 and trans < 0.01, (a, b, rot, trans)
        six = odin_matcher.register_pair(ws[a], ws[b], res, cfg, 0)
        e6 = pose_errors(six.target_from_source, gt)
        six_dof_right += int(six.accepted and e6[0] < 0.05 and e6[1] < 0.01)
    assert six_dof_right < 3
    # in the pipeline, levelled: auto now holds for the ODIN matcher too
    pl = Pipeline(survey.scans, PipelineConfig.from_dict({"pairwise": {"matcher": "odin", "workers": 1}}),
                  work_dir=tmp_path)
    pl.run_stage("pairwise")
    assert pl.level.levelled, pl.level
    used = [e for e in pl.graph.edges if e.accepted]
    assert used and all(e.metrics["levelled"] is True and tilt_deg(e.target_from_source[:3, :3]) < 1e-9
                        for e in used)


def test_a_tilted_setup_is_named_refused_under_on_and_6dof_under_auto(survey, tmp_path) -> None:  # noqa: ANN001
    s = survey.scans[2]
    R = so3_exp(np.array([math.radians(2.0), 0.0, 0.0]))
    tilted = Scan(s.name, s.source_path, transform_points(make_transform(R, np.zeros(3)), s.points))
    scans = [*survey.scans[:2], tilted, *survey.scans[3:]]
    with pytest.raises(ConfigError, match=rf"{s.name}: its data put up (1\.8|1\.9|2\.0|2\.1)\d*° from its z axis"):
        Pipeline(scans, PipelineConfig(levelled="on"), work_dir=tmp_path / "on").run()
    pl = Pipeline(scans, PipelineConfig(), work_dir=tmp_path / "auto")
    pl.run_stage("pairwise")
    assert not pl.level.levelled and f"{s.name} is not levelled" in pl.level.why
    assert not any(e.metrics.get("levelled") for e in pl.graph.edges)


@pytest.mark.slow
def test_a_ptx_survey_through_the_cli_levelled_with_its_sensor_origins(tmp_path) -> None:  # noqa: ANN001
    """Three PTX setups exported in the registered frame (the scanners at their header positions), aligned
    by ``wednesday align --levelled on --export e57``: every edge in 4 DoF, the poses as the synthetic truth
    says, and the structured E57 export."""
    import json
    import os
    import subprocess
    import sys

    from helpers import REPO

    from engine.io import read_scan_file
    from engine.io.ptx import PtxSetup, write_ptx
    from engine.synthetic.sensors import gridded

    ds = make_dataset("site", 3, seed=13, points_per_scan=3000, overlap="chain")  # where three setups overlap
    mesh, spots = ds.mesh, [np.asarray(ds.sensor_origins[n]) for n in ds.gt_world_from_scan]
    folder = tmp_path / "survey"
    folder.mkdir()
    truth = {}
    for i, (pos, heading) in enumerate(zip(spots, (0.0, 70.0, 200.0), strict=True)):
        s = scan_terrestrial(mesh, pos, i, h_res_deg=0.4, v_res_deg=0.4, heading_deg=heading, max_range=30.0)
        P, inten = gridded(s)
        world = transform_points(s.world_from_scan, P.reshape(-1, 3)).reshape(P.shape)
        write_ptx(folder / f"st{i}.ptx", [PtxSetup(world, inten, None, s.world_from_scan, np.eye(4))])
        truth[f"st{i}.ptx"] = s.world_from_scan
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "engine.cli", "align", str(folder), "-o", str(out), "-q", "--workers",
                        "1", "--levelled", "on", "--export", "e57", "--per-scan"], capture_output=True, text=True,
                       timeout=900, cwd=REPO, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["levelled"]["levelled"] is True and summary["levelled"]["why"].startswith("on (config)")
    graph = json.loads((out / "graph.json").read_text())
    used = [e for e in graph["edges"] if e["used"]]
    assert len(used) >= 2 and all(e["metrics"]["levelled"] is True for e in used)
    poses = {p["name"]: np.asarray(p["world_from_scan"]) for p in json.loads((out / "poses.json").read_text())["scans"]}
    # the points are in the registered frame already: every relative pose is the identity
    for n in truth:
        rot, trans = pose_errors(invert(poses["st0.ptx"]) @ poses[n], np.eye(4))
        assert rot < 0.05 and trans < 0.02, (n, rot, trans)
    per_scan = sorted((out / "per_scan").glob("*.e57"))
    assert len(per_scan) == 3
    back = read_scan_file(per_scan[0])[0]
    assert back.grid is not None and back.intensity is not None


def test_a_tilted_decoy_wins_in_6dof_and_loses_in_4dof(survey) -> None:  # noqa: ANN001
    """Repeated structure seen tilted (a copy of an object on a slope, a mirror-like facade) gives feature
    matches that agree with each other on a *tilted* pose. Here they outnumber the true matches of two
    levelled setups of the synthetic site 5:3, among random ones: the 6-DoF hypotheses follow the decoy;
    the 4-DoF ones cannot tilt, so the decoy's matches stop agreeing with each other and the true pose wins."""
    from engine.matching.classical import sc2_hypotheses

    rng = np.random.default_rng(7)
    a, b = survey.scans[0], survey.scans[1]
    gt = survey.gt_world_from_scan
    T_gt = invert(gt[a.name]) @ gt[b.name]  # target a from source b
    voxel = 0.25
    src = b.points[rng.choice(len(b.points), 700, replace=False)]
    true_s = src[:150]
    decoy_s = src[150:400]
    centre = decoy_s.mean(axis=0)
    tilt = make_transform(so3_exp(np.array([math.radians(12.0), 0.0, 0.0])), np.zeros(3))
    about = make_transform(np.eye(3), centre) @ tilt @ make_transform(np.eye(3), -centre)
    T_decoy = T_gt @ about
    noise = lambda n: rng.normal(scale=0.2 * voxel, size=(n, 3))  # noqa: E731
    S = np.concatenate([true_s, decoy_s, src[400:]])
    T = np.concatenate([transform_points(T_gt, true_s) + noise(150), transform_points(T_decoy, decoy_s) + noise(250),
                        a.points[rng.choice(len(a.points), 300, replace=False)]])
    order = rng.permutation(len(S))
    S, T = S[order], T[order]
    best = {}
    for levelled in (False, True):
        Hs, counts = sc2_hypotheses(S, T, thr=2.0 * voxel, inlier_thr=1.5 * voxel, levelled=levelled)
        best[levelled] = Hs[int(np.argmax(counts))]
    rot6, _ = pose_errors(best[False], T_gt)
    rot6_decoy, trans6_decoy = pose_errors(best[False], T_decoy)
    rot4, trans4 = pose_errors(best[True], T_gt)
    assert rot6 > 10.0 and rot6_decoy < 1.0 and trans6_decoy < voxel  # 6 DoF: the decoy
    assert rot4 < 1.0 and trans4 < voxel and tilt_deg(best[True][:3, :3]) < 1e-9  # 4 DoF: the truth


def test_the_up_estimate_round_trips_through_the_working_copy_cache(site, tmp_path) -> None:  # noqa: ANN001
    from engine.matching.cache import load_working_scan, save_working_scan

    w, _ = _prepared(scan_terrestrial(site, [2.0, -3.0, 1.6], 3, h_res_deg=0.5, v_res_deg=0.5))
    assert w.up is not None and w.up.up is not None
    save_working_scan(w, tmp_path / "w.npz")
    back = load_working_scan(tmp_path / "w.npz")
    assert back.up is not None and back.up.up is not None
    np.testing.assert_array_equal(back.up.up, w.up.up)
    assert (back.up.deviation_deg, back.up.walls, back.up.ground, back.up.why) == (
        w.up.deviation_deg, w.up.walls, w.up.ground, w.up.why)
    from engine.synthetic.mesh import _look_rotation

    cam = make_transform(_look_rotation(np.array([1.0, 0.2, -0.2])), np.array([1.0, 1.0, 1.4]))
    rgbd = _prepared(scan_rgbd(make_room_scene(3), cam, 0))[0]  # no estimate: None survives too
    save_working_scan(rgbd, tmp_path / "r.npz")
    r = load_working_scan(tmp_path / "r.npz").up
    assert r is not None and r.up is None and r.deviation_deg is None and r.why == rgbd.up.why
