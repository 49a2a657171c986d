"""Auto-encoding error per vertex and the paper's Table 2. Taught in
``notebooks/05_training_and_evaluation.ipynb``.

Shapes (M = frames, N = body vertices, K = clothed vertices = ``mask.sum()``):

* a *reconstructor* is a function ``reconstruct(batch) -> (B, N, 3)`` tensor, where ``batch``
  is a dict of tensors ``disp`` (B, N, 3), ``rot`` (B, 126), ``clo_label`` (B, 4), ``pose``
  (B, 72), ``betas`` (B, 10) and the int64 frame ``index`` (B,): :func:`model_reconstructor`
  (a CAPE / CoMA network, z = μ) and :func:`pca_reconstructor` build them;
* :func:`per_vertex_errors` gives (len(indices), K) Euclidean errors in mm;
* Table 2 reports, per method and split, mean ± std and median of those errors over every
  clothed vertex of every frame: on held-out sequences ('test') and on held-out motion types
  ('unseen_pose'), as in the paper.
"""
from __future__ import annotations

import csv
import io
import json
import math
import warnings
from pathlib import Path

import numpy as np
import torch

from ._io import atomic_write_bytes

__all__ = ["per_vertex_errors", "model_reconstructor", "pca_reconstructor", "summarize", "evaluate_models",
           "ClothingTypeJudge", "sample_type_accuracy",
           "table2_markdown", "save_table2", "load_table2", "run_table2", "SPLITS", "SPLIT_TITLES"]

SPLITS = ("test", "unseen_pose")
SPLIT_TITLES = {"test": "held-out sequences", "unseen_pose": "unseen poses"}
CSV_FIELDS = ("name", "split", "mean", "std", "median", "n_frames")


def _batch(data, j: np.ndarray) -> dict:
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a[j])).float()  # noqa: E731
    return {"disp": t(data.disp), "rot": t(data.rot), "clo_label": t(data.clo_label), "pose": t(data.pose),
            "betas": t(data.betas), "index": torch.from_numpy(j.astype(np.int64))}


def _mask_array(mask, N: int) -> np.ndarray:
    if mask is None:
        return np.ones(N, dtype=bool)
    m = mask.detach().cpu().numpy() if isinstance(mask, torch.Tensor) else np.asarray(mask)
    if m.dtype != bool or m.shape != (N,):
        raise ValueError(f"mask must be a ({N},) bool array (model.clothed_region_mask(body)), got "
                         f"shape {m.shape} dtype {m.dtype}")
    if not m.any():
        raise ValueError("mask selects no vertex")
    return m


def per_vertex_errors(reconstruct, data, indices=None, mask=None, batch_size: int = 64,
                      progress: bool = False) -> np.ndarray:
    """Euclidean auto-encoding error (mm) of every masked vertex of the frames ``indices`` of
    ``data`` (a :class:`~cape_lite.datasets.ClothingData`; all frames when None):
    (len(indices), mask.sum()) float64. ``reconstruct(batch) -> (B, N, 3)`` (see the module
    docstring); ``mask`` (N,) bool, None for every vertex."""
    N = data.num_vertices
    m = _mask_array(mask, N)
    from .datasets import frame_indices
    idx = frame_indices(data, indices)
    if batch_size < 1:
        raise ValueError(f"batch_size must be ≥ 1, got {batch_size}")
    out = np.empty((len(idx), int(m.sum())), dtype=np.float64)
    mt = torch.from_numpy(m)
    from tqdm.auto import tqdm
    for s in tqdm(range(0, len(idx), batch_size), desc="evaluating", disable=not progress, leave=False):
        j = idx[s:s + batch_size].astype(np.int64)
        b = _batch(data, j)
        rec = reconstruct(b)
        if not isinstance(rec, torch.Tensor):
            rec = torch.as_tensor(np.asarray(rec))
        if tuple(rec.shape) != (len(j), N, 3):
            raise ValueError(f"reconstruct(batch) must return a ({len(j)}, {N}, 3) tensor, got {tuple(rec.shape)}")
        diff = rec.detach().cpu().double() - b["disp"].double()
        out[s:s + len(j)] = (torch.linalg.vector_norm(diff[:, mt], dim=-1) * 1000.0).numpy()
    return out


def model_reconstructor(model):
    """A reconstructor for a :class:`~cape_lite.model.CAPE` network (CAPE or CoMA): eval mode,
    no gradients, z = μ; the pose and clothing conditions come from the batch's ``rot`` and
    ``clo_label`` when the model is conditional. The model's training mode is restored after
    each call."""
    conditional = bool(model.config.conditional)

    def reconstruct(batch):
        p = next(model.parameters())
        dev, dt = p.device, p.dtype
        disp = batch["disp"].to(dev, dt)
        rot = batch["rot"].to(dev, dt) if conditional else None
        clo = batch["clo_label"].to(dev, dt) if conditional else None
        was = model.training
        model.eval()
        try:
            with torch.no_grad():
                rec, _, _ = model(disp, rot, clo, sample=False)
        finally:
            model.train(was)
        return rec

    return reconstruct


def pca_reconstructor(pca):
    """A reconstructor for a fitted :class:`~cape_lite.baselines.PCABaseline`."""
    def reconstruct(batch):
        return torch.from_numpy(pca.reconstruct(batch["disp"]))
    return reconstruct


def summarize(err) -> dict:
    """{'mean', 'std', 'median'} (mm) over every vertex of every frame of ``err`` (any shape,
    e.g. (M, K) from :func:`per_vertex_errors`); NaN for an empty array."""
    e = np.asarray(err, dtype=np.float64).ravel()
    if e.size == 0:
        return {"mean": math.nan, "std": math.nan, "median": math.nan}
    return {"mean": float(e.mean()), "std": float(e.std()), "median": float(np.median(e))}


def evaluate_models(models: dict, data, splits: dict, mask=None, split_names=SPLITS, batch_size: int = 64,
                    progress: bool = False) -> list:
    """Table 2's numbers: for each ``name → reconstruct`` of ``models`` and each split of
    ``split_names`` ('test': held-out sequences, 'unseen_pose': held-out motion types; index
    arrays from :func:`~cape_lite.datasets.split`), a row dict ``name, split, mean, std,
    median`` (mm, over the masked vertices of every frame) and ``n_frames``. An empty split
    gives NaN numbers and n_frames 0."""
    missing = [s for s in split_names if s not in splits]
    if missing:
        raise ValueError(f"splits lacks {missing}: expected a dict with keys {list(split_names)} (datasets.split(data))")
    rows = []
    for name, rec in models.items():
        for s in split_names:
            idx = np.asarray(splits[s])
            err = per_vertex_errors(rec, data, idx, mask, batch_size=batch_size, progress=progress) if idx.size else np.empty((0, 0))
            rows.append({"name": str(name), "split": s, **summarize(err), "n_frames": int(idx.size)})
    return rows


class ClothingTypeJudge:
    """Which clothing type does a displacement field look like? A logistic regression on the
    ``nz`` PCA codes of the field's *coverage* — 1 where |D| exceeds ``coverage_mm``, else 0 —
    fitted on real training frames (scikit-learn). Coverage is what tells the four types apart
    (sleeve and leg lengths); the displacements themselves would let each garment's looseness
    and folds dominate the codes (on SynthCAPE v3 a judge on raw D told held-out garments apart
    no better than chance on the shipped sample). ``judge(disp)`` (M, N, 3) → (M,) int indices
    into ``CLOTHING_TYPES``; ``judge.accuracy(data, idx)`` its accuracy on real frames (the
    reference for :func:`sample_type_accuracy`)."""

    def __init__(self, data, train_idx, nz: int = 18, seed: int = 0, coverage_mm: float = 3.0):
        from sklearn.decomposition import PCA
        from sklearn.linear_model import LogisticRegression
        from .datasets import frame_indices
        idx = frame_indices(data, train_idx)
        labels = np.asarray(data.outfit)[idx]
        if len(set(labels.tolist())) < 2:
            raise ValueError("the judge needs training frames of at least two clothing types")
        if not coverage_mm > 0:
            raise ValueError(f"coverage_mm must be > 0, got {coverage_mm!r}")
        self.coverage_m = coverage_mm / 1000.0
        x = self._coverage(data.disp[idx])
        self.pca = PCA(min(nz, len(idx) - 1, x.shape[1]), random_state=seed).fit(x)
        self.classifier = LogisticRegression(max_iter=5000).fit(self.pca.transform(x), labels)

    def _coverage(self, disp) -> np.ndarray:
        d = np.asarray(disp, dtype=np.float64)
        return (np.linalg.norm(d, axis=-1) > self.coverage_m).astype(np.float64)

    def __call__(self, disp) -> np.ndarray:
        d = disp.detach().cpu().numpy() if isinstance(disp, torch.Tensor) else np.asarray(disp)
        return self.classifier.predict(self.pca.transform(self._coverage(d))).astype(np.int64)

    def accuracy(self, data, indices) -> float:
        from .datasets import frame_indices
        idx = frame_indices(data, indices)
        return float((self(data.disp[idx]) == np.asarray(data.outfit)[idx]).mean())


def sample_type_accuracy(model, data, judge: ClothingTypeJudge, pose_indices, n_per_type: int = 200,
                         temperature: float = 1.0, seed: int = 0) -> dict:
    """How often a prior sample honours its clothing type: for each type c, decode ``n_per_type``
    codes z ~ N(0, temperature² I) under c and the poses of random frames of ``pose_indices``,
    and let ``judge`` say which type each looks like. Returns {'per_type': {name: fraction},
    'mean': float, 'confusion': (4, 4) int array, rows requested, columns judged}."""
    from .datasets import frame_indices
    from .clothing import CLOTHING_TYPES, clothing_one_hot
    if not model.config.conditional:
        raise ValueError("sample_type_accuracy needs a conditional model (the clothing type is its condition)")
    if n_per_type < 1 or not (temperature >= 0 and math.isfinite(temperature)):
        raise ValueError(f"n_per_type must be ≥ 1 and temperature a finite number ≥ 0, got {n_per_type}, {temperature}")
    idx = frame_indices(data, pose_indices)
    rng = np.random.default_rng(seed)
    g = torch.Generator().manual_seed(seed)
    p = next(model.parameters())
    rot = torch.from_numpy(np.ascontiguousarray(data.rot[rng.choice(idx, n_per_type)])).to(p)
    conf = np.zeros((len(CLOTHING_TYPES), len(CLOTHING_TYPES)), dtype=np.int64)
    was = model.training
    model.eval()
    try:
        for c in range(len(CLOTHING_TYPES)):
            clo = clothing_one_hot(c, n_per_type).to(p)
            z = (float(temperature) * torch.randn(n_per_type, model.config.nz, generator=g)).to(p)
            with torch.no_grad():
                judged = judge(model.decode(z, rot, clo))
            conf[c] = np.bincount(judged, minlength=len(CLOTHING_TYPES))
    finally:
        model.train(was)
    per_type = {CLOTHING_TYPES[c]: float(conf[c, c] / n_per_type) for c in range(len(CLOTHING_TYPES))}
    return {"per_type": per_type, "mean": float(np.mean(list(per_type.values()))), "confusion": conf}


def _ordered(rows):
    names, splits = [], []
    for r in rows:
        if r["name"] not in names:
            names.append(r["name"])
        if r["split"] not in splits:
            splits.append(r["split"])
    splits.sort(key=lambda s: SPLITS.index(s) if s in SPLITS else len(SPLITS))
    return names, splits


def table2_markdown(rows, digits: int = 2) -> str:
    """Rows of :func:`evaluate_models` as a Markdown table like the paper's Table 2: one line
    per method; per split, 'mean ± std (mm)' and 'median (mm)' (— where a split is empty)."""
    names, splits = _ordered(rows)
    by = {(r["name"], r["split"]): r for r in rows}
    head = ["Method"]
    for s in splits:
        t = SPLIT_TITLES.get(s, s)
        head += [f"{t}: mean ± std (mm)", f"{t}: median (mm)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join([":---"] + ["---:"] * (len(head) - 1)) + "|"]
    for n in names:
        cells = [n]
        for s in splits:
            r = by.get((n, s))
            if r is None or not np.isfinite(r["mean"]):
                cells += ["—", "—"]
            else:
                cells += [f"{r['mean']:.{digits}f} ± {r['std']:.{digits}f}", f"{r['median']:.{digits}f}"]
        lines.append("| " + " | ".join(cells) + " |")
    n_frames = {s: sorted({int(r["n_frames"]) for r in rows if r["split"] == s}) for s in splits}
    note = "; ".join(f"{SPLIT_TITLES.get(s, s)}: {'/'.join(map(str, v))} frames" for s, v in n_frames.items())
    return "\n".join(lines) + f"\n\nPer-vertex auto-encoding error over the clothed region ({note}).\n"


def save_table2(rows, path_csv) -> Path:
    """Write the rows as CSV (columns name, split, mean, std, median, n_frames; mm), atomically."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (repr(float(r[k])) if k in ("mean", "std", "median") else r[k]) for k in CSV_FIELDS})
    return atomic_write_bytes(path_csv, buf.getvalue().encode())


def load_table2(path_csv) -> list:
    """Read a CSV written by :func:`save_table2` back into row dicts."""
    with open(path_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or set(CSV_FIELDS) - set(rows[0]):
        raise ValueError(f"{path_csv} is not a Table 2 CSV (expected the columns {list(CSV_FIELDS)})")
    return [{"name": r["name"], "split": r["split"], "mean": float(r["mean"]), "std": float(r["std"]),
             "median": float(r["median"]), "n_frames": int(r["n_frames"])} for r in rows]


# --------------------------------------------------------------------------------------
# the whole table
# --------------------------------------------------------------------------------------

_RUN_FILE = "table2_run.json"




def _plain(x):
    from dataclasses import asdict, is_dataclass
    d = x.to_dict() if hasattr(x, "to_dict") else asdict(x) if is_dataclass(x) else dict(x)
    return json.loads(json.dumps(d, default=lambda o: list(o) if isinstance(o, tuple) else str(o)))


def _run_key(cfg, train_cfg, data, train_idx) -> dict:
    """What a PCA fit must share with this one to be reused (the networks' runs are identified by
    their checkpoints, see :func:`_train_model`)."""
    from .checkpoint import RESUMABLE_FIELDS, dataset_hash, index_hash  # the checkpoint's own identity of a run
    tc = {k: v for k, v in _plain(train_cfg).items() if k not in RESUMABLE_FIELDS}
    return {"model_config": None if cfg is None else _plain(cfg), "train_config": tc,
            "data": dataset_hash(data), "train_idx": index_hash(np.asarray(train_idx, dtype=np.int64))}


def _read_run(folder: Path):
    try:
        return json.loads((folder / _RUN_FILE).read_text())
    except (OSError, ValueError):
        return None


def _write_run(folder: Path, key: dict, finished: bool):
    atomic_write_bytes(folder / _RUN_FILE, json.dumps({"key": key, "finished": finished}, indent=1).encode())


def _fit_pca(folder: Path, nz, data, train_idx, retrain):
    from .baselines import PCABaseline, PCAFileError
    path = folder / "pca.npz"
    key = _run_key(None, {"nz": nz}, data, train_idx)
    run = _read_run(folder)
    if not retrain and path.exists() and run and run.get("finished") and run.get("key") == key:
        try:
            return PCABaseline.load(path, num_vertices=data.num_vertices)
        except PCAFileError as e:
            warnings.warn(f"{path}: could not reuse the PCA baseline ({e}); fitting it again")
    pca = PCABaseline(nz).fit(data.disp[train_idx])
    pca.save(path)
    _write_run(folder, key, True)
    return pca


def _train_model(folder: Path, cfg, train_overrides, profile, data, train_idx, retrain, device, progress, val_idx=None):
    """The trainer's own resume decides: a finished run of the same network, training config,
    data and frames (the checkpoint's identity checks) is loaded as it is, a shorter or
    interrupted one continues; a checkpoint that cannot be resumed (another configuration,
    corrupt, or trained past this run's end) is replaced by a fresh run."""
    from .checkpoint import CheckpointError
    from .config import train_config
    from .train import Trainer
    tcfg = train_config(profile, **train_overrides)

    def trainer():
        return Trainer(cfg, tcfg, data, train_idx, folder, val_idx=val_idx, device=device, progress=progress)
    tr = trainer()
    if not retrain and tr.checkpoint_path.exists():
        try:
            tr.fit(resume=True)
            if tr.step == tr.total_steps:
                return tr.model.eval()
            reason = f"it was trained for {tr.step} steps, more than this run's {tr.total_steps}"
        except CheckpointError as e:
            reason = str(e)
        warnings.warn(f"{tr.checkpoint_path}: not resumable ({reason}); training afresh")
        tr = trainer()
    tr.fit(resume=False)
    return tr.model.eval()


def run_table2(profile=None, out_dir=None, nz: int = 18, data=None, retrain: bool = False, progress: bool = True,
               *, splits=None, train_overrides: dict | None = None, methods=None, device=None,
               batch_size: int = 64) -> list:
    """Rebuild Table 2: for each row of :func:`~cape_lite.baselines.table2_variants`, fit PCA on
    the training frames or train the network with :class:`~cape_lite.train.Trainer` into
    ``out_dir/<slug>/`` (a finished run is reused unless ``retrain``; an unfinished one with the
    same configuration and data is resumed), evaluate on 'test' and 'unseen_pose' over the
    clothed region, write ``table2.csv`` and ``table2.md`` in ``out_dir`` and return the rows
    (see :func:`evaluate_models`).

    ``data``: a ClothingData (default: the profile's SynthCAPE, :func:`~cape_lite.datasets.make_synthcape`);
    ``splits``: default ``datasets.split(data)``; ``out_dir``: default
    ``config.cache_dir()/table2/<profile>-nz<nz>``; ``train_overrides``: TrainConfig fields for
    every network (e.g. ``{'max_steps': 10}``); ``methods``: a subset of the row names.
    The networks are built on the data's body."""
    from .baselines import TABLE2_MODELS, slug, table2_variants
    from .config import cache_dir, get_profile
    from .body import load_body_cached
    from .splits import split
    from .synthcape import SynthSpec, make_synthcape
    from .model import clothed_region_mask
    pname = get_profile(profile).name
    if data is None:
        _, data = make_synthcape(SynthSpec.from_profile(pname), progress=progress)
    body_name = data.meta.get("body", {}).get("name")
    if not body_name:
        raise ValueError("data.meta['body']['name'] is missing: load the data with cape_lite.datasets.load")
    body = load_body_cached(body_name)
    if body.num_vertices != data.num_vertices:
        raise ValueError(f"the data has {data.num_vertices} vertices but its body {body_name!r} has {body.num_vertices}")
    splits = split(data) if splits is None else splits
    for s in ("train",) + SPLITS:
        if s not in splits:
            raise ValueError(f"splits lacks {s!r}: expected {{'train', 'test', 'unseen_pose'}} index arrays (datasets.split)")
    train_idx = np.asarray(splits["train"], dtype=np.int64)
    if train_idx.size == 0:
        raise ValueError("the training split is empty")
    out_dir = Path(out_dir) if out_dir is not None else cache_dir() / "table2" / f"{pname}-nz{nz}"
    out_dir.mkdir(parents=True, exist_ok=True)
    variants = table2_variants(pname, nz=nz, train_overrides=train_overrides, body=body_name)
    if methods is not None:
        unknown = [m for m in methods if m not in TABLE2_MODELS]
        if unknown:
            raise ValueError(f"unknown Table 2 methods {unknown}: expected some of {list(TABLE2_MODELS)}")
        variants = {k: v for k, v in variants.items() if k in set(methods)}
    mask = clothed_region_mask(body)
    rows = []
    for name, (cfg, over) in variants.items():
        folder = out_dir / slug(name)
        folder.mkdir(parents=True, exist_ok=True)
        if progress:
            print(f"Table 2: {name} → {folder}")
        if cfg is None:
            rec = pca_reconstructor(_fit_pca(folder, nz, data, train_idx, retrain))
        else:
            rec = model_reconstructor(_train_model(folder, cfg, over, pname, data, train_idx, retrain, device, progress,
                                                      val_idx=splits["test"]))
        rows += evaluate_models({name: rec}, data, splits, mask, batch_size=batch_size)
        save_table2(rows, out_dir / "table2.csv")  # the rows so far: an interrupted run keeps them
    atomic_write_bytes(out_dir / "table2.md", table2_markdown(rows).encode())
    return rows
