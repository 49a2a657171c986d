"""Dressing a body with the trained generator: sample z ~ N(0, I), decode displacements under a
pose and a clothing type, and pose the clothed body with the body model (CAPE Eq. 3–4).
Taught in ``notebooks/05_training_and_evaluation.ipynb`` (and used by chapter 06).

The two uses of the paper: fix the pose and the type and draw several z → different outfits;
fix z and the type and change the pose → the same outfit moving.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..body.smpl import BodyModel, load_body_cached
from ..data.clothing import CLOTHING_TYPES, clothing_one_hot, clothing_rows
from ..config import data_path, cache_dir
from ..nn.model import clothed_region_mask
from ..body.poses import check_poses, pose_condition, MOTIONS, motion_sequence, named_pose
from ..train.checkpoint import load_checkpoint, same_training_data
from .._io import atomic_write_bytes
from ..viz import render_frames, clothing_rgb, render_grid, render_meshes
from ..data.datasets import DatasetError, load
from ..data.synthcape import SynthSpec, make_synthcape, synthcape_path

__all__ = ["PRETRAINED_PATH", "load_pretrained", "dress", "Dressed", "clothing_one_hot", "dress_grid", "encode",
           "lerp", "slerp", "interpolate", "switch_type", "retarget", "animate", "write_obj", "unseen_betas",
           "fig5_samples", "fig6_pose_dependence", "posterior_codes", "posterior_axes", "factor_r2", "check_z",
           "UNSEEN_BETA_SEED", "find_training_data", "training_data", "pretrained_digest", "DEFAULT_SAMPLER", "resolve_sampler"]

PRETRAINED_PATH = data_path("checkpoints", "cape-course.pt")
DECODE_CHUNK = 4  # meshes per decoder call in dress(): the fastest per mesh on a 2-core CPU (bench_sample.py)
_PRETRAINED = {}
#: the sampler the course recommends, decided once by the generator measures
#: (:func:`cape_lite.sample.measures.decide_sampler`; ``OMP_NUM_THREADS=1 python scripts/generator_measures.py
#: --seed 3817`` prints the decision and whether this constant still matches it): ``dress()`` draws its
#: codes so when no sampler is named (the 'gmm' sampler needs the model's latent density: a model
#: without one falls back to the prior N(0, temperature² I)). Measured 2026-12 on the shipped
#: generator, that script's error (mean of painted %, holes %, 100 − type switch %): the mixture
#: 14.6 % at T = 1 and 14.7 % at T = 0.5 (its components are tight: the temperature barely moves
#: the codes), the prior 29.9 % at T = 1 and 21.3 % at T = 0.5 (there diversity falls to 0.61).
DEFAULT_SAMPLER = {"sampler": "gmm", "temperature": 1.0}


def pretrained_digest(path=None) -> str:
    """The first 10 hex digits of the SHA-256 of a generator file (default the shipped one), or
    'none' when there is no such file: the one name of a generator that the notebooks' stamp,
    Table 3's file and chapter 08 compare."""
    import hashlib
    p = Path(path) if path is not None else PRETRAINED_PATH
    return hashlib.sha256(p.read_bytes()).hexdigest()[:10] if p.exists() else "none"


def load_pretrained(path=None, map_location="cpu"):
    """The shipped CAPE generator (the ``course`` configuration trained on the ``course``
    SynthCAPE, on ``openbody-2k``; the CAPE row of the shipped Table 2), in eval mode. Returns
    (model, info); ``info`` holds the configs, the training history and the dataset hash. Cached
    per path."""
    path = Path(path) if path is not None else PRETRAINED_PATH
    if not path.exists():
        raise FileNotFoundError(f"no pretrained model at {path}: train one with `python -m cape_lite train --profile course` "
                                "or pass the path of your checkpoint")
    key = (str(path.resolve()), path.stat().st_mtime_ns, str(map_location))
    if key not in _PRETRAINED:
        _PRETRAINED.clear()
        _PRETRAINED[key] = load_checkpoint(path, map_location=map_location)
    return _PRETRAINED[key]


@dataclass
class Dressed:
    """M dressed bodies: ``vertices`` (M, N, 3) the clothed posed meshes, ``body_vertices`` (M, N, 3)
    the minimally-clothed posed bodies, ``disp`` (M, N, 3) the canonical displacements, ``z``
    (M, nz), ``pose`` (M, 72), ``clothing`` (M,) names, ``faces`` (F, 3)."""

    vertices: torch.Tensor
    body_vertices: torch.Tensor
    disp: torch.Tensor
    z: torch.Tensor
    pose: torch.Tensor
    clothing: list
    faces: torch.Tensor


def _as_rows(x, width, what, shapes):
    t = torch.as_tensor(x, dtype=torch.float32) if not isinstance(x, torch.Tensor) else x.float()
    if t.ndim == 1 and t.shape[0] == width:
        t = t[None]
    elif what == "pose" and t.ndim == 3 and t.shape[1:] == (24, 3):
        t = t.reshape(len(t), 72)
    if t.ndim != 2 or t.shape[1] != width:
        raise ValueError(f"{what} must have shape {shapes}, got {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{what} contains NaN or inf")
    return t


def check_z(z, nz: int) -> torch.Tensor:
    """z (nz,) or (M, nz) as float32 rows; ValueError for another length or NaN/inf."""
    return _as_rows(z, nz, "z", f"({nz},) or (M, {nz})")


def dress(body: BodyModel, betas, pose, clothing_type, z=None, n: int = 1, model=None,
          generator: torch.Generator | None = None, temperature: float | None = None, check_limits: bool = True,
          sampler: str | None = None, density=None) -> Dressed:
    """Dress ``body`` with the generator (the shipped one when ``model`` is None).

    betas (10,) or (B, 10); pose (72,), (B, 72) or (B, 24, 3); clothing_type a name in
    ``CLOTHING_TYPES`` (or one per pose). With ``z=None``, ``n`` codes z ~ N(0, I) are drawn for every
    pose (M = B·n, pose-major); a given z (nz,) or (M, nz) is paired with the poses (one pose
    broadcasts to every z, one z to every pose). Head, hands and feet get no displacement (they are
    outside the clothed region the model was trained on). ``temperature`` scales the drawn codes,
    z ~ N(0, temperature² I): 1 is the paper's prior; below 1 the samples stay nearer the training
    garments and honour the clothing type more often (notebook 05 measures how often). A pose
    outside ``poses.JOINT_LIMITS`` raises ``PoseError`` (``check_limits=False`` accepts it, e.g. for
    real captured poses beyond the course's limits). ``sampler``: where drawn codes come from —
    ``'prior'``, N(0, temperature² I), the paper's; ``'gmm'``, the clothing type's Gaussian mixture
    fitted to the training codes after training (``density``, a
    :class:`~cape_lite.nn.latent.LatentDensity`; default the one the shipped checkpoint carries),
    whose samples look like the training garments more often (notebook 06). ``sampler=None`` and
    ``temperature=None`` (the defaults) take :data:`DEFAULT_SAMPLER`, the choice the generator
    measures made (:mod:`cape_lite.sample.measures`); when that is 'gmm' and the model has no latent
    density (neither ``density`` nor the shipped checkpoint's), the default falls back to 'prior'.
    Returns a :class:`Dressed`.
    """
    sampler, temperature = resolve_sampler(sampler, temperature, model, density)
    if model is None:
        model = load_pretrained()[0]
    if not isinstance(body, BodyModel):
        raise TypeError(f"body must be a cape_lite BodyModel (cape_lite.load_body(...)), got {type(body).__name__}")
    if body.num_vertices != model.num_vertices:
        raise ValueError(f"the model was trained on a body of {model.num_vertices} vertices ({model.config.body}) but this "
                         f"body ({body.name}) has {body.num_vertices}: load the model's body, "
                         f"cape_lite.load_body({model.config.body!r})")
    nz = model.config.nz
    pose = _as_rows(pose, 72, "pose", "(72,), (B, 72) or (B, 24, 3)")
    betas = _as_rows(betas, body.num_betas, "betas", f"({body.num_betas},) or (B, {body.num_betas})")
    if check_limits:
        check_poses(pose)  # PoseError (a ValueError) naming the frame, joint and limit
    B = len(pose)
    if z is None:
        if n < 1:
            raise ValueError(f"n (samples per pose) must be ≥ 1, got {n}")
        if sampler == "gmm":
            z = _mixture_codes(model, density, clothing_type, B, n, generator, temperature)
        else:
            z = float(temperature) * torch.randn(B * n, nz, generator=generator)
        pose = pose.repeat_interleave(n, 0)
    else:
        z = _as_rows(z, nz, "z", f"({nz},) or (M, {nz})")
        if len(z) != B:
            if B == 1:
                pose = pose.expand(len(z), -1)
            elif len(z) == 1:
                z = z.expand(B, -1)
            else:
                raise ValueError(f"{len(z)} codes z for {B} poses: give one of either, or as many of each")
    M = len(z)
    clo = clothing_one_hot(clothing_type)
    if len(clo) == B and M == B * n and M != B:       # one type per pose, n outfits of each
        clo = clo.repeat_interleave(n, 0)
    else:
        clo = clothing_rows(clothing_type, M, "meshes")
    if len(betas) == 1:
        betas = betas.expand(M, -1)
    elif len(betas) == B and M != B:
        betas = betas.repeat_interleave(M // B, 0)
    if len(betas) != M:
        raise ValueError(f"{len(betas)} shapes betas for {M} meshes: give one, or one per pose")
    p = next(model.parameters())
    with torch.no_grad():
        rot = pose_condition(pose.double()).to(p.dtype)
        # decoded in chunks: on a CPU the decoder's cost per mesh grows with the batch (its activations
        # leave the cache), while skinning gains from one big batch (benchmarks/bench_sample.py)
        zc, rc, cc = z.to(p), rot.to(p.device), clo.to(p)
        disp = torch.cat([model.decode(zc[i:i + DECODE_CHUNK], rc[i:i + DECODE_CHUNK], cc[i:i + DECODE_CHUNK])
                          for i in range(0, M, DECODE_CHUNK)]).to(body.dtype).to(body.device)
        # head, hands and feet are outside the losses, so the decoder's output there is unconstrained;
        # no CAPE outfit covers them
        disp = disp * torch.as_tensor(clothed_region_mask(body), device=disp.device)[:, None]
        out = body(betas.to(body.dtype), pose.to(body.dtype), displacements=disp)
        bare = body(betas.to(body.dtype), pose.to(body.dtype)).vertices
    names = [CLOTHING_TYPES[int(i)] for i in clo.argmax(1)]
    return Dressed(out.vertices, bare, disp, z, pose, names, body.faces)


# --------------------------------------------------------------------------------------
# chapter 06: batched dressing, encoding, interpolation, the paper's two figures
# (taught in notebooks/06_sampling_and_latent_space.ipynb)
# --------------------------------------------------------------------------------------

UNSEEN_BETA_SEED = 20_060  # β for Fig. 5 come from this seed, which no SynthCAPE spec uses


def resolve_sampler(sampler, temperature, model=None, density=None) -> tuple[str, float]:
    """The sampler and temperature a draw of codes uses: ``None`` takes :data:`DEFAULT_SAMPLER`'s
    (the choice the generator measures made); a default 'gmm' falls back to 'prior' when the model
    has no latent density (neither ``density`` nor the shipped checkpoint's). Checked: 'prior' or
    'gmm', and a finite temperature ≥ 0. Used by :func:`dress` and the user study's fakes."""
    if temperature is None:
        temperature = DEFAULT_SAMPLER["temperature"]
    if sampler is None:
        sampler = DEFAULT_SAMPLER["sampler"]
        if sampler == "gmm" and density is None and not _has_shipped_density(model):
            sampler = "prior"
    if sampler not in ("prior", "gmm"):
        raise ValueError(f"sampler must be 'prior' (N(0, I)) or 'gmm' (the latent mixture), got {sampler!r}")
    if not (isinstance(temperature, (int, float)) and temperature >= 0 and np.isfinite(temperature)):
        raise ValueError(f"temperature must be a finite number ≥ 0, got {temperature!r}")
    return sampler, float(temperature)


def _model(model):
    return load_pretrained()[0] if model is None else model


def _has_shipped_density(model) -> bool:
    """Whether ``model`` is the shipped generator (None: it is, loaded here) and its checkpoint carries a
    latent density. A model not loaded by :func:`load_pretrained` is never the shipped one."""
    if model is None:
        if not PRETRAINED_PATH.exists():
            return False
        load_pretrained()
    shipped = str(PRETRAINED_PATH.resolve()) if PRETRAINED_PATH.exists() else None
    return any(key[0] == shipped and (model is None or m is model) and info.get("latent_density") is not None
               for key, (m, info) in _PRETRAINED.items())


def _mixture_codes(model, density, clothing_type, B: int, n: int, generator, temperature: float) -> torch.Tensor:
    """(B·n, nz) codes from the mixture of each pose's clothing type (pose-major), the draws seeded
    from ``generator`` (a fresh seed when None), so that a seeded call repeats."""
    if density is None:
        shipped, info = load_pretrained()
        if model is not shipped:
            raise ValueError("sampler='gmm' needs the model's latent density: pass density= (a LatentDensity, "
                             "cape_lite.nn.latent.fit_latent_density, or info['latent_density'] of its checkpoint)")
        density = info.get("latent_density")
        if density is None:
            raise ValueError("the shipped checkpoint carries no latent density: sample with sampler='prior'")
    if density.dim != model.config.nz:
        raise ValueError(f"the latent density has dimension {density.dim}, the model's codes {model.config.nz}")
    types = [clothing_type] * B if isinstance(clothing_type, (str, int, np.integer)) else list(clothing_type)
    if len(types) != B:
        raise ValueError(f"{len(types)} clothing types for {B} poses: give one, or one per pose")
    seed = int(torch.randint(0, 2**62, (1,), generator=generator))
    rng = np.random.default_rng(seed)
    return torch.cat([density.sample(n, t, seed=rng, temperature=temperature) for t in types])


def dress_grid(body: BodyModel, betas, poses, z, clothing_types, model=None) -> Dressed:
    """Every combination of S shapes × P poses × T clothing types × K codes in one batched decode
    and one batched skinning: betas (S, 10), poses (P, 72), clothing_types a name or a list of T,
    z (K, nz). Returns a :class:`Dressed` of M = S·P·T·K meshes in that order (shape-major, the
    code fastest): mesh ``((s·P + p)·T + t)·K + k``; reshape with ``.vertices.view(S, P, T, K, N, 3)``."""
    model = _model(model)
    nz = model.config.nz
    betas = _as_rows(betas, body.num_betas, "betas", f"({body.num_betas},) or (S, {body.num_betas})")
    poses = _as_rows(poses, 72, "pose", "(72,), (P, 72) or (P, 24, 3)")
    z = check_z(z, nz)
    types = [clothing_types] if isinstance(clothing_types, (str, int)) else list(clothing_types)
    clothing_one_hot(types)  # ClothingTypeError for an unknown name, before any work
    S, P, T, K = len(betas), len(poses), len(types), len(z)
    b = betas.repeat_interleave(P * T * K, 0)
    p = poses.repeat_interleave(T * K, 0).repeat(S, 1)
    t = [types[i] for i in np.repeat(np.arange(T), K)] * (S * P)
    zz = z.repeat(S * P * T, 1)
    return dress(body, b, p, t, z=zz, model=model)


def encode(model, disp, pose, clothing) -> tuple[torch.Tensor, torch.Tensor]:
    """The encoder's posterior of real (or simulated) frames: disp (M, N, 3) canonical
    displacements, pose (M, 72) (only used by an encoder with ``condition_encoder=True``), clothing
    a name, a list of M names or (M, 4) one-hot. Returns (μ (M, nz), σ (M, nz)); put μ into
    :func:`dress` (or the explorer) to re-dress the frame under another pose, type or body."""
    model = _model(model)
    d = torch.as_tensor(disp, dtype=torch.float32) if not isinstance(disp, torch.Tensor) else disp.float()
    if d.ndim == 2:
        d = d[None]
    if d.ndim != 3 or d.shape[1:] != (model.num_vertices, 3):
        raise ValueError(f"disp must have shape (M, {model.num_vertices}, 3) for this model "
                         f"({model.config.body}), got {tuple(d.shape)}")
    if not torch.isfinite(d).all():
        raise ValueError("disp contains NaN or inf")
    pose = _as_rows(pose, 72, "pose", "(72,), (M, 72) or (M, 24, 3)")
    if len(pose) == 1:
        pose = pose.expand(len(d), -1)
    if isinstance(clothing, torch.Tensor) and clothing.ndim == 2:
        clo = clothing.float()
    elif isinstance(clothing, np.ndarray) and clothing.ndim == 2:
        clo = torch.as_tensor(clothing, dtype=torch.float32)
    else:
        clo = clothing_one_hot(clothing)
    if len(clo) == 1:
        clo = clo.expand(len(d), -1)
    if len(pose) != len(d) or len(clo) != len(d):
        raise ValueError(f"{len(d)} frames, {len(pose)} poses and {len(clo)} clothing labels: give one or M of each")
    p = next(model.parameters())
    with torch.no_grad():
        mu, logvar = model.encode(d.to(p), pose_condition(pose.double()).to(p), clo.to(p))
    sigma = torch.exp(0.5 * logvar) if logvar is not None else torch.zeros_like(mu)
    return mu.cpu(), sigma.cpu()


def _interp_t(t):
    t = torch.as_tensor(t, dtype=torch.float32)
    if t.ndim == 0:
        t = t[None]
    if t.ndim != 1 or not torch.isfinite(t).all():
        raise ValueError(f"t must be a finite number or a 1-D sequence of them, got {t}")
    return t


def lerp(z0, z1, t) -> torch.Tensor:
    """Linear interpolation (1 − t)·z0 + t·z1 for each t: z0, z1 (nz,) → (len(t), nz)."""
    z0 = check_z(z0, len(torch.as_tensor(z0).reshape(-1)))
    z1 = check_z(z1, z0.shape[1])
    t = _interp_t(t)[:, None]
    return (1 - t) * z0 + t * z1


def slerp(z0, z1, t) -> torch.Tensor:
    """Spherical interpolation along the great circle from z0 to z1, the norm interpolated
    linearly (under N(0, I) codes live near the sphere of radius √nz, where a straight line sags
    inwards towards the low-norm mean outfit). z0, z1 (nz,) → (len(t), nz); falls back to
    :func:`lerp` for (anti-)parallel codes."""
    z0 = check_z(z0, len(torch.as_tensor(z0).reshape(-1)))
    z1 = check_z(z1, z0.shape[1])
    t = _interp_t(t)[:, None].double()
    a, b = z0[0].double(), z1[0].double()
    na, nb = a.norm(), b.norm()
    if na < 1e-8 or nb < 1e-8:
        return lerp(z0, z1, t[:, 0].float())
    cos = torch.clamp(a @ b / (na * nb), -1.0, 1.0)
    omega = torch.arccos(cos)
    if omega < 1e-6 or torch.pi - omega < 1e-6:
        return lerp(z0, z1, t[:, 0].float())
    ua, ub = a / na, b / nb
    direction = (torch.sin((1 - t) * omega) * ua + torch.sin(t * omega) * ub) / torch.sin(omega)
    return (direction * ((1 - t) * na + t * nb)).float()


def interpolate(z0, z1, n: int = 7, method: str = "slerp") -> torch.Tensor:
    """n codes from z0 to z1 (ends included): method 'lerp' or 'slerp'. (n, nz)."""
    if method not in ("lerp", "slerp"):
        raise ValueError(f"method must be 'lerp' or 'slerp', got {method!r}")
    if n < 2:
        raise ValueError(f"n must be ≥ 2 (the two ends), got {n}")
    return (lerp if method == "lerp" else slerp)(z0, z1, torch.linspace(0, 1, n))


def switch_type(body: BodyModel, betas, pose, z, types=CLOTHING_TYPES, model=None) -> Dressed:
    """One code z (nz,) decoded as each clothing type in ``types`` (one pose, one shape): what of an
    outfit the code carries and what the type label does."""
    return dress_grid(body, betas, pose, check_z(z, _model(model).config.nz)[:1], list(types), model=model)


def retarget(body: BodyModel, betas, pose, z, clothing_type, model=None) -> Dressed:
    """One outfit (z, type) on several body shapes betas (S, 10) under one pose: the displacement
    field is defined on the body's topology, so the same z dresses every shape."""
    return dress_grid(body, betas, pose, check_z(z, _model(model).config.nz)[:1], clothing_type, model=model)


def unseen_betas(n: int, scale: float = 1.0, seed: int = UNSEEN_BETA_SEED, num_betas: int = 10) -> torch.Tensor:
    """n body shapes β ~ N(0, scale² I) (first 3 components; the rest 0) drawn with a seed no
    training set uses: unseen bodies for Fig. 5."""
    g = torch.Generator().manual_seed(int(seed))
    b = torch.zeros(n, num_betas)
    b[:, :3] = scale * torch.randn(n, 3, generator=g)
    return b


def write_obj(path, vertices, faces) -> Path:
    """One mesh as a Wavefront OBJ (vertices (N, 3) in metres, triangles (F, 3)), written atomically."""
    v = np.asarray(vertices.detach().cpu() if isinstance(vertices, torch.Tensor) else vertices, dtype=np.float64)
    f = np.asarray(faces.detach().cpu() if isinstance(faces, torch.Tensor) else faces, dtype=np.int64) + 1
    lines = ["# cape_lite dressed body"] + [f"v {a:.6f} {b:.6f} {c:.6f}" for a, b, c in v] + \
        [f"f {a} {b} {c}" for a, b, c in f]
    return atomic_write_bytes(Path(path), ("\n".join(lines) + "\n").encode())


def animate(body: BodyModel, motion: str, z, clothing_type, out_dir, n_frames: int = 24, betas=None, fps: float = 12.0,
            model=None, video: str | None = "gif", window_size=(360, 480), obj: bool = True) -> dict:
    """One outfit (z, type) through a motion of ``cape_lite.body.poses.MOTIONS`` with z fixed: writes an
    OBJ per frame (``frame_000.obj`` …, when ``obj``) and a video ``animation.gif`` or
    ``animation.mp4`` (imageio; ``video=None`` for none) of the clothed body, camera fixed.
    Returns {'objs': [paths], 'video': path | None, 'dressed': Dressed}."""
    if motion not in MOTIONS:
        raise KeyError(f"unknown motion {motion!r}: expected one of {sorted(MOTIONS)}")
    if video not in (None, "gif", "mp4"):
        raise ValueError(f"video must be 'gif', 'mp4' or None, got {video!r}")
    model = _model(model)
    poses = torch.as_tensor(motion_sequence(motion, n_frames, fps=fps), dtype=torch.float32)
    betas = torch.zeros(body.num_betas) if betas is None else betas
    d = dress(body, betas, poses, clothing_type, z=check_z(z, model.config.nz)[:1], model=model)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    objs = [write_obj(out / f"frame_{i:03d}.obj", d.vertices[i], d.faces) for i in range(n_frames)] if obj else []
    vid = None
    if video is not None:
        import imageio.v2 as imageio
        frames = render_frames(d.vertices, d.faces, rgb=[_cloth_rgb(body, x) for x in d.disp], window_size=window_size)
        vid = out / f"animation.{video}"
        tmp = vid.with_name(f".{vid.stem}.tmp.{video}")
        if video == "gif":
            imageio.mimsave(tmp, frames, format="GIF", duration=1000.0 / fps, loop=0)
        else:
            imageio.mimsave(tmp, frames, format="FFMPEG", fps=fps, codec="libx264", macro_block_size=8,
                            pixelformat="yuv420p")
        tmp.replace(vid)
    return {"objs": objs, "video": vid, "dressed": d}


def _cloth_rgb(body, disp):
    return clothing_rgb(body.part_labels, disp)


def fig5_samples(body: BodyModel, n_shapes: int = 3, n_z: int = 3, types=CLOTHING_TYPES, pose="a-pose", model=None,
                 seed: int = 0, temperature: float = 1.0, beta_scale: float = 1.0, window_size=None, path=None,
                 sampler: str = "prior", density=None):
    """CAPE's Fig. 5: ``n_shapes`` unseen body shapes (:func:`unseen_betas`) × ``n_z`` codes per
    clothing type, one row per type, all in one scene (one scale, one floor per row). ``pose``: a
    named pose or one (72,) pose for every shape, or ``n_shapes`` poses (S, 72), one per shape (the
    paper's figure: each subject in a pose of its own, from motions not used in training). Returns
    (Picture, Dressed) with the meshes in shape, type, code order (``.disp.view(S, T, K, N, 3)``).
    ``sampler='prior'``: the same ``n_z`` codes from N(0, temperature² I) for every type;
    ``'gmm'``: each type's codes from its mixture (``density``, as :func:`dress`)."""
    model = _model(model)
    if sampler not in ("prior", "gmm"):
        raise ValueError(f"sampler must be 'prior' (N(0, I)) or 'gmm' (the latent mixture), got {sampler!r}")
    g = torch.Generator().manual_seed(int(seed))
    betas = unseen_betas(n_shapes, beta_scale, num_betas=body.num_betas)
    p = _as_rows(named_pose(pose) if isinstance(pose, str) else pose, 72, "pose", "a name, (72,) or (n_shapes, 72)")
    S, T, K = n_shapes, len(types), n_z
    if len(p) not in (1, S):
        raise ValueError(f"pose must be one pose or one per shape ({S}, 72), got {len(p)} poses")
    p = p.expand(S, -1) if len(p) == 1 else p
    if sampler == "gmm":
        zs = _mixture_codes(model, density, list(types), T, K, g, temperature).view(T, K, -1)
    else:
        zs = (temperature * torch.randn(K, model.config.nz, generator=g)).expand(T, -1, -1)
    parts = [dress_grid(body, betas[s:s + 1], p[s:s + 1], zs[t], [ty], model=model)
             for s in range(S) for t, ty in enumerate(types)]
    cat = lambda f: torch.cat([getattr(q, f) for q in parts])  # noqa: E731
    d = Dressed(cat("vertices"), cat("body_vertices"), cat("disp"), cat("z"), cat("pose"),
                [c for q in parts for c in q.clothing], parts[0].faces)
    v = d.vertices.view(S, T, K, -1, 3)
    D = d.disp.view(S, T, K, -1, 3)
    rows = [[v[s, t, k] for s in range(S) for k in range(K)] for t in range(T)]
    rgb = [[_cloth_rgb(body, D[s, t, k]) for s in range(S) for k in range(K)] for t in range(T)]
    labels = [str(t) for t in types]
    W = window_size or (170 * S * K + 140, 300 * T)
    pic = render_grid(rows, d.faces, rgb=rgb, row_labels=labels, window_size=W, path=path)
    return pic, d


def fig6_pose_dependence(body: BodyModel, z, clothing_type="shortlong", poses=("a-pose", "arms-up"), betas=None,
                         model=None, clim_mm=None, window_size=(1200, 520), path=None):
    """CAPE's Fig. 6: the same code and type under two poses; the per-vertex difference of the two
    canonical displacement fields, |D(z, θ_a) − D(z, θ_b)| in mm, drawn on the canonical (shaped,
    zero-pose) body with a colour bar, beside the two posed outfits. Returns (Picture, diff_mm (N,),
    Dressed of the two poses)."""
    model = _model(model)
    P = torch.cat([named_pose(p) if isinstance(p, str) else torch.as_tensor(p, dtype=torch.float32).reshape(1, 72)
                   for p in poses])
    if len(P) != 2:
        raise ValueError(f"Fig. 6 compares two poses, got {len(P)}")
    betas = torch.zeros(body.num_betas) if betas is None else betas
    d = dress(body, betas, P, clothing_type, z=check_z(z, model.config.nz)[:1], model=model)
    diff = (d.disp[1] - d.disp[0]).norm(dim=-1) * 1000
    with torch.no_grad():
        cano = body(_as_rows(betas, body.num_betas, "betas", "(10,)")[:1], torch.zeros(1, 72),
                    displacements=d.disp[:1]).vertices[0]
    names = [p if isinstance(p, str) else f"pose {i}" for i, p in enumerate(poses)]
    hi = float(clim_mm) if clim_mm is not None else max(float(np.percentile(diff.numpy(), 99)), 1.0)
    pic = render_meshes([d.vertices[0], d.vertices[1], cano], d.faces,
                        titles=[f"{clothing_type}, {names[0]}", f"same z, {names[1]}", "ΔD on the canonical body (mm)"],
                        scalars=[None, None, diff.numpy()], rgb=[_cloth_rgb(body, d.disp[0]), _cloth_rgb(body, d.disp[1]), None],
                        clim=(0.0, hi), cmap="viridis", scalar_bar_title="ΔD (mm)", window_size=window_size, path=path)
    return pic, diff.numpy(), d


# --------------------------------------------------------------------------------------
# what z means: the posterior and the garment factors
# --------------------------------------------------------------------------------------

def posterior_codes(model, data, idx=None, batch: int = 256) -> np.ndarray:
    """The encoder's μ (M, nz) of the frames ``idx`` of a :class:`~cape_lite.data.datasets.ClothingData`."""
    model = _model(model)
    idx = np.arange(len(data.disp)) if idx is None else np.asarray(idx)
    out = []
    for i in range(0, len(idx), batch):
        j = idx[i:i + batch]
        mu, _ = encode(model, np.asarray(data.disp[j]), np.asarray(data.pose[j]), np.asarray(data.clo_label[j]))
        out.append(mu.numpy())
    return np.concatenate(out) if out else np.zeros((0, model.config.nz), np.float32)


def posterior_axes(mu) -> dict:
    """Principal axes of the training posterior μ (M, nz): {'mean' (nz,), 'axes' (nz, nz) rows =
    directions by decreasing variance, 'std' (nz,) the std along each, 'explained' (nz,) the
    variance fractions}. The explorer's sliders move along these axes in units of 'std'."""
    mu = np.asarray(mu, dtype=np.float64)
    if mu.ndim != 2 or len(mu) < 2:
        raise ValueError(f"posterior_axes needs codes (M ≥ 2, nz), got {mu.shape}")
    mean = mu.mean(0)
    _, s, vt = np.linalg.svd(mu - mean, full_matrices=False)
    var = s ** 2 / (len(mu) - 1)
    axes = np.zeros((mu.shape[1], mu.shape[1]))
    axes[:len(vt)] = vt
    std = np.zeros(mu.shape[1])
    std[:len(var)] = np.sqrt(var)
    for i in range(mu.shape[1]):  # a deterministic sign: the largest component positive
        if axes[i, np.argmax(np.abs(axes[i]))] < 0:
            axes[i] *= -1
    return {"mean": mean.astype(np.float32), "axes": axes.astype(np.float32), "std": std.astype(np.float32),
            "explained": (np.pad(var, (0, mu.shape[1] - len(var))) / max(var.sum(), 1e-12)).astype(np.float32)}


def factor_r2(codes_train, factors_train: dict, codes_test, factors_test: dict, seed: int = 0) -> dict:
    """How well each garment factor is predicted from codes: R² on the test frames of a linear
    (ridge, standardised codes) and a small non-linear regressor (k-nearest neighbours, k = 5, on
    standardised codes). Returns {factor: {'linear': r2, 'nonlinear': r2}}; a factor constant on
    the test set is left out."""
    from sklearn.linear_model import RidgeCV
    from sklearn.metrics import r2_score
    from sklearn.neighbors import KNeighborsRegressor
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    Xtr, Xte = np.asarray(codes_train, np.float64), np.asarray(codes_test, np.float64)
    out = {}
    for name in sorted(factors_train):
        ytr, yte = np.asarray(factors_train[name], np.float64), np.asarray(factors_test[name], np.float64)
        if np.ptp(yte) < 1e-12 or np.ptp(ytr) < 1e-12:
            continue
        lin = make_pipeline(StandardScaler(), RidgeCV(alphas=np.logspace(-3, 3, 13))).fit(Xtr, ytr)
        knn = make_pipeline(StandardScaler(), KNeighborsRegressor(n_neighbors=min(5, len(Xtr)), weights="distance"))
        knn.fit(Xtr, ytr)
        out[name] = {"linear": float(r2_score(yte, lin.predict(Xte))), "nonlinear": float(r2_score(yte, knn.predict(Xte)))}
    return out


def find_training_data(info: dict | None = None, profile=None):
    """The cached SynthCAPE a generator was trained on, or None: the file whose sha256 is the
    checkpoint's ``info['dataset_sha256']`` (the shipped model's by default) or, for a dataset
    regenerated on another machine (its file hash differs: the report and the last bits of the
    simulated floats), one with the same frames of the same generator version
    (:func:`~cape_lite.train.checkpoint.same_training_data`). Looks at the profile's cache entry
    first, then at the other cached SynthCAPE files. Returns (data, path) or (None, None)."""
    if info is None:
        info = load_pretrained()[1]
    body = load_body_cached(info["model_config"].body) if "model_config" in info else None
    first = synthcape_path(SynthSpec.from_profile(profile))
    others = sorted((cache_dir() / "synthcape").glob("synthcape-*.npz"), key=lambda p: -p.stat().st_mtime)
    for p in [first] + [p for p in others if p != first]:
        if not p.exists():
            continue
        try:
            d = load(p, body)
        except DatasetError:
            continue
        if same_training_data(info, d):
            return d, p
    return None, None


def training_data(info: dict | None = None, profile=None):
    """The SynthCAPE a generator was trained on (:func:`find_training_data`), so that its held-out
    split (``splits.split``) is really held out. When no cached file is that dataset it makes the
    profile's SynthCAPE; if that is not the generator's data either (the generator code changed
    since the model was trained, or the model was trained on another spec) it warns that the
    split is then not the training split."""
    import warnings
    if info is None:
        info = load_pretrained()[1]
    data, _ = find_training_data(info, profile)
    if data is not None:
        return data
    spec = SynthSpec.from_profile(profile)
    data = make_synthcape(spec)[1]
    if not same_training_data(info, data):
        warnings.warn(f"the dataset the generator was trained on (sha256 {str(info.get('dataset_sha256'))[:12]}…) is "
                      f"not in the cache and the {spec} SynthCAPE is not it: its test split may overlap the "
                      "generator's training data", stacklevel=2)
    return data
