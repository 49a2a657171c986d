"""Every configuration in one place: a profile — ``ci`` (seconds per notebook), ``course``
(default: minutes on a 2-core laptop CPU) or ``paper`` (the official configuration, for a GPU),
chosen by ``CAPE_LITE_PROFILE`` — carries the sizes of every chapter, the network
(:class:`ModelConfig`) and how it is trained (:class:`TrainConfig`, with Eq. 9's
:class:`LossWeights`).

Notebooks and commands read every size from here, never from a second hard-coded copy::

    prof = get_profile("course")
    prof.model.nz, prof.train.lr, prof.synth_sequences
    model_config("course", nz=64)          # a profile's network with overrides

Also here: where the shipped data lives (:func:`data_path`: package data, or
``$CAPE_LITE_DATA``), the cache folder, the default device and the thread policy
(:func:`apply_thread_policy`: one thread per worker when several run side by side). This module imports nothing
else of the library (everything imports it).
"""
from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch

__all__ = ["Profile", "PROFILES", "get_profile", "ModelConfig", "TrainConfig", "LossWeights", "StudyConfig", "FitConfig", "model_config",
           "train_config", "device", "cache_dir", "data_dir", "data_path", "DataNotFoundError", "worker_count",
           "thread_count", "apply_thread_policy"]


# --------------------------------------------------------------------------------------
# the network, its losses and its training
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class LossWeights:
    """Eq. 9's weights, as in the official release, and the form of the edge term:
    ``edge_form='paper'`` is Eq. 6 (the Euclidean norm of each edge's difference, averaged over
    the edges, as the release's ``edge_loss_calc``); ``'squared'`` is the squared norm that the
    course's first networks (and the shipped checkpoint) were trained with."""

    edge: float = 1.0     # γ_edge
    kl: float = 8e-4      # γ_kl
    gan: float = 0.1      # γ_gan
    edge_form: str = "paper"
    label_smoothing: float = 0.0  # GAN targets 1 − s / s (the release: 0.1)
    coverage: float = 1.0  # γ_cov: the coverage output's cross-entropy (ModelConfig.coverage only)

    def __post_init__(self):
        if self.edge_form not in ("paper", "squared"):
            raise ValueError(f"edge_form must be 'paper' or 'squared', got {self.edge_form!r}")
        if not 0 <= self.label_smoothing < 0.5:
            raise ValueError(f"label_smoothing must be in [0, 0.5), got {self.label_smoothing!r}")
        if not (self.coverage >= 0 and math.isfinite(self.coverage)):
            raise ValueError(f"coverage (γ_cov) must be a finite weight ≥ 0, got {self.coverage!r}")


@dataclass(frozen=True)
class ModelConfig:
    """Everything that defines a network (stored in checkpoints; a checkpoint of another config
    is refused). ``filters[i]`` are the output channels of encoder layer i; the mesh is
    down-sampled by ``ds_factor`` after each layer listed in ``pool_after`` (0-based), and the
    decoder mirrors it. ``reduction``: channels of the 1 × 1 layer before the encoder's linear
    layers (the release's ``reduce_dim``; None: none, as CoMA); with ``narrow_decoder`` the
    decoder's first linear layer makes that many channels too and a 1 × 1 layer widens them to
    ``filters[-1]`` (as the release). ``residual``: the decoder's residual blocks (the paper's
    ablation); ``encoder_residual``: residual blocks in the encoder too (the release's
    ``use_res_block``, off there). ``condition_encoder``: the encoder sees the condition features
    too, q(z | x, c) (the release's ``cond_encoder``, off there).

    The ``paper`` configuration is the release's network; ``course`` departs from it where a
    measurement on SynthCAPE said so (notebook 05): a residual encoder and a full-width decoder
    input converge faster in a CPU budget."""

    body: str = "openbody-2k"
    nz: int = 18
    nz_cond: int = 24
    nz_cond2: int = 8
    filters: tuple = (64, 64, 128, 128, 256, 256, 512, 512)
    pool_after: tuple = (1, 3, 5)
    ds_factor: float = 2.0
    K: int = 2
    reduction: int | None = 16
    residual: bool = True          # decoder ResBlocks ('bottleneck'); False: plain graph convs
    encoder_residual: bool = True  # encoder ResBlocks ('full'); False: plain graph convs (the release's default)
    condition_encoder: bool = False  # q(z | x, c): condition features appended to the encoder's input
    narrow_decoder: bool = False   # True: the decoder's linear layer makes `reduction` channels, then a 1 × 1 layer widens them (the release)
    conditional: bool = True       # False: an unconditional auto-encoder (CoMA)
    variational: bool = True       # False: z = μ (a plain auto-encoder, as CoMA)
    discriminator: bool = True     # trained with the patchwise discriminator (the GAN part)
    disc_filters: tuple = (32, 64, 64)  # three conv + down-sampling blocks, then a conv to one logit
    # the official release's choices, each a switch (on in `paper`; the defaults keep the course
    # network and the shipped checkpoint as trained)
    encoder_activation: str = "elu"      # 'leaky_relu': the release's bias + leaky ReLU after each encoder conv
    condition_output: bool = False       # the condition features appended again before the decoder's output conv
    disc_K: int | None = None            # the discriminator's Chebyshev order (the release's Kd = 3); None: K
    disc_shared_condition: bool = False  # D reads G's condition networks (trained by G only), as the release
    normalization: str = "global"        # 'per_vertex': the release's per-vertex-and-coordinate std (floored)
    # the clothing layer's pose blend shapes (a departure from the paper, notebook 04): a linear map
    # of rank `pose_blend` from the pose condition R(θ) − I, per clothing type, to every vertex's
    # displacement, added to the decoder's output; 0: none (the paper's decoder)
    pose_blend: int = 0
    # the blend shapes' coefficients also read the code z (bilinear in R(θ) − I and [c, z]): each
    # garment its own correctives (where it ends, how its folds move) instead of one map per clothing type
    pose_blend_code: bool = False
    # a pose path local by construction (STAR's sparse correctives, Osman et al. 2020): per clothing
    # joint a rank-`pose_local` map from (R_j − I) ⊗ [c, z] to the displacements, multiplied by the
    # joint's fixed support (its own, its parent's and its children's skinning weights): raising
    # the arms can move the shoulders, chest and sleeves, never the trousers; 0: none
    pose_local: int = 0
    # False: the decoder's condition is the clothing label alone, so the pose reaches the cloth only
    # through the local correctives (with pose_local) — the network cannot move the legs for the arms
    decoder_pose: bool = True
    # a coverage output: a per-vertex logit of "a garment covers this vertex", trained on the data's
    # `covered` masks (LossWeights.coverage), whose probability multiplies the displacement, so that
    # bare skin gets no cloth wherever the garment ends
    coverage: bool = False
    name: str = "cape"

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @staticmethod
    def from_dict(d: dict) -> "ModelConfig":
        known = {f for f in ModelConfig.__dataclass_fields__}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown model-config fields {sorted(unknown)}: expected a subset of {sorted(known)}")
        return ModelConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})

    @property
    def sampling_factors(self) -> tuple:
        n_pool = max(len(self.pool_after), len(self.disc_filters) if self.discriminator else 0)
        return (float(self.ds_factor),) * n_pool


@dataclass(frozen=True)
class TrainConfig:
    """How a network is trained (stored in checkpoints; resuming under another one is refused,
    except for ``epochs``, ``max_steps``, the checkpoint intervals, ``compile`` and ``pose_refit_rank``).

    ``optimizer``: 'adam' or 'sgd' (SGD with ``momentum``, as the official release), for the
    generator with ``lr`` and for the discriminator with ``disc_lr``; both decay by ``lr_decay``
    after every epoch (ExponentialLR). ``weight_decay``: L2 on all parameters of both networks
    (the release's 2e-3 acts on its fully-connected layers); ``blend_weight_decay`` more of it on the
    generator's pose blend shapes alone. ``max_steps``: stop after this many
    optimiser steps in all, even mid-epoch (tests, ci); a resumed run continues where it stopped.

    ``checkpoint_every`` (epochs), ``checkpoint_every_steps`` and ``checkpoint_every_minutes``
    (None: off): the resumable checkpoint is written at whichever comes first, mid-epoch too (a
    kill -9 loses at most that much). ``amp``: bf16 autocast on CUDA (fp32 otherwise). ``compile``:
    ``torch.compile`` the training step (True: the inductor backend; or a backend's name)."""

    epochs: int
    batch_size: int = 16
    optimizer: str = "adam"
    lr: float = 1e-3
    momentum: float = 0.9
    lr_decay: float = 0.99
    weight_decay: float = 0.0
    disc_lr: float = 1e-4
    loss_weights: LossWeights = field(default_factory=LossWeights)
    seed: int = 0
    max_steps: int | None = None
    checkpoint_every: int = 1
    checkpoint_every_steps: int | None = None
    checkpoint_every_minutes: float | None = None
    amp: bool = False
    compile: bool | str = False
    grad_clip: float | None = None  # clip the generator's gradients at this global norm (the release: 5)
    disc_updates: int = 1  # discriminator updates per generator update, on the same batch (the release: 1)
    # cross-frame training (a departure from the paper's objective, notebook 05): with this
    # probability a frame's code is encoded from another training frame of the same outfit (or
    # sequence), while the decoder gets the target frame's own pose and must reproduce it; the code
    # can then only carry what the garment keeps across frames, and the pose must explain the rest
    cross_frame: float = 0.0
    cross_frame_group: str = "outfit"  # 'outfit' (outfit_id; seq_id when the data has none) or 'sequence'
    # L2 on the pose blend shapes' weights alone (added to ``weight_decay`` there): a ridge penalty.
    # A map bilinear in the pose and the code fits the training poses with weights that overshoot
    # outside them; a ridge regression of that form follows the arms-up ramp far better penalised
    # than not (notebook A5)
    blend_weight_decay: float = 0.0
    # after the last step, the pose blend shapes fitted in closed form at this rank (0: off): a
    # ridge regression bilinear in the pose and the code on the residual the trained network leaves
    # (train/pose_refit.py; a departure from the paper, notebook 05). It acts after training, so a
    # run resumes whatever it is, and load_checkpoint returns the refitted generator
    pose_refit_rank: int = 0

    def __post_init__(self):
        if not isinstance(self.epochs, int) or self.epochs < 1:
            raise ValueError(f"epochs must be a positive integer, got {self.epochs!r}")
        if not isinstance(self.batch_size, int) or self.batch_size < 1:
            raise ValueError(f"batch_size must be a positive integer, got {self.batch_size!r}")
        if self.optimizer not in ("adam", "sgd"):
            raise ValueError(f"optimizer must be 'adam' or 'sgd', got {self.optimizer!r}")
        for name in ("lr", "disc_lr", "lr_decay"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")
        if not (isinstance(self.blend_weight_decay, (int, float)) and self.blend_weight_decay >= 0
                and math.isfinite(self.blend_weight_decay)):
            raise ValueError(f"blend_weight_decay must be a finite number ≥ 0, got {self.blend_weight_decay!r}")
        if self.weight_decay < 0 or not 0 <= self.momentum < 1:
            raise ValueError(f"weight_decay must be ≥ 0 and momentum in [0, 1), got {self.weight_decay}, {self.momentum}")
        if self.max_steps is not None and (not isinstance(self.max_steps, int) or self.max_steps < 1):
            raise ValueError(f"max_steps must be None or a positive integer, got {self.max_steps!r}")
        if not isinstance(self.checkpoint_every, int) or self.checkpoint_every < 1:
            raise ValueError(f"checkpoint_every must be a positive integer (epochs), got {self.checkpoint_every!r}")
        if self.checkpoint_every_steps is not None and (not isinstance(self.checkpoint_every_steps, int)
                                                        or self.checkpoint_every_steps < 1):
            raise ValueError(f"checkpoint_every_steps must be None or a positive integer, got {self.checkpoint_every_steps!r}")
        m = self.checkpoint_every_minutes
        if m is not None and not (isinstance(m, (int, float)) and m > 0 and math.isfinite(m)):
            raise ValueError(f"checkpoint_every_minutes must be None or a positive number, got {m!r}")
        if not isinstance(self.amp, bool):
            raise ValueError(f"amp must be True or False, got {self.amp!r}")
        if self.grad_clip is not None and not (isinstance(self.grad_clip, (int, float)) and self.grad_clip > 0
                                               and math.isfinite(self.grad_clip)):
            raise ValueError(f"grad_clip must be None or a positive finite number, got {self.grad_clip!r}")
        if not isinstance(self.disc_updates, int) or self.disc_updates < 1:
            raise ValueError(f"disc_updates must be a positive integer, got {self.disc_updates!r}")
        if not (isinstance(self.pose_refit_rank, int) and not isinstance(self.pose_refit_rank, bool) and self.pose_refit_rank >= 0):
            raise ValueError(f"pose_refit_rank must be an integer ≥ 0 (0: no refit), got {self.pose_refit_rank!r}")
        if not (isinstance(self.cross_frame, (int, float)) and 0.0 <= self.cross_frame <= 1.0):
            raise ValueError(f"cross_frame must be a probability in [0, 1], got {self.cross_frame!r}")
        if self.cross_frame_group not in ("outfit", "sequence"):
            raise ValueError(f"cross_frame_group must be 'outfit' or 'sequence', got {self.cross_frame_group!r}")
        if not isinstance(self.compile, (bool, str)) or self.compile == "":
            raise ValueError(f"compile must be True, False or a torch.compile backend name, got {self.compile!r}")
        if isinstance(self.loss_weights, dict):  # tolerate a dict, as from_dict / JSON hands it
            object.__setattr__(self, "loss_weights", LossWeights(**self.loss_weights))
        if not isinstance(self.loss_weights, LossWeights):
            raise TypeError(f"loss_weights must be a losses.LossWeights, got {type(self.loss_weights).__name__}")

    def to_dict(self) -> dict:
        """Plain types only (ints, floats, str, None, a nested dict for the loss weights)."""
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "TrainConfig":
        known = set(TrainConfig.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown train-config fields {sorted(unknown)}: expected a subset of {sorted(known)}")
        d = dict(d)
        if isinstance(d.get("loss_weights"), dict):
            # written before the edge term had a form: it was the squared one
            d["loss_weights"] = LossWeights(**{"edge_form": "squared", **d["loss_weights"]})
        return TrainConfig(**d)


# --------------------------------------------------------------------------------------
# profiles
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class StudyConfig:
    """Chapter 07's sizes: the real-vs-fake study (the paper: 300 shortlong pairs in varied poses,
    100 A-pose samples per type, 10 raters per pair) and its simulation and judge."""

    varied_pairs: int = 16        # test case 1: held-out shortlong frames in their own poses
    apose_per_type: int = 2       # test case 2: A-pose pairs per clothing type
    raters_per_pair: int = 5      # the paper: 10
    trials_per_rater: int | None = None  # None: every rater sees every test pair
    practice: int = 2             # practice pairs with feedback, first
    catch: int = 2                # obviously broken fakes among the test pairs
    render_size: tuple = (300, 450)
    sim_raters: int = 30          # simulated raters in the notebook's study
    sim_pairs: int = 120          # pairs of the simulated study (no renders needed)
    bootstrap: int = 1000
    judge_train: int = 600        # real training frames for the automated judge (and as many fakes)
    judge_steps: int | None = 400  # optimiser steps of the judge's CoMA-1 / CAPE w/o discriminator (None: full training)


@dataclass(frozen=True)
class SampleConfig:
    """Chapter 06's sizes: the figures, the animation, the factor analysis and the explorer."""

    fig5_shapes: int = 3          # unseen body shapes in Fig. 5
    fig5_codes: int = 2           # codes z per clothing type and shape
    interp_steps: int = 7         # codes along an interpolation
    anim_frames: int = 24         # frames of the animation (GIF)
    anim_size: tuple = (240, 320)
    factor_frames_per_seq: int = 2  # frames per sequence encoded for "what z means" (factors are per garment)
    explorer_axes: int = 6        # z sliders (principal axes of the posterior)
    explorer_size: tuple = (640, 560)
    # the generator measures (sample.measures; scripts/generator_measures.py's defaults, which
    # Table 2's generator columns come from: the same seed and sizes read its cached drape back)
    measure_seed: int = 3817      # the fresh garments' and the samples' seed
    measure_garments: int = 48    # fresh garments per clothing type (the regions and the drape's numbers)
    measure_samples: int = 8      # samples per type (type control, diversity)
    measure_codes: int = 8        # codes per source (type switch)
    measure_outfits: int = 2      # fresh outfits per type along each ramp (locality)
    measure_poses: tuple | None = None  # names of measures.MEASURE_POSES (None: all)
    measure_ramps: tuple | None = None  # names of pose_response.RAMPS (None: all)


@dataclass(frozen=True)
class FitConfig:
    """Chapter 08's sizes: image fitting (SMPLify, SMPLify + CAPE, Table 3; the paper: 120
    examples). Weights follow SMPLify-X's ``fit_smpl.yaml`` schedule, scaled by ``prior_scale``
    to the course's 256² images."""

    image_size: int = 256          # rendered ground-truth masks and keypoints (pixels, square)
    fit_size: int = 128            # silhouettes are fitted at this size (area-averaged targets)
    focal: float = 500.0           # pixels
    distance: tuple = (3.5, 4.5)   # camera distance range (m)
    yaw: float = 0.5               # camera turn about the vertical, ± radians
    keypoint_noise_px: float = 2.0
    split: str = "test"            # held-out sequences of the profile's SynthCAPE
    n_examples: int = 120          # Table 3 from the command line (the paper's 120)
    notebook_examples: int = 8     # the subset the notebook fits
    batch: int = 8                 # images fitted at once
    camera_steps: int = 60
    smplify_steps: int = 60        # per stage
    pose_weights: tuple = (404.0, 404.0, 57.4, 4.78)
    shape_weights: tuple = (100.0, 50.0, 10.0, 5.0)
    prior_scale: float = 1e-3
    angle_weight: float = 0.1
    rho: float = 20.0              # Geman–McClure scale (pixels)
    flip_ratio: float = 0.4        # try the 180° turn when shoulder width < this × torso length
    lr: float = 0.03
    cape_steps: int = 40
    cape_lr: float = 0.01
    sigma: float = 1e-4            # soft silhouette sharpness (squared NDC units)
    sil_weight: float = 100.0
    cape_kp_weight: float = 0.1
    z_weight: float = 1.0


@dataclass(frozen=True)
class Profile:
    """The sizes of one profile, for every chapter. ``model`` / ``train``: the network and its
    training; ``model_body``: the body SynthCAPE is stored on and the network is built on."""

    name: str
    lesson_body: str       # the body chapters 00–03 draw and check on (the network's is model_body)
    render_size: tuple     # pyvista window (width, height) for static figures
    n_check_samples: int   # random shapes/poses for the from-scratch vs library checks
    bench_repeats: int     # timing repeats in benchmarks
    model: ModelConfig
    train: TrainConfig
    synth_subjects: int = 2     # SynthCAPE subjects (body shapes) seen in training, one outfit per type each
    synth_sequences: int = 2    # sequences of the training motions per outfit
    synth_heldout_sequences: int = 1  # sequences of the held-out motions per outfit (unseen pose)
    synth_unseen_subjects: int = 1    # subjects in outfits of their own, never trained on (unseen outfit)
    synth_unseen_sequences: int = 1   # sequences per unseen outfit
    synth_frames: int = 8       # frames per sequence
    synth_batch: int = 8        # sequences draped at once
    model_body: str = "openbody-2k"
    #: where the profile's clothing data comes from: "generate" (SynthCAPE sized by synth_*, cached)
    #: or "sample" (the shipped SynthCAPE sample: no generation, seconds)
    dataset: str = "generate"
    study: StudyConfig = StudyConfig()
    sample: SampleConfig = SampleConfig()
    fit: FitConfig = FitConfig()

    def __post_init__(self):
        if self.model.body != self.model_body:
            raise ValueError(f"profile {self.name!r}: the network's body {self.model.body!r} must be the "
                             f"data's body {self.model_body!r}")
        if self.dataset not in ("generate", "sample"):
            raise ValueError(f"profile {self.name!r}: dataset must be 'generate' or 'sample', got {self.dataset!r}")


PROFILES = {
    "ci": Profile(
        "ci", lesson_body="openbody-2k", dataset="sample", render_size=(480, 360), n_check_samples=4, bench_repeats=3,
        synth_subjects=1, synth_sequences=2, synth_heldout_sequences=1, synth_unseen_subjects=1,
        synth_unseen_sequences=1, synth_frames=6, synth_batch=8,
        # tiny: seconds
        model=ModelConfig(body="openbody-2k", filters=(4, 4, 8, 8), pool_after=(1, 3), reduction=4, nz_cond=8,
                          nz_cond2=4, disc_filters=(4, 8, 8)),
        train=TrainConfig(epochs=2, batch_size=8, optimizer="adam", lr=1e-3, disc_lr=1e-4,
                          loss_weights=LossWeights(edge_form="squared")),
        study=StudyConfig(varied_pairs=4, apose_per_type=1, raters_per_pair=3, practice=1, catch=1, render_size=(120, 180),
                          sim_raters=12, sim_pairs=24, bootstrap=200, judge_train=24, judge_steps=6),
        sample=SampleConfig(fig5_shapes=2, fig5_codes=1, interp_steps=4, anim_frames=6, anim_size=(120, 160),
                            factor_frames_per_seq=6, explorer_axes=4, explorer_size=(480, 400),
                            measure_garments=2, measure_samples=2, measure_codes=1, measure_outfits=1,
                            measure_poses=("a-pose", "arms up", "punch (unseen motion)"), measure_ramps=("arms up",)),
        fit=FitConfig(image_size=128, fit_size=64, focal=250.0, n_examples=4, notebook_examples=2, batch=2,
                      camera_steps=15, smplify_steps=10, cape_steps=4)),
    # CAPE's regime at a CPU's scale: 8 subjects × 4 outfits, each through every training motion
    # twice (26 sequences, and 2 of the held-out motions), 2 more subjects in unseen outfits
    "course": Profile(
        "course", lesson_body="openbody-7k", render_size=(900, 600), n_check_samples=16, bench_repeats=10,
        synth_subjects=8, synth_sequences=26, synth_heldout_sequences=2, synth_unseen_subjects=2,
        synth_unseen_sequences=6, synth_frames=8, synth_batch=32,
        # a smaller network on the 2k body that trains in minutes on a CPU
        # the release's discriminator (four conv + down-sampling blocks, Kd = 3, the generator's
        # condition networks, targets 0.9 / 0.1), with its learning rate and update ratio measured
        # (scripts/disc_tuning.py, notebook 05): with the course's first D (three blocks, K = 2,
        # lr 1e-4) its held-out accuracy never left chance
        # Pose blend shapes and cross-frame training (both departures from the paper, notebooks
        # 04–05): with the paper's decoder and objective the clothing moved by 4–7 % of the drape's
        # change along the pose ramps, also with γ_kl ×10 (KL 3.8 nats); with both, 400 steps
        # reach 47 % and a correlation of 0.33 (scripts/pose_remedies.py, course-measurements.jsonl);
        # trained, the blend shapes respond to the pose per clothing type (arms up +0.65), fitted in
        # closed form afterwards (pose_refit_rank) per garment through the code (notebooks 05, 06)
        model=ModelConfig(body="openbody-2k", filters=(16, 16, 32, 32, 64, 64, 96, 96), reduction=8,
                          disc_filters=(16, 32, 32, 32), disc_K=3, disc_shared_condition=True, pose_blend=64),
        # Adam converges in far fewer epochs than the release's SGD: minutes on a laptop CPU. lr 3e-3:
        # after 3 epochs 1.85 mm held-out against 2.04 with 1e-3 (notebook 05); 6 epochs with a
        # faster decay: the course run in ≤ 20 min on 2 cores
        # Eq. 6 as the paper writes it (edge_form='paper'; 'squared' measured against it in notebook 05)
        train=TrainConfig(epochs=6, batch_size=16, optimizer="adam", lr=3e-3, lr_decay=0.8, disc_lr=1e-3,
                          disc_updates=3, loss_weights=LossWeights(label_smoothing=0.1), cross_frame=1.0,
                          pose_refit_rank=256)),
    "paper": Profile(
        "paper", lesson_body="openbody-7k", render_size=(1200, 800), n_check_samples=64, bench_repeats=20,
        # CAPE's 8 + 3 subjects, over 80K frames
        synth_subjects=11, synth_sequences=40, synth_heldout_sequences=4, synth_unseen_subjects=2,
        synth_unseen_sequences=10, synth_frames=50, synth_batch=32, model_body="openbody-7k",
        # the official release's network (8 conv layers, filters 64…512, ×2 down-sampling three times, K = 2)
        model=ModelConfig(body="openbody-7k", encoder_residual=False, narrow_decoder=True, encoder_activation="leaky_relu",
                          condition_output=True, disc_K=3, disc_shared_condition=True, normalization="per_vertex",
                          disc_filters=(64, 64, 128, 128)),  # four conv + down-sampling blocks (the paper's text)
        # the official release: SGD with momentum 0.9, lr 8e-3 (the discriminator's a tenth of it),
        # ×0.99 per epoch, L2 2e-3, batch 16, 60 epochs
        train=TrainConfig(epochs=60, batch_size=16, optimizer="sgd", lr=8e-3, momentum=0.9, lr_decay=0.99,
                          weight_decay=2e-3, disc_lr=8e-4, loss_weights=LossWeights(label_smoothing=0.1),
                          grad_clip=5.0),
        study=StudyConfig(varied_pairs=300, apose_per_type=100, raters_per_pair=10, trials_per_rater=50, practice=5,
                          catch=10, render_size=(600, 900), sim_raters=100, sim_pairs=700, bootstrap=10000,
                          judge_train=4000, judge_steps=None),
        sample=SampleConfig(fig5_shapes=5, fig5_codes=3, interp_steps=9, anim_frames=60, anim_size=(480, 640),
                            factor_frames_per_seq=10, explorer_axes=8, explorer_size=(900, 700)),
        fit=FitConfig(fit_size=256, notebook_examples=16, batch=16, camera_steps=100, smplify_steps=100, cape_steps=100)),
}


def get_profile(name=None) -> Profile:
    """The profile named by ``name`` or ``$CAPE_LITE_PROFILE`` (default ``course``); a
    :class:`Profile` is returned as it is."""
    if isinstance(name, Profile):
        return name
    name = name or os.environ.get("CAPE_LITE_PROFILE", "course")
    if name not in PROFILES:
        raise ValueError(f"unknown profile {name!r}: expected one of {sorted(PROFILES)} (set CAPE_LITE_PROFILE)")
    return PROFILES[name]


def model_config(profile=None, **overrides) -> ModelConfig:
    """The network of a profile (a name, a :class:`Profile` or a :class:`ModelConfig`; default
    ``$CAPE_LITE_PROFILE``) with field overrides, e.g. ``model_config('course', nz=64)``."""
    base = profile if isinstance(profile, ModelConfig) else get_profile(profile).model
    return replace(base, **overrides)


def train_config(profile=None, **overrides) -> TrainConfig:
    """The training of a profile (a name, a :class:`Profile` or a :class:`TrainConfig`) with
    field overrides, e.g. ``train_config('ci', epochs=5)``."""
    base = profile if isinstance(profile, TrainConfig) else get_profile(profile).train
    return replace(base, **overrides)


# --------------------------------------------------------------------------------------
# where things are
# --------------------------------------------------------------------------------------

class DataNotFoundError(FileNotFoundError):
    """The shipped data (bodies, SynthCAPE sample, pretrained model) cannot be found."""


def data_dir() -> Path:
    """The folder of the shipped data: ``$CAPE_LITE_DATA`` when set, else the package data
    installed with ``cape_lite`` (``cape_lite/data_samples`` in a wheel), else the repository's
    ``data_samples/`` (an editable install or a plain clone)."""
    env = os.environ.get("CAPE_LITE_DATA")
    if env:
        p = Path(env)
        if not p.is_dir():
            raise DataNotFoundError(f"CAPE_LITE_DATA={env!r} is not a folder: point it at a copy of the "
                                    "repository's data_samples/ (body/, synthcape/, checkpoints/)")
        return p
    here = Path(__file__).resolve().parent
    for p in (here / "data_samples", here.parent / "data_samples"):
        if (p / "body").is_dir():
            return p
    raise DataNotFoundError(f"the shipped data was not found next to {here} (expected cape_lite/data_samples/ in an "
                            "installed wheel or data_samples/ in the repository): reinstall cape_lite, or set "
                            "CAPE_LITE_DATA to a copy of the repository's data_samples/")


def data_path(*parts) -> Path:
    """A path inside :func:`data_dir` (not checked for existence), e.g. ``data_path('body')``."""
    try:
        return data_dir().joinpath(*parts)
    except DataNotFoundError:
        if os.environ.get("CAPE_LITE_DATA"):
            raise
        return Path(__file__).resolve().parent.parent.joinpath("data_samples", *parts)


def device() -> torch.device:
    """CUDA when available, else CPU (everything in the course runs on CPU)."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def cache_dir() -> Path:
    """``$CAPE_LITE_CACHE`` or ``~/.cache/cape_lite`` (never inside ``data_samples/``)."""
    p = Path(os.environ.get("CAPE_LITE_CACHE", Path.home() / ".cache" / "cape_lite"))
    p.mkdir(parents=True, exist_ok=True)
    return p


# --------------------------------------------------------------------------------------
# threads: one policy for the tests, the notebooks' kernels and the command line
# --------------------------------------------------------------------------------------

#: the variables every BLAS / OpenMP runtime reads at start-up; exported so that a child
#: process (a notebook kernel, a torchrun worker, a served app) starts with the same count
THREAD_ENV_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "VECLIB_MAXIMUM_THREADS",
                   "NUMEXPR_NUM_THREADS")
THREAD_ROLES = ("worker", "interactive")


def _positive_int_env(name: str) -> int | None:
    raw = os.environ.get(name)
    if raw is None or raw.strip() == "":
        return None
    try:
        n = int(raw)
    except ValueError:
        raise ValueError(f"${name} must be a positive integer, got {raw!r}") from None
    if n < 1:
        raise ValueError(f"${name} must be a positive integer, got {raw!r}")
    return n


def worker_count() -> int:
    """How many single-threaded workers fit this machine: ``$CAPE_LITE_WORKERS`` if set, else the
    CPUs this process may run on (``len(os.sched_getaffinity(0))``, which honours ``taskset`` and
    container CPU sets, unlike ``os.cpu_count()``). ``pytest -n auto`` asks this (``conftest.py``)."""
    n = _positive_int_env("CAPE_LITE_WORKERS")
    if n is not None:
        return n
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:          # macOS, Windows: no affinity API
        return max(1, os.cpu_count() or 1)


def thread_count(role: str = "interactive") -> int:
    """The intra-op threads one process of ``role`` should use.

    - ``"worker"``: one of several processes side by side (a test worker, the notebook kernel it
      starts, a background training): **1**. torch's OpenMP threads spin-wait at every parallel
      region, so two threads on two cores with another job holding one of them run 5–20× slower;
      one thread per process degrades gracefully and the parallelism comes from the workers.
    - ``"interactive"``: the only busy process (a notebook in JupyterLab, ``python -m cape_lite``):
      ``$OMP_NUM_THREADS`` if the user set it, else :func:`worker_count`.

    ``$CAPE_LITE_THREADS`` overrides both (the test configuration exports it, so every process a
    test starts inherits its worker's count)."""
    if role not in THREAD_ROLES:
        raise ValueError(f"thread role must be one of {THREAD_ROLES}, got {role!r}")
    n = _positive_int_env("CAPE_LITE_THREADS")
    if n is not None:
        return n
    if role == "worker":
        return 1
    return _positive_int_env("OMP_NUM_THREADS") or worker_count()


def apply_thread_policy(role: str = "interactive") -> int:
    """Set this process's threads by :func:`thread_count`; a worker also exports them to its children.

    Sets torch's intra-op threads and limits the BLAS/OpenMP pools already loaded (numpy, scipy:
    through ``threadpoolctl``). For ``"worker"`` it also writes :data:`THREAD_ENV_VARS` and
    ``CAPE_LITE_THREADS`` into ``os.environ``, so that a notebook kernel, a torchrun worker or a
    served app started from a test is a single-threaded worker too; an interactive process exports
    nothing (a torchrun it starts still gives each of its processes one thread). Called by the test
    configuration (``"worker"``), by ``python -m cape_lite`` (``"interactive"``, or ``"worker"`` in
    each process of a torchrun) and, when ``$CAPE_LITE_THREADS`` is set, by ``import cape_lite`` (a
    kernel started by a test worker). Returns the count."""
    n = thread_count(role)
    if role == "worker":
        for var in THREAD_ENV_VARS:
            os.environ[var] = str(n)
        os.environ["CAPE_LITE_THREADS"] = str(n)
    torch.set_num_threads(n)
    try:
        from threadpoolctl import threadpool_limits
        threadpool_limits(n)
    except ImportError:             # scikit-learn brings it; without it the exported variables still hold
        pass
    return n
