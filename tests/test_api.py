"""The Python API (engine.api, re-exported at engine's top): typed errors, config forms, evaluation. The
end-to-end examples (align, save, export, report) run in tests/test_docs.py from the docs' own code."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from helpers import REPO, SAMPLE

import engine
from engine.core.config import PipelineConfig
from engine.core.errors import ConfigError, ScanReadError, WednesdayError
from engine.core.geometry import make_transform, so3_exp


def test_api_is_reexported_lazily():
    # importing a low layer does not load the pipeline: the API comes on first use
    code = ("import sys, engine.core.geometry; print('engine.api' in sys.modules, 'torch' in sys.modules); "
            "engine.align; print('engine.api' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "False", "True"]
    assert set(engine.__all__) >= {"align", "read_scans", "evaluate", "open_project", "Alignment"}
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        engine.nope  # noqa: B018


def test_align_names_a_missing_folder(tmp_path):
    with pytest.raises(ScanReadError, match="no such folder") as info:
        engine.align(tmp_path / "missing")
    assert str(tmp_path / "missing") in str(info.value)


def test_align_needs_two_scans(tmp_path):
    one = tmp_path / "one"
    one.mkdir()
    (one / "a.pcd").write_bytes((SAMPLE / "capture0001.pcd").read_bytes())
    with pytest.raises(WednesdayError, match="at least two readable scans, found 1"):
        engine.align(one)


def test_config_forms(tmp_path):
    from engine.api import _config

    assert _config(None) == PipelineConfig()
    assert _config({"seed": 3}).seed == 3
    path = tmp_path / "c.yaml"
    path.write_text(PipelineConfig(seed=5).to_yaml())
    assert _config(path).seed == 5
    with pytest.raises(ConfigError, match="no_such_key"):
        _config({"no_such_key": 1})


def test_read_scans_of_a_list_and_of_a_folder():
    files = sorted(SAMPLE.glob("capture000[12].pcd"))
    listed = engine.read_scans(files)
    assert [h.name for h in listed.handles] == [p.name for p in files]
    assert listed.unread == []
    folder = engine.read_scans(SAMPLE)
    assert len(folder.handles) == 5 and folder.unread == []
    with pytest.raises(ScanReadError):
        engine.read_scans([SAMPLE / "nope.pcd"])


def test_evaluate_dicts_scores_relative_poses():
    rng = np.random.default_rng(0)
    gt = {f"s{i}": make_transform(so3_exp(rng.normal(size=3)), rng.normal(size=3)) for i in range(4)}
    frame = make_transform(so3_exp(np.array([0.1, 0.2, 0.3])), np.array([5.0, 0.0, 0.0]))
    same = {n: frame @ T for n, T in gt.items()}  # another world frame: relative poses are unchanged
    report = engine.evaluate(same, gt)
    d = report.to_dict()
    assert d["pairs"] == 6
    assert d["rotation_max_deg"] < 1e-6 and d["translation_max"] < 1e-9
    off = dict(same)
    off["s0"] = same["s0"] @ make_transform(so3_exp(np.radians([0.0, 0.0, 10.0])), np.zeros(3))
    worse = engine.evaluate(off, gt).to_dict()
    assert worse["rotation_max_deg"] == pytest.approx(10.0, abs=1e-6)
    assert worse["recall"]["5 deg / 0.3 m"] == pytest.approx(3 / 6)
