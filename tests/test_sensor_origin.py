"""Sensor origins: a laser setup stored in a registered frame is a range image seen from its scanner, not from
its frame origin. The file's scanner position (PTX header) or a config override gives the working copy its
visibility model, its normals' orientation and so the free-space check."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from engine.app.pipeline import Pipeline
from engine.core.config import ClassicalMatcherConfig, PipelineConfig, ResolutionConfig
from engine.core.errors import ConfigError
from engine.core.geometry import make_transform, transform_points
from engine.io import read_scan_file
from engine.io.ptx import PtxSetup, write_ptx
from engine.matching.preprocess import GRID_STEP_SPREAD_MAX, grid_step_spread, prepare_scan
from engine.matching.resolution import choose_resolution
from engine.matching.verification import free_space_counts
from engine.synthetic.scenes import make_site_scene
from engine.synthetic.sensors import gridded, scan_terrestrial


@pytest.fixture(scope="module")
def site():  # noqa: ANN201
    return make_site_scene(11, extent=40.0)


def _registered_ptx(site, folder: Path, name: str, position: list[float], seed: int) -> Path:  # noqa: ANN001
    s = scan_terrestrial(site, position, seed, h_res_deg=0.5, v_res_deg=0.5, heading_deg=10.0 * seed)
    P, inten = gridded(s)
    world = transform_points(s.world_from_scan, P.reshape(-1, 3)).reshape(P.shape)  # exported registered
    return write_ptx(folder / name, [PtxSetup(world, inten, None, s.world_from_scan, np.eye(4))])


def test_the_scanner_position_makes_a_registered_setup_a_range_image(site, tmp_path: Path) -> None:  # noqa: ANN001
    (scan,) = read_scan_file(_registered_ptx(site, tmp_path, "a.ptx", [6.0, -4.0, 1.7], 1))
    np.testing.assert_allclose(scan.metadata["sensor_origin"], [6.0, -4.0, 1.7], atol=1e-6)
    res = choose_resolution([scan.points], ResolutionConfig())
    cfg = ClassicalMatcherConfig()
    seen = prepare_scan(scan, res, cfg)  # from the file's scanner position
    blind = prepare_scan(scan, res, cfg, sensor_origin=np.array([-15.0, 12.0, 0.0]))  # from elsewhere
    assert seen.range_image and seen.layering < 0.05, seen.layering
    assert blind.layering > seen.layering + 0.1
    np.testing.assert_allclose(seen.sensor_origin, [6.0, -4.0, 1.7], atol=1e-6)
    # normals face the scanner
    to_sensor = seen.sensor_origin - seen.fine
    assert np.mean((to_sensor * seen.fine_normals).sum(axis=1) > 0) > 0.99
    # the scan's own points support its visibility model; points moved towards the scanner violate it
    v, s = free_space_counts(seen, seen.fine, 1.5 * res.voxel)
    assert v == 0 and s > 0.9 * len(seen.fine)
    nearer = seen.sensor_origin + 0.5 * (seen.fine - seen.sensor_origin)
    v, _ = free_space_counts(seen, nearer, 1.5 * res.voxel)
    assert v > 0.5 * len(seen.fine)


def test_a_config_override_names_known_scans_and_reprepares_them(site, tmp_path: Path) -> None:  # noqa: ANN001
    for i, pos in enumerate(([0.0, 0.0, 1.6], [5.0, 2.0, 1.6])):
        _registered_ptx(site, tmp_path, f"s{i}.ptx", pos, i + 1)
    scans = [read_scan_file(tmp_path / f"s{i}.ptx")[0] for i in range(2)]
    with pytest.raises(ConfigError, match="sensor_origins: 'nope.ptx' is not a scan"):
        Pipeline(scans, PipelineConfig(sensor_origins={"nope.ptx": (0, 0, 0)}), work_dir=tmp_path / "w0")
    pl = Pipeline(scans, PipelineConfig(), work_dir=tmp_path / "w")
    np.testing.assert_allclose(pl.sensor_origin("s1.ptx"), [5.0, 2.0, 1.6], atol=1e-6)
    pl.prepare()
    np.testing.assert_allclose(pl.working["s1.ptx"].sensor_origin, [5.0, 2.0, 1.6], atol=1e-6)
    pl.set_config(PipelineConfig(sensor_origins={"s1.ptx": (1.0, 1.0, 1.0)}))
    assert "s1.ptx" not in pl.working and "s0.ptx" in pl.working
    np.testing.assert_allclose(pl.sensor_origin("s1.ptx"), [1.0, 1.0, 1.0])
    pl.prepare()
    np.testing.assert_allclose(pl.working["s1.ptx"].sensor_origin, [1.0, 1.0, 1.0])
    assert pl.status["pairwise"].value in ("pending", "stale")


def test_a_rigid_motion_of_the_frame_moves_the_origin_with_it(site, tmp_path: Path) -> None:  # noqa: ANN001
    """The same setup stored in two frames (one moved 37 m from the scanner) gives the same visibility
    verdicts, each seen from its own sensor origin."""
    s = scan_terrestrial(site, [2.0, 3.0, 1.6], 7, h_res_deg=0.5, v_res_deg=0.5)
    T = make_transform(np.eye(3), np.array([30.0, -20.0, 5.0]))
    P, inten = gridded(s)
    moved = transform_points(T, P.reshape(-1, 3)).reshape(P.shape)
    a = read_scan_file(write_ptx(tmp_path / "a.ptx", [PtxSetup(P, inten)]))[0]
    b = read_scan_file(write_ptx(tmp_path / "b.ptx", [PtxSetup(moved, inten, None, T, np.eye(4))]))[0]
    res = choose_resolution([a.points], ResolutionConfig())
    wa = prepare_scan(a, res, ClassicalMatcherConfig(), with_features=False)
    wb = prepare_scan(b, res, ClassicalMatcherConfig(), with_features=False)
    assert wa.range_image and wb.range_image
    probe = wa.sensor_origin + 0.7 * (wa.fine[::5] - wa.sensor_origin)
    va, _ = free_space_counts(wa, probe, 1.5 * res.voxel)
    vb, _ = free_space_counts(wb, transform_points(T, probe), 1.5 * res.voxel)
    assert va > 0.5 * len(probe) and abs(va - vb) <= 0.02 * len(probe)


def test_a_measurement_grid_is_a_range_image_and_a_contradicting_origin_is_named(site, caplog) -> None:  # noqa: ANN001
    """A scanner's grid (PTX, structured E57) seen from its scanner is a range image by construction, whatever
    its layering, and passes silently; an origin that the grid contradicts (here 58 m to the side: the angles
    between neighbouring rows no longer constant) is named in a warning, and the scan is judged by its layering
    (refused here), as the same points without a grid are, silently."""
    import logging

    from engine.core.scan import Scan

    s = scan_terrestrial(site, [2.0, 3.0, 1.6], 7, h_res_deg=0.5, v_res_deg=0.5)
    P, inten = gridded(s)
    ok = np.isfinite(P[..., 0])
    rows, cols = np.nonzero(ok)
    wrong = {"sensor_origin": [60.0, 0.0, 1.6]}
    grid_scan = Scan("grid.ptx", Path("grid.ptx"), P[ok], intensity=inten[ok], grid=np.stack([rows, cols], axis=1),
                     metadata=dict(wrong))
    loose = Scan("loose.ptx", Path("loose.ptx"), P[ok], metadata=dict(wrong))
    right = Scan("right.ptx", Path("right.ptx"), P[ok], intensity=inten[ok], grid=np.stack([rows, cols], axis=1),
                 metadata={"sensor_origin": np.asarray(s.origin, dtype=float).tolist()})
    res = choose_resolution([grid_scan.points], ResolutionConfig())
    with caplog.at_level(logging.WARNING, logger="engine.matching.preprocess"):
        wr = prepare_scan(right, res, ClassicalMatcherConfig(), with_features=False)
        wg = prepare_scan(grid_scan, res, ClassicalMatcherConfig(), with_features=False)
        wl = prepare_scan(loose, res, ClassicalMatcherConfig(), with_features=False)
    assert wr.range_image and not wg.range_image and not wl.range_image, (wr.layering, wg.layering)
    assert grid_step_spread(right.points, right.grid, np.asarray(s.origin, dtype=float)) < 0.01
    assert grid_step_spread(grid_scan.points, grid_scan.grid, np.array(wrong["sensor_origin"])) > GRID_STEP_SPREAD_MAX
    assert any("grid.ptx: its measurement grid does not fit" in r.getMessage() for r in caplog.records)
    assert not any("loose.ptx" in r.getMessage() or "right.ptx" in r.getMessage() for r in caplog.records)


def test_grids_that_fit_their_origins_settle_the_free_space_check() -> None:
    """``free_space: auto`` tests its model on the cycle-consistent edges unless every scan's grid fits its
    sensor origin: then the origins are the scanners' positions, whatever violations the (possibly wrong,
    mutually consistent) edges show. A single scan without that proof leaves it to the data."""
    from types import SimpleNamespace

    from engine.core.config import PairwiseConfig
    from engine.matching.result import PairResult
    from engine.stages.pairwise import decide_free_space

    T = make_transform(np.eye(3), np.array([1.0, 0.0, 0.0]))
    results = [PairResult(s, t, "classical", T if (s, t) != ("a", "c") else T @ T, True, "",
                          metrics={"overlap": 0.6, "free_space_violation": 0.3})
               for s, t in (("a", "b"), ("b", "c"), ("a", "c"), ("c", "d"), ("b", "d"))]
    results[-1].target_from_source = T @ T @ T  # not needed for the decision; keeps d in the triangles
    cfg = PairwiseConfig()
    verified = {n: SimpleNamespace(origin_verified=True) for n in "abcd"}
    on, why = decide_free_space(results, cfg, 0.1, verified)  # type: ignore[arg-type]
    assert on and "measurement grids of all 4 scans fit" in why
    off, why_off = decide_free_space(results, cfg, 0.1, {**verified, "d": SimpleNamespace(origin_verified=False)})  # type: ignore[arg-type]
    assert not off and "cycle-consistent edges" in why_off, why_off
    assert decide_free_space(results, cfg, 0.1)[0] is False  # no scans given: the data decide
    forced = cfg.model_copy(deep=True)
    forced.verification.free_space = "off"
    assert decide_free_space(results, forced, 0.1, verified) == (False, "off (config)")  # type: ignore[arg-type]
