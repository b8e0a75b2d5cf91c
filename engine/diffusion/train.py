"""Train the denoiser: ``python -m engine.diffusion.train --out OUT_DIR [options]``.

Data: the sets of :mod:`engine.diffusion.data` (synthetic scenes and crops of real scans without ground
truth; never the evaluation scans), built once into ``OUT_DIR/data/sets.npz`` (or ``--data DIR``).

Loss: the paper's denoising loss ``E_{t ~ U[1, T]} |D(x_t, t, psi) - x_0|^2`` over the non-reference scans,
with the EDM weight of :meth:`engine.diffusion.denoiser.PoseDenoiser.loss_weight`. Each sample is a random
subset of a set's scans with a random reference scan (the gauge), poses relative to it.

Everything is a deterministic function of the arguments and ``--seed``: the initial weights, the data and
every batch (drawn from ``(seed, step)``), so a resumed run continues exactly. A checkpoint
(``OUT_DIR/checkpoint.pt``: weights, optimiser, step, elapsed time, loss history) is written every
``--checkpoint-every`` steps, when the time budget (``--minutes``) runs out, and at the end; running again
with the same ``--out`` resumes from it (``--fresh`` starts over). ``OUT_DIR/metrics.jsonl`` holds the loss
curve and validation results, ``OUT_DIR/diffusion.pt`` the final weights (``--export`` copies them, e.g. to
``assets/diffusion/diffusion.pt``).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from engine.core.errors import ConfigError, WednesdayError
from engine.diffusion.data import DataRecipe, PoseSet, build_data
from engine.diffusion.denoiser import DenoiserConfig, PoseDenoiser, count_parameters
from engine.diffusion.diffuser import NoiseSchedule, ScheduleConfig
from engine.diffusion.encoding import encode, relative_to_reference
from engine.diffusion.features import make_extractor
from engine.diffusion.weights import save_weights

log = logging.getLogger("engine.diffusion.train")


def parse_args(argv: list[str] | None, prog: str = "python -m engine.diffusion.train") -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("runs/diffusion"), help="run folder (checkpoint, metrics, weights)")
    ap.add_argument("--data", type=Path, default=None, help="training data folder (default OUT/data)")
    ap.add_argument("--export", type=Path, default=None, help="copy the final weights here")
    ap.add_argument("--fresh", action="store_true", help="ignore an existing checkpoint")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=20000, help="nominal length (learning-rate schedule)")
    ap.add_argument("--minutes", type=float, default=0.0, help="stop (with a checkpoint) after this long; 0 = no limit")
    ap.add_argument("--stop-after", type=int, default=0, help="stop (with a checkpoint) after this many steps of this run")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--min-lr", type=float, default=2e-5)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--weight-decay", type=float, default=1e-4)
    ap.add_argument("--grad-clip", type=float, default=1.0)
    ap.add_argument("--max-scans", type=int, default=16, help="scans per training sample (random subset)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--checkpoint-every", type=int, default=500)
    ap.add_argument("--validate-every", type=int, default=1000)
    ap.add_argument("--validation-fraction", type=float, default=0.1)
    ap.add_argument("--log-every", type=int, default=50)
    ap.add_argument("--features", choices=["descriptor", "odin"], default="descriptor")
    ap.add_argument("--d-model", type=int, default=128)
    ap.add_argument("--layers", type=int, default=4)
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument("--ffn", type=int, default=256)
    ap.add_argument("--schedule-steps", type=int, default=100)
    ap.add_argument("--sigma-min", type=float, default=2e-3)
    ap.add_argument("--sigma-max", type=float, default=2.0)
    ap.add_argument("--synthetic-sets", type=int, default=DataRecipe.synthetic_sets)
    ap.add_argument("--crop-sets", type=int, default=DataRecipe.crop_sets)
    ap.add_argument("--crop-folder", default=DataRecipe.crop_folder)
    ap.add_argument("--points-per-scan", type=int, default=DataRecipe.points_per_scan)
    ap.add_argument("--no-progress", action="store_true", help="no tqdm bars")
    return ap.parse_args(argv)


def learning_rate(step: int, args: argparse.Namespace) -> float:
    """Linear warm-up, then cosine decay to ``min_lr`` at ``steps``."""
    if step < args.warmup:
        return args.lr * (step + 1) / args.warmup
    p = min(1.0, (step - args.warmup) / max(1, args.steps - args.warmup))
    return args.min_lr + 0.5 * (args.lr - args.min_lr) * (1.0 + math.cos(math.pi * p))


def make_batch(
    sets: list[PoseSet], rng: np.random.Generator, batch: int, max_scans: int, schedule: NoiseSchedule,
    t: np.ndarray | None = None,
) -> dict[str, torch.Tensor]:
    """A training batch: random sets, random scan subsets and references, noise levels ``t ~ U[1, T]``."""
    items = []
    for _ in range(batch):
        s = sets[int(rng.integers(len(sets)))]
        n = len(s.poses)
        k = int(rng.integers(2, min(n, max_scans) + 1))
        pick = np.sort(rng.choice(n, size=k, replace=False))
        ref = int(rng.integers(k))
        rel = relative_to_reference(s.poses[pick], ref)
        x0 = encode(torch.as_tensor(rel), s.scale).float()
        items.append((x0, torch.as_tensor(s.features[pick]), ref))
    N = max(len(x) for x, _, _ in items)
    F = items[0][1].shape[1]
    B = len(items)
    x0 = torch.zeros(B, N, 9)
    feats = torch.zeros(B, N, F)
    ref_mask = torch.zeros(B, N, dtype=torch.bool)
    pad = torch.ones(B, N, dtype=torch.bool)
    for b, (x, f, r) in enumerate(items):
        x0[b, : len(x)] = x
        feats[b, : len(x)] = f
        ref_mask[b, r] = True
        pad[b, : len(x)] = False
    tt = rng.integers(1, schedule.steps + 1, size=B) if t is None else np.asarray(t)
    sigma = schedule.sigma[torch.as_tensor(tt)].float()
    eps = torch.as_tensor(rng.standard_normal((B, N, 9)), dtype=torch.float32)
    eps = eps * (~(ref_mask | pad))[..., None]
    y = x0 + sigma[:, None, None] * eps
    return {"x0": x0, "y": y, "sigma": sigma, "features": feats, "ref_mask": ref_mask, "pad": pad}


def batch_loss(net: PoseDenoiser, b: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted denoising loss (scalar) and the per-set unweighted x_0 MSE."""
    x0_hat = net(b["y"], b["sigma"], b["features"], b["ref_mask"], b["pad"])
    valid = (~(b["ref_mask"] | b["pad"])).float()
    err = ((x0_hat - b["x0"]) ** 2).mean(-1)  # (B, N)
    per_set = (err * valid).sum(1) / valid.sum(1).clamp(min=1.0)
    w = net.loss_weight(b["sigma"])
    return (w * per_set).mean(), per_set


@torch.no_grad()
def validate(net: PoseDenoiser, sets: list[PoseSet], schedule: NoiseSchedule, seed: int, max_scans: int) -> dict[str, Any]:
    """Validation loss and the denoising gain ``mse(x0_hat) / mse(y)`` at a few noise levels."""
    net.eval()
    out: dict[str, Any] = {}
    rng = np.random.default_rng([seed, 99])
    losses = []
    for t in (5, 20, 35, 50, 70, 90):
        if t > schedule.steps:
            continue
        b = make_batch(sets, rng, 64, max_scans, schedule, t=np.full(64, t))
        loss, per_set = batch_loss(net, b)
        valid = (~(b["ref_mask"] | b["pad"])).float()
        noisy = (((b["y"] - b["x0"]) ** 2).mean(-1) * valid).sum(1) / valid.sum(1).clamp(min=1.0)
        out[f"gain_t{t}"] = float(per_set.mean() / noisy.mean().clamp(min=1e-30))
        losses.append(float(loss))
    out["loss"] = float(np.mean(losses))
    net.train()
    return out


def _atomic_save(obj: Any, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    tmp.replace(path)


def _run_settings(args: argparse.Namespace) -> dict[str, Any]:
    """The arguments that define the run (a resumed run must agree on them)."""
    skip = {"out", "data", "export", "fresh", "minutes", "stop_after", "threads", "no_progress", "log_every", "checkpoint_every",
            "validate_every"}
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k not in skip}


def train(args: argparse.Namespace) -> Path:
    """Run (or resume) training; returns the path of the final weights."""
    from tqdm import tqdm

    torch.set_num_threads(max(1, args.threads))
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    recipe = DataRecipe(seed=args.seed, synthetic_sets=args.synthetic_sets, crop_sets=args.crop_sets,
                        crop_folder=args.crop_folder, points_per_scan=args.points_per_scan)
    extractor = make_extractor(args.features)
    t_data = time.perf_counter()
    bar = tqdm(total=recipe.synthetic_sets + recipe.crop_sets, desc="training data", disable=args.no_progress,
               file=sys.stderr)

    def tick(done: int, total: int) -> None:
        bar.n = done
        bar.refresh()

    sets = build_data(recipe, extractor, args.data or out / "data", tick)
    bar.close()
    data_seconds = time.perf_counter() - t_data
    if len(sets) < 4:
        raise ConfigError(f"only {len(sets)} training sets; at least 4 are needed (some are held out for validation)")
    order = np.random.default_rng([args.seed, 7]).permutation(len(sets))
    n_val = max(1, int(round(args.validation_fraction * len(sets))))
    val_sets = [sets[i] for i in order[:n_val]]
    train_sets = [sets[i] for i in order[n_val:]]
    log.info("training data: %d sets (%d scans) for training, %d for validation (%.0f s)", len(train_sets),
             sum(len(s.poses) for s in train_sets), len(val_sets), data_seconds)

    sched_cfg = ScheduleConfig(args.schedule_steps, args.sigma_min, args.sigma_max)
    schedule = NoiseSchedule(sched_cfg)
    torch.manual_seed(args.seed)
    net = PoseDenoiser(DenoiserConfig(feature_dim=extractor.dim, d_model=args.d_model, layers=args.layers,
                                      heads=args.heads, ffn=args.ffn))
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    step, elapsed, history = 0, 0.0, []
    ckpt = out / "checkpoint.pt"
    settings = _run_settings(args)
    if ckpt.is_file() and not args.fresh:
        state = torch.load(ckpt, map_location="cpu", weights_only=True)
        if state.get("settings") != json.loads(json.dumps(settings)):
            raise ConfigError(f"{ckpt} was written by a run with other settings; use --fresh or another --out")
        net.load_state_dict(state["net"])
        opt.load_state_dict(state["opt"])
        step, elapsed, history = int(state["step"]), float(state["elapsed"]), list(state["history"])
        log.info("resuming from step %d (%.1f min trained)", step, elapsed / 60)
    log.info("denoiser: %d parameters", count_parameters(net))
    metrics = open(out / "metrics.jsonl", "a")

    def checkpoint() -> None:
        _atomic_save({"net": net.state_dict(), "opt": opt.state_dict(), "step": step, "elapsed": elapsed,
                      "history": history, "settings": settings}, ckpt)

    net.train()
    t0 = time.perf_counter() - elapsed
    budget = args.minutes * 60.0
    started = time.perf_counter()
    bar = tqdm(total=args.steps, initial=step, desc="training", disable=args.no_progress, file=sys.stderr)
    running: list[float] = []
    stopped_early = False
    first = step
    while step < args.steps:
        if (budget > 0 and time.perf_counter() - started >= budget) or (args.stop_after and step - first >= args.stop_after):
            stopped_early = True
            break
        for g in opt.param_groups:
            g["lr"] = learning_rate(step, args)
        rng = np.random.default_rng([args.seed, 11, step])
        b = make_batch(train_sets, rng, args.batch, args.max_scans, schedule)
        loss, _ = batch_loss(net, b)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), args.grad_clip)
        opt.step()
        step += 1
        running.append(float(loss.detach()))
        bar.update(1)
        elapsed = time.perf_counter() - t0
        if step % args.log_every == 0:
            rec = {"step": step, "loss": float(np.mean(running)), "lr": learning_rate(step, args), "minutes": elapsed / 60}
            running = []
            history.append([step, rec["loss"]])
            bar.set_postfix(loss=f"{rec['loss']:.4f}")
            metrics.write(json.dumps(rec) + "\n")
            metrics.flush()
        if step % args.validate_every == 0 or step == args.steps:
            v = validate(net, val_sets, schedule, args.seed, args.max_scans)
            metrics.write(json.dumps({"step": step, "validation": v}) + "\n")
            metrics.flush()
            log.info("step %d: validation %s", step, {k: round(x, 4) for k, x in v.items()})
        if step % args.checkpoint_every == 0:
            checkpoint()
    bar.close()
    checkpoint()
    v = validate(net, val_sets, schedule, args.seed, args.max_scans)
    metrics.write(json.dumps({"step": step, "final_validation": v}) + "\n")
    metrics.close()
    meta = {
        "trained": time.strftime("%Y-%m-%d %H:%M:%S"),
        "steps": step, "minutes": elapsed / 60, "finished": step >= args.steps and not stopped_early,
        "data_recipe": recipe.to_dict(), "training_sets": len(train_sets), "validation_sets": len(val_sets),
        "validation": v, "settings": settings, "parameters": count_parameters(net),
        "loss_curve": history[:: max(1, len(history) // 50)],
    }
    path = save_weights(net, sched_cfg, extractor.name, out / "diffusion.pt", meta)
    if args.export is not None:
        args.export.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, args.export)
    log.info("weights: %s (%d steps, %.1f min, validation loss %.4f)", path, step, elapsed / 60, v["loss"])
    return path


def main(argv: list[str] | None = None, prog: str = "python -m engine.diffusion.train") -> int:
    """Command-line entry point (``prog``: the command's name in its usage); returns the exit status."""
    args = parse_args(argv, prog)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        train(args)
    except WednesdayError as exc:
        log.error("%s", exc)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
