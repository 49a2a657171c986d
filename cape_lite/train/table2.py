"""The paper's Table 2, rebuilt: every row trained with several seeds, measured by mean error and
by metrics that see detail, with confidence intervals over held-out sequences, two reference rows
that show what the data makes easy, and the paper's own numbers alongside. Taught in
``notebooks/05_training_and_evaluation.ipynb``; ``python -m cape_lite evaluate`` runs it.

* :func:`run_table2` — for each row of :func:`~cape_lite.nn.baselines.table2_variants` and each seed,
  fit PCA or train the network (:class:`~cape_lite.train.trainer.Trainer`, resumable) into
  ``out_dir/<row>/seed-<s>/`` and measure it there (``metrics.npz``: each held-out frame's
  errors); the table is assembled from every finished run found in ``out_dir``, so several
  processes can share one folder, each training its own rows and seeds.
* the measures, per frame of the 'test' (held-out sequences), 'unseen_pose' (held-out motion
  types) and 'unseen_outfit' (held-out subjects' outfits) splits, over the clothed region (:func:`~cape_lite.train.evaluate.frame_metrics`): mean
  per-vertex Euclidean error (Table 2's number), its error in the high band of the graph
  spectrum (``high_mm``: what smoothing loses, :mod:`cape_lite.data.detail`), and the angle between
  true and reconstructed surface normals (``normal_deg``);
* :func:`summarize_table2` — one line per row and split: the mean over seeds, their spread (the
  standard deviation across seeds), a 95 % bootstrap interval over held-out sequences of the
  seed-averaged per-frame error, and the detail measures;
* :data:`REFERENCE_ROWS` — the pose-blind *first-frame* predictor (every frame of a sequence
  predicted by its own first frame: knows the garment, not the pose) and the *sequence mean*
  (an oracle that knows every frame of the sequence): a model that does not beat the first is
  not using the pose at all;
* :data:`PAPER_TABLE2` — the paper's own Table 2 (mean per-vertex error in mm, male / female),
  cited beside the course's rows.
* :data:`RELEASE_TABLE2` — the official release's Table 2 (its README: the paper's networks
  retrained on the public CAPE dataset, 6890 vertices, n_z = 18), for reading the course's
  table next to it.

Rows are dicts ``name, split, seed, mean, std, median, high_mm, low_mm, normal_deg, n_frames``
(mm, degrees); ``std`` and ``median`` are over every clothed vertex of every frame, as the paper.

* :data:`GENERATOR_FIELDS` — the generator measures of :mod:`cape_lite.sample.measures` (chapter 06)
  as optional columns of the summary (:func:`add_generator_measures`): painted skin, holes, |D| on
  always-bare skin, the change off the drape's moving region, type switch, diversity. Only rows whose
  generator was measured carry them (NaN elsewhere), and the drape's own numbers stand in a reference
  row of the split ``'generator'`` (:data:`DRAPE_ROW`), which :func:`load_table2` leaves out unless
  asked (``references=True``): it has no auto-encoding error.
"""
from __future__ import annotations

import csv
import io
import json
import math
import warnings
from pathlib import Path

import numpy as np

from .._io import atomic_savez, atomic_write_bytes
from .evaluate import (SPLITS, SPLIT_TITLES, bootstrap_mean_ci, frame_metrics, model_reconstructor, pca_reconstructor,
                       pose_linear_reconstructor)
from ..nn.baselines import TABLE2_MODELS, PCABaseline, PCAFileError, PoseLinearBaseline, slug, table2_variants
from .checkpoint import dataset_hash, index_hash, relevant_model_dict, relevant_train_dict, CheckpointError
from ..config import train_config, cache_dir, get_profile
from .trainer import Trainer
from ..body.smpl import load_body_cached
from ..data.splits import split
from ..data.synthcape import SynthSpec, make_synthcape
from ..nn.model import clothed_region_mask

__all__ = ["run_table2", "summarize_table2", "table2_markdown", "save_table2", "load_table2", "load_runs",
           "first_frame_reconstructor", "sequence_mean_reconstructor", "REFERENCE_ROWS", "RELEASE_TABLE2", "PAPER_TABLE2",
           "release_table2_markdown",
           "CSV_FIELDS", "SUMMARY_FIELDS", "FRAME_METRICS", "GENERATOR_FIELDS", "GENERATOR_SPLIT", "DRAPE_ROW",
           "add_generator_measures"]

CSV_FIELDS = ("name", "split", "seed", "mean", "std", "median", "high_mm", "low_mm", "normal_deg", "n_frames")
SUMMARY_FIELDS = ("name", "split", "n_seeds", "mean", "seed_sd", "ci_lo", "ci_hi", "median", "high_mm",
                  "normal_deg", "n_frames")
#: optional summary columns: the generator measures (:func:`cape_lite.sample.measures.summarize`)
GENERATOR_FIELDS = ("painted_pct", "holes_pct", "bare_mm", "offregion_mm", "type_switch_pct", "diversity")
#: the split of the rows that carry only generator measures (the drape's reference row)
GENERATOR_SPLIT = "generator"
#: the drape's reference row for the generator measures (fresh garments draped cold)
DRAPE_ROW = "drape (fresh garments)"
FRAME_METRICS = ("mean_mm", "high_mm", "low_mm", "normal_deg")
_RUN_FILE = "table2_run.json"
_METRICS_FILE = "metrics.npz"
METRICS_VERSION = 1

#: the paper's Table 2 (Ma et al., CVPR 2020): mean per-vertex error in mm on the CAPE scans,
#: (male, female), under the course's row names — cited, never measured here
PAPER_TABLE2 = {"PCA": (5.65, 4.82), "CoMA-1": (6.23, 4.69), "CoMA-4": (6.87, 4.86), "CAPE": (5.54, 4.21),
                "CAPE w/o discriminator": (5.65, 4.31), "CAPE w/o res-block": (5.60, 4.27),
                "CAPE w/o edge loss": (5.93, 4.32)}

#: what a table row measures against: not models, but what the data gives away
REFERENCE_ROWS = ("first frame (pose-blind)", "sequence mean (oracle)")

#: The official release's Table 2 (github.com/qianlim/CAPE, README "Performance"): per-vertex
#: auto-encoding error in mm of the paper's networks retrained on the public CAPE dataset (which
#: "slightly differs from what we used in the paper"), n_z = 18, on its male and female test sets
#: (5128 / 5441 frames of held-out sequences): {row: {test set: (mean, std, median)}}. The release
#: gives no ablation rows; the paper's own Table 2 (CVPR 2020) is on its authors' earlier data.
RELEASE_TABLE2 = {
    "PCA": {"male": (7.13, 5.27, 5.79), "female": (3.87, 3.02, 3.10)},
    "CoMA-4": {"male": (7.32, 5.57, 5.85), "female": (4.38, 3.33, 3.55)},
    "CoMA-1": {"male": (6.50, 5.35, 5.02), "female": (3.86, 3.09, 3.07)},
    "CAPE": {"male": (6.15, 5.30, 4.64), "female": (3.61, 3.01, 2.82)},
}


def release_table2_markdown() -> str:
    """:data:`RELEASE_TABLE2` as Markdown, in the course table's row order."""
    lines = ["| Method | male: mean ± std (mm) | male: median | female: mean ± std (mm) | female: median |",
             "|:---|---:|---:|---:|---:|"]
    for name, by in RELEASE_TABLE2.items():
        cells = [name] + [x for g in ("male", "female") for x in (f"{by[g][0]:.2f} ± {by[g][1]:.2f}", f"{by[g][2]:.2f}")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n\nThe official release's README (networks retrained on the public CAPE data, n_z = 18).\n"


# --------------------------------------------------------------------------------------
# reference rows
# --------------------------------------------------------------------------------------

def _first_frames(data) -> np.ndarray:
    """(M,) index of each frame's sequence's first frame."""
    first = np.empty(len(data.seq_id), dtype=np.int64)
    for idx in data.sequences().values():
        first[idx] = idx[0]
    return first


def first_frame_reconstructor(data):
    """The pose-blind reference: every frame 'reconstructed' as its sequence's first frame (the
    garment known, the pose ignored). A reconstructor (see :mod:`cape_lite.train.evaluate`) that reads
    the batch's frame ``index``."""
    import torch
    first = _first_frames(data)

    def reconstruct(batch):
        j = batch["index"].cpu().numpy()
        return torch.from_numpy(np.ascontiguousarray(data.disp[first[j]])).float()
    return reconstruct


def sequence_mean_reconstructor(data):
    """The oracle reference: every frame 'reconstructed' as the mean of its sequence's frames
    (it has seen the test frames; what is left is pose-driven variation within a sequence)."""
    import torch
    seqs = data.sequences()
    means = {s: data.disp[idx].astype(np.float64).mean(0) for s, idx in seqs.items()}

    def reconstruct(batch):
        j = batch["index"].cpu().numpy()
        return torch.from_numpy(np.stack([means[int(data.seq_id[i])] for i in j])).float()
    return reconstruct


# --------------------------------------------------------------------------------------
# one run's measurement, on disk
# --------------------------------------------------------------------------------------

def _measure(name, seed, rec, data, splits, body, mask, batch_size) -> tuple[list, dict]:
    rows, frames = [], {}
    for s in SPLITS:
        idx = np.asarray(splits[s], dtype=np.int64)
        if idx.size == 0:
            rows.append({"name": name, "split": s, "seed": seed, **{k: math.nan for k in CSV_FIELDS[3:9]},
                         "n_frames": 0})
            continue
        m = frame_metrics(rec, data, idx, body, mask, batch_size=batch_size)
        rows.append({"name": name, "split": s, "seed": seed, "mean": float(m["vertex_mean"]),
                     "std": float(m["vertex_std"]), "median": float(m["vertex_median"]),
                     "high_mm": float(m["high_mm"].mean()), "low_mm": float(m["low_mm"].mean()),
                     "normal_deg": float(m["normal_deg"].mean()), "n_frames": int(idx.size)})
        for k in FRAME_METRICS:
            frames[f"{s}/{k}"] = m[k]
        frames[f"{s}/index"] = idx
    return rows, frames


def _save_metrics(folder: Path, key: dict, rows: list, frames: dict) -> Path:
    meta = {"version": METRICS_VERSION, "key": key, "rows": rows}
    return atomic_savez(folder / _METRICS_FILE, meta=np.array(json.dumps(meta)), **frames)


def _load_metrics(folder: Path, key: dict | None = None, within: dict | None = None):
    """(rows, frames) of a run measured in ``folder``, or None (missing, unreadable, another
    ``key``, or a key that lacks one of the items of ``within``)."""
    path = folder / _METRICS_FILE
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            frames = {k: z[k] for k in z.files if k != "meta"}
    except (OSError, ValueError, KeyError) as e:
        warnings.warn(f"{path}: unreadable ({e}); measuring again")
        return None
    got = meta.get("key") or {}
    if meta.get("version") != METRICS_VERSION or (key is not None and got != key) or \
            (within is not None and any(got.get(k) != v for k, v in within.items())):
        return None
    return meta["rows"], frames


def load_runs(out_dir, within: dict | None = None) -> tuple[list, dict]:
    """Every measured run under ``out_dir`` (``<row>/seed-<s>/metrics.npz``, written by
    :func:`run_table2`, by any process): (rows, {(name, seed): frames}) in Table 2's order;
    ``within``: only runs measured on these data and splits (run_table2 passes its own)."""
    out_dir = Path(out_dir)
    found = []
    for path in sorted(out_dir.glob(f"*/seed-*/{_METRICS_FILE}")):
        got = _load_metrics(path.parent, within=within)
        if got is not None and got[0]:
            found.append(got)
    order = list(REFERENCE_ROWS) + list(TABLE2_MODELS)
    rank = lambda r: (order.index(r["name"]) if r["name"] in order else len(order), r["seed"])  # noqa: E731
    rows, frames = [], {}
    for rs, fr in found:
        rows += rs
        frames[(rs[0]["name"], int(rs[0]["seed"]))] = fr
    rows.sort(key=lambda r: (rank(r), SPLITS.index(r["split"]) if r["split"] in SPLITS else 9))
    return rows, frames


# --------------------------------------------------------------------------------------
# the table
# --------------------------------------------------------------------------------------

def summarize_table2(rows, frames, data, n_boot: int = 2000, seed: int = 0) -> list:
    """One line per (row, split) from per-seed rows and their per-frame metrics (:func:`load_runs`):
    ``n_seeds``; ``mean`` the mean over seeds of the mean per-vertex error; ``seed_sd`` the
    standard deviation across seeds (0 for one seed); ``ci_lo``/``ci_hi`` a 95 % bootstrap
    interval over held-out **sequences** of the per-frame error averaged over the seeds
    (``bootstrap_mean_ci``); ``median``, ``high_mm``, ``normal_deg`` means over seeds."""
    names, splits_seen = [], []
    for r in rows:
        if r["name"] not in names:
            names.append(r["name"])
        if r["split"] not in splits_seen:
            splits_seen.append(r["split"])
    out = []
    for n in names:
        for s in splits_seen:
            rs = [r for r in rows if r["name"] == n and r["split"] == s and r["n_frames"] > 0]
            if not rs:
                continue
            seeds = sorted(int(r["seed"]) for r in rs)
            per_frame = [frames[(n, sd)][f"{s}/mean_mm"] for sd in seeds if (n, sd) in frames]
            idx = frames[(n, seeds[0])][f"{s}/index"] if (n, seeds[0]) in frames else None
            means = np.array([r["mean"] for r in rs], dtype=np.float64)
            line = {"name": n, "split": s, "n_seeds": len(rs), "mean": float(means.mean()),
                    "seed_sd": float(means.std(ddof=1)) if len(rs) > 1 else 0.0,
                    "median": float(np.mean([r["median"] for r in rs])),
                    "high_mm": float(np.mean([r["high_mm"] for r in rs])),
                    "normal_deg": float(np.mean([r["normal_deg"] for r in rs])), "n_frames": int(rs[0]["n_frames"])}
            if per_frame and idx is not None and all(len(p) == len(idx) for p in per_frame):
                _, lo, hi = bootstrap_mean_ci(np.mean(per_frame, axis=0), data.seq_id[idx], n_boot=n_boot, seed=seed)
            else:
                lo = hi = math.nan
            line.update(ci_lo=float(lo), ci_hi=float(hi))
            out.append(line)
    return out


def table2_markdown(rows, digits: int = 2) -> str:
    """Markdown like the paper's Table 2. Per-seed rows (:func:`run_table2`'s): one line per row
    and seed, 'mean ± std' and 'median' per split. Summary lines (:func:`summarize_table2`'s):
    'mean ± spread across seeds [95 % CI over sequences]', the median, the high-band error and
    the normal error per split. '—' where a split is empty."""
    summary = bool(rows) and "n_seeds" in rows[0]
    names, splits = [], []
    for r in rows:
        key = r["name"] if summary else (r["name"], r.get("seed", 0))
        if key not in names:
            names.append(key)
        if r["split"] not in splits:
            splits.append(r["split"])
    splits.sort(key=lambda s: SPLITS.index(s) if s in SPLITS else len(SPLITS))
    by = {((r["name"] if summary else (r["name"], r.get("seed", 0))), r["split"]): r for r in rows}
    head = ["Method"] + ([] if summary else ["seed"])
    for s in splits:
        t = SPLIT_TITLES.get(s, s)
        head += ([f"{t}: mean ± seed sd [95 % CI] (mm)", "median (mm)", "high band (mm)", "normals (°)"]
                 if summary else [f"{t}: mean ± std (mm)", f"{t}: median (mm)"])
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join([":---"] * (1 if summary else 2) + ["---:"] * (len(head) - (1 if summary else 2))) + "|"]
    for key in names:
        cells = [key] if summary else [key[0], str(key[1])]
        for s in splits:
            r = by.get((key, s))
            width = 4 if summary else 2
            if r is None or not np.isfinite(r["mean"]):
                cells += ["—"] * width
            elif summary:
                sd = f" ± {r['seed_sd']:.{digits}f}" if r["n_seeds"] > 1 else ""
                ci = f" [{r['ci_lo']:.{digits}f}, {r['ci_hi']:.{digits}f}]" if np.isfinite(r["ci_lo"]) else ""
                cells += [f"{r['mean']:.{digits}f}{sd}{ci}", f"{r['median']:.{digits}f}", f"{r['high_mm']:.{digits}f}",
                          f"{r['normal_deg']:.1f}"]
            else:
                cells += [f"{r['mean']:.{digits}f} ± {r['std']:.{digits}f}", f"{r['median']:.{digits}f}"]
        lines.append("| " + " | ".join(cells) + " |")
    n_frames = {s: sorted({int(r["n_frames"]) for r in rows if r["split"] == s}) for s in splits}
    note = "; ".join(f"{SPLIT_TITLES.get(s, s)}: {'/'.join(map(str, v))} frames" for s, v in n_frames.items())
    extra = (" Seeds: " + ", ".join(f"{r['name']} {r['n_seeds']}" for r in rows if r["split"] == splits[0]) + "."
             if summary else "")
    return "\n".join(lines) + f"\n\nPer-vertex auto-encoding error over the clothed region ({note}).{extra}\n"


def _fmt(k, v):
    return repr(float(v)) if isinstance(v, float) else v


def save_table2(rows, path_csv) -> Path:
    """Write per-seed rows (CSV_FIELDS) or summary lines (SUMMARY_FIELDS, and GENERATOR_FIELDS when
    any line has one) as CSV, atomically; a missing or NaN number is written as an empty cell."""
    fields = SUMMARY_FIELDS if rows and "n_seeds" in rows[0] else CSV_FIELDS
    if fields == SUMMARY_FIELDS and any(k in r for r in rows for k in GENERATOR_FIELDS):
        fields = fields + GENERATOR_FIELDS
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: _cell(k, r.get(k, 0 if k == "seed" else math.nan)) for k in fields})
    return atomic_write_bytes(path_csv, buf.getvalue().encode())


def _cell(k, v):
    return "" if isinstance(v, float) and not math.isfinite(v) and k in GENERATOR_FIELDS else _fmt(k, v)


def _number(x: str) -> float:
    return float(x) if x not in ("", None) else math.nan


def load_table2(path_csv, references: bool = False) -> list:
    """Read a CSV written by :func:`save_table2` (per-seed rows or summary lines) back into dicts.
    Summary lines carry the :data:`GENERATOR_FIELDS` too (NaN where a cell is empty or the file
    has no such column); rows of the split :data:`GENERATOR_SPLIT` (the drape's reference row,
    no auto-encoding error) only with ``references=True``."""
    try:
        with open(path_csv, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        raise FileNotFoundError(f"cannot read the Table 2 CSV {path_csv}: {e}") from e
    if not rows:
        raise ValueError(f"{path_csv} is not a Table 2 CSV: no rows")
    fields = SUMMARY_FIELDS if "n_seeds" in rows[0] else CSV_FIELDS
    if set(fields) - set(rows[0]):
        raise ValueError(f"{path_csv} is not a Table 2 CSV (expected the columns {list(fields)}, "
                         f"got {list(rows[0])})")
    if fields == SUMMARY_FIELDS:
        fields = fields + GENERATOR_FIELDS
    ints = ("seed", "n_frames", "n_seeds")
    return [{k: (int(r[k]) if k in ints else r[k] if k in ("name", "split") else _number(r.get(k))) for k in fields}
            for r in rows if references or r.get("split") != GENERATOR_SPLIT]


def add_generator_measures(path_csv, by_name: dict, drape: dict | None = None) -> Path:
    """Put the generator measures into a Table 2 summary CSV, in place: ``by_name`` {row name:
    :func:`cape_lite.sample.measures.summarize`'s dict} fills :data:`GENERATOR_FIELDS` on every split
    of those rows; the other rows keep theirs (empty when never measured). ``drape``: a summary whose
    ``drape_…`` values become the :data:`DRAPE_ROW` reference row (split :data:`GENERATOR_SPLIT`),
    replacing an earlier one. Returns the path."""
    rows = load_table2(path_csv, references=True)
    if "n_seeds" not in rows[0]:
        raise ValueError(f"{path_csv} holds per-seed rows: the generator measures go into the summary CSV")
    names = {r["name"] for r in rows}
    missing = set(by_name) - names
    if missing:
        raise ValueError(f"no rows named {sorted(missing)} in {path_csv} (it has {sorted(names)})")
    for r in rows:
        if r["name"] in by_name:
            r.update({k: float(by_name[r["name"]].get(k, math.nan)) for k in GENERATOR_FIELDS})
    rows = [r for r in rows if r["name"] != DRAPE_ROW]
    if drape is not None:
        ref = {k: math.nan for k in SUMMARY_FIELDS}
        ref.update(name=DRAPE_ROW, split=GENERATOR_SPLIT, n_seeds=1, n_frames=0)
        ref.update({k: float(drape.get(f"drape_{k}", math.nan)) for k in GENERATOR_FIELDS})
        rows.append(ref)
    return save_table2(rows, path_csv)


# --------------------------------------------------------------------------------------
# the whole table
# --------------------------------------------------------------------------------------

def _plain(x):
    from dataclasses import asdict, is_dataclass
    d = x.to_dict() if hasattr(x, "to_dict") else asdict(x) if is_dataclass(x) else dict(x)
    return json.loads(json.dumps(d, default=lambda o: list(o) if isinstance(o, tuple) else str(o)))


def _run_key(cfg, train_cfg, data, train_idx) -> dict:
    """What a fit or a measurement must share with this one to be reused (the networks' runs are
    identified by their checkpoints, see :func:`_train_model`)."""
    tc = relevant_train_dict(_plain(train_cfg), bool(cfg is not None and cfg.discriminator))
    return {"model_config": None if cfg is None else relevant_model_dict(_plain(cfg)), "train_config": tc,
            "data": dataset_hash(data), "train_idx": index_hash(np.asarray(train_idx, dtype=np.int64))}


def _read_run(folder: Path):
    try:
        return json.loads((folder / _RUN_FILE).read_text())
    except (OSError, ValueError):
        return None


def _write_run(folder: Path, key: dict, finished: bool):
    atomic_write_bytes(folder / _RUN_FILE, json.dumps({"key": key, "finished": finished}, indent=1).encode())


def _fit_pca(folder: Path, nz, data, train_idx, retrain):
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
    tcfg = train_config(profile, **train_overrides)

    def trainer():
        return Trainer(cfg, tcfg, data, train_idx, folder, val_idx=val_idx, device=device, progress=progress)
    tr = trainer()
    if not retrain and tr.checkpoint_path.exists():
        try:
            tr.fit(resume=True)
            if tr.step == tr.total_steps:
                return tr.final_model.eval(), tcfg, tr.step
            reason = f"it was trained for {tr.step} steps, more than this run's {tr.total_steps}"
        except CheckpointError as e:
            reason = str(e)
        warnings.warn(f"{tr.checkpoint_path}: not resumable ({reason}); training afresh")
        tr = trainer()
    tr.fit(resume=False)
    return tr.final_model.eval(), tcfg, tr.step


def run_table2(profile=None, out_dir=None, nz: int = 18, data=None, retrain: bool = False, progress: bool = True,
               *, splits=None, train_overrides: dict | None = None, methods=None, seeds=(0,), device=None,
               references: bool = True, batch_size: int = 64) -> list:
    """Rebuild Table 2: for each row of :func:`~cape_lite.nn.baselines.table2_variants` (``methods``:
    a subset of the row names) and each of ``seeds`` (the networks' ``TrainConfig.seed``; PCA
    is deterministic and runs once), fit PCA or train the network into
    ``out_dir/<row>/seed-<s>/`` (a finished run is reused unless ``retrain``; an unfinished one
    with the same configuration and data is resumed) and measure it on 'test', 'unseen_pose' and
    'unseen_outfit' (an empty split gets a row of NaN) over the clothed region (``metrics.npz`` there; reused when its run and data are the same).
    ``references``: the two :data:`REFERENCE_ROWS` too. Writes ``table2.csv`` (every measured
    run found in ``out_dir``, per seed), ``table2_summary.csv`` and ``table2.md``
    (:func:`summarize_table2`) and returns the per-seed rows of this call's runs.

    ``data``: a ClothingData (default: the profile's SynthCAPE, :func:`~cape_lite.data.synthcape.make_synthcape`);
    ``splits``: default ``splits.split(data)``; ``out_dir``: default
    ``config.cache_dir()/table2/<profile>-nz<nz>``; ``train_overrides``: TrainConfig fields for
    every network (e.g. ``{'max_steps': 10}``). The networks are built on the data's body.
    Processes that share ``out_dir`` must run disjoint rows or seeds."""
    pname = get_profile(profile).name
    seeds = tuple(int(s) for s in seeds)
    if not seeds or any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct integers ≥ 0, got {seeds!r}")
    if data is None:
        _, data = make_synthcape(SynthSpec.from_profile(pname), progress=progress)
    body_name = data.meta.get("body", {}).get("name")
    if not body_name:
        raise ValueError("data.meta['body']['name'] is missing: load the data with cape_lite.data.datasets.load")
    body = load_body_cached(body_name)
    if body.num_vertices != data.num_vertices:
        raise ValueError(f"the data has {data.num_vertices} vertices but its body {body_name!r} has {body.num_vertices}")
    splits = split(data) if splits is None else splits
    for s in ("train",) + SPLITS:
        if s not in splits:
            raise ValueError(f"splits lacks {s!r}: expected {{'train', 'test', 'unseen_pose', 'unseen_outfit'}} index arrays (splits.split)")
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
    eval_key = {"data": _run_key(None, {}, data, train_idx)["data"],
                "splits": {s: _run_key(None, {}, data, splits[s])["train_idx"] for s in SPLITS}}
    jobs = []
    if references:
        jobs += [(n, 0, None, None) for n in REFERENCE_ROWS]
    for name, (cfg, over) in variants.items():
        for sd in (seeds[:1] if cfg is None else seeds):
            jobs.append((name, sd, cfg, over))
    for name, sd, cfg, over in jobs:
        folder = out_dir / slug(name) / f"seed-{sd}"
        folder.mkdir(parents=True, exist_ok=True)
        if progress:
            print(f"Table 2: {name}, seed {sd} → {folder}")
        if name in REFERENCE_ROWS:
            key = {**eval_key, "run": name}
            if not retrain and _load_metrics(folder, key) is not None:
                continue
            rec = (first_frame_reconstructor if name == REFERENCE_ROWS[0] else sequence_mean_reconstructor)(data)
        elif TABLE2_MODELS[name][0] == "pose-linear":  # seconds to fit: measured again when its run changed
            key = {**eval_key, "run": _run_key(None, {"nz": nz, "pose_linear": True}, data, train_idx)}
            if not retrain and _load_metrics(folder, key) is not None:
                continue
            t = train_idx
            rec = pose_linear_reconstructor(PoseLinearBaseline(nz).fit(data.disp[t], data.rot[t], data.clo_label[t]))
        elif cfg is None:
            pca = _fit_pca(folder, nz, data, train_idx, retrain)
            key = {**eval_key, "run": _read_run(folder)["key"]}
            if not retrain and _load_metrics(folder, key) is not None:
                continue
            rec = pca_reconstructor(pca)
        else:
            net, tcfg, steps = _train_model(folder, cfg, {**over, "seed": sd}, pname, data, train_idx, retrain, device,
                                            progress, val_idx=splits["test"])
            key = {**eval_key, "run": _run_key(cfg, tcfg, data, train_idx), "steps": steps}
            if tcfg.pose_refit_rank:  # not in the run's identity (it acts after training), but in what is measured
                key["pose_refit_rank"] = int(tcfg.pose_refit_rank)
            if not retrain and _load_metrics(folder, key) is not None:
                continue
            rec = model_reconstructor(net)
        rows, frames = _measure(name, sd, rec, data, splits, body, mask, batch_size)
        _save_metrics(folder, key, rows, frames)  # measured: an interrupted run keeps it
    rows, frames = load_runs(out_dir, within=eval_key)
    save_table2(rows, out_dir / "table2.csv")
    summary = summarize_table2(rows, frames, data)
    save_table2(summary, out_dir / "table2_summary.csv")
    atomic_write_bytes(out_dir / "table2.md", table2_markdown(summary).encode())
    asked = {(name, sd) for name, sd, _, _ in jobs}
    return [r for r in rows if (r["name"], int(r["seed"])) in asked]
