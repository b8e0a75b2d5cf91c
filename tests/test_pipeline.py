"""The pipeline end to end on synthetic scans with ground truth, its stage runner, and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from engine.app.evaluation import evaluate
from engine.app.outputs import write_results
from engine.app.pipeline import Pipeline
from engine.core.config import PipelineConfig
from engine.core.errors import Cancelled, ConfigError, DisconnectedGraphError, InvalidScanError, ScanReadError
from engine.core.geometry import invert, make_transform, random_rotation
from engine.core.progress import RecordingProgress
from engine.core.scan import Scan
from engine.io import read_folder
from engine.matching.classical import register_pair
from engine.matching.preprocess import prepare_scan
from engine.matching.resolution import choose_resolution
from engine.stages.base import StageStatus


def _cfg(**kw) -> PipelineConfig:
    cfg = PipelineConfig(**kw)
    cfg.pairwise.workers = 1
    return cfg


@pytest.fixture(scope="module")
def room_run(fragment_room, tmp_path_factory):
    folder, ds = fragment_room
    pipe = Pipeline(read_folder(folder).scans, _cfg(), work_dir=tmp_path_factory.mktemp("work"))
    pipe.run()
    return pipe


def test_room_poses_within_tolerance(fragment_room, room_run) -> None:
    _, ds = fragment_room
    rep = evaluate(room_run.poses(), ds.gt_world_from_scan, [2.0], ["0.05"])
    # measured: mean rotation error ~0.1-0.3 deg, translation ~5-10 mm on this set
    assert rep.rotation_mean_deg < 1.0
    assert rep.translation_mean < 0.03
    assert next(iter(rep.recall.values())) == 1.0
    assert all(room_run.status[s] == StageStatus.DONE for s in room_run.stages)
    # the stages left per-edge residuals and weights behind
    e = room_run.graph.enabled_edges()[0]
    assert {"spanning_tree", "rotation_averaging", "translation_averaging"} <= set(e.residuals)
    assert 0.0 <= e.weight <= 1.0


def test_outputs_have_the_documented_shape(room_run, tmp_path: Path) -> None:
    paths = write_results(room_run, tmp_path)
    poses = json.loads(paths["poses"].read_text())
    assert set(poses) == {"convention", "units", "complete", "scans"} and poses["complete"] is True
    assert [s["name"] for s in poses["scans"]] == list(room_run.info)
    assert all(np.array(s["world_from_scan"]).shape == (4, 4) for s in poses["scans"])
    graph = json.loads(paths["graph"].read_text())
    assert len(graph["edges"]) == 15  # every candidate pair, rejected ones included
    for e in graph["edges"]:
        assert {"source", "target", "target_from_source", "enabled", "method", "metrics"} <= set(e)
        if not e["accepted"]:
            assert e["reason"] and not e["enabled"]
    cfg = PipelineConfig.from_dict(yaml.safe_load(paths["config"].read_text()))
    assert cfg == room_run.config
    assert (tmp_path / "stages" / "rotation_averaging.json").is_file()


def test_same_inputs_same_poses(fragment_room, room_run, tmp_path: Path) -> None:
    folder, _ = fragment_room
    again = Pipeline(read_folder(folder).scans, _cfg(), work_dir=tmp_path)
    again.run()
    # the same to rounding: open3d's multi-threaded normal estimation in this process can differ in the
    # last bit between runs (measured: <= 3e-15 on the poses); every decision is identical
    for n, T in room_run.poses().items():
        np.testing.assert_allclose(again.poses()[n], T, rtol=0, atol=1e-9)
    assert [e.enabled for e in again.graph.edges] == [e.enabled for e in room_run.graph.edges]


def test_skip_passes_poses_through_and_edits_mark_stale(room_run) -> None:
    q = room_run.branch(_cfg(skip=["translation_averaging"]))
    q.run()
    assert q.status["translation_averaging"] == StageStatus.SKIPPED
    # without translation averaging the positions are those of the spanning tree
    tree = room_run.branch(_cfg(stages=["pairwise", "spanning_tree"]))
    tree.run()
    for n in q.poses():
        np.testing.assert_allclose(q.poses()[n][:3, 3], tree.poses()[n][:3, 3], atol=1e-12)
    # disabling an edge makes the global stages stale, not pairwise
    r = room_run.branch()
    r.run()
    for e in r.graph.enabled_edges():
        try:
            r.set_edge_enabled(e.source, e.target, False)
            break
        except DisconnectedGraphError:
            continue
    assert r.status["pairwise"] == StageStatus.DONE
    assert all(r.status[s] == StageStatus.STALE for s in r.stages[1:])
    r.run()
    assert all(r.status[s] == StageStatus.DONE for s in r.stages)


def test_pairwise_cache_and_cancel(fragment_room, tmp_path: Path) -> None:
    folder, _ = fragment_room
    scans = read_folder(folder).scans
    pipe = Pipeline(scans, _cfg(), work_dir=tmp_path)
    with pytest.raises(Cancelled):
        pipe.run(RecordingProgress(cancel_after=3 + len(scans)))  # prepare (6 advances) + 3 pairs
    assert pipe.status["pairwise"] == StageStatus.PENDING
    cached = len(list((tmp_path / "cache" / "pairwise").glob("*.npz")))
    assert cached >= 2  # the pairs finished before the cancel are kept
    rec = RecordingProgress()
    pipe.run(rec)
    assert pipe.results["pairwise"].from_cache == cached
    assert all(pipe.status[s] == StageStatus.DONE for s in pipe.stages)
    assert any(ev[0] == "advance" and ev[1] == "pairwise" for ev in rec.events)


def test_a_run_with_a_project_reuses_the_folder_cache_and_fills_it(fragment_room, tmp_path: Path) -> None:
    """`align --project` on a results folder that a run without a project filled registers no pair again
    (it did all of them), and a project's pairs land in the folder cache too."""
    from engine.app.project import new_project

    folder, _ = fragment_room
    scans = read_folder(folder).scans
    first = Pipeline(scans, _cfg(), work_dir=tmp_path / "a")
    first.run_stage("pairwise")
    n = len(first.results["pairwise"].results)
    with_project = Pipeline(read_folder(folder).scans, _cfg(), work_dir=tmp_path / "a")
    new_project(tmp_path / "p.wedproj", with_project, folder)
    with_project.run_stage("pairwise")
    assert with_project.results["pairwise"].from_cache == n
    assert with_project.project is not None and with_project.project.pair_count() == n
    with_project.project.close()
    other = Pipeline(read_folder(folder).scans, _cfg(), work_dir=tmp_path / "b")
    new_project(tmp_path / "q.wedproj", other, folder)
    other.run_stage("pairwise")
    assert len(list((tmp_path / "b" / "cache" / "pairwise").glob("*.npz"))) == n
    assert other.project is not None
    other.project.close()


def test_classical_matcher_on_a_synthetic_pair(fragment_room) -> None:
    folder, ds = fragment_room
    scans = {s.name: s for s in read_folder(folder).scans}
    cfg = _cfg()
    res = choose_resolution([s.points for s in scans.values()], cfg.resolution)
    w = {n: prepare_scan(s, res, cfg.pairwise.classical) for n, s in scans.items()}
    src = "scan_001.ply"
    tgt = ds.parents[src]  # the scan it was placed from: they overlap by construction
    r = register_pair(w[src], w[tgt], res, cfg.pairwise.classical, cfg.pairwise.verification)
    assert r.accepted, r.reason
    T_gt = ds.gt_target_from_source(src, tgt)
    dR = r.target_from_source[:3, :3].T @ T_gt[:3, :3]
    assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 1.0
    assert np.linalg.norm(r.target_from_source[:3, 3] - T_gt[:3, 3]) < 0.03
    assert r.source_points.shape == r.target_points.shape and len(r.source_points) > 100
    # deterministic (to rounding in this multi-threaded process; the pipeline's single-threaded workers
    # give bit-identical results)
    r2 = register_pair(w[src], w[tgt], res, cfg.pairwise.classical, cfg.pairwise.verification)
    np.testing.assert_allclose(r.target_from_source, r2.target_from_source, rtol=0, atol=1e-12)
    assert r2.accepted == r.accepted and r2.reason == r.reason


def test_gicp_polish_converges_to_the_truth_and_can_be_turned_off(fragment_room) -> None:
    """The matcher's last step, generalized ICP on the fine clouds: from a start off by about 1 deg and half a
    voxel on a pair with exact ground truth it lands close to the truth; ``polish: none`` keeps the pose."""
    from engine.core.geometry import pose_errors
    from engine.matching.classical import polish

    folder, ds = fragment_room
    scans = {s.name: s for s in read_folder(folder).scans}
    cfg = _cfg()
    res = choose_resolution([s.points for s in scans.values()], cfg.resolution)
    w = {n: prepare_scan(s, res, cfg.pairwise.classical) for n, s in scans.items()}
    rng = np.random.default_rng(5)
    checked = 0
    for src, tgt in ds.parents.items():
        if tgt is None:
            continue
        T_gt = ds.gt_target_from_source(src, tgt)
        offset = make_transform(random_rotation(rng, np.radians(1.0)), rng.normal(size=3) * 0.3 * res.voxel)
        T0 = offset @ T_gt
        r0, t0 = pose_errors(T0, T_gt)
        T = polish(w[src], w[tgt], T0, res.voxel, cfg.pairwise.classical)
        r1, t1 = pose_errors(T, T_gt)
        # measured on these pairs: 0.03-0.07 deg and 1-3 mm (voxel 6.4 cm) from starts up to 0.7 deg / 4 cm off
        assert r1 < 0.2 and t1 < 0.1 * res.voxel, (src, tgt, r0, t0, r1, t1)
        assert np.allclose(T[3], [0, 0, 0, 1]) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
        checked += 1
    assert checked >= 3
    off = cfg.pairwise.classical.model_copy(update={"polish": "none"})
    np.testing.assert_array_equal(polish(w[src], w[tgt], T0, res.voxel, off), T0)
    # an accepted pair records how far the polish moved it, and its correspondences follow the polished pose
    src = "scan_001.ply"
    tgt = ds.parents[src]
    r = register_pair(w[src], w[tgt], res, cfg.pairwise.classical, cfg.pairwise.verification)
    raw = register_pair(w[src], w[tgt], res, off, cfg.pairwise.verification)
    assert r.accepted and raw.accepted
    moved = pose_errors(r.target_from_source, raw.target_from_source)
    assert r.metrics["polish_rotation_deg"] == pytest.approx(moved[0], abs=1e-9)
    assert r.metrics["polish_translation"] == pytest.approx(moved[1], abs=1e-12)
    assert "polish_rotation_deg" not in raw.metrics
    from engine.core.geometry import transform_points

    d = np.linalg.norm(transform_points(r.target_from_source, r.source_points) - r.target_points, axis=1)
    assert d.max() <= r.metrics["inlier_threshold"] + 1e-12


def test_scans_in_georeferenced_coordinates_register(fragment_room, tmp_path: Path) -> None:
    """Scans already in one site frame kilometres from its origin (UTM-like coordinates, the pairs' true
    relative pose near the identity): every pair that registers in the scans' own frames registers there,
    to the same accuracy. ICP turns about the frame's origin, so the matcher moves such clouds next to it."""
    import dataclasses

    from engine.core.geometry import pose_errors, transform_points
    from engine.matching.classical import origin_shift

    folder, ds = fragment_room
    scans = {s.name: s for s in read_folder(folder).scans}
    utm = np.array([512345.0, 4123456.0, 210.0])
    site = {n: dataclasses.replace(s, points=transform_points(ds.gt_world_from_scan[n], s.points) + utm)
            for n, s in scans.items()}
    assert np.linalg.norm(origin_shift(site["scan_001.ply"].points) - site["scan_001.ply"].points.mean(0)) == 0
    assert not origin_shift(scans["scan_001.ply"].points).any()  # around its origin: nothing moves
    cfg = _cfg()
    res = choose_resolution([s.points for s in scans.values()], cfg.resolution)
    own = {n: prepare_scan(s, res, cfg.pairwise.classical) for n, s in scans.items()}
    geo = {n: prepare_scan(s, res, cfg.pairwise.classical) for n, s in site.items()}
    checked = 0
    for src, tgt in ds.parents.items():
        if tgt is None:
            continue
        a = register_pair(own[src], own[tgt], res, cfg.pairwise.classical, cfg.pairwise.verification)
        if not a.accepted:
            continue
        b = register_pair(geo[src], geo[tgt], res, cfg.pairwise.classical, cfg.pairwise.verification)
        assert b.accepted, (src, tgt, b.reason)
        # the true pose in the site frame is the identity; kilometres from the origin a translation error
        # means little, so the error is how far the pose moves the scan's own points
        rot = pose_errors(b.target_from_source, np.eye(4))[0]
        pts = site[src].points
        moved = np.linalg.norm(transform_points(b.target_from_source, pts) - pts, axis=1).max()
        x = scans[src].points  # the same error in the scans' own frames
        own_moved = np.linalg.norm(transform_points(a.target_from_source, x)
                                   - transform_points(ds.gt_target_from_source(src, tgt), x), axis=1).max()
        assert rot < 1.0 and moved < 0.5 * res.voxel, (src, tgt, rot, moved)
        assert moved < 2 * own_moved + 0.05 * res.voxel, (src, tgt, moved, own_moved)
        checked += 1
    assert checked >= 3


def _georeferenced(ds, scans: list[Scan], offset: np.ndarray, seed: int = 3) -> tuple[list[Scan], dict]:
    """The scans in one site frame placed at ``offset``, each turned by up to 3 deg about the room's centre
    (a rough georeference), and their true poses in that frame."""
    import dataclasses

    from engine.core.geometry import transform_points

    G = ds.gt_world_from_scan
    rng = np.random.default_rng(seed)
    centre = np.concatenate([transform_points(G[s.name], s.points) for s in scans]).mean(axis=0) + offset
    out, truth = [], {}
    for s in scans:
        Q = (make_transform(np.eye(3), centre) @ make_transform(random_rotation(rng, np.radians(3.0)), np.zeros(3))
             @ make_transform(np.eye(3), -centre))
        out.append(dataclasses.replace(s, points=transform_points(Q @ make_transform(np.eye(3), offset) @ G[s.name],
                                                                  s.points)))
        truth[s.name] = invert(Q)
    return out, truth


def test_a_georeferenced_survey_aligns_as_next_to_its_origin(fragment_room, tmp_path: Path) -> None:
    """The whole pipeline on the room in a rough site frame, once around the frame's origin and once at UTM
    coordinates: both reach the truth alike. The translation stages and the tree's tolerances measure at each
    scan's centre there, not at an origin kilometres away. (The two runs differ a little: the voxel grid
    falls differently on the points, so a pair near the matcher's thresholds can go either way.)"""
    from engine.core.geometry import pose_errors, transform_points

    folder, ds = fragment_room
    scans = read_folder(folder).scans
    errors = []  # per run: the largest rotation error (deg) and the farthest a point is put from the truth
    for offset in (np.zeros(3), np.array([512345.0, 4123456.0, 210.0])):
        site, truth = _georeferenced(ds, scans, offset)
        pipe = Pipeline(site, _cfg(), work_dir=tmp_path / str(len(errors)))
        pipe.run()
        assert all(pipe.status[s] == StageStatus.DONE for s in pipe.stages)
        P, ref = pipe.poses(), pipe._reference()
        rel = {s.name: (invert(P[ref]) @ P[s.name], invert(truth[ref]) @ truth[s.name]) for s in site}
        rot = max(pose_errors(*rel[s.name])[0] for s in site)
        moved = max(np.linalg.norm(transform_points(rel[s.name][0], s.points)
                                   - transform_points(rel[s.name][1], s.points), axis=1).max() for s in site)
        errors.append((rot, moved))
        far = pipe
    (near_rot, near_moved), (far_rot, far_moved) = errors
    assert all(np.linalg.norm(a) > 1e6 for a in far.graph.anchors.values()) and len(far.graph.anchors) == len(scans)
    # measured: near 0.051 deg / 3.5 mm, far 0.054 deg / 4.0 mm (0.084 deg / 5.5 mm placing the frames' origins)
    assert far_rot < 1.3 * near_rot + 0.01 and far_moved < 1.3 * near_moved + 0.0005, errors
    for e in far.graph.enabled_edges():  # residuals measured at the scans, not at the far origin
        assert e.residuals["translation_averaging"]["translation"] < 0.1, e.key


def _blob(name: str, rng, centre, n=3000) -> Scan:
    pts = rng.normal(size=(n, 3)) * 0.3 + centre
    return Scan(name, Path(name), pts)


def test_disconnected_scans_are_named_and_largest_component_continues(fragment_room, tmp_path: Path) -> None:
    folder, _ = fragment_room
    scans = read_folder(folder).scans
    rng = np.random.default_rng(0)
    stranger = Scan("stranger.ply", Path("stranger.ply"), rng.uniform(-2, 2, size=(6000, 3)))
    pipe = Pipeline([*scans, stranger], _cfg(), work_dir=tmp_path / "a")
    with pytest.raises(DisconnectedGraphError) as ei:
        pipe.run()
    assert ["stranger.ply"] in ei.value.components
    # the message names the scan cut off, not the whole group it is cut off from, and the hint gives the flag
    assert ei.value.cut_off == ["stranger.ply"]
    names = sorted(s.name for s in scans)
    shown = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
    assert str(ei.value).endswith(f"cut off from the largest group ({len(names)} scans: {shown}): {{stranger.ply}}")
    assert "--largest-component" in ei.value.hint
    assert pipe.status["pairwise"] == StageStatus.DONE  # the registered pairs are kept
    assert pipe.status["spanning_tree"] == StageStatus.FAILED
    # results are still written, with the rejected pairs and their reasons
    paths = write_results(pipe, tmp_path / "out")
    edges = json.loads(paths["graph"].read_text())["edges"]
    assert all(not e["accepted"] and e["reason"] for e in edges if "stranger.ply" in (e["source"], e["target"]))
    # by option: keep the largest component and say which scan was left out
    pipe.set_config(pipe.config.model_copy(update={"disconnected": "largest_component"}))
    pipe.run()
    assert pipe.left_out == ["stranger.ply"]
    assert all(pipe.status[s] == StageStatus.DONE for s in pipe.stages)
    summary = json.loads(write_results(pipe, tmp_path / "out2")["summary"].read_text())
    assert summary["left_out_scans"] == ["stranger.ply"]


def test_two_scans_without_overlap(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    a = _blob("a.ply", rng, np.zeros(3))
    b = _blob("b.ply", rng, np.array([50.0, 0, 0]))
    pipe = Pipeline([a, b], _cfg(), work_dir=tmp_path)
    with pytest.raises(DisconnectedGraphError, match="a.ply"):
        pipe.run()
    e = pipe.graph.edge("b.ply", "a.ply")
    assert not e.accepted and e.reason


def test_mixed_units_are_refused_with_the_scan_named(fragment_room) -> None:
    folder, _ = fragment_room
    scans = read_folder(folder).scans
    mm = Scan("in_mm.ply", Path("in_mm.ply"), scans[0].points * 1000.0)
    with pytest.raises(InvalidScanError, match="in_mm.ply.*mm vs m"):
        Pipeline([*scans, mm], _cfg())
    Pipeline([*scans, mm], _cfg(units_check=False))  # the user can override
    # two scans: no majority, but a ratio like a unit conversion still tells (it was not checked)
    with pytest.raises(InvalidScanError, match="in_mm.ply.*times that of.*mm vs m"):
        Pipeline([scans[1], mm], _cfg())
    Pipeline(scans[:2], _cfg())  # two scans in one unit pass


def test_bad_scans_in_a_folder(tmp_path: Path, fragment_room) -> None:
    folder, _ = fragment_room
    import shutil

    d = tmp_path / "scans"
    shutil.copytree(folder, d)
    (d / "broken.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 100\n"
                                   b"property float x\nproperty float y\nproperty float z\nend_header\n" + bytes(40))
    (d / "empty.xyz").write_text("")
    (d / "nan.xyz").write_text("nan nan nan\ninf 1 2\n")
    res = read_folder(d)
    assert {e.path.name for e in res.errors} == {"broken.ply", "empty.xyz", "nan.xyz"}
    assert all(isinstance(e, ScanReadError) for e in res.errors)
    assert len(res.scans) == 6  # the good scans still load


def test_config_errors_are_typed(tmp_path: Path) -> None:
    p = tmp_path / "c.yaml"
    p.write_text("pairwise:\n  matcher: magic\n")
    with pytest.raises(ConfigError, match="matcher"):
        PipelineConfig.load(p)
    p.write_text("skip: [not_a_stage]\n")
    with pytest.raises(ConfigError, match="not_a_stage"):
        PipelineConfig.load(p)
    p.write_text("pairwise: [unclosed\n")
    with pytest.raises(ConfigError, match="YAML"):
        PipelineConfig.load(p)


def test_prior_poses_fix_the_frame(fragment_room, tmp_path: Path) -> None:
    """With priors (e.g. from an E57), the result is expressed in the reference scan's prior frame."""
    folder, ds = fragment_room
    scans = read_folder(folder).scans
    rng = np.random.default_rng(5)
    G = make_transform(random_rotation(rng), rng.normal(size=3) * 100)  # a site frame
    for s in scans:
        s.world_from_scan_prior = G @ ds.gt_world_from_scan[s.name]
    pipe = Pipeline(scans, _cfg(), work_dir=tmp_path)
    pipe.run()
    ref = pipe.graph.included_names()[0]
    np.testing.assert_allclose(pipe.poses()[ref], G @ ds.gt_world_from_scan[ref], atol=1e-9)
    for s in scans:
        assert np.linalg.norm(pipe.poses()[s.name][:3, 3] - s.world_from_scan_prior[:3, 3]) < 0.05


def test_config_refuses_nan_and_inf() -> None:
    """A NaN or infinite parameter is an error naming it (from a file, the GUI form or the CLI alike), not a
    run that fails later for another reason."""
    from engine.core.config import PipelineConfig
    from engine.core.errors import ConfigError

    for section, key in [("resolution", "voxel_size"), ("pairwise", "verification.min_score"),
                         ("rotation_averaging", "kernel_scale_deg")]:
        for bad in (float("nan"), float("inf")):
            head, _, leaf = key.rpartition(".")
            value: dict = {leaf: bad}
            if head:
                value = {head: value}
            with pytest.raises((ConfigError, ValueError)) as info:
                PipelineConfig.from_dict({section: value})
            assert leaf in str(info.value)


def test_overruled_edges_that_agree_on_another_place_flag_a_contested_join(room_run, tmp_path: Path) -> None:
    """The join check reads the edges the global stages disabled (engine.app.rivals): three of them that agree on
    turning one scan by 90 degrees about the vertical through it make its join contested, in the pipeline's
    check and in summary.json."""
    from engine.core.geometry import so3_exp

    q = room_run.branch()
    q.run()  # its own stage state: done, with the same poses as the module's run
    assert not [j for j in q.check_joins() if j.verdict == "contested"]
    P = q.poses()
    scan = next(n for n in q.graph.names if n != q._reference())
    c = P[scan][:3, :3] @ q.working[scan].coarse.mean(axis=0) + P[scan][:3, 3]
    turn = make_transform(np.eye(3), c) @ make_transform(so3_exp(np.array([0.0, 0.0, np.pi / 2])), np.zeros(3)) \
        @ make_transform(np.eye(3), -c)
    turned = {**P, scan: turn @ P[scan]}
    # three of its five edges: more than the two used edges left to hold it where it is
    rivals = [e for e in q.graph.edges if scan in (e.source, e.target)][:3]
    assert len(rivals) == 3
    for e in rivals:  # as the spanning tree would have left them: verified, overruled
        e.target_from_source = invert(turned[e.target]) @ turned[e.source]
        e.enabled, e.auto_disabled, e.disabled_reason = False, True, "contradicts the verified spanning tree"
    q.graph.check_connectivity()
    contested = [j for j in q.check_joins() if j.verdict == "contested"]
    assert len(contested) == 1
    j = contested[0]
    assert j.group == [scan] and j.flagged and sorted(j.rival_edges) == sorted(e.key for e in rivals)
    assert j.rival_rotation_deg == pytest.approx(90.0, abs=0.01) and j.rival_shift < q.resolution.voxel
    assert j.edges and all(scan in k for k in j.edges)  # the used edges that hold it now
    paths = write_results(q, tmp_path)
    summary = json.loads(paths["summary"].read_text())
    assert [f["verdict"] for f in summary["joins"]["flagged"]] == ["contested"]
    assert "contested by a rival placement" in summary["joins"]["text"]
