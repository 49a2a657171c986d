"""cape_lite.sample.dress: shapes, the two uses (several z for one pose; one z across poses),
and refusals of bad input. Uses an untrained tiny model so that it runs without a checkpoint."""
import numpy as np
import pytest
import torch

from cape_lite import load_body
from cape_lite.model import CAPE, model_config
from cape_lite.poses import named_pose
from cape_lite.clothing import clothing_one_hot
from cape_lite.sample import dress
from cape_lite import cape_raw, checkpoint, config, splits, synthcape  # noqa: F401
from cape_lite.body import body_hash, load_body_cached  # noqa: F401
from cape_lite.clothing import CLOTHING_TYPES, ClothingTypeError, clothing_indices, clothing_label  # noqa: F401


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
    from cape_lite.model import clothed_region_mask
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
    assert not torch.equal(other.disp[0], d.disp[0]) and torch.equal(other.disp[1], d.disp[1])
    np.testing.assert_array_equal(clothing_one_hot(["longshort", 0]).argmax(1).numpy(), [2, 0])


def test_temperature_scales_the_drawn_codes(setup):
    body, model = setup
    pose = named_pose("a-pose")[0]
    a = dress(body, torch.zeros(10), pose, "shortlong", n=2, model=model, generator=torch.Generator().manual_seed(5))
    b = dress(body, torch.zeros(10), pose, "shortlong", n=2, model=model, generator=torch.Generator().manual_seed(5),
              temperature=0.5)
    torch.testing.assert_close(b.z, 0.5 * a.z)
    cold = dress(body, torch.zeros(10), pose, "shortlong", n=2, model=model, temperature=0.0)
    assert cold.z.abs().max() == 0 and torch.equal(cold.disp[0], cold.disp[1])   # the mean outfit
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
    from cape_lite.evaluate import load_table2
    from cape_lite.sample import PRETRAINED_PATH, load_pretrained
    from cape_lite.config import train_config
    cape, info = load_pretrained()
    assert cape.config == model_config("course") and not cape.training
    assert info["train_config"] == train_config("course") and not info["has_discriminator"]
    rows = {(r["name"], r["split"]): r for r in load_table2(PRETRAINED_PATH.parent / "table2-course.csv")}
    assert {("CAPE", "test"), ("PCA", "test"), ("CAPE w/o edge loss", "unseen_pose")} <= set(rows)
    assert abs(float(rows[("CAPE", "test")]["mean"]) - info["history"][-1]["val_recon_mm"]) < 0.01  # the same run
    assert PRETRAINED_PATH.stat().st_size < 10e6
    # dress() samples from it when no model is given
    d = dress(load_body("openbody-2k"), torch.zeros(10), named_pose("a-pose")[0], "longshort", n=2,
              generator=torch.Generator().manual_seed(0))
    assert d.disp.shape == (2, 1998, 3) and d.disp.abs().max() > 1e-3
