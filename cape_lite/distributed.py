"""Processes of a data-parallel run (``torch.distributed``): which one this is, joining the
group ``torchrun`` describes, and the error a dead peer becomes. Used by
:class:`cape_lite.train.Trainer` and ``python -m cape_lite train``; taught in
``notebooks/05_training_and_evaluation.ipynb``.

Launch: ``torchrun --nproc-per-node N -m cape_lite train ...`` on one machine; on several,
``torchrun --nnodes M --nproc-per-node N --rdzv-backend c10d --rdzv-endpoint HOST:PORT -m cape_lite
train ...`` on each (the run folder on a filesystem every node sees).
"""
from __future__ import annotations

import os
from datetime import timedelta

import torch

__all__ = ["DistributedError", "world", "init_distributed"]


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
