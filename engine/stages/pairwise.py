"""Stage 1: pairwise registration of the candidate pairs.

Each pair is registered by the selected matcher in a worker process; results are cached per pair under the
results folder (keyed by both scans' contents and every relevant config value), so a re-run only
registers new or changed pairs. Pairs judged not overlapping are returned too, marked rejected with the
reason, so every candidate appears in ``graph.json``.
"""

from __future__ import annotations

import logging
import os
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from engine.core.config import PairwiseConfig, SpanningTreeConfig
from engine.core.distributed import resolve_scheduler
from engine.core.errors import ConfigError
from engine.core.executor import Executor, make_executor
from engine.core.progress import NullProgress, Progress
from engine.matching.cache import PairCache, config_key, load_working_scan
from engine.matching.preprocess import WorkingScan
from engine.matching.resolution import Resolution
from engine.matching.result import PairResult
from engine.stages.base import StageResult, timed

log = logging.getLogger(__name__)

NAME = "pairwise"


@dataclass
class PairwiseInputs:
    scans: dict[str, WorkingScan]
    pairs: list[tuple[str, str]]  # (source, target)
    resolution: Resolution
    fingerprints: dict[str, str]
    seed: int = 0
    cache_dir: Path | None = None
    #: the file holding each prepared scan, for worker processes (None: pass them in memory)
    scan_files: dict[str, Path] | None = None
    pair_description: str = ""
    #: a store with ``get(key)``/``put(key, result)`` (an engine.app.project.Project) used before the
    #: folder cache, so results land in the project file as they are computed
    store: Any | None = None
    #: register heading and translation only (the scans are levelled: engine.matching.level)
    levelled: bool = False


@dataclass
class PairwiseResult(StageResult):
    results: list[PairResult] = field(default_factory=list)
    from_cache: int = 0


# --------------------------------------------------------------------------- worker side
_WORKER: dict[str, Any] = {}


def _init_worker(
    scans: dict[str, WorkingScan] | None,
    scan_files: dict[str, str] | None,
    resolution: Resolution,
    config: PairwiseConfig,
    seed: int,
    levelled: bool = False,
) -> None:
    from engine.core.o3dutil import open3d

    o3d = open3d()

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    _WORKER.clear()
    _WORKER.update(
        scans=scans, files=scan_files, resolution=resolution, config=config, seed=seed, lru=OrderedDict(),
        levelled=levelled,
    )


def _release_worker() -> None:
    """Free what a long-lived (Dask) worker holds after a run: the working copies it loaded."""
    _WORKER.clear()


def _dask_executor(address: str, inputs: PairwiseInputs, config: PairwiseConfig) -> Executor:
    """The pairs on a Dask cluster (engine.core.distributed): the workers read the working copies' files
    (absolute paths; shared storage), or get the copies from this process when they cannot read them, with
    ``ship_scans``, or when the copies have no files."""
    from engine.core.distributed import DaskExecutor, Shipped

    files = None
    if inputs.scan_files is not None:
        files = {n: str(Path(inputs.scan_files[n]).resolve()) for n in inputs.scans}
    return DaskExecutor(
        address, _init_worker, (None, files, inputs.resolution, config, inputs.seed, inputs.levelled),
        files=files, objects=inputs.scans, needs=lambda pair: pair,  # a pair's task reads its two scans
        ship_initargs=(Shipped(), None, inputs.resolution, config, inputs.seed, inputs.levelled),
        ship=config.ship_scans,
        finalizer=_release_worker,
    )


def _get_scan(name: str) -> WorkingScan:
    if _WORKER["scans"] is not None:
        return _WORKER["scans"][name]
    lru: OrderedDict[str, WorkingScan] = _WORKER["lru"]
    ws = lru.get(name)
    if ws is None:
        ws = load_working_scan(_WORKER["files"][name])
        lru[name] = ws
        while len(lru) > 48:
            lru.popitem(last=False)
    else:
        lru.move_to_end(name)
    return ws


def _pair_seed(seed: int, source: str, target: str) -> int:
    import zlib

    return (seed * 1_000_003 + zlib.crc32(f"{source}\0{target}".encode())) % (2**31)


def _register_task(pair: tuple[str, str]) -> PairResult:
    source, target = pair
    cfg: PairwiseConfig = _WORKER["config"]
    src, tgt = _get_scan(source), _get_scan(target)
    seed = _pair_seed(_WORKER["seed"], source, target)
    if cfg.matcher == "classical":
        from engine.matching.classical import register_pair

        return register_pair(src, tgt, _WORKER["resolution"], cfg.classical, cfg.verification, seed,
                             levelled=bool(_WORKER.get("levelled", False)))
    from engine.matching.odin_matcher import register_pair as odin_register

    return odin_register(src, tgt, _WORKER["resolution"], cfg, seed, levelled=bool(_WORKER.get("levelled", False)))


# --------------------------------------------------------------------------- free-space decision
def _overlap_only_choice(r: PairResult) -> tuple[np.ndarray, dict[str, Any], bool, str]:
    """The result as it would be without the free-space check: transform, metrics, accepted, reason."""
    for alt in r.alternatives:
        if alt.get("selection") == "overlap":
            return np.asarray(alt["target_from_source"]), alt, bool(alt["accepted"]), str(alt["reason"])
    acc = r.metrics.get("accepted_without_free_space", r.accepted)
    return r.target_from_source, r.metrics, bool(acc), str(r.metrics.get("reason_without_free_space", r.reason))


def decide_free_space(results: list[PairResult], config: PairwiseConfig, voxel: float,
                      scans: Mapping[str, WorkingScan] | None = None) -> tuple[bool, str]:
    """Whether the free-space check fits this data set.

    The check assumes each scan's sensor origin (the file's scanner position, a ``sensor_origins`` override,
    else the frame origin) is where it was seen from. That holds for laser stations and RGB-D data and fails
    for scans stored in some other frame without their sensor position (e.g. object scans whose origin is
    inside the object), where it would reject true edges. When every scan's measurement grid fits its origin
    (``WorkingScan.origin_verified``: laser setups read with their grid) that is settled. Otherwise evidence
    that does not depend on the check decides: the edges accepted without it that have large overlap and
    close a consistent triangle are almost surely true; if their median violation is low, the model fits.
    (On a 30-setup synthetic survey registered in 6 DoF, that evidence was polluted: 106 of 234 accepted
    edges were wrong and many closed triangles among themselves, so the check went off, though the scanner
    positions were right and the check would have rejected every wrong edge.)
    """
    from engine.stages.spanning_tree import TreeEdge, triangle_consistency

    mode = config.verification.free_space
    if mode != "auto":
        return mode == "on", f"{mode} (config)"
    involved = sorted({n for r in results for n in (r.source, r.target)})
    if scans is not None and involved and all(n in scans and scans[n].origin_verified for n in involved):
        return True, (f"on (the measurement grids of all {len(involved)} scans fit their sensor origins: "
                      "scanner positions)")
    edges, viol = [], {}
    for r in results:
        T, m, acc, _ = _overlap_only_choice(r)
        if acc and float(m.get("overlap", 0.0)) >= 0.3:
            edges.append(TreeEdge(r.source, r.target, T, 1.0))
            viol[(r.source, r.target)] = m.get("free_space_violation")
    cyc = triangle_consistency(edges, 5.0, 3.0 * voxel)
    vals = [float(v) for k, (c, _) in cyc.items() if c > 0 and (v := viol.get(k)) is not None]
    if not any(v is not None for v in viol.values()) and not vals:
        return False, "off (no scan is a range image from its origin)"
    if len(vals) < 3:
        return True, f"on (only {len(vals)} cycle-consistent edges to test it; scans look like range images)"
    med = float(np.median(vals))
    limit = 0.5 * config.verification.max_free_space_violation
    if med <= limit:
        return True, f"on (median violation {med:.3f} of {len(vals)} cycle-consistent edges <= {limit:.3f})"
    return False, (
        f"off (median violation {med:.3f} of {len(vals)} cycle-consistent edges > {limit:.3f}: "
        "the scans' origins are not where they were seen from; a PTX or E57 header's scanner position, or "
        "config sensor_origins, gives the sensor positions)"
    )


def without_free_space(
    r: PairResult, scans: dict[str, WorkingScan], resolution: Resolution, config: PairwiseConfig, seed: int
) -> PairResult:
    """The pair result re-decided without the free-space check (transform and correspondences too)."""
    from engine.matching.classical import edge_correspondences

    T, m, acc, reason = _overlap_only_choice(r)
    out = PairResult(
        r.source, r.target, r.method, T, acc, reason, r.source_points, r.target_points,
        {**r.metrics, **{k: v for k, v in m.items() if k not in ("target_from_source", "selection")}},
        r.alternatives, r.seconds,
    )
    if T is not r.target_from_source and r.source in scans and r.target in scans:
        fv = resolution.fine_voxel
        out.source_points, out.target_points = edge_correspondences(
            scans[r.source], scans[r.target], T, 2.0 * fv, config.classical.max_correspondences, seed
        )
        out.metrics["inlier_count"] = len(out.source_points)
    out.metrics["free_space_check"] = False
    return out


def reconnect_without_free_space(
    results: list[PairResult], scans: dict[str, WorkingScan], resolution: Resolution, config: PairwiseConfig,
    seed: int,
) -> list[PairResult]:
    """Join the groups of scans that the accepted pairs leave unconnected, each by its strongest pair (largest
    overlap) that would be accepted without the free-space check, greedily as a maximum spanning forest over
    the groups. The free-space model is the scans' origins as the points' viewpoints; on fused RGB-D fragments
    (each seen from many camera poses) it can refuse true pairs, and a scan left out is lost to the user. Such
    pairs come back re-decided without the check and marked ``free_space_waived``; the join check then treats
    the join like any other (checked by independent pairs, flagged when unsupported)."""
    from scipy.cluster.hierarchy import DisjointSet

    groups = DisjointSet(sorted({n for r in results for n in (r.source, r.target)}))
    for r in results:
        if r.accepted:
            groups.merge(r.source, r.target)
    waivable = []
    for k, r in enumerate(results):
        if r.accepted or groups.connected(r.source, r.target):
            continue
        _, m, acc, _ = _overlap_only_choice(r)
        if acc:
            waivable.append((-float(m.get("overlap", 0.0)), r.source, r.target, k))
    out = list(results)
    for _, s, t, k in sorted(waivable):
        if not groups.merge(s, t):  # already joined by a stronger pair
            continue
        r = results[k]
        viol = r.metrics.get("free_space_violation")
        w = without_free_space(r, scans, resolution, config, _pair_seed(seed, s, t))
        w.metrics["free_space_check"] = True
        w.metrics["free_space_waived"] = True
        w.reason = ("accepted to join groups of scans that no other pair joins; the free-space check refused it"
                    + (f" (violation {float(viol):.3f})" if viol is not None else ""))
        out[k] = w
        log.warning("%s -> %s: %s", s, t, w.reason)
    return out


# --------------------------------------------------------------------------- candidates
def _register_batch(
    pairs: list[tuple[str, str]], inputs: PairwiseInputs, config: PairwiseConfig, cache: Any,
    out: dict[tuple[str, str], PairResult], stats: dict[str, int], progress: Progress,
) -> None:
    """Register ``pairs`` (cached ones are read back) into ``out``."""
    todo = []
    for p in pairs:
        hit = cache.get(pair_key(inputs, config, *p))
        if hit is not None:
            out[p] = hit
            stats["from_cache"] += 1
            progress.advance()
        else:
            todo.append(p)
    if not todo:
        return
    if inputs.scan_files is not None:
        files = {n: str(inputs.scan_files[n]) for n in inputs.scans}
        initargs: tuple = (None, files, inputs.resolution, config, inputs.seed, inputs.levelled)
    else:
        initargs = (inputs.scans, None, inputs.resolution, config, inputs.seed, inputs.levelled)
    # always worker processes (single-threaded native code): results are bit-identical whatever the number
    # of workers or the order in which pairs finish
    workers = min(config.workers or (os.cpu_count() or 1), len(todo))
    address, source = resolve_scheduler(config.scheduler)
    if address is not None:
        log.info("pairwise: %d pairs on the Dask scheduler %s (%s)", len(todo), address, source)
        executor: Executor = _dask_executor(address, inputs, config)
    else:
        executor = make_executor(workers, _init_worker, initargs, in_process=False)
    for p, res in executor.map_unordered(_register_task, todo, progress):
        out[p] = res
        cache.put(pair_key(inputs, config, *p), res)  # kept even if the run is cancelled later
        stats["accepted"] += res.accepted
        progress.advance()
        progress.message(f"{stats['accepted']} accepted")


def spatial_candidates(
    inputs: PairwiseInputs, results: list[PairResult], tried: set[tuple[str, str]]
) -> list[tuple[str, str]]:
    """Untried pairs whose scans the provisional poses (a spanning tree over the accepted edges) put so
    close that their working copies' bounding spheres overlap."""
    from engine.core.errors import DisconnectedGraphError
    from engine.stages.spanning_tree import TreeEdge, TreeInputs
    from engine.stages.spanning_tree import run as tree_run

    names = list(inputs.scans)
    acc = [r for r in results if r.accepted]
    if not acc:
        return []
    # provisional poses per connected group (groups are placed independently)
    adj: dict[str, set[str]] = {n: set() for n in names}
    for r in acc:
        adj[r.source].add(r.target)
        adj[r.target].add(r.source)
    seen: set[str] = set()
    poses: dict[str, tuple[int, np.ndarray]] = {}
    for g, n0 in enumerate(names):
        if n0 in seen:
            continue
        comp, stack = [], [n0]
        seen.add(n0)
        while stack:
            x = stack.pop()
            comp.append(x)
            for y in sorted(adj[x] - seen):
                seen.add(y)
                stack.append(y)
        edges = [TreeEdge(r.source, r.target, r.target_from_source, float(r.metrics.get("score", 0.1)) + 1e-6)
                 for r in acc if r.source in comp]
        try:
            res = tree_run(TreeInputs(comp, edges, n0), SpanningTreeConfig())
        except DisconnectedGraphError:  # pragma: no cover - comp is connected by construction
            continue
        for n in comp:
            poses[n] = (g, res.poses[n])
    centre, radius = {}, {}
    for n, ws in inputs.scans.items():
        c = ws.coarse.mean(axis=0)
        centre[n] = poses[n][1][:3, :3] @ c + poses[n][1][:3, 3]
        radius[n] = float(np.percentile(np.linalg.norm(ws.coarse - c, axis=1), 90))
    tried_u = {tuple(sorted(p)) for p in tried}
    order = {n: i for i, n in enumerate(names)}
    new = []
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            if tuple(sorted((a, b))) in tried_u or poses[a][0] != poses[b][0]:
                continue
            if np.linalg.norm(centre[a] - centre[b]) < 0.8 * (radius[a] + radius[b]):
                s, t = (b, a) if order[a] < order[b] else (a, b)
                new.append((s, t))
    return new


# --------------------------------------------------------------------------- stage
def pair_key(inputs: PairwiseInputs, config: PairwiseConfig, source: str, target: str) -> str:
    if config.matcher == "classical":
        matcher_cfg = config.classical.model_dump()
    else:  # retrained weights invalidate the cached results
        from engine.odin.weights import weights_digest

        matcher_cfg = {**config.odin.model_dump(), "weights_digest": weights_digest(config.odin.weights)}
    # the working copies are seen from their sensors, and levelled pairs are registered in 4 DoF (keys of
    # scans seen from their frame origins, registered in 6 DoF, are those from before either existed)
    extra: dict[str, Any] = {}
    origins = [_origin(inputs, source), _origin(inputs, target)]
    if any(o is not None for o in origins):
        extra["sensor_origins"] = origins
    if inputs.levelled:
        extra["levelled"] = True
    return config_key(
        source=inputs.fingerprints[source],
        target=inputs.fingerprints[target],
        matcher=config.matcher,
        matcher_config=matcher_cfg,
        verification=config.verification.model_dump(),
        resolution=inputs.resolution.to_dict(),
        seed=inputs.seed,
        **extra,
    )


def _origin(inputs: PairwiseInputs, name: str) -> list[float] | None:
    ws = inputs.scans.get(name)
    o = None if ws is None else getattr(ws, "sensor_origin", None)
    return None if o is None or not np.any(o) else np.asarray(o, dtype=np.float64).tolist()


class _StoreThenCache:
    """The store's pair results (a project's), then the results folder's cache: a pair found only in the
    cache is copied into the store, and a new result goes into both (a run with a project reuses the pairs
    of a run without one, and the other way round)."""

    def __init__(self, store: Any, cache: PairCache) -> None:
        self.store, self.cache = store, cache

    def get(self, key: str) -> PairResult | None:
        hit = self.store.get(key)
        if hit is None:
            hit = self.cache.get(key)
            if hit is not None:
                self.store.put(key, hit)
        return hit

    def put(self, key: str, result: PairResult) -> None:
        self.store.put(key, result)
        self.cache.put(key, result)


def run(inputs: PairwiseInputs, config: PairwiseConfig, progress: Progress | None = None) -> PairwiseResult:
    """Register every candidate pair (cached ones are read back)."""
    progress = progress or NullProgress()
    if config.matcher == "odin":
        try:
            import engine.matching.odin_matcher  # noqa: F401
        except ImportError as exc:
            raise ConfigError(f"matcher 'odin' is not available: {exc}") from None
    cache: Any = PairCache(inputs.cache_dir if config.cache else None)
    if inputs.store is not None:
        cache = _StoreThenCache(inputs.store, cache)
    out: dict[tuple[str, str], PairResult] = {}
    pairs = list(inputs.pairs)
    stats = {"from_cache": 0, "accepted": 0}
    with timed() as t:
        progress.start(NAME, len(pairs))
        _register_batch(pairs, inputs, config, cache, out, stats, progress)
        # spatial candidates: pairs that the provisional poses put next to each other
        for rnd in range(config.candidates.spatial_rounds if config.candidates.strategy != "all" else 0):
            if inputs.pair_description.startswith("all"):
                break
            new = spatial_candidates(inputs, [out[p] for p in pairs], set(pairs))
            if not new:
                break
            log.info("spatial candidates, round %d: %d new pairs", rnd + 1, len(new))
            progress.start(NAME, len(new))
            pairs += new
            _register_batch(new, inputs, config, cache, out, stats, progress)
        progress.finish()
        from_cache = stats["from_cache"]
        results = [out[p] for p in pairs]
        use_fs, fs_reason = decide_free_space(results, config, inputs.resolution.voxel, inputs.scans)
        log.info("free-space check: %s", fs_reason)
        if not use_fs:
            results = [
                without_free_space(r, inputs.scans, inputs.resolution, config, _pair_seed(inputs.seed, *p))
                for r, p in zip(results, pairs, strict=True)
            ]
        else:
            for r in results:
                r.metrics["free_space_check"] = True
            if config.reconnect_without_free_space:
                results = reconnect_without_free_space(results, inputs.scans, inputs.resolution, config, inputs.seed)
    res = PairwiseResult(stage=NAME, seconds=t["seconds"], results=results, from_cache=from_cache)
    times = [r.seconds for r in results if r.seconds]
    res.summary = {
        "candidate_pairs": len(results),
        "candidates": inputs.pair_description
        + (f" + {len(pairs) - len(inputs.pairs)} spatial" if len(pairs) > len(inputs.pairs) else ""),
        "accepted": sum(r.accepted for r in results),
        "rejected": sum(not r.accepted for r in results),
        "from_cache": from_cache,
        "mean_seconds_per_pair": float(sum(times) / len(times)) if times else 0.0,
        "matcher": config.matcher,
        "free_space_check": fs_reason,
        "free_space_waived": sum(bool(r.metrics.get("free_space_waived")) for r in results),
    }
    log.info(
        "pairwise: %d pairs (%d from cache), %d accepted (%.1f s)",
        len(results), from_cache, res.summary["accepted"], res.seconds,
    )
    return res
