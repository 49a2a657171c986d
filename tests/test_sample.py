"""cape_lite.sample.generate.dress: shapes, the two uses (several z for one pose; one z across poses),
and refusals of bad input. Uses an untrained tiny model so that it runs without a checkpoint."""
import numpy as np
import pytest
import torch

from cape_lite import load_body
from cape_lite.nn.model import CAPE, model_config
from cape_lite.body.poses import named_pose
from cape_lite.data.clothing import clothing_one_hot
from cape_lite.sample.generate import dress
from _rounding import assert_equal_up_to_rounding, row_tolerance
from cape_lite.data.clothing import CLOTHING_TYPES


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    model = CAPE(model_config("ci")).eval()
    with torch.no_grad():  # an untrained decoder's output is nearly constant: make it visible
        model.out_bias.normal_(0, 0.01)
    return load_body("openbody-2k"), model


def test_dress_several_outfits_for_one_pose(setup):
    body, model = setup
    g = torch.Generator().manual_seed(0)
    d = dress(body, torch.zeros(10), named_pose("a-pose")[0], "shortlong", n=3, model=model, generator=g)
    N = body.num_vertices
    assert d.vertices.shape == (3, N, 3) and d.disp.shape == (3, N, 3) and d.z.shape == (3, model.config.nz)
    assert d.clothing == ["shortlong"] * 3
    assert not torch.equal(d.disp[0], d.disp[1])          # different z, different clothing
    # the body model poses the displacements: clothed − bare is D posed, so it vanishes with D
    again = body(torch.zeros(3, 10), d.pose, displacements=d.disp).vertices
    torch.testing.assert_close(again, d.vertices)
    assert (d.vertices - d.body_vertices).norm(dim=-1).max() > 0
    from cape_lite.nn.model import clothed_region_mask
    outside = torch.as_tensor(~clothed_region_mask(body))
    assert d.disp[:, outside].abs().max() == 0            # no outfit covers head, hands or feet


def test_one_z_across_poses_and_types(setup):
    body, model = setup
    z = torch.randn(model.config.nz, generator=torch.Generator().manual_seed(1))
    poses = torch.cat([named_pose(p) for p in ("a-pose", "walk", "squat")])
    d = dress(body, torch.zeros(10), poses, "longlong", z=z, model=model)
    assert d.vertices.shape[0] == 3 and torch.equal(d.z[0], d.z[2])
    same = dress(body, torch.zeros(10), poses, "longlong", z=z, model=model)
    assert torch.equal(same.disp, d.disp)                    # deterministic for a given z
    other = dress(body, torch.zeros(10), poses, ["shortshort", "longlong", "longlong"], z=z, model=model)
    assert (other.disp[0] - d.disp[0]).abs().max() > 1e3 * row_tolerance(d.disp)   # another type, another outfit
    # row 1 has the same z, pose and type in both batches; its batch-mates differ, so BLAS may block
    # it differently: equal up to float32 rounding, not bitwise
    assert_equal_up_to_rounding(other.disp[1], d.disp[1], "one row decoded in two batches")
    np.testing.assert_array_equal(clothing_one_hot(["longshort", 0]).argmax(1).numpy(), [2, 0])


def test_temperature_scales_the_drawn_codes(setup):
    body, model = setup
    pose = named_pose("a-pose")[0]
    a = dress(body, torch.zeros(10), pose, "shortlong", n=2, model=model, generator=torch.Generator().manual_seed(5))
    b = dress(body, torch.zeros(10), pose, "shortlong", n=2, model=model, generator=torch.Generator().manual_seed(5),
              temperature=0.5)
    torch.testing.assert_close(b.z, 0.5 * a.z)
    cold = dress(body, torch.zeros(10), pose, "shortlong", n=2, model=model, temperature=0.0)
    assert cold.z.abs().max() == 0                                           # z = 0: the mean outfit, twice
    assert_equal_up_to_rounding(cold.disp[0], cold.disp[1], "two rows decoded from z = 0")
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="temperature"):
            dress(body, torch.zeros(10), pose, "shortlong", model=model, temperature=bad)


def test_dress_refuses_bad_input(setup):
    body, model = setup
    with pytest.raises(ValueError, match="unknown clothing type 'skirt'"):
        dress(body, torch.zeros(10), torch.zeros(72), "skirt", model=model)
    with pytest.raises(ValueError, match=r"pose must have shape \(72,\), \(B, 72\) or \(B, 24, 3\), got \(1, 69\)"):
        dress(body, torch.zeros(10), torch.zeros(1, 69), "shortlong", model=model)
    with pytest.raises(ValueError, match="NaN"):
        dress(body, torch.zeros(10), torch.full((72,), float("nan")), "shortlong", model=model)
    with pytest.raises(ValueError, match=r"trained on a body of 1998 vertices .* has 6889"):
        dress(load_body("openbody-7k"), torch.zeros(10), torch.zeros(72), "shortlong", model=model)
    with pytest.raises(ValueError, match=r"z must have shape"):
        dress(body, torch.zeros(10), torch.zeros(72), "shortlong", z=torch.zeros(5), model=model)
    with pytest.raises(ValueError, match="2 codes z for 3 poses"):
        dress(body, torch.zeros(10), torch.zeros(3, 72), "shortlong", z=torch.zeros(2, model.config.nz), model=model)


def test_shipped_generator_loads_and_matches_its_table():
    from cape_lite.train.table2 import REFERENCE_ROWS, load_table2
    from cape_lite.sample.generate import PRETRAINED_PATH, load_pretrained
    from cape_lite.config import train_config
    cape, info = load_pretrained()
    # the course network as trained, with its blend shapes fitted in closed form after training
    from dataclasses import replace
    tc = train_config("course")
    assert info["model_config"] == model_config("course") and not cape.training
    assert cape.config == replace(model_config("course"), pose_blend=tc.pose_refit_rank, pose_blend_code=True)
    assert info["train_config"] == tc and not info["has_discriminator"] and info["pose_refit"]["rank"] == tc.pose_refit_rank
    assert info["latent_density"] is not None and info["latent_density"].dim == cape.config.nz
    assert info["history"][-1]["disc_acc"] > 0.5          # its discriminator was above chance when it ended
    rows = {(r["name"], r["split"], r["seed"]): r for r in load_table2(PRETRAINED_PATH.parent / "table2-course.csv")}
    needed = {"CAPE", "PCA", "CoMA-1", "CAPE w/o discriminator", *REFERENCE_ROWS}
    assert needed <= {n for n, _, _ in rows}
    # the same run: Table 2's CAPE seed 0 is the shipped generator's error on the held-out sequences, after
    # the closed-form fit (its report) and below the trained network's (its last epoch)
    assert abs(float(rows[("CAPE", "test", 0)]["mean"]) - info["pose_refit"]["val_recon_mm"]) < 0.01
    assert info["pose_refit"]["val_recon_mm"] < info["history"][-1]["val_recon_mm"]
    summary = {(r["name"], r["split"]): r for r in load_table2(PRETRAINED_PATH.parent / "table2-course-summary.csv")}
    assert all(r["ci_lo"] <= r["mean"] <= r["ci_hi"] for r in summary.values())
    frames = np.load(PRETRAINED_PATH.parent / "table2-course-frames.npz")
    assert len(frames["test|seq_id"]) == summary["CAPE", "test"]["n_frames"]
    assert PRETRAINED_PATH.stat().st_size < 20e6   # the trained weights and the rank-256 blend shapes fitted after
    # dress() samples from it when no model is given
    d = dress(load_body("openbody-2k"), torch.zeros(10), named_pose("a-pose")[0], "longshort", n=2,
              generator=torch.Generator().manual_seed(0))
    assert d.disp.shape == (2, 1998, 3) and d.disp.abs().max() > 1e-3


# ---- chapter 06: batched dressing, encoding, interpolation, animation, the figures ----

def test_dress_grid_is_the_loop_of_dress_calls(setup):
    from cape_lite.sample.generate import dress_grid
    body, model = setup
    betas = torch.tensor([[0.0] * 10, [1.0, -0.5] + [0.0] * 8])
    poses = torch.cat([named_pose("a-pose"), named_pose("walk")])
    z = torch.randn(3, model.config.nz, generator=torch.Generator().manual_seed(2))
    types = ["shortlong", "longlong"]
    g = dress_grid(body, betas, poses, z, types, model=model)
    assert g.vertices.shape == (2 * 2 * 2 * 3, body.num_vertices, 3)
    v = g.vertices.view(2, 2, 2, 3, -1, 3)
    one = dress(body, betas[1], poses[0], "longlong", z=z[2], model=model)
    torch.testing.assert_close(v[1, 0, 1, 2], one.vertices[0], atol=1e-5, rtol=1e-5)
    assert g.clothing[((1 * 2 + 0) * 2 + 1) * 3 + 2] == "longlong"
    with pytest.raises(ValueError, match="unknown clothing type 'skirt'"):
        dress_grid(body, betas, poses, z, ["shortlong", "skirt"], model=model)


def test_encode_gives_mu_and_sigma_and_refuses_bad_frames(setup):
    from cape_lite.sample.generate import encode
    from cape_lite.data.synthcape import load_sample
    body, model = setup
    data = load_sample()
    mu, sigma = encode(model, data.disp[:4], data.pose[:4], data.clo_label[:4])
    assert mu.shape == sigma.shape == (4, model.config.nz) and (sigma > 0).all()
    mu2, _ = encode(model, data.disp[:4], data.pose[:4], [CLOTHING_TYPES[i] for i in data.clo_label[:4].argmax(1)])
    torch.testing.assert_close(mu, mu2)
    with pytest.raises(ValueError, match=r"disp must have shape \(M, 1998, 3\)"):
        encode(model, torch.zeros(2, 100, 3), torch.zeros(2, 72), "shortlong")
    with pytest.raises(ValueError, match="NaN"):
        encode(model, torch.full((1, 1998, 3), float("nan")), torch.zeros(72), "shortlong")
    with pytest.raises(ValueError, match="unknown clothing type"):
        encode(model, data.disp[:1], data.pose[:1], "cape")


def test_lerp_and_slerp():
    from cape_lite.sample.generate import interpolate, lerp, slerp
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(18, generator=g), torch.randn(18, generator=g)
    for f in (lerp, slerp):
        zs = f(a, b, [0.0, 0.5, 1.0])
        torch.testing.assert_close(zs[0], a, atol=1e-5, rtol=0)
        torch.testing.assert_close(zs[-1], b, atol=1e-5, rtol=0)
    mid_l, mid_s = lerp(a, b, 0.5)[0], slerp(a, b, 0.5)[0]
    torch.testing.assert_close(mid_l, (a + b) / 2)
    # slerp keeps the norm between the ends' (a straight line sags towards 0)
    assert abs(mid_s.norm() - (a.norm() + b.norm()) / 2) < 1e-4 and mid_l.norm() < mid_s.norm()
    assert interpolate(a, b, 5, "lerp").shape == (5, 18)
    torch.testing.assert_close(slerp(a, 2 * a, [0.5])[0], 1.5 * a)      # parallel: falls back to lerp
    with pytest.raises(ValueError, match="method must be 'lerp' or 'slerp'"):
        interpolate(a, b, 5, "cubic")
    with pytest.raises(ValueError, match=r"z must have shape \(18,\)"):
        lerp(a, torch.zeros(17), 0.5)
    with pytest.raises(ValueError, match="NaN"):
        slerp(a, torch.full((18,), float("nan")), 0.5)


def test_switch_type_and_retarget(setup):
    from cape_lite.sample.generate import retarget, switch_type, unseen_betas
    body, model = setup
    z = torch.randn(model.config.nz, generator=torch.Generator().manual_seed(4))
    s = switch_type(body, torch.zeros(10), named_pose("a-pose"), z, model=model)
    assert s.clothing == list(CLOTHING_TYPES) and torch.equal(s.z[0], s.z[3])
    assert not torch.equal(s.disp[0], s.disp[3])
    betas = unseen_betas(3)
    assert torch.equal(betas, unseen_betas(3)) and betas[:, 3:].abs().max() == 0
    r = retarget(body, betas, named_pose("a-pose"), z, "longlong", model=model)
    torch.testing.assert_close(r.disp[0], r.disp[2])        # one outfit: the same canonical D
    assert (r.vertices[0] - r.vertices[2]).abs().max() > 1e-3   # on different bodies
    with pytest.raises(ValueError, match="z must have shape"):
        switch_type(body, torch.zeros(10), named_pose("a-pose"), torch.zeros(model.config.nz + 1), model=model)


def test_dress_refuses_pose_outside_the_joint_limits(setup):
    from cape_lite.body.poses import PoseError
    body, model = setup
    pose = torch.zeros(72)
    pose[3 * 4] = -1.5                                     # left knee bent backwards
    with pytest.raises(PoseError, match="left_knee"):
        dress(body, torch.zeros(10), pose, "shortlong", model=model)
    assert dress(body, torch.zeros(10), pose, "shortlong", model=model, check_limits=False).vertices.shape[0] == 1


def test_checkpoint_for_another_body_is_refused(tmp_path, setup):
    from cape_lite.train.checkpoint import CheckpointError, load_checkpoint
    from cape_lite.sample.generate import PRETRAINED_PATH
    with pytest.raises(CheckpointError, match="trained on body 'openbody-2k'"):
        load_checkpoint(PRETRAINED_PATH, body=load_body("openbody-7k"))


def test_animate_writes_objs_and_a_gif(tmp_path, setup):
    from PIL import Image
    from cape_lite.sample.generate import animate
    body, model = setup
    z = torch.zeros(model.config.nz)
    r = animate(body, "arm_raise", z, "shortlong", tmp_path, n_frames=3, model=model, window_size=(96, 128))
    assert [p.name for p in r["objs"]] == ["frame_000.obj", "frame_001.obj", "frame_002.obj"]
    lines = r["objs"][1].read_text().splitlines()
    assert sum(line.startswith("v ") for line in lines) == body.num_vertices
    assert sum(line.startswith("f ") for line in lines) == len(body.faces)
    im = Image.open(r["video"])
    assert im.n_frames == 3 and im.size == (96, 128)
    with pytest.raises(KeyError, match="unknown motion 'moonwalk'"):
        animate(body, "moonwalk", z, "shortlong", tmp_path, model=model)
    with pytest.raises(ValueError, match="video must be"):
        animate(body, "walk", z, "shortlong", tmp_path, model=model, video="avi")


def test_fig6_difference_vanishes_for_one_pose(setup):
    from cape_lite.sample.generate import fig6_pose_dependence
    body, model = setup
    z = torch.randn(model.config.nz, generator=torch.Generator().manual_seed(0))
    pic, diff, d = fig6_pose_dependence(body, z, "shortlong", poses=("a-pose", "a-pose"), model=model, window_size=(300, 120))
    # one pose twice: the two rows are equal in exact arithmetic, so only float32 rounding is left
    bound_mm = 1000 * row_tolerance(d.disp)
    assert diff.shape == (body.num_vertices,) and diff.max() <= bound_mm and pic.size == (300, 120)
    _, diff2, _ = fig6_pose_dependence(body, z, "shortlong", poses=("a-pose", "arms-up"), model=model, window_size=(300, 120))
    assert diff2.max() > 10 * bound_mm                           # a second pose moves the clothing beyond rounding
    with pytest.raises(ValueError, match="two poses"):
        fig6_pose_dependence(body, z, "shortlong", poses=("a-pose",), model=model)


def test_fig5_grid_has_every_type_and_shape(setup):
    from cape_lite.sample.generate import fig5_samples, unseen_betas as S_unseen
    body, model = setup
    pic, d = fig5_samples(body, n_shapes=2, n_z=1, types=("shortlong", "longlong"), model=model, window_size=(200, 160))
    assert pic.size == (200, 160) and len(d.clothing) == 4
    assert d.clothing == ["shortlong", "longlong"] * 2
    px = np.asarray(pic.pil)
    assert (px < 250).any(axis=-1).mean() > 0.02                # something is drawn
    # from each type's mixture: the codes of a row are its type's, in the same shape-major order
    from cape_lite.nn.latent import GaussianMixtureArrays, LatentDensity
    nz = model.config.nz
    far = lambda m: GaussianMixtureArrays(np.ones(1), np.full((1, nz), m), np.eye(nz)[None] * 1e-6)  # noqa: E731
    dens = LatentDensity(far(0.0), {"shortlong": far(3.0), "longlong": far(-3.0)})
    _, g = fig5_samples(body, n_shapes=2, n_z=2, types=("shortlong", "longlong"), model=model, window_size=(200, 160),
                        sampler="gmm", density=dens)
    assert g.clothing == ["shortlong"] * 2 + ["longlong"] * 2 + ["shortlong"] * 2 + ["longlong"] * 2
    np.testing.assert_allclose(g.z[:, 0].numpy(), [3, 3, -3, -3, 3, 3, -3, -3], atol=0.01)
    torch.testing.assert_close(g.z[:4], g.z[4:])                # the same codes on every shape
    ref = dress(body, S_unseen(2)[1], named_pose("a-pose")[0], "longlong", z=g.z[6], model=model)
    torch.testing.assert_close(g.vertices[6], ref.vertices[0], atol=1e-5, rtol=0)
    # one pose per shape (the paper's figure: each subject in a pose of its own)
    poses = torch.cat([named_pose("arms-up"), named_pose("a-pose")])
    _, h = fig5_samples(body, n_shapes=2, n_z=2, types=("shortlong", "longlong"), model=model, window_size=(200, 160),
                        sampler="gmm", density=dens, pose=poses)
    torch.testing.assert_close(h.pose[:4], poses[:1].expand(4, -1))
    torch.testing.assert_close(h.pose[4:], poses[1:].expand(4, -1))
    torch.testing.assert_close(h.vertices[6], ref.vertices[0], atol=1e-5, rtol=0)   # shape 1 in the A-pose
    ref0 = dress(body, S_unseen(2)[0], poses[0], "shortlong", z=h.z[1], model=model)
    torch.testing.assert_close(h.vertices[1], ref0.vertices[0], atol=1e-5, rtol=0)  # shape 0 with its arms up
    with pytest.raises(ValueError, match="one per shape"):
        fig5_samples(body, n_shapes=2, n_z=1, model=model, pose=torch.zeros(3, 72))


def test_posterior_axes_and_factor_r2():
    from cape_lite.sample.generate import factor_r2, posterior_axes
    rng = np.random.default_rng(0)
    mu = rng.normal(size=(400, 6)) * [3, 2, 1, 0.5, 0.2, 0.1]
    ax = posterior_axes(mu)
    assert np.abs(np.abs(ax["axes"][0]) - [1, 0, 0, 0, 0, 0]).max() < 0.1 and ax["std"][0] > ax["std"][1] > ax["std"][5]
    assert abs(ax["explained"].sum() - 1) < 1e-5
    f = {"lin": mu[:, 0] * 2 + 1, "sq": mu[:, 1] ** 2, "noise": rng.normal(size=400)}
    r = factor_r2(mu[:300], {k: v[:300] for k, v in f.items()}, mu[300:], {k: v[300:] for k, v in f.items()})
    assert r["lin"]["linear"] > 0.99 and r["sq"]["nonlinear"] > 0.5 > r["sq"]["linear"] and r["noise"]["linear"] < 0.1
    with pytest.raises(ValueError, match="posterior_axes needs codes"):
        posterior_axes(np.zeros(5))


def test_training_data_is_found_by_its_hash(tmp_path, monkeypatch):
    import shutil
    from cape_lite.sample.generate import training_data
    from cape_lite.data.synthcape import SAMPLE_PATH, load_sample
    monkeypatch.setenv("CAPE_LITE_CACHE", str(tmp_path))
    (tmp_path / "synthcape").mkdir()
    shutil.copy(SAMPLE_PATH, tmp_path / "synthcape" / "synthcape-0123456789abcdef.npz")
    (tmp_path / "synthcape" / "synthcape-fedcba9876543210.npz").write_bytes(b"truncated")   # skipped, not fatal
    want = load_sample()
    got = training_data({"dataset_sha256": want.meta["sha256"], "model_config": model_config("ci")}, "ci")
    assert got.meta["sha256"] == want.meta["sha256"] and len(got.disp) == len(want.disp)


def test_training_data_regenerated_elsewhere_is_found_by_its_plan(tmp_path, monkeypatch):
    import warnings
    from cape_lite.data.datasets import plan_hash
    from cape_lite.data.synthcape import load_sample
    from cape_lite.sample.generate import find_training_data, training_data
    from _regenerated import regenerated_copy
    monkeypatch.setenv("CAPE_LITE_CACHE", str(tmp_path))
    (tmp_path / "synthcape").mkdir()
    want = load_sample()
    body = load_body("openbody-2k")
    info = {"dataset_sha256": want.meta["sha256"], "dataset_plan_sha256": plan_hash(want),
            "model_config": model_config("ci")}
    # another generator version with the same spec: not the training data
    regenerated_copy(want, tmp_path / "synthcape" / "synthcape-0000000000000001.npz", body, version=99)
    assert find_training_data(info, "ci") == (None, None)
    # the same frames regenerated on another machine: found, although its file hash differs
    path = tmp_path / "synthcape" / "synthcape-0000000000000002.npz"
    regenerated_copy(want, path, body)
    got, where = find_training_data(info, "ci")
    assert where == path and got.meta["sha256"] != want.meta["sha256"] and len(got) == len(want)
    with warnings.catch_warnings():
        warnings.simplefilter("error")                     # no warning: the split is the generator's
        assert training_data(info, "ci").meta["sha256"] == got.meta["sha256"]


def test_the_shipped_generator_records_its_training_data_plan(tmp_path):
    import shutil
    from cape_lite.sample.generate import PRETRAINED_PATH, load_pretrained
    from cape_lite.train.checkpoint import CheckpointError, attach
    from cape_lite.data.synthcape import load_sample
    assert len(load_pretrained()[1]["dataset_plan_sha256"]) == 64
    copy = shutil.copy(PRETRAINED_PATH, tmp_path / "cape.pt")
    with pytest.raises(CheckpointError, match="not its training data"):
        attach(copy, training_data=load_sample())       # another training split: refused


def test_dress_draws_codes_from_the_latent_mixture(setup):
    """sampler='gmm': each pose's codes come from its clothing type's mixture (a seeded generator
    repeats them, far from N(0, I) draws when the mixture sits elsewhere); the paper's prior stays
    the default; a model without a density, a density of another size and a bad sampler are refused."""
    from cape_lite.nn.latent import GaussianMixtureArrays, LatentDensity
    body, model = setup
    nz = model.config.nz
    far = lambda m: GaussianMixtureArrays(np.ones(1), np.full((1, nz), m), np.eye(nz)[None] * 1e-4)  # noqa: E731
    dens = LatentDensity(far(0.0), {"shortlong": far(5.0), "longlong": far(-5.0)})
    pose = np.stack([named_pose("a-pose")[0]] * 2)
    kw = dict(model=model, sampler="gmm", density=dens, n=3)
    d = dress(body, torch.zeros(10), pose, ["shortlong", "longlong"], generator=torch.Generator().manual_seed(1), **kw)
    assert d.z.shape == (6, nz) and d.clothing == ["shortlong"] * 3 + ["longlong"] * 3
    torch.testing.assert_close(d.z[:3], torch.full((3, nz), 5.0), atol=0.1, rtol=0)
    torch.testing.assert_close(d.z[3:], torch.full((3, nz), -5.0), atol=0.1, rtol=0)
    again = dress(body, torch.zeros(10), pose, ["shortlong", "longlong"], generator=torch.Generator().manual_seed(1), **kw)
    torch.testing.assert_close(again.z, d.z)
    other = dress(body, torch.zeros(10), pose, ["shortlong", "longlong"], generator=torch.Generator().manual_seed(2), **kw)
    assert not torch.equal(other.z, d.z)
    prior = dress(body, torch.zeros(10), pose, "shortlong", n=3, model=model, generator=torch.Generator().manual_seed(1))
    assert prior.z.abs().max() < 5                                   # N(0, I): the default
    with pytest.raises(ValueError, match="density"):
        dress(body, torch.zeros(10), pose, "shortlong", model=model, sampler="gmm")
    small = LatentDensity(GaussianMixtureArrays(np.ones(1), np.zeros((1, 2)), np.eye(2)[None]))
    with pytest.raises(ValueError, match="dimension"):
        dress(body, torch.zeros(10), pose, "shortlong", model=model, sampler="gmm", density=small)
    with pytest.raises(ValueError, match="sampler"):
        dress(body, torch.zeros(10), pose, "shortlong", model=model, sampler="mixture")
