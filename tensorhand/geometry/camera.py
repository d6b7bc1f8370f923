"""OpenCV pinhole + distortion camera model over batched tensors (kornia).

Convention: pixel coordinates are OpenCV's (x right, y down, origin at the
centre of the top-left pixel); normalised coordinates are ``(X/Z, Y/Z)`` in
the camera frame (x right, y down, z forward); distortion coefficients are in
OpenCV order ``(k1, k2, p1, p2[, k3[, k4, k5, k6[, s1..s4[, tx, ty]]]])``.
Skew ``K[0, 1]`` is ignored (kornia's model).
"""

from __future__ import annotations

import torch
from kornia.geometry.calibration import distort_points, undistort_points

from .._checks import check_shape

__all__ = ["undistort_to_normalized", "distort_normalized", "project_points", "UNDISTORT_ITERS"]

#: Fixed-point iterations of the undistortion. OpenCV's default is 5, too few
#: for strongly distorted action-camera lenses away from the centre.
UNDISTORT_ITERS = 20


def _eye_like(K: torch.Tensor) -> torch.Tensor:
    return torch.eye(3, dtype=K.dtype, device=K.device).expand_as(K)


def undistort_to_normalized(
    points_px: torch.Tensor, K: torch.Tensor, dist: torch.Tensor, num_iters: int = UNDISTORT_ITERS
) -> torch.Tensor:
    """Distorted pixels → undistorted normalised coordinates.

    Args:
        points_px: (B, N, 2) distorted pixel coordinates.
        K: (B, 3, 3) camera matrices.
        dist: (B, D) OpenCV distortion, D in {4, 5, 8, 12, 14}.
        num_iters: fixed-point iterations (OpenCV's iterative scheme).

    Returns:
        (B, N, 2) normalised coordinates; NaN in, NaN out.
    """
    s = check_shape(points_px, "B N 2", "points_px")
    check_shape(K, "B 3 3", "K", s)
    check_shape(dist, "B D", "dist", s)
    return undistort_points(points_px, K, dist, new_K=_eye_like(K), num_iters=num_iters)


def distort_normalized(xy: torch.Tensor, K: torch.Tensor, dist: torch.Tensor) -> torch.Tensor:
    """Undistorted normalised coordinates → distorted pixels.

    Args:
        xy: (B, N, 2) normalised coordinates.
        K: (B, 3, 3).
        dist: (B, D).

    Returns:
        (B, N, 2) pixels.
    """
    s = check_shape(xy, "B N 2", "xy")
    check_shape(K, "B 3 3", "K", s)
    check_shape(dist, "B D", "dist", s)
    return distort_points(xy, K, dist, new_K=_eye_like(K))


def project_points(points_cam: torch.Tensor, K: torch.Tensor, dist: torch.Tensor) -> torch.Tensor:
    """Camera-frame points (mm) → distorted pixels.

    Args:
        points_cam: (B, N, 3) points in camera coordinates (z > 0 in front).
        K: (B, 3, 3).
        dist: (B, D).

    Returns:
        (B, N, 2) pixels (NaN-free but meaningless where z <= 0).
    """
    check_shape(points_cam, "B N 3", "points_cam")
    xy = points_cam[..., :2] / points_cam[..., 2:3]
    return distort_normalized(xy, K, dist)
