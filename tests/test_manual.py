"""Aligning a pair by hand (engine.matching.manual): the point-pair fit, its errors, and the hand edge in the pipeline and
session: enabled as the user's decision, undone and redone, kept across a pairwise re-run and a project reopen,
given its pairwise result back, and added for a pair that was no candidate."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers import GLOBAL

from engine.app.session import Session, edit_text
from engine.core.config import PipelineConfig
from engine.core.errors import EdgeError
from engine.core.geometry import invert, pose_errors, transform_points
from engine.matching.manual import fit_point_pairs
from engine.stages.base import StageStatus
from engine.synthetic import make_dataset, save_dataset

pytestmark = pytest.mark.slow


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, rng.normal(scale=5.0, size=3)
    return T


def test_point_pair_fit_recovers_the_transform() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        T = _random_pose(rng)
        S = rng.uniform(-3, 3, size=(int(rng.integers(3, 9)), 3))
        est, resid = fit_point_pairs(S, transform_points(T, S))
        rot, trans = pose_errors(est, T)
        assert rot < 1e-7 and trans < 1e-9
        assert resid.max() < 1e-9


def test_point_pair_fit_refuses_bad_picks_by_name() -> None:
    S = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    with pytest.raises(EdgeError, match="a -> b: 2 point pairs picked; at least 3"):
        fit_point_pairs(S[:2], S[:2], source="a", target="b")
    with pytest.raises(EdgeError, match="3 points picked on the source but 2 on the target"):
        fit_point_pairs(S, S[:2], source="a", target="b")
    with pytest.raises(EdgeError, match="NaN or inf"):
        fit_point_pairs(S, np.where(S == 1, np.nan, S), source="a", target="b")
    line = np.array([[0.0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]])
    with pytest.raises(EdgeError, match="target lie on one line") as info:
        fit_point_pairs(np.vstack([S, [[1, 1, 0]]]), line, source="a", target="b")
    assert "triangle" in info.value.hint
    with pytest.raises(EdgeError, match="source lie on one line"):
        fit_point_pairs(np.zeros((3, 3)), S, source="a", target="b")


@pytest.fixture(scope="module")
def chain(tmp_path_factory: pytest.TempPathFactory) -> tuple:  # type: ignore[type-arg]
    """Five room scans along a path: the far pairs do not overlap and are rejected."""
    folder = tmp_path_factory.mktemp("hand") / "chain"
    ds = make_dataset(kind="room", n_scans=5, seed=5, points_per_scan=5000, overlap="chain", overlap_range=(0.4, 0.8))
    save_dataset(ds, folder)
    M = ds.overlap_matrix()
    overlap = {(a, b): float(min(M[i, j], M[j, i])) for i, a in enumerate(ds.names) for j, b in enumerate(ds.names)}
    return folder, {n: np.asarray(T) for n, T in ds.gt_world_from_scan.items()}, overlap


def _rejected_overlapping(session: Session, overlap: dict[tuple[str, str], float]) -> tuple[str, str]:
    """The rejected pair that overlaps most under the ground truth (a pair a user would align by hand)."""
    rows = [r for r in session.edge_rows() if not r.accepted]
    key = max((r.key for r in rows), key=overlap.__getitem__)
    assert overlap[key] > 0.08, "no rejected pair overlaps"
    return key


def _session(tmp: Path, **pairwise: object) -> Session:
    cfg = PipelineConfig()
    cfg.pairwise.workers = 1
    for k, v in pairwise.items():
        setattr(cfg.pairwise.candidates, k, v)
    return Session(cfg, cache_dir=tmp / "cache")


def _ran(tmp: Path, folder: Path, **pairwise: object) -> Session:
    """A session on ``folder`` that has run every stage."""
    s = _session(tmp, **pairwise)
    s.open_folder(folder)
    assert s.run_all().ok
    return s


def _gt_edge(gt: dict[str, np.ndarray], key: tuple[str, str]) -> np.ndarray:
    return invert(gt[key[1]]) @ gt[key[0]]


def _picks(session: Session, gt: dict[str, np.ndarray], key: tuple[str, str], noise: float,
           seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Four points of the source scan and the same points in the target frame, as a user would click them
    (off by ``noise``)."""
    rng = np.random.default_rng(seed)
    pts = session.pipeline.working[key[0]].fine
    idx = rng.choice(len(pts), size=4, replace=False)
    src = pts[idx]
    tgt = transform_points(_gt_edge(gt, key), src) + rng.normal(scale=noise, size=src.shape)
    return src, tgt


def test_a_pair_aligned_from_picked_points(chain: tuple, tmp_path: Path) -> None:  # type: ignore[type-arg]
    folder, gt, overlap = chain
    s = _ran(tmp_path, folder)
    key = _rejected_overlapping(s, overlap)
    before_T = s.pipeline.graph.edge(*key).target_from_source.copy()
    src, tgt = _picks(s, gt, key, noise=s.voxel)
    # picks alone land near, ICP from them lands on the ground truth
    raw = s.preview_hand_alignment(key, source_picks=src, target_picks=tgt, refine=False)
    refined = s.preview_hand_alignment(key, source_picks=src, target_picks=tgt)
    raw_err = pose_errors(raw.target_from_source, _gt_edge(gt, key))
    err = pose_errors(refined.target_from_source, _gt_edge(gt, key))
    # this pair overlaps by 10 %; picks off by a voxel: ICP lands within a degree and a voxel (7 cm)
    assert err[0] < 1.0 and err[1] < s.voxel, err
    assert err[0] < 0.5 * raw_err[0] and err[1] < 0.5 * raw_err[1], (raw_err, err)
    assert refined.metrics["picked_pairs"] == 4 and refined.metrics["picks_rmse"] > 0
    assert refined.method == "hand-point-pairs+icp" and refined.accepted
    assert len(refined.source_points) > 100
    assert not s.can_undo  # previews change nothing

    r = s.set_hand_alignment(refined)
    assert r.by_hand and r.enabled and r.accepted and r.user_set
    e = s.pipeline.graph.edge(*key)
    first_T, first_pts = e.target_from_source.copy(), e.source_points.copy()
    assert pose_errors(first_T, refined.target_from_source)[0] < 1e-9
    assert s.undo_text == f"Align {key[0]} – {key[1]} by hand"
    assert all(s.stage_row(st).status.value == "stale" for st in GLOBAL)
    assert s.run_all().ok
    e = s.pipeline.graph.edge(*key)
    assert "translation_averaging" in e.residuals
    assert e.residuals["translation_averaging"]["rotation_deg"] < 1.0

    # undo gives the pair its pairwise result back, redo the hand alignment, the same transform
    s.undo()
    e = s.pipeline.graph.edge(*key)
    assert not e.accepted and not e.enabled and e.method != refined.method
    np.testing.assert_array_equal(e.target_from_source, before_T)
    s.redo()
    e = s.pipeline.graph.edge(*key)
    assert e.method == refined.method and e.enabled
    np.testing.assert_array_equal(e.target_from_source, first_T)
    np.testing.assert_array_equal(e.source_points, first_pts)

    # a pairwise re-run keeps it
    s.pipeline.run_stage("pairwise")
    e = s.pipeline.graph.edge(*key)
    assert e.method == refined.method and e.enabled and e.user_set
    np.testing.assert_array_equal(e.target_from_source, first_T)

    # the project keeps it: the same edge after a reopen, and its undo still works there
    assert s.run_all().ok
    poses = s.poses()
    path = s.new_project(tmp_path / "hand.wedproj")
    s.close()
    s2 = _session(tmp_path)
    s2.open_project(path)
    e = s2.pipeline.graph.edge(*key)
    assert e.method == refined.method and e.enabled
    np.testing.assert_array_equal(e.target_from_source, first_T)
    np.testing.assert_array_equal(e.source_points, first_pts)
    for n, T in s2.poses().items():
        np.testing.assert_array_equal(T, poses[n])
    assert s2.undo() == f"Align {key[0]} – {key[1]} by hand"
    assert not s2.pipeline.graph.edge(*key).enabled
    s2.close()
    s3 = _session(tmp_path)
    s3.open_project(path)
    assert not s3.pipeline.graph.edge(*key).enabled  # the undo was saved at once
    assert s3.redo() is not None and s3.pipeline.graph.edge(*key).method == refined.method
    s3.close()


def test_a_pair_aligned_from_the_global_poses_and_given_back(chain: tuple, tmp_path: Path) -> None:  # type: ignore[type-arg]
    folder, gt, overlap = chain
    s = _ran(tmp_path, folder)
    key = _rejected_overlapping(s, overlap)
    r = s.align_pair_by_hand(key, start="global-poses")
    assert r.method == "hand-global-poses+icp" and r.reason == "aligned by hand from the global poses + ICP"
    err = pose_errors(s.pipeline.graph.edge(*key).target_from_source, _gt_edge(gt, key))
    assert err[0] < 1.0 and err[1] < s.voxel, err
    back = s.revert_hand_alignment(key)
    assert not back.by_hand and not back.accepted and not back.enabled
    assert s.undo_text == f"Give {key[0]} – {key[1]} its pairwise result back"
    with pytest.raises(EdgeError, match="was not aligned by hand"):
        s.revert_hand_alignment(key)
    s.undo()
    assert s.pipeline.graph.edge(*key).method == "hand-global-poses+icp"


def test_an_undone_hand_alignment_gives_the_edge_its_residuals_back(chain: tuple, tmp_path: Path) -> None:  # type: ignore[type-arg]
    """Undoing a hand alignment of an enabled edge brings the stages back to done: the edge, rebuilt from its
    pairwise result, has the residuals of those stages again (it had none: the GUI showed no global RMSE and
    left it out of the worst edges and the means)."""
    folder, _gt, _overlap = chain
    s = _ran(tmp_path, folder)
    row = next(r for r in s.edge_rows() if r.enabled)
    before = {st: dict(v) for st, v in s.pipeline.graph.edge(*row.key).residuals.items()}
    assert set(before) >= {"spanning_tree", "rotation_averaging", "translation_averaging"}
    s.align_pair_by_hand(row.key, start="global-poses")
    s.undo()
    assert all(r.status == StageStatus.DONE for r in s.stage_rows())
    assert s.pipeline.graph.edge(*row.key).residuals == before
    assert s.edge_row(row.key).global_rmse == row.global_rmse is not None


def test_a_pair_that_was_no_candidate_gets_an_edge(chain: tuple, tmp_path: Path) -> None:  # type: ignore[type-arg]
    folder, gt, overlap = chain
    s = _ran(tmp_path, folder, strategy="knn", neighbours=1, spatial_rounds=0, use_priors=False)
    names = s.scan_names
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:] if not s.pipeline.graph.has_edge(a, b)]
    assert pairs, "knn with one neighbour left no pair out"
    key = pairs[0]
    src, tgt = _picks(s, gt, key, noise=0.0)
    r = s.align_pair_by_hand(key, source_picks=src, target_picks=tgt, refine=False)
    assert r.by_hand and r.enabled and r.key in (key, key[::-1])
    n_edges = len(s.edge_rows())
    s.undo()  # the edge stays, rejected and disabled: edges are never deleted
    e = s.pipeline.graph.edge(*key)
    assert len(s.edge_rows()) == n_edges and not e.enabled and not e.accepted
    assert "hand alignment was undone" in e.reason
    s.redo()
    assert s.pipeline.graph.edge(*key).enabled


def test_hand_alignment_errors_name_the_pair(chain: tuple, tmp_path: Path) -> None:  # type: ignore[type-arg]
    folder, _gt, _overlap = chain
    s = _session(tmp_path)
    s.open_folder(folder)
    a, b = s.scan_names[:2]
    with pytest.raises(EdgeError, match=f"{a} -> nope.ply: 'nope.ply' is not a scan"):
        s.preview_hand_alignment((a, "nope.ply"))
    with pytest.raises(EdgeError, match="unknown start"):
        s.preview_hand_alignment((a, b), start="guess")
    with pytest.raises(EdgeError, match="matrix start: no matrix"):
        s.preview_hand_alignment((a, b), start="matrix")
    assert edit_text("edge_by_hand", {"source": a, "target": b, "after": None}).startswith("Give")
