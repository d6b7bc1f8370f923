"""The resection of the rig check (:mod:`tensorhand.rigcheck`): each camera's pose from the hand markers.

:func:`marker_positions` and :func:`marker_rays` turn a camera's marker corners into
size-scaled centres (mm, its own frame) and the rays of the centres (the imaged
diagonals' intersection, undistorted); :func:`reference_targets` places each
(frame, marker) centre in the reference frame through the *other* cameras
(triangulated from their rays where two or more see it); :func:`camera_estimates`
fits every camera's pose to its own rays towards those points — batched
Gauss–Newton with Huber weights, over cameras and contiguous blocks of frames at
once, the blocks' spread giving the noise. The rounds and the verdict are
:func:`tensorhand.rigcheck.check_rig`.

Convention: extrinsics camera → reference (``X_ref = R X_cam − T``, SPEC Eq. 2);
positions in mm; rays in undistorted normalised coordinates; angles in degrees.
"""

from __future__ import annotations

import numpy as np
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix, rotation_matrix_to_axis_angle

from ._checks import check_shape
from .intercalib import to_reference
from .pose import solve_visible_poses

__all__ = ["marker_positions", "marker_rays", "reference_targets", "camera_estimates"]

_MAD = 1.4826          # MAD → SD of a normal


def marker_positions(corners: torch.Tensor, K: torch.Tensor, dist: torch.Tensor, size_factor: torch.Tensor,
                     marker_size_mm: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Marker centres in each camera's frame, scaled by the camera's size factor.

    Args:
        corners: (F, C, M, 4, 2) raw pixel corners, NaN where not detected.
        K, dist: (C, 3, 3), (C, D) intrinsics.
        size_factor: (C,) σ_j = s_j / s0.
        marker_size_mm: the nominal side s0.

    Returns:
        positions (F, C, M, 3) float64 mm (NaN where not visible), visible bool (F, C, M). The centre is
        the translation of the better-reprojecting planar solution (both solutions share it to
        within their depth noise, so the pose ambiguity does not matter here).
    """
    s = check_shape(corners, "F C M 4 2", "corners")
    check_shape(size_factor, "C", "size_factor", s)
    pk = solve_visible_poses(corners, K, dist, marker_size_mm)
    F, C, M = pk.visible.shape
    pos = torch.full((F * C * M, 3), float("nan"), dtype=torch.float64, device=corners.device)
    pos.index_copy_(0, pk.index, pk.t[:, 0])
    pos = pos.reshape(F, C, M, 3) * size_factor.to(pos)[None, :, None, None]
    return pos, pk.visible


def marker_rays(corners: torch.Tensor, K: torch.Tensor, dist: torch.Tensor) -> torch.Tensor:
    """Each marker centre's image in undistorted normalised coordinates (the ray it lies on).

    The image of a square's centre is the intersection of its imaged diagonals (a projective
    invariant), so it is exact whatever the marker's depth or tilt.

    Args:
        corners: (F, C, M, 4, 2) raw pixel corners (NaN = not detected).
        K, dist: (C, 3, 3), (C, D) intrinsics.

    Returns:
        (F, C, M, 2) float64, NaN where not visible.
    """
    from .geometry.camera import undistort_to_normalized

    s = check_shape(corners, "F C M 4 2", "corners")
    F, C, M = s["F"], s["C"], s["M"]
    px = corners.to(torch.float64).permute(1, 0, 2, 3, 4).reshape(C, -1, 2)
    xy = undistort_to_normalized(px, K.to(px), dist.to(px)).reshape(C, F, M, 4, 2).permute(1, 0, 2, 3, 4)
    h = torch.cat([xy, torch.ones_like(xy[..., :1])], -1)                       # homogeneous (F, C, M, 4, 3)
    d1 = torch.linalg.cross(h[..., 0, :], h[..., 2, :])                          # diagonal 0–2
    d2 = torch.linalg.cross(h[..., 1, :], h[..., 3, :])                          # diagonal 1–3
    c = torch.linalg.cross(d1, d2)
    return c[..., :2] / c[..., 2:]


def reference_targets(positions: torch.Tensor, visible: torch.Tensor, R: torch.Tensor, T: torch.Tensor,
                      others: torch.Tensor, rays: torch.Tensor | None = None,
                      min_ray_angle_deg: float = 10.0) -> tuple[torch.Tensor, torch.Tensor]:
    """For every (frame, camera c, marker): the marker centre in the reference frame seen by the others.

    With ``rays``: triangulated from the rays of the cameras in ``others`` (other than c) that see it
    (least-squares intersection; depth-free, so free of the view-dependent depth bias of single small
    markers), used only where at least two such rays span ``min_ray_angle_deg``. Without: the mean of
    their reference-frame positions (each camera's own depth).

    Args:
        positions: (F, C, M, 3) size-scaled marker centres per camera (mm).
        visible: bool (F, C, M).
        R, T: (C, 3, 3), (C, 3) the rig's extrinsics, camera → reference.
        others: bool (C,) cameras whose extrinsics define the reference frame (registered, not excluded).
        rays: optional (F, C, M, 2) normalised marker-centre rays (:func:`marker_rays`).
        min_ray_angle_deg: the rays must span at least this angle to triangulate.

    Returns:
        targets (F, C, M, 3) mm and ``use`` bool (F, C, M): seen by c and triangulated by the others (with
        ``rays``) or seen by at least one of them (without).
    """
    s = check_shape(positions, "F C M 3", "positions")
    check_shape(visible, "F C M", "visible", s)
    check_shape(others, "C", "others", s)
    R, T = R.to(positions), T.to(positions)
    P = to_reference(positions, R, T)                                            # (F, C, M, 3) reference frame
    w = (visible & others[None, :, None]).to(positions.dtype)
    Pz = torch.where(w[..., None] > 0, P, torch.zeros_like(P))
    S, W = (w[..., None] * Pz).sum(1, keepdim=True), w.sum(1, keepdim=True)      # (F, 1, M, 3), (F, 1, M)
    S_oth, W_oth = S - w[..., None] * Pz, W - w                                  # without camera c itself
    target = S_oth / W_oth.clamp_min(1.0)[..., None]
    if rays is not None:
        check_shape(rays, "F C M 2", "rays", s)
        d = torch.cat([torch.nan_to_num(rays.to(positions)), torch.ones_like(rays[..., :1]).to(positions)], -1)
        d = torch.einsum("cij,fcmj->fcmi", R, d)
        d = d / d.norm(dim=-1, keepdim=True)                                     # ray directions, reference frame
        Q = torch.eye(3, dtype=d.dtype, device=d.device) - d[..., :, None] * d[..., None, :]   # (F, C, M, 3, 3)
        o = -T                                                                   # camera centres (C, 3)
        wQ = w[..., None, None] * Q
        Qo = torch.einsum("fcmij,cj->fcmi", wQ, o)
        A = wQ.sum(1, keepdim=True) - wQ                                         # leave camera c out
        b = Qo.sum(1, keepdim=True) - Qo
        # conditioning: the smallest eigenvalue of Σ (I − d dᵀ) ≥ sin²(angle) for two rays
        lam = torch.linalg.eigvalsh(A)[..., 0]
        good = (W_oth > 1.5) & (lam > np.sin(np.deg2rad(min_ray_angle_deg)) ** 2 / 2)
        eye = torch.eye(3, dtype=d.dtype, device=d.device)
        X = torch.linalg.solve(torch.where(good[..., None, None], A, eye), torch.where(good[..., None], b, 0.0))
        return torch.where(good[..., None], X, target), visible & good
    return target, visible & (W_oth > 0.5)


def _skew(v: torch.Tensor) -> torch.Tensor:
    z = torch.zeros_like(v[..., 0])
    return torch.stack([torch.stack([z, -v[..., 2], v[..., 1]], -1), torch.stack([v[..., 2], z, -v[..., 0]], -1),
                        torch.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def _masked_median(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Median over the last axis of the entries with w > 0 (NaN where none)."""
    return torch.where(w > 0, x, torch.nan).nanmedian(-1).values


def _gn_poses(x: torch.Tensor, X: torch.Tensor, w: torch.Tensor, group: torch.Tensor, G: int, A0: torch.Tensor,
              b0: torch.Tensor, iters: int, huber: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Robust Gauss–Newton on camera poses (camera ← reference: ``Y = A X + b``) from 2D–3D points.

    x (C, N, 2) normalised rays, X (C, N, 3) reference-frame points, w (C, N) 0/1, group (N,) int in [0, G)
    (the pose each point belongs to), A0 (C, 3, 3), b0 (C, 3) start for every group. Returns A (C, G, 3, 3),
    b (C, G, 3) and the points per group (C, G). Huber weights beyond ``huber`` × the robust residual scale.
    """
    C, N = w.shape
    A = A0[:, None].expand(C, G, 3, 3).clone()
    b = b0[:, None].expand(C, G, 3).clone()
    n = w.new_zeros(C, G).index_add_(1, group, w)
    eye = torch.eye(6, dtype=x.dtype, device=x.device)
    x, X = torch.nan_to_num(x), torch.nan_to_num(X)
    for _ in range(iters):  # fixed iterations (converges in 3-5 from a few degrees); no data-dependent branch
        Y = torch.einsum("cnij,cnj->cni", A[:, group], X) + b[:, group]          # (C, N, 3) camera frame
        z = Y[..., 2].clamp_min(1e-6)
        r = Y[..., :2] / z[..., None] - x                                        # (C, N, 2)
        rn = r.norm(dim=-1)
        delta = huber * _MAD * _masked_median(rn, w).clamp_min(1e-9)[:, None]    # (C, 1)
        hw = w * torch.where(rn > delta, delta / rn.clamp_min(1e-12), torch.ones_like(rn))
        Jp = torch.zeros(C, N, 2, 3, dtype=x.dtype, device=x.device)
        Jp[..., 0, 0] = 1 / z
        Jp[..., 1, 1] = 1 / z
        Jp[..., :, 2] = -Y[..., :2] / (z ** 2)[..., None]
        J = torch.cat([-Jp @ _skew(Y), Jp], -1)                                  # (C, N, 2, 6): d r / d (ω, v)
        wJ = hw[..., None, None] * J
        H = w.new_zeros(C, G, 6, 6).index_add_(1, group, torch.einsum("cnki,cnkj->cnij", wJ, J)) + 1e-12 * eye
        g = w.new_zeros(C, G, 6).index_add_(1, group, torch.einsum("cnki,cnk->cni", wJ, r))
        d = -torch.linalg.solve(H, g[..., None])[..., 0]                          # (C, G, 6)
        dR = axis_angle_to_rotation_matrix(d[..., :3].reshape(-1, 3)).reshape(C, G, 3, 3)
        A = dR @ A
        b = torch.einsum("cgij,cgj->cgi", dR, b) + d[..., 3:]
    return A, b, n


def camera_estimates(rays: torch.Tensor, positions: torch.Tensor, visible: torch.Tensor, R: torch.Tensor,
                     T: torch.Tensor, others: torch.Tensor, blocks: int = 8, iters: int = 8,
                     huber: float = 2.0) -> dict[str, torch.Tensor]:
    """Every camera's extrinsics re-estimated from the others' marker centres (one round, batched).

    Camera c's pose is fitted (robust Gauss–Newton from the rig's pose) to its own rays
    (:func:`marker_rays`: directions, depth-free and precise to the pixel noise) towards the marker
    centres the other cameras place in the reference frame (:func:`reference_targets`) — a
    resection with the others fixed. Using rays, not c's own depths, keeps out the view-dependent
    depth bias of single small markers (measured on rendered sessions: a Kabsch fit of c's depths
    onto the others' is 1–2° off with a rig 0.03° from the truth). The same fit on ``blocks``
    contiguous blocks of frames gives the standard error (the spread of the block estimates, so
    that slow, correlated errors within a block count fully).

    Args:
        rays: (F, C, M, 2) normalised marker-centre rays.
        positions: (F, C, M, 3) size-scaled marker centres per camera (mm).
        visible: bool (F, C, M).
        R, T: (C, 3, 3), (C, 3) the rig's extrinsics, camera → reference.
        others: bool (C,) cameras defining the reference frame.
        blocks, iters, huber: blocks of frames for the noise, Gauss–Newton iterations, Huber threshold
            (× the robust residual scale).

    Returns:
        ``R_est`` (C, 3, 3), ``T_est`` (C, 3) camera → reference (NaN where fewer than 6 points),
        ``rotvec_deg`` (C, 3) the rotation change ``R_est R_rigᵀ`` as an axis-angle vector,
        ``rotation_deg``, ``translation_mm`` (C,) the change (angle; distance of the camera centres),
        ``rotation_se_deg``, ``translation_se_mm``, ``rotation_spread_deg``, ``translation_spread_mm``
        (C,) (SE and SD of the block estimates), ``n_frames`` int (C,).
    """
    s = check_shape(rays, "F C M 2", "rays")
    check_shape(positions, "F C M 3", "positions", s)
    F, C, M = s["F"], s["C"], s["M"]
    tgt, use = reference_targets(positions, visible, R, T, others, rays)
    use = use & torch.isfinite(rays).all(-1)
    x = rays.permute(1, 0, 2, 3).reshape(C, F * M, 2)
    X = tgt.permute(1, 0, 2, 3).reshape(C, F * M, 3)
    w = use.permute(1, 0, 2).reshape(C, F * M).to(rays.dtype)
    K = max(1, min(int(blocks), F))
    frame = torch.arange(F, device=rays.device).repeat_interleave(M)
    group = torch.cat([torch.zeros_like(frame), 1 + (frame * K) // F])           # 0: all frames; 1..K: blocks
    A0, b0 = R.transpose(-1, -2), torch.einsum("cji,cj->ci", R, T)               # camera ← reference
    A, b, n = _gn_poses(torch.cat([x, x], 1), torch.cat([X, X], 1), torch.cat([w, w], 1), group, K + 1, A0, b0,
                        iters, huber)
    R_g, T_g = A.transpose(-1, -2), torch.einsum("cgji,cgj->cgi", A, b)        # (C, G, 3, 3), (C, G, 3)
    rv = rotation_matrix_to_axis_angle((R_g @ R.transpose(-1, -2)[:, None]).reshape(-1, 3, 3)).reshape(C, K + 1, 3)
    ok = n >= 6
    nan = torch.tensor(float("nan"), dtype=rays.dtype, device=rays.device)
    rv = torch.where(ok[..., None], rv, nan)
    ctr = torch.where(ok[..., None], -T_g, nan)                                  # camera centres in the reference
    okb = ok[:, 1:]
    kb = okb.sum(1).to(rays.dtype)

    def spread(v):  # (C, K, 3) block values → SD of the blocks (norm over components) and SE of their mean
        m = torch.where(okb[..., None], v, 0.0).sum(1) / kb.clamp_min(1)[:, None]
        var = (torch.where(okb[..., None], v - m[:, None], 0.0) ** 2).sum(1) / (kb - 1).clamp_min(1)[:, None]
        sd = var.sum(-1).sqrt()
        return torch.where(kb > 1, sd, nan), torch.where(kb > 1, sd / kb.sqrt(), nan)

    rsp, rse = spread(rv[:, 1:])
    tsp, tse = spread(ctr[:, 1:])
    frames_seen = use.any(2).sum(0)
    return dict(R_est=torch.where(ok[:, 0, None, None], R_g[:, 0], nan),
                T_est=torch.where(ok[:, 0, None], T_g[:, 0], nan),
                rotvec_deg=torch.rad2deg(rv[:, 0]), rotation_deg=torch.rad2deg(rv[:, 0].norm(dim=-1)),
                translation_mm=(T_g[:, 0] - T).norm(dim=-1).where(ok[:, 0], nan),
                rotation_se_deg=torch.rad2deg(rse), translation_se_mm=tse,
                rotation_spread_deg=torch.rad2deg(rsp), translation_spread_mm=tsp, n_frames=frames_seen)
