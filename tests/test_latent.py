import numpy as np
import pytest
import torch

from cape_lite.nn.latent import GaussianMixtureArrays, LatentDensity, encode_means, fit_latent_density


def _two_blobs(rng, n=400):
    z = np.concatenate([rng.normal([-3, 0], 0.3, (n, 2)), rng.normal([3, 1], 0.5, (n, 2))])
    return z


def test_mixture_sampling_and_density_match_a_fit():
    from sklearn.mixture import GaussianMixture
    rng = np.random.default_rng(0)
    z = _two_blobs(rng)
    g = GaussianMixture(2, covariance_type="full", random_state=0).fit(z)
    m = GaussianMixtureArrays.from_sklearn(g)
    np.testing.assert_allclose(m.log_prob(z[:50]), g.score_samples(z[:50]), rtol=1e-8, atol=1e-8)
    s = m.sample(4000, np.random.default_rng(1))
    assert abs((s[:, 0] < 0).mean() - 0.5) < 0.05          # both blobs, in proportion
    assert np.abs(np.sort(s[:, 0])[[500, 3500]] - [-3, 3]).max() < 0.5


def test_density_state_round_trip_and_per_type_fallback():
    rng = np.random.default_rng(0)
    z = _two_blobs(rng)
    one = GaussianMixtureArrays([1.0], z.mean(0, keepdims=True), np.cov(z.T)[None])
    shifted = GaussianMixtureArrays([1.0], np.array([[10.0, 10.0]]), np.eye(2)[None] * 0.01)
    d = LatentDensity(one, {"longlong": shifted})
    back = LatentDensity.from_state(d.to_state())
    a = back.sample(200, "longlong", seed=3)
    assert a.dtype == torch.float32 and a.shape == (200, 2) and (a - 10).abs().max() < 1
    b = back.sample(200, "shortlong", seed=3)                # no mixture of its own: the overall one
    assert (b - torch.tensor(z.mean(0))).abs().mean() < 3
    torch.testing.assert_close(back.sample(5, seed=7), d.sample(5, seed=7))
    assert (back.sample(5, "longlong", seed=1, temperature=0) - 10).abs().max() < 1e-6
    with pytest.raises(ValueError, match="positive integer"):
        d.sample(0)
    with pytest.raises(ValueError, match="temperature"):
        d.sample(2, temperature=float("nan"))
    with pytest.raises(ValueError, match="not a cape_lite latent density"):
        LatentDensity.from_state({"format": "x"})
    with pytest.raises(ValueError, match="weights"):
        GaussianMixtureArrays([1.0, 0.0], z[:1], np.eye(2)[None])


def test_fit_on_a_trained_generator_lands_on_its_codes():
    from cape_lite.sample.generate import load_pretrained
    from cape_lite.data.splits import split
    from cape_lite.data.synthcape import load_sample
    model, _ = load_pretrained()
    data = load_sample()
    idx = split(data, heldout_motions=())["train"]
    dens = fit_latent_density(model, data, idx, n_components=3)
    mu = encode_means(model, data, idx)
    assert mu.shape == (len(idx), model.config.nz)
    assert set(dens.per_type) <= {"shortlong", "shortshort", "longshort", "longlong"} and dens.per_type
    # the mixture puts more density on the training codes than on draws from the prior
    prior = np.random.default_rng(0).standard_normal(mu.shape)
    assert dens.overall.log_prob(mu).mean() > dens.overall.log_prob(prior).mean()
