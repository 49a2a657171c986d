"""What CAPE's ``v_cano`` holds: frames fabricated both ways (with a v_posed made by posing them
with SMPL's rule) pack to the same displacements; the switch forces either convention."""
import numpy as np
import pytest

from cape_lite.data import cape_raw, datasets
from cape_lite.body.smpl import load_body_cached
from cape_lite.data.datasets import DatasetError


@pytest.fixture(scope="module")
def body():
    return load_body_cached("openbody-2k")


def _make(root, body, convention, T=2, seed=0):
    """One subject, one sequence; v_posed = SMPL skinning of minimal + B_P(θ) + D (+ transl)."""
    rng = np.random.default_rng(seed)
    N = body.num_vertices
    minimal = body.v_template.detach().double().numpy() + rng.normal(0, 0.005, (N, 3))
    (root / "minimal_body_shape" / "00032").mkdir(parents=True)
    np.save(root / "minimal_body_shape" / "00032" / "00032_minimal.npy", minimal)
    folder = root / "sequences" / "00032" / "longlong_hips"
    folder.mkdir(parents=True)
    truth = []
    for t in range(T):
        pose = rng.normal(0, 0.4, 72)
        D = rng.normal(0, 0.01, (N, 3))
        bp = body.pose_blend_shapes(pose[None]).numpy()[0]
        transl = rng.normal(0, 0.5, 3)
        posed = cape_raw._pose_cano(body, minimal + bp + D, pose, minimal) + transl
        v_cano = minimal + D if convention == "release" else minimal + bp + D
        np.savez(folder / f"longlong_hips.{t:06d}.npz", pose=pose, v_cano=v_cano, v_posed=posed, transl=transl)
        truth.append((D, bp))
    return truth


@pytest.mark.parametrize("convention", ["release", "with_pose_blend"])
def test_auto_detects_either_convention_and_recovers_the_displacements(tmp_path, body, convention):
    truth = _make(tmp_path / "cape", body, convention)
    assert np.abs(truth[0][1]).max() > 5e-3           # the pose correctives are big enough to tell
    d = datasets.load(cape_raw.pack_cape_raw(tmp_path / "cape", tmp_path / "c.npz", body, progress=False), body)
    np.testing.assert_allclose(d.disp, np.stack([D for D, _ in truth]), atol=1e-5)
    assert d.meta["generator"]["v_cano"] == [convention]
    conv, errs = cape_raw.v_cano_convention(body, sorted((tmp_path / "cape").rglob("*.npz"))[0],
                                            np.load(tmp_path / "cape/minimal_body_shape/00032/00032_minimal.npy"))
    assert conv == convention and errs[convention] < 1e-6


def test_the_switch_forces_a_convention(tmp_path, body):
    truth = _make(tmp_path / "cape", body, "release")
    D = np.stack([D for D, _ in truth])
    BP = np.stack([bp for _, bp in truth])
    rel = datasets.load(cape_raw.pack_cape_raw(tmp_path / "cape", tmp_path / "r.npz", body, progress=False,
                                               v_cano="release"), body)
    np.testing.assert_allclose(rel.disp, D, atol=1e-5)
    wrong = datasets.load(cape_raw.pack_cape_raw(tmp_path / "cape", tmp_path / "w.npz", body, progress=False,
                                                 v_cano="with_pose_blend"), body)
    np.testing.assert_allclose(wrong.disp, D - BP, atol=1e-5)      # B_P subtracted that was never there
    with pytest.raises(DatasetError, match="v_cano must be one of"):
        cape_raw.pack_cape_raw(tmp_path / "cape", tmp_path / "x.npz", body, v_cano="smpl")


def test_frames_without_a_usable_v_posed_fall_back_with_a_warning(tmp_path, body):
    truth = _make(tmp_path / "cape", body, "with_pose_blend")
    for f in sorted((tmp_path / "cape").rglob("longlong_hips.*.npz")):
        z = dict(np.load(f))
        z["v_posed"] = z["v_cano"] + 1.0                   # not a posing of anything
        np.savez(f, **z)
    with pytest.warns(UserWarning, match="no v_posed that either v_cano convention reproduces"):
        d = datasets.load(cape_raw.pack_cape_raw(tmp_path / "cape", tmp_path / "c.npz", body, progress=False), body)
    np.testing.assert_allclose(d.disp, np.stack([D for D, _ in truth]), atol=1e-5)
