"""The training loop: CFM on a chunk dataset, EMA, checkpoints every K steps, resumable."""

from __future__ import annotations

import csv
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np
import torch

from .checkpoint import CheckpointMismatch, load_checkpoint, save_checkpoint
from .config import PolicyConfig
from .dataset import ChunkDataset, batch_indices
from .ema import EMA
from .normalize import Normalizer
from .policy import make_net
from .train_step import EagerStep, GraphedStep

CKPT_GLOB = "ckpt-*.pt"


@dataclass
class TrainResult:
    """What a ``train`` call did."""

    step: int  # the step reached
    checkpoints: list[Path] = field(default_factory=list)  # written by this call
    losses: list[float] = field(default_factory=list)  # per step, this call
    resumed_from: Path | None = None


def last_checkpoint(out: str | Path) -> Path | None:
    """The newest ``ckpt-NNNNNNN.pt`` in ``out`` (by step), or None."""
    found = sorted(Path(out).glob(CKPT_GLOB))
    return found[-1] if found else None


def checkpoint_steps(out: str | Path) -> list[tuple[int, float, Path]]:
    """(step, loss, path) of every checkpoint in ``out``, by step."""
    rows = []
    for p in sorted(Path(out).glob(CKPT_GLOB)):
        b = load_checkpoint(p)
        rows.append((b["step"], b["loss"], p))
    return rows


def _progress(stream: TextIO | None, step: int, total: int, loss: float, rate: float) -> None:
    if stream is None:
        return
    n = 30
    done = int(n * step / max(total, 1))
    stream.write(f"\r[{'#' * done}{'.' * (n - done)}] {step}/{total} loss {loss:.4f} "
                 f"{rate:.1f} steps/s")
    stream.flush()


def train(cfg: PolicyConfig, data: ChunkDataset, out: str | Path, steps: int,
          ckpt_every: int = 100, device: str = "cpu", resume: bool = True,
          progress: TextIO | None = sys.stderr, graph: bool | None = None) -> TrainResult:
    """Train up to ``steps`` total steps, resuming from the last checkpoint in ``out``;
    ``graph`` replays each step as one CUDA graph (None: on CUDA for the state representation).
    """
    if steps < 1 or ckpt_every < 1:
        raise ValueError("steps and ckpt_every must be >= 1")
    if len(data) == 0:
        raise ValueError("the dataset is empty")
    if cfg.images != (data.images is not None):
        raise ValueError(f"representation {cfg.repr!r} "
                         f"{'needs' if cfg.images else 'takes no'} images in the dataset")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    dev = torch.device(device)
    if graph is None:
        graph = dev.type == "cuda" and not cfg.images
    if graph and (dev.type != "cuda" or cfg.images):
        raise ValueError("a graphed training step needs a CUDA device and the state "
                         f"representation (device {device}, repr {cfg.repr!r})")
    net = make_net(cfg).to(dev)
    ema = EMA(net, cfg.ema_decay)
    # a graph bakes a float rate into its kernels: a decaying one lives in a device tensor
    lr0 = torch.tensor(cfg.lr, device=dev) if graph and cfg.lr_decay_steps else cfg.lr
    opt = torch.optim.AdamW(net.parameters(), lr=lr0, weight_decay=cfg.weight_decay,
                            capturable=graph)
    gen = torch.Generator(device="cpu")
    gen.manual_seed(cfg.seed)
    step = 0
    res = TrainResult(0)
    prev = last_checkpoint(out) if resume else None
    if prev is not None:
        blob = load_checkpoint(prev, repr=cfg.repr, scene_hash=data.scene_hash, config=cfg)
        net.load_state_dict(blob["model"])
        ema.load_state_dict(blob["ema"])
        if blob["optimizer"]:  # a deploy_copy has none: a fresh optimiser
            opt.load_state_dict(blob["optimizer"])
            # the rate is this run's config's (the saved one would silently win), and a
            # graph's must stay the device tensor it reads
            for g in opt.param_groups:
                g["lr"] = lr0
        gen.set_state(blob["rng"]["batch"])
        if dev.type == "cuda" and "cuda" in blob["rng"]:
            torch.cuda.set_rng_state(blob["rng"]["cuda"], dev)
        obs_norm = Normalizer.from_dict(blob["normalizer"]["obs"])
        act_norm = Normalizer.from_dict(blob["normalizer"]["act"])
        step = blob["step"]
        res.resumed_from = prev
    else:
        obs_norm, act_norm = Normalizer.fit(data.obs), Normalizer.fit(data.actions)
    if obs_norm.mean.shape != data.obs.shape[1:] or act_norm.mean.shape != data.actions.shape[1:]:
        raise CheckpointMismatch(f"{prev}: normalisation of shape {obs_norm.mean.shape}/"
                                 f"{act_norm.mean.shape} does not fit the data's "
                                 f"{data.obs.shape[1:]}/{data.actions.shape[1:]}")
    obs = torch.as_tensor(obs_norm.encode(data.obs), dtype=torch.float32, device=dev)
    act = torch.as_tensor(act_norm.encode(data.actions), dtype=torch.float32, device=dev)
    norm = {"obs": obs_norm.to_dict(), "act": act_norm.to_dict()}
    images = image_index = None
    if data.images is not None:
        # uint8 on the device (a quarter of float32); each batch is converted there
        images = torch.as_tensor(data.images, device=dev)
        image_index = torch.as_tensor(data.image_index, device=dev)
    log_path = out / "loss.csv"
    _trim_log(log_path, step)
    log = open(log_path, "a", newline="")
    writer = csv.writer(log)
    if step == 0:
        writer.writerow(["step", "loss"])
    window: list[float] = []
    if graph:
        weights = None if data.weights is None else torch.as_tensor(data.weights)
        one_step = GraphedStep(net, opt, obs, act, cfg.batch, weights)
    else:
        one_step = EagerStep(net, opt, obs, act, lambda: batch_indices(data, cfg.batch, gen),
                             gen, images, image_index, cfg.aug_shift)
    pending: list[torch.Tensor] = []  # losses on the device, read back in blocks

    def flush() -> float:
        # one read per block keeps the host from waiting on the device every step
        if not pending:
            return float("nan")
        lvs = torch.stack(pending).cpu().tolist()
        for k, lv in enumerate(lvs):
            writer.writerow([step - len(lvs) + 1 + k, f"{lv:.6g}"])
        window.extend(lvs)
        res.losses.extend(lvs)
        pending.clear()
        return lvs[-1]

    t0, s0 = time.perf_counter(), step
    net.train()
    # shapes never change: cuDNN's timed choice made the default net's step 1.8-3.3x faster
    # on an H100 (bench/bench_train.py); the process's setting is restored at the end
    benchmark = torch.backends.cudnn.benchmark
    torch.backends.cudnn.benchmark = benchmark or dev.type == "cuda"
    try:
        while step < steps:
            if cfg.lr_decay_steps:
                _set_lr(opt, lr_at(cfg, step))
            pending.append(one_step())
            ema.update(net)
            step += 1
            if step % ckpt_every == 0 or step == steps:
                flush()
                rng = {"batch": gen.get_state()}
                if dev.type == "cuda":
                    rng["cuda"] = torch.cuda.get_rng_state(dev)
                p = save_checkpoint(out / f"ckpt-{step:07d}.pt", config=cfg,
                                    model=net.state_dict(), ema=ema.state_dict(),
                                    optimizer=opt.state_dict(), normalizer=norm, step=step,
                                    loss=float(np.mean(window)), scene_hash=data.scene_hash,
                                    rng=rng)
                res.checkpoints.append(p)
                window.clear()
                log.flush()
            if step % 10 == 0 or step == steps:
                lv = flush() if pending else res.losses[-1]
                _progress(progress, step, steps, lv,
                          (step - s0) / max(time.perf_counter() - t0, 1e-9))
    finally:
        torch.backends.cudnn.benchmark = benchmark
        log.close()
        if progress is not None:
            progress.write("\n")
    res.step = step
    _plot(log_path)
    return res


def lr_at(cfg: PolicyConfig, step: int) -> float:
    """The learning rate of step ``step`` (0-based) under ``cfg``'s schedule."""
    n = cfg.lr_decay_steps
    if not n:
        return cfg.lr
    return 0.5 * cfg.lr * (1.0 + math.cos(math.pi * min(step, n) / n))


def _set_lr(opt: torch.optim.Optimizer, lr: float) -> None:
    for g in opt.param_groups:
        if isinstance(g["lr"], torch.Tensor):
            g["lr"].fill_(lr)
        else:
            g["lr"] = lr


def _trim_log(log_path: Path, step: int) -> None:
    """Keep the header and the rows up to ``step``: steps after the last checkpoint are redone."""
    if step == 0 or not log_path.exists():
        log_path.write_text("")
        return
    keep = []
    with open(log_path, newline="") as f:
        for row in csv.reader(f):
            if not keep or (row and int(row[0]) <= step):
                keep.append(row)
    with open(log_path, "w", newline="") as f:
        csv.writer(f).writerows(keep)


def _plot(log_path: Path) -> Path | None:
    """loss.png next to loss.csv when matplotlib is installed (CSV always)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    data = np.loadtxt(log_path, delimiter=",", skiprows=1, ndmin=2)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.semilogy(data[:, 0], data[:, 1], lw=0.6)
    ax.set_xlabel("step")
    ax.set_ylabel("CFM loss")
    fig.tight_layout()
    png = log_path.with_suffix(".png")
    fig.savefig(png, dpi=120)
    plt.close(fig)
    return png
