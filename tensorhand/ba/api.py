"""Refine a rig on a board session (SPEC §7); the hand session lives in :mod:`tensorhand.ba.hand`.

:func:`refine_board_session` — ``Detections`` of a ChArUco board + a rig
with a starting calibration (every camera to refine has extrinsics: the
closed-form §4.3–§4.4 rig of :func:`tensorhand.pipeline.calibration.calibrate_rig_from_board`,
which :func:`tensorhand.pipeline.calibration.board_start_rig` runs where they are missing)
→ refined extrinsics and marker-size factors, with a before/after report per
camera like the paper's Table 2 (:mod:`tensorhand.registration`).
:func:`board_problem` builds its problem (one board pose per frame).

:func:`refine_hand_session` / :func:`hand_problem` (re-exported) — the same on
hand-marker detections, one pose per (frame, marker), optionally with plug-in
residuals such as the joint-limit prior (:func:`tensorhand.ba.priors.joint_limit_prior`).
:func:`refinement_verdict` (re-exported from :mod:`tensorhand.ba.verdict`) decides whether
a refinement replaces its start.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax.numpy as jnp
import numpy as np
import torch

from .._checks import check_shape
from ..board import BoardSpec
from ..errors import InputError
from ..geometry.camera import undistort_to_normalized
from ..geometry.camera_graph import linked_cameras
from ..geometry.planar import planar_poses
from ..io.detections import Detections
from ..io.rig import Rig
from ..registration import board_registration_residuals, registration_table
from .hand import hand_problem, refine_hand_session
from .model import pad_dist
from .problem import BAArrays, BAConfig
from .session import (BARefinement, camera_arrays, camera_extrinsics, camera_status, finite_or_raise,
                      object_poses_np, rig_from_theta, session_report)
from .solver import solve
from .verdict import (CAUSE_INTRINSICS, CAUSE_PATTERN, CAUSE_SPEC, CAUSE_START, CAUSE_SYNC, BAVerdict,
                      refinement_verdict)

__all__ = ["BARefinement", "refine_board_session", "refine_hand_session", "board_problem", "hand_problem",
           "rig_from_theta", "registration_table", "board_registration_residuals", "BAVerdict",
           "refinement_verdict", "CAUSE_PATTERN", "CAUSE_SPEC", "CAUSE_SYNC", "CAUSE_INTRINSICS", "CAUSE_START"]

# --------------------------------------------------------------------------- board


def _normalised(corners: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(F, C, M, 4, 2) pixels → undistorted normalised coordinates (F, C, M, 4, 2)."""
    F, C, M = corners.shape[:3]
    px = torch.as_tensor(np.moveaxis(corners, 1, 0).reshape(C, -1, 2), dtype=torch.float64)
    xy = undistort_to_normalized(px, torch.as_tensor(K), torch.as_tensor(dist)).numpy()
    return np.moveaxis(xy.reshape(C, F, M, 4, 2), 0, 1)


def board_problem(det: Detections, rig: Rig, board: BoardSpec, *, refine_sizes: bool = True,
                  min_markers: int = 2, min_shared_frames: int = 3, cfg: BAConfig | None = None,
                  source: str = "board detections") -> tuple[BAArrays, BAConfig, dict]:
    """Build the board-session problem (one board pose per frame).

    Returns:
        ``(arrays, cfg, meta)``; ``meta`` has camera names, which cameras are
        refined / sized, the kept frames, the observation index (f, c, m) and
        warnings.
    """
    cfg = cfg or BAConfig()
    names = list(det.camera_names)
    C = len(names)
    ref = names.index(rig.reference_camera) if rig.reference_camera in names else None
    if ref is None:
        raise InputError(f"{source}: the rig's reference camera {rig.reference_camera!r} is not among the "
                         f"detections' cameras {names}")
    slot = {int(m): i for i, m in enumerate(det.marker_ids)}
    bids = board.marker_ids
    keep_b = [i for i, m in enumerate(bids) if int(m) in slot]
    if len(keep_b) < 2:
        raise InputError(f"{source}: only {len(keep_b)} of the board's marker IDs are in the detections; "
                         f"is this the right board ({board.dictionary}, {board.squares_x}x{board.squares_y})?")
    check_shape(det.corners, "F C M 4 2", f"{source}: corners", {"C": C})
    corners = np.asarray(det.corners, np.float64)[:, :, [slot[int(bids[i])] for i in keep_b]]
    F, _, M = corners.shape[:3]
    scale = board.true_scale
    G = board.marker_corners()[keep_b] * scale
    G = G - board.marker_corners().reshape(-1, 3).mean(0) * scale     # centroid of the full board
    s_true = board.marker_mm * scale
    s0 = rig.marker_size_mm
    warn: list[str] = []

    K, dist, sigma0 = camera_arrays(rig, names)
    has_ext, R_to, T_to = camera_extrinsics(rig, names)
    vis = np.isfinite(corners).all((-1, -2))                           # (F, C, M)
    for j, n in enumerate(names):
        if not has_ext[j] and vis[:, j].any():
            warn.append(f"camera {n!r} has no extrinsics in the rig: left out of the refinement")
    saw = vis.any((0, 2))
    usable = has_ext & saw
    for j, n in enumerate(names):
        if not vis[:, j].any():
            warn.append(f"camera {n!r} never saw the board: left unrefined")
    vis &= usable[None, :, None]
    count = vis.sum(2)                                                 # (F, C)
    seen = count >= min_markers
    covis = np.einsum("fi,fj->ij", seen.astype(np.int64), seen.astype(np.int64))
    linked = linked_cameras(covis, ref, min_shared_frames) & usable
    for j, n in enumerate(names):
        if usable[j] and not linked[j]:
            warn.append(f"camera {n!r} shares fewer than {min_shared_frames} board frames (≥ {min_markers} markers) "
                        "with the reference's camera group: extrinsics left unrefined and its views not used")
    vis &= linked[None, :, None]
    count = vis.sum(2)

    # starting board poses: homography in the camera that sees most markers
    xy = _normalised(np.where(vis[..., None, None], corners, np.nan), K, dist)
    best = np.argmax(count + 1e-3 * (np.arange(C) == ref), axis=1)     # (F,)
    fr = np.arange(F)
    ok_f = count[fr, best] >= min_markers
    frames = np.flatnonzero(ok_f)
    if frames.size < 3:
        raise InputError(f"{source}: only {frames.size} frames show at least {min_markers} board markers in a "
                         "usable camera; the refinement needs at least 3")
    if frames.size < F:
        warn.append(f"{F - frames.size} of {F} frames dropped (fewer than {min_markers} markers in every camera)")
    xb = xy[frames, best[frames]].reshape(frames.size, M * 4, 2)
    wb = np.repeat(vis[frames, best[frames]], 4, axis=1).astype(np.float64)
    Rb, tb = planar_poses(xb, G[..., :2].reshape(M * 4, 2), wb)
    c = best[frames]
    Ro0 = np.einsum("gij,gjk->gik", R_to[c], Rb)
    to0 = np.einsum("gij,gj->gi", R_to[c], tb) - T_to[c]

    # observations
    vis_k = vis[frames]
    g_idx, c_idx, m_idx = np.nonzero(vis_k)
    uv = corners[frames][g_idx, c_idx, m_idx]
    n_obs_cam = np.bincount(c_idx, minlength=C)
    n_frames_cam = (vis_k.sum(2) > 0).sum(0)
    ext_free = np.array([j for j in range(C) if linked[j] and j != ref], dtype=np.int64)
    size_free = np.array([j for j in range(C) if refine_sizes and linked[j] and n_frames_cam[j] >= 3],
                         dtype=np.int64)
    tilt = dist.shape[1] >= 14 and bool(np.any(dist[:, 12:14] != 0))
    cfg = dataclasses.replace(cfg, tilt=tilt)
    Rc0 = np.swapaxes(R_to, 1, 2)
    tc0 = np.einsum("cji,cj->ci", R_to, T_to)
    a = BAArrays(
        obs_group=jnp.asarray(g_idx), obs_obj=jnp.zeros_like(jnp.asarray(g_idx)), obs_cam=jnp.asarray(c_idx),
        obs_part=jnp.asarray(m_idx), obs_uv=jnp.asarray(np.transpose(uv, (2, 1, 0))), obs_w=jnp.ones(len(g_idx)),
        geometry=jnp.asarray(np.transpose(G, (2, 1, 0))), fx=jnp.asarray(K[:, 0, 0]), fy=jnp.asarray(K[:, 1, 1]),
        cx=jnp.asarray(K[:, 0, 2]), cy=jnp.asarray(K[:, 1, 2]), dist=jnp.asarray(pad_dist(dist).T),
        Rc0=jnp.asarray(Rc0), tc0=jnp.asarray(tc0), sigma0=jnp.asarray(sigma0),
        size_per_sigma=jnp.asarray(1.0), Ro0=jnp.asarray(Ro0[:, None]), to0=jnp.asarray(to0[:, None]),
        Ro0_obs=jnp.asarray(np.transpose(Ro0[g_idx], (1, 2, 0))), to0_obs=jnp.asarray(to0[g_idx].T),
        ext_free=jnp.asarray(ext_free), size_free=jnp.asarray(size_free),
        loss_scale=jnp.asarray(float(cfg.loss_scale_px)),
    )
    refined = [bool(j in set(ext_free.tolist())) for j in range(C)]
    meta = dict(names=names, ref=ref, frames=frames, obs=(frames[g_idx], c_idx, np.asarray(keep_b)[m_idx]),
                refined=refined, sized=[bool(j in set(size_free.tolist())) for j in range(C)],
                status=camera_status(names, ref, has_ext, saw, linked, refined), n_obs=n_obs_cam,
                n_frames_cam=n_frames_cam, warnings=warn, s_true=s_true, keep_markers=keep_b)
    return a, cfg, meta


def refine_board_session(det: Detections, rig: Rig, board: BoardSpec, *, refine_sizes: bool = True,
                         loss: str = "huber", loss_scale_px: float = 2.0, max_steps: int = 60,
                         min_markers: int = 2, table2: bool = True, source: str = "board detections",
                         cfg: BAConfig | None = None, start_warnings: Sequence[str] = ()) -> BARefinement:
    """Bundle-adjust extrinsics and marker sizes on a board session.

    Args:
        det: board detections (board marker IDs; others ignored).
        rig: intrinsics and a starting calibration. Cameras without extrinsics are
            left out of the refinement (with a warning in the report); start such a rig
            with :func:`tensorhand.pipeline.calibration.board_start_rig` (the closed form).
        board: board geometry; ``spacing_mm`` (caliper) fixes the scale.
        refine_sizes: also refine the per-camera marker-size factors.
        loss, loss_scale_px: robust loss and its scale (px).
        max_steps: outer LM steps.
        min_markers: markers a camera must see in a frame for that view to
            start the board pose / link cameras.
        table2: compute the registration residuals before/after: the paper's Table 2
            (``registered_*``, one planar pose per marker) and the whole-board version
            (``registered_board_*``, :func:`tensorhand.registration.board_registration_residuals`).
        start_warnings: warnings of how ``rig`` was started, put first in the report's.

    Returns:
        :class:`BARefinement`; ``rig.extra["bundle_adjustment"]`` holds the report.
    """
    names = list(det.camera_names)
    base = cfg or BAConfig()
    cfg = dataclasses.replace(base, loss=loss, loss_scale_px=float(loss_scale_px), outer_max_steps=int(max_steps))
    a, cfg, meta = board_problem(det, rig, board, refine_sizes=refine_sizes, min_markers=min_markers, cfg=cfg,
                                 source=source)
    sol = solve(a, cfg)
    finite_or_raise(sol, source)
    new = rig_from_theta(rig, names, sol.theta, a, meta["refined"], meta["sized"])
    registered = registered_board = None
    if table2:
        registered = (registration_table(det, rig, board), registration_table(det, new, board))
        registered_board = (board_registration_residuals(det, rig, board),
                            board_registration_residuals(det, new, board))
    report = session_report(rig_before=rig, rig_after=new, a=a, cfg=cfg, sol=sol, meta=meta,
                            warnings=list(start_warnings), registered=registered, registered_board=registered_board)
    new.extra["bundle_adjustment"] = report
    R, t = object_poses_np(sol.xi, a)
    return BARefinement(new, report, sol, meta["frames"], R, t, meta)
