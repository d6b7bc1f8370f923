"""A planar object's pose from its image: one homography (DLT) per view, batched.

The closed-form starting pose of a flat object (a ChArUco board, the board's marker centres) seen by
a calibrated camera: the bundle adjustment's board start (:func:`tensorhand.ba.api.board_problem`)
and the whole-board registration residuals (:func:`tensorhand.registration.board_registration_residuals`)
both use it.

Convention: object frame with the plane at z = 0 (mm); the pose maps object → camera,
``p_cam = R @ X + t``, with the object in front of the camera (``t_z > 0``).
"""

from __future__ import annotations

import numpy as np
import torch

from .._checks import check_shape
from .rotations import project_to_so3

__all__ = ["planar_poses"]


def planar_poses(xy: np.ndarray, X: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched planar pose from a homography (DLT), for starting values.

    The plane points are scaled to unit size before the DLT (its normal equations are then well
    conditioned); the homography's first two columns, scaled to unit length on average, give the
    rotation's first two columns (projected onto SO(3)) and the third its translation.

    Args:
        xy: (B, N, 2) undistorted normalised image points.
        X: (N, 2) or (B, N, 2) plane points (z = 0) in the object frame (mm).
        w: (B, N) weights (0 = unused point; NaN-safe).

    Returns:
        R (B, 3, 3), t (B, 3) object→camera (t_z > 0); NaN where fewer than 4 points.

    Examples:
        >>> X = np.array([[-10.0, -10.0], [10.0, -10.0], [10.0, 10.0], [-10.0, 10.0]])
        >>> xy = X[None] / 100.0                      # the square 100 mm in front of the camera, head-on
        >>> R, t = planar_poses(xy, X, np.ones((1, 4)))
        >>> np.allclose(R[0], np.eye(3)), np.allclose(t[0], [0.0, 0.0, 100.0])
        (True, True)
    """
    d = check_shape(xy, "B N 2", "xy")
    check_shape(w, "B N", "w", d)
    B, N = d["B"], d["N"]
    X = np.broadcast_to(X, (B, N, 2))
    s = max(float(np.abs(X).max()), 1e-9)
    Xn = X / s
    w = np.where(np.isfinite(xy).all(-1), w, 0.0)
    xy = np.nan_to_num(xy)
    o, z = np.ones((B, N)), np.zeros((B, N))
    x, y = xy[..., 0], xy[..., 1]
    a1 = np.stack([Xn[..., 0], Xn[..., 1], o, z, z, z, -x * Xn[..., 0], -x * Xn[..., 1], -x], -1)
    a2 = np.stack([z, z, z, Xn[..., 0], Xn[..., 1], o, -y * Xn[..., 0], -y * Xn[..., 1], -y], -1)
    AtA = np.einsum("bn,bni,bnj->bij", w, a1, a1) + np.einsum("bn,bni,bnj->bij", w, a2, a2)
    _, V = np.linalg.eigh(AtA)
    H = V[..., 0].reshape(B, 3, 3) @ np.diag([1.0 / s, 1.0 / s, 1.0])
    h1, h2, h3 = H[..., 0], H[..., 1], H[..., 2]
    lam = 2.0 / (np.linalg.norm(h1, axis=-1) + np.linalg.norm(h2, axis=-1))
    lam = np.where(h3[:, 2] < 0, -lam, lam)
    r1, r2 = lam[:, None] * h1, lam[:, None] * h2
    M = np.stack([r1, r2, np.cross(r1, r2)], -1)
    R = project_to_so3(torch.from_numpy(M)).numpy()
    t = lam[:, None] * h3
    bad = (w > 0).sum(1) < 4
    R[bad], t[bad] = np.nan, np.nan
    return R, t
