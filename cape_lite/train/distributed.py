"""Processes of a data-parallel run (``torch.distributed``): which one this is, joining the
group ``torchrun`` describes, and the error a dead peer becomes. Used by
:class:`cape_lite.train.trainer.Trainer` and ``python -m cape_lite train``; taught in
``notebooks/05_training_and_evaluation.ipynb``.

Launch: ``torchrun --nproc-per-node N -m cape_lite train ...`` on one machine; on several,
``torchrun --nnodes M --nproc-per-node N --rdzv-backend c10d --rdzv-endpoint HOST:PORT -m cape_lite
train ...`` on each (the run folder on a filesystem every node sees).
"""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Callable

import numpy as np
import torch
from torch import nn

__all__ = ["DistributedError", "Ranks", "world", "init_distributed"]


class DistributedError(RuntimeError):
    """A collective of a data-parallel run failed: another process died or the network went down
    (the message names this rank, the step and the last checkpoint to resume from)."""


# --------------------------------------------------------------------------------------
# processes
# --------------------------------------------------------------------------------------

def world() -> tuple:
    """(rank, world size) of this process: (0, 1) unless ``torch.distributed`` is initialised."""
    import torch.distributed as dist
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_distributed(backend: str | None = None, timeout_s: float | None = None) -> tuple:
    """Join the process group that ``torchrun`` describes in the environment (RANK, WORLD_SIZE,
    MASTER_ADDR, MASTER_PORT, LOCAL_RANK). ``backend``: default NCCL on CUDA, gloo on CPU;
    ``timeout_s``: how long a collective waits for a silent peer (default
    ``$CAPE_LITE_DIST_TIMEOUT`` or 600 s; a peer that dies is noticed at once). Returns
    (rank, world size, the device this process trains on). A single process (no WORLD_SIZE, or
    1) joins nothing and returns (0, 1, None)."""
    import torch.distributed as dist
    n = int(os.environ.get("WORLD_SIZE", "1"))
    if n <= 1:
        return 0, 1, None
    if not dist.is_available():
        raise RuntimeError("WORLD_SIZE > 1 but this torch was built without torch.distributed")
    cuda = torch.cuda.is_available()
    backend = backend or ("nccl" if cuda else "gloo")
    timeout_s = float(timeout_s or os.environ.get("CAPE_LITE_DIST_TIMEOUT", 600))
    local = int(os.environ.get("LOCAL_RANK", os.environ.get("RANK", "0")))
    dev = None
    if cuda and backend == "nccl":
        dev = torch.device("cuda", local % torch.cuda.device_count())
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group(backend, timeout=timedelta(seconds=timeout_s))
    return dist.get_rank(), dist.get_world_size(), dev


# --------------------------------------------------------------------------------------
# the trainer's side of a data-parallel run
# --------------------------------------------------------------------------------------

@dataclass
class Ranks:
    """This process's place in a data-parallel run, and what the trainer does differently when
    several processes train: each takes its share of a global batch, wraps its step modules in
    DDP, sums through collectives and gathers every rank's RNG state. A failed collective becomes
    the :class:`DistributedError` that ``lost(error, what)`` builds (the trainer's: it names the
    checkpoint to resume from)."""

    rank: int
    world_size: int
    device: torch.device
    lost: Callable = field(default=lambda e, what: DistributedError(f"{what} failed: {e}"))

    def wrap(self, module: nn.Module, compile=False) -> nn.Module:
        """DDP around a step module when several processes train; ``torch.compile`` when asked
        (``compile``: True for inductor, or a backend's name)."""
        if self.world_size > 1:
            from torch.nn.parallel import DistributedDataParallel as DDP
            with warnings.catch_warnings():
                # buffers (the data's normalisation, the sparse sampling matrices) are equal in every
                # process by construction and never change: no broadcast (gloo has no sparse CSR one)
                warnings.filterwarnings("ignore", category=FutureWarning, message=".*broadcast_buffers.*")
                module = DDP(module, device_ids=[self.device.index] if self.device.type == "cuda" else None,
                             broadcast_buffers=False)
        if compile:
            module = torch.compile(module, backend="inductor" if compile is True else compile)
        return module

    def shard(self, idx) -> tuple:
        """This process's contiguous share of a global batch and where it starts in it."""
        parts = np.array_split(np.asarray(idx), self.world_size)
        return parts[self.rank], sum(len(p) for p in parts[:self.rank])

    def all_reduce(self, t: torch.Tensor, what: str) -> torch.Tensor:
        """The sum of ``t`` over the processes (``t`` itself in a single process), on the CPU."""
        if self.world_size == 1:
            return t
        import torch.distributed as dist
        t = t.to(self.device)
        try:
            dist.all_reduce(t)
        except RuntimeError as e:
            raise self.lost(e, what) from e
        return t.cpu()

    def rng_states(self, generator: torch.Generator) -> list:
        """Every rank's RNG state (its ε generator), gathered to all ranks."""
        mine = {"generator": generator.get_state()}
        if self.world_size == 1:
            return [mine]
        import torch.distributed as dist
        states = [None] * self.world_size
        try:
            dist.all_gather_object(states, mine)
        except RuntimeError as e:
            raise self.lost(e, "gathering the RNG states for the checkpoint") from e
        return states
