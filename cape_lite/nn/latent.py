"""Ex-post density estimation of CAPE's latent space (Ghosh et al. 2020, "From variational to
deterministic autoencoders"; the sampling trick of CAPE's Sec. 6.2).

A VAE's posterior codes rarely fill N(0, I): its samples from the prior land between the
training garments (notebook 05 measures how often they lose their clothing type). Fitting a
Gaussian mixture to the *aggregate posterior* — the encoder's μ over the training frames —
and sampling z from it keeps samples where the decoder has seen data. The official release
ships such a mixture (``data/pretrained_gmm.pkl``: scikit-learn, 10 full-covariance
components on the 18-D z) that none of its code uses; here it is fitted, shipped with a
checkpoint as plain arrays (``torch.load(weights_only=True)`` reads them; a pickled sklearn
object would not load that way), and used by sampling: the explorer of
``notebooks/06_sampling_and_latent_space.ipynb`` draws its random codes from it.
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.special import logsumexp

from ..data.clothing import CLOTHING_TYPES, clothing_index

__all__ = ["GaussianMixtureArrays", "LatentDensity", "encode_means", "fit_latent_density"]


class GaussianMixtureArrays:
    """A full-covariance Gaussian mixture held as arrays: weights (K,), means (K, d),
    covariances (K, d, d)."""

    def __init__(self, weights, means, covariances):
        self.weights = np.asarray(weights, np.float64)
        self.means = np.asarray(means, np.float64)
        self.covariances = np.asarray(covariances, np.float64)
        K, d = self.means.shape
        if self.weights.shape != (K,) or self.covariances.shape != (K, d, d):
            raise ValueError(f"a mixture needs weights (K,), means (K, d), covariances (K, d, d); got "
                             f"{self.weights.shape}, {self.means.shape}, {self.covariances.shape}")
        if not (np.isfinite(self.weights).all() and np.isfinite(self.means).all() and np.isfinite(self.covariances).all()):
            raise ValueError("a mixture's arrays must be finite")
        self._chol = np.linalg.cholesky(self.covariances)  # raises LinAlgError when not positive definite
        self.weights = self.weights / self.weights.sum()

    @property
    def dim(self) -> int:
        return self.means.shape[1]

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        k = rng.choice(len(self.weights), size=n, p=self.weights)
        eps = rng.standard_normal((n, self.dim))
        return self.means[k] + np.einsum("nij,nj->ni", self._chol[k], eps)

    def log_prob(self, z) -> np.ndarray:
        z = np.asarray(z, np.float64).reshape(-1, self.dim)
        diff = z[:, None, :] - self.means[None]                               # (n, K, d)
        sol = np.linalg.solve(self._chol[None], diff[..., None])[..., 0]      # L⁻¹ (z − μ_k)
        logdet = 2 * np.log(np.diagonal(self._chol, axis1=1, axis2=2)).sum(1)
        comp = -0.5 * ((sol ** 2).sum(-1) + logdet + self.dim * np.log(2 * np.pi))
        return logsumexp(comp + np.log(self.weights), axis=1)

    def to_arrays(self, prefix: str = "") -> dict:
        return {f"{prefix}weights": torch.from_numpy(self.weights.copy()), f"{prefix}means": torch.from_numpy(self.means.copy()),
                f"{prefix}covariances": torch.from_numpy(self.covariances.copy())}

    @staticmethod
    def from_sklearn(gmm) -> "GaussianMixtureArrays":
        if gmm.covariance_type != "full":
            raise ValueError(f"only full-covariance mixtures are stored, got {gmm.covariance_type!r}")
        return GaussianMixtureArrays(gmm.weights_, gmm.means_, gmm.covariances_)


class LatentDensity:
    """Gaussian mixtures on the aggregate posterior: one over every training code (``overall``)
    and one per clothing type (``per_type``, keyed by type name; a type without its own uses the
    overall one)."""

    def __init__(self, overall: GaussianMixtureArrays, per_type: dict | None = None):
        self.overall, self.per_type = overall, dict(per_type or {})
        for name, g in self.per_type.items():
            clothing_index(name)
            if g.dim != overall.dim:
                raise ValueError(f"mixture for {name!r} has dimension {g.dim}, the overall one {overall.dim}")

    @property
    def dim(self) -> int:
        return self.overall.dim

    def mixture(self, clothing_type=None) -> GaussianMixtureArrays:
        if clothing_type is None:
            return self.overall
        return self.per_type.get(CLOTHING_TYPES[clothing_index(clothing_type)], self.overall)

    def sample(self, n: int, clothing_type=None, seed=None, temperature: float = 1.0) -> torch.Tensor:
        """n codes (n, nz) float32 from the mixture of ``clothing_type`` (or the overall one);
        ``temperature`` scales each draw's offset from its component mean."""
        if not (isinstance(n, (int, np.integer)) and n >= 1):
            raise ValueError(f"n must be a positive integer, got {n!r}")
        if not (np.isfinite(temperature) and temperature >= 0):
            raise ValueError(f"temperature must be a finite number ≥ 0, got {temperature!r}")
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        g = self.mixture(clothing_type)
        k = rng.choice(len(g.weights), size=int(n), p=g.weights)
        eps = rng.standard_normal((int(n), g.dim)) * temperature
        return torch.from_numpy(g.means[k] + np.einsum("nij,nj->ni", g._chol[k], eps)).float()

    def to_state(self) -> dict:
        """Plain tensors and strings, for a checkpoint (read with ``weights_only=True``)."""
        state = {"format": "cape_lite.latent_density", "version": 1, **self.overall.to_arrays("overall.")}
        for name, g in self.per_type.items():
            state.update(g.to_arrays(f"{name}."))
        state["types"] = sorted(self.per_type)
        return state

    @staticmethod
    def from_state(state: dict) -> "LatentDensity":
        if not isinstance(state, dict) or state.get("format") != "cape_lite.latent_density":
            raise ValueError("not a cape_lite latent density (expected the dict of LatentDensity.to_state)")
        get = lambda p: GaussianMixtureArrays(*(np.asarray(state[f"{p}.{k}"]) for k in ("weights", "means", "covariances")))  # noqa: E731
        return LatentDensity(get("overall"), {t: get(t) for t in state.get("types", [])})


@torch.no_grad()
def encode_means(model, data, indices, batch_size: int = 64) -> np.ndarray:
    """The encoder's μ (M, nz) for the frames ``indices`` of a dataset (eval mode)."""
    was = model.training
    model.eval()
    p = next(model.parameters())
    out = []
    for i in range(0, len(indices), batch_size):
        j = np.asarray(indices[i:i + batch_size])
        disp = torch.from_numpy(np.ascontiguousarray(data.disp[j], np.float32)).to(p)
        rot = torch.from_numpy(np.ascontiguousarray(data.rot[j], np.float32)).to(p)
        clo = torch.from_numpy(np.ascontiguousarray(data.clo_label[j], np.float32)).to(p)
        out.append(model.encode(disp, rot, clo)[0].double().cpu().numpy())
    model.train(was)
    return np.concatenate(out) if out else np.zeros((0, model.config.nz))


def fit_latent_density(model, data, indices, n_components: int = 10, per_type: bool = True, seed: int = 0,
                       reg_covar: float = 1e-4) -> LatentDensity:
    """Fit the mixtures (scikit-learn ``GaussianMixture``, full covariance, as the release's) to
    the encoder's μ over the training frames ``indices``; per clothing type too when
    ``per_type`` (each with at most ``n_components`` and at most one per 10 codes)."""
    from sklearn.mixture import GaussianMixture
    idx = np.asarray(indices, np.int64)
    if len(idx) < 2:
        raise ValueError("fit_latent_density needs at least 2 training frames")
    mu = encode_means(model, data, idx)

    def fit(z):
        k = int(max(1, min(n_components, len(z) // 10)))
        g = GaussianMixture(k, covariance_type="full", reg_covar=reg_covar, random_state=seed).fit(z)
        return GaussianMixtureArrays.from_sklearn(g)
    types = {}
    if per_type:
        labels = data.clo_label[idx].argmax(1)
        for t in np.unique(labels):
            z = mu[labels == t]
            if len(z) >= 2:
                types[CLOTHING_TYPES[int(t)]] = fit(z)
    return LatentDensity(fit(mu), types)
