"""The real-data walk-through (scripts/real_data_end_to_end.py) on fabricated stand-ins: an
SMPL-format pickle of 6890 vertices and a mini dataset in CAPE's raw layout → pack_cape_raw →
mesh sampling of that topology → training → Table 2 → dress."""
import importlib.util
import pickle
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "real_data_end_to_end.py"


@pytest.fixture(scope="module")
def e2e():
    spec = importlib.util.spec_from_file_location("real_data_end_to_end", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_fabricated_smpl_pickle_has_smpl_format(e2e, tmp_path):
    path = e2e.fabricate_smpl_pickle(tmp_path / "SMPL_FAKE.pkl")
    d = pickle.loads(path.read_bytes())
    assert d["v_template"].shape == (6890, 3) and d["f"].shape == (13776, 3)
    assert d["shapedirs"].shape == (6890, 3, 10) and d["posedirs"].shape == (6890, 3, 207)
    assert d["J_regressor"].shape == (24, 6890) and d["weights"].shape == (6890, 24)
    np.testing.assert_allclose(d["weights"].sum(1), 1, atol=1e-6)
    assert "part_labels" not in d                      # as a real SMPL file: derived on loading
    assert d["f"].max() == 6889 and len(np.unique(d["f"])) == 6890   # every vertex on a face


@pytest.mark.slow   # packs, trains and evaluates on the real-data path: ~7 s of one core, so not in the everyday loop
def test_real_data_path_end_to_end(e2e, tmp_path):
    from cape_lite.body.smpl import PART_NAMES, load_body
    smpl = e2e.fabricate_smpl_pickle(tmp_path / "fab" / "SMPL_FAKE.pkl")
    ref = load_body(e2e.prepare_body(smpl, tmp_path / "fab"), dtype="float64")
    # part labels from the skinning weights: every part present, hands and feet far from the torso
    assert set(np.unique(ref.part_labels)) == set(range(len(PART_NAMES)))
    # two motions per outfit besides the held-out punch: CAPE's test split holds out one of each outfit's
    cape = e2e.fabricate_cape_root(tmp_path / "fab" / "cape", ref, motions=("hips", "squats", "punch"), frames=2)
    res = e2e.run(smpl, cape, tmp_path / "out", profile="ci", max_steps=2, log=lambda *a: None)
    assert res["num_vertices"] == 6890 and res["sampling_sizes"][0] == 6890
    assert set(res["conventions"]) == {"release"}      # detected from the frames' v_posed
    assert res["steps"] == 2 and Path(res["checkpoint"]).exists()
    names = {(r["name"], r["split"]) for r in res["rows"]}
    assert names == {(m, s) for m in ("PCA", "CAPE") for s in ("test", "unseen_pose")}
    assert all(np.isfinite(r["mean"]) and r["mean"] > 0 for r in res["rows"])
    assert res["dressed_shape"] == [2, 6890, 3] and res["dressed_finite"]
    # the packed displacements are what the frames were built from (release convention: no B_P)
    from cape_lite.data import datasets
    body = load_body(res["body"])
    d = datasets.load(res["packed"], body)
    f0 = sorted((cape / "sequences").rglob("*.npz"))[0]
    minimal = np.load(cape / "minimal_body_shape" / f0.parent.parent.name / f"{f0.parent.parent.name}_minimal.npy")
    with np.load(f0) as z:
        D = z["v_cano"] - minimal
    assert np.abs(d.disp - D[None].astype(np.float32)).reshape(len(d), -1).max(1).min() < 1e-5
