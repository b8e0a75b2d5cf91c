"""Training data for the denoiser: multi-scan sets with known poses that the project makes itself.

Two sources (:class:`DataRecipe`), never the evaluation scans:

* **synthetic scenes** (:func:`engine.synthetic.make_dataset`): rooms scanned by an RGB-D or terrestrial
  virtual scanner, objects seen by a structured-light scanner, outdoor sites; 3 to 10 scans per set, random
  overlap trees, half of the sets with scans in arbitrary frames;
* **crops of real scans without ground truth** (default ``../shared/data/pcl_pairwise_kinect_captures_noGT``):
  chains of overlapping spherical crops of one capture, each moved into its own random frame, so the true
  pose of every crop is known by construction. A folder with a ``gt_world_from_scan.json`` (an evaluation
  dataset) is refused.

Every scan is prepared exactly as the pipeline prepares it (:func:`engine.matching.resolution.choose_resolution`
over the set, :func:`engine.matching.preprocess.prepare_scan`), and the features of the chosen extractor are
computed once and stored (:func:`build_data` writes ``sets.npz``); the poses are the ground truth. The data
is a deterministic function of the recipe.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np

from engine.core.config import ClassicalMatcherConfig, ResolutionConfig, dataclass_from_dict
from engine.core.errors import ConfigError
from engine.core.geometry import make_transform, random_rotation, transform_points
from engine.core.scan import Scan
from engine.diffusion.features import FeatureExtractor, scan_features
from engine.matching.preprocess import prepare_scan
from engine.matching.resolution import choose_resolution

log = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class DataRecipe:
    """What the training sets are made of (stored with the weights)."""

    seed: int = 0
    synthetic_sets: int = 120
    synthetic_kinds: tuple[str, ...] = ("room", "object", "site")
    scans_per_set: tuple[int, int] = (3, 10)
    points_per_scan: int = 8000
    crop_sets: int = 60
    crop_folder: str = "../shared/data/pcl_pairwise_kinect_captures_noGT"
    crops_per_set: tuple[int, int] = (3, 8)
    #: crop radius as a fraction of the capture's extent
    crop_radius: tuple[float, float] = (0.2, 0.35)
    crop_points: int = 15000

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DataRecipe:
        return dataclass_from_dict(cls, data, "data recipe", tuples=True)


@dataclass
class PoseSet:
    """One training set: per-scan features, ground-truth poses, scene scale and voxel."""

    features: np.ndarray  # (N, F) float32
    poses: np.ndarray  # (N, 4, 4) world_from_scan
    scale: float
    voxel: float
    source: str


def _prepare(scans: list[Scan], extractor: FeatureExtractor, seed: int) -> tuple[np.ndarray, float, float]:
    res = choose_resolution([s.points for s in scans], ResolutionConfig(), seed)
    cfg = ClassicalMatcherConfig()
    working = [prepare_scan(s, res, cfg) for s in scans]
    scale = float(res.median_extent)
    return scan_features(extractor, working, scale, res.voxel), scale, float(res.voxel)


def synthetic_set(index: int, recipe: DataRecipe, extractor: FeatureExtractor) -> PoseSet | None:
    """Training set ``index`` from a synthetic scene (None if the scene came out degenerate)."""
    from engine.synthetic import make_dataset

    rng = np.random.default_rng([recipe.seed, 1, index])
    kind = recipe.synthetic_kinds[index % len(recipe.synthetic_kinds)]
    n = int(rng.integers(recipe.scans_per_set[0], recipe.scans_per_set[1] + 1))
    seed = int(rng.integers(2**31))
    sensor: Any = "terrestrial" if kind == "room" and index % 4 == 3 else None
    ds = make_dataset(kind=cast(Any, kind), n_scans=n, seed=seed, overlap="random",
                      points_per_scan=recipe.points_per_scan, random_frames=bool(index % 2), sensor=sensor)
    scans = [s for s in ds.scans if s.num_points >= 200]
    if len(scans) < 2:
        return None
    F, scale, voxel = _prepare(scans, extractor, seed)
    poses = np.stack([ds.gt_world_from_scan[s.name] for s in scans])
    return PoseSet(F, poses, scale, voxel, f"synthetic-{kind}")


def check_training_folder(folder: Path) -> None:
    """Refuse evaluation data (a folder with ground truth) as a source of crops."""
    if (folder / "gt_world_from_scan.json").exists():
        raise ConfigError(f"{folder} has ground truth: it is an evaluation dataset and must not be trained on")


def load_captures(folder: Path, max_points: int = 250_000) -> list[np.ndarray]:
    """The point arrays of the scans of ``folder`` (sorted by name; finite points only)."""
    from engine.io import read_folder

    check_training_folder(folder)
    res = read_folder(folder)
    out = []
    for s in sorted(res.scans, key=lambda s: s.name):
        p = s.points[np.isfinite(s.points).all(axis=1)]
        if len(p) > max_points:
            p = p[np.random.default_rng(0).choice(len(p), max_points, replace=False)]
        out.append(p)
    if not out:
        raise ConfigError(f"no scans in {folder}")
    return out


def crop_set(index: int, recipe: DataRecipe, captures: list[np.ndarray], extractor: FeatureExtractor) -> PoseSet | None:
    """Training set ``index``: a chain of overlapping crops of one capture in random frames."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng([recipe.seed, 2, index])
    cloud = captures[index % len(captures)]
    lo, hi = np.percentile(cloud, [2, 98], axis=0)
    extent = float(np.max(hi - lo))
    radius = extent * float(rng.uniform(*recipe.crop_radius))
    tree = cKDTree(cloud)
    n = int(rng.integers(recipe.crops_per_set[0], recipe.crops_per_set[1] + 1))
    centre = cloud[rng.integers(len(cloud))]
    scans, poses = [], []
    for i in range(n):
        idx = np.asarray(tree.query_ball_point(centre, radius), np.int64)
        if len(idx) >= 500:
            if len(idx) > recipe.crop_points:
                idx = rng.choice(idx, recipe.crop_points, replace=False)
            pts = cloud[np.sort(idx)]
            # the crop's own frame: a random rigid transform of the capture frame
            world_from_scan = make_transform(random_rotation(rng), rng.normal(0.0, extent, 3))
            local = transform_points(np.linalg.inv(world_from_scan), pts)
            scans.append(Scan(f"crop_{i:02d}", Path(f"crop_{i:02d}"), local))
            poses.append(world_from_scan)
        # the next centre: a step of 0.4-0.9 radius from a point of the current crop (overlapping crops)
        step = rng.normal(size=3)
        step *= radius * rng.uniform(0.4, 0.9) / np.linalg.norm(step)
        _, j = tree.query(centre + step)
        centre = cloud[int(j)]
    if len(scans) < 2:
        return None
    F, scale, voxel = _prepare(scans, extractor, int(rng.integers(2**31)))
    return PoseSet(F, np.stack(poses), scale, voxel, "crops")


def build_data(
    recipe: DataRecipe,
    extractor: FeatureExtractor,
    out: Path,
    progress: Callable[[int, int], None] | None = None,
) -> list[PoseSet]:
    """Make (or load, when ``out/sets.npz`` matches the recipe) all training sets."""
    path = out / "sets.npz"
    meta = json.loads(json.dumps({"recipe": recipe.to_dict(), "features": extractor.name, "feature_dim": extractor.dim}))
    if path.is_file():
        try:
            cached, stored = load_sets(path)
            if stored == meta:
                log.info("training data: %d sets from %s", len(cached), path)
                return cached
            log.info("training data in %s was made from another recipe: rebuilding", path)
        except (OSError, ValueError, KeyError) as exc:
            log.warning("cannot read %s (%s): rebuilding", path, exc)
    folder = Path(recipe.crop_folder)
    if not folder.is_absolute():
        folder = (REPO / folder).resolve()
    captures = load_captures(folder) if recipe.crop_sets > 0 else []
    total = recipe.synthetic_sets + recipe.crop_sets
    sets: list[PoseSet] = []
    for i in range(recipe.synthetic_sets):
        s = synthetic_set(i, recipe, extractor)
        if s is not None:
            sets.append(s)
        if progress is not None:
            progress(i + 1, total)
    for i in range(recipe.crop_sets):
        s = crop_set(i, recipe, captures, extractor)
        if s is not None:
            sets.append(s)
        if progress is not None:
            progress(recipe.synthetic_sets + i + 1, total)
    save_sets(path, sets, meta)
    return sets


def save_sets(path: Path, sets: list[PoseSet], meta: dict[str, Any]) -> None:
    """Write the sets to one ``.npz`` (atomic)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {"meta": np.asarray(json.dumps(meta))}
    for i, s in enumerate(sets):
        arrays[f"f{i}"] = s.features
        arrays[f"p{i}"] = s.poses
        arrays[f"s{i}"] = np.asarray([s.scale, s.voxel])
        arrays[f"n{i}"] = np.asarray(s.source)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)  # type: ignore[arg-type]
    tmp.replace(path)


def load_sets(path: Path) -> tuple[list[PoseSet], dict[str, Any]]:
    """Read :func:`save_sets` output: the sets and their metadata."""
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        n = sum(1 for k in z.files if k.startswith("f"))
        sets = [PoseSet(z[f"f{i}"], z[f"p{i}"], float(z[f"s{i}"][0]), float(z[f"s{i}"][1]), str(z[f"n{i}"]))
                for i in range(n)]
    return sets, meta
