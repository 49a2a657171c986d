"""An automated judge and simulated raters. Taught in ``notebooks/07_user_study.ipynb``.

The judge is a stand-in rater that sees displacement fields, not images: a logistic
regression on (a) the field and its graph Laplacian (the local detail where folds live) on
the clothed region, reduced by PCA, and (b) six summary statistics of |D| and |L D| (how large
and how rough the field is). It is trained to tell real
training frames from a generator's samples under the training frames' poses, shapes and types,
then plays the 2AFC game on held-out pairs: it picks the field it scores as more real, and is
fooled when that is the fake. A perfect generator fools it 50 % of the time.

Simulated raters exercise the statistics: rater r picks the real image with probability
expit(a_r · (s_real − s_fake) + b_r·side) where s is the judge's log-odds, a_r a per-rater skill
and b_r a side bias; a fraction of inattentive raters answer at random.
"""
from __future__ import annotations

import numpy as np
import torch
from ..nn.baselines import PCABaseline, slug
from ..data.clothing import CLOTHING_TYPES, clothing_one_hot
from ..nn.model import clothed_region_mask
from ..body.smpl import load_body_cached
from ..body.poses import pose_condition
from ..train.checkpoint import CheckpointError, load_checkpoint
from ..config import cache_dir, get_profile
from ..train.table2 import run_table2
from ..sample.generate import load_pretrained
from ..data.splits import heldout_frames, split

__all__ = ["DisplacementJudge", "two_afc", "sample_generator", "judge_table", "simulate_answers", "laplacian", "judge_models",
           "run_judge"]


def laplacian(faces, n: int):
    """The uniform graph Laplacian L = I − D⁻¹A of a triangle mesh (scipy CSR, N × N)."""
    import scipy.sparse as sp
    f = np.asarray(faces, dtype=np.int64)
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    A = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)).tocsr()
    A.data[:] = 1.0
    deg = np.asarray(A.sum(1)).ravel()
    return sp.identity(n, format="csr") - sp.diags(1.0 / np.maximum(deg, 1)) @ A


class DisplacementJudge:
    """Real-vs-fake classifier on displacement fields (M, N, 3). ``mask`` (N,) bool: the
    vertices it looks at (the clothed region); ``faces`` for the Laplacian features."""

    def __init__(self, faces, mask, n_components: int = 32, C: float = 1.0, seed: int = 0):
        self.mask = np.asarray(mask, dtype=bool)
        self.L = laplacian(faces, len(self.mask))
        self.n_components, self.C, self.seed = n_components, C, seed
        self.pipe = None

    def _check(self, disp):
        d = np.asarray(disp, dtype=np.float64)
        if d.ndim != 3 or d.shape[1:] != (len(self.mask), 3):
            raise ValueError(f"displacements must have shape (M, {len(self.mask)}, 3), got {d.shape}")
        return d

    def features(self, disp):
        """(field features (M, 6·n_masked): the field and 10× its Laplacian on the clothed
        region, summary features (M, 6): mean, 90th and 99th percentile of |D| and of |L D|)."""
        d = self._check(disp)
        m = self.mask
        lap = np.stack([self.L @ x for x in d])[:, m]
        dm = d[:, m]
        field = np.concatenate([dm.reshape(len(d), -1), 10.0 * lap.reshape(len(d), -1)], axis=1)
        nl, nd = np.linalg.norm(lap, axis=2), np.linalg.norm(dm, axis=2)
        stats = np.stack([nd.mean(1), np.quantile(nd, 0.9, axis=1), np.quantile(nd, 0.99, axis=1),
                          nl.mean(1), np.quantile(nl, 0.9, axis=1), np.quantile(nl, 0.99, axis=1)], axis=1)
        return field, stats

    def _design(self, disp, fit=False, y=None):
        from sklearn.decomposition import PCA
        from sklearn.preprocessing import StandardScaler
        field, stats = self.features(disp)
        if fit:
            k = min(self.n_components, len(field) - 1)
            self._pca = PCA(k, random_state=self.seed).fit(field)
            self._s1 = StandardScaler().fit(self._pca.transform(field))
            self._s2 = StandardScaler().fit(stats)
        return np.concatenate([self._s1.transform(self._pca.transform(field)), self._s2.transform(stats)], axis=1)

    def fit(self, real, fake) -> "DisplacementJudge":
        """Train on real (M, N, 3) against fake (K, N, 3) fields."""
        from sklearn.linear_model import LogisticRegression
        both = np.concatenate([self._check(real), self._check(fake)])
        y = np.r_[np.ones(len(real)), np.zeros(len(fake))]
        X = self._design(both, fit=True)
        self.pipe = LogisticRegression(C=self.C, max_iter=5000).fit(X, y)
        return self

    def score(self, disp) -> np.ndarray:
        """Log-odds that each field is real (M,)."""
        if self.pipe is None:
            raise RuntimeError("fit the judge first: judge.fit(real, fake)")
        return self.pipe.decision_function(self._design(disp))


def two_afc(score_real, score_fake) -> np.ndarray:
    """Per pair, 1 when the judge is fooled (scores the fake above the real; ties count half)."""
    sr, sf = np.asarray(score_real), np.asarray(score_fake)
    return np.where(sf > sr, 1.0, np.where(sf == sr, 0.5, 0.0))


def sample_generator(kind, data, train_idx, model=None, seed: int = 0, nz: int = 18, sampler=None, density=None):
    """A generator f(pose (M,72), clothing names, torch.Generator) → (M, N, 3) numpy.

    kind 'cape': a conditional CAPE ``model`` with z from ``sampler`` (:func:`.build.fake_codes`:
    default the course's sampler, :data:`~cape_lite.sample.generate.DEFAULT_SAMPLER` — the latent
    mixture of each sample's clothing type, or the prior N(0, I) for a model without a latent
    density (``density``), as ``dress()`` falls back; 'prior' or :func:`.build.normal_sampler` for
    N(0, I)); the sampler used is the generator's attribute ``sampler``; 'coma': an auto-encoder ``model``
    (unconditional, non-variational) decoding z ~ N(μ, Σ) fitted to its codes of the training
    frames; 'pca': a Gaussian in the PCA space of the training frames of the same clothing type
    (:class:`~cape_lite.nn.baselines.PCABaseline` of ``nz`` components, codes ~ N(0, diag(variance)));
    pose is ignored by 'coma' and 'pca' (they have no condition)."""
    if kind not in ("cape", "coma", "pca"):
        raise ValueError(f"unknown generator kind {kind!r}: expected 'cape', 'coma' or 'pca'")
    train_idx = np.asarray(train_idx)
    disp = np.asarray(data.disp)
    if kind == "pca":
        labels = np.asarray(data.clo_label)[train_idx].argmax(1)
        pcas = {}
        for t in np.unique(labels):
            fr = train_idx[labels == t]
            pcas[CLOTHING_TYPES[t]] = PCABaseline(min(nz, len(fr) - 1), seed=seed).fit(disp[fr])

        def gen(pose, clothing, g):
            out = np.empty((len(clothing),) + disp.shape[1:])
            rng = np.random.default_rng(int(torch.randint(0, 2 ** 31, (1,), generator=g)))
            for i, c in enumerate(clothing):
                p = pcas[c]
                out[i] = p.decode(rng.standard_normal((1, p.nz)) * np.sqrt(p.explained_variance))[0]
            return out
        return gen
    if model is None:
        raise ValueError(f"generator kind {kind!r} needs a trained model")
    mask = clothed_region_mask(load_body_cached(model.config.body))[:, None]
    prm = next(model.parameters())
    if kind == "cape":
        from .build import fake_codes
        # which sampler the default resolves to for this model (the mixture, or the prior without one)
        used = fake_codes(model, [CLOTHING_TYPES[0]], torch.Generator().manual_seed(0), sampler=sampler, density=density)[1]

        def gen(pose, clothing, g):
            z = fake_codes(model, list(clothing), g, sampler=sampler, density=density)[0]
            with torch.no_grad():
                out = model.decode(z.to(prm), pose_condition(torch.as_tensor(pose).double()).to(prm),
                                   clothing_one_hot(list(clothing)).to(prm))
            return out.double().cpu().numpy() * mask
        gen.sampler = used
        return gen
    if kind == "coma":
        with torch.no_grad():
            x = torch.as_tensor(disp[train_idx], dtype=prm.dtype)
            mu = torch.cat([model.encode(x[i:i + 256])[0] for i in range(0, len(x), 256)]).double().numpy()
        mean, cov = mu.mean(0), np.cov(mu.T) + 1e-8 * np.eye(mu.shape[1])
        chol = np.linalg.cholesky(cov)

        def gen(pose, clothing, g):
            e = torch.randn(len(clothing), len(mean), generator=g, dtype=torch.float64).numpy()
            z = torch.as_tensor(mean + e @ chol.T, dtype=prm.dtype)
            with torch.no_grad():
                return model.decode(z).double().cpu().numpy() * mask
        return gen


def judge_table(data, generators: dict, train_idx, test_idx, faces, mask, n_train: int | None = None, seed: int = 0,
                n_components: int = 32) -> list:
    """For each named generator: train a judge on real training frames vs the generator's
    samples under those frames' conditions, then the 2AFC fooling rate on held-out frames vs
    samples under theirs (with a Wilson 95 % interval and the judge's held-out accuracy)."""
    from .stats import _wilson
    rng = np.random.default_rng(seed)
    train_idx, test_idx = np.asarray(train_idx), np.asarray(test_idx)
    if n_train is not None and n_train < len(train_idx):
        train_idx = np.sort(rng.choice(train_idx, n_train, replace=False))
    disp = np.asarray(data.disp)
    pose = torch.as_tensor(np.asarray(data.pose), dtype=torch.float32).reshape(len(disp), 72)
    clo = [CLOTHING_TYPES[int(i)] for i in np.asarray(data.clo_label).argmax(1)]
    rows = []
    for name, gen in generators.items():
        g = torch.Generator().manual_seed(seed)
        f_tr = gen(pose[train_idx], [clo[i] for i in train_idx], g)
        f_te = gen(pose[test_idx], [clo[i] for i in test_idx], g)
        j = DisplacementJudge(faces, mask, n_components=n_components, seed=seed).fit(disp[train_idx], f_tr)
        sr, sf = j.score(disp[test_idx]), j.score(f_te)
        fooled = two_afc(sr, sf)
        k, n = float(fooled.sum()), len(fooled)
        lo, hi = _wilson(k, n)
        acc = float(np.r_[sr > 0, sf < 0].mean())
        rows.append({"method": name, "fooling_rate": k / n, "lo": lo, "hi": hi, "pairs": n, "judge_accuracy": acc})
    return rows


def simulate_answers(store, skill_of_pair, n_inattentive: int = 0, skill: float = 1.0, skill_sd: float = 0.5,
                     side_bias_sd: float = 0.3, seed: int = 0) -> int:
    """Answer every rater's plan in ``store`` as simulated raters (client='sim'), through the same
    :meth:`~cape_lite.study.store.Store.record` as the web app. ``skill_of_pair(trial)`` → the
    log-odds margin d of the real image over the fake for that trial (e.g. the judge's
    s_real − s_fake; catch trials should get a large one). Rater r chooses real with probability
    expit(a_r·d + b_r·(±1 by side)), a_r ~ N(skill, skill_sd) clipped ≥ 0, b_r ~ N(0, side_bias_sd);
    the first ``n_inattentive`` raters answer at random. Returns the number of answers stored."""
    from scipy.special import expit
    rng = np.random.default_rng(seed)
    plan = store.plan()
    n = 0
    for j, (tok, order) in enumerate(plan.raters.items()):
        a = max(0.0, rng.normal(skill, skill_sd))
        b = rng.normal(0, side_bias_sd)
        for tid, real_side in order:
            t = plan.trials[tid]
            if j < n_inattentive:
                p_real = 0.5
            else:
                p_real = expit(a * skill_of_pair(t) + b * (1 if real_side == "left" else -1))
            choose_real = rng.random() < p_real
            side = real_side if choose_real else ("right" if real_side == "left" else "left")
            store.record(tok, tid, side, response_ms=float(rng.lognormal(8.0, 0.5)), exposure_ms=None, client="sim")
            n += 1
    return n


def _finished_table2_runs(pname: str, names, data) -> bool:
    """Are the full-length Table 2 runs (seed 0) of these rows in the cache, finished on ``data``?"""
    for n in names:
        path = cache_dir() / "table2" / f"{pname}-nz18" / slug(n) / "seed-0" / "checkpoint.pt"
        try:
            _, info = load_checkpoint(path, data=data) if path.exists() else (None, None)
        except (CheckpointError, ValueError):
            return False
        if info is None or not info["same_dataset"] or info["epoch"] < info["train_config"].epochs:
            return False
    return True


def judge_models(profile=None, data=None, splits=None, steps: int | None | str = None, progress: bool = False) -> dict:
    """The networks of the judge's table besides the shipped CAPE: {'CoMA-1': model, 'CAPE w/o
    discriminator': model}, trained with :func:`~cape_lite.train.table2.run_table2` (seed 0; reused when
    finished). ``steps``: a short run of that many optimiser steps (its own folder under
    ``cache_dir()/study-judge/``); None: the profile's full training (Table 2's own folder);
    'auto': the full training when Table 2's runs are finished in the cache, else the profile's
    ``StudyConfig.judge_steps``. The chosen steps are in the returned dict's ``'steps'``."""
    prof = get_profile(profile)
    pname = prof.name
    names = ["CoMA-1", "CAPE w/o discriminator"]
    if steps == "auto":
        steps = None if _finished_table2_runs(pname, names, data) else prof.study.judge_steps
    over, out = None, None
    if steps is not None:
        over, out = {"max_steps": int(steps)}, cache_dir() / "study-judge" / f"{pname}-steps{int(steps)}"
    run_table2(pname, out_dir=out, data=data, splits=splits, methods=names, train_overrides=over, progress=progress,
               references=False)
    out = out if out is not None else cache_dir() / "table2" / f"{pname}-nz18"
    nets = {n: load_checkpoint(out / slug(n) / "seed-0" / "checkpoint.pt", data=data)[0].eval() for n in names}
    return {**nets, "steps": steps}


def run_judge(profile=None, data=None, cape=None, steps="profile", seed: int = 0, progress: bool = False):
    """The automated judge's table for a profile (data default: ``build.generator_data``): CAPE (``cape`` or the shipped generator),
    CAPE w/o discriminator, CoMA-1 and PCA, each judged on held-out frames ('test',
    'unseen_pose', 'unseen_outfit') against its own samples under the same pose, shape and type (the CAPE
    networks' codes from the course's sampler: the shipped CAPE's latent mixture; CAPE w/o discriminator has
    none and samples the prior, as ``dress()`` falls back; the row's ``sampler`` says which). ``steps``:
    'profile' (the profile's StudyConfig.judge_steps), None (full training), 'auto' (the full
    training when Table 2's runs are in the cache, else the profile's) or a number.
    Returns the rows of :func:`judge_table`, each with ``baseline_steps`` ('full' or the count) and ``sampler``."""
    prof = get_profile(profile)
    if data is None:
        from .build import generator_data
        data = generator_data(load_pretrained()[1] if cape is None else None, prof, progress)[0]
    sp = split(data)
    body = load_body_cached(data.meta["body"]["name"])
    steps = prof.study.judge_steps if steps == "profile" else steps
    nets = judge_models(prof, data, sp, steps=steps, progress=progress)
    steps = nets.pop("steps")
    cape = cape if cape is not None else load_pretrained()[0]
    gens = {"CAPE (shipped)": sample_generator("cape", data, sp["train"], model=cape),
            "CAPE w/o discriminator": sample_generator("cape", data, sp["train"], model=nets["CAPE w/o discriminator"]),
            "CoMA-1": sample_generator("coma", data, sp["train"], model=nets["CoMA-1"]),
            "PCA": sample_generator("pca", data, sp["train"], seed=seed)}
    held = heldout_frames(sp)
    rows = judge_table(data, gens, sp["train"], held, body.faces, clothed_region_mask(body) > 0,
                       n_train=prof.study.judge_train, seed=seed)
    for r in rows:  # how long the two trained baselines were trained ('full': the profile's schedule)
        r["baseline_steps"] = "full" if steps is None else int(steps)
        # the CAPE rows' sampler: the course's mixture where the network has one, else the prior
        r["sampler"] = getattr(gens[r["method"]], "sampler", "-")
    return rows
