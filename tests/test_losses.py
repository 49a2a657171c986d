"""CAPE's losses (cape_lite.nn.losses, paper Eq. 5–9) against hand computations on tiny tensors."""
import math

import numpy as np
import pytest
import torch

import cape_lite
from cape_lite.nn import losses
from cape_lite.mesh.geometry import mesh_edges
from cape_lite.nn.model import clothed_region_mask
from cape_lite.body.smpl import load_body_cached

f64 = torch.float64
# a tiny "mesh": 4 vertices, edges of two triangles (0 1 2) and (0 2 3)
EDGES = np.array([[0, 1], [1, 2], [0, 2], [2, 3], [0, 3]])


def test_reconstruction_l1_by_hand():
    pred = torch.zeros(1, 4, 3, dtype=f64)
    target = torch.tensor([[[1, 0, 0], [0, -2, 0], [0, 0, 3], [4, 4, 4]]], dtype=f64)
    assert losses.reconstruction_l1(pred, target).item() == pytest.approx((1 + 2 + 3 + 12) / 12)
    mask = np.array([True, True, False, False])
    assert losses.reconstruction_l1(pred, target, mask).item() == pytest.approx((1 + 2) / 6)
    assert losses.reconstruction_l1(target, target).item() == 0
    with pytest.raises(ValueError, match="differ in shape"):
        losses.reconstruction_l1(pred[:, :3], target)
    with pytest.raises(ValueError, match=r"boolean \(N,\) = \(4,\)"):
        losses.reconstruction_l1(pred, target, mask[:3])


def test_edge_loss_by_hand():
    pred = torch.zeros(1, 4, 3, dtype=f64)
    target = torch.zeros(1, 4, 3, dtype=f64)
    target[0, 2] = torch.tensor([0.0, 0.0, 1.0])   # move vertex 2 by 1: its three edges change by 1
    # edges 12, 02, 23 each differ by a unit vector → norm 1; edges 01, 03 by 0
    assert losses.edge_loss(pred, target, EDGES).item() == pytest.approx(3 / 5)
    # vertex 3 outside the mask drops edges 23 and 03
    mask = np.array([True, True, True, False])
    assert losses.edge_loss(pred, target, EDGES, mask).item() == pytest.approx(2 / 3)
    # a uniform translation of every vertex changes no edge
    assert losses.edge_loss(pred + 0.3, pred, EDGES).item() == pytest.approx(0, abs=1e-11)
    # Eq. 6 is a norm, the 'squared' variant its square: moving vertex 2 by 2 doubles one, quadruples the other
    assert losses.edge_loss(pred, 2 * target, EDGES).item() == pytest.approx(6 / 5)
    assert losses.edge_loss(pred, 2 * target, EDGES, form="squared").item() == pytest.approx(12 / 5)
    with pytest.raises(ValueError, match=r"\(E, 2\) integer"):
        losses.edge_loss(pred, target, EDGES.astype(float))
    with pytest.raises(ValueError, match="'paper' or 'squared'"):
        losses.edge_loss(pred, target, EDGES, form="l1")


def test_edge_loss_equals_edge_loss_of_clothed_meshes():
    body = load_body_cached("openbody-2k")
    T = body.v_template.to(f64)[None]
    edges = mesh_edges(body.faces)
    g = torch.Generator().manual_seed(0)
    D_pred = 0.01 * torch.randn(2, body.num_vertices, 3, generator=g, dtype=f64)
    D_true = 0.01 * torch.randn(2, body.num_vertices, 3, generator=g, dtype=f64)
    # the edges of T + D, directly
    e = lambda V: V[:, edges[:, 0]] - V[:, edges[:, 1]]  # noqa: E731
    for form, direct in (("paper", (e(T + D_pred) - e(T + D_true)).norm(dim=-1).mean()),
                         ("squared", (e(T + D_pred) - e(T + D_true)).pow(2).sum(-1).mean())):
        ours = losses.edge_loss(D_pred, D_true, edges, form=form)
        assert ours.item() > 0
        assert torch.allclose(ours, direct, rtol=1e-10)
        assert torch.allclose(losses.edge_loss(T + D_pred, T + D_true, edges, form=form), ours, rtol=1e-10)


def test_kl_divergence():
    mu = torch.zeros(2, 5, dtype=f64)
    assert losses.kl_divergence(mu, torch.zeros_like(mu)).item() == 0
    # one dimension with μ = 1, log σ² = 0: KL = μ²/2 = 0.5, summed over z, averaged over the batch
    mu1 = mu.clone()
    mu1[0, 0] = 1.0
    assert losses.kl_divergence(mu1, torch.zeros_like(mu)).item() == pytest.approx(0.5 / 2)
    # σ² = e: KL = ½ (σ² − 1 − log σ²) = ½ (e − 2) per dimension
    lv = torch.ones(1, 3, dtype=f64)
    assert losses.kl_divergence(torch.zeros(1, 3, dtype=f64), lv).item() == pytest.approx(3 * 0.5 * (math.e - 2))
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        m, v = torch.randn(4, 6, generator=g, dtype=f64), torch.randn(4, 6, generator=g, dtype=f64)
        assert losses.kl_divergence(m, v).item() > 0
    assert losses.kl_divergence(mu, None).item() == 0   # a plain auto-encoder has no KL term


def test_gan_losses_at_known_logits():
    zero = torch.zeros(2, 7)
    assert losses.generator_gan_loss(zero).item() == pytest.approx(math.log(2))
    assert losses.discriminator_gan_loss(zero, zero).item() == pytest.approx(2 * math.log(2))
    big = torch.full((2, 7), 30.0)
    # a confident, right discriminator: loss ≈ 0; the generator whose fakes are called fake: large loss
    assert losses.discriminator_gan_loss(big, -big).item() == pytest.approx(0, abs=1e-10)
    assert losses.generator_gan_loss(-big).item() == pytest.approx(30, rel=1e-6)
    x = torch.tensor([[1.5, -0.5]])
    softplus = lambda t: math.log1p(math.exp(t))  # noqa: E731  −log σ(t) = softplus(−t)
    assert losses.generator_gan_loss(x).item() == pytest.approx((softplus(-1.5) + softplus(0.5)) / 2)
    assert losses.discriminator_gan_loss(x, x).item() == pytest.approx(
        (softplus(-1.5) + softplus(0.5)) / 2 + (softplus(1.5) + softplus(-0.5)) / 2)


def test_generator_loss_weighted_sum():
    g = torch.Generator().manual_seed(1)
    pred, target = torch.randn(2, 4, 3, generator=g, dtype=f64), torch.randn(2, 4, 3, generator=g, dtype=f64)
    mu, lv = torch.randn(2, 3, generator=g, dtype=f64), torch.randn(2, 3, generator=g, dtype=f64)
    logits = torch.randn(2, 2, generator=g, dtype=f64)
    w = losses.LossWeights()
    assert (w.edge, w.kl, w.gan) == (1.0, 8e-4, 0.1)
    t = losses.generator_loss(pred, target, mu, lv, EDGES, fake_logits=logits)
    expected = (losses.reconstruction_l1(pred, target) + w.edge * losses.edge_loss(pred, target, EDGES)
                + w.kl * losses.kl_divergence(mu, lv) + w.gan * losses.generator_gan_loss(logits))
    assert set(t) == {"recon", "edge", "kl", "gan", "total"}
    assert torch.allclose(t["total"], expected)
    t2 = losses.generator_loss(pred, target, mu, lv, EDGES, weights=losses.LossWeights(edge=0, kl=0))
    assert "gan" not in t2 and torch.allclose(t2["total"], t2["recon"])


def test_clothed_region_mask_excludes_head_hands_feet():
    body = load_body_cached("openbody-2k")
    mask = clothed_region_mask(body)
    labels = np.asarray(body.part_labels)
    assert mask.shape == (body.num_vertices,) and mask.dtype == bool
    for part in ("head", "hand", "foot"):
        idx = cape_lite.PART_NAMES.index(part)
        assert (labels == idx).any() and not mask[labels == idx].any()
    for part in ("torso", "pelvis", "upper_arm", "forearm", "thigh", "shin", "neck"):
        assert mask[labels == cape_lite.PART_NAMES.index(part)].all()

    class NoLabels:
        part_labels = None

    with pytest.raises(ValueError, match="part_labels"):
        clothed_region_mask(NoLabels())


def test_gan_label_smoothing():
    real, fake = torch.full((2, 5), 4.0, dtype=f64), torch.full((2, 5), -4.0, dtype=f64)
    sharp = losses.discriminator_gan_loss(real, fake)
    smooth = losses.discriminator_gan_loss(real, fake, label_smoothing=0.1)
    # a confident, correct discriminator pays almost nothing without smoothing, and ~2·(0.1·4 + softplus(−4)) with it
    assert sharp.item() < 0.04 and smooth.item() == pytest.approx(2 * (0.1 * 4 + np.log1p(np.exp(-4))), rel=1e-6)
    g = losses.generator_gan_loss(real, label_smoothing=0.1)
    assert g.item() == pytest.approx(0.1 * 4 + np.log1p(np.exp(-4)), rel=1e-6)
    w = losses.LossWeights(label_smoothing=0.1)
    pred = target = torch.zeros(1, 4, 3, dtype=f64)
    t = losses.generator_loss(pred, target, torch.zeros(1, 2, dtype=f64), torch.zeros(1, 2, dtype=f64), EDGES,
                              fake_logits=real, weights=w)
    assert t["gan"].item() == pytest.approx(g.item())
    with pytest.raises(ValueError, match="label_smoothing"):
        losses.discriminator_gan_loss(real, fake, label_smoothing=0.6)


def test_the_coverage_term_is_the_cross_entropy_of_the_covered_masks():
    """coverage_loss is the mean binary cross-entropy (log 2 at logit 0; near 0 for confident right
    logits), joins Eq. 9 with γ_cov only when both logits and masks are given, and refuses a shape
    mismatch or one of the pair alone."""
    import math
    from cape_lite.config import LossWeights
    from cape_lite.nn.losses import coverage_loss, generator_loss
    cov = torch.tensor([[1.0, 0.0, 1.0]])
    assert float(coverage_loss(torch.zeros(1, 3), cov)) == pytest.approx(math.log(2))
    assert float(coverage_loss(20 * (2 * cov - 1), cov)) < 1e-6
    pred, target = torch.zeros(1, 3, 3), torch.zeros(1, 3, 3)
    mu, lv, edges = torch.zeros(1, 2), torch.zeros(1, 2), torch.tensor([[0, 1], [1, 2]])
    plain = generator_loss(pred, target, mu, lv, edges)
    t = generator_loss(pred, target, mu, lv, edges, weights=LossWeights(coverage=2.0),
                       coverage_logits=torch.zeros(1, 3), covered=cov)
    assert "coverage" not in plain and float(t["total"] - plain["total"]) == pytest.approx(2 * math.log(2), rel=1e-5)
    with pytest.raises(ValueError, match="one shape"):
        coverage_loss(torch.zeros(1, 4), cov)
    with pytest.raises(ValueError, match="both"):
        generator_loss(pred, target, mu, lv, edges, coverage_logits=torch.zeros(1, 3))
    with pytest.raises(ValueError, match="γ_cov"):
        LossWeights(coverage=-1.0)
