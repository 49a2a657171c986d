"""``python -m cape_lite demo``: the open body in several shapes and poses, then dressed by the
shipped CAPE generator (several samples of each of the 4 clothing types in a few poses), as
PNG + OBJ."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ._io import atomic_write_bytes, write_csv_rows
from .body.smpl import load_body
from .body.poses import named_pose
from .viz import render_meshes, clothing_rgb
from .data.clothing import CLOTHING_TYPES
from .sample.generate import dress, load_pretrained

SHAPES = {"average": [0.0], "tall": [2.0], "short-heavy": [-1.5, 0.0, 2.0], "slender": [0.5, 0.0, -1.5]}
POSES = ["a-pose", "walk", "squat", "boxer", "arms-up"]
DRESS_POSES = ["a-pose", "walk", "arms-up"]
DRESS_SAMPLES = 3
#: z ~ N(0, T² I) for the demo's outfits when the model has no latent mixture: at T = 1 (the paper's
#: prior) a sizeable share of samples wear another clothing type's lengths (notebook 05 measures it)
DRESS_TEMPERATURE = 0.5


def write_obj(path, vertices, faces) -> Path:
    """Write a triangle mesh as Wavefront OBJ (through trimesh), atomically."""
    import trimesh
    data = trimesh.exchange.obj.export_obj(trimesh.Trimesh(vertices, faces, process=False), include_normals=True)
    return atomic_write_bytes(path, data.encode())


def run_demo(out="demo_out", body_name="openbody-7k", seed=0, dress: bool = True) -> list[Path]:
    """Render every demo shape in every demo pose. One picture per pose shows all shapes side by
    side at one scale, standing on one floor, so that shape differences (height!) are visible."""
    torch.manual_seed(seed)
    out = Path(out)
    body = load_body(body_name)
    written = []
    faces = body.faces.numpy()
    betas = torch.zeros(len(SHAPES), body.num_betas)
    for i, b in enumerate(SHAPES.values()):
        betas[i, :len(b)] = torch.tensor(b)
    for p in POSES:
        with torch.no_grad():
            verts = body(betas, named_pose(p).repeat(len(SHAPES), 1)).vertices
        verts[..., 1] -= verts[..., 1].amin(dim=1, keepdim=True)  # stand each body on the floor y = 0
        for shape, v in zip(SHAPES, verts):
            written.append(write_obj(out / f"{shape}_{p}.obj", v.numpy(), faces))
        png = out / f"{p}.png"
        render_meshes(list(verts.numpy()), faces, titles=[f"{shape} · {p}" for shape in SHAPES],
                      view="three-quarter", window_size=(300 * len(SHAPES), 480), path=png)
        written.append(png)
    if dress:
        written += run_dressing(out / "dressed", seed=seed)
    return written


def picture_regions(body, profile=None) -> dict:
    """The type regions the demo scores its pictures on: :func:`cape_lite.sample.measures.cached_regions`
    at the profile's measure seed and size (``SampleConfig.measure_seed`` / ``measure_garments``),
    draped on SynthCAPE's simulation body — read from the cache when the measures ran before."""
    from .config import get_profile
    from .body.smpl import load_body_cached
    from .data.synthcape import SynthSpec
    from .sample.measures import cached_regions
    prof = get_profile(profile)
    sc = prof.sample
    sim = load_body_cached(SynthSpec.from_profile(prof.name).sim_body)
    return cached_regions(body, n_per_type=sc.measure_garments, seed=sc.measure_seed, sim_body=sim)


def picture_numbers(disps, regions) -> list[dict]:
    """Type control of the demo's pictures: per (clothing, pose) column of ``disps`` ({(clothing,
    pose): (samples, N, 3) canonical D}) the share of the type's always-bare vertices painted as
    cloth (|D| > 2.5 mm, ``clothing_rgb``'s threshold) and of its always-covered ones left as skin
    (``measures.control_numbers`` on ``regions``). Rows {'clothing', 'pose', 'samples',
    'painted_pct', 'holes_pct', 'bare_mm'}."""
    from .sample.measures import control_numbers
    rows = []
    for (clothing, pose), d in disps.items():
        rows.append({"clothing": clothing, "pose": pose, "samples": len(d),
                     **control_numbers(np.asarray(d, np.float64), regions[clothing])})
    return rows


def print_picture_numbers(rows, file=None) -> None:
    """The demo's table: painted % / holes % per clothing type (rows) × pose (columns)."""
    poses = list(dict.fromkeys(r["pose"] for r in rows))
    at = {(r["clothing"], r["pose"]): r for r in rows}
    n = rows[0]["samples"] if rows else 0
    print(f"the dressed pictures, per type × pose column ({n} samples each): painted % (always-bare skin drawn as "
          "cloth) / holes % (always-covered body drawn as skin)", file=file)
    print(f"{'':12s}" + "".join(f"{p:>18s}" for p in poses), file=file)
    for c in dict.fromkeys(r["clothing"] for r in rows):
        cells = [f"{at[c, p]['painted_pct']:6.1f} / {at[c, p]['holes_pct']:4.1f}" if (c, p) in at else "—" for p in poses]
        print(f"{c:12s}" + "".join(f"{x:>18s}" for x in cells), file=file)


def run_dressing(out, seed=0, model=None, temperature: float = DRESS_TEMPERATURE, density=None, regions=None,
                 measure: bool = True) -> list[Path]:
    """Dress the model's body (the shipped generator's is ``openbody-2k``) with DRESS_SAMPLES codes
    for every clothing type, in each of DRESS_POSES: one picture per clothing type (rows of the same
    z across poses: the same outfit moving), one OBJ per mesh. The codes come from the type's latent
    mixture (``density``; by default the one the shipped checkpoint carries, the paper's Sec. 6.2
    sampling), or from N(0, temperature² I) when there is none. With ``measure`` (default), prints
    the pictures' painted % / holes % per type × pose (:func:`picture_numbers` on ``regions``,
    default :func:`picture_regions`) and writes them to ``out/measures.csv``."""
    out = Path(out)
    if model is None:
        model, info = load_pretrained()
        density = info.get("latent_density") if density is None else density
    rng = np.random.default_rng(seed)
    body = load_body(model.config.body)
    faces = body.faces.numpy()
    g = torch.Generator().manual_seed(seed)
    poses = torch.cat([named_pose(p) for p in DRESS_POSES])
    written = []
    disps = {}
    for clothing in CLOTHING_TYPES:
        z = density.sample(DRESS_SAMPLES, clothing, seed=rng) if density is not None else \
            temperature * torch.randn(DRESS_SAMPLES, model.config.nz, generator=g)
        meshes, rgb, titles = [], [], []
        for k in range(DRESS_SAMPLES):
            d = dress(body, torch.zeros(10), poses, clothing, z=z[k], model=model)
            for p, disp in zip(DRESS_POSES, d.disp):
                disps.setdefault((clothing, p), []).append(disp.double().numpy())
            for p, v, disp in zip(DRESS_POSES, d.vertices, d.disp):
                written.append(write_obj(out / f"{clothing}_z{k}_{p}.obj", v.numpy(), faces))
                meshes.append(v.numpy())
                rgb.append(clothing_rgb(body.part_labels, disp))
                titles.append(f"{clothing} · z{k} · {p}")
        png = out / f"{clothing}.png"
        render_meshes(meshes, faces, titles=titles, rgb=rgb, view="three-quarter",
                      window_size=(270 * len(meshes), 460), path=png)
        written.append(png)
    if measure:
        rows = picture_numbers({k: np.stack(v) for k, v in disps.items()},
                               regions if regions is not None else picture_regions(body))
        print_picture_numbers(rows)
        written.append(write_csv_rows(out / "measures.csv", rows))
    return written
