"""load_intrinsics: OpenCV YAML with wrong types is an InputError naming the file and key, never garbage."""

import numpy as np
import pytest

from tensorhand.errors import InputError
from tensorhand.video.intrinsics import Intrinsics, load_intrinsics, save_intrinsics

GOOD = """%YAML:1.0
---
image_width: 640
image_height: 480
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 500., 0., 320., 0., 500., 240., 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0.1, -0.05, 0., 0., 0. ]
"""
DIST = GOOD[GOOD.index("distortion_coefficients"):]


def test_saved_file_round_trips_nan_rms_included(tmp_path):
    intr = Intrinsics(np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]]), np.array([0.1, 0, 0, 0, 0.01]), 640, 480)
    save_intrinsics(tmp_path / "c.yaml", intr)
    got = load_intrinsics(tmp_path / "c.yaml")
    np.testing.assert_array_equal(got.K, intr.K)
    assert got.width == 640 and got.height == 480 and np.isnan(got.rms)


def test_plain_lists_and_missing_size_are_accepted(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("%YAML:1.0\n---\ncamera_matrix: [500, 0, 320, 0, 500, 240, 0, 0, 1]\n"
                 "distortion_coefficients: [0.1, 0, 0, 0]\n")
    got = load_intrinsics(p)
    assert got.K.shape == (3, 3) and got.dist.shape == (4,) and got.width == 0


@pytest.mark.parametrize("text,words", [
    (GOOD.replace("image_width: 640", 'image_width: "640"'), ["'image_width'", "integer", "string"]),
    (GOOD.replace("image_width: 640", "image_width: null"), ["'image_width'", "null"]),
    (GOOD.replace("image_width: 640", "image_width: 640.5"), ["'image_width'", "integer"]),
    (GOOD.replace("image_height: 480", "image_height: -480"), ["'image_height'", "positive"]),
    (GOOD.replace(DIST, 'distortion_coefficients: "abc"\n'), ["'distortion_coefficients'", "string"]),
    (GOOD.replace(DIST, "distortion_coefficients: [0.1, a, 0, 0, 0]\n"), ["'distortion_coefficients'", "element 1"]),
    (GOOD.replace(DIST, "distortion_coefficients: [0.1, 0, 0]\n"), ["'distortion_coefficients'", "4, 5, 8"]),
    (GOOD.replace("[ 0.1, -0.05, 0., 0., 0. ]", "[ a, b, c, d, e ]"), ["'distortion_coefficients'", "malformed"]),
    (GOOD.replace("rows: 3", "rows: 4"), ["'camera_matrix'", "malformed"]),
    (GOOD.replace("camera_matrix: !!opencv-matrix", 'camera_matrix: "K"\nx: !!opencv-matrix'),
     ["'camera_matrix'", "string"]),
    (GOOD.replace("500., 0., 320.", "5e30, 0., 320."), ["fx", "implausible"]),
    (GOOD.replace("0., 0., 1. ]", "0., 0., 2. ]"), ["'camera_matrix'", "[0, 0, 1]"]),
    (GOOD.replace(DIST, ""), ["'distortion_coefficients' missing"]),
    (GOOD.replace("image_width: 640", "image_width:"), ["not a readable OpenCV YAML/XML"]),
    ("\x00\x01garbage: [", ["not a readable OpenCV YAML/XML"]),
    ("", ["not a readable OpenCV YAML/XML"]),
])
def test_bad_intrinsics_name_file_and_key(tmp_path, text, words):
    p = tmp_path / "cam0.yaml"
    p.write_text(text)
    with pytest.raises(InputError) as e:
        load_intrinsics(p, "cam0")
    msg = str(e.value)
    assert msg.startswith(f"camera 'cam0' ({p})"), msg
    for w in words:
        assert w in msg, msg
