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


def test_pose_distance_of_one_turned_joint():
    from cape_lite.data.detail import pose_distance
    a = np.zeros((1, 72))
    b = np.zeros((3, 72))
    thetas = np.array([0.0, 0.3, 1.0])
    b[:, 3 * 17 + 2] = thetas                                      # one body joint (left shoulder) about z
    b[0, :3] = 2.0                                                 # the global orientation does not count
    want = 2 * np.sqrt(2) * np.sin(thetas / 2) / 23
    np.testing.assert_allclose(pose_distance(a, b)[0], want, atol=1e-7)
    with pytest.raises(ValueError, match=r"\(M, 72\)"):
        pose_distance(a, np.zeros((2, 69)))


def _outfits_through_one_motion(history_mm: float, pose_mm: float, seed=0):
    """4 outfits × 6 sequences × 20 frames along one shoulder ramp: D = the outfit's rest field
    + u · its pose field (pose_mm at u = 1) + the sequence's own offset (history_mm)."""
    rng = np.random.default_rng(seed)
    N, n_out, n_seq, n_fr = 40, 4, 6, 20
    base, field = rng.normal(size=(n_out, N, 3)) * 0.01, rng.normal(size=(n_out, N, 3))
    field *= pose_mm / 1000 / np.linalg.norm(field, axis=-1).mean()
    D, P, outfit, seq = [], [], [], []
    for o in range(n_out):
        for s in range(n_seq):
            u = np.sort(rng.uniform(0, 1, n_fr))
            off = rng.normal(size=(N, 3))
            off *= history_mm / 1000 / np.linalg.norm(off, axis=-1).mean()
            pose = np.zeros((n_fr, 72))
            pose[:, 3 * 16 + 2], pose[:, 3 * 17 + 2] = -1.2 * u, 1.2 * u
            D.append(base[o] + u[:, None, None] * field[o] + off)
            P.append(pose)
            outfit += [o] * n_fr
            seq += [o * n_seq + s] * n_fr
    return np.concatenate(D), np.concatenate(P), np.asarray(outfit), np.asarray(seq)


def test_history_ratio_tells_pose_from_history():
    from cape_lite.data.detail import history_ratio
    pose_only = history_ratio(*_outfits_through_one_motion(history_mm=0.0, pose_mm=5.0))
    assert pose_only["pairs_within"] > 50 and pose_only["pairs_across"] > 50
    assert 0.75 < pose_only["ratio"] < 1.33                     # a function of outfit and pose
    with_history = history_ratio(*_outfits_through_one_motion(history_mm=5.0, pose_mm=5.0))
    assert with_history["ratio"] > 3                            # across-sequence pairs differ by the offsets
    assert with_history["across_mm"] > 5 > with_history["within_mm"]
    # one sequence per garment (today's SynthCAPE): nothing to compare across
    D, P, outfit, seq = _outfits_through_one_motion(history_mm=5.0, pose_mm=20.0)
    assert history_ratio(D, P, seq, seq)["ratio"] is None


def test_pose_explained_share_sees_whether_pose_predicts_the_clothing():
    from cape_lite.data.detail import pose_explained_share
    D, P, outfit, seq = _outfits_through_one_motion(history_mm=0.0, pose_mm=20.0)
    heldout = np.flatnonzero(seq % 6 >= 4)                     # two sequences of every outfit held out
    train = np.setdiff1d(np.arange(len(D)), heldout)
    assert pose_explained_share(D, P, outfit, train, heldout) > 0.95
    D, P, outfit, seq = _outfits_through_one_motion(history_mm=5.0, pose_mm=0.0)
    assert pose_explained_share(D, P, outfit, train, heldout) < 0.2
    assert pose_explained_share(D, P, outfit, train, np.arange(0)) is None
