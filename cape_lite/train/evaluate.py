"""Auto-encoding error per vertex, the measures that see detail, and the clothing-type judge of
samples; the whole Table 2 is :mod:`cape_lite.train.table2`. Taught in
``notebooks/05_training_and_evaluation.ipynb``.

Shapes (M = frames, N = body vertices, K = clothed vertices = ``mask.sum()``):

* a *reconstructor* is a function ``reconstruct(batch) -> (B, N, 3)`` tensor, where ``batch``
  is a dict of tensors ``disp`` (B, N, 3), ``rot`` (B, 126), ``clo_label`` (B, 4), ``pose``
  (B, 72), ``betas`` (B, 10) and the int64 frame ``index`` (B,): :func:`model_reconstructor`
  (a CAPE / CoMA network, z = μ) and :func:`pca_reconstructor` build them;
* :func:`per_vertex_errors` gives (len(indices), K) Euclidean errors in mm; :func:`frame_metrics`
  each frame's mean error, its high- and low-band parts (:mod:`cape_lite.data.detail`) and its normal
  error;
* :func:`observer_accuracy` — a patch discriminator trained afresh, after the fact, to tell real
  frames from a generator's outputs: how far from real its meshes are, patch by patch;
* :func:`bootstrap_mean_ci` — an interval for a mean over frames that resamples whole sequences;
* Table 2 reports, per method and split, mean ± std and median of those errors over every
  clothed vertex of every frame: on held-out sequences ('test') and on held-out motion types
  ('unseen_pose'), as in the paper, and on held-out subjects' outfits ('unseen_outfit', which the
  paper's Table 2 does not have).
"""
from __future__ import annotations

import math

import numpy as np
import torch
from ..data.datasets import frame_indices
from ..data.detail import band_errors, normal_error_deg
from ..nn.losses import discriminator_gan_loss
from ..nn.model import PatchDiscriminator
from ..data.clothing import CLOTHING_TYPES, clothing_one_hot

__all__ = ["per_vertex_errors", "frame_metrics", "model_reconstructor", "pca_reconstructor", "summarize",
           "evaluate_models", "pose_linear_reconstructor", "bootstrap_mean_ci", "generated_fields", "observer_accuracy", "ClothingTypeJudge", "sample_type_accuracy", "SPLITS",
           "SPLIT_TITLES"]

SPLITS = ("test", "unseen_pose", "unseen_outfit")
SPLIT_TITLES = {"test": "held-out sequences", "unseen_pose": "unseen poses", "unseen_outfit": "unseen outfits"}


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
    ``data`` (a :class:`~cape_lite.data.datasets.ClothingData`; all frames when None):
    (len(indices), mask.sum()) float64. ``reconstruct(batch) -> (B, N, 3)`` (see the module
    docstring); ``mask`` (N,) bool, None for every vertex."""
    N = data.num_vertices
    m = _mask_array(mask, N)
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


def frame_metrics(reconstruct, data, indices, body, mask=None, batch_size: int = 64) -> dict:
    """Each frame's errors over the masked (clothed) vertices of the frames ``indices``:
    ``mean_mm`` (M,) the mean per-vertex Euclidean error, ``high_mm`` / ``low_mm`` (M,) the mean
    error of the high / low band of the graph spectrum (:func:`~cape_lite.data.detail.band_errors`,
    what a smoothing model loses shows in the high band), ``normal_deg`` (M,) the mean angle
    between the vertex normals of the true and the reconstructed clothed mesh (the body's
    template T̄ + D, canonical pose), and over every vertex of every frame ``vertex_mean``,
    ``vertex_std``, ``vertex_median`` (Table 2's numbers). ``body``: the data's body (its faces
    and template)."""
    N = data.num_vertices
    m = _mask_array(mask, N)
    if body.num_vertices != N:
        raise ValueError(f"the body has {body.num_vertices} vertices but the data {N}")
    idx = frame_indices(data, indices)
    faces = body.faces.cpu().numpy() if isinstance(body.faces, torch.Tensor) else np.asarray(body.faces)
    tmpl = body.v_template.detach().cpu().double()
    out = {k: np.empty(len(idx)) for k in ("mean_mm", "high_mm", "low_mm", "normal_deg")}
    errs = []
    for s in range(0, len(idx), batch_size):
        j = idx[s:s + batch_size].astype(np.int64)
        b = _batch(data, j)
        rec = reconstruct(b)
        rec = rec.detach().cpu().double() if isinstance(rec, torch.Tensor) else torch.as_tensor(np.asarray(rec, np.float64))
        if tuple(rec.shape) != (len(j), N, 3):
            raise ValueError(f"reconstruct(batch) must return a ({len(j)}, {N}, 3) tensor, got {tuple(rec.shape)}")
        true = b["disp"].double()
        errs.append(np.linalg.norm((rec - true).numpy(), axis=-1)[:, m] * 1000.0)
        bands = band_errors(rec, true, faces, mask=m, per_frame=True)   # the spectral basis is cached per mesh
        out["mean_mm"][s:s + len(j)] = bands["all_mm"]
        out["high_mm"][s:s + len(j)] = bands["high_mm"]
        out["low_mm"][s:s + len(j)] = bands["low_mm"]
        # normals of the clothed canonical meshes T̄ + D
        out["normal_deg"][s:s + len(j)] = normal_error_deg(tmpl + rec, tmpl + true, faces, mask=m, per_frame=True)
    allv = np.concatenate(errs) if errs else np.empty((0, int(m.sum())))
    out.update({"vertex_" + k: v for k, v in summarize(allv).items()})
    return out


def generated_fields(model, batch, fake: str = "reconstruction", temperature: float = 1.0, generator=None):
    """A network's displacement fields for a batch (``disp``, ``rot``, ``clo_label``): 'reconstruction'
    (z = μ of each frame, :func:`model_reconstructor`) or 'sample' (z ~ N(0, T² I) drawn from the
    torch ``generator``, decoded under each frame's pose and clothing type; conditional networks
    only). No gradients; (B, N, 3) on the model's device."""
    if fake == "reconstruction":
        return model_reconstructor(model)(batch)
    if fake != "sample":
        raise ValueError(f"fake must be 'reconstruction' or 'sample', got {fake!r}")
    if not model.config.conditional:
        raise ValueError("fake='sample' needs a conditional generator (pose and clothing type)")
    p = next(model.parameters())
    rot, clo = batch["rot"].to(p), batch["clo_label"].to(p)
    z = temperature * torch.randn(len(rot), model.config.nz, generator=generator).to(p)
    with torch.no_grad():
        return model.decode(z, rot, clo)


def observer_accuracy(generator, data, train_idx, val_idx, *, fake: str = "reconstruction", steps: int = 300,
                      lr: float = 1e-3, batch_size: int = 16, seed: int = 0, temperature: float = 1.0,
                      observer_config=None) -> dict:
    """Train a fresh :class:`~cape_lite.nn.model.PatchDiscriminator` (of ``observer_config``'s
    discriminator, default the generator's config — pass one config to judge several generators
    by the same observer; always conditional, with its own condition networks) for ``steps`` Adam steps to tell real frames of ``train_idx`` from the
    frozen ``generator``'s outputs under the same pose and clothing type, then measure it on
    ``val_idx``. ``fake``: 'reconstruction' (z = μ of the frame) or 'sample' (z ~ N(0, T² I)).
    An observer, unlike the GAN's own discriminator, never lets the generator answer back, so its
    held-out accuracy says how distinguishable the outputs are for a network of that size (0.5:
    indistinguishable). Returns {'accuracy', 'real', 'fake'} (patch accuracies) and 'steps'.
    The caller's global RNG is left alone (a forked, seeded one draws the weights and batches)."""
    from dataclasses import replace as _replace
    if fake not in ("reconstruction", "sample"):
        raise ValueError(f"fake must be 'reconstruction' or 'sample', got {fake!r}")
    if not generator.config.conditional and fake == "sample":
        raise ValueError("fake='sample' needs a conditional generator (pose and clothing type)")
    if int(steps) < 1:
        raise ValueError(f"steps must be ≥ 1, got {steps!r}")
    tr_idx, va_idx = frame_indices(data, train_idx), frame_indices(data, val_idx)
    base = generator.config if observer_config is None else observer_config
    if base.body != generator.config.body:
        raise ValueError(f"the observer's body {base.body!r} is not the generator's {generator.config.body!r}")
    cfg = _replace(base, discriminator=True, disc_shared_condition=False, conditional=True)
    G = generator.eval()
    p = next(G.parameters())
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        D = PatchDiscriminator(cfg).to(p.device)
        rng = np.random.default_rng(seed)
        gen = torch.Generator().manual_seed(seed)
        opt = torch.optim.Adam(D.parameters(), lr=lr)

        def pair(j):
            b = _batch(data, j)
            disp, rot, clo = (b[k].to(p) for k in ("disp", "rot", "clo_label"))
            out = generated_fields(G, b, fake, temperature=temperature, generator=gen)
            return G.normalize(disp), G.normalize(out), rot, clo

        D.train()
        for _ in range(int(steps)):
            real, fk, rot, clo = pair(rng.choice(tr_idx, min(batch_size, len(tr_idx)), replace=False).astype(np.int64))
            loss = discriminator_gan_loss(D(real, rot, clo), D(fk, rot, clo))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        D.eval()
        right_r = right_f = count = 0.0
        with torch.no_grad():
            for s in range(0, len(va_idx), batch_size):
                real, fk, rot, clo = pair(va_idx[s:s + batch_size].astype(np.int64))
                lr_, lf = D(real, rot, clo), D(fk, rot, clo)
                right_r += float((lr_ > 0).sum())
                right_f += float((lf <= 0).sum())
                count += lr_.numel()
    return {"accuracy": (right_r + right_f) / (2 * count), "real": right_r / count, "fake": right_f / count,
            "steps": int(steps)}


def bootstrap_mean_ci(values, groups, n_boot: int = 2000, level: float = 0.95, seed: int = 0):
    """A percentile-bootstrap confidence interval of the mean of ``values`` (one per frame, e.g.
    a frame's mean per-vertex error) that resamples whole **groups** (sequences) with
    replacement: frames of one sequence are nearly the same mesh, so resampling frames would
    pretend there are many more independent measurements than there are.

    values (M,), groups (M,) → (mean, low, high), the mean over all frames (frame-weighted, as
    Table 2 averages) and the ``level`` interval of the resampled means. Paired comparisons:
    pass the per-frame differences of two methods. Seeded, so the same inputs give the same
    interval."""
    v = np.asarray(values, dtype=np.float64).ravel()
    g = np.asarray(groups).ravel()
    if v.shape != g.shape:
        raise ValueError(f"values and groups must have one entry per frame: got {v.shape} and {g.shape}")
    if v.size == 0:
        raise ValueError("bootstrap_mean_ci needs at least one value")
    if not np.isfinite(v).all():
        raise ValueError("bootstrap_mean_ci: values contain NaN or inf")
    if not 0 < level < 1:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    _, inv = np.unique(g, return_inverse=True)
    sums = np.bincount(inv, weights=v)                 # per-group sums and sizes
    sizes = np.bincount(inv).astype(np.float64)
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, len(sums), size=(n_boot, len(sums)))
    boot = sums[pick].sum(1) / sizes[pick].sum(1)
    a = (1 - level) / 2
    lo, hi = np.quantile(boot, [a, 1 - a])
    return float(v.mean()), float(lo), float(hi)


def model_reconstructor(model):
    """A reconstructor for a :class:`~cape_lite.nn.model.CAPE` network (CAPE or CoMA): eval mode,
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
    """A reconstructor for a fitted :class:`~cape_lite.nn.baselines.PCABaseline`."""
    def reconstruct(batch):
        return torch.from_numpy(pca.reconstruct(batch["disp"]))
    return reconstruct


def pose_linear_reconstructor(model):
    """A reconstructor for a fitted :class:`~cape_lite.nn.baselines.PoseLinearBaseline` (it reads
    the batch's ``rot`` and ``clo_label``)."""
    def reconstruct(batch):
        return torch.from_numpy(model.reconstruct(batch["disp"], batch["rot"], batch["clo_label"]))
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
    ``split_names`` ('test': held-out sequences, 'unseen_pose': held-out motion types,
    'unseen_outfit': held-out subjects' outfits; index
    arrays from :func:`~cape_lite.data.datasets.split`), a row dict ``name, split, mean, std,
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
        idx = frame_indices(data, indices)
        return float((self(data.disp[idx]) == np.asarray(data.outfit)[idx]).mean())


def sample_type_accuracy(model, data, judge: ClothingTypeJudge, pose_indices, n_per_type: int = 200,
                         temperature: float = 1.0, seed: int = 0, density=None, per_type: bool = True) -> dict:
    """How often a sample honours its clothing type: for each type c, decode ``n_per_type``
    codes under c and the poses of random frames of ``pose_indices``, and let ``judge`` say which
    type each looks like. The codes: z ~ N(0, temperature² I) (the VAE's prior), or with a
    ``density`` (:class:`~cape_lite.nn.latent.LatentDensity`, the ex-post Gaussian mixture of the
    training codes, Ghosh et al. 2020) draws of its type-c mixture (``per_type``) or of its
    overall one, ``temperature`` scaling each draw's offset from its component mean. Returns
    {'per_type': {name: fraction}, 'mean': float, 'confusion': (4, 4) int array, rows requested,
    columns judged}."""
    if not model.config.conditional:
        raise ValueError("sample_type_accuracy needs a conditional model (the clothing type is its condition)")
    if n_per_type < 1 or not (temperature >= 0 and math.isfinite(temperature)):
        raise ValueError(f"n_per_type must be ≥ 1 and temperature a finite number ≥ 0, got {n_per_type}, {temperature}")
    idx = frame_indices(data, pose_indices)
    if density is not None and density.dim != model.config.nz:
        raise ValueError(f"the density has dimension {density.dim} but the model's z has {model.config.nz}")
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
            if density is None:
                z = (float(temperature) * torch.randn(n_per_type, model.config.nz, generator=g)).to(p)
            else:
                z = density.sample(n_per_type, CLOTHING_TYPES[c] if per_type else None, seed=rng,
                                   temperature=temperature).to(p)
            with torch.no_grad():
                judged = judge(model.decode(z, rot, clo))
            conf[c] = np.bincount(judged, minlength=len(CLOTHING_TYPES))
    finally:
        model.train(was)
    per_type = {CLOTHING_TYPES[c]: float(conf[c, c] / n_per_type) for c in range(len(CLOTHING_TYPES))}
    return {"per_type": per_type, "mean": float(np.mean(list(per_type.values()))), "confusion": conf}
