"""Rig.marker_size_of: a camera's own marker side where it has one, else the nominal side; Rig.arrays' size
factors are these over the nominal side."""

import numpy as np
import pytest

from tensorhand.errors import InputError
from tensorhand.io.rig import CameraModel, Rig


def _rig() -> Rig:
    K = np.array([[1000.0, 0, 640], [0, 1000.0, 360], [0, 0, 1]])
    cams = {"a": CameraModel("a", K, np.zeros(5), 1280, 720),
            "b": CameraModel("b", K, np.zeros(5), 1280, 720, np.eye(3), np.zeros(3), 9.45)}
    return Rig("a", 9.0, cams)


def test_own_size_else_nominal_and_the_factors():
    rig = _rig()
    assert rig.marker_size_of("a") == 9.0 and rig.marker_size_of("b") == 9.45
    np.testing.assert_allclose(rig.arrays(["b", "a"]).size_factor, [9.45 / 9.0, 1.0], rtol=0, atol=0)


def test_unknown_camera_is_named():
    with pytest.raises(InputError, match="'c'"):
        _rig().marker_size_of("c", source="rig.json")
