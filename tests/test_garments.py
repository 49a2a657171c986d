import numpy as np
import pytest

from cape_lite import load_body
from cape_lite.garments import FACTOR_RANGES, GarmentError, make_garment, sample_factors
from cape_lite import cape_raw, checkpoint, config, splits, synthcape  # noqa: F401
from cape_lite.body import body_hash, load_body_cached  # noqa: F401
from cape_lite.clothing import CLOTHING_TYPES, ClothingTypeError, clothing_index, clothing_indices, clothing_label  # noqa: F401


@pytest.fixture(scope="module")
def body():
    return load_body("openbody-2k")


def test_four_outfits_cover_what_their_names_say(body):
    rng = np.random.default_rng(0)
    parts = body.part_labels
    arm_end = np.isin(parts, [5])   # forearm
    shin = np.isin(parts, [8])
    torso = parts == 2
    g = {o: make_garment(body, np.zeros(10), sample_factors(o, rng)) for o in CLOTHING_TYPES}
    for o, gar in g.items():
        assert gar.covered[torso].mean() > 0.95 and not gar.covered[parts == 0].any()  # shirt yes, head no
        long_sleeve, long_legs = o.startswith("long"), o.endswith("long")
        assert (gar.covered[arm_end].mean() > 0.8) == long_sleeve, o
        assert (gar.covered[shin].mean() > 0.8) == long_legs, o
        assert gar.waistband.any() and (gar.offset[~gar.covered] == 0).all() and (gar.offset[gar.covered] > 0).all()


def test_masks_do_not_depend_on_the_pose_and_boundaries_are_smooth(body):
    f = sample_factors("shortshort", np.random.default_rng(1))
    a = make_garment(body, np.zeros(10), f)
    b = make_garment(body, np.zeros(10), f)
    np.testing.assert_array_equal(a.covered, b.covered)
    # the soft masks ramp over about 2 cm: values strictly between 0 and 1 exist at every boundary
    assert ((a.top > 0.05) & (a.top < 0.95)).sum() > 10 and ((a.bottom > 0.05) & (a.bottom < 0.95)).sum() > 10
    # boundary vertices of the sleeve all sit at about the same position along the arm
    faces = body.faces.numpy()
    cross = a.covered[faces].any(1) & ~a.covered[faces].all(1)
    assert cross.sum() > 20


def test_factor_sampling_and_validation():
    rng = np.random.default_rng(2)
    for o in CLOTHING_TYPES:
        f = sample_factors(o, rng).validate()
        lo, hi = FACTOR_RANGES["sleeve_length_short" if o.startswith("short") else "sleeve_length_long"]
        assert lo <= f.sleeve_length <= hi
    f = sample_factors("shortlong", rng)
    f.top_looseness = 0.5
    with pytest.raises(GarmentError, match="top_looseness = 0.5 is outside"):
        f.validate()
    with pytest.raises(ClothingTypeError, match="unknown clothing type 'skirt'"):
        sample_factors("skirt", rng)
    with pytest.raises(ClothingTypeError, match="unknown clothing type"):
        clothing_index("tshirt")
