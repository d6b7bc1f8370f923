"""Marker centres in the reference camera frame, for the report's 3-D view of the rig and the hand.

Each detected marker's single-camera planar pose (IPPE, :func:`tensorhand.pose.solve_marker_poses`)
gives its centre in that camera; the rig maps it to the reference frame and the median over the
registered cameras seeing it is the displayed point. A display aid only: the angles come from the
engine, not from these points.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from .._checks import check_shape
from ..rig_tensors import rig_tensors

__all__ = ["marker_centres_ref", "marker_cloud"]


def marker_centres_ref(
    corners_px: torch.Tensor,
    K: torch.Tensor,
    dist: torch.Tensor,
    R_to_ref: torch.Tensor,
    T_to_ref: torch.Tensor,
    registered: torch.Tensor,
    size_factor: torch.Tensor,
    marker_size_mm: float,
) -> torch.Tensor:
    """Median over cameras of each marker's centre in the reference camera frame.

    Args:
        corners_px: (F, C, M, 4, 2) raw distorted pixel corners, NaN where not detected.
        K: (C, 3, 3); dist: (C, D) OpenCV distortion.
        R_to_ref: (C, 3, 3), T_to_ref: (C, 3) mm.
        registered: bool (C,): cameras with extrinsics (the others are left out).
        size_factor: (C,) s_j / s0, each camera's effective marker size over the nominal one.
        marker_size_mm: nominal marker side s0.

    Returns:
        (F, M, 3) float64 mm, NaN where no registered camera saw the marker.

    Convention: marker → camera pose from IPPE (its translation is the marker centre; both IPPE
    solutions share it up to noise, u = 0 is used); camera → reference ``P_ref = R_to_ref · p − T_to_ref``
    (SPEC Eq. 2); translations scale with each camera's size factor.
    """
    from ..pose import solve_marker_poses

    s = check_shape(corners_px, "F C M 4 2", "corners_px")
    check_shape(K, "C 3 3", "K", s)
    check_shape(R_to_ref, "C 3 3", "R_to_ref", s)
    check_shape(T_to_ref, "C 3", "T_to_ref", s)
    check_shape(registered, "C", "registered", s)
    check_shape(size_factor, "C", "size_factor", s)
    dt = torch.float64
    sol = solve_marker_poses(corners_px, K, dist, marker_size_mm)
    t = sol.t[..., 0, :] * size_factor.to(dt)[None, :, None, None]  # (F, C, M, 3) in each camera
    p = torch.einsum("cij,fcmj->fcmi", R_to_ref.to(dt), t) - T_to_ref.to(dt)[None, :, None, :]
    p = torch.where(registered.to(torch.bool)[None, :, None, None], p, torch.nan)
    return torch.nanmedian(p, dim=1).values


def marker_cloud(det, rig, max_frames: int, source: str = "detections") -> dict[str, Any]:
    """The displayed marker cloud: centres at up to ``max_frames`` evenly spaced frames, as plain lists.

    Entries no detector could produce are screened out first (:func:`tensorhand.screen.screen_corners`),
    as the engine does. Cameras of the detections missing from the rig are left out.
    """
    from ..screen import screen_corners

    names = [n for n in det.camera_names if n in rig.cameras]
    if rig.reference_camera not in names or det.shape[0] == 0:
        return {"frames": [], "marker": [], "frame": [], "xyz_mm": [], "n_frames_used": 0}
    ci = [det.camera_names.index(n) for n in names]
    F = det.shape[0]
    frames = np.unique(np.linspace(0, F - 1, min(F, max(1, max_frames))).round().astype(int))
    c = torch.from_numpy(np.ascontiguousarray(det.corners[frames][:, ci])).to(torch.float64)
    rt = rig_tensors(rig, names, source=source)
    vis = torch.isfinite(c).all(-1).all(-1)
    size = torch.tensor([[rig.cameras[n].width, rig.cameras[n].height] for n in names], dtype=torch.float64)
    keep = screen_corners(c, vis, size[:, 0], size[:, 1]).keep
    c = torch.where(keep[..., None, None], c, torch.nan)
    xyz = marker_centres_ref(c, rt.K, rt.dist, rt.R, rt.T, rt.has_extrinsics, rt.size_factor, rt.marker_size_mm)
    ok = torch.isfinite(xyz).all(-1)  # (f, M)
    fi, mi = ok.nonzero(as_tuple=True)
    return {
        "frames": frames.tolist(),
        "frame": frames[fi.numpy()].tolist(),
        "marker": det.marker_ids[mi.numpy()].tolist(),
        "xyz_mm": xyz[fi, mi].tolist(),
        "n_frames_used": int(len(frames)),
    }
