"""The rig checked against the hand session itself (issue 15, item 4).

A camera knocked between the board recording and the hand recording keeps
its board extrinsics in the rig, and the engine measures the hand through a
wrong pose. The hand session constrains every camera's pose on its own: each
(frame, marker) seen by a camera and by at least one other gives the marker's
centre twice — in that camera's frame, and in the reference frame through the
other cameras' extrinsics. Per frame, a rigid fit (Kabsch, the markers of that
frame) of the first onto the second re-estimates the camera's extrinsics with
the others fixed; the median over frames is the estimate, the spread over
frames its noise.

A camera is flagged when its estimated change exceeds both ``n_sigma`` times
the standard error of that median and an absolute floor (0.5° / 3 mm by
default: frames of one session are not independent, and single-marker depths
carry view-dependent biases of a few tenths of a degree). A bumped camera
biases the others' estimates (it is among their "others"), so the check runs
in rounds: the camera flagged with the largest margin leaves the set of
cameras that define the reference frame, and the rest are estimated again,
until no camera is flagged. A bumped reference camera shows as a reference
whose pose, as the others see it, is not the identity.

Convention: extrinsics as the rig stores them, camera → reference
(``X_ref = R X_cam − T``, SPEC Eq. 2); positions in mm (marker centres scaled
by the camera's size factor σ_j = s_j / s0, SPEC §4.3); angles in degrees.

:func:`marker_positions` (corners + intrinsics → positions),
:func:`camera_estimates` (one round, batched over frames and cameras),
:func:`check_rig` (the rounds and the verdict, tensors in, :class:`RigCheck` out),
:func:`check_rig_on_detections` (a ``Detections`` + ``Rig``), and
:func:`recalibrated_rig` (the rig with the flagged cameras re-estimated).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix, rotation_matrix_to_axis_angle

from ._checks import check_shape
from .errors import InputError
from .geometry.rotations import kabsch
from .intercalib import to_reference
from .io.detections import Detections
from .io.rig import CameraModel, Rig
from .pose import solve_visible_poses
from .rig_tensors import rig_tensors

__all__ = ["RigCheck", "marker_positions", "camera_estimates", "check_rig", "check_rig_on_detections",
           "recalibrated_rig", "ROTATION_FLOOR_DEG", "TRANSLATION_FLOOR_MM"]

#: Absolute floors below which an estimated change is never flagged (see the module doc).
ROTATION_FLOOR_DEG = 0.5
TRANSLATION_FLOOR_MM = 3.0
_MAD = 1.4826          # MAD → SD of a normal
_SE_MEDIAN = 1.2533    # SE of a median / SE of a mean (normal data)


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
            over frames, as if the frames were independent).
        rotation_spread_deg, translation_spread_mm: (C,) robust SD of the per-frame estimates.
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
                       f"estimated change {float(self.rotation_deg[j]):.2f}° (± {float(self.rotation_se_deg[j]):.2f}) "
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
        return {"method": "per-frame Kabsch of each camera's hand-marker centres onto the other cameras', "
                          "median over frames", "cameras": cams, "flagged": self.flagged_names,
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


def _angle_deg(R: torch.Tensor) -> torch.Tensor:
    c = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    return torch.rad2deg(torch.arccos(c))


def camera_estimates(positions: torch.Tensor, visible: torch.Tensor, R: torch.Tensor, T: torch.Tensor,
                     others: torch.Tensor, min_markers: int = 4) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per (frame, camera): that camera's extrinsics fitted to the other cameras on the frame's markers.

    For every camera c the target of marker m in frame f is the mean of its reference-frame positions
    through the cameras in ``others`` other than c; the Kabsch fit of c's own positions onto those
    targets (markers seen by c and by at least one of them) is c's extrinsics in that frame.

    Args:
        positions: (F, C, M, 3) size-scaled marker centres per camera (mm).
        visible: bool (F, C, M).
        R, T: (C, 3, 3), (C, 3) the rig's extrinsics, camera → reference.
        others: bool (C,) cameras whose extrinsics define the reference frame (registered, not excluded).
        min_markers: markers a frame needs for a fit.

    Returns:
        R_f (F, C, 3, 3), T_f (F, C, 3) (NaN where the frame gives no fit), and the per-(f, c, m) weights
        used (F, C, M) (float, 0/1).
    """
    s = check_shape(positions, "F C M 3", "positions")
    check_shape(visible, "F C M", "visible", s)
    check_shape(R, "C 3 3", "R", s)
    check_shape(T, "C 3", "T", s)
    check_shape(others, "C", "others", s)
    F, C, M = s["F"], s["C"], s["M"]
    P = to_reference(positions, R.to(positions), T.to(positions))               # (F, C, M, 3) reference frame
    w = (visible & others[None, :, None]).to(positions.dtype)                   # cameras defining the frame
    Pz = torch.where(w[..., None] > 0, P, torch.zeros_like(P))
    S, W = (w[..., None] * Pz).sum(1, keepdim=True), w.sum(1, keepdim=True)      # (F, 1, M, 3), (F, 1, M)
    S_oth, W_oth = S - w[..., None] * Pz, W - w                                  # without camera c itself
    use = visible & (W_oth > 0.5)
    target = S_oth / W_oth.clamp_min(1.0)[..., None]
    p = torch.where(use[..., None], positions, torch.zeros_like(positions))
    q = torch.where(use[..., None], target, torch.zeros_like(target))
    uw = use.to(positions.dtype)
    Rf, Tf, _ = kabsch(p.reshape(F * C, M, 3), q.reshape(F * C, M, 3), uw.reshape(F * C, M), min_points=min_markers)
    return Rf.reshape(F, C, 3, 3), Tf.reshape(F, C, 3), uw


def _summarise(positions, uw, Rf, Tf, R, T):
    """Median over frames of the per-frame fits → estimate, change and noise per camera."""
    F, C = Rf.shape[:2]
    ok = torch.isfinite(Rf).all(-1).all(-1)                                      # (F, C)
    dR = Rf @ R.transpose(-1, -2)[None]                                          # change in the reference frame
    rv = rotation_matrix_to_axis_angle(torch.where(ok[..., None, None], dR, torch.eye(3, dtype=dR.dtype,
                                                                                      device=dR.device)).reshape(-1, 3, 3))
    rv = torch.where(ok[..., None], rv.reshape(F, C, 3), torch.nan)
    rv_med = torch.nanmedian(rv, dim=0).values                                   # (C, 3)
    n = ok.sum(0)
    R_med = axis_angle_to_rotation_matrix(torch.nan_to_num(rv_med)) @ R         # (C, 3, 3)
    # translation with the rotation fixed at the median: T = R p̄ − q̄ per frame (weighted centroids)
    sw = uw.sum(-1).clamp_min(1.0)                                               # (F, C)
    # q̄ from T_f and R_f of the frame's fit (q̄ = R_f p̄ − T_f), so the targets need not be kept
    pbar = (uw[..., None] * torch.nan_to_num(positions)).sum(2) / sw[..., None]  # (F, C, 3)
    qbar = torch.einsum("fcij,fcj->fci", Rf, pbar) - Tf
    Tf2 = torch.einsum("cij,fcj->fci", R_med, pbar) - qbar
    Tf2 = torch.where(ok[..., None], Tf2, torch.nan)
    T_med = torch.nanmedian(Tf2, dim=0).values
    nn = n.clamp_min(1).to(rv.dtype)

    def se_spread(x, med):
        mad = torch.nanmedian((x - med[None]).abs(), dim=0).values * _MAD         # (C, 3) robust SD per component
        return (_SE_MEDIAN * mad / nn.sqrt()[:, None]).norm(dim=-1), mad.norm(dim=-1)

    rse, rsp = se_spread(rv, rv_med)
    tse, tsp = se_spread(Tf2, T_med)
    # the centre moves with the rotation's error over the lever arm from the camera to the hand
    lever = torch.nanmedian(torch.where(ok, pbar.norm(dim=-1), torch.nan), dim=0).values
    tse = torch.sqrt(tse**2 + (rse * torch.nan_to_num(lever)) ** 2)
    nan = torch.tensor(float("nan"), dtype=rv.dtype, device=rv.device)
    has = n > 0
    R_med = torch.where(has[:, None, None], R_med, nan)
    T_med = torch.where(has[:, None], T_med, nan)
    return dict(R_est=R_med, T_est=T_med, rotvec_deg=torch.rad2deg(rv_med),
                rotation_deg=torch.where(has, torch.rad2deg(rv_med.norm(dim=-1)), nan),
                translation_mm=torch.where(has, (T_med - T).norm(dim=-1), nan),
                rotation_se_deg=torch.rad2deg(rse), translation_se_mm=tse,
                rotation_spread_deg=torch.rad2deg(rsp), translation_spread_mm=tsp, n_frames=n)


def check_rig(positions: torch.Tensor, visible: torch.Tensor, R: torch.Tensor, T: torch.Tensor,
              registered: torch.Tensor, reference: int, camera_names: Sequence[str] | None = None, *,
              n_sigma: float = 3.0, rotation_floor_deg: float = ROTATION_FLOOR_DEG,
              translation_floor_mm: float = TRANSLATION_FLOOR_MM, min_markers: int = 4,
              min_frames: int = 10) -> RigCheck:
    """Each registered camera's extrinsics against the other cameras on the hand markers.

    Args:
        positions: (F, C, M, 3) size-scaled marker centres per camera (mm), :func:`marker_positions`.
        visible: bool (F, C, M).
        R, T: (C, 3, 3), (C, 3) the rig's extrinsics (camera → reference; identity / 0 for the reference).
        registered: bool (C,) cameras with extrinsics (the reference included).
        reference: the reference camera's index.
        camera_names: names for the messages (default ``cam0`` …).
        n_sigma: a change is flagged beyond ``n_sigma`` standard errors of its estimate …
        rotation_floor_deg, translation_floor_mm: … and beyond these absolute floors.
        min_markers: markers (seen by the camera and another) a frame needs to count.
        min_frames: frames a camera needs to be judged at all (fewer: never flagged).

    Returns:
        :class:`RigCheck` (tensors on the inputs' device, float64).
    """
    s = check_shape(positions, "F C M 3", "positions")
    check_shape(registered, "C", "registered", s)
    C = s["C"]
    names = list(camera_names) if camera_names is not None else [f"cam{j}" for j in range(C)]
    if len(names) != C:
        raise InputError(f"check_rig: {len(names)} camera names for {C} cameras")
    positions = positions.to(torch.float64)
    R, T = R.to(positions), T.to(positions)
    registered = registered.to(device=positions.device, dtype=torch.bool)
    excluded: list[int] = []
    while True:  # rounds: at most one camera leaves the reference set per round (≤ C rounds)
        others = registered.clone()
        others[excluded] = False
        est = _summarise(positions, *_fit(positions, visible, R, T, others, min_markers), R, T)
        thr_r = torch.clamp(n_sigma * est["rotation_se_deg"], min=rotation_floor_deg)
        thr_t = torch.clamp(n_sigma * est["translation_se_mm"], min=translation_floor_mm)
        margin = torch.maximum(est["rotation_deg"] / thr_r, est["translation_mm"] / thr_t)
        judged = registered & (est["n_frames"] >= min_frames)
        flagged = judged & (torch.nan_to_num(margin) > 1.0)
        cand = flagged.clone()
        cand[excluded] = False
        # keep at least two cameras defining the reference frame
        if not bool(cand.any()) or int(others.sum()) <= 2:
            break
        excluded.append(int(torch.where(cand, torch.nan_to_num(margin), -1.0).argmax()))
    return RigCheck(names, flagged=flagged, threshold_deg=thr_r, threshold_mm=thr_t, reference=int(reference),
                    excluded=[names[j] for j in excluded], **est)


def _fit(positions, visible, R, T, others, min_markers):
    Rf, Tf, uw = camera_estimates(positions, visible, R, T, others, min_markers)
    return uw, Rf, Tf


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
    return check_rig(pos, vis, rt.R.to(dev), rt.T.to(dev), rt.has_extrinsics.to(dev), int(rt.reference), names,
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
