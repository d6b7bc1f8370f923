"""Planar pose of square markers: both IPPE solutions, batched (SPEC §4.2).

IPPE (Collins & Bartoli, "Infinitesimal Plane-based Pose Estimation", IJCV
2014) gives, for a planar target seen by a calibrated camera, the two
rotations that explain the homography's first-order behaviour at the target
centre; OpenCV's ``SOLVEPNP_IPPE_SQUARE`` is the square-marker case. This
module computes the same two solutions for every (frame, camera, marker)
entry at once, in closed form (no iteration, no per-entry Python), in float64.

Steps for each marker, from its four undistorted normalised corners:

1. homography H from the canonical square to the image (exact through the
   four corners; the square-to-quad projective map in closed form);
2. Jacobian J of H at the square centre and the centre's image v;
3. ``Rv``, the smallest rotation taking the optical axis to the ray through
   v; ``A = B⁻¹ J`` with ``B = [I | −v] Rv[:, :2]`` is a scaled 2×2 block of
   a rotation; its two completions to SO(3) are the two solutions;
4. the translation of each rotation by linear least squares over the four
   corners (closed form of the 3×3 normal equations).

Convention: marker frame and corner order of SPEC §2 — corners top-left,
top-right, bottom-right, bottom-left at (−s/2, s/2, 0), (s/2, s/2, 0),
(s/2, −s/2, 0), (−s/2, −s/2, 0); ``R`` maps marker to camera coordinates (its
columns are the marker axes in the camera frame), ``t`` is the marker centre
in the camera frame in mm. Solution order: ``u = 0`` has the lower
reprojection error (RMS over the 8 coordinates, in distorted pixels, as
``cv2.solvePnPGeneric`` reports it), ``u = 1`` the other.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ._checks import check_shape
from .geometry.camera import UNDISTORT_ITERS, distort_normalized, undistort_to_normalized

__all__ = [
    "PoseSolutions",
    "square_object_points",
    "square_homography",
    "ippe_square",
    "reprojection_rmse",
    "solve_marker_poses",
]


@dataclass
class PoseSolutions:
    """Both planar-pose solutions of every entry.

    Attributes:
        R: (..., 2, 3, 3) marker→camera rotations, u = 0 best reprojection.
        t: (..., 2, 3) marker centres in camera coordinates (mm, at the size
            the poses were solved for).
        reproj_err: (..., 2) RMS reprojection error (px).
        visible: bool (...) entries with four finite corners; NaN elsewhere.
    """

    R: torch.Tensor
    t: torch.Tensor
    reproj_err: torch.Tensor
    visible: torch.Tensor

    def to(self, *args, **kwargs) -> "PoseSolutions":
        return PoseSolutions(self.R.to(*args, **kwargs), self.t.to(*args, **kwargs),
                             self.reproj_err.to(*args, **kwargs), self.visible.to(kwargs.get("device", self.visible.device)))


def square_object_points(marker_size_mm: float, dtype=torch.float64, device=None) -> torch.Tensor:
    """(4, 3) marker corners in the marker frame (SPEC §2 order), mm."""
    h = marker_size_mm / 2.0
    return torch.tensor([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]], dtype=dtype, device=device)


def square_homography(xy: torch.Tensor, half_size: float = 1.0) -> torch.Tensor:
    """Homography from the canonical square to four image points.

    Args:
        xy: (N, 4, 2) image points (normalised coordinates), SPEC §2 order.
        half_size: half the side of the square (its corners at ±half_size).

    Returns:
        (N, 3, 3) H with ``H[2, 2] = 1`` mapping (x, y, 1) of the square's
        plane to homogeneous image points (the projective square-to-quad map
        of Heckbert 1989, composed with the affine map square → unit square).
    """
    check_shape(xy, "N 4 2", "xy")
    x0, x1, x2, x3 = xy[..., 0].unbind(-1)
    y0, y1, y2, y3 = xy[..., 1].unbind(-1)
    dx1, dx2, dx3 = x1 - x2, x3 - x2, x0 - x1 + x2 - x3
    dy1, dy2, dy3 = y1 - y2, y3 - y2, y0 - y1 + y2 - y3
    den = dx1 * dy2 - dx2 * dy1
    g = (dx3 * dy2 - dx2 * dy3) / den
    h = (dx1 * dy3 - dx3 * dy1) / den
    # unit square (s, t): p0 = (0,0), p1 = (1,0), p2 = (1,1), p3 = (0,1)
    a, b, c = x1 - x0 + g * x1, x3 - x0 + h * x3, x0
    d, e, f = y1 - y0 + g * y1, y3 - y0 + h * y3, y0
    # model (x, y) -> (s, t) = ((x + hs) / 2hs, (hs - y) / 2hs)
    k = 0.5 / half_size
    H = torch.stack(
        [
            torch.stack([a * k, -b * k, 0.5 * (a + b) + c], -1),
            torch.stack([d * k, -e * k, 0.5 * (d + e) + f], -1),
            torch.stack([g * k, -h * k, 0.5 * (g + h) + 1.0], -1),
        ],
        -2,
    )
    return H / H[..., 2:3, 2:3]


def ippe_square(xy: torch.Tensor, marker_size_mm: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Both IPPE solutions for square markers, unsorted.

    Args:
        xy: (N, 4, 2) undistorted normalised corners, SPEC §2 order.
        marker_size_mm: side of the marker (sets the translation's scale).

    Returns:
        R: (N, 2, 3, 3) marker→camera rotations (the two completions of the
        homography's Jacobian; the solution order is not by error here).
        t: (N, 2, 3) translations (mm).

    Entries with non-finite corners give NaN. Differentiable (float64
    gradcheck) away from the fronto-parallel point where both solutions meet.
    """
    check_shape(xy, "N 4 2", "xy")
    hs = marker_size_mm / 2.0
    H = square_homography(xy, hs)
    v0, v1 = H[:, 0, 2], H[:, 1, 2]
    j00 = H[:, 0, 0] - H[:, 2, 0] * v0
    j01 = H[:, 0, 1] - H[:, 2, 1] * v0
    j10 = H[:, 1, 0] - H[:, 2, 0] * v1
    j11 = H[:, 1, 1] - H[:, 2, 1] * v1

    # Rv: the smallest rotation taking e3 to n = (v, 1)/|(v, 1)|; no singularity (nz > 0).
    s = torch.sqrt(v0 * v0 + v1 * v1 + 1.0)
    nx, ny, nz = v0 / s, v1 / s, 1.0 / s
    q = 1.0 / (1.0 + nz)
    rv00, rv01, rv02 = 1.0 - nx * nx * q, -nx * ny * q, nx
    rv10, rv11, rv12 = -nx * ny * q, 1.0 - ny * ny * q, ny
    rv20, rv21, rv22 = -nx, -ny, nz

    # B = [I | -v] Rv[:, :2], then A = B^-1 J
    b00, b01 = rv00 - v0 * rv20, rv01 - v0 * rv21
    b10, b11 = rv10 - v1 * rv20, rv11 - v1 * rv21
    bdet = b00 * b11 - b01 * b10
    i00, i01, i10, i11 = b11 / bdet, -b01 / bdet, -b10 / bdet, b00 / bdet
    a00 = i00 * j00 + i01 * j10
    a01 = i00 * j01 + i01 * j11
    a10 = i10 * j00 + i11 * j10
    a11 = i10 * j01 + i11 * j11

    # largest singular value of A
    fro = a00 * a00 + a01 * a01 + a10 * a10 + a11 * a11
    adet = a00 * a11 - a01 * a10
    gamma = torch.sqrt(0.5 * (fro + torch.sqrt(torch.clamp(fro * fro - 4.0 * adet * adet, min=0.0))))
    r00, r01, r10, r11 = a00 / gamma, a01 / gamma, a10 / gamma, a11 / gamma
    bb0 = torch.sqrt(torch.clamp(1.0 - r00 * r00 - r10 * r10, min=0.0))
    bb1 = torch.sqrt(torch.clamp(1.0 - r01 * r01 - r11 * r11, min=0.0))
    sp = r00 * r01 + r10 * r11
    bb1 = torch.where(sp > 0, -bb1, bb1)

    # two completions, in the frame of Rv
    sign = torch.tensor([1.0, -1.0], dtype=xy.dtype, device=xy.device)
    c0 = torch.stack([r00[:, None].expand(-1, 2), r10[:, None].expand(-1, 2), bb0[:, None] * sign], -1)
    c1 = torch.stack([r01[:, None].expand(-1, 2), r11[:, None].expand(-1, 2), bb1[:, None] * sign], -1)
    c2 = torch.linalg.cross(c0, c1, dim=-1)
    Rp = torch.stack([c0, c1, c2], -1)  # (N, 2, 3, 3), columns
    Rv = torch.stack(
        [torch.stack([rv00, rv01, rv02], -1), torch.stack([rv10, rv11, rv12], -1), torch.stack([rv20, rv21, rv22], -1)],
        -2,
    )
    R = Rv[:, None] @ Rp

    # translation: linear least squares over the four corners, closed form
    obj = square_object_points(marker_size_mm, xy.dtype, xy.device)[:, :2]  # (4, 2)
    P = torch.einsum("nuab,kb->nuka", R[..., :2], obj)  # (N, 2, 4, 3) rotated corners
    u = xy[:, None, :, 0]
    w = xy[:, None, :, 1]
    ex = u * P[..., 2] - P[..., 0]
    ey = w * P[..., 2] - P[..., 1]
    su, sw = u.sum(-1), w.sum(-1)
    bx, by = ex.sum(-1), ey.sum(-1)
    bz = -(u * ex + w * ey).sum(-1)
    spread = (u * u + w * w).sum(-1) - (su * su + sw * sw) / 4.0
    tz = (bz + (su * bx + sw * by) / 4.0) / spread
    t = torch.stack([(bx + su * tz) / 4.0, (by + sw * tz) / 4.0, tz], -1)
    return R, t


def reprojection_rmse(
    R: torch.Tensor, t: torch.Tensor, corners_px: torch.Tensor, K: torch.Tensor, dist: torch.Tensor, marker_size_mm: float
) -> torch.Tensor:
    """RMS reprojection error (px) of poses, distortion included.

    Args:
        R: (N, U, 3, 3), t: (N, U, 3) poses (U solutions per entry).
        corners_px: (N, 4, 2) detected (distorted) corners.
        K: (N, 3, 3), dist: (N, D) camera of each entry.
        marker_size_mm: marker side.

    Returns:
        (N, U): ``sqrt(sum of squared coordinate errors / 8)`` — the figure
        ``cv2.solvePnPGeneric`` returns.
    """
    s = check_shape(R, "N U 3 3", "R")
    check_shape(t, "N U 3", "t", s)
    check_shape(corners_px, "N 4 2", "corners_px", s)
    N, U = s["N"], s["U"]
    obj = square_object_points(marker_size_mm, R.dtype, R.device)
    Pc = torch.einsum("nuab,kb->nuka", R, obj) + t[:, :, None, :]  # (N, U, 4, 3)
    xy = (Pc[..., :2] / Pc[..., 2:3]).reshape(N, U * 4, 2)
    px = distort_normalized(xy, K, dist).reshape(N, U, 4, 2)
    d2 = ((px - corners_px[:, None]) ** 2).sum((-1, -2))
    return torch.sqrt(d2 / 8.0)


def solve_marker_poses(
    corners_px: torch.Tensor,
    K: torch.Tensor,
    dist: torch.Tensor,
    marker_size_mm: float,
    num_iters: int = UNDISTORT_ITERS,
) -> PoseSolutions:
    """Both planar-pose solutions of every (frame, camera, marker) entry.

    Args:
        corners_px: (F, C, M, 4, 2) raw distorted pixel corners, NaN where not
            detected.
        K: (C, 3, 3) camera matrices.
        dist: (C, D) OpenCV distortion coefficients.
        marker_size_mm: nominal marker side s0 (translations scale with it).
        num_iters: undistortion iterations.

    Returns:
        PoseSolutions with R (F, C, M, 2, 3, 3), t (F, C, M, 2, 3),
        reproj_err (F, C, M, 2), visible (F, C, M); float64; sorted so that
        u = 0 has the lower reprojection error; NaN where not visible.
    """
    s = check_shape(corners_px, "F C M 4 2", "corners_px")
    check_shape(K, "C 3 3", "K", s)
    check_shape(dist, "C D", "dist", s)
    F, C, M = s["F"], s["C"], s["M"]
    dev = corners_px.device
    dt = torch.float64
    corners = corners_px.to(dt)
    K = K.to(device=dev, dtype=dt)
    dist = dist.to(device=dev, dtype=dt)
    visible = torch.isfinite(corners).all(-1).all(-1)

    R_out = torch.full((F, C, M, 2, 3, 3), float("nan"), dtype=dt, device=dev)
    t_out = torch.full((F, C, M, 2, 3), float("nan"), dtype=dt, device=dev)
    e_out = torch.full((F, C, M, 2), float("nan"), dtype=dt, device=dev)
    idx = visible.nonzero(as_tuple=True)
    if idx[0].numel():
        cam = idx[1]
        cx = corners[idx]  # (n, 4, 2)
        Kn, dn = K[cam], dist[cam]
        xy = undistort_to_normalized(cx, Kn, dn, num_iters=num_iters)
        R, t = ippe_square(xy, marker_size_mm)
        err = reprojection_rmse(R, t, cx, Kn, dn, marker_size_mm)
        swap = err[:, 1] < err[:, 0]
        order = torch.stack([swap.long(), (~swap).long()], -1)  # (n, 2): which solution goes to u=0, u=1
        R = torch.take_along_dim(R, order[:, :, None, None], dim=1)
        t = torch.take_along_dim(t, order[:, :, None], dim=1)
        err = torch.take_along_dim(err, order, dim=1)
        R_out[idx], t_out[idx], e_out[idx] = R, t, err
    return PoseSolutions(R_out, t_out, e_out, visible)
