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

__all__ = [
    "undistort_to_normalized", "undistort_components", "distort_normalized", "project_points",
    "UNDISTORT_ITERS", "NEWTON_ITERS",
]

#: Fixed-point iterations of kornia's undistortion (used for distortion models
#: with more than 5 coefficients). OpenCV's default is 5, too few for strongly
#: distorted action-camera lenses away from the image centre.
UNDISTORT_ITERS = 20
#: Newton iterations of the fast path (k1, k2, p1, p2, k3), after one radial
#: fixed-point step: 4 converge over a whole 5K frame at f = 1800 px with
#: k1 = -0.3, k2 = 0.1 (tests/geometry); one more for margin.
NEWTON_ITERS = 5


def undistort_components(
    xd: torch.Tensor, yd: torch.Tensor, k1, k2, p1, p2, k3, iters: int = NEWTON_ITERS
) -> tuple[torch.Tensor, torch.Tensor]:
    """Invert OpenCV's 5-coefficient distortion by Newton's method.

    Works on separate, contiguous x and y tensors (any broadcastable shapes
    for the coefficients), which is several times faster on the CPU than the
    interleaved ``(..., 2)`` layout. kornia and OpenCV use a fixed-point
    iteration, which converges linearly and needs ~20 steps for action-camera
    lenses; Newton with the analytic 2×2 Jacobian converges quadratically.

    Args:
        xd, yd: distorted normalised coordinates ``((u − cx)/fx, (v − cy)/fy)``.
        k1, k2, p1, p2, k3: coefficients (tensors broadcastable to xd, or floats).
        iters: Newton steps (after one radial fixed-point step).

    Returns:
        (x, y) undistorted normalised coordinates; NaN where Newton did not
        converge (last step ≥ 1e-10 normalised units): a pixel beyond the
        lens model's largest distorted radius has no preimage.
    """
    r2 = xd * xd + yd * yd
    inv = 1.0 / (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3)))
    x, y = xd * inv, yd * inv  # one fixed-point step (radial part) as the starting point
    for _ in range(iters):
        xx, yy, xy = x * x, y * y, x * y
        r2 = xx + yy
        rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        drad = 2.0 * (k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2))
        fx = x * rad + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx) - xd
        fy = y * rad + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy - yd
        a = rad + xx * drad + 2.0 * p1 * y + 6.0 * p2 * x
        b = xy * drad + 2.0 * (p1 * x + p2 * y)
        d = rad + yy * drad + 6.0 * p1 * y + 2.0 * p2 * x
        det = a * d - b * b
        dx = (d * fx - b * fy) / det
        dy = (a * fy - b * fx) / det
        x = x - dx
        y = y - dy
    # converged = the last Newton step is negligible (quadratic convergence) on a regular Jacobian; a pixel
    # outside the image of the lens model (beyond its maximal distorted radius) has no preimage and never converges
    bad = ~((dx.abs() + dy.abs() < 1e-10) & (det > 0))
    return x.masked_fill(bad, float("nan")), y.masked_fill(bad, float("nan"))


def _eye_like(K: torch.Tensor) -> torch.Tensor:
    return torch.eye(3, dtype=K.dtype, device=K.device).expand_as(K)


def undistort_to_normalized(
    points_px: torch.Tensor, K: torch.Tensor, dist: torch.Tensor, num_iters: int = UNDISTORT_ITERS
) -> torch.Tensor:
    """Distorted pixels → undistorted normalised coordinates.

    5-coefficient models (the ``calibrateCamera`` default) use the Newton
    solver :func:`undistort_components`; richer models kornia's fixed-point
    iteration with ``num_iters`` steps.

    Args:
        points_px: (B, N, 2) distorted pixel coordinates.
        K: (B, 3, 3) camera matrices.
        dist: (B, D) OpenCV distortion, D in {4, 5, 8, 12, 14}.
        num_iters: fixed-point iterations (OpenCV's iterative scheme).

    Returns:
        (B, N, 2) normalised coordinates; NaN in, NaN out.

    Examples:
        >>> import torch
        >>> K = torch.tensor([[[1000.0, 0, 640], [0, 1000.0, 360], [0, 0, 1]]], dtype=torch.float64)
        >>> dist = torch.tensor([[-0.2, 0.05, 0.0, 0.0, 0.0]], dtype=torch.float64)
        >>> xy = torch.tensor([[[0.3, -0.2]]], dtype=torch.float64)
        >>> px = distort_normalized(xy, K, dist)  # the forward model ...
        >>> [round(v, 9) for v in undistort_to_normalized(px, K, dist)[0, 0].tolist()]  # ... inverted
        [0.3, -0.2]
    """
    s = check_shape(points_px, "B N 2", "points_px")
    check_shape(K, "B 3 3", "K", s)
    check_shape(dist, "B D", "dist", s)
    if dist.shape[-1] > 5 and bool((dist[..., 5:] != 0).any()):
        return undistort_points(points_px, K, dist, new_K=_eye_like(K), num_iters=num_iters)
    d = torch.nn.functional.pad(dist, (0, max(0, 5 - dist.shape[-1])))[..., :5, None]  # (B, 5, 1)
    xd = (points_px[..., 0] - K[:, 0, 2:3]) / K[:, 0, 0:1]
    yd = (points_px[..., 1] - K[:, 1, 2:3]) / K[:, 1, 1:2]
    x, y = undistort_components(xd, yd, d[:, 0], d[:, 1], d[:, 2], d[:, 3], d[:, 4])
    return torch.stack([x, y], -1)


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

    Examples:
        >>> import torch
        >>> K = torch.tensor([[[1000.0, 0, 640], [0, 1000.0, 360], [0, 0, 1]]], dtype=torch.float64)
        >>> dist = torch.zeros(1, 5, dtype=torch.float64)
        >>> project_points(torch.tensor([[[10.0, -5.0, 200.0]]], dtype=torch.float64), K, dist).tolist()
        [[[690.0, 335.0]]]
    """
    check_shape(points_cam, "B N 3", "points_cam")
    xy = points_cam[..., :2] / points_cam[..., 2:3]
    return distort_normalized(xy, K, dist)
