"""The demo's dressing part writes one picture per clothing type and one OBJ per mesh."""
import numpy as np
import torch
import trimesh

from cape_lite.demo import DRESS_POSES, DRESS_SAMPLES, run_dressing
from cape_lite.nn.model import CAPE, model_config
from cape_lite.data.clothing import CLOTHING_TYPES


def test_dressing_writes_pictures_and_meshes(tmp_path):
    torch.manual_seed(0)
    m = CAPE(model_config("ci")).eval()
    written = run_dressing(tmp_path, model=m)
    pngs = sorted(p.name for p in written if p.suffix == ".png")
    objs = [p for p in written if p.suffix == ".obj"]
    assert pngs == sorted(f"{o}.png" for o in CLOTHING_TYPES)
    assert len(objs) == len(CLOTHING_TYPES) * DRESS_SAMPLES * len(DRESS_POSES)
    mesh = trimesh.load(objs[0], process=False)
    assert mesh.vertices.shape == (m.num_vertices, 3) and np.isfinite(mesh.vertices).all()
    from PIL import Image
    img = np.asarray(Image.open(tmp_path / "shortlong.png").convert("L"))
    assert img.std() > 5  # not a blank picture
