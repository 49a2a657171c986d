"""Training CAPE: the generator/discriminator alternation, the learning-rate schedule, logs,
checkpoints that resume bit-identically (at epoch ends and mid-epoch, every N steps or M
minutes), data-parallel training over several processes (``torch.distributed``, launched by
``torchrun``) and a guard against divergence. Taught in
``notebooks/05_training_and_evaluation.ipynb``.

Shapes (B = global batch, b = one process's share of it, N = body vertices, M = frames):

* the data: ``ClothingData`` with ``disp`` (M, N, 3), ``rot`` (M, 126), ``clo_label`` (M, 4);
* each step takes a batch ``disp`` (b, N, 3), ``rot`` (b, 126), ``clo`` (b, 4); the generator
  returns the reconstruction (b, N, 3) and μ, log σ² (b, nz); the discriminator (b, n_patches)
  logits.

One counter drives the loop, as nanoGPT's ``iter_num``: ``step`` (optimiser steps taken). The
epoch is ``step // steps_per_epoch``, the batch within it ``step % steps_per_epoch``; the order of
an epoch's frames comes from a generator seeded by ``(seed, epoch)``, so any step's batch is known
from the step alone.

Randomness, all of it explicit: the initial weights are drawn under ``torch.random.fork_rng``
from ``torch.manual_seed(seed)`` (the caller's global RNG is left as it was); the
re-parameterisation's ε comes from the trainer's own ``generator`` (a CPU ``torch.Generator``
seeded by ``seed``, saved in every checkpoint); the trainer never reseeds or reads the global RNGs.

A minimal run::

    from cape_lite import config
    from cape_lite.data import splits, synthcape
    from cape_lite.train import checkpoint
    from cape_lite.train.trainer import Trainer
    data = synthcape.load_sample()
    idx = splits.split(data)
    trainer = Trainer(config.model_config("ci"), config.train_config("ci"), data, idx["train"],
                            "runs/ci", val_idx=idx["test"])
    history = trainer.fit()                      # …/log.csv, …/checkpoint.pt
    cape, info = checkpoint.load_checkpoint("runs/ci/checkpoint.pt")

Several processes: ``torchrun --nproc-per-node 2 -m cape_lite train ...`` (the CLI calls
:func:`init_distributed`); a Trainer built after ``torch.distributed.init_process_group`` trains
its share of every global batch (see :class:`Trainer`).
"""
from __future__ import annotations

import contextlib
import io
import math
import time
from pathlib import Path

import numpy as np
import torch

from tqdm.auto import tqdm

from .._io import atomic_write, write_csv_rows
from ..body.smpl import load_body_cached
from .checkpoint import CHECKPOINT_NAME, check_resumable, read_checkpoint, restore_training, training_state
from ..config import ModelConfig, TrainConfig, device as default_device
from ..data.datasets import check_data_body, frame_indices
from .distributed import DistributedError, Ranks, init_distributed, world  # noqa: F401 (re-exported)
from ..mesh.geometry import mesh_edges
from ..nn.model import CAPE, PatchDiscriminator, clothed_region_mask
from .pose_refit import DEFAULT_ALPHAS, refit_pose_blend, refit_state, report_from_state, with_refit
from .state import TrainState, new_epoch_acc
from .steps import DiscriminatorStep, GeneratorStep, StepContext, discriminator_update, generator_update

__all__ = ["Trainer", "TrainingDiverged", "DistributedError", "LOG_NAME", "init_distributed", "world"]

LOG_NAME = "log.csv"


class TrainingDiverged(RuntimeError):
    """A loss became NaN or infinite (the message names the epoch, the step and the term)."""


# --------------------------------------------------------------------------------------
# the trainer
# --------------------------------------------------------------------------------------

class Trainer:
    """Trains a :class:`~cape_lite.nn.model.CAPE` (and its :class:`~cape_lite.nn.model.PatchDiscriminator`
    when ``model_config.discriminator``) on the frames ``train_idx`` of ``data``. Taught in
    ``notebooks/05_training_and_evaluation.ipynb``.

    Each step: the discriminator learns to tell the real batch ``disp`` (B, N, 3) from the detached
    reconstruction (Eq. 8), then the generator minimises Eq. 9 with the discriminator's logits of
    its reconstruction. The losses count the clothed region only (``clothed_region_mask``).

    Writes into ``out_dir``: ``log.csv`` (a row per epoch: epoch, step, the loss terms averaged
    over the epoch, ``val_recon_mm`` when ``val_idx`` is given, the learning rates, seconds, and
    ``complete`` = 0 for a last epoch cut short by ``max_steps``), ``checkpoint.pt`` (every
    ``checkpoint_every`` epochs, every ``checkpoint_every_steps`` steps, every
    ``checkpoint_every_minutes`` minutes and at the end) and TensorBoard events under ``tb/`` when
    TensorBoard is installed.

    ``callbacks``: callables ``cb(trainer, row)`` run after every epoch, once its checkpoint (if
    due) is written; an exception there stops training and the checkpoint stays valid.

    ``val_recon_mm``: the mean per-vertex Euclidean error (mm) over the clothed region of the
    reconstructions (z = μ) of the ``val_idx`` frames.

    Seeds: ``train_config.seed`` alone decides the initial weights (drawn under a forked global
    RNG, which is restored afterwards), the order of every epoch and the ε of every step (the
    trainer's ``generator``); two fresh runs with the same seed are identical whatever else the
    program draws, and a resumed run continues bit-identically (promised on CPU).

    Data-parallel: built in every process after ``torch.distributed.init_process_group``, each of
    the ``world_size`` processes takes its contiguous share of every global batch of
    ``batch_size`` frames (frames, not sequences: CAPE's frames are independent samples, and
    cutting each global batch keeps the run the same as one process's, to float rounding);
    gradients are averaged by DDP over both networks, the logged losses over all processes. Rank
    0 writes the checkpoint (holding every rank's RNG state) and the log; a resumption must use
    the same number of processes (a clear CheckpointError otherwise).

    ``device``: default ``config.device()`` (CUDA when available; under NCCL the process's GPU).
    """

    def __init__(self, model_config: ModelConfig, train_config: TrainConfig, data, train_idx, out_dir, *,
                 val_idx=None, device=None, progress: bool = True, callbacks=()):
        if not isinstance(model_config, ModelConfig):
            raise TypeError(f"model_config must be a model.ModelConfig, got {type(model_config).__name__}")
        if not isinstance(train_config, TrainConfig):
            raise TypeError(f"train_config must be a train.TrainConfig, got {type(train_config).__name__}")
        self.model_config, self.train_config = model_config, train_config
        self.refitted = self.refit_report = None  # the closed-form blend shapes, after fit (pose_refit_rank)
        self.data, self.out_dir = data, Path(out_dir)
        rank, world_size = world()
        if device is None and world_size > 1 and torch.cuda.is_available():
            device = torch.device("cuda", torch.cuda.current_device())
        self.device = torch.device(device) if device is not None else default_device()
        self.ranks = Ranks(rank, world_size, self.device, lost=self._peer_lost)
        self.rank, self.world_size = rank, world_size
        self.progress, self.callbacks = progress and self.rank == 0, tuple(callbacks)
        self.body = body = load_body_cached(model_config.body)
        check_data_body(data, body)
        self.train_idx = self._indices(train_idx, "train_idx")
        if len(self.train_idx) == 0:
            raise ValueError("train_idx is empty: nothing to train on")
        self.val_idx = None if val_idx is None else self._indices(val_idx, "val_idx")
        tc = train_config
        self.steps_per_epoch = math.ceil(len(self.train_idx) / tc.batch_size)
        last = len(self.train_idx) - (self.steps_per_epoch - 1) * tc.batch_size
        if min(last, tc.batch_size) < self.world_size:
            raise ValueError(f"{self.world_size} processes cannot share a batch of {min(last, tc.batch_size)} frames "
                             f"({len(self.train_idx)} training frames in batches of {tc.batch_size}): every global "
                             f"batch needs at least one frame per process; choose another batch_size")
        if tc.amp and self.device.type == "cuda" and not torch.cuda.is_bf16_supported():
            raise ValueError("amp=True needs bf16 on the GPU, which this one lacks: train with amp=False")

        # the initial weights depend on the seed only, and leave the caller's global RNG alone
        with torch.random.fork_rng(devices=[]):
            torch.random.default_generator.manual_seed(int(tc.seed))
            G = CAPE(model_config)
            # with disc_shared_condition D reads G's condition networks (by reference; G alone trains them)
            D = PatchDiscriminator(model_config, condition_nets=G.cond if model_config.disc_shared_condition else None) \
                if model_config.discriminator else None
        G.set_normalization(data.disp[self.train_idx])  # the training frames' statistics only
        self._covered = None  # the coverage output's targets (ModelConfig.coverage)
        if model_config.coverage:
            if getattr(data, "covered", None) is None:
                raise ValueError("a model with a coverage output (ModelConfig.coverage=True) trains on the data's "
                                 "covered masks (M, N); this dataset has none")
            self._covered = torch.from_numpy(np.ascontiguousarray(data.covered, dtype=np.float32))
            G.set_coverage_prior(data.covered[self.train_idx])
        G = G.to(self.device)
        D = D.to(self.device) if D is not None else None
        params = G.parameters()
        if tc.pose_refit_rank and not model_config.conditional:  # refuse now, not after the last step
            raise ValueError("pose_refit_rank needs a conditional model (its blend shapes read the pose condition)")
        if tc.pose_refit_rank and (model_config.pose_local or model_config.coverage):
            raise ValueError("pose_refit_rank refits global blend shapes of an ungated decoder: a model with local pose "
                             "correctives (pose_local) or a coverage output trains with pose_refit_rank=0")
        if tc.blend_weight_decay > 0:  # a group of its own only then: older runs' optimiser states keep one group
            if not model_config.pose_blend:
                raise ValueError("blend_weight_decay needs a model with pose blend shapes (ModelConfig.pose_blend > 0)")
            is_blend = lambda n: n.startswith(("blend_in.", "blend_out."))  # noqa: E731
            params = [{"params": [p for n, p in G.named_parameters() if not is_blend(n)]},
                      {"params": [p for n, p in G.named_parameters() if is_blend(n)],
                       "weight_decay": tc.weight_decay + tc.blend_weight_decay}]
        opt = self._make_optimizer(params, tc.lr)
        d_opt = self._make_optimizer(D.parameters(), tc.disc_lr) if D is not None else None
        decay = lambda o: torch.optim.lr_scheduler.ExponentialLR(o, gamma=tc.lr_decay) if o is not None else None  # noqa: E731
        #: the run's state — what the checkpoint saves; the ε of the re-parameterisation come from
        #: its generator, one draw per global batch, the same in every process
        self.state = TrainState(G, D, opt, decay(opt), d_opt, decay(d_opt), torch.Generator().manual_seed(int(tc.seed)))
        mask = torch.as_tensor(clothed_region_mask(body), dtype=torch.bool)
        edges = torch.as_tensor(mesh_edges(body.faces), dtype=torch.long)
        # the loss drops edges leaving the region each call; doing it once here saves that work
        self.ctx = StepContext(model_config, tc, mask.to(self.device), edges[mask[edges].all(1)].to(self.device),
                               self.ranks.wrap(GeneratorStep(G), tc.compile),
                               self.ranks.wrap(DiscriminatorStep(D), tc.compile) if D is not None else None,
                               self.ranks, self._autocast)
        self.mask, self.edges = self.ctx.mask, self.ctx.edges
        # zero-copy views of the data: batches are gathered from them, then moved to the device
        self._arrays = tuple(torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))
                             for a in (data.disp, data.rot, data.clo_label))
        self._order = (None, None)
        self._groups = self._partner_groups() if tc.cross_frame > 0 else None
        self._saved_step, self._last_save = None, time.monotonic()  # the checkpoint's step, when written
        # a second fresh fit() must start from these, not from the weights the first one left
        # (serialised: deepcopy cannot copy the sparse CSR sampling matrices)
        self._initial = io.BytesIO()
        torch.save(self.state.nets(), self._initial)

    # the state's parts under their familiar names (trainer.model, trainer.step, …)
    model = property(lambda self: self.state.model)
    discriminator = property(lambda self: self.state.discriminator)
    optimizer = property(lambda self: self.state.optimizer)
    disc_optimizer = property(lambda self: self.state.disc_optimizer)
    scheduler = property(lambda self: self.state.scheduler)
    disc_scheduler = property(lambda self: self.state.disc_scheduler)
    generator = property(lambda self: self.state.generator)
    step = property(lambda self: self.state.step)
    history = property(lambda self: self.state.history)

    # ---- set-up ----
    def _indices(self, idx, name) -> np.ndarray:
        return frame_indices(self.data, idx, name)

    def _make_optimizer(self, params, lr):
        tc = self.train_config
        if tc.optimizer == "sgd":
            return torch.optim.SGD(params, lr=lr, momentum=tc.momentum, weight_decay=tc.weight_decay)
        return torch.optim.Adam(params, lr=lr, weight_decay=tc.weight_decay)

    @property
    def epoch(self) -> int:
        """Epochs completed: ``step // steps_per_epoch``."""
        return self.step // self.steps_per_epoch

    @property
    def total_steps(self) -> int:
        """Where this run ends: ``epochs`` epochs, or ``max_steps`` when sooner."""
        tc = self.train_config
        end = tc.epochs * self.steps_per_epoch
        return end if tc.max_steps is None else min(end, tc.max_steps)

    @property
    def checkpoint_path(self) -> Path:
        return self.out_dir / CHECKPOINT_NAME

    @property
    def log_path(self) -> Path:
        return self.out_dir / LOG_NAME

    def _epoch_batches(self, epoch: int) -> list:
        """The epoch's global batches of frame indices, from a generator seeded by (seed, epoch)
        alone, so a resumed run sees the same order without replaying earlier epochs."""
        if self._order[0] != epoch:
            rng = np.random.default_rng([int(self.train_config.seed), int(epoch)])
            order = self.train_idx[rng.permutation(len(self.train_idx))]
            bs = self.train_config.batch_size
            self._order = (epoch, [order[i:i + bs] for i in range(0, len(order), bs)])
        return self._order[1]

    def batch_at(self, step: int) -> np.ndarray:
        """The global batch (frame indices) of optimiser step ``step`` (0-based)."""
        epoch, b = divmod(int(step), self.steps_per_epoch)
        return self._epoch_batches(epoch)[b]

    def _partner_groups(self):
        """For cross-frame training: the training frames sorted by group (outfit or sequence), and
        for every frame of the data the start and size of its group's run among them."""
        tc, data = self.train_config, self.data
        if tc.cross_frame_group == "outfit" and getattr(data, "outfit_id", None) is not None:
            key = np.asarray(data.outfit_id, dtype=np.int64)
        else:  # no outfit ids recorded: a sequence is one garment in CAPE's data and SynthCAPE's
            key = np.asarray(data.seq_id, dtype=np.int64)
        order = self.train_idx[np.argsort(key[self.train_idx], kind="stable")]
        keys, start, count = np.unique(key[order], return_index=True, return_counts=True)
        pos = np.searchsorted(keys, key[self.train_idx])
        first, size = np.zeros(len(key), np.int64), np.zeros(len(key), np.int64)
        first[self.train_idx], size[self.train_idx] = start[pos], count[pos]
        return order, first, size

    def partners_at(self, idx, step: int) -> np.ndarray:
        """The frames whose codes the global batch ``idx`` is decoded from at optimiser step
        ``step``: each frame itself, or with probability ``cross_frame`` a training frame of its
        group drawn uniformly (itself included). From a generator seeded by (seed, step) alone:
        every process, and a resumed run, draws the same partners."""
        idx = np.asarray(idx)
        if self._groups is None:
            return idx
        order, first, size = self._groups
        rng = np.random.default_rng([int(self.train_config.seed), int(step), 0xC0DE])
        swap, u = rng.random(len(idx)) < self.train_config.cross_frame, rng.random(len(idx))
        if (size[idx] == 0).any():
            raise ValueError("cross-frame training draws partners among the training frames: every frame of the "
                             "batch must be one of train_idx")
        other = order[first[idx] + np.minimum((u * size[idx]).astype(np.int64), size[idx] - 1)]
        return np.where(swap, other, idx)

    def _batch_tensors(self, idx):
        t = torch.from_numpy(np.asarray(idx))
        cuda = self.device.type == "cuda"
        # pinned host memory lets the copies overlap the GPU's work (non_blocking)
        return tuple((a[t].pin_memory() if cuda else a[t]).to(self.device, non_blocking=True) for a in self._arrays)

    def _autocast(self):
        if self.train_config.amp and self.device.type == "cuda":
            return torch.autocast("cuda", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    # ---- one step ----
    def _peer_lost(self, e, what) -> DistributedError:
        ck = f"{self.checkpoint_path} (step {self._saved_step})" if self._saved_step is not None else \
            f"{self.checkpoint_path}, if one was written"
        return DistributedError(
            f"rank {self.rank} of {self.world_size}: {what} failed at step {self.step + 1}: another process of the "
            f"run probably died or lost the network ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}). "
            f"The last checkpoint is {ck}: relaunch the same {self.world_size} processes with --resume")

    def _guard(self, values: dict, epoch: int):
        bad = [k for k, v in values.items() if not math.isfinite(v)]
        if bad:
            k = bad[0]
            raise TrainingDiverged(f"training diverged at epoch {epoch + 1}, step {self.step + 1}: the loss term "
                                   f"{k!r} is {values[k]} (all terms: {values}); the last checkpoint "
                                   f"{self.checkpoint_path} is untouched. Check the data for NaN/inf or lower the "
                                   "learning rate")

    def train_step(self, idx, epoch: int | None = None, *, generator: torch.Generator | None = None) -> dict:
        """One discriminator + one generator update on the global batch of frames ``idx`` (B,)
        (each process takes its share); returns the loss terms as floats, the means over the whole
        batch. ε (B, nz) is drawn from ``generator`` (default the trainer's ``generator``). Raises
        TrainingDiverged before any update a non-finite loss would make."""
        return self._step(idx, epoch, generator, vote=False)[0]

    def _step(self, idx, epoch, generator, vote: bool) -> tuple:
        """train_step, and the sum over the processes of their ``vote`` (added to the losses'
        collective: rank 0 tells the others that a checkpoint is due at no extra cost)."""
        st, ctx = self.state, self.ctx
        G, D = st.model, st.discriminator
        epoch = self.epoch if epoch is None else epoch
        gen = st.generator if generator is None else generator
        guard = lambda values: self._guard(values, epoch)  # noqa: E731
        idx = np.asarray(idx)
        local, start = self.ranks.shard(idx)
        # the shares' losses are means over b frames; weighted by b·W/B, DDP's mean of the
        # gradients is the gradient of the mean over the global batch (b = B/W: weight 1)
        weight = len(local) * self.world_size / len(idx)
        share = len(local) / len(idx)
        disp, rot, clo = self._batch_tensors(local)
        enc_disp = enc_rot = None
        if self._groups is not None:  # cross-frame training: codes from partner frames
            src = self.partners_at(idx, self.step)[start:start + len(local)]
            enc_disp, enc_rot, _ = self._batch_tensors(src)
        eps = None
        if self.model_config.variational:
            eps = torch.randn(len(idx), self.model_config.nz, generator=gen)[start:start + len(local)]
            eps = eps.to(self.device, non_blocking=True)
        G.train()
        with self._autocast():
            recon, mu, logvar = ctx.g_step(disp, rot, clo, eps, enc_disp, enc_rot)
        coverage_logits = covered = None
        if self._covered is not None:
            recon, coverage_logits = recon
            covered = self._covered[torch.from_numpy(np.asarray(local))].to(self.device, non_blocking=True)
        recon = recon.float()
        out, fake_logits = {}, None
        if D is not None:
            out["disc"] = discriminator_update(st, ctx, G.normalize(disp), G.normalize(recon.detach()), rot, clo,
                                               weight, share, guard)
            # the generator's step needs gradients through D, not of D's own weights (the bare
            # network, not DDP's wrapper: D's weights get no gradient here to average)
            D.requires_grad_(False)
            with self._autocast():
                fake_logits = D(G.normalize(recon), rot, clo).float()
        values, due = generator_update(st, ctx, recon, disp, mu, logvar, fake_logits, weight, share, vote, guard,
                                       coverage_logits, covered)
        if D is not None:
            D.requires_grad_(True)
        return {**values, **out}, due

    def validate(self, idx=None, model=None) -> float:
        """Mean per-vertex Euclidean reconstruction error (mm) over the clothed region of the frames
        ``idx`` (default ``val_idx``), with z = μ (eval mode: consumes no random numbers), of the
        trained generator or of ``model`` (e.g. :attr:`final_model`). Under several processes each
        takes a share of the frames and the sums are added."""
        idx = self.val_idx if idx is None else self._indices(idx, "idx")
        if idx is None or len(idx) == 0:
            raise ValueError("validate needs frames: pass val_idx to the Trainer or idx here")
        return self._held_out_pass(idx, model, discriminator=False)[0]

    def discriminator_accuracy(self, idx=None) -> float:
        """The discriminator's accuracy at telling real patches from generated ones on the frames
        ``idx`` (default ``val_idx``): each frame's patches real, its reconstruction's (z = μ)
        patches generated, a logit > 0 read as 'real'; 0.5 is chance. Eval mode: consumes no
        random numbers."""
        idx = self.val_idx if idx is None else self._indices(idx, "idx")
        if self.discriminator is None:
            raise ValueError("this model has no discriminator (discriminator=False)")
        if idx is None or len(idx) == 0:
            raise ValueError("discriminator_accuracy needs frames: pass val_idx to the Trainer or idx here")
        return self._held_out_pass(idx, None, discriminator=True)[1]

    @torch.no_grad()
    def _held_out_pass(self, idx, model, discriminator: bool) -> tuple:
        """(:meth:`validate`'s error, :meth:`discriminator_accuracy`'s accuracy or None) from one
        reconstruction of each frame: an epoch's row needs both, and the reconstruction is most of
        the cost of each."""
        idx = self.ranks.shard(idx)[0]
        G = self.model if model is None else model
        D = self.discriminator if discriminator else None
        was_g, was_d = G.training, D.training if D is not None else None
        G.eval()
        if D is not None:
            D.eval()
        sums = torch.zeros(4, dtype=torch.float64)   # error (mm), vertices, right, patches
        bs = self.train_config.batch_size
        try:
            for i in range(0, len(idx), bs):
                disp, rot, clo = self._batch_tensors(idx[i:i + bs])
                recon = G(disp, rot, clo)[0]
                err = (recon - disp)[:, self.mask].norm(dim=-1)
                sums[0] += float(err.sum()) * 1000.0
                sums[1] += err.numel()
                if D is not None:
                    real_l, fake_l = D(G.normalize(disp), rot, clo), D(G.normalize(recon), rot, clo)
                    sums[2] += float((real_l > 0).sum() + (fake_l <= 0).sum())
                    sums[3] += real_l.numel() + fake_l.numel()
        finally:
            G.train(was_g)
            if D is not None:
                D.train(was_d)
        if self.world_size > 1:
            sums = self.ranks.all_reduce(sums, "the validation's sums")
        err_mm, count, right, patches = sums.tolist()
        return err_mm / count, (right / patches if D is not None else None)

    def save_checkpoint(self) -> Path:
        """Write ``out_dir/checkpoint.pt`` atomically (the previous one survives an interruption);
        under several processes every rank must call it (the RNG states are gathered) and rank 0
        writes."""
        state = training_state(self.state, self.run_record(), self.ranks.rng_states(self.state.generator))
        self._saved_step, self._last_save = self.step, time.monotonic()
        if self.rank != 0:
            return self.checkpoint_path
        return atomic_write(self.checkpoint_path, lambda f: torch.save(state, f))

    def run_record(self) -> dict:
        """What identifies this run in its checkpoint (a resumption must match it): the configs,
        the data, frames and body, the number of processes and the epoch length."""
        return {"model_config": self.model_config, "train_config": self.train_config, "data": self.data,
                "train_idx": self.train_idx, "body": self.body, "world_size": self.world_size,
                "steps_per_epoch": self.steps_per_epoch}

    def _fresh(self):
        self._initial.seek(0)
        self.state.load_nets(torch.load(self._initial, map_location=self.device, weights_only=True))
        self.state.generator.manual_seed(int(self.train_config.seed))
        self.state.step, self.state.history, self.state.epoch_acc, self._saved_step = 0, [], new_epoch_acc(), None

    def _row(self, epoch: int, complete: bool) -> dict:
        acc = self.state.epoch_acc
        row = {"epoch": epoch + 1, "step": self.step, "complete": int(complete)}
        row.update({k: v / max(acc["n"], 1) for k, v in acc["terms"].items()})
        if self.val_idx is not None and len(self.val_idx):
            row["val_recon_mm"], acc_d = self._held_out_pass(self.val_idx, None, self.discriminator is not None)
            if acc_d is not None:
                row["disc_acc"] = acc_d
        row["lr"] = self.optimizer.param_groups[0]["lr"]
        if self.disc_optimizer is not None:
            row["disc_lr"] = self.disc_optimizer.param_groups[0]["lr"]
        row["seconds"] = acc["seconds"]
        return row

    def _due(self) -> bool:
        """Rank 0's answer to: is a mid-epoch checkpoint due after this step (every N steps or M
        minutes)? The other ranks follow rank 0's vote (summed with the losses)."""
        tc = self.train_config
        if tc.checkpoint_every_steps and (self.step + 1) % tc.checkpoint_every_steps == 0:
            return True
        return bool(tc.checkpoint_every_minutes) and self.rank == 0 and \
            time.monotonic() - self._last_save >= 60.0 * tc.checkpoint_every_minutes

    # ---- the loop ----
    def fit(self, resume: bool = False) -> list:
        """Train until ``epochs`` (or ``max_steps``); returns the history, a dict per epoch (the
        rows of log.csv). ``resume=True`` continues from ``out_dir/checkpoint.pt`` when it exists
        (bit-identical to an uninterrupted run on CPU, from an epoch's end or from mid-epoch) and
        refuses one made for another model config, train config (``epochs``, ``max_steps`` and
        the checkpoint intervals excepted), dataset, frames, body or number of processes; without
        a checkpoint it starts afresh. ``resume=False`` starts afresh and overwrites the
        checkpoint and log."""
        self._saved_step = None
        if resume and self.checkpoint_path.exists():
            ck = read_checkpoint(self.checkpoint_path)
            check_resumable(ck, self.checkpoint_path, self.model_config, self.train_config, self.data,
                            self.train_idx, self.body, world_size=self.world_size)
            restore_training(self.state, ck, self.rank, self.checkpoint_path)
            self._saved_step = self.step
        else:
            self._fresh()
        self._last_save = time.monotonic()
        if self.rank == 0:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        writer = self._tensorboard() if self.rank == 0 else None
        end, n = self.total_steps, self.steps_per_epoch
        bar = tqdm(total=max(0, end - self.step), desc="training", unit="step", disable=not self.progress)
        l1_mm = 1000.0 * self.model.scale_m  # the losses are in units of the data's std
        try:
            while self.step < end:
                epoch, b = divmod(self.step, n)
                if self.history and not self.history[-1].get("complete", 1):
                    self.history.pop()  # the cut-short epoch's row is replaced once the epoch goes on
                if b == 0:
                    self.state.epoch_acc = new_epoch_acc()
                idx = self.batch_at(self.step)
                t0 = time.perf_counter()
                try:
                    values, due = self._step(idx, epoch, None, vote=self._due())
                except (TrainingDiverged, DistributedError):
                    raise
                except RuntimeError as e:  # DDP's gradient average inside backward()
                    if self.world_size > 1:
                        raise self._peer_lost(e, "a collective of the training step") from e
                    raise
                self.state.step += 1
                acc = self.state.epoch_acc
                acc["terms"] = {k: acc["terms"].get(k, 0.0) + v * len(idx) for k, v in values.items()}
                acc["n"] += len(idx)
                acc["seconds"] += time.perf_counter() - t0
                if writer is not None:
                    for k, v in values.items():
                        writer.add_scalar(f"train_step/{k}", v, self.step)
                bar.update(1)
                bar.set_postfix(epoch=epoch + 1, total=f"{values['total']:.4g}", l1_mm=f"{values['recon'] * l1_mm:.2f}")
                if self.step % n == 0:
                    self._end_epoch(epoch, writer, due)
                elif self.step == end:
                    # cut short by max_steps: the log gets the epoch so far, the checkpoint where it stopped
                    self.history.append(self._row(epoch, complete=False))
                    if self.rank == 0:
                        write_csv_rows(self.log_path, self.history)
                    self.save_checkpoint()
                elif due:
                    self.save_checkpoint()
            if self._saved_step is None:
                # resumed at or past the end: nothing trained, but leave a checkpoint in place
                self.save_checkpoint()
        finally:
            bar.close()
            if writer is not None:
                writer.close()
        self.refitted, self.refit_report = None, None
        if self.train_config.pose_refit_rank and self.step == self.total_steps:
            self._pose_refit()
        return self.history

    @property
    def final_model(self) -> CAPE:
        """The generator network this run yields: after :meth:`fit` with ``pose_refit_rank``, the one whose
        blend shapes were fitted in closed form (train/pose_refit.py; ``refit_report`` says how),
        else :attr:`model` — what :func:`~cape_lite.train.checkpoint.load_checkpoint` returns."""
        return self.refitted if self.refitted is not None else self.model

    def _pose_refit(self):
        """Fit the blend shapes to the finished run and store them in its checkpoint (atomically,
        beside the trained weights); a checkpoint that already holds this refit of these weights
        (the same rank and step: a finished run resumed) is reused. Under several processes every
        rank takes part (each encodes a share of the frames and cross-validates a share of the
        folds: pose_refit.py) and gets the refitted generator; rank 0 decides the reuse and writes."""
        rank = int(self.train_config.pose_refit_rank)
        recipe = {"alphas": [float(a) for a in DEFAULT_ALPHAS], "folds": 4, "seed": int(self.train_config.seed)}
        G, ck, reuse = self.model, None, 0.0
        if self.rank == 0:
            ck = read_checkpoint(self.checkpoint_path)
            old = ck.get("pose_refit")
            # a stored refit of these weights at this rank is reused (one stored before the recipe was
            # recorded was made with this one)
            reuse = float(old is not None and int(old.get("rank", -1)) == rank
                          and int(old.get("step", -1)) == self.step and old.get("recipe", recipe) == recipe)
        if self.world_size > 1:   # rank 0's answer; the collective also waits for its checkpoint write
            reuse = float(self.ranks.all_reduce(torch.tensor([reuse], dtype=torch.float64), "the pose refit's reuse vote")[0])
        if reuse:
            old = (ck if ck is not None else read_checkpoint(self.checkpoint_path))["pose_refit"]
            self.refitted, self.refit_report = with_refit(G, old).eval(), report_from_state(old)
        else:
            t0 = time.perf_counter()
            self.refitted, self.refit_report = refit_pose_blend(G, self.data, self.train_idx, rank=rank,
                                                                alphas=recipe["alphas"], folds=recipe["folds"],
                                                                seed=recipe["seed"], ranks=self.ranks)
            self.refit_report["seconds"] = time.perf_counter() - t0
            if self.val_idx is not None and len(self.val_idx):
                self.refit_report["val_recon_mm"] = self.validate(model=self.refitted)
        if self.rank != 0:
            return
        # the stored run config says the stage was run (a resumable field: the run's identity is unchanged)
        stated = dict(ck["train_config"]).get("pose_refit_rank") == rank
        ck["train_config"] = {**ck["train_config"], "pose_refit_rank": rank}
        if not reuse:
            ck["pose_refit"] = refit_state(self.refitted, self.refit_report, self.step, recipe)
        if not (reuse and stated):
            atomic_write(self.checkpoint_path, lambda f: torch.save(ck, f))

    def _end_epoch(self, epoch: int, writer, due: bool):
        tc = self.train_config
        row = self._row(epoch, complete=True)
        self.history.append(row)
        self.state.end_epoch()
        if self.rank == 0:
            write_csv_rows(self.log_path, self.history)
        if writer is not None:
            for k, v in row.items():
                if k not in ("epoch", "step", "complete"):
                    writer.add_scalar(f"epoch/{k}", v, self.epoch)
        if due or self.step == self.total_steps or self.epoch % tc.checkpoint_every == 0:
            self.save_checkpoint()
        for cb in self.callbacks:
            cb(self, row)

    def _tensorboard(self):
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # TensorBoard is optional; log.csv has everything
            return None
        try:
            return SummaryWriter(str(self.out_dir / "tb"))
        except Exception:
            return None
