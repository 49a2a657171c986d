"""One training step of CAPE's VAE-GAN, as functions of the run's state
(:class:`cape_lite.train.state.TrainState`): the discriminator's update on the real batch
against the detached reconstruction (Eq. 8), then the generator's on Eq. 9. The two small
modules are what DDP wraps. Taught in ``notebooks/05_training_and_evaluation.ipynb``."""
from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn

from ..config import ModelConfig, TrainConfig
from ..nn.losses import discriminator_gan_loss, generator_loss
from ..nn.model import CAPE, PatchDiscriminator
from .distributed import Ranks
from .state import TrainState

__all__ = ["GeneratorStep", "DiscriminatorStep", "StepContext", "discriminator_update", "generator_update"]


class GeneratorStep(nn.Module):
    """The generator's training forward with ε given: z = μ + σ·ε, the reconstruction, μ, log σ²
    (the code encoded from ``enc_disp`` / ``enc_rot`` when given: cross-frame training).
    (``CAPE.forward`` draws ε from the global RNG; the trainer draws it from its own generator, for
    the whole global batch, so that 1 and N processes see the same numbers.) The module DDP wraps."""

    def __init__(self, G: CAPE):
        super().__init__()
        self.G = G

    def forward(self, disp, rot, clo, eps, enc_disp=None, enc_rot=None):
        # cross-frame training encodes another frame (enc_disp, enc_rot) and decodes under rot
        mu, logvar = self.G.encode(disp if enc_disp is None else enc_disp, rot if enc_rot is None else enc_rot, clo)
        z = mu + torch.exp(0.5 * logvar) * eps if logvar is not None else mu
        if self.G.coverage_out is not None:  # (recon, coverage logits), μ, log σ²
            return self.G.decode(z, rot, clo, coverage_logits=True), mu, logvar
        return self.G.decode(z, rot, clo), mu, logvar


class DiscriminatorStep(nn.Module):
    """The discriminator's logits of the real and of the (detached) generated batch: one forward
    of the module DDP wraps."""

    def __init__(self, D: PatchDiscriminator):
        super().__init__()
        self.D = D

    def forward(self, real, fake, rot, clo):
        return self.D(real, rot, clo), self.D(fake, rot, clo)


@dataclass
class StepContext:
    """What a step needs besides the state: the configs, the clothed region and its edges (the
    losses count only them), the (DDP-wrapped) step modules, this process's ranks and the
    autocast context (bf16 on a GPU when ``amp``)."""

    model_config: ModelConfig
    train_config: TrainConfig
    mask: torch.Tensor
    edges: torch.Tensor
    g_step: nn.Module
    d_step: nn.Module | None
    ranks: Ranks
    autocast: Callable = contextlib.nullcontext


def discriminator_update(state: TrainState, ctx: StepContext, real_in, fake_in, rot, clo, weight: float, share: float,
                         guard: Callable) -> float:
    """``disc_updates`` updates of the discriminator on standardised real and detached generated
    fields; returns its loss (the mean over the global batch). ``weight`` scales this process's
    loss so that DDP's mean of the gradients is the global batch's; ``share`` its part of the
    mean; ``guard(values)`` raises on a non-finite loss before the update it would make."""
    tc, G, D = ctx.train_config, state.model, state.discriminator
    D.train()
    D.requires_grad_(True)
    shared = D.cond is None and G.cond is not None and ctx.model_config.disc_shared_condition
    if shared:  # D's own loss must not train G's condition networks
        G.cond.requires_grad_(False)
    for _ in range(tc.disc_updates):  # an update ratio > 1 lets a slow D keep up with G
        with ctx.autocast():
            real_l, fake_l = ctx.d_step(real_in, fake_in, rot, clo)
        d_loss = discriminator_gan_loss(real_l.float(), fake_l.float(), tc.loss_weights.label_smoothing)
        d_val = float(ctx.ranks.all_reduce((d_loss.detach() * share).reshape(1).cpu(), "the discriminator's loss")[0]) \
            if ctx.ranks.world_size > 1 else d_loss.item()
        guard({"disc": d_val})
        state.disc_optimizer.zero_grad(set_to_none=True)
        # scaled by γ_gan as the release's loss_d (Adam barely notices; SGD's step does)
        (d_loss * (weight * tc.loss_weights.gan)).backward()
        state.disc_optimizer.step()
    if shared:
        G.cond.requires_grad_(True)
    return d_val


def generator_update(state: TrainState, ctx: StepContext, recon, disp, mu, logvar, fake_logits, weight: float,
                     share: float, vote: bool, guard: Callable, coverage_logits=None, covered=None) -> tuple:
    """The generator's update on Eq. 9 (reconstruction, edges, KL, and the adversarial term from
    ``fake_logits`` when there is a discriminator); returns (the loss terms as floats, means over
    the global batch; whether any process voted for a checkpoint — the vote rides on the losses'
    collective, so it costs nothing)."""
    tc, G = ctx.train_config, state.model
    # the losses are taken on standardised displacements (units of the data's std, as the
    # release's normalised data): in metres an L1 of ~3e-3 would leave γ_kl·KL dominant and
    # collapse the posterior; the discriminator sees the same units
    terms = generator_loss(G.normalize(recon), G.normalize(disp), mu.float(), None if logvar is None else logvar.float(),
                           ctx.edges, ctx.mask, fake_logits=fake_logits, weights=tc.loss_weights,
                           coverage_logits=None if coverage_logits is None else coverage_logits.float(), covered=covered)
    stacked = torch.stack([terms[k].detach().float() for k in terms])  # one device sync for all terms
    if ctx.ranks.world_size > 1:
        reduced = ctx.ranks.all_reduce(torch.cat([(stacked * share).cpu(), torch.tensor([float(vote)])]),
                                       "the losses' average")
        values, votes = dict(zip(terms, reduced[:-1].tolist())), float(reduced[-1])
    else:
        values, votes = dict(zip(terms, stacked.tolist())), float(vote)
    guard(values)
    state.optimizer.zero_grad(set_to_none=True)
    (terms["total"] * weight if weight != 1.0 else terms["total"]).backward()
    if tc.grad_clip is not None:  # the release clips the generator's gradients at global norm 5
        torch.nn.utils.clip_grad_norm_(G.parameters(), tc.grad_clip)
    state.optimizer.step()
    return values, votes > 0
