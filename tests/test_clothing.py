import numpy as np
import pytest
import torch

from cape_lite.data.clothing import (
    CLOTHING_TYPES, ClothingTypeError, clothing_index, clothing_indices, clothing_label, clothing_one_hot)


def test_names_and_indices():
    assert CLOTHING_TYPES == ("shortlong", "shortshort", "longshort", "longlong")
    assert [clothing_index(c) for c in CLOTHING_TYPES] == [0, 1, 2, 3]
    assert clothing_index(np.int64(2)) == 2
    np.testing.assert_array_equal(clothing_indices(["longlong", 0, "shortshort"]), [3, 0, 1])
    np.testing.assert_array_equal(clothing_indices(np.array([1, 2])), [1, 2])
    np.testing.assert_array_equal(clothing_indices("longshort"), [2])
    assert clothing_indices([]).shape == (0,)


def test_one_hot_layouts():
    lab = clothing_label(["shortlong", "longlong"])
    assert lab.dtype == np.float32 and lab.tolist() == [[1, 0, 0, 0], [0, 0, 0, 1]]
    t = clothing_one_hot("longshort", n=3)
    assert isinstance(t, torch.Tensor) and t.shape == (3, 4) and (t.argmax(1) == 2).all()
    assert clothing_one_hot([0, "longlong"]).argmax(1).tolist() == [0, 3]


@pytest.mark.parametrize("bad", ["tshirt", 4, -1, True, 1.0, None])
def test_unknown_types_name_the_allowed_ones(bad):
    with pytest.raises(ClothingTypeError, match="shortlong.*longlong"):
        clothing_index(bad)


def test_unknown_in_a_sequence_names_its_position():
    with pytest.raises(ClothingTypeError, match=r"'poncho' \(at 1\)"):
        clothing_indices(["shortlong", "poncho"])
    with pytest.raises(ClothingTypeError, match=r"7 \(at 0\)"):
        clothing_indices(np.array([7, 1]))
    with pytest.raises(ClothingTypeError, match="1-D"):
        clothing_indices(np.zeros((2, 2), int))
