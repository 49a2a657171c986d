"""Building a study from data and a generator: the real and fake displacement fields under the
same pose, shape and clothing type, their renders, the plan and the database.
Taught in ``notebooks/07_user_study.ipynb``.

Renders: one camera, light and material for real and fake. The camera is set from the
*minimally-clothed* body of the pair (identical for both), so neither image is framed by its
own clothing; the material is matte with smooth shading and a fixed key + fill light, so folds
show as shading. Garments are coloured as in the course's other pictures (shirt blue, trousers
green, skin elsewhere), and both images of a pair get the *same* colouring — from where either
field is cloth — so a colour boundary cannot tell the real one from the fake. Each PNG is named by the sha256 of what it shows (vertices,
faces, camera, settings) and written once: a rebuilt study reuses its renders.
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
from ..sample.generate import find_training_data, load_pretrained

__all__ = ["RenderSettings", "study_camera", "render_study_image", "pair_colours", "pair_fields", "make_study", "StudyFields",
           "catch_field", "heldout_frames", "generator_data"]

RENDER_VERSION = 2  # 2: garment colours
GREY = (0.72, 0.72, 0.72)


@dataclass(frozen=True)
class RenderSettings:
    size: tuple = (360, 540)       # width, height
    view: tuple = (0.0, 0.0, 1.0)  # camera direction from the target (front)
    view_angle: float = 30.0
    color: tuple = GREY
    specular: float = 0.25
    ambient: float = 0.12
    garment_colours: bool = True   # False: every vertex in ``color`` (grey clay)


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
    ``case`` (M,) 'varied_pose' or 'a_pose'."""

    real: np.ndarray
    fake: np.ndarray
    pose: np.ndarray
    betas: np.ndarray
    clothing: list
    frame: np.ndarray
    case: list


def pair_fields(data, frames, case: str = "varied_pose", generator="cape", model=None, temperature: float = 1.0,
                seed: int = 0) -> StudyFields:
    """Real frames of ``data`` and one generated field each under the same pose (the frame's
    own, or the A-pose for ``case='a_pose'``), shape and clothing type. ``generator``: 'cape'
    (``model`` or the shipped generator, z ~ N(0, temperature² I)) or a callable
    f(pose (M,72) tensor, clothing names, torch.Generator) → (M, N, 3)."""
    frames = np.asarray(frames, dtype=np.int64)
    clo = [CLOTHING_TYPES[int(i)] for i in np.asarray(data.clo_label)[frames].argmax(1)]
    pose = torch.as_tensor(np.asarray(data.pose)[frames], dtype=torch.float32).reshape(len(frames), 72)
    if case == "a_pose":
        pose = named_pose("a-pose", batch=len(frames))
    elif case != "varied_pose":
        raise ValueError(f"case must be 'varied_pose' or 'a_pose', got {case!r}")
    g = torch.Generator().manual_seed(int(seed))
    if generator == "cape":
        if model is None:
            model = load_pretrained()[0]
        z = float(temperature) * torch.randn(len(frames), model.config.nz, generator=g)
        p = next(model.parameters())
        with torch.no_grad():
            fake = model.decode(z.to(p), pose_condition(pose.double()).to(p), clothing_one_hot(clo).to(p)).double().cpu().numpy()
        fake = fake * clothed_region_mask(load_body_cached(model.config.body))[:, None]
    else:
        fake = np.asarray(generator(pose, clo, g), dtype=np.float64)
    real = np.asarray(data.disp)[frames].astype(np.float64)
    return StudyFields(real, fake, pose.numpy().astype(np.float64), np.asarray(data.betas)[frames].astype(np.float64), clo,
                       frames, [case] * len(frames))


def catch_field(real_disp, noise_m: float = 0.015, seed: int = 0) -> np.ndarray:
    """An obviously broken fake: a real field with i.i.d. Gaussian noise of ``noise_m`` metres
    per coordinate (a crumpled, spiky surface no one should take for real)."""
    rng = np.random.default_rng(seed)
    return np.asarray(real_disp, dtype=np.float64) + noise_m * rng.standard_normal(np.shape(real_disp))


def _shipped_info():
    return load_pretrained()[1]


def _posed(body, betas, pose, disp):
    with torch.no_grad():
        b = torch.as_tensor(betas, dtype=body.dtype)[None]
        p = torch.as_tensor(pose, dtype=body.dtype)[None]
        d = torch.as_tensor(disp, dtype=body.dtype)[None]
        return body(b, p, displacements=d).vertices[0].numpy(), body(b, p).vertices[0].numpy()


def make_study(out_dir, profile=None, data=None, model=None, seed: int = 0, n_raters: int | None = None,
               tokens=None, overwrite: bool = False, progress: bool = True) -> Store:
    """Build a study in ``out_dir``: ``renders/`` (PNGs), ``plan.json``, ``study.sqlite`` and
    ``admin_key.txt``; sizes from the profile's :class:`~cape_lite.config.StudyConfig`.

    Test case 1 (``varied_pose``): held-out ``shortlong`` frames in their own poses against
    CAPE samples under the same pose, shape and type. Test case 2 (``a_pose``): held-out frames
    of each type, both real and fake shown in the A-pose (the real field, learned in canonical
    pose, re-posed; the fake decoded under the A-pose). Practice pairs: more held-out frames
    (with feedback); catch pairs: a real frame against itself with noise (:func:`catch_field`).
    Data default: :func:`generator_data` (the shipped generator's own training data when cached,
    else the profile's SynthCAPE; ``ci``: the shipped sample)."""
    from tqdm.auto import tqdm
    prof = get_profile(profile)
    sc = prof.study
    out_dir = Path(out_dir)
    if data is None:
        data = generator_data(None if model is not None else _shipped_info(), prof, progress)[0]
    body = load_body_cached(data.meta["body"]["name"])
    held = heldout_frames(data)
    clo = np.asarray(data.clo_label)[held].argmax(1)
    rng = np.random.default_rng(seed)
    sl = held[clo == CLOTHING_TYPES.index("shortlong")]
    if len(sl) == 0:
        raise ValueError("the data has no held-out shortlong frames for test case 1")
    pick1 = rng.choice(sl, size=min(sc.varied_pairs, len(sl)), replace=False)
    pick2 = np.concatenate([rng.choice(held[clo == t], size=min(sc.apose_per_type, int((clo == t).sum())), replace=False)
                            for t in range(len(CLOTHING_TYPES)) if (clo == t).any()])
    rest = np.setdiff1d(held, pick1)
    pick_p = rng.choice(rest, size=min(sc.practice, len(rest)), replace=False)
    pick_c = rng.choice(held, size=min(sc.catch, len(held)), replace=False)
    sets = [("varied_pose", "test", pair_fields(data, pick1, "varied_pose", model=model, seed=seed)),
            ("a_pose", "test", pair_fields(data, pick2, "a_pose", model=model, seed=seed + 1)),
            ("practice", "practice", pair_fields(data, pick_p, "varied_pose", model=model, seed=seed + 2))]
    cf = pair_fields(data, pick_c, "varied_pose", model=model, seed=seed + 3)
    cf.fake = catch_field(cf.real, seed=seed + 4)
    sets.append(("catch", "catch", cf))
    renders = out_dir / "renders"
    settings = RenderSettings(size=tuple(sc.render_size))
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
    plan = make_plan(list(items.values()), groups["test"], n_raters=n_raters, raters_per_pair=sc.raters_per_pair,
                     trials_per_rater=sc.trials_per_rater, practice=groups["practice"], catch=groups["catch"], seed=seed,
                     name=f"cape-{prof.name}", tokens=tokens)
    atomic_write_bytes(out_dir / "plan.json", plan.to_json().encode())
    store = Store.create(out_dir / "study.sqlite", plan, overwrite=overwrite)
    key_path = out_dir / "admin_key.txt"
    atomic_write_bytes(key_path, (store.meta("admin_key") + "\n").encode())
    key_path.chmod(0o600)
    return store
