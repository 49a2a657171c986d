"""CAPE's losses (paper Eq. 5–9). Taught in ``notebooks/04_mesh_vae_gan.ipynb``.

All take batched displacements (B, N, 3) in the canonical pose. ``mask`` (N,) bool selects the
clothed region (``model.clothed_region_mask``: head, hands and feet out, as in the paper).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ..config import LossWeights

__all__ = ["LossWeights", "reconstruction_l1", "edge_loss", "kl_divergence", "generator_gan_loss",
           "discriminator_gan_loss", "generator_loss"]


def _mask_tensor(mask, n, device):
    m = torch.as_tensor(mask, device=device)
    if m.dtype != torch.bool or m.shape != (n,):
        raise ValueError(f"mask must be a boolean (N,) = ({n},) vertex mask (model.clothed_region_mask), "
                         f"got {tuple(m.shape)} {m.dtype}")
    return m


def _masked(x, mask):
    return x if mask is None else x[:, _mask_tensor(mask, x.shape[1], x.device)]


def reconstruction_l1(pred, target, mask=None):
    """Eq. 5: mean absolute error of the displacements over the masked vertices and xyz (m)."""
    if pred.shape != target.shape:
        raise ValueError(f"prediction {tuple(pred.shape)} and target {tuple(target.shape)} differ in shape")
    return (_masked(pred, mask) - _masked(target, mask)).abs().mean()


def edge_loss(pred, target, edges, mask=None, form: str = "paper"):
    """Eq. 6 on every mesh edge (i, j): the difference of the predicted and the true edge vector,
    d_ij = (p_i − p_j) − (t_i − t_j), averaged over the edges (both ends in ``mask`` when given).
    ``form='paper'``: the Euclidean norm ‖d_ij‖ (the paper's Eq. 6 and the release's
    ``edge_loss_calc``); ``'squared'``: ‖d_ij‖², which weights large edge errors more and small
    ones (fine wrinkles) less. The body is the same on both sides, so the edges of the clothed
    meshes T + D differ exactly as the edges of D do: it is computed on D. edges (E, 2).

    Why it helps: an L1 on vertices is blind to how neighbouring errors relate; penalising edge
    differences asks the prediction to reproduce the local shape — the slopes of folds — and not
    only each vertex's position, which the paper credits for sharper wrinkles."""
    if pred.shape != target.shape:
        raise ValueError(f"prediction {tuple(pred.shape)} and target {tuple(target.shape)} differ in shape")
    if form not in ("paper", "squared"):
        raise ValueError(f"form must be 'paper' or 'squared', got {form!r}")
    edges = torch.as_tensor(edges, device=pred.device)
    if edges.ndim != 2 or edges.shape[1] != 2 or edges.is_floating_point():
        raise ValueError(f"edges must be an (E, 2) integer array (geometry.mesh_edges), got {tuple(edges.shape)} {edges.dtype}")
    edges = edges.long()
    if mask is not None:
        m = _mask_tensor(mask, pred.shape[1], pred.device)
        edges = edges[m[edges].all(1)]
    d = pred - target
    sq = (d[:, edges[:, 0]] - d[:, edges[:, 1]]).pow(2).sum(-1)
    # the clamp keeps the norm's gradient finite where an edge is exact
    return sq.mean() if form == "squared" else sq.clamp_min(1e-24).sqrt().mean()


def kl_divergence(mu, logvar):
    """Eq. 7: KL(N(μ, σ²) ‖ N(0, I)), summed over z, averaged over the batch."""
    if logvar is None:
        return mu.new_zeros(())
    return (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(-1)).mean()


def discriminator_gan_loss(real_logits, fake_logits, label_smoothing: float = 0.0):
    """Eq. 8, the discriminator's side: every patch of a real mesh is real, of a generated mesh
    fake. ``label_smoothing`` s makes the targets 1 − s and s (the release: s = 0.1), which
    keeps an over-confident discriminator from saturating the generator's gradients."""
    s = _smoothing(label_smoothing)
    return (F.binary_cross_entropy_with_logits(real_logits, torch.full_like(real_logits, 1 - s))
            + F.binary_cross_entropy_with_logits(fake_logits, torch.full_like(fake_logits, s)))


def generator_gan_loss(fake_logits, label_smoothing: float = 0.0):
    """Eq. 8, the generator's side (the non-saturating form): make every patch look real (target
    1 − s, as the release)."""
    s = _smoothing(label_smoothing)
    return F.binary_cross_entropy_with_logits(fake_logits, torch.full_like(fake_logits, 1 - s))


def _smoothing(s: float) -> float:
    if not 0 <= s < 0.5:
        raise ValueError(f"label_smoothing must be in [0, 0.5), got {s!r}")
    return float(s)


def coverage_loss(logits, covered):
    """The coverage output's binary cross-entropy against the data's ``covered`` masks, both (B, N),
    averaged over every vertex (head, hands and feet too: they are bare, and learn to stay so)."""
    if logits.shape != covered.shape:
        raise ValueError(f"coverage logits {tuple(logits.shape)} and covered masks {tuple(covered.shape)} must have one shape (B, N)")
    return torch.nn.functional.binary_cross_entropy_with_logits(logits, covered.to(logits.dtype))


def generator_loss(pred, target, mu, logvar, edges, mask=None, fake_logits=None, weights: LossWeights = LossWeights(),
                   coverage_logits=None, covered=None):
    """Eq. 9: L = L_recon + γ_edge L_edge + γ_kl L_KL (+ γ_gan L_GAN when discriminator logits of
    ``pred`` are given; + γ_cov L_cov when coverage logits and the ``covered`` masks are). Returns a
    dict of the terms and their weighted sum under 'total'."""
    terms = {"recon": reconstruction_l1(pred, target, mask),
             "edge": edge_loss(pred, target, edges, mask, form=weights.edge_form),
             "kl": kl_divergence(mu, logvar)}
    total = terms["recon"] + weights.edge * terms["edge"] + weights.kl * terms["kl"]
    if fake_logits is not None:
        terms["gan"] = generator_gan_loss(fake_logits, weights.label_smoothing)
        total = total + weights.gan * terms["gan"]
    if (coverage_logits is None) != (covered is None):
        raise ValueError("the coverage term needs both the coverage logits and the covered masks")
    if coverage_logits is not None:
        terms["coverage"] = coverage_loss(coverage_logits, covered)
        total = total + weights.coverage * terms["coverage"]
    terms["total"] = total
    return terms
