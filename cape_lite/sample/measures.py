"""What the paper's Fig. 1, 5 and 6 claim of a *generator*, measured against the drape: the clothing
type held in every pose, the pose acting only where it moves cloth, the label setting the garment,
samples as varied as outfits. Taught in ``notebooks/06_sampling_and_latent_space.ipynb`` (chapter 06).

Ground truth: fresh garments (never trained on), made by :func:`cape_lite.data.garments.make_garment`
with factors drawn on the caller's seed and draped **cold** (every frame from rest, a function of
garment, body and pose only) by :class:`cape_lite.data.drape.Draper` on the simulation body, carried
to the model's body as SynthCAPE is (:func:`fresh_targets`). Every measure returns a list of dict
rows (the course's table form) with the drape's number beside the model's:

1. :func:`type_control` — per clothing type the *always-bare* region (bare in ≥ 95 % of the type's
   fresh garments at the A-pose) and the *always-covered* region (covered in ≥ 95 %); per type × pose
   ``painted_pct`` (always-bare vertices with |D| > 2.5 mm, the demo's colouring threshold),
   ``holes_pct`` (always-covered vertices with |D| < 2.5 mm) and ``bare_mm`` (mean |D| on the
   always-bare region, which no threshold can game);
2. :func:`locality` — per ramp of :mod:`.pose_response`, fresh outfits encoded at the start (μ) and
   decoded at both ends: the model's mean |ΔD| where the drape's |ΔD| < 0.5 mm (``offregion_mm``)
   beside its change where the drape moves (``moving_mm``);
3. :func:`type_switch` — one code, four labels: codes from each type's sampler and from N(0, I), each
   decoded under every label; the share read as the label asked for by
   :class:`cape_lite.train.evaluate.ClothingTypeJudge` and by the transparent :func:`length_rule`;
4. :func:`diversity` — mean pairwise distance of the type-control samples of one (type, pose, shape)
   over the always-covered region, as a share of that of the same number of fresh outfits;
5. :func:`decide_sampler` — which sampler and temperature the measures favour; the library's choice
   is :data:`cape_lite.sample.generate.DEFAULT_SAMPLER`, which :func:`~cape_lite.sample.generate.dress`
   uses by default.

A *generator* here is anything with the call interface of :class:`ModelGenerator`: ``nz``,
``codes(clothing, n, seed)`` → (n, nz) (``clothing=None``: N(0, I)), ``decode(z, pose, clothing)`` →
(M, N, 3) canonical displacements in metres, ``encode(disp, pose, clothing)`` → (M, nz) — so that a
field with a known answer (:class:`PlaybackGenerator`, the drape's own frames) can stand in for it.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from ..body.poses import NAMED_POSES, motion_sequence
from ..body.smpl import parts_of, load_body_cached
from ..data.clothing import CLOTHING_TYPES, clothing_index
from ..data.drape import Draper
from ..data.garments import make_garment, sample_factors
from ..data.synthcape import transfer_weights
from ..nn.model import clothed_region_mask
from .generate import DEFAULT_SAMPLER, dress, encode
from .pose_response import RAMPS, _ramp_names

__all__ = ["POSE_SET", "UNSEEN_POSE", "MEASURE_POSES", "THRESHOLD_MM", "REGION_SHARE", "STILL_MM", "DIVERSITY_FLOOR",
           "SAMPLER_CANDIDATES", "ModelGenerator", "PlaybackGenerator", "fresh_targets", "type_regions",
           "draw_samples", "type_control", "locality", "length_rule", "type_switch", "diversity", "summarize",
           "decide_sampler", "measure_generator", "cached_targets", "cached_regions", "control_numbers",
           "control_per_sample", "locality_fields", "plot_type_control", "plot_locality", "plot_type_switch",
           "plot_diversity"]

#: the demo's colouring threshold: |D| above it reads as cloth (mm)
THRESHOLD_MM = 2.5
#: a vertex is always bare / always covered for a type when it is so in this share of its fresh garments
REGION_SHARE = 0.95
#: the drape leaves a vertex still along a ramp when its |ΔD| is below this (mm)
STILL_MM = 0.5
#: :func:`decide_sampler` considers only samplers whose diversity is at least this share of the outfits'
DIVERSITY_FLOOR = 0.5
#: the samplers :func:`decide_sampler` chooses among: (sampler, temperature) as ``dress()`` takes them
SAMPLER_CANDIDATES = (("gmm", 1.0), ("prior", 1.0), ("gmm", 0.5), ("prior", 0.5))


def _unseen_motion_pose() -> np.ndarray:
    """The frame of one cycle of the held-out 'punch' motion farthest from the A-pose (72,)."""
    seq = motion_sequence("punch", 60, fps=30.0)
    return seq[int(np.argmax(np.abs(seq - NAMED_POSES["a-pose"].reshape(1, 72)).sum(1)))].astype(np.float64)


def _pose_set() -> dict:
    out = {"a-pose": NAMED_POSES["a-pose"], "walk": NAMED_POSES["walk"], "squat": NAMED_POSES["squat"],
           "arms up": NAMED_POSES["arms-up"]}
    out = {k: np.asarray(v, np.float64).reshape(72) for k, v in out.items()}
    for name, end in RAMPS.items():       # the end pose of each ramp (the arms-up ramp ends in "arms up": once)
        if not any(np.allclose(end, p) for p in out.values()):
            out[f"{name} (end)"] = np.asarray(end, np.float64).reshape(72)
    return out


#: the fixed pose set, name → (72,): the A-pose, walk, squat, arms up and the end pose of each of
#: :data:`~cape_lite.sample.pose_response.RAMPS` (the arms-up ramp's end is "arms up" itself)
POSE_SET = _pose_set()
#: one pose of a motion held out of training (the unseen-pose split's 'punch'), for diversity
UNSEEN_POSE = {"punch (unseen motion)": _unseen_motion_pose()}
#: the poses :func:`fresh_targets` drapes by default
MEASURE_POSES = {**POSE_SET, **UNSEEN_POSE}


def _check_types(types) -> list:
    types = [types] if isinstance(types, str) else list(types)
    for t in types:
        if t not in CLOTHING_TYPES:
            raise ValueError(f"unknown clothing type {t!r}: expected one of {CLOTHING_TYPES}")
    return types


def _poses_array(poses) -> tuple[list, np.ndarray]:
    if isinstance(poses, dict):
        names, arr = list(poses), np.stack([np.asarray(v, np.float64).reshape(-1) for v in poses.values()]) if poses else None
    else:
        arr = np.asarray(poses, np.float64)
        names = [f"pose {i}" for i in range(len(arr))]
    if arr is None or arr.ndim != 2 or arr.shape[1] != 72 or not len(arr):
        raise ValueError(f"poses must be a dict name → (72,) axis-angle pose, or (P, 72); got shape "
                         f"{None if arr is None else arr.shape}")
    return names, arr


def _mm(d) -> np.ndarray:
    return 1000.0 * np.linalg.norm(np.asarray(d, np.float64), axis=-1)


def _pct(x) -> float:
    return 100.0 * float(np.mean(x)) if np.size(x) else float("nan")


# --------------------------------------------------------------------------------------
# the ground truth: fresh garments draped cold
# --------------------------------------------------------------------------------------

def fresh_targets(out_body, types=CLOTHING_TYPES, n_per_type: int = 48, poses=None, seed: int = 0, sim_body=None,
                  batch: int = 16, progress: bool = False) -> dict:
    """The drape's ground truth: ``n_per_type`` fresh garments of each type (factors drawn with
    ``seed``, average shape) made on ``sim_body`` (default the out body), draped cold at every pose
    (default :data:`MEASURE_POSES`), transferred to ``out_body``. Returns {'types': [S] (type-major),
    'pose_names': [P], 'pose': (P, 72), 'disp': (S, P, N, 3) float32 metres, 'covered': (S, P, N)
    bool, 'seed'}. ``batch`` garments per drape call (memory)."""
    types = _check_types(types)
    if not (isinstance(n_per_type, (int, np.integer)) and n_per_type >= 1):
        raise ValueError(f"n_per_type must be a positive integer, got {n_per_type!r}")
    names, P = _poses_array(MEASURE_POSES if poses is None else poses)
    sim = sim_body if sim_body is not None else out_body
    rng = np.random.default_rng(seed)
    kinds = [t for t in types for _ in range(n_per_type)]
    factors = [sample_factors(t, rng) for t in kinds]
    idx, w = transfer_weights(sim, out_body) if sim is not out_body else (None, None)
    to_out = (lambda a: np.einsum("nk,...nkc->...nc", w, a[..., idx, :])) if idx is not None else (lambda a: a)
    draper = Draper(sim)
    disp, cov = [], []
    chunks = range(0, len(kinds), batch)
    if progress:
        from tqdm.auto import tqdm
        chunks = tqdm(chunks, desc="fresh garments")
    for i in chunks:
        f = factors[i:i + batch]
        garments = [make_garment(sim, np.zeros(10), x) for x in f]
        r = draper.drape(garments, np.zeros((len(f), 10)), np.repeat(P[None], len(f), 0), progress=False,
                         warm_start=False)
        disp.append(to_out(r.disp.double().cpu().numpy()).astype(np.float32))
        cov.append(to_out(r.covered.cpu().numpy().astype(np.float64)[..., None])[..., 0] >= 0.5)
    return {"types": kinds, "pose_names": names, "pose": P, "disp": np.concatenate(disp), "covered": np.concatenate(cov),
            "seed": seed}


def _check_targets(targets):
    for k in ("types", "pose_names", "pose", "disp", "covered"):
        if k not in targets:
            raise ValueError(f"targets must come from fresh_targets (keys types, pose_names, pose, disp, covered); "
                             f"missing {k!r}")
    S, P = len(targets["types"]), len(targets["pose_names"])
    if targets["disp"].ndim != 4 or targets["disp"].shape[:2] != (S, P) or targets["disp"].shape[3] != 3:
        raise ValueError(f"targets['disp'] must have shape ({S}, {P}, N, 3), got {targets['disp'].shape}")


def _pose_index(targets, name) -> int:
    if name not in targets["pose_names"]:
        raise ValueError(f"no pose {name!r} in the targets: they hold {targets['pose_names']}")
    return targets["pose_names"].index(name)


def type_regions(targets, body, share: float = REGION_SHARE, pose: str = "a-pose", clothed_only: bool = True) -> dict:
    """Per clothing type of ``targets``: {'bare': (N,) bool, 'covered': (N,) bool} — the vertices
    bare / covered in ≥ ``share`` of the type's fresh garments at ``pose`` (default the A-pose; the
    first pose when the targets lack it). ``clothed_only`` (default): only the clothed region (head,
    hands and feet excluded — ``dress()`` zeroes them, so counting them would score a mask, not the
    model, and dilute painted % and bare mm by about half)."""
    _check_targets(targets)
    if not 0.5 < share <= 1:
        raise ValueError(f"share must be in (0.5, 1], got {share!r}")
    p = targets["pose_names"].index(pose) if pose in targets["pose_names"] else 0
    scored = clothed_region_mask(body) if clothed_only else np.ones(len(body.v_template), bool)
    if len(scored) != targets["disp"].shape[2]:
        raise ValueError(f"the body has {len(scored)} vertices, the targets {targets['disp'].shape[2]}")
    kinds = np.asarray(targets["types"])
    out = {}
    for t in dict.fromkeys(targets["types"]):
        c = targets["covered"][kinds == t, p].mean(0)
        out[t] = {"bare": (1 - c >= share) & scored, "covered": (c >= share) & scored}
    return out


# --------------------------------------------------------------------------------------
# generators: the model, and the drape played back (a field with a known answer)
# --------------------------------------------------------------------------------------

def _rows(x, width, what) -> np.ndarray:
    a = np.asarray(x.detach().cpu() if isinstance(x, torch.Tensor) else x, np.float64)
    if a.ndim != 2 or a.shape[1] != width:
        raise ValueError(f"{what} must have shape (M, {width}), got {a.shape}")
    return a


class ModelGenerator:
    """A trained generator behind the measures' call interface. ``sampler``/``temperature`` as
    :func:`~cape_lite.sample.generate.dress` takes them (default :data:`DEFAULT_SAMPLER`);
    ``density`` the latent mixture ('gmm'; default the shipped checkpoint's when ``model`` is the
    shipped one). ``codes(clothing, n, seed)`` → (n, nz) torch; ``decode(z (M, nz), pose (M, 72),
    clothing [M])`` → (M, N, 3) float64 metres (average shape; the decoder does not read β);
    ``encode(disp (M, N, 3), pose (M, 72), clothing)`` → μ (M, nz)."""

    def __init__(self, model, body=None, sampler: str | None = None, temperature: float | None = None, density=None):
        if sampler is None:
            sampler = DEFAULT_SAMPLER["sampler"]
        if temperature is None:
            temperature = DEFAULT_SAMPLER["temperature"]
        if sampler not in ("prior", "gmm"):
            raise ValueError(f"sampler must be 'prior' or 'gmm', got {sampler!r}")
        if not (isinstance(temperature, (int, float)) and temperature >= 0 and math.isfinite(temperature)):
            raise ValueError(f"temperature must be a finite number ≥ 0, got {temperature!r}")
        self.model, self.sampler, self.temperature = model, sampler, float(temperature)
        self.body = body if body is not None else load_body_cached(model.config.body)
        self.nz = model.config.nz
        if sampler == "gmm" and density is None:
            from .generate import load_pretrained
            shipped, info = load_pretrained()
            if model is not shipped or info.get("latent_density") is None:
                raise ValueError("sampler='gmm' needs the model's latent density: pass density=")
            density = info["latent_density"]
        self.density = density

    @property
    def name(self) -> str:
        return f"{self.sampler} T={self.temperature:g}"

    def codes(self, clothing, n: int, seed: int) -> torch.Tensor:
        if clothing is None:
            return torch.randn(n, self.nz, generator=torch.Generator().manual_seed(int(seed)))
        _check_types([clothing])
        if self.sampler == "gmm":
            return self.density.sample(n, clothing, seed=int(seed), temperature=self.temperature)
        return self.temperature * torch.randn(n, self.nz, generator=torch.Generator().manual_seed(int(seed)))

    def decode(self, z, pose, clothing) -> np.ndarray:
        z, pose = _rows(z, self.nz, "z"), _rows(pose, 72, "pose")
        if len(pose) != len(z) or len(clothing) != len(z):
            raise ValueError(f"{len(z)} codes, {len(pose)} poses and {len(clothing)} labels: give one of each per mesh")
        d = dress(self.body, torch.zeros(10), torch.as_tensor(pose, dtype=torch.float32), list(clothing),
                  z=torch.as_tensor(z, dtype=torch.float32), model=self.model, check_limits=False)
        return d.disp.double().numpy()

    def encode(self, disp, pose, clothing) -> np.ndarray:
        return encode(self.model, disp, pose, list(clothing))[0].double().numpy()


class PlaybackGenerator:
    """The drape played back — the generator whose answer is known: a code (nz = 2) names a
    garment and a variant, z = (garment, variant); ``decode`` returns that garment's draped D at
    the pose asked for (which must be one of the variant's poses), whatever the label
    (``honour_label=False``) or the garment of the same rank within the label's type
    (``honour_label=True``). ``disp`` (G, V, P, N, 3), ``poses`` (V, P, 72), ``types`` [G].
    ``codes(clothing, n, seed)`` gives the first ``n`` garments of the type (every garment in
    order with ``clothing=None``), repeating when fewer: so ``n`` = the garments per type scores
    the drape's own numbers. ``encode`` finds the stored frame nearest to the field."""

    nz = 2

    def __init__(self, disp, poses, types, honour_label: bool = False, same_code: bool = False):
        self.disp = np.asarray(disp, np.float64)
        self.poses = np.asarray(poses, np.float64)
        self.types = _check_types(types)
        G = len(self.types)
        if self.disp.ndim != 5 or self.disp.shape[0] != G or self.disp.shape[1:3] != self.poses.shape[:2]:
            raise ValueError(f"disp must be (G={G}, V, P, N, 3) with poses (V, P, 72), got {self.disp.shape} and "
                             f"{self.poses.shape}")
        self.honour_label, self.same_code = honour_label, same_code
        self.name = "drape played back"

    @classmethod
    def from_targets(cls, targets, **kw):
        """From :func:`fresh_targets`: one variant, its poses the targets'."""
        _check_targets(targets)
        return cls(targets["disp"][:, None], targets["pose"][None], targets["types"], **kw)

    @classmethod
    def from_ramps(cls, ramps, **kw):
        """From :func:`~cape_lite.sample.pose_response.ramp_targets`: one variant per ramp, its start and end."""
        names = _ramp_names(ramps)
        return cls(np.stack([ramps[r]["disp"] for r in names], 1), np.stack([ramps[r]["pose"] for r in names]),
                   ramps["types"], **kw)

    def codes(self, clothing, n: int, seed: int) -> torch.Tensor:
        pool = np.arange(len(self.types)) if clothing is None else \
            np.flatnonzero(np.asarray(self.types) == _check_types([clothing])[0])
        g = np.resize(pool, n) if not self.same_code else np.repeat(pool[:1], n)
        return torch.as_tensor(np.stack([g, np.zeros(n)], 1), dtype=torch.float32)

    def _garment(self, g: int, label: str) -> int:
        if not self.honour_label or self.types[g] == label:
            return g
        own = np.flatnonzero(np.asarray(self.types) == self.types[g])
        other = np.flatnonzero(np.asarray(self.types) == label)
        return int(other[int(np.flatnonzero(own == g)[0]) % len(other)])

    def decode(self, z, pose, clothing) -> np.ndarray:
        z, pose = _rows(z, self.nz, "z"), _rows(pose, 72, "pose")
        clothing = _check_types(clothing)
        out = np.empty((len(z),) + self.disp.shape[3:])
        for i, (code, p) in enumerate(zip(z, pose)):
            g, v = int(round(code[0])), int(round(code[1]))
            hit = np.flatnonzero(np.abs(self.poses[v] - p).max(1) < 1e-6)
            if not len(hit):
                raise ValueError("PlaybackGenerator decodes only the poses it holds")
            out[i] = self.disp[self._garment(g, clothing[i]), v, hit[0]]
        return out

    def encode(self, disp, pose, clothing) -> np.ndarray:
        d = np.asarray(disp, np.float64)
        flat = self.disp.reshape(-1, *self.disp.shape[3:])
        G, V, P = self.disp.shape[:3]
        out = []
        for x in d:
            k = int(np.argmin(((flat - x) ** 2).sum((1, 2))))
            out.append((k // (V * P), (k // P) % V))
        return np.asarray(out, np.float64)


# --------------------------------------------------------------------------------------
# 1. type control (and the samples diversity scores)
# --------------------------------------------------------------------------------------

def draw_samples(generator, targets, n_samples: int = 8, seed: int = 0) -> dict:
    """The samples type control and diversity score: per type of ``targets``, ``n_samples`` codes
    (``generator.codes(type, n, seed + type index)``) decoded at every pose of the targets.
    Returns {type: (n_samples, P, N, 3) float64}."""
    _check_targets(targets)
    if not (isinstance(n_samples, (int, np.integer)) and n_samples >= 1):
        raise ValueError(f"n_samples must be a positive integer, got {n_samples!r}")
    P = targets["pose"]
    out = {}
    for t in dict.fromkeys(targets["types"]):
        z = generator.codes(t, n_samples, seed + clothing_index(t))
        zz = np.repeat(np.asarray(z, np.float64), len(P), 0)
        d = generator.decode(zz, np.tile(P, (n_samples, 1)), [t] * len(zz))
        out[t] = np.asarray(d, np.float64).reshape(n_samples, len(P), *d.shape[1:])
    return out


def _control(D, reg, thr) -> tuple:
    """painted %, holes %, bare mm of fields D (..., N, 3) on one type's regions."""
    m = _mm(D)
    bare, cov = m[..., reg["bare"]], m[..., reg["covered"]]
    return _pct(bare > thr), _pct(cov < thr), float(bare.mean()) if bare.size else float("nan")


def type_control(generator, targets, body, n_samples: int = 8, seed: int = 0, samples=None, regions=None,
                 threshold_mm: float = THRESHOLD_MM) -> list:
    """Rows {'clothing', 'pose', 'bare_vertices', 'covered_vertices', 'painted_pct', 'drape_painted_pct',
    'holes_pct', 'drape_holes_pct', 'bare_mm', 'drape_bare_mm'} per type × pose of ``targets``
    (:func:`fresh_targets`): the model's ``n_samples`` samples (:func:`draw_samples`, or ``samples``)
    against all the type's fresh garments, on the type's regions (:func:`type_regions`)."""
    regions = regions if regions is not None else type_regions(targets, body)
    samples = samples if samples is not None else draw_samples(generator, targets, n_samples, seed)
    kinds = np.asarray(targets["types"])
    rows = []
    for t in dict.fromkeys(targets["types"]):
        reg = regions[t]
        for p, name in enumerate(targets["pose_names"]):
            m = _control(samples[t][:, p], reg, threshold_mm)
            d = _control(targets["disp"][kinds == t, p], reg, threshold_mm)
            rows.append({"clothing": t, "pose": name, "bare_vertices": int(reg["bare"].sum()),
                         "covered_vertices": int(reg["covered"].sum()), "painted_pct": m[0], "drape_painted_pct": d[0],
                         "holes_pct": m[1], "drape_holes_pct": d[1], "bare_mm": m[2], "drape_bare_mm": d[2]})
    return rows


# --------------------------------------------------------------------------------------
# 2. locality
# --------------------------------------------------------------------------------------

def locality(generator, ramps, body, still_mm: float = STILL_MM) -> list:
    """Rows {'ramp', 'clothing', 'still_pct', 'offregion_mm', 'drape_offregion_mm', 'moving_mm',
    'drape_moving_mm'} per ramp × (each type, 'all') of ``ramps`` (:func:`~cape_lite.sample.pose_response.ramp_targets`):
    each outfit encoded at the ramp's start (``generator.encode``) and decoded at its start and end;
    over the clothed region (head, hands, feet excluded), the mean |ΔD| (mm) of the model and of the
    drape where the drape's |ΔD| < ``still_mm`` (``offregion``: the drape leaves it still, bare skin
    included) and where it is larger (``moving``); ``still_pct`` the share of vertices still."""
    if not still_mm > 0:
        raise ValueError(f"still_mm must be > 0, got {still_mm!r}")
    kinds = list(ramps["types"])
    S = len(kinds)
    scored = clothed_region_mask(body)
    mean = lambda a: float(a.mean()) if a.size else float("nan")  # noqa: E731
    rows = []
    for name in _ramp_names(ramps):
        r = ramps[name]
        D = np.asarray(r["disp"], np.float64)                                       # (S, 2, N, 3)
        if D.ndim != 4 or D.shape[:2] != (S, 2) or D.shape[2] != len(scored):
            raise ValueError(f"ramps[{name!r}]['disp'] must have shape ({S}, 2, {len(scored)}, 3), got {D.shape}")
        z = generator.encode(D[:, 0], np.repeat(r["pose"][:1], S, 0), kinds)
        dec = np.asarray(generator.decode(np.repeat(np.asarray(z, np.float64), 2, 0), np.tile(r["pose"], (S, 1)),
                                          [k for k in kinds for _ in range(2)]), np.float64).reshape(D.shape)
        d_data, d_model = _mm(D[:, 1] - D[:, 0]), _mm(dec[:, 1] - dec[:, 0])          # (S, N)
        still = (d_data < still_mm) & scored[None]
        moving = (d_data >= still_mm) & scored[None]
        for c in list(dict.fromkeys(kinds)) + ["all"]:
            s = np.asarray([c in ("all", k) for k in kinds])
            rows.append({"ramp": name, "clothing": c, "still_pct": _pct(still[s].sum() / max(scored.sum() * s.sum(), 1)),
                         "offregion_mm": mean(d_model[s][still[s]]), "drape_offregion_mm": mean(d_data[s][still[s]]),
                         "moving_mm": mean(d_model[s][moving[s]]), "drape_moving_mm": mean(d_data[s][moving[s]])})
    return rows


# --------------------------------------------------------------------------------------
# 3. type switch
# --------------------------------------------------------------------------------------

def length_rule(disp, body, threshold_mm: float = THRESHOLD_MM, share: float = 0.5) -> np.ndarray:
    """The transparent reader of a clothing type: sleeves long when more than ``share`` of the
    forearm vertices carry |D| > ``threshold_mm``, trousers long likewise on the shins (the body's
    part labels). disp (M, N, 3) metres → (M,) int indices into ``CLOTHING_TYPES``."""
    d = np.asarray(disp.detach().cpu() if isinstance(disp, torch.Tensor) else disp, np.float64)
    labels = getattr(body, "part_labels", None)
    if labels is None:
        raise ValueError("length_rule needs a body with part_labels")
    if d.ndim != 3 or d.shape[1:] != (len(labels), 3):
        raise ValueError(f"disp must have shape (M, {len(labels)}, 3), got {d.shape}")
    m = _mm(d) > threshold_mm
    sleeves = m[:, np.isin(labels, parts_of("forearm"))].mean(1) > share
    legs = m[:, np.isin(labels, parts_of("shin"))].mean(1) > share
    name = lambda s, l: ("long" if s else "short") + ("long" if l else "short")  # noqa: E731
    return np.asarray([clothing_index(name(s, l)) for s, l in zip(sleeves, legs)], np.int64)


def type_switch(generator, targets, body, n_codes: int = 8, seed: int = 0, judge=None, readers=None,
                return_hits: bool = False):
    """Rows {'pose', 'reader', 'source', 'decodes', 'model_pct', 'drape_pct'} per pose of ``targets``
    × reader × code source: ``n_codes`` codes of each source — each type's sampler
    (``generator.codes(type, …)``) and N(0, I) (``'prior'``) — each decoded under all four labels;
    ``model_pct`` the share of decodes the reader reads as the label asked for (``source='all'``:
    every source together); ``drape_pct`` the reader's accuracy on the drape's own frames at that
    pose (its ceiling there). Readers: ``'rule'`` (:func:`length_rule`) and, when ``judge`` is given
    (a :class:`~cape_lite.train.evaluate.ClothingTypeJudge`), ``'judge'``; ``readers`` adds
    {name: callable (M, N, 3) → (M,) type indices}. ``return_hits``: also {(pose, reader): {'hit':
    (decodes,) bool, 'code': (decodes,) the code each decode came from}} (for intervals over codes)."""
    _check_targets(targets)
    if not (isinstance(n_codes, (int, np.integer)) and n_codes >= 1):
        raise ValueError(f"n_codes must be a positive integer, got {n_codes!r}")
    read = {"rule": lambda d: length_rule(d, body)}
    if judge is not None:
        read["judge"] = judge
    read.update(readers or {})
    sources = list(CLOTHING_TYPES) + ["prior"]
    Z = {s: np.asarray(generator.codes(None if s == "prior" else s, n_codes, seed + k), np.float64)
         for k, s in enumerate(sources)}
    truth = np.asarray([clothing_index(t) for t in targets["types"]])
    L = len(CLOTHING_TYPES)
    rows, hits = [], {}
    for p, name in enumerate(targets["pose_names"]):
        zz = np.concatenate([np.repeat(Z[s], L, 0) for s in sources])              # code-major, label fastest
        labels = [t for _ in range(len(sources) * n_codes) for t in CLOTHING_TYPES]
        dec = generator.decode(zz, np.repeat(targets["pose"][p:p + 1], len(zz), 0), labels)
        asked = np.asarray([clothing_index(t) for t in labels])
        src = np.repeat(np.arange(len(sources)), n_codes * L)
        for rname, f in read.items():
            ok = np.asarray(f(dec)) == asked
            hits[name, rname] = {"hit": ok, "code": np.repeat(np.arange(len(sources) * n_codes), L)}
            ceiling = _pct(np.asarray(f(targets["disp"][:, p])) == truth)
            for k, s in enumerate(sources + ["all"]):
                sel = src == k if s != "all" else np.ones(len(ok), bool)
                rows.append({"pose": name, "reader": rname, "source": s, "decodes": int(sel.sum()),
                             "model_pct": _pct(ok[sel]), "drape_pct": ceiling})
    return (rows, hits) if return_hits else rows


# --------------------------------------------------------------------------------------
# 4. diversity
# --------------------------------------------------------------------------------------

def _pairwise_mm(D, mask) -> float:
    """Mean over pairs of the mean over ``mask`` of |D_i − D_j| (mm); D (K, N, 3)."""
    X = np.asarray(D, np.float64)[:, mask]
    K = len(X)
    if K < 2:
        raise ValueError(f"diversity needs at least 2 fields, got {K}")
    return float(np.mean([_mm(X[i] - X[j]).mean() for i in range(K) for j in range(i + 1, K)]))


def diversity(targets, samples, regions, poses=("a-pose", "punch (unseen motion)")) -> list:
    """Rows {'clothing', 'pose', 'samples', 'model_mm', 'drape_mm', 'diversity'} per type × pose:
    the mean pairwise distance (mm, mean |D_i − D_j| over the type's always-covered region) of the
    type's samples at that pose (``samples`` from :func:`draw_samples`: one type, pose and shape)
    and of the same number of fresh outfits of the type (the first ones of ``targets``), and their
    ratio ``diversity`` (1: samples differ as much as outfits; 0: one outfit)."""
    _check_targets(targets)
    kinds = np.asarray(targets["types"])
    rows = []
    for t, S in samples.items():
        _check_types([t])
        K = len(S)
        fresh = np.flatnonzero(kinds == t)[:K]
        if len(fresh) < K:
            raise ValueError(f"{K} samples of {t} but only {len(fresh)} fresh outfits to compare them with")
        for name in poses:
            p = _pose_index(targets, name)
            m, d = _pairwise_mm(S[:, p], regions[t]["covered"]), _pairwise_mm(targets["disp"][fresh, p], regions[t]["covered"])
            rows.append({"clothing": t, "pose": name, "samples": K, "model_mm": m, "drape_mm": d,
                         "diversity": m / d if d > 0 else float("nan")})
    return rows


# --------------------------------------------------------------------------------------
# 5. one number per measure, and the sampler
# --------------------------------------------------------------------------------------

def summarize(control=None, local=None, switch=None, diverse=None, reader: str = "judge") -> dict:
    """Table 2's generator columns from the measures' rows: {'painted_pct', 'holes_pct', 'bare_mm'}
    (mean over type × pose), 'offregion_mm' (mean over ramps of the all-types rows), 'type_switch_pct'
    (mean over poses of ``reader``'s all-sources share; 'rule' when there is no judge), 'diversity'
    (mean over type × pose) — and the drape's under 'drape_…' where it has one. NaN for a measure not given."""
    nan = float("nan")
    mean = lambda xs: float(np.mean(xs)) if len(xs) else nan  # noqa: E731
    out = {}
    for k in ("painted_pct", "holes_pct", "bare_mm"):
        out[k] = mean([r[k] for r in control or []])
        out[f"drape_{k}"] = mean([r[f"drape_{k}"] for r in control or []])
    every = [r for r in local or [] if r["clothing"] == "all"]
    out["offregion_mm"], out["drape_offregion_mm"] = mean([r["offregion_mm"] for r in every]), \
        mean([r["drape_offregion_mm"] for r in every])
    sw = [r for r in switch or [] if r["source"] == "all"]
    if sw and reader not in {r["reader"] for r in sw}:
        reader = "rule"
    sw = [r for r in sw if r["reader"] == reader]
    out["type_switch_pct"], out["drape_type_switch_pct"] = mean([r["model_pct"] for r in sw]), mean([r["drape_pct"] for r in sw])
    out["type_switch_reader"] = reader if sw else None
    out["diversity"] = mean([r["diversity"] for r in diverse or []])
    out["drape_diversity"] = 1.0 if diverse else nan
    return out


def decide_sampler(summaries: dict, floor: float = DIVERSITY_FLOOR) -> dict:
    """The sampler the measures favour. ``summaries``: {(sampler, temperature): :func:`summarize`'s
    dict}. Each candidate's *error* = the mean of painted %, holes % and (100 − type switch %): the
    share of wrong calls of the three type measures; among the candidates whose diversity is at
    least ``floor`` (samples must still differ), the one of least error wins (ties: more diverse).
    Returns {'choice': (sampler, temperature), 'error_pct': {candidate: error}, 'eligible': [...]}."""
    if not summaries:
        raise ValueError("decide_sampler needs at least one candidate's summary")
    err = {k: float(np.mean([s["painted_pct"], s["holes_pct"], 100.0 - s["type_switch_pct"]])) for k, s in summaries.items()}
    ok = [k for k, s in summaries.items() if s["diversity"] >= floor and np.isfinite(err[k])]
    if not ok:
        spread = ", ".join(f"{k}: {s['diversity']:.2f}" for k, s in summaries.items())
        raise ValueError(f"no candidate keeps diversity ≥ {floor}: {spread}")
    choice = min(ok, key=lambda k: (round(err[k], 6), -summaries[k]["diversity"]))
    return {"choice": choice, "error_pct": err, "eligible": ok}


def measure_generator(generator, targets, ramps, body, n_samples: int = 8, n_codes: int = 8, seed: int = 0,
                      judge=None) -> dict:
    """All four measures of one generator on shared ground truth: {'type_control', 'locality',
    'type_switch', 'diversity': rows, 'summary': :func:`summarize`}. ``ramps`` may be None (no locality)."""
    regions = type_regions(targets, body)
    samples = draw_samples(generator, targets, n_samples, seed)
    out = {"type_control": type_control(generator, targets, body, samples=samples, regions=regions),
           "locality": locality(generator, ramps, body) if ramps is not None else [],
           "type_switch": type_switch(generator, targets, body, n_codes=n_codes, seed=seed + 100, judge=judge),
           "diversity": diversity(targets, samples, regions,
                                  poses=[p for p in ("a-pose", *UNSEEN_POSE) if p in targets["pose_names"]])}
    out["summary"] = summarize(out["type_control"], out["locality"], out["type_switch"], out["diversity"])
    return out


# --------------------------------------------------------------------------------------
# the drape's ground truth, cached; per-sample and per-vertex views for figures and intervals
# --------------------------------------------------------------------------------------

_RAMP_META = ("types", "hem", "betas")


def _targets_cache_path(body, n_per_type, outfits_per_type, seed, poses, ramps):
    from ..config import cache_dir
    tag = ""
    if poses is not None or ramps is not None:           # a subset: its own file, named by its poses and ramps
        import hashlib
        key = repr((sorted(poses) if poses is not None else None, sorted(ramps) if ramps is not None else None))
        tag = "-" + hashlib.sha1(key.encode()).hexdigest()[:10]
    return cache_dir() / "measures" / f"targets-{body.name}-s{seed}-n{n_per_type}-o{outfits_per_type}{tag}.npz"


def _save_targets(path, targets, ramps):
    from .._io import atomic_savez
    arrays = {f"t.{k}": np.asarray(v) for k, v in targets.items()}
    arrays.update({f"r.{k}": np.asarray(ramps[k]) for k in _RAMP_META})
    for name in _ramp_names(ramps):
        arrays.update({f"r:{name}:{k}": np.asarray(v) for k, v in ramps[name].items()})
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_savez(path, **arrays)


def _load_targets(path):
    with np.load(path, allow_pickle=False) as z:
        t = {k[2:]: z[k] for k in z.files if k.startswith("t.")}
        r = {k[2:]: z[k] for k in z.files if k.startswith("r.")}
        for k in z.files:
            if k.startswith("r:"):
                _, name, field = k.split(":")
                r.setdefault(name, {})[field] = z[k]
    t["types"], t["pose_names"], t["seed"] = [str(x) for x in t["types"]], [str(x) for x in t["pose_names"]], int(t["seed"])
    r["types"] = [str(x) for x in r["types"]]
    return t, r


def cached_targets(body, n_per_type: int = 48, outfits_per_type: int = 2, seed: int = 0, sim_body=None,
                   poses=None, ramps=None, progress: bool = False) -> tuple:
    """(:func:`fresh_targets`, :func:`~cape_lite.sample.pose_response.ramp_targets`) on ``seed``,
    read from ``cache_dir()/measures/`` when drawn before (the file ``scripts/generator_measures.py``
    writes: the same sizes and seed are read back in seconds), draped and written otherwise.
    ``poses``: pose names of :data:`MEASURE_POSES` (default all); ``ramps``: ramp names of
    :data:`RAMPS` (default all) — a subset is cached in its own file."""
    from .pose_response import ramp_targets
    for name in poses or ():
        if name not in MEASURE_POSES:
            raise ValueError(f"unknown pose {name!r}: expected names of MEASURE_POSES {list(MEASURE_POSES)}")
    for name in ramps or ():
        if name not in RAMPS:
            raise ValueError(f"unknown ramp {name!r}: expected names of RAMPS {list(RAMPS)}")
    path = _targets_cache_path(body, n_per_type, outfits_per_type, seed, poses, ramps)
    if path.exists():
        return _load_targets(path)
    sim = sim_body if sim_body is not None else body
    P = MEASURE_POSES if poses is None else {k: MEASURE_POSES[k] for k in poses}
    targets = fresh_targets(body, n_per_type=n_per_type, poses=P, seed=seed, sim_body=sim, progress=progress)
    R = ramp_targets(body, outfits_per_type=outfits_per_type, seed=seed, sim_body=sim,
                     ramps=None if ramps is None else {k: RAMPS[k] for k in ramps})
    _save_targets(path, targets, R)
    return targets, R


def cached_regions(body, n_per_type: int = 48, seed: int = 0, sim_body=None) -> dict:
    """:func:`type_regions` of ``n_per_type`` fresh garments per type on ``seed`` (their A-pose
    drape): read from a cached :func:`cached_targets` file of that body, seed and size when there is
    one, else from ``cache_dir()/measures/regions-…npz``, else draped at the A-pose alone (the
    garments' factors are drawn as :func:`fresh_targets` draws them, so the regions are the same)."""
    from ..config import cache_dir
    folder = cache_dir() / "measures"
    for f in sorted(folder.glob(f"targets-{body.name}-s{seed}-n{n_per_type}-o*.npz")):
        return type_regions(_load_targets(f)[0], body)
    path = folder / f"regions-{body.name}-s{seed}-n{n_per_type}.npz"
    if path.exists():
        with np.load(path, allow_pickle=False) as z:
            return {t: {"bare": z[f"{t}.bare"], "covered": z[f"{t}.covered"]} for t in CLOTHING_TYPES if f"{t}.bare" in z}
    sim = sim_body if sim_body is not None else body
    regions = type_regions(fresh_targets(body, n_per_type=n_per_type, poses={"a-pose": MEASURE_POSES["a-pose"]},
                                         seed=seed, sim_body=sim), body)
    from .._io import atomic_savez
    folder.mkdir(parents=True, exist_ok=True)
    atomic_savez(path, **{f"{t}.{k}": v for t, r in regions.items() for k, v in r.items()})
    return regions


def control_numbers(disp, region: dict, threshold_mm: float = THRESHOLD_MM) -> dict:
    """Type control of any fields ``disp`` (..., N, 3) metres on one type's ``region`` ({'bare',
    'covered'} of :func:`type_regions`): {'painted_pct', 'holes_pct', 'bare_mm'} over all of them —
    e.g. the demo's pictures of one type and pose."""
    painted, holes, bare = _control(disp, region, threshold_mm)
    return {"painted_pct": painted, "holes_pct": holes, "bare_mm": bare}


def control_per_sample(samples, regions, threshold_mm: float = THRESHOLD_MM) -> dict:
    """Type control per sample (for intervals over samples): {type: {'painted_pct', 'holes_pct',
    'bare_mm': (n_samples, P)}} of :func:`draw_samples`' ``samples`` on ``regions``."""
    out = {}
    for t, S in samples.items():
        m = _mm(S)                                                       # (n, P, N)
        bare, cov = m[..., regions[t]["bare"]], m[..., regions[t]["covered"]]
        out[t] = {"painted_pct": 100 * (bare > threshold_mm).mean(-1), "holes_pct": 100 * (cov < threshold_mm).mean(-1),
                  "bare_mm": bare.mean(-1)}
    return out


def locality_fields(generator, ramps, body, ramp: str = "arms up") -> dict:
    """What :func:`locality` averages, per outfit and vertex, along one ramp: {'ramp', 'types' [S],
    'pose' (2, 72), 'model_mm', 'drape_mm': (S, N) |ΔD| start → end (mm), 'scored': (N,) the clothed
    region, 'offregion_mm', 'drape_offregion_mm': (S,) per outfit the mean over its still scored
    vertices (drape |ΔD| < :data:`STILL_MM`)} — for the locality map and for intervals over outfits."""
    if ramp not in _ramp_names(ramps):
        raise ValueError(f"no ramp {ramp!r} in the ramps: they hold {_ramp_names(ramps)}")
    kinds = list(ramps["types"])
    r = ramps[ramp]
    D = np.asarray(r["disp"], np.float64)
    z = generator.encode(D[:, 0], np.repeat(r["pose"][:1], len(kinds), 0), kinds)
    dec = np.asarray(generator.decode(np.repeat(np.asarray(z, np.float64), 2, 0), np.tile(r["pose"], (len(kinds), 1)),
                                      [k for k in kinds for _ in range(2)]), np.float64).reshape(D.shape)
    d_data, d_model = _mm(D[:, 1] - D[:, 0]), _mm(dec[:, 1] - dec[:, 0])
    scored = clothed_region_mask(body)
    still = (d_data < STILL_MM) & scored[None]
    per = lambda a: np.asarray([a[s][still[s]].mean() if still[s].any() else np.nan for s in range(len(a))])  # noqa: E731
    return {"ramp": ramp, "types": kinds, "pose": np.asarray(r["pose"]), "model_mm": d_model, "drape_mm": d_data,
            "scored": scored, "offregion_mm": per(d_model), "drape_offregion_mm": per(d_data)}


# --------------------------------------------------------------------------------------
# figures (chapter 06): one per measure
# --------------------------------------------------------------------------------------

def _grid(rows, key):
    types = list(dict.fromkeys(r["clothing"] for r in rows))
    poses = list(dict.fromkeys(r["pose"] for r in rows))
    at = {(r["clothing"], r["pose"]): r[key] for r in rows}
    return types, poses, np.asarray([[at.get((t, p), np.nan) for p in poses] for t in types], np.float64)


def plot_type_control(rows, measures=("painted_pct", "holes_pct"), vmax=None):
    """Type control as a type × pose grid: for each of ``measures`` (columns of :func:`type_control`'s
    rows) the model's grid beside the drape's (``drape_…``), one colour scale per measure, every cell
    labelled with its number. Returns the matplotlib Figure (2 × len(measures) image panels, titled
    '<measure> — model' / '<measure> — drape', and one colour bar per measure)."""
    import matplotlib.pyplot as plt
    if not rows:
        raise ValueError("plot_type_control needs type_control's rows")
    names = {"painted_pct": "painted %", "holes_pct": "holes %", "bare_mm": "bare |D| (mm)"}
    for k in measures:
        if k not in rows[0] or f"drape_{k}" not in rows[0]:
            raise ValueError(f"the rows have no {k!r} and drape_{k!r}: pass type_control's rows")
    types, poses, _ = _grid(rows, measures[0])
    size = (1.0 + 1.24 * len(poses), 1.4 + 0.55 * len(types) * len(measures))
    fig, axes = plt.subplots(len(measures), 2, figsize=size, squeeze=False, constrained_layout=True)
    for i, k in enumerate(measures):
        grids = [_grid(rows, k)[2], _grid(rows, f"drape_{k}")[2]]
        top = vmax if vmax is not None else max(1.0, float(np.nanmax(np.concatenate([g.ravel() for g in grids]))))
        for j, (g, who) in enumerate(zip(grids, ("model", "drape"))):
            ax = axes[i, j]
            im = ax.imshow(g, cmap="Reds", vmin=0, vmax=top, aspect="auto")
            for (a, b), v in np.ndenumerate(g):
                if np.isfinite(v):
                    ax.text(b, a, f"{v:.0f}" if abs(v) >= 10 else f"{v:.1f}", ha="center", va="center", fontsize=7,
                            color="white" if v > 0.6 * top else "black")
            ax.set_yticks(range(len(types)), types if j == 0 else [""] * len(types), fontsize=8)
            ax.set_xticks(range(len(poses)), [p.replace(" (", "\n(") for p in poses], rotation=90, fontsize=7)
            ax.set_title(f"{names.get(k, k)} — {who}", fontsize=9)
        fig.colorbar(im, ax=axes[i, :].tolist(), shrink=0.9, label=names.get(k, k))
    return fig


def plot_locality(fields, body, window_size=(1050, 460), vmax=None, view="front"):
    """The locality map of one ramp (:func:`locality_fields`): on the body at the ramp's end pose
    (average shape), the drape's mean |ΔD| over the outfits beside the model's (one colour scale,
    mm), and — on a scale of its own, so that millimetres show — the model's |ΔD| where the drape
    leaves the cloth still (mean drape |ΔD| < :data:`STILL_MM`; grey elsewhere and off the clothed
    region). Three panels rendered by :func:`cape_lite.viz.render_meshes` and pasted side by side
    (:func:`cape_lite.viz.side_by_side`); returns the Picture."""
    from ..viz import render_meshes, side_by_side
    for k in ("model_mm", "drape_mm", "scored", "pose", "ramp"):
        if k not in fields:
            raise ValueError(f"plot_locality needs locality_fields' dict (missing {k!r})")
    drape, model = fields["drape_mm"].mean(0), fields["model_mm"].mean(0)
    off = np.where(drape < STILL_MM, model, np.nan)
    out = ~np.asarray(fields["scored"], bool)
    drape, model, off = (np.where(out, np.nan, a) for a in (drape, model, off))
    top = vmax if vmax is not None else float(np.nanpercentile(np.concatenate([drape, model]), 98))
    top_off = float(np.nanpercentile(off, 98)) if np.isfinite(off).any() else 1.0
    with torch.no_grad():
        v = body(torch.zeros(1, body.num_betas), torch.as_tensor(fields["pose"][1:2], dtype=torch.float32)).vertices[0].numpy()
    W, H = int(window_size[0]), int(window_size[1])
    ramp, faces = fields["ramp"], body.faces.numpy()
    both = render_meshes([v, v], faces, titles=[f"drape, {ramp}", f"model, {ramp}"], scalars=[drape, model], cmap="YlOrRd",
                         clim=(0.0, max(top, 1e-3)), view=view, window_size=(2 * W // 3, H), scalar_bar_title="|ΔD| (mm)")
    still = render_meshes([v], faces, titles=["model, where the drape is still"], scalars=[off], cmap="YlOrRd",
                          clim=(0.0, max(top_off, 1e-3)), view=view, window_size=(W // 3, H), scalar_bar_title="|ΔD| (mm)")
    return side_by_side([both, still])


def plot_type_switch(rows, reader: str = "judge"):
    """Type switch per pose (:func:`type_switch`'s rows, ``reader``'s all-sources share): the model's
    share of decodes read as the label asked for beside the drape's (the reader's ceiling), and
    chance (25 %). Returns the matplotlib Figure (one bar panel)."""
    import matplotlib.pyplot as plt
    sel = [r for r in rows if r["source"] == "all" and r["reader"] == reader]
    if not sel:
        raise ValueError(f"no all-sources rows of reader {reader!r} in the type switch rows")
    poses = [r["pose"] for r in sel]
    x = np.arange(len(poses))
    fig, ax = plt.subplots(figsize=(1.2 + 0.6 * len(poses), 3.2), constrained_layout=True)
    ax.bar(x - 0.2, [r["model_pct"] for r in sel], 0.4, label="model", color="#c0504d")
    ax.bar(x + 0.2, [r["drape_pct"] for r in sel], 0.4, label="drape", color="#4f81bd")
    ax.axhline(100 / len(CLOTHING_TYPES), color="gray", ls="--", lw=1, label="chance")
    ax.set_xticks(x, [p.replace(" (", "\n(") for p in poses], rotation=90, fontsize=7)
    ax.set_ylabel(f"read as the label asked for (%)\n({reader})", fontsize=8)
    ax.set_ylim(0, 105)
    ax.set_title("type switch: one code, four labels", fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    return fig


def plot_diversity(rows):
    """Diversity per type (:func:`diversity`'s rows): the samples' spread as a share of the fresh
    outfits' (1: as varied as outfits), one bar per pose. Returns the matplotlib Figure (one panel)."""
    import matplotlib.pyplot as plt
    if not rows:
        raise ValueError("plot_diversity needs diversity's rows")
    types = list(dict.fromkeys(r["clothing"] for r in rows))
    poses = list(dict.fromkeys(r["pose"] for r in rows))
    at = {(r["clothing"], r["pose"]): r["diversity"] for r in rows}
    x = np.arange(len(types))
    w = 0.8 / len(poses)
    fig, ax = plt.subplots(figsize=(1.5 + 1.1 * len(types), 3.0), constrained_layout=True)
    for j, p in enumerate(poses):
        ax.bar(x + (j - (len(poses) - 1) / 2) * w, [at.get((t, p), np.nan) for t in types], w, label=p)
    ax.axhline(1.0, color="gray", ls="--", lw=1, label="fresh outfits")
    ax.set_xticks(x, types, fontsize=8)
    ax.set_ylabel("samples' spread / outfits'", fontsize=8)
    ax.set_title("diversity", fontsize=9)
    ax.legend(fontsize=7)
    return fig
