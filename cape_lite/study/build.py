"""Building a study from data and a generator: the real and fake displacement fields under the
same pose, shape and clothing type, their renders, the plan and the database.
Taught in ``notebooks/07_user_study.ipynb``.

Renders: one camera, light and material for real and fake. The camera is set from the
*minimally-clothed* body of the pair (identical for both), so neither image is framed by its
own clothing; the material is matte with smooth shading and a fixed key + fill light, so folds
show as shading. Renders are grey clay by default (the paper's choice): a garment colouring
shared by a pair paints cloth wherever *either* field displaces the body, so a catch fake or a
sample with residue on bare skin turns the faces and hands of both images blue — a colour a
rater can read the trial's kind from (issue 42: skin share 0.000 in every catch pair). The
coloured look stays available (``RenderSettings(garment_colours=True)`` with
:func:`pair_colours`). Each PNG is named by the sha256 of what it shows (vertices, faces,
camera, settings) and written once: a rebuilt study reuses its renders.

Catch fakes are "clothing gone wrong" (:func:`catch_garment_field`: smooth lumps and dents of
a few cm on the real frame's own garment), not noise: a noise fake's PNG, shading and
silhouette tell it from every test pair without looking.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .._io import atomic_write_bytes
from .plan import Item, make_plan
from .store import Store
from ..viz import to_polydata
from ..config import get_profile
from ..data.synthcape import SynthSpec, load_sample, make_synthcape
from ..data.splits import split
from ..data.clothing import CLOTHING_TYPES, clothing_one_hot
from ..nn.model import clothed_region_mask
from ..body.poses import named_pose, pose_condition
from ..body.smpl import load_body_cached
from ..sample.generate import DEFAULT_SAMPLER, find_training_data, load_pretrained

__all__ = ["RenderSettings", "study_camera", "render_study_image", "pair_colours", "pair_fields", "make_study", "StudyFields",
           "catch_field", "catch_garment_field", "study_size", "normal_sampler", "fake_codes", "heldout_frames", "generator_data"]

RENDER_VERSION = 3  # 2: garment colours; 3: grey by default
GREY = (0.72, 0.72, 0.72)


@dataclass(frozen=True)
class RenderSettings:
    size: tuple = (360, 540)       # width, height
    view: tuple = (0.0, 0.0, 1.0)  # camera direction from the target (front)
    view_angle: float = 30.0
    color: tuple = GREY
    specular: float = 0.25
    ambient: float = 0.12
    garment_colours: bool = False  # True: per-vertex ``rgb`` (:func:`pair_colours`); False: grey clay (the paper)


def study_camera(body_vertices, settings: RenderSettings = RenderSettings()):
    """(position, focal point, up) framing a minimally-clothed body (N, 3) with a margin."""
    p = np.asarray(body_vertices, dtype=np.float64)
    c = (p.max(0) + p.min(0)) / 2
    d = np.asarray(settings.view, dtype=float)
    d /= np.linalg.norm(d)
    W, H = settings.size
    half = max((p[:, 1].max() - p[:, 1].min()) / 2, (p[:, 0].max() - p[:, 0].min()) / 2 * H / W)
    dist = 1.07 * half / np.tan(np.radians(settings.view_angle / 2)) + 0.5 * np.ptp(p[:, 2])
    return (tuple(c + dist * d), tuple(c), (0.0, 1.0, 0.0))


def _key(vertices, faces, camera, settings, rgb=None):
    h = hashlib.sha256()
    h.update(f"study-render-v{RENDER_VERSION}".encode())
    if rgb is not None:
        h.update(np.ascontiguousarray(rgb, dtype=np.uint8).tobytes())
    h.update(np.round(np.asarray(vertices, dtype=np.float64), 5).astype(np.float32).tobytes())
    h.update(np.asarray(faces, dtype=np.int64).tobytes())
    h.update(json.dumps([list(map(float, x)) for x in camera]).encode())
    h.update(json.dumps(settings.__dict__, sort_keys=True, default=list).encode())
    return h.hexdigest()[:24]


def pair_colours(body, real, fake, threshold: float = 0.0025) -> np.ndarray:
    """(N, 3) uint8 colours for both images of a pair: cloth wherever *either* field (N, 3)
    displaces the body by more than ``threshold`` (m; :func:`cape_lite.viz.clothing_rgb`), so the
    two images share one colouring and only their geometry differs."""
    from ..viz import clothing_rgb
    real, fake = np.asarray(real, dtype=np.float64), np.asarray(fake, dtype=np.float64)
    if real.shape != fake.shape or real.ndim != 2 or real.shape[1] != 3:
        raise ValueError(f"pair_colours needs two (N, 3) fields of one shape, got {real.shape} and {fake.shape}")
    larger = np.where((np.linalg.norm(real, axis=1) >= np.linalg.norm(fake, axis=1))[:, None], real, fake)
    return clothing_rgb(body.part_labels, larger, threshold)


def render_study_image(vertices, faces, camera, out_dir, settings: RenderSettings = RenderSettings(), rgb=None) -> str:
    """Render one mesh in the study's look into ``out_dir`` (cached by content hash); returns
    the PNG's file name. ``rgb``: (N, 3) uint8 per-vertex colours (:func:`pair_colours`), used
    when ``settings.garment_colours``; otherwise (or when None) the whole mesh is ``settings.color``."""
    V = np.asarray(vertices, dtype=np.float64)
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != (len(V), 3):
            raise ValueError(f"rgb must be (N, 3) per-vertex colours for the {len(V)} vertices, got {rgb.shape}")
    if not settings.garment_colours:
        rgb = None
    name = _key(vertices, faces, camera, settings, rgb) + ".png"
    path = Path(out_dir) / name
    if path.exists():
        return name
    import io
    import pyvista as pv
    from PIL import Image
    W, H = map(int, settings.size)
    pl = pv.Plotter(off_screen=True, window_size=(W, H), lighting="none")
    pl.set_background("white")
    mesh = to_polydata(V, faces)
    look = dict(smooth_shading=True, specular=settings.specular, specular_power=20, ambient=settings.ambient, diffuse=0.85)
    if rgb is None:
        pl.add_mesh(mesh, color=settings.color, **look)
    else:
        mesh.point_data["rgb"] = np.ascontiguousarray(rgb, dtype=np.uint8)
        pl.add_mesh(mesh, scalars="rgb", rgb=True, **look)
    pos, foc, up = camera
    pl.camera_position = [pos, foc, up]
    pl.camera.view_angle = settings.view_angle
    f, p = np.asarray(foc), np.asarray(pos)
    # a key light above-left of the camera and a weak fill from the right, fixed to the scene
    pl.add_light(pv.Light(position=tuple(p + np.array([-1.2, 1.5, 0.3])), focal_point=tuple(f), intensity=0.9))
    pl.add_light(pv.Light(position=tuple(p + np.array([1.5, 0.2, 0.0])), focal_point=tuple(f), intensity=0.35))
    img = pl.screenshot(return_img=True)
    pl.close()
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", optimize=True)
    atomic_write_bytes(path, buf.getvalue())
    return name


def generator_data(info=None, profile=None, progress: bool = False):
    """The data a study's real frames come from: the SynthCAPE the generator was trained on
    (:func:`cape_lite.sample.generate.find_training_data` for ``info`` from ``load_pretrained()``),
    so that "real" and "fake" differ by the model and not by a change of the data generator since
    it was trained; else the profile's SynthCAPE (``ci``: the shipped sample). Returns (data, note)
    with a note saying which."""
    prof = get_profile(profile)
    if prof.dataset == "sample":
        return load_sample(), "the shipped SynthCAPE sample (ci)"
    want = (info or {}).get("dataset_sha256")
    if info:
        data, path = find_training_data(info, prof)
        if data is not None:
            how = "the same file" if data.meta.get("sha256") == want else "regenerated here: the same frames and generator"
            return data, f"the generator's own training data ({path.name}, {how})"
    path, data = make_synthcape(SynthSpec.from_profile(prof), progress=progress)
    return data, (f"the {prof.name} SynthCAPE ({path.name}); the generator's training data "
                  f"{'(sha256 ' + want[:12] + '…) is not in the cache' if want else 'is unknown'}")


def heldout_frames(data, seed: int = 0) -> np.ndarray:
    """Indices of the frames no network saw in training (splits 'test', 'unseen_pose' and 'unseen_outfit')."""
    from ..data.splits import heldout_frames as held
    return held(split(data, seed=seed))


@dataclass
class StudyFields:
    """Matched real and fake fields: ``real``/``fake`` (M, N, 3) canonical displacements,
    ``pose`` (M, 72), ``betas`` (M, 10), ``clothing`` (M,) names, ``frame`` (M,) source frame,
    ``case`` (M,) 'varied_pose' or 'a_pose'; ``z`` (M, nz) the fakes' codes and ``sampler`` the
    sampler that drew them ('gmm', 'prior' or a callable's name; both None for another generator)."""

    real: np.ndarray
    fake: np.ndarray
    pose: np.ndarray
    betas: np.ndarray
    clothing: list
    frame: np.ndarray
    case: list
    z: np.ndarray | None = None
    sampler: str | None = None


def normal_sampler(n: int, nz: int, g, temperature: float = 1.0):
    """The paper's prior as an explicit choice of the study's sampler: z ~ N(0, temperature² I),
    (n, nz), from the torch.Generator ``g`` (the release's ``demos.py``). Pass it as
    ``sampler=normal_sampler``; the default is the course's sampler (:func:`fake_codes`)."""
    return float(temperature) * torch.randn(int(n), int(nz), generator=g)


def fake_codes(model, clothing, g, sampler=None, density=None, temperature: float | None = None):
    """(M, nz) float32 codes for M fakes of the clothing types ``clothing`` (M names), drawn from
    the torch.Generator ``g``. ``sampler``: None (default) — the course's sampler,
    :data:`cape_lite.sample.generate.DEFAULT_SAMPLER` (the latent mixture of each fake's clothing
    type at its temperature), falling back to the prior N(0, temperature² I) when the model has no
    latent density (neither ``density`` nor the shipped checkpoint's), exactly as ``dress()`` does;
    'gmm' or 'prior' by name; or a callable f(n, nz, torch.Generator) → (n, nz), e.g.
    :func:`normal_sampler`. The mixture's draws are those of ``dress(..., n=1, generator=g)`` for
    the same poses' types and seed. ``temperature`` None: the default sampler's (ignored by a
    callable). Returns (codes, the sampler used: 'gmm', 'prior' or the callable's name)."""
    from ..sample.generate import _mixture_codes, resolve_sampler
    clothing = list(clothing)
    nz = model.config.nz
    if callable(sampler):
        z = torch.as_tensor(sampler(len(clothing), nz, g), dtype=torch.float32)
        if tuple(z.shape) != (len(clothing), nz):
            raise ValueError(f"sampler must return ({len(clothing)}, {nz}) codes, got {tuple(z.shape)}")
        return z, getattr(sampler, "__name__", "custom")
    try:
        sampler, temperature = resolve_sampler(sampler, temperature, model, density)
    except ValueError as e:
        raise ValueError(f"{e} (or a callable f(n, nz, generator) → (n, nz) codes)") from None
    if sampler == "gmm":
        return _mixture_codes(model, density, clothing, len(clothing), 1, g, temperature), "gmm"
    return normal_sampler(len(clothing), nz, g, temperature), "prior"


def pair_fields(data, frames, case: str = "varied_pose", generator="cape", model=None, temperature: float | None = None,
                seed: int = 0, sampler=None, density=None) -> StudyFields:
    """Real frames of ``data`` and one generated field each under the same pose (the frame's
    own, or the A-pose for ``case='a_pose'``), shape and clothing type. ``generator``: 'cape'
    (``model`` or the shipped generator, z from ``sampler``) or a callable
    f(pose (M,72) tensor, clothing names, torch.Generator) → (M, N, 3). ``sampler``: None (the
    course's sampler, :data:`~cape_lite.sample.generate.DEFAULT_SAMPLER`: the latent mixture of
    each frame's type, or the prior for a model without one; ``density`` a
    :class:`~cape_lite.nn.latent.LatentDensity` for a model that is not the shipped one), 'gmm',
    'prior', or f(n, nz, torch.Generator) → (n, nz) codes such as :func:`normal_sampler`
    (:func:`fake_codes`). The codes are in the result's ``z`` and the sampler's name in ``sampler``."""
    frames = np.asarray(frames, dtype=np.int64)
    clo = [CLOTHING_TYPES[int(i)] for i in np.asarray(data.clo_label)[frames].argmax(1)]
    pose = torch.as_tensor(np.asarray(data.pose)[frames], dtype=torch.float32).reshape(len(frames), 72)
    if case == "a_pose":
        pose = named_pose("a-pose", batch=len(frames))
    elif case != "varied_pose":
        raise ValueError(f"case must be 'varied_pose' or 'a_pose', got {case!r}")
    g = torch.Generator().manual_seed(int(seed))
    z, used = None, None
    if generator == "cape":
        if model is None:
            model = load_pretrained()[0]
        z, used = fake_codes(model, clo, g, sampler=sampler, density=density, temperature=temperature)
        p = next(model.parameters())
        with torch.no_grad():
            fake = model.decode(z.to(p), pose_condition(pose.double()).to(p), clothing_one_hot(clo).to(p)).double().cpu().numpy()
        fake = fake * clothed_region_mask(load_body_cached(model.config.body))[:, None]
        z = z.numpy().astype(np.float64)
    else:
        fake = np.asarray(generator(pose, clo, g), dtype=np.float64)
    real = np.asarray(data.disp)[frames].astype(np.float64)
    return StudyFields(real, fake, pose.numpy().astype(np.float64), np.asarray(data.betas)[frames].astype(np.float64), clo,
                       frames, [case] * len(frames), z, used)


def catch_field(real_disp, noise_m: float = 0.015, seed: int = 0) -> np.ndarray:
    """An obviously broken fake: a real field with i.i.d. Gaussian noise of ``noise_m`` metres
    per coordinate (a crumpled, spiky surface no one should take for real)."""
    rng = np.random.default_rng(seed)
    return np.asarray(real_disp, dtype=np.float64) + noise_m * rng.standard_normal(np.shape(real_disp))


def catch_garment_field(real_disp, body, seed: int = 0, amplitude: float = 0.045, n_bumps: int = 7,
                        radius: float = 0.07, threshold: float = 0.0025) -> np.ndarray:
    """A catch fake that looks like clothing gone wrong: the real field (N, 3) plus smooth lumps
    and dents along the body's normals, ``n_bumps`` Gaussian bumps of ``radius`` m and peak
    ±``amplitude`` m centred on the real frame's own garment (|D| > ``threshold``) and faded
    out where it is not, so bare skin stays bare and the image stays as smooth (PNG size,
    shading) as a real one. Seeded."""
    from ..mesh.geometry import vertex_normals
    D = np.asarray(real_disp, dtype=np.float64)
    v0 = np.asarray(body.v_template, dtype=np.float64)
    if D.shape != v0.shape:
        raise ValueError(f"catch_garment_field needs a field of the body's shape {v0.shape}, got {D.shape}")
    cloth = np.linalg.norm(D, axis=1) > threshold
    if not cloth.any():
        raise ValueError("catch_garment_field needs a field with some cloth (|D| > threshold)")
    n = vertex_normals(torch.as_tensor(v0 + D)[None], torch.as_tensor(np.asarray(body.faces), dtype=torch.long))[0].numpy()
    rng = np.random.default_rng(seed)
    centres = v0[rng.choice(np.flatnonzero(cloth), size=int(n_bumps), replace=cloth.sum() < n_bumps)]
    signs = rng.choice([-1.0, 1.0], size=int(n_bumps), p=[0.35, 0.65])
    d2 = ((v0[:, None, :] - centres[None]) ** 2).sum(-1)
    s = (signs * np.exp(-d2 / (2 * radius ** 2))).sum(1)
    # fade out off the garment: the share of cloth among nearby vertices (a soft mask, no seam)
    near = np.exp(-((v0[:, None, :] - v0[None, cloth][:, ::max(1, int(cloth.sum()) // 400)]) ** 2).sum(-1) / (2 * 0.02 ** 2))
    fade = np.clip(near.sum(1) / max(near.sum(1).max(), 1e-12) * 4, 0, 1)
    return D + (amplitude * np.clip(s, -1.2, 1.2) * fade)[:, None] * n


def _shipped_info():
    return load_pretrained()[1]


def _posed(body, betas, pose, disp):
    with torch.no_grad():
        b = torch.as_tensor(betas, dtype=body.dtype)[None]
        p = torch.as_tensor(pose, dtype=body.dtype)[None]
        d = torch.as_tensor(disp, dtype=body.dtype)[None]
        return body(b, p, displacements=d).vertices[0].numpy(), body(b, p).vertices[0].numpy()


def study_size(sc, n_pairs: int | None = None, raters_per_pair: int | None = None, n_raters: int | None = None,
               tokens=None) -> dict:
    """A study's size from a :class:`~cape_lite.config.StudyConfig` and overrides, checked before
    anything is loaded or rendered: ``n_pairs`` test pairs split between test case 1 (varied
    poses) and test case 2 (A-pose, a multiple of the 4 clothing types) in the profile's ratio;
    ``raters_per_pair`` (≥ 1); ``n_raters`` (default: the fewest that see every pair
    ``raters_per_pair`` times). Both given (and the profile's trials per rater unset): each
    rater sees n_pairs · raters_per_pair / n_raters test pairs (e.g. course, 30 raters, 5 per
    pair: 4 test pairs each, plus every practice and catch pair). Raises :class:`~cape_lite.study.plan.PlanError` naming the
    counts that would work (every pair seen equally often: n_raters · trials per rater a
    multiple of the pairs)."""
    from .plan import PlanError
    for name, v in (("n_pairs", n_pairs), ("raters_per_pair", raters_per_pair), ("n_raters", n_raters)):
        if v is not None and (not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1):
            raise PlanError(f"{name} must be a whole number ≥ 1, got {v!r}")
    vp, apt = int(sc.varied_pairs), int(sc.apose_per_type)
    if n_pairs is not None:
        nt = len(CLOTHING_TYPES)
        apt = int(round(n_pairs * (nt * apt) / max(vp + nt * apt, 1) / nt)) if apt else 0
        vp = int(n_pairs) - nt * apt
        if vp < 1:
            apt, vp = (int(n_pairs) - 1) // nt, int(n_pairs) - nt * ((int(n_pairs) - 1) // nt)
    n = vp + len(CLOTHING_TYPES) * apt
    rpp = int(sc.raters_per_pair if raters_per_pair is None else raters_per_pair)
    k = n if sc.trials_per_rater is None else min(int(sc.trials_per_rater), n)
    if tokens is not None and n_raters is None:
        n_raters = len(list(tokens))
    tpr = sc.trials_per_rater
    if raters_per_pair is not None and n_raters is not None and sc.trials_per_rater is None:
        # a class of a given size, each pair seen by raters_per_pair of them: each rater gets
        # n · raters_per_pair / n_raters of the test pairs (every pair seen equally often)
        if n_raters < rpp:
            raise PlanError(f"{rpp} raters per pair need ≥ {rpp} raters, got {n_raters}")
        if (n * rpp) % n_raters:
            ok = [r for r in range(rpp, n * rpp + 1) if (n * rpp) % r == 0]
            near = sorted(ok, key=lambda r: abs(r - n_raters))[:3]
            raise PlanError(f"{n} test pairs × {rpp} raters each cannot be shared equally by {n_raters} raters "
                            f"(n_raters must divide {n * rpp}): take --raters {' or '.join(map(str, sorted(near)))}, "
                            f"or another --pairs / --raters-per-pair")
        k = tpr = n * rpp // n_raters
    need = -(-n * rpp // k)
    if n_raters is None:
        n_raters = need
        while (n_raters * k) % n:
            n_raters += 1
    if n_raters < need:
        raise PlanError(f"{n} test pairs × {rpp} raters each at {k} trials per rater need ≥ {need} raters, got {n_raters} "
                        f"(ask for --raters {need} or more, fewer --raters-per-pair, or fewer --pairs)")
    if (n_raters * k) % n:
        ok = [r for r in range(need, need + n + 1) if (r * k) % n == 0][:3]
        raise PlanError(f"{n_raters} raters × {k} trials each do not see the {n} test pairs equally often "
                        f"(n_raters · trials per rater must be a multiple of {n}); balanced counts: {ok}")
    return {"varied_pairs": vp, "apose_per_type": apt, "n_test": n, "raters_per_pair": rpp, "trials_per_rater": tpr,
            "n_raters": int(n_raters), "each_pair_seen": n_raters * k // n}


def make_study(out_dir, profile=None, data=None, model=None, seed: int = 0, n_raters: int | None = None,
               tokens=None, overwrite: bool = False, progress: bool = True, sampler=None, settings: RenderSettings | None = None,
               n_pairs: int | None = None, raters_per_pair: int | None = None, density=None) -> Store:
    """Build a study in ``out_dir``: ``renders/`` (PNGs), ``plan.json``, ``study.sqlite`` and
    ``admin_key.txt``; sizes from the profile's :class:`~cape_lite.config.StudyConfig`.

    Test case 1 (``varied_pose``): held-out ``shortlong`` frames in their own poses against
    CAPE samples under the same pose, shape and type. Test case 2 (``a_pose``): held-out frames
    of each type, both real and fake shown in the A-pose (the real field, learned in canonical
    pose, re-posed; the fake decoded under the A-pose). Practice pairs: more held-out frames
    (with feedback); catch pairs: a real frame against itself gone wrong (:func:`catch_garment_field`).
    ``sampler``: the fakes' codes (:func:`pair_fields`; default the course's sampler,
    :data:`~cape_lite.sample.generate.DEFAULT_SAMPLER`: the latent mixture, or the prior N(0, I) for a model
    without one; ``sampler=normal_sampler`` draws N(0, I)); ``density``: the mixture of a non-shipped ``model``;
    ``settings``: the renders (default grey at the profile's size); ``n_pairs`` /
    ``raters_per_pair``: override the profile's test pairs (split between the cases as the
    profile does) and raters per pair (checked by :func:`study_size`).
    Data default: :func:`generator_data` (the shipped generator's own training data when cached,
    else the profile's SynthCAPE; ``ci``: the shipped sample)."""
    from tqdm.auto import tqdm
    prof = get_profile(profile)
    size = study_size(prof.study, n_pairs=n_pairs, raters_per_pair=raters_per_pair, n_raters=n_raters, tokens=tokens)
    sc = prof.study
    out_dir = Path(out_dir)
    if (out_dir / "study.sqlite").exists() and not overwrite:  # refuse before minutes of rendering
        raise FileExistsError(f"{out_dir / 'study.sqlite'} exists; pass overwrite=True (--overwrite) to replace it")
    if data is None:
        data = generator_data(None if model is not None else _shipped_info(), prof, progress)[0]
    body = load_body_cached(data.meta["body"]["name"])
    held = heldout_frames(data)
    clo = np.asarray(data.clo_label)[held].argmax(1)
    rng = np.random.default_rng(seed)
    sl = held[clo == CLOTHING_TYPES.index("shortlong")]
    if len(sl) < size["varied_pairs"]:
        raise ValueError(f"test case 1 needs {size['varied_pairs']} held-out shortlong frames, the data has {len(sl)}: "
                         f"ask for fewer pairs (at most {len(sl) + 4 * min(int((clo == t).sum()) for t in range(4))})")
    short = [CLOTHING_TYPES[t] for t in range(len(CLOTHING_TYPES)) if (clo == t).sum() < size["apose_per_type"]]
    if short:
        raise ValueError(f"test case 2 needs {size['apose_per_type']} held-out frames of each type; too few of {short}")
    pick1 = rng.choice(sl, size=size["varied_pairs"], replace=False)
    pick2 = np.concatenate([rng.choice(held[clo == t], size=size["apose_per_type"], replace=False)
                            for t in range(len(CLOTHING_TYPES))]).astype(np.int64)
    rest = np.setdiff1d(held, pick1)
    pick_p = rng.choice(rest, size=min(sc.practice, len(rest)), replace=False)
    pick_c = rng.choice(held, size=min(sc.catch, len(held)), replace=False)
    # the plan checked on placeholders before anything is rendered (raters, tokens, balance)
    _dry = [Item(f"x{i}{s}", "real" if s == "r" else "cape", "shortlong") for i in range(len(pick1) + len(pick2) + len(pick_p) + len(pick_c)) for s in "rf"]
    _pairs = [{"real": f"x{i}r", "fake": f"x{i}f", "clothing": "shortlong", "trial_id": f"x{i}"} for i in range(len(_dry) // 2)]
    n1 = len(pick1) + len(pick2)
    make_plan(_dry, _pairs[:n1], n_raters=size["n_raters"], raters_per_pair=size["raters_per_pair"],
              trials_per_rater=size["trials_per_rater"], practice=_pairs[n1:n1 + len(pick_p)], catch=_pairs[n1 + len(pick_p):],
              seed=seed, tokens=tokens, balanced=True)
    kw = dict(model=model, sampler=sampler, density=density)
    sets = [("varied_pose", "test", pair_fields(data, pick1, "varied_pose", seed=seed, **kw)),
            ("a_pose", "test", pair_fields(data, pick2, "a_pose", seed=seed + 1, **kw)),
            ("practice", "practice", pair_fields(data, pick_p, "varied_pose", seed=seed + 2, **kw))]
    cf = pair_fields(data, pick_c, "varied_pose", seed=seed + 3, **kw)
    cf.fake = np.stack([catch_garment_field(cf.real[m], body, seed=seed + 4 + m) for m in range(len(pick_c))]) if len(pick_c) else cf.fake
    sets.append(("catch", "catch", cf))
    renders = out_dir / "renders"
    settings = RenderSettings(size=tuple(sc.render_size)) if settings is None else settings
    items, groups = {}, {"test": [], "practice": [], "catch": []}
    total = sum(len(f.frame) for _, _, f in sets)
    bar = tqdm(total=2 * total, desc="study renders", disable=not progress)
    for case, kind, f in sets:
        for m in range(len(f.frame)):
            real_v, bare = _posed(body, f.betas[m], f.pose[m], f.real[m])
            fake_v, _ = _posed(body, f.betas[m], f.pose[m], f.fake[m])
            cam = study_camera(bare, settings)
            rgb = pair_colours(body, f.real[m], f.fake[m]) if settings.garment_colours else None
            rid, fid = f"{case}-{m:03d}-real", f"{case}-{m:03d}-fake"
            items[rid] = Item(rid, "real", f.clothing[m], render_study_image(real_v, body.faces, cam, renders, settings, rgb),
                              {"frame": int(f.frame[m]), "case": case})
            bar.update()
            src = "catch" if kind == "catch" else "cape"
            items[fid] = Item(fid, src, f.clothing[m], render_study_image(fake_v, body.faces, cam, renders, settings, rgb),
                              {"frame": int(f.frame[m]), "case": case, "seed": seed})
            bar.update()
            groups[kind].append({"real": rid, "fake": fid, "clothing": f.clothing[m], "case": case,
                                 "trial_id": f"{kind[0]}-{case}-{m:03d}"})
    bar.close()
    plan = make_plan(list(items.values()), groups["test"], n_raters=size["n_raters"], raters_per_pair=size["raters_per_pair"],
                     trials_per_rater=size["trials_per_rater"], balanced=True, practice=groups["practice"], catch=groups["catch"], seed=seed,
                     name=f"cape-{prof.name}", tokens=tokens)
    atomic_write_bytes(out_dir / "plan.json", plan.to_json().encode())
    store = Store.create(out_dir / "study.sqlite", plan, overwrite=overwrite)
    key_path = out_dir / "admin_key.txt"
    atomic_write_bytes(key_path, (store.meta("admin_key") + "\n").encode())
    key_path.chmod(0o600)
    return store
