"""A training run's state: what its checkpoint saves, and nothing else — nanoGPT's ``model``,
``optimizer`` and ``iter_num`` — held in one small object that the step functions
(:mod:`cape_lite.train.steps`) take and :mod:`cape_lite.train.checkpoint` writes and restores.
Taught in ``notebooks/05_training_and_evaluation.ipynb``."""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

__all__ = ["TrainState", "new_epoch_acc"]


def new_epoch_acc() -> dict:
    """The running sums of the epoch in progress (its row of the log is their mean)."""
    return {"n": 0, "seconds": 0.0, "terms": {}}


@dataclass
class TrainState:
    """The generator (and discriminator) with their optimisers and learning-rate schedulers, the
    generator of the re-parameterisation's ε, the optimiser step counter, the epochs' log rows
    and the running sums of the epoch in progress."""

    model: torch.nn.Module
    discriminator: torch.nn.Module | None
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    disc_optimizer: torch.optim.Optimizer | None
    disc_scheduler: torch.optim.lr_scheduler.LRScheduler | None
    generator: torch.Generator
    step: int = 0
    history: list = field(default_factory=list)
    epoch_acc: dict = field(default_factory=new_epoch_acc)

    def nets(self) -> dict:
        """The networks, optimisers and schedulers as state dicts (what a checkpoint stores)."""
        D = self.discriminator
        return {"model": self.model.state_dict(),
                "discriminator": None if D is None else D.state_dict(),
                "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                "disc_optimizer": None if D is None else self.disc_optimizer.state_dict(),
                "disc_scheduler": None if D is None else self.disc_scheduler.state_dict()}

    def load_nets(self, d: dict):
        """The inverse of :meth:`nets`."""
        self.model.load_state_dict(d["model"])
        self.optimizer.load_state_dict(d["optimizer"])
        self.scheduler.load_state_dict(d["scheduler"])
        if self.discriminator is not None:
            self.discriminator.load_state_dict(d["discriminator"])
            self.disc_optimizer.load_state_dict(d["disc_optimizer"])
            self.disc_scheduler.load_state_dict(d["disc_scheduler"])

    def end_epoch(self):
        """Step both learning-rate schedules and start the next epoch's sums."""
        self.scheduler.step()
        if self.disc_scheduler is not None:
            self.disc_scheduler.step()
        self.epoch_acc = new_epoch_acc()
