"""The rig checked against the hand session itself (issue 15, item 4).

A camera knocked between the board recording and the hand recording keeps
its board extrinsics in the rig, and the engine measures the hand through a
wrong pose. The hand session constrains every camera's pose on its own: each
(frame, marker) seen by a camera and by others gives the marker's centre in
the reference frame through the other cameras (triangulated from their rays;
only markers two or more of them see count) and, in the
camera itself, the ray it lies on (the intersection of the imaged
diagonals). A robust resection of each camera against those points — its
pose fitted to its own rays, the others fixed (batched Gauss–Newton, Huber
weights) — re-estimates its extrinsics; the same fit on blocks of frames
gives the noise. Rays rather than single-marker depths because the depths
of small markers carry view-dependent biases of a millimetre or two, which
tilted a depth-based (Kabsch) estimate by 1–2° on rendered sessions whose
board rig was 0.03° from the truth; with rays the unbumped change is
0.02–0.26° there.

A camera is flagged when its estimated change exceeds both ``n_sigma`` times
the standard error of the estimate (from the spread of the block estimates)
and an absolute floor (0.5° / 3 mm by default: the residual biases of the
method). A bumped camera biases the others' estimates (it is among their
"others"), so the check runs in rounds: while a camera is flagged, one camera
leaves the set of cameras that define the reference frame, and the rest are
estimated again. A bumped reference
camera shows as a reference whose pose, as the others see it, is not the
identity. The camera that leaves is the flagged one whose absence makes the
remaining cameras most consistent (smallest worst margin): a bumped camera's
error leaks into the others' estimates through the points it helps
triangulate, so the largest own change does not always point at it.

Convention: extrinsics as the rig stores them, camera → reference
(``X_ref = R X_cam − T``, SPEC Eq. 2); positions in mm (marker centres scaled
by the camera's size factor σ_j = s_j / s0, SPEC §4.3); rays in undistorted
normalised coordinates; angles in degrees.

:func:`marker_positions`, :func:`marker_rays` (corners + intrinsics → centres, rays),
:func:`reference_targets` (the others' view of each centre), :func:`camera_estimates`
(one round, batched over cameras and blocks), :func:`check_rig` (the rounds and the verdict,
tensors in, :class:`RigCheck` out), :func:`check_rig_on_detections` (a ``Detections`` + ``Rig``),
and :func:`recalibrated_rig` (the rig with the flagged cameras re-estimated).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix, rotation_matrix_to_axis_angle

from ._checks import check_shape
from .errors import InputError
from .intercalib import to_reference
from .io.detections import Detections
from .io.rig import CameraModel, Rig
from .pose import _one_thread, solve_visible_poses
from .rig_tensors import rig_tensors

__all__ = ["RigCheck", "marker_positions", "marker_rays", "reference_targets", "camera_estimates", "check_rig",
           "check_rig_on_detections", "recalibrated_rig", "ROTATION_FLOOR_DEG", "TRANSLATION_FLOOR_MM"]

#: Absolute floors below which an estimated change is never flagged (see the module doc).
ROTATION_FLOOR_DEG = 0.5
TRANSLATION_FLOOR_MM = 3.0
_MAD = 1.4826          # MAD → SD of a normal


@dataclass
class RigCheck:
    """Per camera, its extrinsics as the hand session sees them (C cameras, rig order).

    Attributes:
        camera_names: the cameras.
        R_est, T_est: (C, 3, 3), (C, 3) extrinsics re-estimated from the hand markers with the
            other (unflagged) cameras fixed, camera → reference; NaN where not estimable.
        rotation_deg, translation_mm: (C,) the change from the rig's extrinsics to the estimate
            (rotation angle of ``R_est R_rigᵀ``; distance of the camera centres ``−T``).
        rotvec_deg: (C, 3) that rotation change as an axis-angle vector in the reference frame.
        rotation_se_deg, translation_se_mm: (C,) standard errors of the estimate (from the spread
            of the estimates on contiguous blocks of frames).
        rotation_spread_deg, translation_spread_mm: (C,) SD of the block estimates.
        n_frames: int (C,) frames that gave an estimate.
        flagged: bool (C,) the change exceeds its noise and the floors.
        threshold_deg, threshold_mm: (C,) what the change had to exceed.
        reference: index of the reference camera.
        excluded: cameras taken out of the set that defines the reference frame, in the order the rounds
            flagged them.
    """

    camera_names: list[str]
    R_est: torch.Tensor
    T_est: torch.Tensor
    rotation_deg: torch.Tensor
    translation_mm: torch.Tensor
    rotvec_deg: torch.Tensor
    rotation_se_deg: torch.Tensor
    translation_se_mm: torch.Tensor
    rotation_spread_deg: torch.Tensor
    translation_spread_mm: torch.Tensor
    n_frames: torch.Tensor
    flagged: torch.Tensor
    threshold_deg: torch.Tensor
    threshold_mm: torch.Tensor
    reference: int
    excluded: list[str]

    @property
    def flagged_names(self) -> list[str]:
        return [n for n, f in zip(self.camera_names, self.flagged.tolist()) if f]

    def messages(self) -> list[str]:
        """One problem line per flagged camera (names the camera and the estimated change)."""
        out = []
        for j, n in enumerate(self.camera_names):
            if not bool(self.flagged[j]):
                continue
            ref = " (the reference camera: the other cameras agree with each other, not with it)" \
                if j == self.reference else ""
            out.append(f"camera {n!r}{ref}: its extrinsics disagree with the other cameras on the hand markers — "
                       f"estimated change {float(self.rotation_deg[j]):.2f}° "
                       f"(± {float(self.rotation_se_deg[j]):.2f}) "
                       f"and {float(self.translation_mm[j]):.1f} mm (± {float(self.translation_se_mm[j]):.1f}) "
                       f"over {int(self.n_frames[j])} frames; was the camera moved after the board recording? "
                       "(--recalibrate-from-hand re-estimates it from the hand session)")
        return out

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready per-camera summary."""
        def f(x):
            x = float(x)
            return x if np.isfinite(x) else None

        cams = {}
        for j, n in enumerate(self.camera_names):
            cams[n] = {"flagged": bool(self.flagged[j]), "reference": j == self.reference,
                       "rotation_change_deg": f(self.rotation_deg[j]),
                       "rotation_change_vector_deg": [f(v) for v in self.rotvec_deg[j]],
                       "translation_change_mm": f(self.translation_mm[j]),
                       "rotation_se_deg": f(self.rotation_se_deg[j]), "translation_se_mm": f(self.translation_se_mm[j]),
                       "rotation_spread_deg": f(self.rotation_spread_deg[j]),
                       "translation_spread_mm": f(self.translation_spread_mm[j]),
                       "threshold_deg": f(self.threshold_deg[j]), "threshold_mm": f(self.threshold_mm[j]),
                       "n_frames": int(self.n_frames[j])}
        return {"method": "resection of each camera's marker-centre rays against the centres the other "
                          "cameras triangulate (others fixed), noise from blocks of frames", "cameras": cams,
                "flagged": self.flagged_names,
                "excluded_from_reference_set": list(self.excluded)}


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


def check_rig(rays: torch.Tensor, positions: torch.Tensor, visible: torch.Tensor, R: torch.Tensor,
              T: torch.Tensor, registered: torch.Tensor, reference: int, camera_names: Sequence[str] | None = None,
              *, n_sigma: float = 3.0, rotation_floor_deg: float = ROTATION_FLOOR_DEG,
              translation_floor_mm: float = TRANSLATION_FLOOR_MM, min_frames: int = 10, blocks: int = 8,
              max_frames: int = 1000) -> RigCheck:
    """Each registered camera's extrinsics against the other cameras on the hand markers.

    Args:
        rays: (F, C, M, 2) normalised marker-centre rays, :func:`marker_rays`.
        positions: (F, C, M, 3) size-scaled marker centres per camera (mm), :func:`marker_positions`.
        visible: bool (F, C, M).
        R, T: (C, 3, 3), (C, 3) the rig's extrinsics (camera → reference; identity / 0 for the reference).
        registered: bool (C,) cameras with extrinsics (the reference included).
        reference: the reference camera's index.
        camera_names: names for the messages (default ``cam0`` …).
        n_sigma: a change is flagged beyond ``n_sigma`` standard errors of its estimate …
        rotation_floor_deg, translation_floor_mm: … and beyond these absolute floors.
        min_frames: frames a camera needs to be judged at all (fewer: never flagged).
        blocks: blocks of frames whose spread gives the noise (:func:`camera_estimates`).
        max_frames: longer sessions are checked on this many evenly spaced frames (bounded memory;
            a rig change is the same in every frame).

    Returns:
        :class:`RigCheck` (tensors on the inputs' device, float64).
    """
    s = check_shape(positions, "F C M 3", "positions")
    check_shape(rays, "F C M 2", "rays", s)
    check_shape(registered, "C", "registered", s)
    C, F = s["C"], s["F"]
    if F > max_frames:  # evenly spaced frames
        keep = torch.linspace(0, F - 1, max_frames, device=positions.device).round().long()
        rays, positions, visible = rays[keep], positions[keep], visible[keep]
    names = list(camera_names) if camera_names is not None else [f"cam{j}" for j in range(C)]
    if len(names) != C:
        raise InputError(f"check_rig: {len(names)} camera names for {C} cameras")
    positions, rays = positions.to(torch.float64), rays.to(torch.float64)
    R, T = R.to(positions), T.to(positions)
    registered = registered.to(device=positions.device, dtype=torch.bool)
    def evaluate(excl: list[int]):
        others = registered.clone()
        others[excl] = False
        # small ops: one CPU thread (OpenMP barriers stall on a busy machine; measured 1.2 s vs 8 s on 2 cores)
        with _one_thread(positions.device.type == "cpu"):
            est = camera_estimates(rays, positions, visible, R, T, others, blocks)
        thr_r = torch.clamp(n_sigma * est["rotation_se_deg"], min=rotation_floor_deg)
        thr_t = torch.clamp(n_sigma * est["translation_se_mm"], min=translation_floor_mm)
        margin = torch.nan_to_num(torch.maximum(est["rotation_deg"] / thr_r, est["translation_mm"] / thr_t))
        margin = torch.where(registered & (est["n_frames"] >= min_frames), margin, 0.0)
        return est, thr_r, thr_t, margin

    excluded: list[int] = []
    est, thr_r, thr_t, margin = evaluate(excluded)
    while True:  # rounds: one camera leaves the set defining the reference frame per round (≤ C rounds)
        rest = registered.clone()
        rest[excluded] = False
        if not bool((margin[rest] > 1.0).any()) or int(rest.sum()) <= 2:  # keep two cameras defining the frame
            break
        # the camera that leaves is the one whose absence makes the rest most consistent (a bumped camera's
        # error leaks into the others' estimates through the points it helps triangulate, so the largest own
        # change does not always point at it)
        best = None
        for k in torch.nonzero(rest & (margin > 1.0)).flatten().tolist():  # the flagged ones, one evaluation each
            trial = evaluate(excluded + [k])
            keep = rest.clone()
            keep[k] = False
            # ties (e.g. three cameras: without k nobody is judged) go to the largest own change
            score = (float(trial[3][keep].max()), -float(margin[k]))
            if best is None or score < best[0]:
                best = (score, k, trial)
        excluded.append(best[1])
        est, thr_r, thr_t, margin = best[2]
    flagged = margin > 1.0
    return RigCheck(names, flagged=flagged, threshold_deg=thr_r, threshold_mm=thr_t, reference=int(reference),
                    excluded=[names[j] for j in excluded], **est)


def check_rig_on_detections(det: Detections, rig: Rig, marker_ids: Sequence[int] | None = None,
                            device: str | torch.device | None = None, **kwargs: Any) -> RigCheck:
    """:func:`check_rig` on a session's detections and the rig the engine used.

    Args:
        det: the hand session's detections.
        rig: intrinsics, extrinsics and size factors of its cameras.
        marker_ids: the markers to use (default: all in the detections, e.g. the layout's).
        device: torch device (default: CPU).
        **kwargs: :func:`check_rig`'s options.
    """
    names = list(det.camera_names)
    rig.check_cameras(names, "rig check")
    dev = torch.device(device or "cpu")
    corners = torch.as_tensor(np.asarray(det.corners), device=dev)
    if marker_ids is not None:
        slot = {int(m): i for i, m in enumerate(det.marker_ids)}
        corners = corners[:, :, [slot[int(m)] for m in marker_ids if int(m) in slot]]
    rt = rig_tensors(rig, names)
    pos, vis = marker_positions(corners, rt.K.to(dev), rt.dist.to(dev), rt.size_factor.to(dev), rig.marker_size_mm)
    rays = marker_rays(corners, rt.K.to(dev), rt.dist.to(dev))
    return check_rig(rays, pos, vis, rt.R.to(dev), rt.T.to(dev), rt.has_extrinsics.to(dev), int(rt.reference), names,
                     **kwargs)


def recalibrated_rig(rig: Rig, check: RigCheck, cameras: Sequence[str] | None = None) -> Rig:
    """The rig with the flagged cameras' extrinsics replaced by their hand-session estimates.

    The other cameras keep theirs. When the reference camera is among them, the reference frame is its
    own by definition: every other camera is re-expressed in it instead (``R_k ← R_refᵀ R_k``,
    ``T_k ← R_refᵀ (T_k − T_ref)`` with the reference's estimate), which is the same geometry.

    Args:
        rig: the rig the check ran on.
        check: :func:`check_rig`'s result on it.
        cameras: the cameras to replace (default: the flagged ones).
    """
    todo = list(check.flagged_names if cameras is None else cameras)
    idx = {n: j for j, n in enumerate(check.camera_names)}
    cams = dict(rig.cameras)

    def put(n, Rn, Tn):
        c = cams[n]
        before = {"R_to_ref": np.asarray(c.R_to_ref).tolist(), "T_to_ref": np.asarray(c.T_to_ref).tolist()} \
            if c.has_extrinsics else None
        cams[n] = CameraModel(n, c.K, c.dist, c.width, c.height, np.asarray(Rn, np.float64),
                              np.asarray(Tn, np.float64), c.marker_size_mm,
                              {**c.extra, "extrinsics_from": "hand session (tensorhand.rigcheck)",
                               "extrinsics_before_recalibration": before})

    for n in todo:
        if n not in idx or not np.isfinite(check.R_est[idx[n]].cpu().numpy()).all():
            raise InputError(f"recalibrate from hand: camera {n!r} has no hand-session estimate "
                             f"(too few frames shared with the other cameras)")
    for n in todo:
        if n != rig.reference_camera:
            j = idx[n]
            put(n, check.R_est[j].cpu().numpy(), check.T_est[j].cpu().numpy())
    if rig.reference_camera in todo:
        j = idx[rig.reference_camera]
        Rr, Tr = check.R_est[j].cpu().numpy(), check.T_est[j].cpu().numpy()
        for n, c in list(cams.items()):
            if n == rig.reference_camera or not c.has_extrinsics:
                continue
            put(n, Rr.T @ c.R_to_ref, Rr.T @ (c.T_to_ref - Tr))
    return Rig(rig.reference_camera, rig.marker_size_mm, cams,
               {**rig.extra, "recalibrated_from_hand": todo})
