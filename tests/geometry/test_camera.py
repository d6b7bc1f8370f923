import cv2
import numpy as np
import torch

from tensorhand.geometry.camera import distort_normalized, project_points, undistort_to_normalized

K = np.array([[1800.0, 0, 2560], [0, 1790, 1440], [0, 0, 1]])
D = np.array([-0.3, 0.12, 0.001, -0.0005, -0.02])


def test_projection_matches_opencv():
    rng = np.random.default_rng(0)
    P = rng.normal(size=(500, 3)) * [60, 40, 20] + [0, 0, 250]
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, D)
    px = project_points(torch.tensor(P)[None], torch.tensor(K)[None], torch.tensor(D)[None])[0]
    np.testing.assert_allclose(px.numpy(), ref[:, 0], atol=1e-8)


def test_undistortion_inverts_distortion_within_the_image():
    rng = np.random.default_rng(1)
    xy = torch.tensor(rng.uniform(-0.7, 0.7, (1, 2000, 2)))
    Kt, Dt = torch.tensor(K)[None], torch.tensor(D)[None]
    px = distort_normalized(xy, Kt, Dt)
    back = undistort_to_normalized(px, Kt, Dt)
    assert (back - xy).abs().max() * 1800 < 1e-6  # px
    # and agrees with OpenCV's iterative undistortion run long enough
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)
    if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x
        ref = cv2.undistortPointsIter(px[0].numpy()[:, None], K, D, R=np.eye(3), P=np.eye(3), criteria=crit)[:, 0]
    else:  # OpenCV 5: undistortPoints takes the criteria
        ref = cv2.undistortPoints(px[0].numpy()[:, None], K, D, R=np.eye(3), P=np.eye(3), criteria=crit)[:, 0]
    np.testing.assert_allclose(back[0].numpy(), ref, atol=1e-9)


def test_nan_passes_through():
    px = torch.full((1, 4, 2), float("nan"), dtype=torch.float64)
    out = undistort_to_normalized(px, torch.tensor(K)[None], torch.tensor(D)[None])
    assert torch.isnan(out).all()
