"""Diffusion refinement benchmark: the paper's ablation and plain robust refinements on the same edges.

For every dataset with ground truth in ../shared/data, pairwise registration runs once (reused from the
cache under bench/results/<dataset>/cache), then, side by side on the same edges:

* spanning tree (the initialisation, for reference) and **D** alone from the spanning-tree poses;
* **R+TA** (rotation averaging + translation averaging), **R+TR+TA** (Wednesday's default global stages),
  **R+TA+D** and **R+TR+TA+D** (the diffusion refinement after them);
* **R+TR+TA+D, no guidance** (the denoiser alone: what the learned prior does by itself);
* **R+TR+TA+D, no dense check** (accepted whenever the edge loss goes down, as before the dense check);
* baselines from the R+TR+TA poses on the same enabled edges and correspondences: **direct minimisation of
  the same truncated edge loss** (L-BFGS over all poses, the reference fixed: what the guidance optimises,
  without diffusion) and **multi-view point-to-plane ICP** (correspondences re-found on the fine clouds under
  the current poses each round, the truncated RMSE minimised by L-BFGS).

Metrics: mean / median rotation and translation errors over all pairs of scans (relative poses from the
absolute poses, engine.app.evaluation.evaluate), recall at 5 deg / 2 % of the scene size, the edge loss ``L``
of the result, wall time of the global stages and of the refinement; for D whether it was accepted.

    python bench/bench_diffusion.py [--only NAME] [--weights PATH] [--out bench/results/diffusion.md]

With ``--only NAME`` the results go to bench/results/diffusion-NAME.md and .json (unless ``--out`` says
otherwise), so the full table in diffusion.md stays as it is.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.common import (  # noqa: E402
    RESULTS,
    Dataset,
    log,
    protocol_metrics,
    protocol_section,
    real_datasets,
    results_path,
    setup_logging,
    stopwatch,
    table,
    write_results,
)
from engine.app.evaluation import evaluate, load_poses, scene_size_of  # noqa: E402
from engine.app.pipeline import Pipeline  # noqa: E402
from engine.core.config import PipelineConfig  # noqa: E402
from engine.core.errors import WednesdayError  # noqa: E402
from engine.core.geometry import invert, transform_points  # noqa: E402
from engine.diffusion.guidance import EdgeLoss, so3_exp  # noqa: E402
from engine.io import read_folder  # noqa: E402

DEFAULT = ["pairwise", "spanning_tree", "rotation_averaging", "translation_reestimation", "translation_averaging"]
WITH_D = DEFAULT + ["diffusion_refinement"]


def variants(weights: str | None, extra: dict | None = None) -> dict[str, PipelineConfig]:
    d = {"weights": weights, **(extra or {})}

    def cfg(**upd: object) -> PipelineConfig:
        return PipelineConfig.from_dict({"diffusion_refinement": d, **upd})

    return {
        "spanning tree": cfg(stages=["pairwise", "spanning_tree"]),
        "D (from spanning tree)": cfg(stages=["pairwise", "spanning_tree", "diffusion_refinement"]),
        "R+TA": cfg(skip=["translation_reestimation"]),
        "R+TR+TA": cfg(),
        "R+TA+D": cfg(stages=WITH_D, skip=["translation_reestimation"]),
        "R+TR+TA+D": cfg(stages=WITH_D),
        "R+TR+TA+D, no guidance": PipelineConfig.from_dict(
            {"stages": WITH_D, "diffusion_refinement": {**d, "guidance_scale": 0.0}}),
        "R+TR+TA+D, no dense check": PipelineConfig.from_dict(
            {"stages": WITH_D, "diffusion_refinement": {**d, "dense_check": False}}),
    }


# ------------------------------------------------------------------------------------------- baselines
def _edge_loss(pipe: Pipeline, names: list[str]) -> tuple[EdgeLoss, list]:
    idx = {n: i for i, n in enumerate(names)}
    edges = pipe.graph.enabled_edges()
    gamma = pipe.config.diffusion_refinement.gamma_factor * pipe.resolution.voxel
    L = EdgeLoss([idx[e.source] for e in edges], [idx[e.target] for e in edges],
                 [e.source_points for e in edges], [e.target_points for e in edges], gamma)
    return L, edges


def _lbfgs(names: list[str], ref: str, P: np.ndarray, loss_fn, iters: int = 300) -> np.ndarray:
    """Minimise ``loss_fn(R, t)`` over tangent perturbations of all poses but the reference (L-BFGS)."""
    R0, t0 = torch.as_tensor(P[:, :3, :3]), torch.as_tensor(P[:, :3, 3])
    free = torch.tensor([n != ref for n in names], dtype=torch.float64)[:, None]
    w = torch.zeros(len(names), 3, dtype=torch.float64, requires_grad=True)
    dt = torch.zeros(len(names), 3, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w, dt], lr=1, max_iter=iters, tolerance_grad=1e-14, tolerance_change=1e-16,
                            history_size=50, line_search_fn="strong_wolfe")

    def poses() -> tuple[torch.Tensor, torch.Tensor]:
        return so3_exp(w * free) @ R0, t0 + dt * free

    def closure() -> torch.Tensor:
        opt.zero_grad()
        val = loss_fn(*poses())
        val.backward()
        return val

    opt.step(closure)
    with torch.no_grad():
        R, t = poses()
    out = P.copy()
    out[:, :3, :3], out[:, :3, 3] = R.numpy(), t.numpy()
    return out


def direct_edge_loss(pipe: Pipeline) -> dict[str, np.ndarray]:
    """The same truncated edge loss as the guidance, minimised directly from the current poses."""
    names = pipe.graph.included_names()
    L, _ = _edge_loss(pipe, names)
    P = np.stack([pipe.graph.pose(n) for n in names])
    out = _lbfgs(names, pipe._reference(), P, L.loss)
    return {n: out[i] for i, n in enumerate(names)}


def _plane_loss(p: torch.Tensor, q: torch.Tensor, nn: torch.Tensor, sg: torch.Tensor, si: torch.Tensor,
                di: torch.Tensor, cnt: torch.Tensor, gamma: float):
    """The truncated point-to-plane RMSE over fixed correspondences (segments ``sg`` = edges)."""

    def loss(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        xw = (R[si] @ p[..., None])[..., 0] + t[si]
        x = (R[di].transpose(-1, -2) @ (xw - t[di])[..., None])[..., 0]
        r2 = (((x - q) * nn).sum(-1)) ** 2
        ms = torch.zeros(len(cnt), dtype=torch.float64).index_add(0, sg, r2) / cnt
        return torch.clamp(torch.sqrt(ms + 1e-30), max=gamma).sum()

    return loss


def multiview_icp(pipe: Pipeline, rounds: int = 5, cap: int = 3000) -> dict[str, np.ndarray]:
    """Point-to-plane multi-view ICP over the enabled edges: correspondences within one voxel on the fine
    clouds, re-found under the current poses each round; the truncated point-to-plane RMSE minimised."""
    from scipy.spatial import cKDTree

    names = pipe.graph.included_names()
    idx = {n: i for i, n in enumerate(names)}
    W = pipe.working
    v = pipe.resolution.voxel
    gamma = pipe.config.diffusion_refinement.gamma_factor * v
    trees = {n: cKDTree(W[n].fine) for n in names}
    edges = pipe.graph.enabled_edges()
    P = np.stack([pipe.graph.pose(n) for n in names])
    rng = np.random.default_rng(0)
    for _ in range(rounds):
        ps, qs, ns, seg, src, dst = [], [], [], [], [], []
        for e in edges:
            T = invert(P[idx[e.target]]) @ P[idx[e.source]]
            d, j = trees[e.target].query(transform_points(T, W[e.source].fine), distance_upper_bound=v)
            ok = np.nonzero(d < v)[0]
            if len(ok) < 10:
                continue
            if len(ok) > cap:
                ok = np.sort(rng.choice(ok, cap, replace=False))
            k = len(src)
            src.append(idx[e.source])
            dst.append(idx[e.target])
            ps.append(W[e.source].fine[ok])
            qs.append(W[e.target].fine[j[ok]])
            ns.append(W[e.target].fine_normals[j[ok]])
            seg.append(np.full(len(ok), k))
        if not src:
            break
        p, q, nn = (torch.as_tensor(np.concatenate(a)) for a in (ps, qs, ns))
        sg = torch.as_tensor(np.concatenate(seg))
        si, di = torch.as_tensor(src)[sg], torch.as_tensor(dst)[sg]
        cnt = torch.bincount(sg).double()

        P = _lbfgs(names, pipe._reference(), P, _plane_loss(p, q, nn, sg, si, di, cnt, gamma), iters=100)
    return {n: P[i] for i, n in enumerate(names)}


# ----------------------------------------------------------------------------------------------- runs
def run_dataset(ds: Dataset, weights: str | None, extra: dict | None) -> list[dict]:
    folder = read_folder(ds.folder)
    gt, units = load_poses(ds.gt_path)
    scans = [s for s in folder.scans if s.name in gt]
    size = scene_size_of([transform_points(gt[s.name], s.points) for s in scans])
    pipe = Pipeline(scans, PipelineConfig(), work_dir=RESULTS / ds.name)
    with stopwatch() as tp:
        pipe.run(only=["pairwise"])
    log.info("%s: pairwise %.1f s (cached: %s)", ds.name, tp["s"], pipe.results["pairwise"].summary.get("cached"))
    rows: list[dict] = []

    def record(method: str, q: Pipeline, poses: dict, seconds: float, extra_s: float | None = None, note: str = "") -> None:
        rep = evaluate(poses, gt, [5.0], ["2%"], size, units)
        names = q.graph.included_names()
        L, _ = _edge_loss(q, names)
        rows.append({
            **protocol_metrics(ds.folder, poses),
            "dataset": ds.name, "method": method,
            "re_mean": rep.rotation_mean_deg, "re_med": rep.rotation_median_deg,
            "te_mean": rep.translation_mean, "te_med": rep.translation_median,
            "recall": next(iter(rep.recall.values())),
            "edge_loss": L.loss_of_poses(np.stack([poses[n] for n in names])),
            "t_global": seconds, "t_refine": extra_s, "note": note,
        })

    base_pipe = None
    for method, cfg in variants(weights, extra).items():
        q = pipe.branch(cfg)
        t0 = time.perf_counter()
        try:
            q.run()
        except WednesdayError as exc:
            rows.append({"dataset": ds.name, "method": method, "note": f"failed: {exc}"[:160]})
            continue
        secs = time.perf_counter() - t0
        note, t_d = "", None
        if "diffusion_refinement" in q.results:
            r = q.results["diffusion_refinement"]
            s = r.summary
            t_d = r.seconds
            note = (f"{'accepted' if s['accepted'] else 'REJECTED'}: L {s['edge_loss_before']:.5g} -> "
                    f"{s['edge_loss_after']:.5g} (step {s['start_step']}, sigma {s['start_sigma']:.3g})")
            if s.get("dense_fit_before") is not None:
                note += f", dense fit {s['dense_fit_before']:.4f} -> {s['dense_fit_after']:.4f}"
            if not s["accepted"]:
                rep = evaluate(r.refined, gt, [5.0], ["2%"], size, units)
                note += f"; the rejected poses: RE {rep.rotation_mean_deg:.4f} TE {rep.translation_mean:.5f}"
        record(method, q, q.poses(), secs, t_d, note)
        if method == "R+TR+TA":
            base_pipe, base_secs = q, secs
    if base_pipe is not None:
        record("ground truth (reference: its edge loss)", base_pipe, {n: gt[n] for n in base_pipe.graph.included_names()},
               0.0)
        for method, fn in (("R+TR+TA + direct edge-loss L-BFGS", direct_edge_loss),
                           ("R+TR+TA + multi-view p2plane ICP", multiview_icp)):
            t0 = time.perf_counter()
            try:
                poses = fn(base_pipe)
            except Exception as exc:  # noqa: BLE001 - a failing baseline is a result
                rows.append({"dataset": ds.name, "method": method, "note": f"failed: {exc}"[:160]})
                continue
            dt = time.perf_counter() - t0
            record(method, base_pipe, poses, base_secs + dt, dt)
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", help="run only datasets whose name contains this")
    ap.add_argument("--weights", default=None, help="denoiser weights (default: the shipped ones)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a diffusion_refinement setting (repeatable)")
    ap.add_argument("--out", type=Path, default=None,
                    help="Markdown report (default: bench/results/diffusion.md; with --only: diffusion-NAME.md)")
    args = ap.parse_args()
    setup_logging()
    extra = {}
    for kv in args.set:
        k, v = kv.split("=", 1)
        extra[k] = json.loads(v)
    datasets = real_datasets()
    if args.only:
        datasets = [d for d in datasets if args.only in d.name]
    if not datasets:
        log.error("no dataset to run")
        return 1
    torch.set_num_threads(1)
    rows: list[dict] = []
    for ds in datasets:
        rows += run_dataset(ds, args.weights, extra)
    for r in rows:  # against R+TR+TA on the same dataset
        b = next((x for x in rows if x["dataset"] == r["dataset"] and x["method"] == "R+TR+TA"), None)
        if b and "re_mean" in r and "re_mean" in b:
            r["re_vs"] = r["re_mean"] / max(b["re_mean"], 1e-12)
            r["te_vs"] = r["te_mean"] / max(b["te_mean"], 1e-12)
    cols = [
        ("dataset", "dataset", ""), ("method", "method", ""),
        ("re_mean", "RE mean deg", ".4f"), ("re_med", "RE med", ".4f"),
        ("te_mean", "TE mean", ".5f"), ("te_med", "TE med", ".5f"), ("recall", "recall", ".3f"),
        ("re_vs", "RE/RTRTA", ".3f"), ("te_vs", "TE/RTRTA", ".3f"), ("edge_loss", "edge loss L", ".5g"),
        ("t_global", "global s", ".1f"), ("t_refine", "refine s", ".1f"), ("note", "note", ""),
    ]
    text = table(rows, cols)
    report = (
        "# Diffusion refinement benchmark\n\nErrors over all pairs of scans (relative poses from absolute poses); "
        "recall at 5 deg / 2% of the scene size; translations in metres. `edge loss L` is the paper's truncated "
        "edge loss of the result (gamma = 3 voxels). `global s`: wall time of all global stages of the variant "
        "(baselines: R+TR+TA plus the refinement); `refine s`: the refinement alone.\n\n```\n" + text + "\n```\n\n"
        + protocol_section(rows)
    )
    if extra:
        report += f"\ndiffusion_refinement overrides: {extra}\n"
    print(report)
    write_results(args.out or results_path("diffusion", args.only), report, {"rows": rows, "overrides": extra})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
