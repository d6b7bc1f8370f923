"""Reading a marker's cells through its corners (tensorhand.video.marker_cells)."""

import cv2
import numpy as np
import pytest

from tensorhand.errors import ShapeError
from tensorhand.video.marker_cells import cell_means, cells_match, marker_bits


def _scene(ids=(3, 7, 11), side=48, blur=0.8, seed=0):
    """Markers pasted (rotated) on a textured grey background; truth corners from the pasting."""
    rng = np.random.default_rng(seed)
    H, W = 200, 120 + 100 * len(ids)
    img = np.clip(cv2.GaussianBlur(rng.normal(120, 30, (H, W)).astype(np.float32), (0, 0), 3), 0, 255)
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    q = side // 6
    corners = []
    for k, m in enumerate(ids):
        src = cv2.copyMakeBorder(cv2.aruco.generateImageMarker(d, m, side), q, q, q, q, cv2.BORDER_CONSTANT,
                                 value=255).astype(np.float32)
        S = side + 2 * q
        A = cv2.getRotationMatrix2D((S / 2 - 0.5, S / 2 - 0.5), 20.0 * (k + 1), 1.0)
        A[:, 2] += (100 + 100 * k - S / 2, 100 - S / 2)
        img = np.where(cv2.warpAffine(np.ones((S, S), np.float32), A, (W, H)) > 0.5,
                       cv2.warpAffine(src, A, (W, H), flags=cv2.INTER_LINEAR), img)
        sc = np.array([[q, q], [q + side, q], [q + side, q + side], [q, q + side]], np.float64) - 0.5
        corners.append(cv2.transform(sc[None], A)[0])
    img = cv2.GaussianBlur(img, (0, 0), blur) + rng.normal(0, 2, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8), np.stack(corners), np.array(ids)


def test_bits_are_opencvs_rendering():
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    for m in (0, 3, 49):
        img = cv2.aruco.generateImageMarker(d, m, 60)  # 6 cells of 10 px
        np.testing.assert_array_equal(marker_bits("DICT_4X4_50", [m])[0], img[15:55:10, 15:55:10] > 128)


def test_true_corners_show_the_code_and_wrong_ones_do_not():
    img, c, ids = _scene()
    assert cells_match(img, c, ids, "DICT_4X4_50").all()
    v = cell_means(img, c, 6)
    assert v.shape == (3, 6, 6) and (v[:, 0, :] < 80).all()  # the border row is dark
    assert not cells_match(img, c, (ids + 1) % 50, "DICT_4X4_50").any()  # another marker's code
    assert not cells_match(img, np.roll(c, 1, axis=1), ids, "DICT_4X4_50").any()  # rotated a quarter turn
    side = np.linalg.norm(c[:, 1] - c[:, 0], axis=-1).mean()
    assert not cells_match(img, c + [side / 3, 0], ids, "DICT_4X4_50").any()  # two cells of six off
    assert not cells_match(np.full_like(img, 128), c, ids, "DICT_4X4_50").any()  # no contrast
    nan = c.copy()
    nan[1] = np.nan
    np.testing.assert_array_equal(cells_match(img, nan, ids, "DICT_4X4_50"), [True, False, True])


def test_shapes_are_checked():
    img, c, ids = _scene(ids=(3,))
    with pytest.raises(ShapeError):
        cells_match(img, c, [3, 4], "DICT_4X4_50")
    with pytest.raises(ShapeError):
        cell_means(img, c[0], 6)
    assert cell_means(img, np.zeros((0, 4, 2)), 6).shape == (0, 6, 6)


def test_refit_keeps_a_good_start_and_drops_a_wrong_marker():
    """From corners 1 px off, the fit comes back to the truth and is kept; with another marker's ID, or a start
    far off, it is dropped."""
    from tensorhand.video.marker_cells import refit_markers

    img, c, ids = _scene()
    ok, r = refit_markers(img, c + [0.8, -0.6], c, ids, "DICT_4X4_50")
    assert ok.all() and np.abs(r - c).max() < 0.3
    ok, _ = refit_markers(img, c + [0.8, -0.6], c, (ids + 1) % 50, "DICT_4X4_50")
    assert not ok.any()
    ok, _ = refit_markers(img, c + [12.0, 0.0], c, ids, "DICT_4X4_50")
    assert not ok.any()
    assert refit_markers(img, np.zeros((0, 4, 2)), np.zeros((0, 4, 2)), [], "DICT_4X4_50")[1].shape == (0, 4, 2)
