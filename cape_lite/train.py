"""Training CAPE: the generator/discriminator alternation, the learning-rate schedule, logs,
checkpoints that resume bit-identically, and a guard against divergence. Taught in
``notebooks/05_training_and_evaluation.ipynb``.

Shapes (B = batch, N = body vertices, M = frames in the dataset):

* the data: ``ClothingData`` with ``disp`` (M, N, 3), ``rot`` (M, 126), ``clo_label`` (M, 4);
* each step takes a batch ``disp`` (B, N, 3), ``rot`` (B, 126), ``clo`` (B, 4); the generator
  returns the reconstruction (B, N, 3) and μ, log σ² (B, nz); the discriminator (B, n_patches)
  logits.

A minimal run::

    from cape_lite import datasets, model, train
    data = datasets.load_sample()
    idx = datasets.split(data)
    trainer = train.Trainer(model.model_config("ci"), train.train_config("ci"), data, idx["train"],
                            "runs/ci", val_idx=idx["test"])
    history = trainer.fit()                      # …/log.csv, …/checkpoint.pt
    cape, info = train.load_checkpoint("runs/ci/checkpoint.pt")
"""
from __future__ import annotations

import csv
import io
import math
import time
from pathlib import Path

import numpy as np
import torch

from ._io import atomic_write, atomic_write_bytes
from .body import body_hash, load_body_cached
from .checkpoint import (CHECKPOINT_FORMAT, CHECKPOINT_NAME, CHECKPOINT_VERSION, CheckpointError, body_record,
                         check_resumable, dataset_hash, index_hash, read_checkpoint, rng_state, seed_all,
                         set_rng_state)
from .config import ModelConfig, TrainConfig, train_config
from .datasets import frame_indices
from .geometry import mesh_edges
from .losses import discriminator_gan_loss, generator_loss
from .model import CAPE, PatchDiscriminator, clothed_region_mask

__all__ = ["Trainer", "TrainingDiverged", "LOG_NAME"]

LOG_NAME = "log.csv"


class TrainingDiverged(RuntimeError):
    """A loss became NaN or infinite (the message names the epoch, the step and the term)."""


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------

def _check_data_body(data, body, what="the data"):
    """Refuse data made for another body than the network's: a clear ValueError."""
    if data.num_vertices != body.num_vertices:
        raise ValueError(f"{what} has {data.num_vertices} vertices per frame but the model config's body "
                         f"{body.name!r} has {body.num_vertices}: train on data packed for {body.name!r} "
                         "(or choose model_config(..., body=...) to match the data)")
    rec = (data.meta or {}).get("body") or {}
    if rec.get("name") not in (None, body.name):
        raise ValueError(f"{what} was made for body {rec['name']!r} but the model config's body is {body.name!r}")
    if rec.get("content_hash"):
        if rec["content_hash"] != body_hash(body):
            raise ValueError(f"{what} was made for another version of body {body.name!r} (its body hash "
                             f"{rec['content_hash'][:12]}… differs from the installed body's {body_hash(body)[:12]}…)")


def _write_csv(path: Path, rows: list):
    """The whole log, rewritten atomically: an interruption leaves the previous complete file."""
    keys = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow(r)
    atomic_write_bytes(path, buf.getvalue().encode())


# --------------------------------------------------------------------------------------
# the trainer
# --------------------------------------------------------------------------------------

class Trainer:
    """Trains a :class:`~cape_lite.model.CAPE` (and its :class:`~cape_lite.model.PatchDiscriminator`
    when ``model_config.discriminator``) on the frames ``train_idx`` of ``data``. Taught in
    ``notebooks/05_training_and_evaluation.ipynb``.

    Each step: the discriminator learns to tell the real batch ``disp`` (B, N, 3) from the detached
    reconstruction (Eq. 8), then the generator minimises Eq. 9 with the discriminator's logits of
    its reconstruction. The losses count the clothed region only (``clothed_region_mask``).

    Writes into ``out_dir``: ``log.csv`` (a row per epoch: epoch, step, the loss terms averaged
    over the epoch, ``val_recon_mm`` when ``val_idx`` is given, the learning rates, seconds, and
    ``complete`` = 0 for a last epoch cut short by ``max_steps``), ``checkpoint.pt`` (every
    ``checkpoint_every`` epochs and at the end) and TensorBoard events under ``tb/`` when
    TensorBoard is installed.

    ``callbacks``: callables ``cb(trainer, row)`` run after every epoch, once its checkpoint (if
    due) is written; an exception there stops training and the checkpoint stays valid.

    ``val_recon_mm``: the mean per-vertex Euclidean error (mm) over the clothed region of the
    reconstructions (z = μ) of the ``val_idx`` frames.

    ``device``: default ``config.device()`` (CUDA when available); bit-identical resumption is
    promised on CPU. The trainer owns the global RNGs (torch, numpy, random): it seeds them with
    ``seed`` before building the networks and at the start of a fresh ``fit``, because the
    re-parameterisation draws ε from torch's global generator.
    """

    def __init__(self, model_config: ModelConfig, train_config: TrainConfig, data, train_idx, out_dir, *,
                 val_idx=None, device=None, progress: bool = True, callbacks=()):
        if not isinstance(model_config, ModelConfig):
            raise TypeError(f"model_config must be a model.ModelConfig, got {type(model_config).__name__}")
        if not isinstance(train_config, TrainConfig):
            raise TypeError(f"train_config must be a train.TrainConfig, got {type(train_config).__name__}")
        self.model_config, self.train_config = model_config, train_config
        self.data, self.out_dir = data, Path(out_dir)
        from .config import device as default_device
        self.device = torch.device(device) if device is not None else default_device()
        self.progress, self.callbacks = progress, tuple(callbacks)
        self.body = body = load_body_cached(model_config.body)
        _check_data_body(data, body)
        self.train_idx = self._indices(train_idx, "train_idx")
        if len(self.train_idx) == 0:
            raise ValueError("train_idx is empty: nothing to train on")
        self.val_idx = None if val_idx is None else self._indices(val_idx, "val_idx")

        # the networks' initial weights depend on the seed only
        seed_all(train_config.seed)
        self.model = CAPE(model_config)
        self.model.set_normalization(data.disp[self.train_idx])  # the training frames' statistics only
        self.model = self.model.to(self.device)
        self.discriminator = PatchDiscriminator(model_config).to(self.device) if model_config.discriminator else None

        tc = train_config
        self.optimizer = self._make_optimizer(self.model.parameters(), tc.lr)
        self.scheduler = torch.optim.lr_scheduler.ExponentialLR(self.optimizer, gamma=tc.lr_decay)
        if self.discriminator is not None:
            self.disc_optimizer = self._make_optimizer(self.discriminator.parameters(), tc.disc_lr)
            self.disc_scheduler = torch.optim.lr_scheduler.ExponentialLR(self.disc_optimizer, gamma=tc.lr_decay)
        else:
            self.disc_optimizer = self.disc_scheduler = None

        mask = torch.as_tensor(clothed_region_mask(body), dtype=torch.bool)
        edges = torch.as_tensor(mesh_edges(body.faces), dtype=torch.long)
        # the loss drops edges leaving the region each call; doing it once here saves that work
        self.mask = mask.to(self.device)
        self.edges = edges[mask[edges].all(1)].to(self.device)
        # zero-copy views of the data: batches are gathered from them, then moved to the device
        self._disp = torch.from_numpy(np.ascontiguousarray(data.disp, dtype=np.float32))
        self._rot = torch.from_numpy(np.ascontiguousarray(data.rot, dtype=np.float32))
        self._clo = torch.from_numpy(np.ascontiguousarray(data.clo_label, dtype=np.float32))
        self.epoch, self.step, self.history = 0, 0, []
        self._batch, self._partial = 0, None
        # a second fresh fit() must start from these, not from the weights the first one left
        # (serialised: deepcopy cannot copy the sparse CSR sampling matrices)
        self._initial = io.BytesIO()
        torch.save(self._nets_state(), self._initial)

    # ---- set-up ----
    def _indices(self, idx, name) -> np.ndarray:
        return frame_indices(self.data, idx, name)

    def _make_optimizer(self, params, lr):
        tc = self.train_config
        if tc.optimizer == "sgd":
            return torch.optim.SGD(params, lr=lr, momentum=tc.momentum, weight_decay=tc.weight_decay)
        return torch.optim.Adam(params, lr=lr, weight_decay=tc.weight_decay)

    @property
    def checkpoint_path(self) -> Path:
        return self.out_dir / CHECKPOINT_NAME

    @property
    def log_path(self) -> Path:
        return self.out_dir / LOG_NAME

    def _epoch_batches(self, epoch: int) -> list:
        """The epoch's batches of frame indices, from a generator seeded by (seed, epoch) alone, so
        a resumed run sees the same order without replaying earlier epochs."""
        rng = np.random.default_rng([int(self.train_config.seed), int(epoch)])
        order = self.train_idx[rng.permutation(len(self.train_idx))]
        bs = self.train_config.batch_size
        return [order[i:i + bs] for i in range(0, len(order), bs)]

    def _batch_tensors(self, idx):
        t = torch.from_numpy(idx)
        return tuple(a[t].to(self.device, non_blocking=True) for a in (self._disp, self._rot, self._clo))

    # ---- one step ----
    def _guard(self, values: dict, epoch: int):
        bad = [k for k, v in values.items() if not math.isfinite(v)]
        if bad:
            k = bad[0]
            raise TrainingDiverged(f"training diverged at epoch {epoch + 1}, step {self.step + 1}: the loss term "
                                   f"{k!r} is {values[k]} (all terms: {values}); the last checkpoint "
                                   f"{self.checkpoint_path} is untouched. Check the data for NaN/inf or lower the "
                                   "learning rate")

    def train_step(self, idx, epoch: int) -> dict:
        """One discriminator + one generator update on the frames ``idx`` (B,); returns the loss
        terms as floats. Raises TrainingDiverged before any update a non-finite loss would make."""
        tc, G, D = self.train_config, self.model, self.discriminator
        disp, rot, clo = self._batch_tensors(idx)
        G.train()
        recon, mu, logvar = G(disp, rot, clo)
        out = {}
        if D is not None:
            D.train()
            D.requires_grad_(True)
            d_loss = discriminator_gan_loss(D(G.normalize(disp), rot, clo), D(G.normalize(recon.detach()), rot, clo))
            self._guard({"disc": d_loss.item()}, epoch)
            self.disc_optimizer.zero_grad(set_to_none=True)
            d_loss.backward()
            self.disc_optimizer.step()
            out["disc"] = d_loss.item()
            # the generator's step needs gradients through D, not of D's own weights
            D.requires_grad_(False)
            fake_logits = D(G.normalize(recon), rot, clo)
        else:
            fake_logits = None
        # the losses are taken on standardised displacements (units of the data's std, as the
        # release's normalised data): in metres an L1 of ~3e-3 would leave γ_kl·KL dominant and
        # collapse the posterior; the discriminator sees the same units
        terms = generator_loss(G.normalize(recon), G.normalize(disp), mu, logvar, self.edges, self.mask,
                               fake_logits=fake_logits, weights=tc.loss_weights)
        # one device sync for all terms
        values = dict(zip(terms, torch.stack([terms[k].detach() for k in terms]).tolist()))
        self._guard(values, epoch)
        self.optimizer.zero_grad(set_to_none=True)
        terms["total"].backward()
        self.optimizer.step()
        if D is not None:
            D.requires_grad_(True)
        return {**values, **out}

    @torch.no_grad()
    def validate(self, idx=None) -> float:
        """Mean per-vertex Euclidean reconstruction error (mm) over the clothed region of the frames
        ``idx`` (default ``val_idx``), with z = μ (eval mode: consumes no random numbers)."""
        idx = self.val_idx if idx is None else self._indices(idx, "idx")
        if idx is None or len(idx) == 0:
            raise ValueError("validate needs frames: pass val_idx to the Trainer or idx here")
        G = self.model
        was_training = G.training
        G.eval()
        total, count = 0.0, 0
        bs = self.train_config.batch_size
        for i in range(0, len(idx), bs):
            disp, rot, clo = self._batch_tensors(idx[i:i + bs])
            recon = G(disp, rot, clo)[0]
            err = (recon - disp)[:, self.mask].norm(dim=-1)
            total += float(err.sum()) * 1000.0
            count += err.numel()
        G.train(was_training)
        return total / count

    # ---- checkpoints ----
    def _nets_state(self) -> dict:
        D = self.discriminator
        return {"model": self.model.state_dict(),
                "discriminator": None if D is None else D.state_dict(),
                "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                "disc_optimizer": None if D is None else self.disc_optimizer.state_dict(),
                "disc_scheduler": None if D is None else self.disc_scheduler.state_dict()}

    def _load_nets_state(self, ck: dict):
        self.model.load_state_dict(ck["model"])
        self.optimizer.load_state_dict(ck["optimizer"])
        self.scheduler.load_state_dict(ck["scheduler"])
        if self.discriminator is not None:
            self.discriminator.load_state_dict(ck["discriminator"])
            self.disc_optimizer.load_state_dict(ck["disc_optimizer"])
            self.disc_scheduler.load_state_dict(ck["disc_scheduler"])

    def _state(self) -> dict:
        import cape_lite
        return {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION,
                "cape_lite_version": cape_lite.__version__,
                "model_config": self.model_config.to_dict(), "train_config": self.train_config.to_dict(),
                "dataset_sha256": dataset_hash(self.data), "train_idx_sha256": index_hash(self.train_idx),
                "body": body_record(self.body),
                "epoch": self.epoch, "batch": self._batch, "step": self.step,
                "history": [dict(r) for r in self.history], "partial": self._partial,
                **self._nets_state(), "rng": rng_state()}

    def save_checkpoint(self) -> Path:
        """Write ``out_dir/checkpoint.pt`` atomically (the previous one survives an interruption)."""
        state = self._state()
        return atomic_write(self.checkpoint_path, lambda f: torch.save(state, f))

    def _restore(self, ck: dict):
        try:
            self._load_nets_state(ck)
        except (RuntimeError, KeyError, ValueError, TypeError) as e:
            raise CheckpointError(f"{self.checkpoint_path} does not fit this network: {e}") from e
        self.epoch, self.step, self._batch = int(ck["epoch"]), int(ck["step"]), int(ck.get("batch", 0))
        self.history = [dict(r) for r in ck["history"]]
        self._partial = ck.get("partial")
        set_rng_state(ck["rng"])

    # ---- the loop ----
    def fit(self, resume: bool = False) -> list:
        """Train until ``epochs`` (or ``max_steps``); returns the history, a dict per epoch (the
        rows of log.csv). ``resume=True`` continues from ``out_dir/checkpoint.pt`` when it exists
        (bit-identical to an uninterrupted run on CPU) and refuses one made for another model
        config, train config (``epochs``/``max_steps``/``checkpoint_every`` excepted), dataset,
        frames or body; without a checkpoint it starts afresh. ``resume=False`` starts afresh and
        overwrites the checkpoint and log."""
        from tqdm.auto import tqdm
        tc = self.train_config
        if resume and self.checkpoint_path.exists():
            ck = read_checkpoint(self.checkpoint_path)
            check_resumable(ck, self.checkpoint_path, self.model_config, self.train_config, self.data,
                            self.train_idx, self.body)
            self._restore(ck)
        else:
            # the training's random draws (z = μ + σ·ε) start from the seed, whatever ran since __init__
            self._initial.seek(0)
            self._load_nets_state(torch.load(self._initial, map_location=self.device, weights_only=True))
            seed_all(tc.seed)
            self.epoch, self.step, self.history, self._batch, self._partial = 0, 0, [], 0, None
        self.out_dir.mkdir(parents=True, exist_ok=True)
        writer = self._tensorboard()
        n_batches = len(self._epoch_batches(0))
        total = (tc.epochs - self.epoch) * n_batches - self._batch
        if tc.max_steps is not None:
            total = max(0, min(total, tc.max_steps - self.step))
        bar = tqdm(total=total, desc="training", unit="step", disable=not self.progress)
        l1_mm = 1000.0 * float(self.model.disp_scale)  # the losses are in units of the data's std
        try:
            while self.epoch < tc.epochs:
                if tc.max_steps is not None and self.step >= tc.max_steps:
                    break
                if self._partial is not None and self.history and not self.history[-1].get("complete", 1):
                    self.history.pop()  # the cut-short epoch's row is replaced once the epoch completes
                epoch = self.epoch
                batches = self._epoch_batches(epoch)
                sums = dict(self._partial or {"n": 0, "seconds": 0.0, "terms": {}})
                t0 = time.perf_counter()
                lr = self.optimizer.param_groups[0]["lr"]
                stopped = False
                while self._batch < len(batches):
                    if tc.max_steps is not None and self.step >= tc.max_steps:
                        stopped = True
                        break
                    idx = batches[self._batch]
                    values = self.train_step(idx, epoch)
                    self.step += 1
                    self._batch += 1
                    sums["terms"] = {k: sums["terms"].get(k, 0.0) + v * len(idx) for k, v in values.items()}
                    sums["n"] += len(idx)
                    if writer is not None:
                        for k, v in values.items():
                            writer.add_scalar(f"train_step/{k}", v, self.step)
                    bar.update(1)
                    bar.set_postfix(epoch=epoch + 1, total=f"{values['total']:.4g}", l1_mm=f"{values['recon'] * l1_mm:.2f}")
                sums["seconds"] = sums["seconds"] + time.perf_counter() - t0
                row = {"epoch": epoch + 1, "step": self.step, "complete": int(not stopped)}
                row.update({k: v / max(sums["n"], 1) for k, v in sums["terms"].items()})
                if self.val_idx is not None and len(self.val_idx):
                    row["val_recon_mm"] = self.validate()
                row["lr"] = lr
                if self.disc_optimizer is not None:
                    row["disc_lr"] = self.disc_optimizer.param_groups[0]["lr"]
                row["seconds"] = sums["seconds"]
                self.history.append(row)
                if stopped:
                    # cut short by max_steps: the checkpoint remembers where in the epoch it stopped
                    self._partial = sums
                    _write_csv(self.log_path, self.history)
                    self.save_checkpoint()
                    break
                self.scheduler.step()
                if self.disc_scheduler is not None:
                    self.disc_scheduler.step()
                self.epoch, self._batch, self._partial = epoch + 1, 0, None
                _write_csv(self.log_path, self.history)
                if writer is not None:
                    for k, v in row.items():
                        if k not in ("epoch", "step", "complete"):
                            writer.add_scalar(f"epoch/{k}", v, self.epoch)
                last = self.epoch == tc.epochs or (tc.max_steps is not None and self.step >= tc.max_steps)
                if last or self.epoch % tc.checkpoint_every == 0:
                    self.save_checkpoint()
                for cb in self.callbacks:
                    cb(self, row)
            else:
                # resumed at or past the end: nothing trained, but leave a checkpoint and log in place
                if not self.checkpoint_path.exists():
                    self.save_checkpoint()
        finally:
            bar.close()
            if writer is not None:
                writer.close()
        return self.history

    def _tensorboard(self):
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # TensorBoard is optional; log.csv has everything
            return None
        try:
            return SummaryWriter(str(self.out_dir / "tb"))
        except Exception:
            return None


