"""Checkpoints: the file format of a training run (weights, optimiser and RNG states, the
configs and the identity of the data and the body it was trained on), reading it safely
(``torch.load(weights_only=True)`` only), the checks that refuse a checkpoint made for another
network, dataset or body, and the generator-only export that ships. Taught in
``notebooks/05_training_and_evaluation.ipynb``.

Format 2 (written now): ``step`` is the one position counter (``epoch`` = completed epochs is
kept for readers), ``epoch_acc`` the running loss sums of an epoch stopped in the middle,
``world_size`` the number of processes that trained it and ``rng['ranks']`` every process's RNG
state (the trainer's ε generator). Format 1 (the shipped model) is read too, and a training run
resumes from it.
"""
from __future__ import annotations

import hashlib
import warnings
from pathlib import Path

import numpy as np
import torch

from .._io import atomic_write, content_hash
from ..body.smpl import body_hash, load_body_cached
from ..config import ModelConfig, TrainConfig
from ..data.datasets import plan_hash
from ..data.splits import split
from ..mesh.mesh_sampling import MeshSampling
from ..nn.model import CAPE
from ..nn.latent import LatentDensity
from .pose_refit import report_from_state, with_refit
from .state import new_epoch_acc

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "READABLE_VERSIONS", "CHECKPOINT_NAME", "RESUMABLE_FIELDS",
           "CheckpointError", "DISCRIMINATOR_FIELDS", "relevant_train_dict", "relevant_model_dict", "dataset_hash",
           "same_training_data", "index_hash", "body_record", "read_checkpoint", "check_body", "check_resumable", "load_checkpoint",
           "export_generator", "sampling_state", "attach", "training_state", "restore_training"]

CHECKPOINT_FORMAT = "cape_lite.checkpoint"  # a file-format tag, not a module path: existing checkpoints carry it
CHECKPOINT_VERSION = 2
READABLE_VERSIONS = (1, 2)
CHECKPOINT_NAME = "checkpoint.pt"

# fields that may change between a run and its resumption: they change how long it trains, how
# often it saves or how the step is executed, not what any step computes
RESUMABLE_FIELDS = ("epochs", "max_steps", "checkpoint_every", "checkpoint_every_steps", "checkpoint_every_minutes",
                    "compile", "pose_refit_rank")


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


def same_training_data(ck: dict, data) -> bool:
    """Whether ``data`` is the dataset a checkpoint (or its info dict) was trained on: the same
    file (``dataset_sha256``) or, for a dataset regenerated elsewhere, the same frames of the same
    generator (:func:`~cape_lite.data.datasets.plan_hash`, recorded as ``dataset_plan_sha256``),
    so that its held-out split is the checkpoint's."""
    if dataset_hash(data) == ck.get("dataset_sha256"):
        return True
    want = ck.get("dataset_plan_sha256")
    return bool(want) and plan_hash(data) == want


def index_hash(idx: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(idx, dtype=np.int64).tobytes()).hexdigest()


def body_record(body) -> dict:
    return {"name": str(body.name), "content_hash": body_hash(body), "num_vertices": int(body.num_vertices)}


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
    if ck.get("format_version") not in READABLE_VERSIONS:
        raise CheckpointError(f"{path} has checkpoint format version {ck.get('format_version')!r}; this cape_lite "
                              f"reads versions {', '.join(map(str, READABLE_VERSIONS))}")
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



def _model_dict(d: dict) -> dict:
    """A stored model config with the fields added since it was written at their defaults: a
    switch added later, left at its default, builds the network the checkpoint holds."""
    try:
        return ModelConfig.from_dict(d).to_dict()
    except (TypeError, ValueError):
        return dict(d)


def _train_dict(d: dict) -> dict:
    """A stored train config with the fields added since it was written at their defaults."""
    try:
        return TrainConfig.from_dict(d).to_dict()
    except (TypeError, ValueError):
        return dict(d)


#: train-config fields that act through the discriminator only: a run without one is the same run
#: whatever they are (so tuning the discriminator does not invalidate the baselines' checkpoints)
DISCRIMINATOR_FIELDS = ("disc_lr", "disc_updates")
DISCRIMINATOR_LOSS_FIELDS = ("gan", "label_smoothing")


#: model-config fields that describe the discriminator only
DISCRIMINATOR_MODEL_FIELDS = ("disc_filters", "disc_K", "disc_shared_condition")


def relevant_model_dict(d: dict) -> dict:
    """A model config's dict without the discriminator's fields when it has none (they build nothing)."""
    return d if d.get("discriminator", True) else {k: v for k, v in d.items() if k not in DISCRIMINATOR_MODEL_FIELDS}


def relevant_train_dict(d: dict, discriminator: bool) -> dict:
    """A train config's dict (``RESUMABLE_FIELDS`` dropped) without the fields that cannot change
    a run of a model without a discriminator."""
    out = {k: v for k, v in d.items() if k not in RESUMABLE_FIELDS}
    if not discriminator:
        out = {k: v for k, v in out.items() if k not in DISCRIMINATOR_FIELDS}
        if isinstance(out.get("loss_weights"), dict):
            out["loss_weights"] = {k: v for k, v in out["loss_weights"].items() if k not in DISCRIMINATOR_LOSS_FIELDS}
    return out


def check_resumable(ck: dict, path, model_config: ModelConfig, train_config: TrainConfig, data, train_idx, body,
                    world_size: int = 1):
    """Refuse to resume from ``ck`` (read from ``path``) a run of another network, training
    configuration (``RESUMABLE_FIELDS`` excepted), dataset, set of frames, body or number of
    processes (``world_size``): a :class:`CheckpointError` naming every field that differs."""
    if ck.get("exported"):
        raise CheckpointError(f"cannot resume from {path}: it is an exported generator (export_generator), "
                              "without the discriminator, optimiser and RNG states a resumption needs")
    written = int(ck.get("world_size", 1))
    if written != int(world_size):
        raise CheckpointError(f"cannot resume from {path}: it was written by a run of {written} process(es) and this "
                              f"one has {world_size}; relaunch with {written} (torchrun --nproc-per-node {written}, "
                              "or one process when 1) or start a new run in another folder")
    diffs = _diff_dicts(relevant_model_dict(_model_dict(ck["model_config"])), relevant_model_dict(model_config.to_dict()))
    if diffs:
        raise CheckpointError(f"cannot resume from {path}: the model config differs: " + "; ".join(diffs))
    keep = lambda d: relevant_train_dict(d, model_config.discriminator)  # noqa: E731
    diffs = _diff_dicts(keep(_train_dict(ck["train_config"])), keep(train_config.to_dict()))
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


def sampling_state(sampling: MeshSampling) -> dict:
    """A network's mesh sampling (coarse meshes, D and U) as tensors and strings, for a checkpoint:
    loading it needs no decimation, so a model does not depend on what the local
    fast-simplification would produce."""
    return {k: (str(v) if v.dtype.kind in "US" else torch.from_numpy(np.ascontiguousarray(v)))
            for k, v in sampling.to_arrays().items()}


def _sampling_of(ck: dict, body, path) -> MeshSampling | None:
    """The checkpoint's stored mesh sampling, checked against the body's template; None for a
    checkpoint written before it was stored (the sampling is then rebuilt)."""
    st = ck.get("sampling")
    if st is None:
        return None
    try:
        return MeshSampling.from_arrays({k: (v.numpy() if isinstance(v, torch.Tensor) else np.asarray(v)) for k, v in st.items()},
                                        vertices=body.v_template, faces=body.faces)
    except ValueError as e:
        raise CheckpointError(f"{path}: its stored mesh sampling does not fit body {body.name!r}: {e}") from e


def load_checkpoint(path, body=None, model_config: ModelConfig | None = None, data=None, map_location="cpu",
                    pose_refit: bool = True):
    """The trained generator of a checkpoint, in eval mode on ``map_location``, and an info dict:
    ``model_config`` (ModelConfig), ``train_config`` (TrainConfig), ``epoch``, ``step``,
    ``history``, ``dataset_sha256``, ``dataset_plan_sha256``, ``body_name``, ``body_hash``, ``cape_lite_version`` and
    ``same_dataset`` (whether ``data`` is the training dataset; None without ``data``) and
    ``pose_refit`` (the report of the blend shapes fitted after training, None without: the generator
    returned is then the refitted one, ``model_config`` still the trained network's; with
    ``pose_refit=False``, the trained network itself). Taught in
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
        diffs = _diff_dicts(relevant_model_dict(_model_dict(ck["model_config"])), relevant_model_dict(model_config.to_dict()))
        if diffs:
            raise CheckpointError(f"{path} holds another network than the model config given: " + "; ".join(diffs))
    body = body if body is not None else load_body_cached(mc.body)
    check_body(ck, body, path)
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
        same = same_training_data(ck, data)
    model = CAPE(mc, _sampling_of(ck, body, path))
    try:
        model.load_state_dict(ck["model"])
    except RuntimeError as e:
        raise CheckpointError(f"{path}: the weights do not fit the network of its config: {e}") from e
    refit = None
    if ck.get("pose_refit") is not None:  # the blend shapes fitted after training (train/pose_refit.py)
        if int(ck["pose_refit"].get("step", -1)) != int(ck["step"]):
            raise CheckpointError(f"{path}: its pose refit was fitted to the weights of step {ck['pose_refit'].get('step')}, "
                                  f"but it holds those of step {ck['step']}")
        try:
            refitted = with_refit(model, ck["pose_refit"])
            model = refitted if pose_refit else model
            refit = report_from_state(ck["pose_refit"])
        except (ValueError, KeyError, TypeError) as e:
            raise CheckpointError(f"{path}: its pose refit is unreadable: {e}") from e
    model = model.to(map_location).eval()
    info = {"model_config": mc, "train_config": tc, "epoch": int(ck["epoch"]), "step": int(ck["step"]),
            "history": [dict(r) for r in ck["history"]], "dataset_sha256": ck.get("dataset_sha256"),
            "dataset_plan_sha256": ck.get("dataset_plan_sha256"), "body_name": ck["body"]["name"], "body_hash": ck["body"]["content_hash"],
            "cape_lite_version": ck.get("cape_lite_version"), "same_dataset": same,
            "has_discriminator": ck.get("discriminator") is not None,
            "latent_density": None, "pose_refit": refit}
    if ck.get("latent_density") is not None:
        try:
            info["latent_density"] = LatentDensity.from_state(ck["latent_density"])
        except (ValueError, KeyError, np.linalg.LinAlgError) as e:
            raise CheckpointError(f"{path}: its latent density is unreadable: {e}") from e
    return model, info


def export_generator(checkpoint, out_path) -> Path:
    """A generator-only copy of a training checkpoint, for sharing and sampling: the weights,
    configs, history and dataset/body records, without the discriminator, optimiser and RNG
    states (a fraction of the size). Read it with :func:`load_checkpoint`; training cannot
    resume from it. Written atomically; returns ``out_path``."""
    ck = read_checkpoint(checkpoint)
    keep = ("format", "format_version", "cape_lite_version", "model_config", "train_config", "dataset_sha256",
            "dataset_plan_sha256", "train_idx_sha256", "body", "epoch", "step", "steps_per_epoch", "world_size", "history", "model",
            "sampling", "latent_density", "pose_refit")
    slim = {k: ck[k] for k in keep if k in ck}
    slim.update(discriminator=None, exported=True)
    return atomic_write(Path(out_path), lambda f: torch.save(slim, f))


def attach(checkpoint, sampling: MeshSampling | None = None, latent_density=None, training_data=None) -> Path:
    """Store a mesh sampling, a latent density (:class:`cape_lite.nn.latent.LatentDensity`) and/or
    the plan of its training data (:func:`~cape_lite.data.datasets.plan_hash` of
    ``training_data``) in an existing checkpoint, in place and atomically (e.g. to ship an older
    checkpoint self-contained, or the ex-post density fitted after training). ``training_data``
    must be the checkpoint's own: its training split (``splits.split``) must have the recorded
    ``train_idx_sha256``."""
    ck = read_checkpoint(checkpoint)
    if training_data is not None:
        if index_hash(split(training_data)["train"]) != ck.get("train_idx_sha256"):
            raise CheckpointError(f"{checkpoint}: the data given is not its training data (another training split)")
        ck["dataset_plan_sha256"] = plan_hash(training_data)
    if sampling is not None:
        ck["sampling"] = sampling_state(sampling)
    if latent_density is not None:
        ck["latent_density"] = latent_density.to_state()
    return atomic_write(Path(checkpoint), lambda f: torch.save(ck, f))


# --------------------------------------------------------------------------------------
# a run's state in its checkpoint (the state itself: train/state.py)
# --------------------------------------------------------------------------------------

def training_state(state, run: dict, rngs: list) -> dict:
    """Everything a run's checkpoint holds (format 2): the run's identity (``run``: the configs,
    data, frames, body, number of processes and epoch length, as ``Trainer.run_record()``), the
    :class:`~cape_lite.train.state.TrainState` (step, history, the running sums of an epoch cut
    short, the networks, optimisers and schedulers), the mesh sampling and every rank's RNG
    state (``rngs``: gathered already)."""
    import cape_lite
    spe = int(run["steps_per_epoch"])
    return {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION,
            "cape_lite_version": cape_lite.__version__,
            "model_config": run["model_config"].to_dict(), "train_config": run["train_config"].to_dict(),
            "dataset_sha256": dataset_hash(run["data"]), "dataset_plan_sha256": plan_hash(run["data"]),
            "train_idx_sha256": index_hash(run["train_idx"]),
            "body": body_record(run["body"]), "world_size": run["world_size"],
            "epoch": state.step // spe, "step": state.step, "steps_per_epoch": spe,
            "history": [dict(r) for r in state.history], "epoch_acc": state.epoch_acc,
            # the coarse meshes and sampling matrices: loading needs no decimation library
            "sampling": sampling_state(state.model.sampling),
            **state.nets(), "rng": {"ranks": rngs}}


def restore_training(state, ck: dict, rank: int = 0, path=None):
    """Load a checkpoint (format 1 or 2) into a :class:`~cape_lite.train.state.TrainState` built
    with the same configs (``rank``: whose RNG state to take; ``path`` names the file in errors)."""
    try:
        state.load_nets(ck)
    except (RuntimeError, KeyError, ValueError, TypeError) as e:
        raise CheckpointError(f"{path} does not fit this network: {e}") from e
    state.step = int(ck["step"])
    state.history = [dict(r) for r in ck["history"]]
    rng = ck["rng"]
    if "ranks" in rng:
        state.generator.set_state(rng["ranks"][rank]["generator"])
        acc = ck.get("epoch_acc") or new_epoch_acc()
    else:  # format 1: ε came from the global torch RNG, saved under 'torch'; the epoch's sums in 'partial'
        state.generator.set_state(rng["torch"])
        acc = ck.get("partial") or new_epoch_acc()
    state.epoch_acc = {"n": int(acc["n"]), "seconds": float(acc["seconds"]),
                       "terms": {k: float(v) for k, v in acc["terms"].items()}}
