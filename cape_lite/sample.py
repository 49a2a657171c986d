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

from .body import BodyModel
from .clothing import CLOTHING_TYPES, clothing_one_hot
from .config import data_path
from .model import clothed_region_mask
from .poses import pose_condition

__all__ = ["PRETRAINED_PATH", "load_pretrained", "dress", "Dressed", "clothing_one_hot"]

PRETRAINED_PATH = data_path("checkpoints", "cape-course.pt")
_PRETRAINED = {}


def load_pretrained(path=None, map_location="cpu"):
    """The shipped CAPE generator (the ``course`` configuration trained on the ``course``
    SynthCAPE, on ``openbody-2k``; the CAPE row of the shipped Table 2), in eval mode. Returns
    (model, info); ``info`` holds the configs, the training history and the dataset hash. Cached
    per path."""
    from .checkpoint import load_checkpoint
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


def dress(body: BodyModel, betas, pose, clothing_type, z=None, n: int = 1, model=None,
          generator: torch.Generator | None = None, temperature: float = 1.0) -> Dressed:
    """Dress ``body`` with the generator (the shipped one when ``model`` is None).

    betas (10,) or (B, 10); pose (72,), (B, 72) or (B, 24, 3); clothing_type a name in
    ``CLOTHING_TYPES`` (or one per pose). With ``z=None``, ``n`` codes z ~ N(0, I) are drawn for every
    pose (M = B·n, pose-major); a given z (nz,) or (M, nz) is paired with the poses (one pose
    broadcasts to every z, one z to every pose). Head, hands and feet get no displacement (they are
    outside the clothed region the model was trained on). ``temperature`` scales the drawn codes,
    z ~ N(0, temperature² I): 1 is the paper's prior; below 1 the samples stay nearer the training
    garments and honour the clothing type more often (notebook 05 measures how often). Returns a
    :class:`Dressed`.
    """
    if not (isinstance(temperature, (int, float)) and temperature >= 0 and np.isfinite(temperature)):
        raise ValueError(f"temperature must be a finite number ≥ 0, got {temperature!r}")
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
    B = len(pose)
    if z is None:
        if n < 1:
            raise ValueError(f"n (samples per pose) must be ≥ 1, got {n}")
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
    if len(clo) == 1:
        clo = clo.expand(M, -1)
    elif len(clo) == B and M == B * n and M != B:
        clo = clo.repeat_interleave(n, 0)
    if len(clo) != M:
        raise ValueError(f"{len(clo)} clothing types for {M} meshes: give one, or one per pose")
    if len(betas) == 1:
        betas = betas.expand(M, -1)
    elif len(betas) == B and M != B:
        betas = betas.repeat_interleave(M // B, 0)
    if len(betas) != M:
        raise ValueError(f"{len(betas)} shapes betas for {M} meshes: give one, or one per pose")
    p = next(model.parameters())
    with torch.no_grad():
        rot = pose_condition(pose.double()).to(p.dtype)
        disp = model.decode(z.to(p), rot.to(p.device), clo.to(p)).to(body.dtype).to(body.device)
        # head, hands and feet are outside the losses, so the decoder's output there is unconstrained;
        # no CAPE outfit covers them
        disp = disp * torch.as_tensor(clothed_region_mask(body), device=disp.device)[:, None]
        out = body(betas.to(body.dtype), pose.to(body.dtype), displacements=disp)
        bare = body(betas.to(body.dtype), pose.to(body.dtype)).vertices
    names = [CLOTHING_TYPES[int(i)] for i in clo.argmax(1)]
    return Dressed(out.vertices, bare, disp, z, pose, names, body.faces)
