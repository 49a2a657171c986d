"""The demo's dressing part writes one picture per clothing type and one OBJ per mesh, and prints
the painted / holes numbers of its own pictures (per type × pose column) on the measures' regions."""
import csv

import numpy as np
import torch
import trimesh

from cape_lite.demo import DRESS_POSES, DRESS_SAMPLES, picture_numbers, run_dressing
from cape_lite.nn.model import CAPE, model_config
from cape_lite.data.clothing import CLOTHING_TYPES


def _regions(n):
    """Half the vertices always bare, the other half always covered, for every type."""
    bare = np.zeros(n, bool)
    bare[::2] = True
    return {t: {"bare": bare, "covered": ~bare} for t in CLOTHING_TYPES}


def test_dressing_writes_pictures_and_meshes_and_prints_their_numbers(tmp_path, capsys):
    torch.manual_seed(0)
    m = CAPE(model_config("ci")).eval()
    written = run_dressing(tmp_path, model=m, regions=_regions(m.num_vertices))
    pngs = sorted(p.name for p in written if p.suffix == ".png")
    objs = [p for p in written if p.suffix == ".obj"]
    assert pngs == sorted(f"{o}.png" for o in CLOTHING_TYPES)
    assert len(objs) == len(CLOTHING_TYPES) * DRESS_SAMPLES * len(DRESS_POSES)
    mesh = trimesh.load(objs[0], process=False)
    assert mesh.vertices.shape == (m.num_vertices, 3) and np.isfinite(mesh.vertices).all()
    from PIL import Image
    img = np.asarray(Image.open(tmp_path / "shortlong.png").convert("L"))
    assert img.std() > 5  # not a blank picture
    out = capsys.readouterr().out
    assert "painted %" in out and all(t in out for t in CLOTHING_TYPES) and all(p in out for p in DRESS_POSES)
    rows = list(csv.DictReader(open(tmp_path / "measures.csv")))
    assert len(rows) == len(CLOTHING_TYPES) * len(DRESS_POSES) and {r["samples"] for r in rows} == {str(DRESS_SAMPLES)}
    assert all(0 <= float(r["painted_pct"]) <= 100 and 0 <= float(r["holes_pct"]) <= 100 for r in rows)


def test_the_pictures_numbers_on_known_fields():
    n = 10
    reg = _regions(n)
    cloth = np.zeros((2, n, 3))
    cloth[..., 2] = 0.005                      # 5 mm everywhere: every bare vertex painted, no holes
    rows = picture_numbers({("shortlong", "a-pose"): cloth, ("longlong", "arms-up"): np.zeros((2, n, 3))}, reg)
    assert rows[0] == {"clothing": "shortlong", "pose": "a-pose", "samples": 2, "painted_pct": 100.0, "holes_pct": 0.0,
                       "bare_mm": 5.0}
    assert rows[1]["painted_pct"] == 0.0 and rows[1]["holes_pct"] == 100.0
