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
import hashlib
import io
import math
import warnings
import random
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from ._io import atomic_write, atomic_write_bytes
from .losses import LossWeights, discriminator_gan_loss, generator_loss
from .model import CAPE, ModelConfig, PatchDiscriminator, clothed_region_mask

__all__ = ["TrainConfig", "TRAIN_CONFIGS", "train_config", "Trainer", "TrainingDiverged", "CheckpointError",
           "load_checkpoint", "export_generator", "CHECKPOINT_FORMAT", "CHECKPOINT_VERSION"]

CHECKPOINT_FORMAT = "cape_lite.checkpoint"
CHECKPOINT_VERSION = 1
CHECKPOINT_NAME = "checkpoint.pt"
LOG_NAME = "log.csv"

# fields that may change between a run and its resumption: they change how long it trains or how
# often it saves, not what any step computes
RESUMABLE_FIELDS = ("epochs", "max_steps", "checkpoint_every")


class TrainingDiverged(RuntimeError):
    """A loss became NaN or infinite (the message names the epoch, the step and the term)."""


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: truncated or corrupt, not a cape_lite checkpoint, or
    made for another network, training configuration, dataset or body."""


@dataclass(frozen=True)
class TrainConfig:
    """How a network is trained (stored in checkpoints; resuming under another one is refused,
    except for ``epochs``, ``max_steps`` and ``checkpoint_every``).

    ``optimizer``: 'adam' or 'sgd' (SGD with ``momentum``, as the official release), for the
    generator with ``lr`` and for the discriminator with ``disc_lr``; both decay by ``lr_decay``
    after every epoch (ExponentialLR). ``weight_decay``: L2 on all parameters of both networks
    (the release's 2e-3 acts on its fully-connected layers). ``max_steps``: stop after this many
    optimiser steps in all, even mid-epoch (tests, ci); a resumed run continues where it stopped."""

    epochs: int
    batch_size: int = 16
    optimizer: str = "adam"
    lr: float = 1e-3
    momentum: float = 0.9
    lr_decay: float = 0.99
    weight_decay: float = 0.0
    disc_lr: float = 1e-4
    loss_weights: LossWeights = field(default_factory=LossWeights)
    seed: int = 0
    max_steps: int | None = None
    checkpoint_every: int = 1

    def __post_init__(self):
        if not isinstance(self.epochs, int) or self.epochs < 1:
            raise ValueError(f"epochs must be a positive integer, got {self.epochs!r}")
        if not isinstance(self.batch_size, int) or self.batch_size < 1:
            raise ValueError(f"batch_size must be a positive integer, got {self.batch_size!r}")
        if self.optimizer not in ("adam", "sgd"):
            raise ValueError(f"optimizer must be 'adam' or 'sgd', got {self.optimizer!r}")
        for name in ("lr", "disc_lr", "lr_decay"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")
        if self.weight_decay < 0 or not 0 <= self.momentum < 1:
            raise ValueError(f"weight_decay must be ≥ 0 and momentum in [0, 1), got {self.weight_decay}, {self.momentum}")
        if self.max_steps is not None and (not isinstance(self.max_steps, int) or self.max_steps < 1):
            raise ValueError(f"max_steps must be None or a positive integer, got {self.max_steps!r}")
        if not isinstance(self.checkpoint_every, int) or self.checkpoint_every < 1:
            raise ValueError(f"checkpoint_every must be a positive integer (epochs), got {self.checkpoint_every!r}")
        if isinstance(self.loss_weights, dict):  # tolerate a dict, as from_dict / JSON hands it
            object.__setattr__(self, "loss_weights", LossWeights(**self.loss_weights))
        if not isinstance(self.loss_weights, LossWeights):
            raise TypeError(f"loss_weights must be a losses.LossWeights, got {type(self.loss_weights).__name__}")

    def to_dict(self) -> dict:
        """Plain types only (ints, floats, str, None, a nested dict for the loss weights)."""
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "TrainConfig":
        known = set(TrainConfig.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown train-config fields {sorted(unknown)}: expected a subset of {sorted(known)}")
        d = dict(d)
        if isinstance(d.get("loss_weights"), dict):
            d["loss_weights"] = LossWeights(**d["loss_weights"])
        return TrainConfig(**d)


TRAIN_CONFIGS = {
    # the official release: SGD with momentum 0.9, lr 8e-3 (the discriminator's a tenth of it),
    # ×0.99 per epoch, L2 2e-3, batch 16, 60 epochs
    "paper": TrainConfig(epochs=60, batch_size=16, optimizer="sgd", lr=8e-3, momentum=0.9, lr_decay=0.99,
                         weight_decay=2e-3, disc_lr=8e-4),
    # Adam converges in far fewer epochs than the release's SGD: minutes on a laptop CPU. lr 3e-3:
    # after 3 epochs 1.85 mm held-out against 2.04 with 1e-3 (notebook 05)
    "course": TrainConfig(epochs=10, batch_size=16, optimizer="adam", lr=3e-3, lr_decay=0.9, disc_lr=1e-4),
    # seconds
    "ci": TrainConfig(epochs=2, batch_size=8, optimizer="adam", lr=1e-3, disc_lr=1e-4),
}


def train_config(profile=None, **overrides) -> TrainConfig:
    """The training configuration of a profile (``ci``/``course``/``paper``, default
    ``$CAPE_LITE_PROFILE``) with field overrides, e.g. ``train_config('ci', epochs=5)``."""
    from .config import get_profile
    base = profile if isinstance(profile, TrainConfig) else TRAIN_CONFIGS[get_profile(profile).name]
    return replace(base, **overrides)


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------

def dataset_hash(data) -> str:
    """The dataset's recorded sha256 (``meta['sha256']``); for an in-memory dataset without one,
    a hash of the arrays the training reads."""
    h = (data.meta or {}).get("sha256")
    if h:
        return str(h)
    from ._io import content_hash
    return content_hash({"disp": data.disp, "rot": data.rot, "clo_label": data.clo_label})


def index_hash(idx: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(idx, dtype=np.int64).tobytes()).hexdigest()


def _body_record(body) -> dict:
    from .datasets import body_hash
    return {"name": str(body.name), "content_hash": body_hash(body), "num_vertices": int(body.num_vertices)}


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
        from .datasets import body_hash
        if rec["content_hash"] != body_hash(body):
            raise ValueError(f"{what} was made for another version of body {body.name!r} (its body hash "
                             f"{rec['content_hash'][:12]}… differs from the installed body's {body_hash(body)[:12]}…)")


def _rng_state() -> dict:
    """Every global RNG, as tensors / lists / ints / floats / str (loadable with weights_only)."""
    np_name, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()
    py_version, py_state, py_gauss = random.getstate()
    state = {"torch": torch.get_rng_state(),
             "numpy": {"name": str(np_name), "keys": torch.from_numpy(np_keys.astype(np.int64)), "pos": int(np_pos),
                       "has_gauss": int(np_has_gauss), "cached_gaussian": float(np_gauss)},
             "python": {"version": int(py_version), "state": [int(x) for x in py_state],
                        "gauss_next": None if py_gauss is None else float(py_gauss)}}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = list(torch.cuda.get_rng_state_all())
    return state


def _set_rng_state(state: dict):
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss_next"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _seed_all(seed: int):
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def _diff_dicts(a: dict, b: dict, prefix="") -> list:
    """'key: a → b' for every differing (nested) field."""
    out = []
    for k in sorted(set(a) | set(b), key=str):
        va, vb = a.get(k, "<absent>"), b.get(k, "<absent>")
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _diff_dicts(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: {va!r} (checkpoint) vs {vb!r} (now)")
    return out


def _read_checkpoint(path) -> dict:
    """torch.load(weights_only=True) and the format tag; CheckpointError for anything else."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        with warnings.catch_warnings():  # the sampling matrices are sparse CSR buffers: torch calls them beta
            warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
            ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, not a torch file, or pickled objects weights_only refuses
        raise CheckpointError(f"{path} is not a readable cape_lite checkpoint (truncated, corrupt or not a "
                              f"torch.save file): {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}") from e
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a cape_lite checkpoint (expected a dict with format "
                              f"{CHECKPOINT_FORMAT!r}; write one with train.Trainer)")
    if ck.get("format_version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path} has checkpoint format version {ck.get('format_version')!r}; this cape_lite "
                              f"reads version {CHECKPOINT_VERSION}")
    missing = [k for k in ("model", "model_config", "train_config", "body", "epoch", "step", "history") if k not in ck]
    if missing:
        raise CheckpointError(f"{path} lacks the checkpoint fields {missing}")
    return ck


def _check_body(ck: dict, body, path):
    from .datasets import body_hash
    rec = ck["body"]
    if body.num_vertices != rec["num_vertices"]:
        raise CheckpointError(f"{path} was trained on body {rec['name']!r} ({rec['num_vertices']} vertices), "
                              f"not on {body.name!r} ({body.num_vertices} vertices)")
    if body_hash(body) != rec["content_hash"]:
        raise CheckpointError(f"{path} was trained on body {rec['name']!r} with hash {rec['content_hash'][:12]}…, "
                              f"but body {body.name!r} has hash {body_hash(body)[:12]}… (another body or version)")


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
        from .datasets import load_body_cached
        from .geometry import mesh_edges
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
        _seed_all(train_config.seed)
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
        from .datasets import frame_indices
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
                "body": _body_record(self.body),
                "epoch": self.epoch, "batch": self._batch, "step": self.step,
                "history": [dict(r) for r in self.history], "partial": self._partial,
                **self._nets_state(), "rng": _rng_state()}

    def save_checkpoint(self) -> Path:
        """Write ``out_dir/checkpoint.pt`` atomically (the previous one survives an interruption)."""
        state = self._state()
        return atomic_write(self.checkpoint_path, lambda f: torch.save(state, f))

    def _check_resumable(self, ck: dict):
        path = self.checkpoint_path
        if ck.get("exported"):
            raise CheckpointError(f"cannot resume from {path}: it is an exported generator (export_generator), "
                                  "without the discriminator, optimiser and RNG states a resumption needs")
        diffs = _diff_dicts(ck["model_config"], self.model_config.to_dict())
        if diffs:
            raise CheckpointError(f"cannot resume from {path}: the model config differs: " + "; ".join(diffs))
        keep = lambda d: {k: v for k, v in d.items() if k not in RESUMABLE_FIELDS}  # noqa: E731
        diffs = _diff_dicts(keep(ck["train_config"]), keep(self.train_config.to_dict()))
        if diffs:
            raise CheckpointError(f"cannot resume from {path}: the train config differs (only "
                                  f"{', '.join(RESUMABLE_FIELDS)} may change): " + "; ".join(diffs))
        if ck.get("dataset_sha256") != dataset_hash(self.data):
            raise CheckpointError(f"cannot resume from {path}: it was trained on another dataset (sha256 "
                                  f"{str(ck.get('dataset_sha256'))[:12]}… vs {dataset_hash(self.data)[:12]}…)")
        if ck.get("train_idx_sha256") != index_hash(self.train_idx):
            raise CheckpointError(f"cannot resume from {path}: it was trained on other frames (train_idx differs)")
        try:
            _check_body(ck, self.body, path)
        except CheckpointError as e:
            raise CheckpointError(f"cannot resume: {e}") from None

    def _restore(self, ck: dict):
        try:
            self._load_nets_state(ck)
        except (RuntimeError, KeyError, ValueError, TypeError) as e:
            raise CheckpointError(f"{self.checkpoint_path} does not fit this network: {e}") from e
        self.epoch, self.step, self._batch = int(ck["epoch"]), int(ck["step"]), int(ck.get("batch", 0))
        self.history = [dict(r) for r in ck["history"]]
        self._partial = ck.get("partial")
        _set_rng_state(ck["rng"])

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
            ck = _read_checkpoint(self.checkpoint_path)
            self._check_resumable(ck)
            self._restore(ck)
        else:
            # the training's random draws (z = μ + σ·ε) start from the seed, whatever ran since __init__
            self._initial.seek(0)
            self._load_nets_state(torch.load(self._initial, map_location=self.device, weights_only=True))
            _seed_all(tc.seed)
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


# --------------------------------------------------------------------------------------
# loading
# --------------------------------------------------------------------------------------

def load_checkpoint(path, body=None, model_config: ModelConfig | None = None, data=None, map_location="cpu"):
    """The trained generator of a checkpoint, in eval mode on ``map_location``, and an info dict:
    ``model_config`` (ModelConfig), ``train_config`` (TrainConfig), ``epoch``, ``step``,
    ``history``, ``dataset_sha256``, ``body_name``, ``body_hash``, ``cape_lite_version`` and
    ``same_dataset`` (whether ``data`` is the training dataset; None without ``data``). Taught in
    ``notebooks/05_training_and_evaluation.ipynb``.

    Loaded with ``torch.load(weights_only=True)`` only. Raises CheckpointError for a truncated or
    corrupt file, a file that is not a cape_lite checkpoint, a checkpoint of another body (its
    hash or vertex count differs from ``body``'s, or from the installed body of its config when
    ``body`` is None), of another network than ``model_config``, or one that ``data`` (M, N, 3)
    does not fit (another body)."""
    from .datasets import load_body_cached
    ck = _read_checkpoint(path)
    try:
        mc = ModelConfig.from_dict(ck["model_config"])
        tc = TrainConfig.from_dict(ck["train_config"])
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path} holds an unreadable config: {e}") from e
    if model_config is not None:
        diffs = _diff_dicts(ck["model_config"], model_config.to_dict())
        if diffs:
            raise CheckpointError(f"{path} holds another network than the model config given: " + "; ".join(diffs))
    _check_body(ck, body if body is not None else load_body_cached(mc.body), path)
    same = None
    if data is not None:
        rec = ck["body"]
        if data.num_vertices != rec["num_vertices"]:
            raise CheckpointError(f"the data has {data.num_vertices} vertices per frame but {path} was trained on "
                                  f"body {rec['name']!r} with {rec['num_vertices']}")
        drec = (data.meta or {}).get("body") or {}
        if drec.get("content_hash") not in (None, rec["content_hash"]):
            raise CheckpointError(f"the data was made for body {drec.get('name')!r} (hash {drec['content_hash'][:12]}…) "
                                  f"but {path} was trained on {rec['name']!r} (hash {rec['content_hash'][:12]}…)")
        same = dataset_hash(data) == ck.get("dataset_sha256")
    model = CAPE(mc)
    try:
        model.load_state_dict(ck["model"])
    except RuntimeError as e:
        raise CheckpointError(f"{path}: the weights do not fit the network of its config: {e}") from e
    model = model.to(map_location).eval()
    info = {"model_config": mc, "train_config": tc, "epoch": int(ck["epoch"]), "step": int(ck["step"]),
            "history": [dict(r) for r in ck["history"]], "dataset_sha256": ck.get("dataset_sha256"),
            "body_name": ck["body"]["name"], "body_hash": ck["body"]["content_hash"],
            "cape_lite_version": ck.get("cape_lite_version"), "same_dataset": same,
            "has_discriminator": ck.get("discriminator") is not None}
    return model, info


def export_generator(checkpoint, out_path) -> Path:
    """A generator-only copy of a training checkpoint, for sharing and sampling: the weights,
    configs, history and dataset/body records, without the discriminator, optimiser and RNG
    states (a fraction of the size). Read it with :func:`load_checkpoint`; training cannot
    resume from it. Written atomically; returns ``out_path``."""
    ck = _read_checkpoint(checkpoint)
    keep = ("format", "format_version", "cape_lite_version", "model_config", "train_config", "dataset_sha256",
            "train_idx_sha256", "body", "epoch", "step", "history", "model")
    slim = {k: ck[k] for k in keep if k in ck}
    slim.update(discriminator=None, exported=True)
    return atomic_write(Path(out_path), lambda f: torch.save(slim, f))
