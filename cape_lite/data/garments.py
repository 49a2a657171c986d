"""CAPE's four outfits as garments that share the body's topology: coverage masks cut from the
body's part labels with smooth, pose-independent boundaries, random garment factors (shape,
fabric and fold factors), and the garment's rest shape in the canonical pose (body + looseness
along the normal, tapered over the last centimetres before hems and cuffs so that the step from
cloth to skin does not zig-zag along the mesh, raised where the body is concave so that the cloth
spans the navel, the small of the back and the crotch instead of following them, plus a small
smooth per-garment noise). The fold factors drive :mod:`cape_lite.data.drape`'s fold layer.

Taught in ``notebooks/02_clothing_as_displacements.ipynb``.

Outfits are CAPE's clothing types (``cape_lite.data.clothing.CLOTHING_TYPES``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ..body.smpl import JOINT_NAMES, PART_NAMES, BodyModel
from .clothing import clothing_index
from ..mesh.geometry import vertex_normals

__all__ = ["GarmentError", "GarmentFactors", "Garment", "sample_factors", "make_garment"]

_P = PART_NAMES.index
_J = JOINT_NAMES.index


class GarmentError(ValueError):
    """Garment factors out of their range, or a body without part labels."""


#: name → (low, high) of every garment factor; lengths are fractions of the limb, heights and
#: looseness in metres, stiffness in [0, 1] per solver iteration.
FACTOR_RANGES = {
    "top_looseness": (0.008, 0.030),
    "bottom_looseness": (0.006, 0.022),
    "sleeve_length_short": (0.30, 0.50),
    "sleeve_length_long": (0.92, 1.0),
    "leg_length_short": (0.28, 0.45),
    "leg_length_long": (0.93, 1.0),
    "hem_drop": (0.06, 0.16),      # top hem below the waist line
    "waist_height": (0.06, 0.12),  # waist line above the pelvis joint
    "flare": (0.0, 0.8),           # extra looseness towards hem and cuffs (relative)
    "stretch_stiffness": (0.8, 1.0),
    "compression_stiffness": (0.6, 0.9),
    "bending_stiffness": (0.01, 0.08),
    # the fold layer (cape_lite.data.drape): how readily the fabric folds, the folds' wavelength (m;
    # ≥ 5.5 cm: the 2k model body, ~3.5 cm edges, keeps about half of a 5 cm fold and three
    # quarters of a 7 cm one, notebook 02), their
    # phase, their sharpness (0: sinusoidal, 1: sharp ridges), how much the fold lines wander
    # (in wavelengths) and the amplitude of a smooth per-garment rest-shape noise (m)
    "softness": (0.4, 1.6),
    "fold_wavelength": (0.055, 0.09),
    "fold_phase": (0.0, 1.0),
    "fold_sharpness": (0.0, 1.0),
    "fold_wander": (0.1, 0.6),
    "rest_noise": (0.0, 0.003),
}


@dataclass
class GarmentFactors:
    """The random factors of one garment (see ``FACTOR_RANGES``)."""

    outfit: str
    top_looseness: float
    bottom_looseness: float
    sleeve_length: float
    leg_length: float
    hem_drop: float
    waist_height: float
    flare: float
    stretch_stiffness: float
    compression_stiffness: float
    bending_stiffness: float
    softness: float = 1.0
    fold_wavelength: float = 0.08
    fold_phase: float = 0.0
    fold_sharpness: float = 0.5
    fold_wander: float = 0.3
    rest_noise: float = 0.0

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "outfit"}

    def validate(self):
        """Raise :class:`ClothingTypeError` for an unknown outfit, :class:`GarmentError` for a factor outside its range."""
        clothing_index(self.outfit)
        kinds = {"sleeve_length": "short" if self.outfit.startswith("short") else "long",
                 "leg_length": "short" if self.outfit.endswith("short") else "long"}
        for name, value in self.as_dict().items():
            key = f"{name}_{kinds[name]}" if name in kinds else name
            lo, hi = FACTOR_RANGES[key]
            if not np.isfinite(value) or not (lo - 1e-9 <= value <= hi + 1e-9):
                raise GarmentError(f"garment factor {name} = {value} is outside [{lo}, {hi}] for outfit {self.outfit!r}")
        return self


def sample_factors(outfit: str, rng: np.random.Generator) -> GarmentFactors:
    """Random garment factors for an outfit type, uniform within ``FACTOR_RANGES``."""
    clothing_index(outfit)
    u = lambda k: float(rng.uniform(*FACTOR_RANGES[k]))
    sleeve = "short" if outfit.startswith("short") else "long"
    legs = "short" if outfit.endswith("short") else "long"
    return GarmentFactors(
        outfit=outfit, top_looseness=u("top_looseness"), bottom_looseness=u("bottom_looseness"),
        sleeve_length=u(f"sleeve_length_{sleeve}"), leg_length=u(f"leg_length_{legs}"),
        hem_drop=u("hem_drop"), waist_height=u("waist_height"), flare=u("flare"),
        stretch_stiffness=u("stretch_stiffness"), compression_stiffness=u("compression_stiffness"),
        bending_stiffness=u("bending_stiffness"), softness=u("softness"), fold_wavelength=u("fold_wavelength"),
        fold_phase=u("fold_phase"), fold_sharpness=u("fold_sharpness"), fold_wander=u("fold_wander"),
        rest_noise=u("rest_noise"))


@dataclass
class Garment:
    """One garment on one body shape, per vertex of the body's topology (N vertices).

    top, bottom: (N,) soft coverage in [0, 1] of the top and the bottom garment (smooth ramps
    of about 1 cm at sleeve ends, hem, waist and leg ends); covered: (N,) bool, top or bottom
    ≥ 0.5; offset: (N,) rest offset along the canonical normal (m), where the top is the outer
    layer on the overlap; waistband: (N,) bool, vertices held to the body (the bottom's waist);
    rest: (N, 3) the garment in the canonical zero pose; factors: the garment's factors."""

    factors: GarmentFactors
    top: np.ndarray
    bottom: np.ndarray
    covered: np.ndarray
    offset: np.ndarray
    waistband: np.ndarray
    rest: np.ndarray
    hem: np.ndarray = field(default=None)  # (N,) bool: top-hem ring vertices (for the hem-rise measure)
    fold_warp: np.ndarray = field(default=None)  # (N,) phase field (radians) added to the folds' phase: the fold
                                                 # lines wander smoothly, differently for every garment


def _ramp(x, width):
    """Smooth 0 → 1 as x goes from −width to +width (C¹ smoothstep)."""
    t = np.clip((x + width) / (2 * width), 0, 1)
    return t * t * (3 - 2 * t)


def _segment_coordinate(x, a, b):
    """Position of points x (N, 3) along the segment a → b: 0 at a, 1 at b."""
    ab = b - a
    return ((x - a) @ ab) / (ab @ ab)


def make_garment(body: BodyModel, betas, factors: GarmentFactors, ramp_width: float = 0.01,
                 taper_width: float = 0.04, span_iterations: int = 40) -> Garment:
    """The garment for one body shape: masks from the part labels and the shape's joints in the
    canonical pose (so they never depend on the pose), and its rest shape.

    Sleeves end where the shoulder→wrist coordinate reaches ``sleeve_length``, legs where the
    hip→ankle coordinate reaches ``leg_length``; the waist line sits ``waist_height`` above the
    pelvis joint, the top's hem ``hem_drop`` below the waist line."""
    factors.validate()
    if body.part_labels is None:
        raise GarmentError("this body has no part labels: garments are cut from them (the open bodies ship them)")
    betas = torch.as_tensor(np.asarray(betas, dtype=np.float64)).reshape(1, -1).to(body.dtype)
    with torch.no_grad():
        V = body.shaped(torch.nn.functional.pad(betas, (0, body.num_betas - betas.shape[1])))
        J = body.rest_joints(torch.nn.functional.pad(betas, (0, body.num_betas - betas.shape[1])))
        n = vertex_normals(V, body.faces)[0].double().numpy()
    V, J = V[0].double().numpy(), J[0].double().numpy()
    parts = body.part_labels
    N = len(V)
    left = V[:, 0] > 0
    f = factors

    # arms: coordinate along shoulder → wrist, per side
    arm = np.isin(parts, [_P("upper_arm"), _P("forearm"), _P("hand")])
    a = np.full(N, -1.0)
    for side, sel in (("left", left), ("right", ~left)):
        m = arm & sel
        a[m] = _segment_coordinate(V[m], J[_J(f"{side}_shoulder")], J[_J(f"{side}_wrist")])
    # legs: coordinate along hip → ankle
    leg = np.isin(parts, [_P("thigh"), _P("shin"), _P("foot")])
    l = np.full(N, -1.0)
    for side, sel in (("left", left), ("right", ~left)):
        m = leg & sel
        l[m] = _segment_coordinate(V[m], J[_J(f"{side}_hip")], J[_J(f"{side}_ankle")])
    arm_len = np.linalg.norm(J[_J("left_wrist")] - J[_J("left_shoulder")])
    leg_len = np.linalg.norm(J[_J("left_ankle")] - J[_J("left_hip")])

    torso = parts == _P("torso")
    pelvis = parts == _P("pelvis")
    y_waist = J[_J("pelvis")][1] + f.waist_height
    y_hem = y_waist - f.hem_drop
    y = V[:, 1]

    # signed distance (m, along the body) into each garment from its boundary: positive inside
    sd_top = np.full(N, -1.0)
    sd_top[torso | pelvis] = y[torso | pelvis] - y_hem
    sd_top[arm] = (f.sleeve_length - a[arm]) * arm_len
    thigh_top = leg & (y > y_hem) & (l < 0.15)  # the top's hem may hang over the upper thighs
    sd_top[thigh_top] = y[thigh_top] - y_hem
    sd_bottom = np.full(N, -1.0)
    sd_bottom[torso | pelvis] = y_waist - y[torso | pelvis]
    sd_bottom[leg] = (f.leg_length - l[leg]) * leg_len
    top, bottom = _ramp(sd_top, ramp_width), _ramp(sd_bottom, ramp_width)
    # anti-aliasing: the offset tapers over the last few cm before a hem or cuff, so that the
    # step from cloth to skin does not zig-zag along the mesh's edges
    taper = lambda sd: 0.3 + 0.7 * _ramp(sd - taper_width / 2, taper_width / 2)

    # looseness: flare towards hem and cuffs, tight at the waistband and at the collar
    top_off = f.top_looseness * np.ones(N)
    chest_to_hem = np.clip((J[_J("spine3")][1] - y) / max(J[_J("spine3")][1] - y_hem, 1e-3), 0, 1)
    top_off *= 1 + f.flare * np.where(arm, np.clip(a, 0, 1) / max(f.sleeve_length, 1e-3), chest_to_hem)
    top_off[arm] *= 0.75
    neck_dist = np.linalg.norm(V - J[_J("neck")], axis=1)
    top_off *= _ramp(neck_dist - 0.09, 0.03)  # the collar hugs the neck
    bottom_off = f.bottom_looseness * np.ones(N)
    bottom_off *= 1 + f.flare * np.where(leg, np.clip(l, 0, 1) / max(f.leg_length, 1e-3), 0)
    bottom_off *= _ramp(y_waist - 0.03 - y, 0.02) * 0.85 + 0.15  # waistband sits close to the body
    top_off *= taper(sd_top)
    bottom_off *= taper(sd_bottom)
    covered = (top >= 0.5) | (bottom >= 0.5)
    rng = np.random.default_rng(int(f.fold_phase * 2 ** 31) + 7)
    top_off += f.rest_noise * _smooth_noise(V, rng, 0.25) * taper(sd_top)  # small per-garment rest-shape noise
    offset = np.where(top >= 0.5, np.maximum(top_off * top, bottom_off * bottom + 0.003 * (bottom >= 0.5)),
                      bottom_off * bottom)
    offset = np.where(covered, np.maximum(offset, 0.002), 0.0)
    # cloth spans concavities (navel, between the breasts, the small of the back, the crotch)
    # instead of following them: the offset grows where the garment's neighbours stand proud
    offset = _span(V, n, offset, covered, body.faces.cpu().numpy(), span_iterations)
    waistband = (bottom >= 0.5) & (np.abs(y - y_waist) < 0.025) & (torso | pelvis)
    hem = (top >= 0.5) & (np.abs(y - y_hem) < 0.02) & (torso | pelvis)
    rest = V + offset[:, None] * n
    warp = 2 * np.pi * f.fold_wander * _smooth_noise(V, rng, 0.4)
    return Garment(f, top, bottom, covered, offset, waistband, rest, hem, warp)


def _smooth_noise(V: np.ndarray, rng: np.random.Generator, scale: float, terms: int = 6) -> np.ndarray:
    """A smooth random field on the points V (N, 3) in about [−1, 1]: a sum of ``terms`` plane
    waves with random directions, wavelengths around ``scale`` (m) and phases."""
    d = rng.normal(size=(terms, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    k = 2 * np.pi / (scale * rng.uniform(0.7, 1.4, terms))
    ph = rng.uniform(0, 2 * np.pi, terms)
    return np.sin(V @ (d * k[:, None]).T + ph).sum(1) * np.sqrt(2 / terms)


def _span(V, n, offset, covered, faces, iterations: int) -> np.ndarray:
    """Offsets (N,) raised so that the garment bridges the body's concavities: each iteration
    moves every covered vertex's garment point to at least the height (along its own normal)
    of the mean of its neighbours' garment points, never lower than the given offset."""
    if iterations <= 0:
        return offset
    import scipy.sparse as sp
    N = len(V)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    W = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(N, N)).tocsr()
    W = ((W + W.T) > 0).astype(np.float64)
    W = sp.diags(1 / np.maximum(np.asarray(W.sum(1)).ravel(), 1)) @ W
    o = offset.copy()
    for _ in range(iterations):
        avg = W @ (V + o[:, None] * n)
        o = np.where(covered, np.maximum(offset, ((avg - V) * n).sum(1)), 0.0)
    return np.minimum(o, offset + 0.03)
