"""Fixtures shared by several test modules."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import SAMPLE

from engine.synthetic import make_dataset, save_dataset


@pytest.fixture(scope="module")
def scan_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four synthetic room scans in a folder, placed at random with large overlaps: every pair registers, so
    edges can be disabled without splitting the graph."""
    d = tmp_path_factory.mktemp("scans") / "scans"
    ds = make_dataset(kind="room", n_scans=4, seed=3, points_per_scan=5000, overlap="random", overlap_range=(0.5, 0.9))
    save_dataset(ds, d)
    return d


@pytest.fixture(scope="session")
def sample_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shipped sample; a small synthetic room when a checkout lacks it."""
    if any(SAMPLE.glob("*.pcd")):
        return SAMPLE
    folder = tmp_path_factory.mktemp("synthetic")
    save_dataset(make_dataset(kind="room", n_scans=4, seed=3, points_per_scan=8000), folder)
    return folder


@pytest.fixture(scope="session")
def fragment_room(tmp_path_factory: pytest.TempPathFactory):
    """Six RGB-D fragments of a synthetic room (noise, outliers, random frames), written and read back as a
    user would: ``(folder, dataset)``."""
    d = tmp_path_factory.mktemp("room") / "scans"
    ds = make_dataset(kind="room", n_scans=6, seed=21, points_per_scan=8000, overlap="random",
                      overlap_range=(0.4, 0.8), outlier_fraction=0.01, random_frames=True)
    save_dataset(ds, d)
    return d, ds
