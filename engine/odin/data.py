"""Training data that the project makes itself, and the training samples drawn from it.

Two sources (:class:`DataRecipe`):

(a) **Synthetic scenes** from :mod:`engine.synthetic`: rooms scanned by the RGB-D fragment sensor
    (3DMatch-like), objects scanned like on a turntable, outdoor sites scanned by a terrestrial laser
    scanner, all with the simulated sensor noise, missing returns at grazing angles and depth edges, and a
    small fraction of outliers. Every pair of scans of a scene whose ground-truth overlap lies in
    ``[min_overlap, max_overlap]`` is a training pair.
(b) **Self-supervised crops of real scans without ground truth**: two overlapping crops of one capture
    of ``pcl_pairwise_kinect_captures_noGT`` (cut by two parallel planes at random, so that they share a
    band of the capture), each independently subsampled and noised; the relative pose is the identity
    before the random rigid motions applied at training time, so it is known exactly.

Each scan is prepared like the pipeline does it (:func:`engine.matching.resolution.choose_resolution` per scene,
:func:`engine.matching.preprocess.prepare_scan`: fine and dense clouds, FPFH with sensor-oriented normals) and
stored once under ``<data>/scans/``; pairs and their poses are listed in ``<data>/pairs.json``.

The evaluation scans (the 3DMatch scene and the Stanford bunny) are never read: :func:`check_allowed`
refuses any path that names them.

At training time a pair gets independent random rigid motions of both clouds (full rotations; FPFH is
invariant to them) and, half the time, a perturbed (sometimes wrong) pose whose overlap serves as the
prior of an overlap-reintegration iteration.
"""

from __future__ import annotations

import json
import logging
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from scipy.spatial import cKDTree

from engine.core.config import ClassicalMatcherConfig, ResolutionConfig, dataclass_from_dict
from engine.core.errors import ConfigError
from engine.core.geometry import invert, make_transform, so3_exp, transform_points
from engine.odin.config import LossConfig, ModelConfig
from engine.odin.losses import patch_overlap_matrix
from engine.odin.model import PreparedPair, network_transform, prepare_pair

if TYPE_CHECKING:
    from engine.synthetic import DatasetKind

log = logging.getLogger(__name__)

#: path fragments of the evaluation data, never used for training
FORBIDDEN = ("3dmatch", "stanford_bunny", "bunny")


def check_allowed(path: str | Path) -> Path:
    """Refuse evaluation data as a training source."""
    p = Path(path)
    low = str(p.resolve()).lower()
    if any(f in low for f in FORBIDDEN):
        raise ConfigError(f"{p} is evaluation data and must not be used for training")
    return p


def default_kinect_dir() -> Path:
    return Path(__file__).resolve().parents[3] / "shared" / "data" / "pcl_pairwise_kinect_captures_noGT"


@dataclass
class DataRecipe:
    """What the training data is made of (all counts; every scene is a deterministic function of ``seed``)."""

    rooms: int = 40
    room_scans: int = 8
    objects: int = 8
    object_scans: int = 8
    sites: int = 6
    site_scans: int = 6
    points_per_scan: int = 20000
    noise: float = 1.0
    outlier_fraction: float = 0.01
    kinect_dir: str | None = None  # None: ../shared/data/pcl_pairwise_kinect_captures_noGT
    kinect_pairs_per_capture: int = 30
    min_overlap: float = 0.1
    max_overlap: float = 0.8
    validation_rooms: int = 2
    seed: int = 1000

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DataRecipe:
        return dataclass_from_dict(cls, d, "data recipe")


@dataclass
class StoredScan:
    fine: np.ndarray
    dense: np.ndarray
    fpfh: np.ndarray
    unit: float


def _save_scan(folder: Path, sid: str, fine: np.ndarray, dense: np.ndarray, fpfh: np.ndarray, unit: float) -> None:
    np.savez(folder / f"{sid}.npz", fine=fine.astype(np.float32), dense=dense.astype(np.float32),
             fpfh=fpfh.astype(np.float16), unit=np.float64(unit))


def load_scan(path: str | Path) -> StoredScan:
    with np.load(path) as z:
        return StoredScan(z["fine"].astype(np.float64), z["dense"].astype(np.float64),
                          z["fpfh"].astype(np.float32), float(z["unit"]))


def pair_overlap(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, radius: float) -> float:
    """Mean of both directions' fraction of points with a neighbour within ``radius`` under ``T``."""
    d1, _ = cKDTree(tgt).query(transform_points(T, src), distance_upper_bound=radius)
    d2, _ = cKDTree(src).query(transform_points(invert(T), tgt), distance_upper_bound=radius)
    return 0.5 * (float((d1 < radius).mean()) + float((d2 < radius).mean()))


def _synthetic(
    folder: Path, kind: str, n_scans: int, seed: int, recipe: DataRecipe, split: str, tag: str
) -> list[dict[str, Any]]:
    from engine.matching.preprocess import prepare_scan
    from engine.matching.resolution import choose_resolution
    from engine.synthetic import make_dataset

    ds = make_dataset(
        cast("DatasetKind", kind), n_scans=n_scans, seed=seed, overlap="random", points_per_scan=recipe.points_per_scan,
        noise=recipe.noise, outlier_fraction=recipe.outlier_fraction,
    )
    res = choose_resolution([s.points for s in ds.scans], ResolutionConfig(), seed)
    ws = [prepare_scan(s, res, ClassicalMatcherConfig()) for s in ds.scans]
    ids = []
    for s, w in zip(ds.scans, ws, strict=True):
        sid = f"{tag}_{Path(s.name).stem}"
        _save_scan(folder, sid, w.fine, w.coarse, w.features, res.voxel)
        ids.append(sid)
    pairs = []
    for a in range(len(ws)):
        for b in range(a + 1, len(ws)):
            T = ds.gt_target_from_source(ds.names[a], ds.names[b])
            ov = pair_overlap(ws[a].coarse, ws[b].coarse, T, res.voxel)
            if recipe.min_overlap <= ov <= recipe.max_overlap:
                pairs.append({"source": ids[a], "target": ids[b], "target_from_source": T.tolist(),
                              "overlap": ov, "kind": kind, "split": split})
    return pairs


def _kinect(folder: Path, path: Path, n_pairs: int, seed: int, recipe: DataRecipe, tag: str) -> list[dict[str, Any]]:
    from engine.core.scan import Scan
    from engine.io import read_scan_file
    from engine.matching.preprocess import prepare_scan
    from engine.matching.resolution import choose_resolution

    check_allowed(path)
    scan = read_scan_file(path)[0]
    pts = scan.points[np.all(np.isfinite(scan.points), axis=1)]
    rng = np.random.default_rng(seed)
    pairs = []
    for k in range(n_pairs):
        th = rng.uniform(0, 2 * np.pi)
        n = np.array([np.cos(th), np.sin(th), 0.3 * rng.standard_normal()])
        n /= np.linalg.norm(n)
        s = pts @ n
        a = rng.uniform(0.45, 0.85)
        ov = rng.uniform(recipe.min_overlap, recipe.max_overlap)
        b = a * (1.0 - ov)
        qa, qb = np.quantile(s, [a, b])
        crops = []
        for sel in (s <= qa, s >= qb):
            idx = np.nonzero(sel)[0]
            idx = idx[rng.random(len(idx)) < 0.85]
            crops.append(pts[idx])
        res = choose_resolution(crops, ResolutionConfig(), seed + k)
        ws = []
        for j, c in enumerate(crops):
            c = c + rng.normal(0.0, 0.2 * res.fine_voxel, c.shape)
            ws.append(prepare_scan(Scan(f"{tag}_{k}_{j}", path, c), res, ClassicalMatcherConfig()))
        ids = [f"{tag}_{k:03d}_{j}" for j in range(2)]
        for sid, w in zip(ids, ws, strict=True):
            _save_scan(folder, sid, w.fine, w.coarse, w.features, res.voxel)
        T = np.eye(4)
        o = pair_overlap(ws[0].coarse, ws[1].coarse, T, res.voxel)
        if recipe.min_overlap <= o <= recipe.max_overlap:
            pairs.append({"source": ids[0], "target": ids[1], "target_from_source": T.tolist(), "overlap": o,
                          "kind": "kinect-crop", "split": "train"})
    return pairs


def build_data(folder: str | Path, recipe: DataRecipe, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Generate the training data under ``folder`` (``scans/``, ``pairs.json``, ``manifest.json``).

    Idempotent: a folder whose manifest holds the same recipe is left as it is.
    """
    folder = Path(folder)
    man_path = folder / "manifest.json"
    if man_path.is_file():
        man = json.loads(man_path.read_text())
        if man.get("recipe") == asdict(recipe):
            return man
    scans = folder / "scans"
    scans.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    pairs: list[dict[str, Any]] = []
    jobs: list[tuple[str, int, int, str, str]] = []
    s = recipe.seed
    jobs += [("room", recipe.room_scans, s + i, "train", f"room{i:03d}") for i in range(recipe.rooms)]
    jobs += [("object", recipe.object_scans, s + 500 + i, "train", f"object{i:03d}") for i in range(recipe.objects)]
    jobs += [("site", recipe.site_scans, s + 700 + i, "train", f"site{i:03d}") for i in range(recipe.sites)]
    jobs += [("room", recipe.room_scans, s + 900 + i, "val", f"valroom{i:03d}") for i in range(recipe.validation_rooms)]
    for kind, n, seed, split, tag in jobs:
        got = _synthetic(scans, kind, n, seed, recipe, split, tag)
        pairs += got
        if progress:
            progress(f"{tag}: {len(got)} pairs")
    kdir = Path(recipe.kinect_dir) if recipe.kinect_dir else default_kinect_dir()
    if recipe.kinect_pairs_per_capture > 0:
        check_allowed(kdir)
        files = sorted(kdir.glob("*.pcd"))
        if not files:
            log.warning("no captures in %s: no self-supervised crop pairs", kdir)
        for i, f in enumerate(files):
            got = _kinect(scans, f, recipe.kinect_pairs_per_capture, s + 2000 + 100 * i, recipe, f"kinect{i}")
            pairs += got
            if progress:
                progress(f"{f.name}: {len(got)} crop pairs")
    kinds: dict[str, int] = {}
    for p in pairs:
        kinds[f"{p['split']}/{p['kind']}"] = kinds.get(f"{p['split']}/{p['kind']}", 0) + 1
    (folder / "pairs.json").write_text(json.dumps(pairs))
    man = {"recipe": asdict(recipe), "pairs": len(pairs), "by_kind": kinds,
           "seconds": time.perf_counter() - t0}
    man_path.write_text(json.dumps(man, indent=1))
    return man


# ------------------------------------------------------------------------------------------ samples
def random_rigid(rng: np.random.Generator, translation: float) -> np.ndarray:
    """A uniformly random rotation with a random translation of up to ``translation`` per axis."""
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    x, y, z, w = q
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    return make_transform(R, rng.uniform(-translation, translation, 3))


def perturb(T: np.ndarray, rng: np.random.Generator, rot_deg: float, trans: float) -> np.ndarray:
    """``T`` followed by a random small motion (Gaussian rotation vector and translation)."""
    w = np.radians(rot_deg) * rng.standard_normal(3)
    return make_transform(so3_exp(w), trans * rng.standard_normal(3)) @ T


@dataclass
class Sample:
    """One training sample, ready for :meth:`engine.odin.model.OdinNet.training_losses`."""

    pair: PreparedPair
    overlaps: np.ndarray
    T_net: np.ndarray
    prior_pose: np.ndarray | None
    kind: str


class TrainingPairs:
    """Pairs of a data folder; ``sample(step)`` is a deterministic function of ``(seed, step)``."""

    def __init__(self, folder: str | Path, model: ModelConfig, loss: LossConfig, split: str = "train",
                 seed: int = 0, prior_probability: float = 0.5, cache: int = 64):
        self.folder = Path(folder)
        allp = json.loads((self.folder / "pairs.json").read_text())
        self.pairs = [p for p in allp if p["split"] == split]
        if not self.pairs:
            raise ConfigError(f"no {split} pairs in {self.folder}")
        self.model, self.loss, self.seed = model, loss, seed
        self.prior_probability = prior_probability
        self._lru: OrderedDict[str, StoredScan] = OrderedDict()
        self._cache = cache

    def __len__(self) -> int:
        return len(self.pairs)

    def _scan(self, sid: str) -> StoredScan:
        s = self._lru.get(sid)
        if s is None:
            s = load_scan(self.folder / "scans" / f"{sid}.npz")
            self._lru[sid] = s
            while len(self._lru) > self._cache:
                self._lru.popitem(last=False)
        else:
            self._lru.move_to_end(sid)
        return s

    def raw(self, index: int) -> tuple[StoredScan, StoredScan, np.ndarray, dict[str, Any]]:
        p = self.pairs[index]
        return self._scan(p["source"]), self._scan(p["target"]), np.asarray(p["target_from_source"]), p

    def sample(self, step: int, index: int | None = None, augment: bool = True) -> Sample:
        rng = np.random.default_rng([self.seed, step])
        i = int(rng.integers(len(self.pairs))) if index is None else index
        a, b, T, meta = self.raw(i)
        unit = a.unit
        if augment:
            Ma = random_rigid(rng, 20.0 * unit)
            Mb = random_rigid(rng, 20.0 * unit)
        else:
            Ma = Mb = np.eye(4)
        af, ad = transform_points(Ma, a.fine), transform_points(Ma, a.dense)
        bf, bd = transform_points(Mb, b.fine), transform_points(Mb, b.dense)
        T2 = Mb @ T @ invert(Ma)
        pair = prepare_pair(af, ad, a.fpfh, bf, bd, b.fpfh, unit, self.model)
        Tn = network_transform(T2, pair.source, pair.target)
        ov = patch_overlap_matrix(
            pair.source.dense, pair.target.dense, pair.source.point_to_node, pair.target.point_to_node,
            len(pair.source.superpoints), len(pair.target.superpoints), Tn, self.loss.positive_radius,
        )
        prior = None
        if augment and rng.random() < self.prior_probability:
            if rng.random() < 0.75:
                prior = perturb(Tn, rng, rot_deg=4.0, trans=1.0)
            else:
                prior = random_rigid(rng, 10.0) @ Tn  # a wrong first estimate
        return Sample(pair, ov, Tn, prior, meta["kind"])
