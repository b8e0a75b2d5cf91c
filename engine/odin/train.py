"""Train ODIN: ``python -m engine.odin.train --config CONFIG --out OUT_DIR [--resume] [--export PATH]``.

The config (YAML) has the sections ``data`` (:class:`engine.odin.data.DataRecipe`), ``model``
(:class:`engine.odin.config.ModelConfig`), ``loss`` (:class:`engine.odin.config.LossConfig`) and
``train`` (:class:`TrainSettings`); missing keys take their defaults. The documented small configuration
that trains on a 2-core CPU is ``assets/odin/train_small.yaml``.

Everything is a deterministic function of the config and its seed: the initial weights, the data
(:func:`engine.odin.data.build_data`, generated into ``OUT_DIR/data`` unless ``--data`` names a folder)
and every sample (drawn from ``(seed, step)``), so a resumed run continues exactly. A checkpoint
(``OUT_DIR/checkpoint.pt``: weights, optimiser, step, elapsed time) is written every
``checkpoint_every`` steps and at the end; ``--resume`` (or re-running with the same ``--out``) continues
from it. ``OUT_DIR/metrics.jsonl`` holds the loss curves and validation results, ``OUT_DIR/odin.pt`` the
final weights (``--export`` copies them, e.g. to ``assets/odin/odin.pt``).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from engine.core.config import dataclass_from_dict
from engine.core.errors import ConfigError, WednesdayError
from engine.core.geometry import pose_errors
from engine.odin.config import InferenceConfig, LossConfig, ModelConfig
from engine.odin.data import DataRecipe, Sample, TrainingPairs, build_data
from engine.odin.model import OdinNet, count_parameters, metric_transform
from engine.odin.weights import save_weights

log = logging.getLogger("engine.odin.train")


@dataclass
class TrainSettings:
    """Optimisation settings."""

    seed: int = 0
    steps: int = 6000
    lr: float = 1e-3
    min_lr: float = 2e-5
    warmup: int = 200
    weight_decay: float = 1e-6
    grad_clip: float = 5.0
    #: probability of a reintegration sample (anchors and prior from a perturbed pose)
    prior_probability: float = 0.5
    sinkhorn_iterations: int = 30
    checkpoint_every: int = 250
    validate_every: int = 1000
    validation_pairs: int = 12
    #: stop (with a checkpoint) after this many minutes of training, 0 = no limit
    max_minutes: float = 0.0
    threads: int = 1
    #: worker processes preparing samples (0: in the training process)
    workers: int = 1
    log_every: int = 25


def _section(cls: type, data: dict[str, Any] | None) -> Any:
    return dataclass_from_dict(cls, dict(data or {}), cls.__name__, tuples=cls is ModelConfig)


@dataclass
class TrainConfig:
    data: DataRecipe
    model: ModelConfig
    loss: LossConfig
    train: TrainSettings

    @classmethod
    def load(cls, path: str | Path | None) -> TrainConfig:
        raw: dict[str, Any] = {}
        if path is not None:
            try:
                raw = yaml.safe_load(Path(path).read_text()) or {}
            except (OSError, yaml.YAMLError) as exc:
                raise ConfigError(f"cannot read training config: {exc}", path) from None
        bad = sorted(set(raw) - {"data", "model", "loss", "train"})
        if bad:
            raise ConfigError(f"unknown sections {bad}", path)
        return cls(
            data=_section(DataRecipe, raw.get("data")),
            model=_section(ModelConfig, raw.get("model")),
            loss=_section(LossConfig, raw.get("loss")),
            train=_section(TrainSettings, raw.get("train")),
        )

    def to_dict(self) -> dict[str, Any]:
        return {"data": asdict(self.data), "model": self.model.to_dict(), "loss": asdict(self.loss),
                "train": asdict(self.train)}


def _comparable(d: dict[str, Any]) -> dict[str, Any]:
    """A config without the settings that may change on resumption (budget, threads, workers)."""
    t = {k: v for k, v in d["train"].items() if k not in ("max_minutes", "threads", "workers")}
    return {**d, "train": t}


def learning_rate(step: int, s: TrainSettings) -> float:
    """Linear warm-up, then cosine decay to ``min_lr`` at ``steps``."""
    if step < s.warmup:
        return s.lr * (step + 1) / s.warmup
    p = min(1.0, (step - s.warmup) / max(1, s.steps - s.warmup))
    return s.min_lr + 0.5 * (s.lr - s.min_lr) * (1 + math.cos(math.pi * p))


class _StepData(torch.utils.data.Dataset):
    """Samples by step number (so workers and resumption stay deterministic)."""

    def __init__(self, pairs: TrainingPairs, start: int, stop: int):
        self.pairs, self.start, self.stop = pairs, start, stop

    def __len__(self) -> int:
        return max(0, self.stop - self.start)

    def __getitem__(self, i: int) -> tuple[int, Sample]:
        step = self.start + i
        return step, self.pairs.sample(step)


def _collate(batch: list[tuple[int, Sample]]) -> tuple[int, Sample]:
    return batch[0]


def validate(net: OdinNet, pairs: TrainingPairs, n: int, seed: int) -> dict[str, float]:
    """Registration recall (RMSE < 0.2 m of the source's dense points) and errors on validation pairs,
    from the network's best hypothesis alone (no ICP, no verification)."""
    net.eval()
    rr, rre, rte, secs = [], [], [], []
    for k in range(min(n, len(pairs))):
        smp = pairs.sample(10_000_000 + k, index=k, augment=True)
        t0 = time.perf_counter()
        out = net.register(smp.pair, InferenceConfig(icp=False), seed=seed)
        secs.append(time.perf_counter() - t0)
        gt = metric_transform(smp.T_net, smp.pair.source, smp.pair.target)
        H = out[-1].hypotheses
        est = H[0] if len(H) else np.eye(4)
        p = smp.pair.source.to_metric(smp.pair.source.dense)
        rmse = float(np.sqrt(np.mean(np.sum((p @ est[:3, :3].T + est[:3, 3] - p @ gt[:3, :3].T - gt[:3, 3]) ** 2, 1))))
        r, t = pose_errors(est, gt)
        rr.append(rmse < 0.2)
        rre.append(r)
        rte.append(t)
    net.train()
    return {"val_recall": float(np.mean(rr)), "val_rre_median": float(np.median(rre)),
            "val_rte_median": float(np.median(rte)), "val_seconds": float(np.mean(secs))}


def train(config: TrainConfig, out: Path, data: Path | None = None, resume: bool = True) -> Path:
    """Run (or continue) a training run; returns the path of the final weights."""
    from tqdm import tqdm

    s = config.train
    torch.set_num_threads(max(1, s.threads))
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text(yaml.safe_dump(config.to_dict(), sort_keys=False))
    data_dir = data or (out / "data")
    t_data = time.perf_counter()
    man = build_data(data_dir, config.data, progress=lambda m: log.info("data: %s", m))
    log.info("training data: %d pairs %s (built in %.0f s)", man["pairs"], man["by_kind"], man.get("seconds", 0.0))
    pairs = TrainingPairs(data_dir, config.model, config.loss, "train", s.seed, s.prior_probability)
    try:
        val = TrainingPairs(data_dir, config.model, config.loss, "val", s.seed + 1, 0.0)
    except ConfigError:
        val = None
    log.info("data ready after %.0f s", time.perf_counter() - t_data)

    torch.manual_seed(s.seed)
    net = OdinNet(config.model)
    opt = torch.optim.AdamW(net.parameters(), lr=s.lr, weight_decay=s.weight_decay)
    start, elapsed = 0, 0.0
    ckpt = out / "checkpoint.pt"
    metrics_path = out / "metrics.jsonl"
    if resume and ckpt.is_file():
        blob = torch.load(ckpt, map_location="cpu", weights_only=True)
        if _comparable(blob["config"]) != _comparable(config.to_dict()):
            raise ConfigError(f"{ckpt} was made with another config; use a new --out or the same config")
        net.load_state_dict(blob["model"])
        opt.load_state_dict(blob["optim"])
        start, elapsed = int(blob["step"]), float(blob["elapsed"])
        log.info("resuming from step %d (%.1f min trained)", start, elapsed / 60)
        if metrics_path.is_file():  # drop records written after the checkpoint
            keep = [ln for ln in metrics_path.read_text().splitlines() if ln and json.loads(ln)["step"] <= start]
            metrics_path.write_text("".join(k + "\n" for k in keep))
    elif metrics_path.is_file():
        metrics_path.unlink()
    log.info("ODIN: %d parameters; training steps %d..%d", count_parameters(net), start, s.steps)

    def save_ckpt(step: int) -> None:
        tmp = ckpt.with_suffix(".tmp")
        torch.save({"model": net.state_dict(), "optim": opt.state_dict(), "step": step, "elapsed": elapsed,
                    "config": config.to_dict()}, tmp)
        tmp.replace(ckpt)

    loader = torch.utils.data.DataLoader(
        _StepData(pairs, start, s.steps), batch_size=1, shuffle=False, num_workers=s.workers,
        collate_fn=_collate, persistent_workers=False, prefetch_factor=4 if s.workers else None,
    )
    net.train()
    mfile = open(metrics_path, "a")  # noqa: SIM115 - kept open for the run
    running: dict[str, list[float]] = {}
    t_last = time.perf_counter()
    step = start
    stopped = False
    try:
        bar = tqdm(loader, total=max(0, s.steps - start), initial=0, desc="odin", dynamic_ncols=True)
        for step_i, smp in bar:
            lr = learning_rate(step_i, s)
            for g in opt.param_groups:
                g["lr"] = lr
            rng = np.random.default_rng([s.seed, step_i, 1])
            losses = net.training_losses(
                smp.pair, smp.overlaps, smp.T_net, config.loss, rng, smp.prior_pose, s.sinkhorn_iterations
            )
            opt.zero_grad(set_to_none=True)
            loss = losses["loss"]
            if torch.isfinite(loss):
                loss.backward()
                torch.nn.utils.clip_grad_norm_(net.parameters(), s.grad_clip)
                opt.step()
            now = time.perf_counter()
            elapsed += now - t_last
            t_last = now
            step = step_i + 1
            for k, lv in losses.items():
                running.setdefault(k, []).append(float(lv.detach()))
            if step % s.log_every == 0 or step == s.steps:
                rec = {"step": step, "lr": lr, "minutes": elapsed / 60,
                       **{k: float(np.mean(x)) for k, x in running.items()},
                       "stream_weight": float(net.attention.stream_weight.detach())}
                running = {}
                mfile.write(json.dumps(rec) + "\n")
                mfile.flush()
                bar.set_postfix(loss=f"{rec['loss']:.3f}", w=f"{rec['stream_weight']:.3f}")
            if val is not None and s.validate_every and step % s.validate_every == 0:
                vres = validate(net, val, s.validation_pairs, s.seed)
                mfile.write(json.dumps({"step": step, "minutes": elapsed / 60, **vres}) + "\n")
                mfile.flush()
                log.info("step %d: validation %s", step, vres)
                t_last = time.perf_counter()
            if step % s.checkpoint_every == 0:
                save_ckpt(step)
            if s.max_minutes and elapsed > 60 * s.max_minutes:
                log.info("time budget of %.0f min reached at step %d", s.max_minutes, step)
                stopped = True
                break
        bar.close()
    finally:
        mfile.close()
    save_ckpt(step)
    if val is not None and (not s.validate_every or step % s.validate_every):
        vres = validate(net, val, s.validation_pairs, s.seed)
        with open(metrics_path, "a") as fh:
            fh.write(json.dumps({"step": step, "minutes": elapsed / 60, **vres}) + "\n")
        log.info("final validation %s", vres)
    meta = {"trained": time.strftime("%Y-%m-%d"), "steps": step, "minutes": round(elapsed / 60, 1),
            "stopped_by_time": stopped, "parameters": count_parameters(net), "data": man["by_kind"],
            "config": config.to_dict()}
    net.eval()
    return save_weights(net, out / "odin.pt", meta)


def main(argv: list[str] | None = None, prog: str = "python -m engine.odin.train") -> int:
    """Command line entry point (``prog``: the command's name in its usage); returns the exit status."""
    ap = argparse.ArgumentParser(prog=prog, description="Train the ODIN pairwise matcher.")
    ap.add_argument("--config", type=Path, default=None, help="training config (YAML); default: built-in defaults")
    ap.add_argument("--out", type=Path, required=True, help="run folder (checkpoint, metrics, weights)")
    ap.add_argument("--data", type=Path, default=None, help="training data folder (default OUT/data; built if missing)")
    ap.add_argument("--no-resume", action="store_true", help="start over even if OUT has a checkpoint")
    ap.add_argument("--steps", type=int, default=None, help="override train.steps")
    ap.add_argument("--max-minutes", type=float, default=None, help="override train.max_minutes")
    ap.add_argument("--export", type=Path, default=None, help="copy the final weights here (e.g. assets/odin/odin.pt)")
    ap.add_argument("--data-only", action="store_true", help="only build the training data")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    for noisy in ("engine.synthetic", "engine.matching.resolution", "engine.matching.preprocess", "engine.io"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    try:
        cfg = TrainConfig.load(args.config)
        if args.steps is not None:
            cfg.train.steps = args.steps
        if args.max_minutes is not None:
            cfg.train.max_minutes = args.max_minutes
        if args.data_only:
            build_data(args.data or (args.out / "data"), cfg.data, progress=lambda m: log.info("data: %s", m))
            return 0
        path = train(cfg, args.out, args.data, resume=not args.no_resume)
        if args.export is not None:
            args.export.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, args.export)
            log.info("weights exported to %s", args.export)
        log.info("weights: %s", path)
        return 0
    except WednesdayError as exc:
        log.error("%s", exc)
        return 2
    except KeyboardInterrupt:
        log.error("interrupted (the last checkpoint is kept; re-run to resume)")
        return 130


if __name__ == "__main__":
    sys.exit(main())
