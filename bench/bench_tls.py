"""A terrestrial laser survey at real size, from the scanner's files to the exports, with the Open3D multiway
recipe side by side.

The survey is synthetic (there is no real TLS data with ground truth here): a construction-site scene from
``engine.synthetic``, ``--setups`` levelled setups on a serpentine walk ``--spacing`` metres apart, each a
360° scan by the virtual terrestrial scanner at the angular step that gives about ``--points`` returns
(range-dependent density: the step is angular), 3 mm + 0.1 mm/m range noise, 0.2 % mixed pixels and flying
points, a random heading. Every setup is written twice, as PTX (points in the scanner's frame, the header's
pose the identity: an unregistered export) and as structured E57, with the truth beside them.

Steps, each with its wall time and the peak resident memory of this process and its workers:

1. ``read PTX``: the PTX folder read as ``wednesday align`` reads it (one scan at a time, released after
   its description and resolution survey);
2. ``read E57``: the E57 folder, the same way (timing only; the alignment uses the PTX scans);
3. ``prepare``: the working copies (each scan read again, downsampled, normals, features);
4. ``align``: every stage (``levelled: auto``: the data say levelled, so 4 DoF);
5. ``export``: the merged cloud as PLY and LAZ, and every setup as E57 (its own frame and pose), at full
   resolution;
6. ``Open3D``: the Open3D multiway recipe at its documented settings (FPFH + RANSAC + ICP on every pair,
   pose graph with line process; ``bench.baselines.open3d_full_recipe``) on the same downsampled scans
   (the working copies' fine clouds, at the same voxel).

Accuracy of both against the synthetic truth over all pairs of setups: rotation and translation error and
the frame-independent point error (the RMS displacement of a setup's points under the estimated against the
true relative pose), with the Open3D / Wednesday ratios.

    python bench/bench_tls.py [--setups 30] [--points 10000000] [--spacing 12] [--keep DIR]

Results: bench/results/tls.md and .json. The full size (30 setups of 10 M points) writes about 20 GB.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import log, results_path, setup_logging, table, write_results  # noqa: E402
from engine.core.geometry import invert, pose_errors, transform_points  # noqa: E402


class PeakMemory:
    """The peak resident memory (bytes) of this process and its children, sampled every 0.1 s."""

    def __init__(self) -> None:
        import psutil

        self.proc = psutil.Process()
        self.peak = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _rss(self) -> int:
        total = self.proc.memory_info().rss
        for c in self.proc.children(recursive=True):
            try:
                total += c.memory_info().rss
            except Exception:  # noqa: BLE001 - a child that just ended
                pass
        return int(total)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, self._rss())
            time.sleep(0.1)

    def __enter__(self) -> PeakMemory:
        self.peak = self._rss()
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self._stop.set()
        self._thread.join()


@contextmanager
def step(rows: list[dict], name: str, **extra: Any):  # type: ignore[no-untyped-def]
    t0 = time.perf_counter()
    with PeakMemory() as mem:
        yield
    rows.append({"step": name, "seconds": time.perf_counter() - t0, "peak_gb": mem.peak / 2**30, **extra})
    log.info("%s: %.1f s, peak %.2f GB", name, rows[-1]["seconds"], rows[-1]["peak_gb"])


def _positions(n: int, spacing: float, rng: np.random.Generator) -> list[np.ndarray]:
    cols = max(1, int(math.ceil(math.sqrt(n))))
    out = []
    for k in range(n):
        r, c = divmod(k, cols)
        c = c if r % 2 == 0 else cols - 1 - c  # serpentine
        xy = (np.array([c, r], dtype=np.float64) - 0.5 * (cols - 1)) * spacing + rng.uniform(-1.5, 1.5, 2)
        out.append(np.array([xy[0], xy[1], 0.0]))
    return out


def generate(folder: Path, setups: int, points: int, spacing: float, seed: int) -> dict[str, Any]:
    """Write the survey (PTX/, E57/, gt_world_from_scan.json); the scanner heights follow the ground."""
    from engine.io.e57 import write_e57
    from engine.io.ptx import PtxSetup, write_ptx
    from engine.synthetic.scenes import make_site_scene
    from engine.synthetic.sensors import _cast, gridded, scan_terrestrial

    rng = np.random.default_rng(seed)
    extent = spacing * math.ceil(math.sqrt(setups)) + 30.0
    mesh = make_site_scene(rng, extent=extent)
    (folder / "PTX").mkdir(parents=True, exist_ok=True)
    (folder / "E57").mkdir(parents=True, exist_ok=True)
    gt: dict[str, list] = {}
    v_fov = (-45.0, 90.0)
    t0 = time.perf_counter()
    walkable = set(mesh.meta.get("walkable_parts", []))
    for k, p in enumerate(_positions(setups, spacing, rng)):
        for _ in range(50):  # on the ground, not on a roof or in a building
            _, _, t, tri = _cast(mesh, (p + [0, 0, 50.0])[None], np.array([[0.0, 0.0, -1.0]]))
            if np.isfinite(t[0]) and int(mesh.part_ids[tri[0]]) in walkable:
                break
            p = p + np.array([*rng.uniform(-3, 3, 2), 0.0])
        pos = p + [0.0, 0.0, 50.0 - float(t[0]) + 1.6]
        # the angular step that gives about `points` returns, from a coarse sweep's return fraction
        coarse = scan_terrestrial(mesh, pos, 0, h_res_deg=2.0, v_res_deg=2.0, v_fov=v_fov, max_range=80.0, dropout=0.0)
        frac = max(coarse.num_points / (180 * (int((v_fov[1] - v_fov[0]) / 2.0) + 1)), 0.05)
        res = math.sqrt(360.0 * (v_fov[1] - v_fov[0]) * frac / points)
        s = scan_terrestrial(mesh, pos, int(rng.integers(2**31)), h_res_deg=res, v_res_deg=res, v_fov=v_fov,
                             max_range=80.0, noise_sigma=0.003, range_noise_per_m=0.0001, outlier_fraction=0.002)
        P, inten = gridded(s)
        name = f"setup{k:03d}"
        write_ptx(folder / "PTX" / f"{name}.ptx", [PtxSetup(P, inten)], decimals=4)
        valid = np.isfinite(P[..., 0])
        rows, cols = np.nonzero(valid)
        write_e57(folder / "E57" / f"{name}.e57",
                  [(P[valid], None, None, inten[valid], name, None, np.stack([rows, cols], axis=1))])
        gt[f"{name}.ptx"] = s.world_from_scan.tolist()
        log.info("setup %d/%d: %d points at %.3f° (%.0f s so far)", k + 1, setups, int(valid.sum()), res,
                 time.perf_counter() - t0)
        del s, P, inten
    (folder / "gt_world_from_scan.json").write_text(json.dumps(gt))
    return {"extent_m": extent, "seconds": time.perf_counter() - t0}


def point_errors(est: dict[str, np.ndarray], gt: dict[str, np.ndarray], clouds: dict[str, np.ndarray]) -> dict[str, float]:
    """Over all pairs (a, b): the RMS displacement of a's points (its working copy) under the estimated against
    the true b_from_a; and the rotation / translation errors."""
    names = sorted(gt)
    pe, re, te = [], [], []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            E = invert(est[b]) @ est[a]
            G = invert(gt[b]) @ gt[a]
            pts = clouds[a]
            d = transform_points(E, pts) - transform_points(G, pts)
            pe.append(float(np.sqrt((d**2).sum(axis=1).mean())))
            r, t = pose_errors(E, G)
            re.append(r)
            te.append(t)
    return {"re_mean": float(np.mean(re)), "re_max": float(np.max(re)), "te_mean": float(np.mean(te)),
            "pe_mean": float(np.mean(pe)), "pe_median": float(np.median(pe)), "pe_max": float(np.max(pe)),
            "recall_1deg_10cm": float(np.mean((np.array(re) <= 1.0) & (np.array(pe) <= 0.10)))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--setups", type=int, default=30)
    ap.add_argument("--points", type=int, default=10_000_000)
    ap.add_argument("--spacing", type=float, default=12.0)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--keep", type=Path, help="generate into (and keep) this folder; an existing survey is reused")
    ap.add_argument("--no-open3d", action="store_true")
    ap.add_argument("--voxel", type=float, help="fix the working voxel (config resolution.voxel_size; default: auto)")
    ap.add_argument("--verbose", "-v", action="store_true")
    args = ap.parse_args()
    setup_logging(args.verbose)
    from bench.baselines import FULL_RECIPE_VARIANTS, open3d_full_recipe
    from engine.app.pipeline import Pipeline
    from engine.core.config import PipelineConfig
    from engine.export import ExportRequest, export_alignment
    from engine.io import read_folder
    from engine.io.scan_source import ScanSet

    tmp = None
    folder = args.keep
    if folder is None:
        tmp = tempfile.mkdtemp(prefix="wednesday-tls-")
        folder = Path(tmp)
    rows: list[dict] = []
    try:
        gen: dict[str, Any] = {}
        if not (folder / "gt_world_from_scan.json").is_file():
            with step(rows, "generate (not part of the product)"):
                gen = generate(folder, args.setups, args.points, args.spacing, args.seed)
        gt = {k: np.asarray(v) for k, v in json.loads((folder / "gt_world_from_scan.json").read_text()).items()}
        sizes = {"PTX": sum(p.stat().st_size for p in (folder / "PTX").glob("*.ptx")),
                 "E57": sum(p.stat().st_size for p in (folder / "E57").glob("*.e57"))}
        cfg = PipelineConfig()
        cfg.resolution.voxel_size = args.voxel
        scan_set = ScanSet.start(cfg.seed, None)
        with step(rows, "read PTX", files_gb=sizes["PTX"] / 2**30):
            read_folder(folder / "PTX", into=scan_set)
        total_points = sum(h.num_points for h in scan_set.handles)
        with step(rows, "read E57", files_gb=sizes["E57"] / 2**30):
            e57_set = ScanSet.start(cfg.seed, None)
            read_folder(folder / "E57", into=e57_set)
            e57_points = sum(h.num_points for h in e57_set.handles)
            del e57_set
        work = folder / "out"
        shutil.rmtree(work, ignore_errors=True)
        pipe = Pipeline(scan_set, cfg, work_dir=work)
        with step(rows, "prepare"):
            pipe.prepare()
        with step(rows, "align"):
            pipe.run()
        est = {n: pipe.graph.pose(n) for n in gt}
        # what a survey hands over: the merged cloud (PLY, LAZ) and an E57 of every setup in its own frame with
        # its pose (all three for both would be some 45 GB at 30 x 10 M points)
        with step(rows, "export (merged PLY + LAZ, per-setup E57 with poses)"):
            paths = export_alignment(pipe, ExportRequest(formats=["ply", "laz"], out_dir=work / "export"))
            paths += export_alignment(pipe, ExportRequest(formats=["e57"], out_dir=work / "export-setups", merged=False,
                                                          per_scan=True))
        export_gb = sum(p.stat().st_size for p in paths if p.is_file()) / 2**30
        rows[-1]["files_gb"] = export_gb
        clouds = {n: pipe.working[n].coarse for n in gt}
        acc = [{"method": "Wednesday", **point_errors(est, gt, clouds),
                "seconds": sum(r["seconds"] for r in rows if r["step"] in ("prepare", "align"))}]
        if not args.no_open3d:
            # every variant the benchmarks run (the pairs once, cached; the pose graph per variant), best first
            fine = {n: pipe.working[n].fine for n in gt}
            cache = str(work / "open3d_pairs.npz")
            prep = next(r["seconds"] for r in rows if r["step"] == "prepare")
            o3d_rows = []
            for k, variant in enumerate(FULL_RECIPE_VARIANTS):
                with step(rows, f"Open3D multiway recipe: {variant.label}"):
                    res = open3d_full_recipe(fine, pipe.resolution.voxel, cache=cache, **variant.kwargs())
                o3d_rows.append({"method": f"Open3D: {variant.label}", **point_errors(res.poses, gt, clouds),
                                 "seconds": res.seconds, "note": f"{len(res.edges)} pairs kept, "
                                 f"{res.edges_after_pruning} after pruning, {len(res.unreached)} setups the start "
                                 f"did not reach{'; default' if k == 0 else ''}; pairwise from the cache: "
                                 f"{res.cached}"})
            o3d_rows.sort(key=lambda r: r["pe_mean"])
            acc += o3d_rows
            best, w = o3d_rows[0], acc[0]
            acc.append({"method": "best Open3D / Wednesday", **{k: best[k] / max(w[k], 1e-12) for k in
                        ("re_mean", "te_mean", "pe_mean", "pe_median", "seconds")},
                        "note": f"prepare ({prep:.0f} s) made the downsampled scans both use"})
        level = pipe.level.why if pipe.level else ""
        head = (f"{args.setups} synthetic levelled setups, {total_points:,} points read from PTX "
                f"({sizes['PTX'] / 2**30:.1f} GB; E57 {e57_points:,} points, {sizes['E57'] / 2**30:.1f} GB), "
                f"spacing {args.spacing:g} m, voxel {pipe.resolution.voxel:.3g} m; levelled: {level}; "
                f"{sum(e.accepted for e in pipe.graph.edges)} of {len(pipe.graph.edges)} candidate pairs accepted")
        t1 = table(rows, [("step", "step", ""), ("seconds", "wall (s)", ".1f"), ("peak_gb", "peak RSS (GB)", ".2f"),
                          ("files_gb", "files (GB)", ".2f")])
        t2 = table(acc, [("method", "method", ""), ("re_mean", "RE mean (deg)", ".4g"), ("re_max", "RE max", ".4g"),
                         ("te_mean", "TE mean (m)", ".4g"), ("pe_mean", "point err mean (m)", ".4g"),
                         ("pe_median", "median", ".4g"), ("pe_max", "max", ".4g"),
                         ("recall_1deg_10cm", "recall 1°/10cm", ".3f"), ("seconds", "time (s | ratio)", ".4g")])
        report = (f"# Terrestrial laser survey (synthetic)\n\n{head}\n\n## Steps\n\n```\n{t1}\n```\n\n"
                  f"## Accuracy against the synthetic truth (all pairs of setups)\n\n```\n{t2}\n```\n"
                  + "".join(f"\n* {a['method']}: {a['note']}" for a in acc if a.get("note")) + "\n")
        print(report, flush=True)  # noqa: T201
        write_results(results_path("tls"), report, {"head": head, "generate": gen, "steps": rows, "accuracy": acc,
                                                    "args": vars(args)})
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
