"""The CAPE Mesh-VAE-GAN: condition networks, graph-convolutional encoder and decoder on the
body's own mesh, and the patchwise mesh discriminator. Taught in
``notebooks/04_mesh_vae_gan.ipynb``.

Shapes (B = batch, N = body vertices):

* ``disp`` (B, N, 3) clothing displacements in the canonical pose (``datasets``' ``disp``);
* ``rot`` (B, 126) the pose condition: rotation matrices of the 14 clothing joints
  (``poses.pose_condition``); ``clo`` (B, 4) the clothing-type one-hot (``clo_label``);
* z (B, nz).

The encoder (as in the official release, unless ``condition_encoder``) sees only the displacements; the decoder and the
discriminator see the conditions, embedded by the small networks C1 (pose) and C2 (clothing) and
appended both to z and to every vertex's features before each decoder block. The same class with
``conditional=False, residual=False`` and CoMA's filters is the CoMA baseline.

Two departures from the paper, each a switch measured in ``scripts/generator_screen.py``:
``pose_local`` (:class:`LocalPoseCorrectives`, STAR-style per-joint pose correctives limited to the
vertices each joint moves, with ``decoder_pose=False`` the pose's only path) and ``coverage`` (a
per-vertex probability of cloth, trained on the data's ``covered`` masks, that multiplies D).
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ..config import ModelConfig, model_config
from ..mesh.graph import ChebConv, Pool, ResBlock, Unpool
from ..mesh.mesh_sampling import MeshSampling, mesh_sampling
from ..body.smpl import CLOTHING_JOINTS, PART_NAMES, load_body_cached

__all__ = ["ModelConfig", "model_config", "CAPE", "PatchDiscriminator", "ConditionNets",
           "clothed_region_mask", "POSE_DIM", "N_CLOTHING", "pose_blend_features", "joint_supports",
           "LocalPoseCorrectives"]

POSE_DIM = 126     # 14 clothing joints × 3 × 3
N_CLOTHING = 4     # shortlong, shortshort, longshort, longlong
#: The decoder's last convolution starts at this fraction of its Xavier initialisation, so that an
#: untrained generator outputs displacements of millimetres (the data's scale) instead of ~1 m.
OUTPUT_INIT_SCALE = 1e-2


def clothed_region_mask(body) -> np.ndarray:
    """(N,) bool: the vertices the losses and errors count (head, hands and feet masked out, as
    in the paper)."""
    labels = getattr(body, "part_labels", None)
    if labels is None:
        raise ValueError("clothed_region_mask needs a body with per-vertex part_labels (N,) indexing PART_NAMES "
                         f"{PART_NAMES}; this body has none")
    labels = np.asarray(labels)
    if labels.ndim != 1:
        raise ValueError(f"part_labels must have shape (N,), got {labels.shape}")
    excluded = [PART_NAMES.index(p) for p in ("head", "hand", "foot")]
    return ~np.isin(labels, excluded)


def _check_condition(x, name, dim, what):
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a (B, {dim}) torch tensor ({what}), got {type(x).__name__}")
    if x.ndim != 2 or x.shape[1] != dim:
        raise ValueError(f"{name} must have shape (B, {dim}) ({what}), got {tuple(x.shape)}")
    if not x.is_floating_point():
        raise TypeError(f"{name} must be floating point ({what}), got {x.dtype}")


def _check_inputs(disp, rot, clo, n_vertices, conditional, batch=None):
    """Validate the inputs of the networks; ``batch``: the batch size the conditions must have
    (that of z in ``decode``). An unconditional model ignores rot and clo."""
    if disp is not None:
        if not isinstance(disp, torch.Tensor) or disp.ndim != 3 or disp.shape[1:] != (n_vertices, 3):
            shape = tuple(disp.shape) if hasattr(disp, "shape") else type(disp).__name__
            raise ValueError(f"displacements must be a (B, {n_vertices}, 3) tensor for this model's body, got {shape}")
        if not disp.is_floating_point():
            raise TypeError(f"displacements must be floating point, got {disp.dtype}")
        batch = len(disp)
    if conditional:
        if rot is None or clo is None:
            raise ValueError(f"a conditional model needs the pose condition rot (B, {POSE_DIM}) and the clothing "
                             f"one-hot clo (B, {N_CLOTHING})")
        _check_condition(rot, "rot", POSE_DIM, "14 rotation matrices, poses.pose_condition")
        _check_condition(clo, "clo", N_CLOTHING, "clothing one-hot, datasets.clo_label")
        if len(rot) != len(clo) or (batch is not None and len(rot) != batch):
            raise ValueError(f"batch sizes differ: {'' if batch is None else f'input {batch}, '}rot {len(rot)}, clo {len(clo)}")


class ConditionNets(nn.Module):
    """C1: the 126 pose numbers → a small MLP → ``nz_cond``; C2: the clothing one-hot → ``nz_cond2``."""

    def __init__(self, nz_cond: int, nz_cond2: int):
        super().__init__()
        self.pose = nn.Sequential(nn.Linear(POSE_DIM, 2 * nz_cond), nn.LeakyReLU(0.2), nn.Linear(2 * nz_cond, nz_cond))
        self.clothing = nn.Linear(N_CLOTHING, nz_cond2)
        self.dim = nz_cond + nz_cond2

    def forward(self, rot, clo):
        return torch.cat([self.pose(rot), self.clothing(clo)], -1)


def _tile(c, n):
    """(B, C) → (B, n, C): the same condition features on every vertex."""
    return c[:, None, :].expand(-1, n, -1)


_ACTIVATIONS = {"elu": nn.ELU, "leaky_relu": lambda: nn.LeakyReLU(0.2)}


def _activation(name: str) -> nn.Module:
    if name not in _ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r}: expected one of {sorted(_ACTIVATIONS)}")
    return _ACTIVATIONS[name]()


class _Plain(nn.Module):
    """A graph conv (with a bias per filter) + activation: the release's encoder layer (with
    'leaky_relu'), the no-residual ablation and CoMA."""

    def __init__(self, cin, cout, K, L, activation: str = "elu"):
        super().__init__()
        self.conv, self.act = ChebConv(cin, cout, K, L), _activation(activation)

    def forward(self, x):
        return self.act(self.conv(x))


def pose_blend_features(rot, g):
    """(B, G·126) what the blend shapes are linear in: (R(θ) − I) times each entry of ``g`` (B, G),
    the clothing one-hot (and the code), laid out ``g``-major — zero at the rest pose."""
    eye = torch.eye(3, dtype=rot.dtype, device=rot.device).reshape(9).repeat(POSE_DIM // 9)
    return ((rot - eye)[:, None, :] * g[:, :, None]).reshape(len(rot), -1)


def joint_supports(body) -> np.ndarray:
    """(14, N) float in [0, 1]: where each clothing joint's rotation (``CLOTHING_JOINTS``) may
    correct the cloth — the sum of the skinning weights of the joint's own bone, its parent's and
    its children's, clipped to 1 (how STAR initialises its learned activations; kept fixed here, so
    the locality holds by construction). A shoulder reaches the collar, upper arm and forearm, a
    knee the thigh, shin and foot; no arm joint reaches a leg."""
    weights = np.asarray(getattr(body, "weights", None) if body is not None else None, dtype=np.float64)
    parents = tuple(getattr(body, "parents", ()))
    if weights.ndim != 2 or weights.shape[1] != len(parents) or len(parents) <= max(CLOTHING_JOINTS):
        raise ValueError("joint_supports needs an SMPL-format body with skinning weights (N, 24) and its "
                         f"kinematic tree (24 parents); got weights {weights.shape} and {len(parents)} parents")
    out = np.zeros((len(CLOTHING_JOINTS), len(weights)))
    for k, j in enumerate(CLOTHING_JOINTS):
        near = [j] + ([parents[j]] if parents[j] >= 0 else []) + [c for c, p in enumerate(parents) if p == j]
        out[k] = np.clip(weights[:, near].sum(1), 0.0, 1.0)
    return out


class LocalPoseCorrectives(nn.Module):
    """Per clothing joint j, a rank-r linear map from (R_j − I) ⊗ g (g: the clothing one-hot and the
    code) to every vertex's displacement, multiplied by the joint's support (:func:`joint_supports`):
    STAR's sparse pose correctives with the garment in their input. Zero at the rest pose (R = I)
    and exactly zero wherever no rotated joint reaches. ``forward(rot (B, 126), g (B, G))`` →
    (B, N, 3), in the decoder's standardised units."""

    def __init__(self, supports, n_inputs: int, rank: int):
        super().__init__()
        supports = torch.as_tensor(np.asarray(supports), dtype=torch.float32)
        n_joints, n = supports.shape
        if n_joints != len(CLOTHING_JOINTS) or rank < 1 or n_inputs < 1:
            raise ValueError(f"LocalPoseCorrectives needs supports ({len(CLOTHING_JOINTS)}, N), rank ≥ 1 and "
                             f"n_inputs ≥ 1; got {tuple(supports.shape)}, rank {rank}, n_inputs {n_inputs}")
        self.register_buffer("support", supports)
        self.inp = nn.Parameter(torch.randn(n_joints, 9 * n_inputs, rank) / np.sqrt(9 * n_inputs))
        self.out = nn.Parameter(torch.zeros(n_joints, rank, n * 3))  # starts as the paper's decoder

    def forward(self, rot, g):
        B, (J, n) = len(rot), self.support.shape
        f = pose_blend_features(rot, g).reshape(B, -1, J, 9).permute(0, 2, 3, 1)  # (B, J, 9, G)
        h = torch.einsum("bjf,jfr->bjr", f.reshape(B, J, -1), self.inp)
        y = torch.einsum("bjr,jrn->bjn", h, self.out).reshape(B, J, n, 3)
        return torch.einsum("bjnc,jn->bnc", y, self.support)


class CAPE(nn.Module):
    """The conditional Mesh-VAE generator (encoder + decoder + condition networks).

    ``CAPE(config, sampling=None)``: ``sampling`` is the body template's
    :class:`~cape_lite.mesh.mesh_sampling.MeshSampling` (built and cached from the config's body when None).
    """

    def __init__(self, config: ModelConfig, sampling: MeshSampling | None = None):
        super().__init__()
        self.config = c = config
        if sampling is None:
            body = load_body_cached(c.body)
            sampling = mesh_sampling(body.v_template, body.faces, c.sampling_factors)
        if len(sampling.down) < len(c.pool_after):
            raise ValueError(f"the config down-samples {len(c.pool_after)} times but the sampling has {len(sampling.down)} levels")
        # kept so that a checkpoint stores the coarse meshes (MeshSampling.to_arrays) and loads
        # without re-running the decimation
        self.sampling = sampling
        self.num_vertices = sampling.sizes[0]
        Ls = sampling.laplacians()
        cond = c.nz_cond + c.nz_cond2 if c.conditional else 0
        self.cond = ConditionNets(c.nz_cond, c.nz_cond2) if c.conditional else None
        if not c.decoder_pose and not (c.conditional and c.pose_local):
            raise ValueError("decoder_pose=False needs local pose correctives (pose_local > 0) of a conditional "
                             "model: the pose must reach the cloth some way")
        enc_cond = cond
        cond = cond if c.decoder_pose else (c.nz_cond2 if c.conditional else 0)  # what the decoder reads
        n = len(c.filters)
        if any(not 0 <= i < n for i in c.pool_after):
            raise ValueError(f"pool_after {c.pool_after} must index the {n} layers")
        # encoder
        if c.condition_encoder and not c.conditional:
            raise ValueError("condition_encoder=True needs a conditional model (conditional=True)")
        level, cin = 0, 3 + (enc_cond if c.condition_encoder else 0)
        self.enc, self.enc_pool = nn.ModuleList(), nn.ModuleDict()
        for i, f in enumerate(c.filters):
            self.enc.append(ResBlock(cin, f, c.K, Ls[level], "full") if c.encoder_residual
                            else _Plain(cin, f, c.K, Ls[level], c.encoder_activation))
            cin = f
            if i in c.pool_after:
                self.enc_pool[str(i)] = Pool(sampling.down[level])
                level += 1
        self.coarse_level, self.n_coarse = level, sampling.sizes[level]
        self.reduce = ChebConv(cin, c.reduction, 1, Ls[level]) if c.reduction else None
        flat = self.n_coarse * (c.reduction or cin)
        self.to_mu = nn.Linear(flat, c.nz)
        self.to_logvar = nn.Linear(flat, c.nz) if c.variational else None
        # decoder: the mirror image; the condition features join z and every block's input. The
        # release's narrow input (`reduction` channels per coarse vertex, widened by a 1 × 1 layer)
        # has a tenth of the full-width layer's weights, but on the course data it under-fits
        # (notebook 04's exercise 1), so only `paper` uses it
        if c.reduction and c.narrow_decoder:
            self.from_z = nn.Sequential(nn.Linear(c.nz + cond, self.n_coarse * c.reduction), nn.LeakyReLU(0.2))
            self.expand = ChebConv(c.reduction, c.filters[-1], 1, Ls[level])
        else:
            self.from_z, self.expand = nn.Linear(c.nz + cond, self.n_coarse * c.filters[-1]), None
        self.dec, self.dec_unpool = nn.ModuleList(), nn.ModuleDict()
        cin = c.filters[-1]
        for i in reversed(range(n)):
            if i in c.pool_after:
                self.dec_unpool[str(i)] = Unpool(sampling.up[level - 1])
                level -= 1
            f = c.filters[i]
            self.dec.append(ResBlock(cin + cond, f, c.K, Ls[level], "bottleneck") if c.residual
                            else _Plain(cin + cond, f, c.K, Ls[level]))
            cin = f
        # the release appends the condition once more before its output convolution
        self.out = ChebConv(cin + (cond if c.condition_output else 0), 3, c.K, Ls[0], bias=False)
        with torch.no_grad():
            self.out.weight.mul_(OUTPUT_INIT_SCALE)
        self.out_bias = nn.Parameter(torch.zeros(self.num_vertices, 3))  # a per-vertex output bias
        # the coverage logit reads what the output conv reads, plus a per-vertex bias (where cloth
        # usually is: set_coverage_prior starts it at the training frames' rate)
        self.coverage_out = ChebConv(cin + (cond if c.condition_output else 0), 1, c.K, Ls[0]) if c.coverage else None
        self.coverage_bias = nn.Parameter(torch.zeros(self.num_vertices)) if c.coverage else None
        # a tiled global condition reaches every vertex through a graph conv as nearly the same
        # vector, so a pose effect local to the hem or an elbow must be carried by the coarse linear
        # layer alone; blend shapes give the pose a direct, per-vertex path (SMPL's pose correctives)
        if c.pose_blend:
            if not c.conditional:
                raise ValueError("pose_blend needs a conditional model (conditional=True)")
            self.blend_in = nn.Linear(POSE_DIM * (N_CLOTHING + (c.nz if c.pose_blend_code else 0)), c.pose_blend, bias=False)
            self.blend_out = nn.Linear(c.pose_blend, self.num_vertices * 3, bias=False)
            nn.init.zeros_(self.blend_out.weight)  # starts as the paper's decoder
        else:
            if c.pose_blend_code:
                raise ValueError("pose_blend_code needs pose blend shapes (pose_blend > 0)")
            self.blend_in = self.blend_out = None
        if c.pose_local:
            if not c.conditional:
                raise ValueError("pose_local needs a conditional model (conditional=True)")
            if c.pose_blend:
                raise ValueError("pose_local replaces the global pose blend shapes: set pose_blend=0")
            body = load_body_cached(c.body)
            if body.num_vertices != self.num_vertices:
                raise ValueError(f"the config's body {c.body!r} has {body.num_vertices} vertices, the sampling "
                                 f"{self.num_vertices}")
            self.local_pose = LocalPoseCorrectives(joint_supports(body), N_CLOTHING + c.nz, c.pose_local)
        else:
            self.local_pose = None
        self.register_buffer("_sizes", torch.tensor(sampling.sizes), persistent=False)
        # the networks see standardised displacements (as CoMA's data loader): raw D is a few mm,
        # so an encoder fed metres gives μ ~ 1e-3 next to ε ~ 1 and the decoder learns only the mean
        self.register_buffer("disp_mean", torch.zeros(self.num_vertices, 3))
        if c.normalization not in ("global", "per_vertex"):
            raise ValueError(f"normalization must be 'global' or 'per_vertex', got {c.normalization!r}")
        self.register_buffer("disp_scale", torch.ones(()) if c.normalization == "global" else torch.ones(self.num_vertices, 3))

    def normalize(self, disp):
        """(disp − per-vertex mean) / scale: the units the networks and the training losses use."""
        return (disp - self.disp_mean) / self.disp_scale

    @torch.no_grad()
    def set_normalization(self, disp) -> None:
        """Standardise with the training displacements (M, N, 3): the per-vertex mean and, with
        ``normalization='global'``, one scale (the std of D − mean over every vertex and
        coordinate); with ``'per_vertex'`` (the release's ``trainset_stats``) one std per vertex
        and coordinate, floored at a tenth of the global one so that bare skin, where D is
        nearly constant, is not blown up. Stored as buffers, so checkpoints carry them."""
        d = np.asarray(disp.detach().cpu() if isinstance(disp, torch.Tensor) else disp)
        if d.ndim != 3 or d.shape[1:] != (self.num_vertices, 3) or len(d) == 0:
            raise ValueError(f"set_normalization needs training displacements (M, {self.num_vertices}, 3), got {d.shape}")
        mean = np.zeros((self.num_vertices, 3))
        for i in range(0, len(d), 512):  # float64 sums in chunks: M·N·3 can be large
            mean += d[i:i + 512].astype(np.float64).sum(0)
        mean /= len(d)
        sq = np.zeros((self.num_vertices, 3))
        for i in range(0, len(d), 512):
            sq += ((d[i:i + 512].astype(np.float64) - mean) ** 2).sum(0)
        scale = max(np.sqrt(sq.sum() / d[..., 0].size / 3), 1e-6)
        self.disp_mean.copy_(torch.as_tensor(mean))
        if self.disp_scale.ndim == 0:
            self.disp_scale.fill_(scale)
        else:
            self.disp_scale.copy_(torch.as_tensor(np.maximum(np.sqrt(sq / len(d)), 0.1 * scale)))

    @torch.no_grad()
    def set_coverage_prior(self, covered) -> None:
        """Start the coverage output at the training frames' coverage rate per vertex (M, N): its
        per-vertex bias becomes the rate's logit (clipped to 2–98 %), so training learns what the
        code and label add to where cloth usually is."""
        if self.coverage_bias is None:
            raise ValueError("this model has no coverage output (ModelConfig.coverage=False)")
        c = np.asarray(covered.detach().cpu() if isinstance(covered, torch.Tensor) else covered, dtype=np.float64)
        if c.ndim != 2 or c.shape[1] != self.num_vertices or len(c) == 0:
            raise ValueError(f"set_coverage_prior needs the training frames' covered masks (M, {self.num_vertices}), got {c.shape}")
        rate = np.clip(c.mean(0), 0.02, 0.98)
        self.coverage_bias.copy_(torch.as_tensor(np.log(rate / (1 - rate))))

    @property
    def scale_m(self) -> float:
        """The standardisation's scale in metres (the mean over vertices for 'per_vertex'): how
        many metres one unit of the training losses is."""
        return float(self.disp_scale.mean())

    def condition(self, rot, clo):
        """(B, nz_cond + nz_cond2) condition features, or None for an unconditional model."""
        return self.cond(rot, clo) if self.cond is not None else None

    def encode(self, disp, rot=None, clo=None):
        """disp (B, N, 3) → (μ, log σ²), each (B, nz) (log σ² None when not variational). The
        conditions are needed only by an encoder with ``condition_encoder=True``."""
        _check_inputs(disp, None, None, self.num_vertices, False)
        x = self.normalize(disp)
        if self.config.condition_encoder:
            if rot is None or clo is None:
                raise ValueError("this model's encoder is conditioned (condition_encoder=True): pass rot (B, 126) and clo (B, 4)")
            _check_inputs(disp, rot, clo, self.num_vertices, True)
            x = torch.cat([x, _tile(self.condition(rot, clo), x.shape[1])], -1)
        for i, block in enumerate(self.enc):
            x = block(x)
            if str(i) in self.enc_pool:
                x = self.enc_pool[str(i)](x)
        if self.reduce is not None:
            x = self.reduce(x)
        x = x.reshape(len(x), -1)
        return self.to_mu(x), (self.to_logvar(x) if self.to_logvar is not None else None)

    def decode(self, z, rot=None, clo=None, *, coverage_logits: bool = False):
        """z (B, nz) [+ conditions] → displacements (B, N, 3); with ``coverage_logits`` (a model
        with ``coverage``) also the coverage logits (B, N) whose sigmoid multiplied them."""
        c = self.config
        if not isinstance(z, torch.Tensor) or z.ndim != 2 or z.shape[1] != c.nz:
            raise ValueError(f"z must be a (B, {c.nz}) tensor, got {tuple(z.shape) if hasattr(z, 'shape') else type(z).__name__}")
        if not z.is_floating_point():
            raise TypeError(f"z must be floating point, got {z.dtype}")
        if coverage_logits and self.coverage_out is None:
            raise ValueError("this model has no coverage output (ModelConfig.coverage=False)")
        _check_inputs(None, rot, clo, self.num_vertices, c.conditional, batch=len(z))
        if c.conditional and not c.decoder_pose:
            h = self.cond.clothing(clo)  # the label alone: the pose comes in through the local correctives
        else:
            h = self.condition(rot, clo)
        x = self.from_z(torch.cat([z, h], -1) if h is not None else z).reshape(len(z), self.n_coarse, -1)
        if self.expand is not None:
            x = self.expand(x)
        n = len(c.filters)
        for k, block in enumerate(self.dec):
            i = n - 1 - k
            if str(i) in self.dec_unpool:
                x = self.dec_unpool[str(i)](x)
            x = block(torch.cat([x, _tile(h, x.shape[1])], -1) if h is not None else x)
        if h is not None and c.condition_output:
            x = torch.cat([x, _tile(h, x.shape[1])], -1)
        y = self.out(x) + self.out_bias
        if self.blend_out is not None:
            y = y + self.pose_blend(rot, clo, z)
        if self.local_pose is not None:
            y = y + self.local_pose(rot, torch.cat([clo, z.to(clo.dtype)], -1))
        y = y * self.disp_scale + self.disp_mean
        if self.coverage_out is None:
            return y
        logit = self.coverage_out(x)[..., 0] + self.coverage_bias
        y = torch.sigmoid(logit)[..., None] * y  # in metres: no cloth, no displacement
        return (y, logit) if coverage_logits else y

    @torch.no_grad()
    def coverage(self, z, rot, clo):
        """(B, N) the probability that a garment covers each vertex, for a model with ``coverage``."""
        return torch.sigmoid(self.decode(z, rot, clo, coverage_logits=True)[1])

    def pose_blend(self, rot, clo, z=None):
        """(B, N, 3) the blend shapes' displacement (standardised units) for the poses ``rot``: zero
        at the rest pose (R = I), linear in R(θ) − I, one map per clothing type (``clo``); with
        ``pose_blend_code`` also linear in R(θ) − I times each of the code's ``z`` (B, nz)."""
        g = clo
        if self.config.pose_blend_code:
            if z is None:
                raise ValueError("this model's blend shapes read the code (pose_blend_code=True): pass z (B, nz)")
            g = torch.cat([clo, z.to(clo.dtype)], -1)
        return self.blend_out(self.blend_in(pose_blend_features(rot, g))).reshape(len(rot), self.num_vertices, 3)

    def forward(self, disp, rot=None, clo=None, sample: bool | None = None):
        """Auto-encode: returns (reconstruction (B, N, 3), μ, log σ²). z is drawn by the
        re-parameterisation z = μ + σ·ε in training mode (``sample=None``), z = μ in eval mode."""
        _check_inputs(disp, rot, clo, self.num_vertices, self.config.conditional)
        mu, logvar = self.encode(disp, rot, clo)
        sample = self.training if sample is None else sample
        z = mu + torch.exp(0.5 * logvar) * torch.randn_like(mu) if (sample and logvar is not None) else mu
        return self.decode(z, rot, clo), mu, logvar

    @torch.no_grad()
    def sample(self, rot=None, clo=None, z=None, generator: torch.Generator | None = None, n: int | None = None):
        """Decode z ~ N(0, I) (or the given z) under the conditions: (B, N, 3). B is the batch of
        rot (or of z; an unconditional model takes ``n`` samples when neither is given)."""
        if z is None:
            if rot is not None:
                _check_condition(rot, "rot", POSE_DIM, "14 rotation matrices, poses.pose_condition")
                B, dtype, dev = len(rot), rot.dtype, rot.device
            elif n is not None:
                B, dtype, dev = int(n), self.out_bias.dtype, self.out_bias.device
            else:
                raise ValueError("sample needs rot (B, 126) and clo (B, 4) for a conditional model, "
                                 "or the number of samples n (or z) for an unconditional one")
            z = torch.randn(B, self.config.nz, generator=generator, dtype=dtype).to(dev)
        return self.decode(z, rot, clo)


class PatchDiscriminator(nn.Module):
    """The patchwise mesh discriminator: graph conv + down-sampling blocks on [displacements,
    condition features], then a graph conv to one real/fake logit per vertex of the coarse mesh
    (each logit judges the patch of the body its receptive field covers). Returns (B, N_coarse)
    logits."""

    def __init__(self, config: ModelConfig, sampling: MeshSampling | None = None,
                 condition_nets: "ConditionNets | None" = None):
        super().__init__()
        c = config
        if sampling is None:
            body = load_body_cached(c.body)
            sampling = mesh_sampling(body.v_template, body.faces, c.sampling_factors)
        if c.conditional and c.disc_shared_condition and condition_nets is None:
            raise ValueError("this configuration shares the generator's condition networks with the discriminator "
                             "(disc_shared_condition=True): pass condition_nets=generator.cond")
        n_blocks = len(c.disc_filters)
        if len(sampling.down) < n_blocks:
            raise ValueError(f"the discriminator down-samples {n_blocks} times but the sampling has {len(sampling.down)} levels")
        Ls = sampling.laplacians()
        self.num_vertices = sampling.sizes[0]
        # shared: the generator's condition networks embed rot and clo, held here by reference and
        # not registered, so that they are neither in D's parameters (only the generator's optimiser
        # trains them, as the release's `optim_condnet`) nor in D's state dict
        self.cond = None
        if c.conditional and c.disc_shared_condition:
            object.__setattr__(self, "_shared_cond", condition_nets)
        elif c.conditional:
            self.cond = ConditionNets(c.nz_cond, c.nz_cond2)
        cond = c.nz_cond + c.nz_cond2 if c.conditional else 0
        cin, K = 3 + cond, c.disc_K or c.K
        self.convs, self.pools = nn.ModuleList(), nn.ModuleList()
        for l, f in enumerate(c.disc_filters):
            self.convs.append(ChebConv(cin, f, K, Ls[l]))
            self.pools.append(Pool(sampling.down[l]))
            cin = f
        self.act = nn.LeakyReLU(0.2)
        self.logit = ChebConv(cin, 1, c.K, Ls[n_blocks])  # the release's prediction map: the generator's K, not Kd
        self.n_patches = sampling.sizes[n_blocks]

    def forward(self, disp, rot=None, clo=None):
        """disp (B, N, 3) [+ rot (B, 126), clo (B, 4)] → (B, n_patches) logits."""
        cond = self.cond if self.cond is not None else getattr(self, "_shared_cond", None)
        _check_inputs(disp, rot, clo, self.num_vertices, cond is not None)
        h = cond(rot, clo) if cond is not None else None
        x = disp
        if h is not None:
            x = torch.cat([x, _tile(h, x.shape[1])], -1)
        for conv, pool in zip(self.convs, self.pools):
            x = pool(self.act(conv(x)))
        return self.logit(x)[..., 0]
