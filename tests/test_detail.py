import numpy as np
import pytest
import torch

from cape_lite.body.smpl import load_body_cached
from cape_lite.data.detail import band_errors, highpass_share, normal_error_deg, spectral_basis


@pytest.fixture(scope="module")
def body():
    return load_body_cached("openbody-2k")


def test_basis_is_orthonormal_with_the_normalised_spectrum(body):
    b = spectral_basis(body.faces)
    U, lam = b.eigenvectors, b.eigenvalues
    assert U.shape == (body.num_vertices, body.num_vertices)
    assert abs(lam[0]) < 1e-9 and lam.max() <= 2 + 1e-9           # L = I − D^−½ W D^−½
    np.testing.assert_allclose(U.T @ U, np.eye(len(U)), atol=1e-8)
    assert spectral_basis(body.faces.numpy()) is b                # cached per mesh


def test_split_separates_smooth_from_rough(body):
    b = spectral_basis(body.faces)
    rng = np.random.default_rng(0)
    smooth = body.v_template.double().numpy()[None] * 0.01        # a smooth field: coordinates
    rough = rng.normal(size=(1, body.num_vertices, 3)) * 0.001    # white noise: most energy in high modes
    lo, hi = b.split(smooth + rough)
    np.testing.assert_allclose(lo + hi, smooth + rough, atol=1e-12)
    assert np.abs(hi).mean() < np.abs(rough).mean() * 1.5 and np.abs(lo - smooth).mean() < np.abs(rough).mean()
    fields = np.concatenate([smooth * s for s in (1.0, 1.1, 0.9)])
    assert highpass_share(fields, body.faces) < 0.02
    assert highpass_share(rng.normal(size=(5, body.num_vertices, 3)), body.faces) > 0.6
    with pytest.raises(ValueError, match=r"M ≥ 2"):
        highpass_share(fields[:1], body.faces)


def test_band_errors_see_what_the_mean_error_blurs(body):
    rng = np.random.default_rng(1)
    truth = rng.normal(size=(3, body.num_vertices, 3)) * 0.003
    lo, hi = spectral_basis(body.faces).split(truth)
    smoothed = band_errors(lo, truth, body.faces)                 # a model that keeps only the smooth band
    assert smoothed["low_mm"] < 1e-6 and smoothed["high_mm"] > 1.0
    assert band_errors(truth, truth, body.faces)["all_mm"] == 0
    with pytest.raises(ValueError, match=r"\(M, N, 3\)"):
        band_errors(truth[0], truth[0], body.faces)


def test_per_frame_errors_are_each_frames_own(body):
    rng = np.random.default_rng(2)
    truth = rng.normal(size=(3, body.num_vertices, 3)) * 0.003
    pred = truth.copy()
    pred[1] += rng.normal(size=pred[1].shape) * 0.002               # only frame 1 is wrong
    mask = np.zeros(body.num_vertices, bool)
    mask[::3] = True
    per = band_errors(pred, truth, body.faces, mask=mask, per_frame=True)
    whole = band_errors(pred, truth, body.faces, mask=mask)
    for k in ("low_mm", "high_mm", "all_mm"):
        assert per[k].shape == (3,) and per[k][0] == 0 and per[k][2] == 0 and per[k][1] > 0.5
        assert per[k].mean() == pytest.approx(whole[k])            # equal vertex counts per frame
        assert band_errors(pred[1:2], truth[1:2], body.faces, mask=mask)[k] == pytest.approx(per[k][1])
    T = body.v_template[None].double().repeat(3, 1, 1)
    n = normal_error_deg(T + torch.as_tensor(pred), T + torch.as_tensor(truth), body.faces, mask=mask, per_frame=True)
    assert n.shape == (3,) and n[0] < 1e-5 and n[1] > 1
    assert n.mean() == pytest.approx(normal_error_deg(T + torch.as_tensor(pred), T + torch.as_tensor(truth),
                                                      body.faces, mask=mask))


def test_normal_error(body):
    T = body.v_template[None].double()
    assert normal_error_deg(T, T, body.faces) == pytest.approx(0, abs=1e-5)
    bumped = T + 0.01 * torch.randn(T.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert normal_error_deg(bumped, T, body.faces) > 5
    with pytest.raises(ValueError, match="equal in shape"):
        normal_error_deg(T, T[:, :10], body.faces)


def test_basis_cache_is_keyed_by_content_not_by_object():
    """Two different small meshes, with the topology cache emptied between them (it evicts after
    64 meshes, and a freed object's id can be reused): each must get its own basis."""
    from cape_lite.mesh import topology as topo
    tet = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])        # 4 vertices, all joined
    strip = np.array([[0, 1, 2], [1, 2, 3], [2, 3, 4]])                # 5 vertices, a path-like strip
    a = spectral_basis(tet)
    topo._CACHE.clear()
    b = spectral_basis(strip)
    assert a.num_vertices == 4 and b.num_vertices == 5
    assert spectral_basis(tet.copy()) is a                             # same content, another array
    np.testing.assert_allclose(np.sort(a.eigenvalues), [0, 4 / 3, 4 / 3, 4 / 3], atol=1e-12)  # K4: 1 + 1/3
