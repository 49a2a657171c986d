"""A small real build of the open body from anny (runs when the `assets` extra is installed;
CI installs it, so there it runs, it does not skip)."""
import json

import numpy as np
import pytest
import torch

from conftest import require

pytestmark = [pytest.mark.slow]

anny = require("anny", "assets")
require("pymeshlab", "assets")


@pytest.fixture(scope="module")
def tiny_build(tmp_path_factory):
    from cape_lite.body.openbody import BuildParams
    from cape_lite.body.openbody_build import build_open_body
    out = tmp_path_factory.mktemp("body")
    params = BuildParams(n_shapes=40, n_poses=300, levels={"tiny-2k": 2000})
    stats = build_open_body(out, params, log=lambda *a: None)
    return out, stats, params


def test_small_build_gives_a_valid_smpl_format_body(tiny_build):
    from cape_lite import load_body
    out, stats, _ = tiny_build
    body = load_body(out / "tiny-2k.npz", dtype=torch.float64)
    lvl = stats["levels"]["tiny-2k"]
    m = lvl["mesh"]
    assert m["watertight"] and m["edge_manifold"] and m["euler_characteristic"] == 2
    assert m["flipped_faces"] == 0 and m["degenerate_faces"] == 0
    assert lvl["clothed_region_share"] >= 0.55
    assert 1900 <= body.num_vertices <= 2100
    R = body.J_regressor
    assert (R >= 0).all() and torch.allclose(R.sum(1), torch.ones(24, dtype=torch.float64), atol=1e-6)
    pd = lvl["posedirs_fit_heldout"]
    assert pd["lbs_posedirs"]["mean_mm"] < 0.6 * pd["lbs_only"]["mean_mm"]
    assert lvl["joint_regressor_heldout_mm"]["mean"] < 8.0
    assert stats["pca"]["explained_variance"] > 0.99
    meta = body.meta
    assert meta["build_params"]["n_shapes"] == 40 and meta["sources"]["anny"] == anny.__version__
    assert (out / "ATTRIBUTION.md").read_text().count("CC0") >= 1


def test_build_is_deterministic(tiny_build, tmp_path):
    from cape_lite.body.openbody_build import build_open_body
    out, _, params = tiny_build
    build_open_body(tmp_path, params, log=lambda *a: None)
    h = lambda p: json.loads(str(np.load(p)["meta"]))["content_hash"]
    assert h(out / "tiny-2k.npz") == h(tmp_path / "tiny-2k.npz")
