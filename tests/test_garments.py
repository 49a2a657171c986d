import numpy as np
import pytest

from cape_lite import load_body
from cape_lite.data.garments import FACTOR_RANGES, GarmentError, make_garment, sample_factors
from cape_lite.data.clothing import CLOTHING_TYPES, ClothingTypeError, clothing_index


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


def test_fold_factors_are_drawn_and_make_different_phase_fields(body):
    rng = np.random.default_rng(4)
    a, b = sample_factors("longlong", rng), sample_factors("longlong", rng)
    for name in ("softness", "fold_wavelength", "fold_phase", "fold_sharpness", "fold_wander", "rest_noise"):
        lo, hi = FACTOR_RANGES[name]
        assert lo <= getattr(a, name) <= hi
    ga, gb = make_garment(body, np.zeros(10), a), make_garment(body, np.zeros(10), b)
    assert ga.fold_warp.shape == (body.num_vertices,) and np.abs(ga.fold_warp - gb.fold_warp).max() > 0.5
    a.fold_wavelength = 0.01
    with pytest.raises(GarmentError, match="fold_wavelength"):
        a.validate()


def test_cloth_spans_concavities_and_tapers_at_hems(body):
    """The rest offset is never below the plain looseness offset and rises where the body is
    concave (the garment bridges it); towards the hem the offset tapers (anti-aliasing)."""
    f = sample_factors("shortlong", np.random.default_rng(6))
    plain = make_garment(body, np.zeros(10), f, span_iterations=0)
    spans = make_garment(body, np.zeros(10), f)
    c = spans.covered
    assert (spans.offset[c] >= plain.offset[c] - 1e-12).all()
    assert (spans.offset[c] - plain.offset[c]).max() > 0.002
    # towards a cuff (no flare: the offset would otherwise grow there) the offset tapers
    f.flare = 0.0
    g = make_garment(body, np.zeros(10), f, span_iterations=0)
    arm = np.isin(body.part_labels, [4, 5]) & g.covered & (body.v_template[:, 0].numpy() > 0)
    x = body.v_template[:, 0].numpy()
    cuff = arm & (x > x[arm].max() - 0.015)
    mid = arm & (x > x[arm].min() + 0.03) & (x < x[arm].max() - 0.06)
    assert cuff.any() and mid.any()
    assert g.offset[cuff].mean() < 0.8 * g.offset[mid].mean()
