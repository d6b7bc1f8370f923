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


def test_newton_undistortion_wide_field_and_no_preimage():
    # points out to 45 deg off-axis in every direction converge in NEWTON_ITERS steps
    g = np.linspace(-1.0, 1.0, 81)
    xy = torch.tensor(np.stack(np.meshgrid(g, g), -1).reshape(1, -1, 2))
    Kt, Dt = torch.tensor(K)[None], torch.tensor(D)[None]
    px = distort_normalized(xy, Kt, Dt)
    torch.testing.assert_close(undistort_to_normalized(px, Kt, Dt), xy, atol=1e-11, rtol=0)
    # this lens model bends back beyond a distorted radius of ~1.1: no point maps to the frame's corner
    corner = torch.tensor([[[0.0, 0.0]]], dtype=torch.float64)
    assert torch.isnan(undistort_to_normalized(corner, Kt, Dt)).all()


def test_every_pixel_of_a_5k_frame_with_a_preimage_converges():
    # r(1 + k1 r^2 + k2 r^4) is monotonic for k1 = -0.3, k2 = 0.1, so every pixel has a preimage
    Ks = np.array([[1800.0, 0, 2560], [0, 1790, 1440], [0, 0, 1]])
    Ds = np.array([-0.3, 0.1, 1e-3, -2e-3, 0.0])
    u, v = np.meshgrid(np.linspace(0, 5119, 129), np.linspace(0, 2879, 73))
    px = np.stack([u.ravel(), v.ravel()], -1)
    xy = undistort_to_normalized(torch.tensor(px)[None], torch.tensor(Ks)[None], torch.tensor(Ds)[None])[0].numpy()
    assert np.isfinite(xy).all()
    back = cv2.projectPoints(np.c_[xy, np.ones(len(xy))], np.zeros(3), np.zeros(3), Ks, Ds)[0].reshape(-1, 2)
    assert np.abs(back - px).max() < 1e-6


def test_nan_passes_through():
    px = torch.full((1, 4, 2), float("nan"), dtype=torch.float64)
    out = undistort_to_normalized(px, torch.tensor(K)[None], torch.tensor(D)[None])
    assert torch.isnan(out).all()
