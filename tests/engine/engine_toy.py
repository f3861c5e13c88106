"""A toy task for the engine tests (independent of the recipes), and a training script.

The task regresses a fixed random linear filter of small random images with a two-layer conv
net. It uses the torch, numpy and python RNGs inside ``training_step`` (input noise) so that a
resumed run only matches an uninterrupted one if every RNG state is restored.

Run as a script (also under ``torchrun``)::

    python tests/engine/engine_toy.py --run-dir RUN --dump-dir DUMP [--resume latest] ...

Each rank writes ``DUMP/rank{r}.pt`` with its final parameters and the sample indices it saw.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import random
import signal
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import Dataset

from dyna_geom.engine import (
    StepInfo,
    Trainer,
    TrainerConfig,
    colorize_depth,
    get_rank,
    image_to_rgb,
    register_preset,
    seed_everything,
    teardown_distributed,
    tile,
)
from dyna_geom.engine.signals import StopRequested


class ToyDataset(Dataset[dict[str, torch.Tensor]]):
    """``n`` items ``{"image": (3,8,8), "target": (1,8,8), "index": ()}``, fixed by ``seed``."""

    def __init__(self, n: int = 48, seed: int = 0, size: int = 8) -> None:
        g = torch.Generator().manual_seed(seed)
        self.images = torch.rand(n, 3, size, size, generator=g)
        weight = torch.randn(1, 3, 3, 3, generator=g) * 0.3
        self.targets = F.conv2d(self.images, weight, padding=1).tanh()

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {"image": self.images[i], "target": self.targets[i], "index": torch.tensor(i)}


class ToyTask(nn.Module):
    """Two conv layers; Adam + StepLR(per epoch). ``nan_steps``: global steps with a NaN loss."""

    def __init__(
        self,
        lr: float = 0.02,
        noise: float = 0.05,
        nan_steps: tuple[int, ...] | str = (),
        sleep: float = 0.0,
        freeze_epoch: int | None = None,
        die_at: int | None = None,
        signal_at: str | None = None,
        signal_name: str = "SIGTERM",
        signal_count: int = 1,
    ) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(3, 8, 3, padding=1), nn.ReLU(), nn.Conv2d(8, 1, 3, padding=1)
        )
        self.lr = lr
        self.noise = noise
        self.nan_steps = nan_steps
        self.sleep = sleep
        self.freeze_epoch = freeze_epoch
        self.die_at = die_at
        self.signal_at = signal_at  # "step<N>", "validation" or "picture": signal ourselves
        self.signal_name = signal_name
        self.signal_count = signal_count
        self.seen: list[list[int]] = []
        self.epochs_started: list[int] = []

    def training_step(
        self, batch: dict[str, torch.Tensor], step_info: StepInfo
    ) -> tuple[torch.Tensor, dict[str, float]]:
        if step_info.step == self.die_at:
            raise RuntimeError(f"toy run dies at step {self.die_at} (simulated failure)")
        if self.signal_at == f"step{step_info.step}":
            self._signal()
        self.seen.append(batch["index"].tolist())
        image = batch["image"]
        if self.noise:
            scale = self.noise * (1.0 + float(np.random.rand())) * (1.0 + random.random())
            image = image + scale * torch.randn_like(image)
        loss = F.mse_loss(self.net(image), batch["target"])
        if self.nan_steps == "all" or (
            isinstance(self.nan_steps, tuple) and step_info.step in self.nan_steps
        ):
            loss = loss * float("nan")
        if self.sleep:
            time.sleep(self.sleep)
        return loss, {"mse": float(loss.detach())}

    def configure_optimizers(self, cfg: TrainerConfig) -> tuple[torch.optim.Optimizer, Any]:
        opt = torch.optim.Adam(self.parameters(), lr=self.lr)
        return opt, torch.optim.lr_scheduler.StepLR(opt, step_size=1, gamma=0.7)

    def on_epoch_start(self, epoch: int) -> None:
        self.epochs_started.append(epoch)
        if self.freeze_epoch is not None:  # like the pose network frozen after epoch 15
            self.net[0].requires_grad_(epoch < self.freeze_epoch)

    def _signal(self) -> None:
        """Send ourselves ``signal_count`` real signals (once per run)."""
        self.signal_at = None
        for _ in range(self.signal_count):
            os.kill(os.getpid(), getattr(signal, self.signal_name))
            time.sleep(0.05)

    def validation_step(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        if self.signal_at == "validation":
            self._signal()
        return {"val_mse": float(F.mse_loss(self.net(batch["image"]), batch["target"]))}

    def make_picture(self, batch: dict[str, torch.Tensor]) -> np.ndarray:
        if self.signal_at == "picture":
            self._signal()
        pred = self.net(batch["image"])
        return tile(
            [
                image_to_rgb(batch["image"][0]),
                colorize_depth(pred[0].exp()),
                colorize_depth(batch["target"][0].exp()),
            ],
            ["input", "pred", "target"],
        )


@dataclass
class ToyConfig:
    """Full config of the toy run (a recipe would look like this)."""

    name: str = "toy"
    train: TrainerConfig = field(default_factory=TrainerConfig)
    lr: float = 0.02


@register_preset("toy", namespace="engine_tests")
def toy_preset() -> ToyConfig:
    return ToyConfig(
        train=TrainerConfig(epochs=3, batch_size=4, log_every=1, ckpt_every_steps=5, progress=False)
    )


def build(args: argparse.Namespace) -> tuple[ToyTask, ToyDataset, ToyDataset, ToyConfig]:
    cfg = ToyConfig(
        train=TrainerConfig(
            epochs=args.epochs,
            max_steps=args.max_steps,
            batch_size=args.batch_size,
            log_every=args.log_every,
            ckpt_every_steps=args.ckpt_every,
            progress=False,
        ),
        lr=args.lr,
    )
    seed_everything(0)
    task = ToyTask(
        lr=cfg.lr,
        noise=args.noise,
        sleep=args.sleep,
        freeze_epoch=args.freeze_epoch,
        die_at=args.die_at,
        signal_at=args.signal_at,
        signal_name=args.signal,
        signal_count=args.signal_count,
    )
    return task, ToyDataset(args.n_items), ToyDataset(8, seed=1), cfg


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    p.add_argument("--run-dir", required=True)
    p.add_argument("--dump-dir", default=None)
    p.add_argument("--per-rank-run-dir", action="store_true", help="run_dir/rank{r} (tests only)")
    p.add_argument("--resume", default=None)
    p.add_argument("--epochs", type=int, default=3)
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--n-items", type=int, default=48)
    p.add_argument("--log-every", type=int, default=1)
    p.add_argument("--ckpt-every", type=int, default=5)
    p.add_argument("--lr", type=float, default=0.02)
    p.add_argument("--noise", type=float, default=0.05)
    p.add_argument("--sleep", type=float, default=0.0)
    p.add_argument("--freeze-epoch", type=int, default=None)
    p.add_argument("--die-at", type=int, default=None)
    p.add_argument("--signal-at", default=None, help="step<N>, validation or picture")
    p.add_argument("--signal", default="SIGTERM", help="SIGTERM or SIGINT")
    p.add_argument("--signal-count", type=int, default=1)
    return p


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    torch.set_num_threads(1)
    task, train_set, val_set, cfg = build(args)
    run_dir = pathlib.Path(args.run_dir)
    try:
        trainer = Trainer(task, train_set, val_set, cfg.train, run_dir, config=cfg, preset="toy")
        if args.per_rank_run_dir:
            trainer.run_dir = run_dir / f"rank{trainer.dist.rank}"
        try:
            result = trainer.fit(resume=args.resume)
        except StopRequested as stop:  # as a recipe's command line reports it
            print(stop, file=sys.stderr)
            sys.exit(stop.exit_code)
        if args.dump_dir:
            dump = pathlib.Path(args.dump_dir)
            dump.mkdir(parents=True, exist_ok=True)
            torch.save(
                {
                    "params": task.state_dict(),
                    "seen": task.seen,
                    "step": result.step,
                    "rank": get_rank(),
                },
                dump / f"rank{get_rank()}.pt",
            )
    finally:
        teardown_distributed()


if __name__ == "__main__":
    main()
    sys.exit(0)
