import numpy as np
import pytest
import torch

from tensorhand._checks import check_shape
from tensorhand.errors import ShapeError


def test_binds_and_checks_sizes():
    s = check_shape(torch.zeros(3, 5, 40, 4, 2), "F C M 4 2", "corners")
    assert s == {"F": 3, "C": 5, "M": 40}
    check_shape(np.zeros((5, 3, 3)), "C 3 3", "K", s)


def test_star_prefix():
    check_shape(torch.zeros(2, 7, 3, 3), "* 3 3", "R")
    with pytest.raises(ShapeError, match=r"R: expected shape \(\.\.\., 3 3\)"):
        check_shape(torch.zeros(3), "* 3 3", "R")


@pytest.mark.parametrize("shape,spec", [((3, 4, 2), "F C M 4 2"), ((3, 5, 40, 4, 3), "F C M 4 2")])
def test_errors_name_the_tensor(shape, spec):
    with pytest.raises(ShapeError, match="corners"):
        check_shape(torch.zeros(shape), spec, "corners")


def test_bound_names_must_agree():
    with pytest.raises(ShapeError, match="C=5"):
        check_shape(torch.zeros(4, 3, 3), "C 3 3", "K", {"C": 5})
