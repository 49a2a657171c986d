"""``python -m cape_lite demo``: the open body in several shapes and poses, then dressed by the
shipped CAPE generator (several samples of each of the 4 clothing types in a few poses), as
PNG + OBJ."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ._io import atomic_write_bytes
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


def run_dressing(out, seed=0, model=None, temperature: float = DRESS_TEMPERATURE, density=None) -> list[Path]:
    """Dress the model's body (the shipped generator's is ``openbody-2k``) with DRESS_SAMPLES codes
    for every clothing type, in each of DRESS_POSES: one picture per clothing type (rows of the same
    z across poses: the same outfit moving), one OBJ per mesh. The codes come from the type's latent
    mixture (``density``; by default the one the shipped checkpoint carries, the paper's Sec. 6.2
    sampling), or from N(0, temperature² I) when there is none."""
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
    for clothing in CLOTHING_TYPES:
        z = density.sample(DRESS_SAMPLES, clothing, seed=rng) if density is not None else \
            temperature * torch.randn(DRESS_SAMPLES, model.config.nz, generator=g)
        meshes, rgb, titles = [], [], []
        for k in range(DRESS_SAMPLES):
            d = dress(body, torch.zeros(10), poses, clothing, z=z[k], model=model)
            for p, v, disp in zip(DRESS_POSES, d.vertices, d.disp):
                written.append(write_obj(out / f"{clothing}_z{k}_{p}.obj", v.numpy(), faces))
                meshes.append(v.numpy())
                rgb.append(clothing_rgb(body.part_labels, disp))
                titles.append(f"{clothing} · z{k} · {p}")
        png = out / f"{clothing}.png"
        render_meshes(meshes, faces, titles=titles, rgb=rgb, view="three-quarter",
                      window_size=(270 * len(meshes), 460), path=png)
        written.append(png)
    return written
