"""The edge fit from OpenCV corners further off than its reach (tensorhand.video.detect.finish_markers)."""

import cv2
import numpy as np

from tensorhand.video.detect import DetectorSettings, finish_markers, make_detector


def test_a_fit_that_fails_from_far_corners_is_retried_wider_not_left_to_cornersubpix():
    """A large marker whose starting corners are 4 px off (as OpenCV's contour of big blurred markers on the real
    chessboard video): the first fit fails; the wider retry lands on the true corners."""
    rng = np.random.default_rng(1)
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    side, q = 96, 16
    src = cv2.copyMakeBorder(cv2.aruco.generateImageMarker(d, 7, side), q, q, q, q, cv2.BORDER_CONSTANT, value=255)
    img = np.full((300, 300), 110, np.float32)
    S = side + 2 * q
    A = cv2.getRotationMatrix2D((S / 2 - 0.5, S / 2 - 0.5), 12.0, 1.0)
    A[:, 2] += (150 - S / 2, 150 - S / 2)
    mask = cv2.warpAffine(np.ones((S, S), np.float32), A, (300, 300))
    img = img * (1 - mask) + cv2.warpAffine(src.astype(np.float32), A, (300, 300)) * mask
    img = np.clip(cv2.GaussianBlur(img, (0, 0), 1.5) + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)
    sc = np.array([[q, q], [q + side, q], [q + side, q + side], [q, q + side]], np.float64) - 0.5
    truth = cv2.transform(sc[None], A)[0]
    start = truth + np.array([[4.2, 3.8], [-3.9, 4.1], [-4.0, -4.2], [4.1, -3.7]])  # inside the marker, ~5.7 px
    det = make_detector(DetectorSettings())
    out = finish_markers(img, img, start[None].astype(np.float32), np.array([7]), det, [7], "edges")[0]
    assert np.linalg.norm(out - truth, axis=-1).max() < 0.3
