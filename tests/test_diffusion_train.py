"""Training of the denoiser (engine.diffusion.train, engine.diffusion.data): data recipe, batches, a tiny
run, exact resumption, evaluation data refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from engine.core.errors import ConfigError
from engine.diffusion import data as dd
from engine.diffusion import train as tr
from engine.diffusion.diffuser import NoiseSchedule
from engine.diffusion.features import DescriptorFeatures
from engine.diffusion.weights import load_model

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
KINECT = SHARED / "pcl_pairwise_kinect_captures_noGT"


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    """Training data of a tiny recipe, built once (3 synthetic sets and 1 crop set, or 4 synthetic sets without the Kinect captures)."""
    return tmp_path_factory.mktemp("diffusion-data")


def _args(out: Path, data: Path, *extra: str) -> list[str]:
    # 4 sets in all (training needs at least 4): 3 synthetic + 1 crop set, or 4 synthetic without the captures
    if KINECT.is_dir():
        sets = ["--synthetic-sets", "3", "--crop-sets", "1", "--crop-folder", str(KINECT)]
    else:
        sets = ["--synthetic-sets", "4", "--crop-sets", "0"]
    return ["--out", str(out), "--data", str(data), *sets, "--points-per-scan", "3000",
            "--steps", "12", "--batch", "4", "--d-model", "16", "--layers", "1", "--heads", "2", "--ffn", "32",
            "--warmup", "2", "--validate-every", "6", "--log-every", "3", "--checkpoint-every", "4",
            "--no-progress", *extra]


def test_tiny_run_resumes_exactly(tmp_path, data_dir):
    assert tr.main(_args(tmp_path / "a", data_dir)) == 0
    straight = load_model(tmp_path / "a" / "diffusion.pt")
    assert straight.meta["steps"] == 12 and straight.meta["finished"]
    assert straight.features == "descriptor" and straight.feature_dim == DescriptorFeatures.dim
    lines = [json.loads(x) for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert any("validation" in x for x in lines) and any("loss" in x for x in lines)
    # the same run in two pieces
    assert tr.main(_args(tmp_path / "b", data_dir, "--stop-after", "5")) == 0
    half = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)
    assert half["step"] == 5
    assert tr.main(_args(tmp_path / "b", data_dir)) == 0
    resumed = load_model(tmp_path / "b" / "diffusion.pt")
    for k, v in straight.net.state_dict().items():
        torch.testing.assert_close(resumed.net.state_dict()[k], v, rtol=0, atol=0)
    # a resumed run must use the same settings
    assert tr.main(_args(tmp_path / "b", data_dir, "--lr", "0.5")) == 2


def test_data_is_reused_and_deterministic(data_dir):
    sets, meta = dd.load_sets(data_dir / "sets.npz")
    assert meta["features"] == "descriptor" and len(sets) >= 3
    again = dd.synthetic_set(0, dd.DataRecipe.from_dict(meta["recipe"]), DescriptorFeatures())
    assert again is not None
    np.testing.assert_array_equal(again.poses, sets[0].poses)
    np.testing.assert_allclose(again.features, sets[0].features)
    for s in sets:
        assert s.features.shape == (len(s.poses), DescriptorFeatures.dim) and s.scale > 0 and s.voxel > 0


def test_batches_keep_the_reference_and_padding_clean(data_dir):
    sets, _ = dd.load_sets(data_dir / "sets.npz")
    sched = NoiseSchedule()
    b = tr.make_batch(sets, np.random.default_rng(0), 8, 6, sched)
    clean = b["ref_mask"] | b["pad"]
    torch.testing.assert_close(b["y"][clean], b["x0"][clean], rtol=0, atol=0)
    assert (b["ref_mask"].sum(1) == 1).all()
    ref_x = b["x0"][b["ref_mask"]]
    torch.testing.assert_close(ref_x, torch.tensor([[1.0, 0, 0, 0, 1, 0, 0, 0, 0]]).expand_as(ref_x))
    assert ((~b["pad"]).sum(1) >= 2).all() and ((~b["pad"]).sum(1) <= 6).all()


def test_evaluation_data_is_refused(tmp_path):
    (tmp_path / "gt_world_from_scan.json").write_text("{}")
    with pytest.raises(ConfigError, match="evaluation dataset"):
        dd.load_captures(tmp_path)


def test_recipe_round_trip():
    r = dd.DataRecipe(seed=3, scans_per_set=(2, 4))
    assert dd.DataRecipe.from_dict(json.loads(json.dumps(r.to_dict()))) == r
    with pytest.raises(ConfigError):
        dd.DataRecipe.from_dict({"nope": 1})
