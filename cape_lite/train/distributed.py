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
from datetime import timedelta

import numpy as np
import torch
from torch import nn

__all__ = ["DistributedError", "DataParallel", "world", "init_distributed"]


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

class DataParallel:
    """What :class:`cape_lite.train.trainer.Trainer` does differently when several processes train:
    each takes its share of a global batch, wraps its step modules in DDP, sums through
    collectives and gathers every rank's RNG state; a failed collective becomes a
    :class:`DistributedError` that names the checkpoint to resume from. Expects ``rank``,
    ``world_size``, ``device``, ``generator``, ``train_config``, ``checkpoint_path``, ``step``
    and ``_saved_step`` on the instance."""

    def _wrap(self, module: nn.Module):
        """DDP around a step module when several processes train; ``torch.compile`` when asked."""
        if self.world_size > 1:
            from torch.nn.parallel import DistributedDataParallel as DDP
            with warnings.catch_warnings():
                # buffers (the data's normalisation, the sparse sampling matrices) are equal in every
                # process by construction and never change: no broadcast (gloo has no sparse CSR one)
                warnings.filterwarnings("ignore", category=FutureWarning, message=".*broadcast_buffers.*")
                module = DDP(module, device_ids=[self.device.index] if self.device.type == "cuda" else None,
                             broadcast_buffers=False)
        c = self.train_config.compile
        if c:
            module = torch.compile(module, backend="inductor" if c is True else c)
        return module

    def _shard(self, idx) -> tuple:
        """This process's contiguous share of a global batch and where it starts in it."""
        parts = np.array_split(np.asarray(idx), self.world_size)
        return parts[self.rank], sum(len(p) for p in parts[:self.rank])

    def _all_reduce(self, t: torch.Tensor, what: str) -> torch.Tensor:
        if self.world_size == 1:
            return t
        import torch.distributed as dist
        t = t.to(self.device)
        try:
            dist.all_reduce(t)
        except RuntimeError as e:
            raise self._peer_lost(e, what) from e
        return t.cpu()

    def _peer_lost(self, e, what) -> DistributedError:
        ck = f"{self.checkpoint_path} (step {self._saved_step})" if self._saved_step is not None else \
            f"{self.checkpoint_path}, if one was written"
        return DistributedError(
            f"rank {self.rank} of {self.world_size}: {what} failed at step {self.step + 1}: another process of the "
            f"run probably died or lost the network ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}). "
            f"The last checkpoint is {ck}: relaunch the same {self.world_size} processes with --resume")

    def _rng_states(self) -> list:
        """Every rank's RNG state (the trainer's generator), gathered to all ranks."""
        mine = {"generator": self.generator.get_state()}
        if self.world_size == 1:
            return [mine]
        import torch.distributed as dist
        states = [None] * self.world_size
        try:
            dist.all_gather_object(states, mine)
        except RuntimeError as e:
            raise self._peer_lost(e, "gathering the RNG states for the checkpoint") from e
        return states
