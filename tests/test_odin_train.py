"""Tests of engine.odin.train and engine.odin.data: a tiny seeded run, checkpoint and exact resumption,
the data recipe, the guard against evaluation data."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import yaml

from engine.core.errors import ConfigError
from engine.odin import train as odin_train
from engine.odin.config import LossConfig, ModelConfig
from engine.odin.data import DataRecipe, TrainingPairs, build_data, check_allowed

TINY = {
    "data": {"rooms": 1, "room_scans": 3, "objects": 0, "sites": 0, "kinect_pairs_per_capture": 0,
             "validation_rooms": 0, "points_per_scan": 6000, "seed": 7},
    "train": {"steps": 4, "checkpoint_every": 2, "validate_every": 0, "workers": 0, "log_every": 1,
              "warmup": 2, "sinkhorn_iterations": 5},
}


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("odin_data")
    man = build_data(d, DataRecipe.from_dict(TINY["data"]))
    assert man["pairs"] > 0
    return d


def _cfg(tmp: Path, **train: object) -> Path:
    c = json.loads(json.dumps(TINY))
    c["train"].update(train)
    p = tmp / f"cfg_{len(list(tmp.glob('cfg_*')))}.yaml"
    p.write_text(yaml.safe_dump(c))
    return p


def test_data_recipe_and_samples(data_dir):
    pairs = json.loads((data_dir / "pairs.json").read_text())
    assert all(0.1 <= p["overlap"] <= 0.8 for p in pairs)
    tp = TrainingPairs(data_dir, ModelConfig(), LossConfig(), "train", seed=3)
    a, b = tp.sample(5), tp.sample(5)
    assert (a.overlaps == b.overlaps).all() and (a.T_net == b.T_net).all()
    assert a.overlaps.max() > 0.3  # the ground truth survives the random motions
    # idempotent build
    assert build_data(data_dir, DataRecipe.from_dict(TINY["data"]))["pairs"] == len(pairs)


def test_evaluation_data_is_refused(tmp_path):
    with pytest.raises(ConfigError):
        check_allowed("/x/shared/data/3dmatch_sun3d-hotel_umd-maryland_hotel3/cloud_bin_0.ply")
    with pytest.raises(ConfigError):
        check_allowed("/x/shared/data/stanford_bunny_scans")
    with pytest.raises(ConfigError):
        DataRecipe.from_dict({"no_such_key": 1})


def test_training_is_seeded_checkpointed_and_resumes_exactly(tmp_path, data_dir):
    straight = tmp_path / "a"
    assert odin_train.main(["--config", str(_cfg(tmp_path)), "--out", str(straight), "--data", str(data_dir)]) == 0
    assert (straight / "odin.pt").is_file() and (straight / "checkpoint.pt").is_file()
    recs = [json.loads(x) for x in (straight / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs] == [1, 2, 3, 4]
    # interrupted after the first step by the time budget, then resumed
    part = tmp_path / "b"
    assert odin_train.main(["--config", str(_cfg(tmp_path)), "--out", str(part), "--data", str(data_dir),
                            "--max-minutes", "0.000001"]) == 0
    assert torch.load(part / "checkpoint.pt", weights_only=True)["step"] == 1
    assert odin_train.main(["--config", str(_cfg(tmp_path)), "--out", str(part), "--data", str(data_dir),
                            "--export", str(tmp_path / "exported.pt")]) == 0
    wa = torch.load(straight / "odin.pt", weights_only=True)["state_dict"]
    wb = torch.load(tmp_path / "exported.pt", weights_only=True)["state_dict"]
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k
    # a different config cannot resume the run
    assert odin_train.main(["--config", str(_cfg(tmp_path, lr=0.5)), "--out", str(part), "--data", str(data_dir)]) == 2


def test_unknown_config_keys_are_errors(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump({"train": {"stepz": 3}}))
    assert odin_train.main(["--config", str(p), "--out", str(tmp_path / "o")]) == 2
