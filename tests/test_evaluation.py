"""Pose evaluation: all-pairs errors and the 3DMatch benchmark-pairs protocol, on synthetic poses with
known errors, and the protocol's files read as the benchmark writes them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from engine.app.evaluation import evaluate, evaluate_benchmark_pairs, load_poses, read_poses
from engine.core.errors import ConfigError, InvalidTransformError, UsageError, WednesdayError
from engine.core.geometry import invert, make_transform, so3_exp, transform_points


def _poses(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {f"cloud_bin_{i}.ply": make_transform(so3_exp(rng.normal(size=3)), rng.normal(size=3)) for i in range(n)}


def _write_benchmark(folder: Path, gt: dict[str, np.ndarray], pairs: list[tuple[int, int]]) -> Path:
    """gt.log / gt.info in the 3DMatch layout: ``i j n`` then the 4x4 ``inv(T_i) T_j``; the information
    matrix of a pair with unit point spread (identity rotation block scaled, as the benchmark's)."""
    n = len(gt)
    log, info = [], []
    for i, j in pairs:
        M = invert(gt[f"cloud_bin_{i}.ply"]) @ gt[f"cloud_bin_{j}.ply"]
        log.append(f"{i}\t {j}\t {n}\t")
        log += ["\t".join(f"{v: .8e}" for v in row) for row in M]
        info.append(f"{i}\t {j}\t {n}\t")
        I6 = np.diag([1000.0, 1000.0, 1000.0, 400.0, 400.0, 400.0])
        info += ["\t".join(f"{v: .8e}" for v in row) for row in I6]
    (folder / "gt.log").write_text("\n".join(log) + "\n")
    (folder / "gt.info").write_text("\n".join(info) + "\n")
    return folder / "gt.log"


def test_all_pairs_errors_are_frame_free_and_exact() -> None:
    gt = _poses(5, 0)
    G = make_transform(so3_exp(np.array([0.3, -0.2, 1.0])), np.array([5.0, -1.0, 2.0]))
    moved = {k: G @ T for k, T in gt.items()}  # another world frame: no error
    rep = evaluate(moved, gt)
    assert rep.pairs == 10 and rep.rotation_max_deg < 1e-6 and rep.translation_max < 1e-9
    # one scan rotated by 2 degrees about its own origin: the 4 pairs with it have exactly 2 degrees
    bad = dict(moved)
    bad["cloud_bin_3.ply"] = moved["cloud_bin_3.ply"] @ make_transform(so3_exp(np.radians([0.0, 0.0, 2.0])), np.zeros(3))
    rep = evaluate(bad, gt)
    errs = sorted(e.rotation_deg for e in rep.errors)
    assert errs[-4:] == pytest.approx([2.0] * 4, abs=1e-6) and max(errs[:-4]) < 1e-6


def test_benchmark_pairs_protocol(tmp_path: Path) -> None:
    gt = _poses(6, 1)
    log = _write_benchmark(tmp_path, gt, [(0, 1), (0, 2), (1, 3), (2, 5), (3, 4)])
    rep = evaluate_benchmark_pairs(gt, log)
    # consecutive pairs (0,1) and (3,4) are not counted
    assert (rep.pairs, rep.registered, rep.recall) == (3, 3, 1.0)
    assert rep.rotation_mean_deg < 1e-5 and rep.translation_mean < 1e-6  # the files hold 9 digits
    assert evaluate_benchmark_pairs(gt, log, nonconsecutive=False).pairs == 5

    est = dict(gt)
    # scan 5 off by 1 cm: RMSE^2 = 1000 * 1e-4 / 1000 = (1 cm)^2, registered, TE 1 cm on pair (2, 5)
    est["cloud_bin_5.ply"] = gt["cloud_bin_5.ply"] @ make_transform(np.eye(3), np.array([0.0, 0.01, 0.0]))
    # scan 3 off by 30 cm: not registered, so left out of the error means
    est["cloud_bin_3.ply"] = gt["cloud_bin_3.ply"] @ make_transform(np.eye(3), np.array([0.3, 0.0, 0.0]))
    rep = evaluate_benchmark_pairs(est, log)
    assert (rep.pairs, rep.registered) == (3, 2)
    assert rep.recall == pytest.approx(2 / 3)
    assert rep.translation_mean == pytest.approx(0.005, abs=1e-6)  # (0 + 1 cm) / 2
    # a scan missing from the estimate counts as not registered, and is named
    del est["cloud_bin_2.ply"]
    rep = evaluate_benchmark_pairs(est, log)
    assert rep.missing == ["cloud_bin_2"] and rep.registered == 0
    assert rep.to_dict()["rotation_mean_deg"] is None  # no registered pair: no mean, and valid JSON
    assert "no pair registered" in rep.lines()[1]
    json.dumps(rep.to_dict(), allow_nan=False)


def test_benchmark_files_with_errors_name_the_file(tmp_path: Path) -> None:
    gt = _poses(4, 2)
    log = _write_benchmark(tmp_path, gt, [(0, 2)])
    (tmp_path / "gt.info").write_text("0 2 4\n1 2 3\n")
    with pytest.raises(ConfigError, match="gt.info"):
        evaluate_benchmark_pairs(gt, log)
    (tmp_path / "gt.log").write_text("0 2 4\n1 0 0 x\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(ConfigError, match="gt.log"):
        evaluate_benchmark_pairs(gt, log)
    with pytest.raises(ConfigError, match="nothing.log"):
        evaluate_benchmark_pairs(gt, tmp_path / "nothing.log")


def test_eval_command_reports_the_benchmark_pairs(tmp_path: Path) -> None:
    gt = _poses(5, 3)
    log = _write_benchmark(tmp_path, gt, [(0, 2), (1, 4)])
    (tmp_path / "gt.json").write_text(json.dumps({"world_from_scan": {k: v.tolist() for k, v in gt.items()}}))
    (tmp_path / "poses.json").write_text(json.dumps(
        {"scans": [{"name": k, "world_from_scan": v.tolist()} for k, v in gt.items()]}))
    out = subprocess.run(
        [sys.executable, "-m", "engine.cli", "eval", str(tmp_path / "poses.json"), "--gt", str(tmp_path / "gt.json"),
         "--scene-size", "10", "--benchmark-log", str(log)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "2 non-consecutive pairs, 2 registered" in out.stdout
    rep = json.loads((tmp_path / "eval.json").read_text())
    assert rep["benchmark_pairs"][0]["recall"] == 1.0


# ------------------------------------------------------------------ malformed poses / GT files
_EYE = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
_HUGE_INT = "[[1, 0, 0, " + str(10**400) + "], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]"


@pytest.mark.parametrize(
    ("content", "said"),
    [
        (b'{"scans": [\xff\xfe]}', "byte 0xff at offset 11 is not UTF-8"),
        (b"\x00\xff\xfe\n", "byte 0xff at offset 1 is not UTF-8"),
        (json.dumps({"scans": [{"name": "a", "world_from_scan": _EYE}, {"world_from_scan": _EYE}]}).encode(),
         'scans[1]: no scan "name"'),
        (json.dumps({"scans": ["a", "b"]}).encode(), "scans[0]: expected an object"),
        (json.dumps({"scans": {"a": _EYE}}).encode(), '"scans" must be a list'),
        (json.dumps({"scans": [{"name": "a"}]}).encode(), "scans[0] ('a'): no \"world_from_scan\""),
        (json.dumps({"scans": [{"name": "a", "world_from_scan": _EYE}] * 2}).encode(), "appears twice"),
        (('{"scans": [{"name": "a", "world_from_scan": ' + _HUGE_INT + "}]}").encode(),
         "scans[0] ('a') world_from_scan: not a valid rigid transform: a number is too large"),
        (('{"world_from_scan": {"s1": ' + _HUGE_INT + "}}").encode(),
         "world_from_scan['s1']: not a valid rigid transform"),
        (b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
        (('{"scans": [{"name": "a", "world_from_scan": [[' + "9" * 5000 + "]]}]}").encode(), "not valid JSON"),
        (json.dumps({"world_from_scan": [_EYE]}).encode(), '"world_from_scan" must be an object'),
        (json.dumps({"world_from_scan": {"s1": _EYE}, "units": ["m"]}).encode(), '"units" must be a string'),
        (json.dumps([1, 2]).encode(), "got a list"),
    ],
)
def test_malformed_poses_files_are_typed_errors_naming_the_file_and_entry(
        tmp_path: Path, content: bytes, said: str) -> None:
    """Each of these gave a raw traceback (UnicodeDecodeError, KeyError, AttributeError, OverflowError,
    RecursionError) in eval, export and edges."""
    path = tmp_path / "poses.json"
    path.write_bytes(content)
    with pytest.raises(WednesdayError) as info:
        load_poses(path)
    assert isinstance(info.value, UsageError | InvalidTransformError)
    assert str(path) in str(info.value) and said in str(info.value), str(info.value)


def test_eval_command_names_a_malformed_file_without_a_traceback(tmp_path: Path) -> None:
    good = tmp_path / "gt.json"
    good.write_text(json.dumps({"world_from_scan": {"a": _EYE, "b": _EYE}}))
    bad = tmp_path / "poses.json"
    bad.write_text(json.dumps({"scans": [{"world_from_scan": _EYE}]}))
    r = subprocess.run([sys.executable, "-m", "engine.cli", "eval", str(bad), "--gt", str(good)],
                       capture_output=True, text=True)
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert f"{bad}: scans[0]: no scan \"name\"" in r.stderr


def test_an_unfinished_estimate_and_one_sided_scans_are_reported(tmp_path: Path) -> None:
    gt = _poses(5, 2)
    est = {k: v for k, v in gt.items() if k != "cloud_bin_4.ply"}
    est["extra.ply"] = np.eye(4)
    path = tmp_path / "poses.json"
    path.write_text(json.dumps({
        "units": "m", "complete": False, "unfinished": "pairwise cancelled",
        "scans": [{"name": k, "world_from_scan": v.tolist(), "included": k != "cloud_bin_1.ply"}
                  for k, v in est.items()]}))
    pf = read_poses(path)
    assert not pf.complete and pf.unfinished == "pairwise cancelled" and pf.left_out == ["cloud_bin_1.ply"]
    assert load_poses(path)[0].keys() == pf.poses.keys()
    rep = evaluate(pf.poses, gt, unfinished=pf.unfinished)
    assert (rep.scans, rep.pairs) == (4, 6)
    assert rep.missing == ["cloud_bin_4.ply"] and rep.not_in_gt == ["extra.ply"]
    text = "\n".join(rep.lines())
    assert "did not finish (pairwise cancelled)" in text
    assert "1 of the 5 ground-truth scans is missing from the estimate, not scored: cloud_bin_4.ply" in text
    assert "1 of the 5 estimated scans is not in the ground truth, not scored: extra.ply" in text
    d = rep.to_dict()
    assert d["unfinished"] == "pairwise cancelled" and d["not_in_gt"] == ["extra.ply"]
    # a finished file says nothing of the kind
    path.write_text(json.dumps({"complete": True, "scans": [{"name": k, "world_from_scan": v.tolist()}
                                                            for k, v in gt.items()]}))
    pf = read_poses(path)
    assert pf.complete and pf.unfinished is None and pf.left_out == []
    text = "\n".join(evaluate(pf.poses, gt).lines())
    assert "did not finish" not in text and "not scored" not in text


def test_wrong_edges_names_the_used_edges_the_truth_contradicts_and_the_checks_they_passed():
    from engine.app.evaluation import wrong_edges

    rng = np.random.default_rng(3)
    gt = {n: make_transform(so3_exp(rng.normal(size=3)), rng.normal(size=3)) for n in "abcd"}

    def edge(s, t, T, used=True, **metrics):
        return {"source": s, "target": t, "target_from_source": T.tolist(), "used": used, "weight": 0.97,
                "metrics": metrics}

    right = invert(gt["b"]) @ gt["a"]
    off = make_transform(so3_exp(np.radians([0.0, 0.0, 90.0])), np.zeros(3)) @ (invert(gt["c"]) @ gt["b"])
    slid = make_transform(np.eye(3), np.array([0.5, 0.0, 0.0])) @ (invert(gt["d"]) @ gt["c"])
    doc = {"edges": [edge("a", "b", right, overlap=0.5), edge("b", "c", off, overlap=0.4, score=0.8,
                                                                consistent_triangles=2),
                     edge("c", "d", slid, overlap=0.3), edge("a", "d", off, used=False)]}
    scored, wrong = wrong_edges(doc, gt, 15.0, 0.3, flagged_edges={("c", "d")})
    assert scored == 3  # the unused edge is not scored
    assert [(w["source"], w["target"]) for w in wrong] == [("b", "c"), ("c", "d")]  # worst first
    assert wrong[0]["rotation_error_deg"] == pytest.approx(90.0, abs=1e-6)
    assert wrong[1]["translation_error"] == pytest.approx(0.5, abs=1e-9) and wrong[1]["flagged_join"]
    assert not wrong[0]["flagged_join"]
    assert wrong[0]["passed"] == ["verification (overlap 0.40, score 0.80)", "2 consistent triangle(s)",
                                  "rotation-averaging weight 0.97"]


def test_point_error_is_the_rms_displacement_of_both_scans_points() -> None:
    rng = np.random.default_rng(4)
    gt = _poses(3, 2)
    pts = {n: rng.normal(size=(500, 3)) * [2.0, 1.0, 0.5] + rng.normal(size=3) for n in gt}
    est = dict(gt)
    off = make_transform(so3_exp(np.radians([1.0, -0.5, 2.0])), np.array([0.03, -0.01, 0.02]))
    est["cloud_bin_1.ply"] = gt["cloud_bin_1.ply"] @ off
    rep = evaluate(est, gt, points=pts)
    by_pair = {(e.a, e.b): e for e in rep.errors}
    a, b = "cloud_bin_0.ply", "cloud_bin_1.ply"
    e_ab, g_ab = invert(est[a]) @ est[b], invert(gt[a]) @ gt[b]
    d_b = transform_points(e_ab, pts[b]) - transform_points(g_ab, pts[b])
    d_a = transform_points(invert(e_ab), pts[a]) - transform_points(invert(g_ab), pts[a])
    brute = np.sqrt(np.mean(np.concatenate([(d_b**2).sum(1), (d_a**2).sum(1)])))
    assert by_pair[(a, b)].point_rms == pytest.approx(brute, rel=1e-9)
    assert by_pair[(a, "cloud_bin_2.ply")].point_rms == pytest.approx(0.0, abs=1e-9)
    assert rep.point_rms_max == pytest.approx(max(e.point_rms for e in rep.errors))
    assert any("point error" in line for line in rep.lines())
    # frame independence: moving scan 1's frame origin 100 units from its points (points re-expressed in
    # the new frame, both poses moved with it) changes the translation error, not the point error
    shift = make_transform(np.eye(3), np.array([100.0, 0.0, 0.0]))
    gt2, est2, pts2 = dict(gt), dict(est), dict(pts)
    gt2[b], est2[b] = gt[b] @ shift, est[b] @ shift
    pts2[b] = transform_points(invert(shift), pts[b])
    rep2 = evaluate(est2, gt2, points=pts2)
    e2 = {(e.a, e.b): e for e in rep2.errors}[(a, b)]
    assert e2.point_rms == pytest.approx(by_pair[(a, b)].point_rms, rel=1e-6)
    assert e2.translation > 10 * by_pair[(a, b)].translation
    # without points: no point error
    assert evaluate(est, gt).point_rms_mean is None
