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
(one round, batched over cameras and blocks) are the resection, in :mod:`tensorhand.rig_resection`
(re-exported here); :func:`check_rig` (the rounds and the verdict,
tensors in, :class:`RigCheck` out), :func:`check_rig_on_detections` (a ``Detections`` + ``Rig``),
and :func:`recalibrated_rig` (the rig with the flagged cameras re-estimated).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch

from ._checks import check_shape
from .errors import InputError
from .io.detections import Detections
from .io.rig import CameraModel, Rig
from .pose import _one_thread
from .rig_resection import camera_estimates, marker_positions, marker_rays, reference_targets
from .rig_tensors import rig_tensors

__all__ = ["RigCheck", "marker_positions", "marker_rays", "reference_targets", "camera_estimates", "check_rig",
           "check_rig_on_detections", "recalibrated_rig", "ROTATION_FLOOR_DEG", "TRANSLATION_FLOOR_MM"]

#: Absolute floors below which an estimated change is never flagged (see the module doc).
ROTATION_FLOOR_DEG = 0.5
TRANSLATION_FLOOR_MM = 3.0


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
