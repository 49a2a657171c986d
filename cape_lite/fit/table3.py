"""The paper's Table 3 (CAPE Sec. 5.3) on SynthCAPE: held-out frames rendered with known cameras
(silhouette + keypoints), fitted by SMPLify and by SMPLify + CAPE (and the silhouette-only
ablation), scored by the per-vertex squared error after a global scale and translation
(:func:`cape_lite.fit.smplify.aligned_vertex_error`). ``python -m cape_lite fit --profile course`` runs
it and writes ``data_samples/checkpoints/table3-<profile>.csv``. Taught in
``notebooks/08_image_fitting.ipynb``.
"""
from __future__ import annotations

import csv
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..body.smpl import BodyModel, load_body_cached
from ..data.clothing import CLOTHING_TYPES
from ..config import FitConfig, data_path, get_profile
from .smplify import (FitError, aligned_vertex_error, check_fit_config, load_pose_prior, project_joints, smplify,
                      smplify_cape)
from ..nn.model import clothed_region_mask
from .render import Camera, render_mask
from ..data.splits import split
from ..data.synthcape import SynthSpec, load_sample, make_synthcape
from ..data.datasets import load
from .._io import atomic_write_bytes

__all__ = ["Examples", "select_examples", "make_examples", "fit_examples", "run_table3", "summarise", "write_table3", "read_table3",
           "Table3FileError"]


@dataclass
class Examples:
    """Fitting examples rendered from known garments: ``index`` (B,) into the dataset, ``clothing``
    names, ``betas``, ``pose``, ``disp`` (the truth), ``vertices`` (B, N, 3) the true clothed mesh
    in the world, ``camera`` (a :class:`Camera` of B), ``masks`` (B, H, W) float {0, 1},
    ``keypoints`` (B, 24, 3), ``looseness`` (B,) the mean |D| on the clothed region (m)."""

    index: np.ndarray
    clothing: list
    betas: torch.Tensor
    pose: torch.Tensor
    disp: torch.Tensor
    vertices: torch.Tensor
    camera: Camera
    masks: torch.Tensor
    keypoints: torch.Tensor
    looseness: torch.Tensor

    def __len__(self):
        return len(self.index)

    def subset(self, i) -> "Examples":
        i = torch.as_tensor(i, dtype=torch.long)
        cam = self.camera
        return Examples(self.index[i.numpy()], [self.clothing[k] for k in i.tolist()], self.betas[i], self.pose[i],
                        self.disp[i], self.vertices[i],
                        Camera(cam.focal[i], cam.center[i], cam.R[i], cam.t[i], cam.size),
                        self.masks[i], self.keypoints[i], self.looseness[i])


def select_examples(data, n: int, seed: int = 0, split_name: str = "test") -> np.ndarray:
    """n frames of the held-out ``split_name`` sequences (a split name or a tuple of them), as
    evenly over the four clothing types (and over sequences within a type) as the split allows;
    sorted."""
    parts = split(data)
    names = (split_name,) if isinstance(split_name, str) else tuple(split_name)
    unknown = [s for s in names if s not in parts]
    if unknown:
        raise FitError(f"unknown split {unknown}: expected some of {sorted(parts)}")
    idx = np.sort(np.concatenate([parts[s] for s in names]))
    if len(idx) == 0:
        raise FitError(f"the dataset has no '{split_name}' frames")
    rng = np.random.default_rng(seed)
    outfit = data.outfit[idx]
    per_type = [idx[outfit == o] for o in range(len(CLOTHING_TYPES))]
    per_type = [rng.permutation(p) for p in per_type if len(p)]
    # spread over sequences first: order each type's frames so that consecutive picks differ in sequence
    ordered = []
    for p in per_type:
        seqs = data.seq_id[p]
        order = np.argsort([np.sum(seqs[:k] == s) for k, s in enumerate(seqs)], kind="stable")
        ordered.append(p[order])
    out, k = [], 0
    while len(out) < min(n, len(idx)):
        for p in ordered:
            if k < len(p) and len(out) < n:
                out.append(int(p[k]))
        k += 1
    return np.sort(np.asarray(out, dtype=np.int64))


def make_examples(body: BodyModel, data, index, cfg: FitConfig, seed: int = 0) -> Examples:
    """Render dataset frames ``index`` as fitting examples: the true clothed mesh (body +
    displacements) seen by a camera at a random distance (``cfg.distance``) and turn about the
    vertical (``cfg.yaw``), its hard mask at ``cfg.image_size``², and as "detections" the true
    joints projected plus Gaussian pixel noise (``cfg.keypoint_noise_px``)."""
    cfg = check_fit_config(cfg)
    index = np.asarray(index, dtype=np.int64)
    B = len(index)
    g = torch.Generator().manual_seed(seed)
    betas = torch.as_tensor(data.betas[index], dtype=body.dtype)
    pose = torch.as_tensor(data.pose[index], dtype=body.dtype).reshape(B, 72)
    disp = torch.as_tensor(data.disp[index], dtype=body.dtype)
    lo, hi = cfg.distance
    dist = lo + (hi - lo) * torch.rand(B, generator=g)
    yaw = (2 * torch.rand(B, generator=g) - 1) * cfg.yaw
    cams = [Camera.front(1, (cfg.image_size, cfg.image_size), focal=cfg.focal, distance=float(d), yaw=float(y))
            for d, y in zip(dist, yaw)]
    cam = Camera(torch.cat([c.focal for c in cams]), torch.cat([c.center for c in cams]),
                 torch.cat([c.R for c in cams]), torch.cat([c.t for c in cams]), cams[0].size)
    with torch.no_grad():
        out = body(betas, pose, displacements=disp)
        masks = render_mask(cam, out.vertices, body.faces)[0].float()
        j2 = project_joints(cam, out.joints)
        j2 = j2 + cfg.keypoint_noise_px * torch.randn(j2.shape, generator=g)
    kp = torch.cat([j2, torch.ones(B, 24, 1)], -1)
    region = torch.as_tensor(clothed_region_mask(body))
    loose = disp[:, region].norm(dim=-1).mean(1)
    names = [CLOTHING_TYPES[int(o)] for o in data.outfit[index]]
    return Examples(index, names, betas, pose, disp, out.vertices, cam, masks, kp, loose)


def fit_examples(body: BodyModel, ex: Examples, cfg: FitConfig, model=None, prior=None,
                 batch: int | None = None, ablation: bool = True, progress: bool = True) -> dict:
    """Run SMPLify, SMPLify + CAPE (and, with ``ablation``, the silhouette fit without clothing)
    on ``ex`` in batches of ``batch`` images; returns {'smplify', 'cape', 'silhouette'} → lists
    of :class:`FitResult` per batch, and the per-example errors (m²) under 'errors'."""
    from tqdm.auto import tqdm
    cfg = check_fit_config(cfg)
    prior = prior or load_pose_prior()
    batch = batch or cfg.batch
    region = clothed_region_mask(body)
    res = {"smplify": [], "cape": [], "silhouette": []}
    errs = {"smplify": [], "cape": [], "silhouette": []}
    for s in tqdm(range(0, len(ex), batch), disable=not progress, desc="fitting"):
        sub = ex.subset(range(s, min(len(ex), s + batch)))
        r0 = smplify(body, sub.keypoints, sub.camera, cfg, prior)
        r1 = smplify_cape(body, sub.keypoints, sub.masks, sub.camera, sub.clothing, r0, model=model, cfg=cfg, prior=prior)
        runs = [("smplify", r0), ("cape", r1)]
        if ablation:
            runs.append(("silhouette", smplify_cape(body, sub.keypoints, sub.masks, sub.camera, sub.clothing, r0,
                                                    cfg=cfg, prior=prior, clothing=False)))
        for k, r in runs:
            res[k].append(r)
            errs[k].append(aligned_vertex_error(r.vertices(body), sub.vertices, region))
    res["errors"] = {k: torch.cat(v).numpy() for k, v in errs.items() if v}
    return res


def run_table3(profile=None, n: int | None = None, out=None, progress: bool = True, seed: int = 0, data=None) -> dict:
    """Table 3 replica: ``n`` (default ``cfg.n_examples``) held-out SynthCAPE frames of the
    profile's data, rendered with known cameras; SMPLify vs SMPLify + CAPE (and the silhouette
    fit without clothing). Writes a CSV (one row per example, then summary rows) to ``out``
    (default ``data_samples/checkpoints/table3-<profile>.csv``) atomically; returns
    {'rows', 'summary', 'path'}. ``data``: a packed dataset (.npz path or ClothingData) on the
    profile's body instead of the profile's SynthCAPE."""
    prof = get_profile(profile)
    cfg = prof.fit
    n = n or cfg.n_examples
    body = load_body_cached(prof.model_body)
    if data is not None:
        data_name = str(data) if not hasattr(data, "disp") else "given"
        data = load(data, body) if not hasattr(data, "disp") else data
    elif prof.dataset == "sample":
        data, data_name = load_sample(), "synthcape-sample"
    else:
        p, data = make_synthcape(SynthSpec.from_profile(prof), progress=progress)
        data_name = p.name
    idx = select_examples(data, n, seed=seed, split_name=cfg.split)
    ex = make_examples(body, data, idx, cfg, seed=seed)
    t0 = time.perf_counter()
    res = fit_examples(body, ex, cfg, progress=progress)
    secs = time.perf_counter() - t0
    e = res["errors"]
    rows = []
    for i in range(len(ex)):
        rows.append({"example": int(ex.index[i]), "clothing": ex.clothing[i], "looseness_mm": round(float(ex.looseness[i]) * 1e3, 2),
                     "smplify_m2": float(e["smplify"][i]), "smplify_cape_m2": float(e["cape"][i]),
                     "smplify_silhouette_m2": float(e["silhouette"][i])})
    summary = summarise(rows)
    path = Path(out) if out is not None else data_path("checkpoints", f"table3-{prof.name}.csv")
    # which generator dressed the fits: the shipped file's digest (what load_pretrained gave smplify_cape),
    # so that a table cannot be read as the measure of a generator it was not made with
    from ..sample.generate import pretrained_digest
    generator = pretrained_digest()
    write_table3(path, rows, summary, meta={"profile": prof.name, "data": Path(data_name).name, "generator": generator,
                                             "n": len(ex), "seconds": round(secs, 1), "seconds_per_image": round(secs / len(ex), 2)})
    return {"rows": rows, "summary": summary, "path": path, "seconds": secs, "results": res, "examples": ex}


def summarise(rows) -> list:
    """Mean ± std of each method's error over all rows and per clothing type, and the gain
    (1 − CAPE / SMPLify, of the means)."""
    out = []
    groups = [("all", rows)] + [(c, [r for r in rows if r["clothing"] == c]) for c in CLOTHING_TYPES]
    if rows:
        med = float(np.median([r["looseness_mm"] for r in rows]))
        groups += [("tighter half", [r for r in rows if r["looseness_mm"] <= med]),
                   ("looser half", [r for r in rows if r["looseness_mm"] > med])]
    for name, rs in groups:
        if not rs:
            continue
        a = np.array([r["smplify_m2"] for r in rs])
        b = np.array([r["smplify_cape_m2"] for r in rs])
        c = np.array([r["smplify_silhouette_m2"] for r in rs])
        out.append({"group": name, "n": len(rs), "smplify_mean": a.mean(), "smplify_std": a.std(),
                    "smplify_cape_mean": b.mean(), "smplify_cape_std": b.std(),
                    "smplify_silhouette_mean": c.mean(), "smplify_silhouette_std": c.std(),
                    "gain_percent": 100 * (1 - b.mean() / a.mean()),
                    "cape_better_fraction": float((b < a).mean())})
    return out


def write_table3(path, rows, summary, meta) -> Path:
    import io

    buf = io.StringIO()
    buf.write("# Table 3 replica (cape_lite.fit.table3.run_table3): per-vertex squared error in m^2 on the clothed region "
              "after a global scale + translation; " + ", ".join(f"{k}={v}" for k, v in meta.items()) + "\n")
    w = csv.writer(buf)
    w.writerow(["group", "n", "smplify_mean", "smplify_std", "smplify_cape_mean", "smplify_cape_std",
                "smplify_silhouette_mean", "smplify_silhouette_std", "gain_percent", "cape_better_fraction"])
    for s in summary:
        w.writerow([s["group"], s["n"]] + [f"{s[k]:.6g}" for k in list(s)[2:]])
    w.writerow([])
    w.writerow(["example", "clothing", "looseness_mm", "smplify_m2", "smplify_cape_m2", "smplify_silhouette_m2"])
    for r in rows:
        w.writerow([r["example"], r["clothing"], r["looseness_mm"], f"{r['smplify_m2']:.6g}",
                    f"{r['smplify_cape_m2']:.6g}", f"{r['smplify_silhouette_m2']:.6g}"])
    return atomic_write_bytes(path, buf.getvalue().encode())


class Table3FileError(ValueError):
    """A Table 3 file that is missing, truncated or not in :func:`write_table3`'s layout."""


_SUMMARY_FIELDS = ("group", "n", "smplify_mean", "smplify_std", "smplify_cape_mean", "smplify_cape_std",
                   "smplify_silhouette_mean", "smplify_silhouette_std", "gain_percent", "cape_better_fraction")
_ROW_FIELDS = ("example", "clothing", "looseness_mm", "smplify_m2", "smplify_cape_m2", "smplify_silhouette_m2")


def read_table3(path) -> dict:
    """The inverse of :func:`write_table3`: {'meta': the header's key=value pairs (profile, data,
    generator, n, seconds, seconds_per_image) as strings, 'summary': a dict per group, 'rows': a
    dict per example}, numbers as float (``n``, ``example`` as int). Raises Table3FileError naming
    what was expected when the file is missing or not a Table 3 file."""
    import re
    path = Path(path)
    if not path.exists():
        raise Table3FileError(f"no Table 3 file at {path}: run `python -m cape_lite fit` to make it")
    lines = path.read_text(encoding="utf-8").splitlines()
    if not lines or not lines[0].startswith("# Table 3 replica"):
        raise Table3FileError(f"{path} is not a Table 3 file: expected a first line '# Table 3 replica …' "
                              f"(as write_table3 writes), got {lines[0][:60] if lines else 'an empty file'!r}")
    meta = dict(re.findall(r"(\w+)=([^,;]+)", lines[0].rsplit(";", 1)[-1]))
    try:
        gap = lines.index("", 1)
    except ValueError:
        raise Table3FileError(f"{path} is truncated: expected a summary, an empty line, then the examples") from None

    def block(part, fields, ints):
        got = list(csv.reader(part))
        if not got or tuple(got[0]) != fields:
            raise Table3FileError(f"{path}: expected the columns {', '.join(fields)}, got {got[0] if got else 'none'}")
        out = []
        for r in (r for r in got[1:] if r):  # a trailing empty line is not a row
            if len(r) != len(fields):
                raise Table3FileError(f"{path}: a row of {len(r)} values where {len(fields)} were expected: {r}")
            try:
                out.append({k: (int(v) if k in ints else v if k in ("group", "clothing") else float(v))
                            for k, v in zip(fields, r)})
            except ValueError as e:
                raise Table3FileError(f"{path}: not a number in {r}: {e}") from None
        return out
    summary = block(lines[1:gap], _SUMMARY_FIELDS, {"n"})
    rows = block(lines[gap + 1:], _ROW_FIELDS, {"example"})
    return {"meta": meta, "summary": summary, "rows": rows}
