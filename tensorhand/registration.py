"""How well a rig registers a board: the marker positions each camera sees, mapped to the reference.

Two measures of a rig's extrinsics on board detections, used before and after a board bundle
adjustment (:func:`tensorhand.ba.api.refine_board_session`) and by its verdict
(:func:`tensorhand.ba.verdict.refinement_verdict`); torch and NumPy only (no JAX), so the board
stage of the pipeline measures its closed-form rig without starting the bundle adjustment's JAX:

* :func:`registration_table` — the paper's Table 2: one planar pose per marker
  (:func:`tensorhand.pose.solve_marker_poses`), mapped by the rig's extrinsics;
* :func:`board_registration_residuals` — one pose per view of the whole board, from the markers'
  centres (sharper: it measures the extrinsics themselves).

Convention: extrinsics map camera-j coordinates to the reference camera's,
``P_ref = R_j @ p_j - T_j`` (SPEC Eq. 2), millimetres and degrees.
"""

from __future__ import annotations

import numpy as np
import torch

from ._checks import check_shape
from .board import BoardSpec
from .geometry.camera import undistort_to_normalized
from .geometry.planar import planar_poses
from .intercalib import registration_residuals, select_board_solutions
from .io.detections import Detections
from .io.rig import Rig
from .pose import solve_marker_poses
from .rig_tensors import rig_tensors

__all__ = ["board_marker_poses", "registration_table", "board_registration_residuals"]


def board_marker_poses(corners: torch.Tensor, K: torch.Tensor, dist: torch.Tensor, board: BoardSpec
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each board marker's planar pose at the printed side, the solution the board's flatness picks.

    :func:`tensorhand.pose.solve_marker_poses` at :attr:`BoardSpec.true_marker_mm`
    (so a camera's apparent size shows as its size factor, SPEC §4.3), then of
    the two IPPE solutions the one :func:`tensorhand.intercalib.select_board_solutions`
    chooses (all markers of a view share the board's normal).

    Args:
        corners: (F, C, M, 4, 2) board-marker corners (px), NaN where not seen.
        K: (C, 3, 3) camera matrices; dist: (C, D) distortion.
        board: the board (its printed marker side).

    Returns:
        ``t`` (F, C, M, 3) marker → camera translations (mm), ``R`` (F, C, M, 3, 3) rotations, and
        ``visible`` bool (F, C, M).
    """
    check_shape(corners, "F C M 4 2", "corners")
    sol = solve_marker_poses(corners, K, dist, board.true_marker_mm)
    u = select_board_solutions(sol.R, sol.visible)
    t = torch.take_along_dim(sol.t, u[..., None, None], dim=3)[..., 0, :]
    R = torch.take_along_dim(sol.R, u[..., None, None, None], dim=3)[..., 0, :, :]
    return t, R, sol.visible


def registration_table(det: Detections, rig: Rig, board: BoardSpec) -> list[dict[str, float]] | None:
    """The paper's Table 2 for a rig: per camera, registered marker positions vs the reference's.

    Per-marker planar poses (:func:`tensorhand.pose.solve_marker_poses` at each
    camera's apparent side, σ_j × the board markers' true side), mapped by the
    rig's extrinsics; mean ± SD of the distance (mm) and of the rotation angle
    (deg) to the reference camera's.
    """
    names = list(det.camera_names)
    slot = {int(m): i for i, m in enumerate(det.marker_ids)}
    keep = [slot[int(m)] for m in board.marker_ids if int(m) in slot]
    rt = rig_tensors(rig, names)
    t, Rs, visible = board_marker_poses(torch.as_tensor(det.corners[:, :, keep]), rt.K, rt.dist, board)
    pos = t * rt.size_factor[None, :, None, None]
    return registration_residuals(pos, visible, rt.R, rt.T, rt.reference, Rs)


def board_registration_residuals(det: Detections, rig: Rig, board: BoardSpec,
                                 min_markers: int = 6) -> list[dict[str, float]]:
    """Registration residuals of a rig from whole-board poses (a sharper Table 2).

    Like :func:`registration_table`, but each camera's view of the board is
    one planar pose fitted to the centres of all markers it sees (homography of
    the undistorted marker centres against the board's true centres) instead of
    one pose per marker: the centres (the intersection of the undistorted
    corners' diagonals, exactly the projected centre of a square) do not depend
    on the marker-size factor (a marker shrunk about its centre keeps it), and a pose from 6–40 points
    spread over the board has a fraction of a single 9 mm marker's depth noise
    and view-dependent bias, which the closed-form Kabsch fit absorbs into the
    extrinsics. So these residuals measure the extrinsics themselves.

    For every frame where camera j and the reference both have a board pose:
    the mean distance (mm) between the board's marker centres mapped to the
    reference by the two, and the angle (deg) between the two board rotations.

    Args:
        det: board detections; rig: extrinsics (cameras without get NaN rows).
        board: the board (true spacing from ``spacing_mm``).
        min_markers: markers a view needs for a board pose.

    Returns:
        One dict per camera of ``det``: ``n`` frames, ``mean_mm``, ``sd_mm``,
        ``mean_deg``, ``sd_deg`` (the reference: NaN).
    """
    ids = board.marker_ids
    slot = {int(m): i for i, m in enumerate(det.marker_ids)}
    keep = [k for k, m in enumerate(ids) if int(m) in slot]
    names = list(det.camera_names)
    rt = rig_tensors(rig, names, source="rig")
    corners = np.asarray(det.corners, np.float64)[:, :, [slot[int(ids[k])] for k in keep]]
    F, C, M = corners.shape[:3]
    px = torch.as_tensor(np.moveaxis(corners, 1, 0).reshape(C, -1, 2))
    xy = undistort_to_normalized(px, rt.K.to(px.dtype), rt.dist.to(px.dtype)).numpy()
    q = np.concatenate([xy.reshape(C, F, M, 4, 2), np.ones((C, F, M, 4, 1))], -1)
    c3 = np.cross(np.cross(q[..., 0, :], q[..., 2, :]), np.cross(q[..., 1, :], q[..., 3, :]))
    ctr = np.moveaxis(c3[..., :2] / c3[..., 2:], 0, 1)   # (F, C, M, 2): diagonals' intersection = projected centre
    X = board.marker_centres()[keep] * board.true_scale                               # (M, 3), z = 0
    vis = np.isfinite(ctr).all(-1)
    R, t = planar_poses(ctr.reshape(F * C, M, 2), X[:, :2], vis.reshape(F * C, M).astype(np.float64))
    ok = (vis.sum(-1) >= min_markers).reshape(-1) & np.isfinite(R).all((-1, -2)) & np.isfinite(t).all(-1)
    R, t = R.reshape(F, C, 3, 3), t.reshape(F, C, 3)
    ok = ok.reshape(F, C) & rt.has_extrinsics.numpy()[None, :]
    Rr = np.einsum("cij,fcjk->fcik", rt.R.numpy(), np.nan_to_num(R))       # board → reference
    P = np.einsum("fcij,mj->fcmi", Rr, X) + (np.einsum("cij,fcj->fci", rt.R.numpy(), np.nan_to_num(t))
                                              - rt.T.numpy()[None])[:, :, None]
    ref = rt.reference
    both = ok & ok[:, ref:ref + 1]
    d = np.linalg.norm(P - P[:, ref:ref + 1], axis=-1).mean(-1)            # (F, C)
    tr = np.einsum("fcij,fij->fc", Rr, Rr[:, ref])
    ang = np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))
    out = []
    for j in range(C):
        m = both[:, j] if j != ref else np.zeros(F, bool)
        dj, aj = d[m, j], ang[m, j]
        nan = float("nan")
        out.append({"n": int(m.sum()), "mean_mm": float(dj.mean()) if dj.size else nan,
                    "sd_mm": float(dj.std()) if dj.size else nan,
                    "mean_deg": float(aj.mean()) if aj.size else nan, "sd_deg": float(aj.std()) if aj.size else nan})
    return out
