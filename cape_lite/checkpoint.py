"""Checkpoints: the file format of a training run (weights, optimiser and RNG states, the
configs and the identity of the data and the body it was trained on), reading it safely
(``torch.load(weights_only=True)`` only), the checks that refuse a checkpoint made for another
network, dataset or body, and the generator-only export that ships. Taught in
``notebooks/05_training_and_evaluation.ipynb``.
"""
from __future__ import annotations

import hashlib
import random
import warnings
from pathlib import Path

import numpy as np
import torch

from ._io import atomic_write, content_hash
from .body import body_hash, load_body_cached
from .config import ModelConfig, TrainConfig
from .model import CAPE

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "CHECKPOINT_NAME", "RESUMABLE_FIELDS", "CheckpointError",
           "dataset_hash", "index_hash", "body_record", "rng_state", "set_rng_state", "seed_all", "read_checkpoint",
           "check_body", "check_resumable", "load_checkpoint", "export_generator"]

CHECKPOINT_FORMAT = "cape_lite.checkpoint"
CHECKPOINT_VERSION = 1
CHECKPOINT_NAME = "checkpoint.pt"

# fields that may change between a run and its resumption: they change how long it trains or how
# often it saves, not what any step computes
RESUMABLE_FIELDS = ("epochs", "max_steps", "checkpoint_every")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: truncated or corrupt, not a cape_lite checkpoint, or
    made for another network, training configuration, dataset or body."""



def dataset_hash(data) -> str:
    """The dataset's recorded sha256 (``meta['sha256']``); for an in-memory dataset without one,
    a hash of the arrays the training reads."""
    h = (data.meta or {}).get("sha256")
    if h:
        return str(h)
    return content_hash({"disp": data.disp, "rot": data.rot, "clo_label": data.clo_label})


def index_hash(idx: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(idx, dtype=np.int64).tobytes()).hexdigest()


def body_record(body) -> dict:
    return {"name": str(body.name), "content_hash": body_hash(body), "num_vertices": int(body.num_vertices)}


def rng_state() -> dict:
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


def set_rng_state(state: dict):
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss_next"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def seed_all(seed: int):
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


def read_checkpoint(path) -> dict:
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


def check_body(ck: dict, body, path):
    rec = ck["body"]
    if body.num_vertices != rec["num_vertices"]:
        raise CheckpointError(f"{path} was trained on body {rec['name']!r} ({rec['num_vertices']} vertices), "
                              f"not on {body.name!r} ({body.num_vertices} vertices)")
    if body_hash(body) != rec["content_hash"]:
        raise CheckpointError(f"{path} was trained on body {rec['name']!r} with hash {rec['content_hash'][:12]}…, "
                              f"but body {body.name!r} has hash {body_hash(body)[:12]}… (another body or version)")



def check_resumable(ck: dict, path, model_config: ModelConfig, train_config: TrainConfig, data, train_idx, body):
    """Refuse to resume from ``ck`` (read from ``path``) a run of another network, training
    configuration (``RESUMABLE_FIELDS`` excepted), dataset, set of frames or body: a
    :class:`CheckpointError` naming every field that differs."""
    if ck.get("exported"):
        raise CheckpointError(f"cannot resume from {path}: it is an exported generator (export_generator), "
                              "without the discriminator, optimiser and RNG states a resumption needs")
    diffs = _diff_dicts(ck["model_config"], model_config.to_dict())
    if diffs:
        raise CheckpointError(f"cannot resume from {path}: the model config differs: " + "; ".join(diffs))
    keep = lambda d: {k: v for k, v in d.items() if k not in RESUMABLE_FIELDS}  # noqa: E731
    diffs = _diff_dicts(keep(ck["train_config"]), keep(train_config.to_dict()))
    if diffs:
        raise CheckpointError(f"cannot resume from {path}: the train config differs (only "
                              f"{', '.join(RESUMABLE_FIELDS)} may change): " + "; ".join(diffs))
    if ck.get("dataset_sha256") != dataset_hash(data):
        raise CheckpointError(f"cannot resume from {path}: it was trained on another dataset (sha256 "
                              f"{str(ck.get('dataset_sha256'))[:12]}… vs {dataset_hash(data)[:12]}…)")
    if ck.get("train_idx_sha256") != index_hash(train_idx):
        raise CheckpointError(f"cannot resume from {path}: it was trained on other frames (train_idx differs)")
    try:
        check_body(ck, body, path)
    except CheckpointError as e:
        raise CheckpointError(f"cannot resume: {e}") from None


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
    ck = read_checkpoint(path)
    try:
        mc = ModelConfig.from_dict(ck["model_config"])
        tc = TrainConfig.from_dict(ck["train_config"])
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path} holds an unreadable config: {e}") from e
    if model_config is not None:
        diffs = _diff_dicts(ck["model_config"], model_config.to_dict())
        if diffs:
            raise CheckpointError(f"{path} holds another network than the model config given: " + "; ".join(diffs))
    check_body(ck, body if body is not None else load_body_cached(mc.body), path)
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
    ck = read_checkpoint(checkpoint)
    keep = ("format", "format_version", "cape_lite_version", "model_config", "train_config", "dataset_sha256",
            "train_idx_sha256", "body", "epoch", "step", "history", "model")
    slim = {k: ck[k] for k in keep if k in ck}
    slim.update(discriminator=None, exported=True)
    return atomic_write(Path(out_path), lambda f: torch.save(slim, f))
