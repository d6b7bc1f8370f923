"""Refine a rig on a board session (SPEC §7); the hand session lives in :mod:`tensorhand.ba.hand`.

:func:`refine_board_session` — ``Detections`` of a ChArUco board + a rig
with a starting calibration (closed-form §4.3–§4.4 from
:func:`tensorhand.pipeline.calibration.calibrate_rig_from_board`, run automatically
when the rig lacks extrinsics) → refined extrinsics and marker-size factors,
with a before/after report per camera like the paper's Table 2.
:func:`board_problem` builds its problem (one board pose per frame).

:func:`refine_hand_session` / :func:`hand_problem` (re-exported) — the same on
hand-marker detections, one pose per (frame, marker), optionally with plug-in
residuals such as the joint-limit prior (:func:`tensorhand.ba.priors.joint_limit_prior`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import jax.numpy as jnp
import numpy as np
import torch

from .._checks import check_shape
from ..board import BoardSpec
from ..errors import InputError
from ..geometry.camera import undistort_to_normalized
from ..geometry.camera_graph import linked_cameras
from ..geometry.rotations import project_to_so3
from ..io.detections import Detections
from ..io.rig import Rig
from ..rig_tensors import rig_tensors
from .hand import hand_problem, refine_hand_session
from .model import pad_dist
from .problem import BAArrays, BAConfig
from .session import (BARefinement, camera_arrays, camera_extrinsics, camera_status, finite_or_raise,
                      object_poses_np, rig_from_theta, session_report)
from .solver import solve

__all__ = ["BARefinement", "refine_board_session", "refine_hand_session", "board_problem", "hand_problem",
           "rig_from_theta", "planar_poses", "registration_table", "BAVerdict", "refinement_verdict"]

# --------------------------------------------------------------------------- start poses


def planar_poses(xy: np.ndarray, X: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched planar pose from a homography (DLT), for starting values.

    Args:
        xy: (B, N, 2) undistorted normalised image points.
        X: (N, 2) or (B, N, 2) plane points (z = 0) in the object frame (mm).
        w: (B, N) weights (0 = unused point; NaN-safe).

    Returns:
        R (B, 3, 3), t (B, 3) object→camera (t_z > 0); NaN where fewer than 4 points.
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


def _normalised(corners: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(F, C, M, 4, 2) pixels → undistorted normalised coordinates (F, C, M, 4, 2)."""
    F, C, M = corners.shape[:3]
    px = torch.as_tensor(np.moveaxis(corners, 1, 0).reshape(C, -1, 2), dtype=torch.float64)
    xy = undistort_to_normalized(px, torch.as_tensor(K), torch.as_tensor(dist)).numpy()
    return np.moveaxis(xy.reshape(C, F, M, 4, 2), 0, 1)


# --------------------------------------------------------------------------- board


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
    scale = board.true_spacing_mm / (2.0 * board.square_mm)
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
                status=camera_status(names, ref, has_ext, saw, linked, refined), n_obs=n_obs_cam, n_frames_cam=n_frames_cam, warnings=warn, s_true=s_true, keep_markers=keep_b)
    return a, cfg, meta


def registration_table(det: Detections, rig: Rig, board: BoardSpec) -> list[dict[str, float]] | None:
    """The paper's Table 2 for a rig: per camera, registered marker positions vs the reference's.

    Per-marker planar poses (:func:`tensorhand.pose.solve_marker_poses` at each
    camera's apparent side, σ_j × the board markers' true side), mapped by the
    rig's extrinsics; mean ± SD of the distance (mm) and of the rotation angle
    (deg) to the reference camera's.
    """
    from ..intercalib import registration_residuals, select_board_solutions
    from ..pose import solve_marker_poses

    names = list(det.camera_names)
    slot = {int(m): i for i, m in enumerate(det.marker_ids)}
    keep = [slot[int(m)] for m in board.marker_ids if int(m) in slot]
    rt = rig_tensors(rig, names)
    s_board = board.marker_mm * board.true_spacing_mm / (2.0 * board.square_mm)   # true printed side
    sol = solve_marker_poses(torch.as_tensor(det.corners[:, :, keep]), rt.K, rt.dist, s_board)
    u = select_board_solutions(sol.R, sol.visible)
    t = torch.take_along_dim(sol.t, u[..., None, None], dim=3)[..., 0, :]
    Rs = torch.take_along_dim(sol.R, u[..., None, None, None], dim=3)[..., 0, :, :]
    pos = t * rt.size_factor[None, :, None, None]
    return registration_residuals(pos, sol.visible, rt.R, rt.T, rt.reference, Rs)


def refine_board_session(det: Detections, rig: Rig, board: BoardSpec, *, refine_sizes: bool = True,
                         loss: str = "huber", loss_scale_px: float = 2.0, max_steps: int = 60,
                         min_markers: int = 2, table2: bool = True, source: str = "board detections",
                         cfg: BAConfig | None = None) -> BARefinement:
    """Bundle-adjust extrinsics and marker sizes on a board session.

    Args:
        det: board detections (board marker IDs; others ignored).
        rig: intrinsics and a starting calibration. Cameras without
            extrinsics get the closed-form one first
            (:func:`tensorhand.pipeline.calibration.calibrate_rig_from_board`).
        board: board geometry; ``spacing_mm`` (caliper) fixes the scale.
        refine_sizes: also refine the per-camera marker-size factors.
        loss, loss_scale_px: robust loss and its scale (px).
        max_steps: outer LM steps.
        min_markers: markers a camera must see in a frame for that view to
            start the board pose / link cameras.
        table2: compute the registration residuals before/after: the paper's Table 2
            (``registered_*``, one planar pose per marker) and the whole-board version
            (``registered_board_*``, :func:`tensorhand.pipeline.calibration.board_registration_residuals`).

    Returns:
        :class:`BARefinement`; ``rig.extra["bundle_adjustment"]`` holds the report.
    """
    names = list(det.camera_names)
    missing = [n for n in names if n != rig.reference_camera and n in rig.cameras
               and not rig.cameras[n].has_extrinsics]
    pre_warn: list[str] = []
    if missing:
        from ..pipeline.calibration import calibrate_rig_from_board
        rig0, rep0 = calibrate_rig_from_board(det, rig, board)
        pre_warn.append(f"cameras {missing} had no extrinsics: started from the closed-form calibration")
        pre_warn += rep0["warnings"]  # the cameras the closed form could not use (returned, not warned)
        rig = rig0
    base = cfg or BAConfig()
    cfg = dataclasses.replace(base, loss=loss, loss_scale_px=float(loss_scale_px), outer_max_steps=int(max_steps))
    a, cfg, meta = board_problem(det, rig, board, refine_sizes=refine_sizes, min_markers=min_markers, cfg=cfg,
                                 source=source)
    sol = solve(a, cfg)
    finite_or_raise(sol, source)
    new = rig_from_theta(rig, names, sol.theta, a, meta["refined"], meta["sized"])
    registered = registered_board = None
    if table2:
        from ..pipeline.calibration import board_registration_residuals

        registered = (registration_table(det, rig, board), registration_table(det, new, board))
        registered_board = (board_registration_residuals(det, rig, board), board_registration_residuals(det, new, board))
    report = session_report(rig_before=rig, rig_after=new, a=a, cfg=cfg, sol=sol, meta=meta, warnings=pre_warn,
                            registered=registered, registered_board=registered_board)
    new.extra["bundle_adjustment"] = report
    R, t = object_poses_np(sol.xi, a)
    return BARefinement(new, report, sol, meta["frames"], R, t, meta)




# --------------------------------------------------------------------------- verdict

#: The likely causes named when a board refinement is rejected (issue 15 item 3).
CAUSE_PATTERN = ("the board's legacy pattern (OpenCV >= 4.6 changed the ChArUco layout: 'legacy' in the session "
                 "or board.json must match how the board was printed)")
CAUSE_SPEC = "the board spec (squares, square and marker sizes, dictionary) not matching the printed board"
CAUSE_SYNC = "the board videos' synchronisation (a moving board seen at different times by the cameras)"
CAUSE_INTRINSICS = "the camera's intrinsics (calibrated on a different resolution or zoom, or poorly covered)"
CAUSE_START = "a poor starting calibration (check the closed-form rig's registration residuals)"


@dataclass
class BAVerdict:
    """Whether a refined rig may replace its start, and why not.

    Attributes:
        accepted: the refined rig is the result.
        reasons: ``(camera or None, message)`` for every failed check (empty when accepted).
        causes: the likely causes, most likely first (empty when accepted).
        checks: per camera, the compared values ``{what: {before, after, slack, unit}}``.
    """

    accepted: bool
    reasons: list[tuple[str | None, str]] = field(default_factory=list)
    causes: list[str] = field(default_factory=list)
    checks: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)

    def message(self, kept: str = "the closed-form rig is kept") -> str:
        """One paragraph: rejected because …; likely causes …"""
        if self.accepted:
            return "bundle adjustment accepted"
        return (f"bundle adjustment rejected ({kept}): " + "; ".join(m for _, m in self.reasons)
                + ". Likely causes: " + "; ".join(self.causes))

    def as_dict(self) -> dict[str, Any]:
        return {"accepted": self.accepted, "reasons": [{"camera": c, "message": m} for c, m in self.reasons],
                "likely_causes": list(self.causes), "checks": self.checks}


def _fin(x) -> bool:
    return x is not None and bool(np.isfinite(x))


def _se(d: dict | None, key: str) -> float:
    """Standard error of a registration mean (``sd / sqrt(n)``; 0 where the SD is not known)."""
    if not d:
        return 0.0
    sd, n = d.get(key), d.get("n") or 0
    return float(sd) / np.sqrt(n) if _fin(sd) and n > 0 else 0.0


def refinement_verdict(report: dict[str, Any], rig: Rig | None = None, *, rel_tol: float = 1e-3,
                       n_se: float = 2.0, gross: float = 0.25, diverged_px: float = 5.0) -> BAVerdict:
    """Accept a refinement only if it converged, lowered its robust cost and made no camera worse.

    The one decision used by ``tensorhand refine`` and by ``process``'s board stage. Checks, from a
    :func:`refine_board_session` / :func:`refine_hand_session` report (pure function on the report):

    * the solver converged (its result code, checked on the host after the jitted solve) and every
      refined value is finite (``rig``, when given);
    * the robust cost (at the final loss scale) did not rise (``rel_tol`` relative slack);
    * per camera, the reprojection RMS (px) did not rise (``rel_tol``);
    * per camera (board sessions), the registered-marker residuals stay plausible: the whole-board ones
      (``registered_board_*``, one board pose per view,
      :func:`tensorhand.pipeline.calibration.board_registration_residuals`)
      may not rise by more than ``n_se`` standard errors of their mean (or ``rel_tol``) — noise, not
      a change of the rig; the paper's Table 2 (``registered_*``, one planar pose per marker) only
      within ``gross`` (relative) of its value before. Those per-marker residuals are dominated by the
      depth noise and view-dependent bias of single small markers, which the closed-form Kabsch fit of
      exactly those positions absorbs into its extrinsics, so a better rig can raise them a little
      (measured on rendered sessions: a camera moved from 2.3 mm / 0.71° to 0.16 mm / 0.035° off the
      true extrinsics has its per-marker mean distance rise from 1.19 to 1.43 mm, its whole-board one
      fall 0.89 → 0.52 mm); a board layout that does not match the video shows there as a gross rise
      (the other ``legacy`` pattern: 1.2 → 14.8° and 1.2 → 27.6 mm). Where a camera shares no
      whole-board pose with the reference, its per-marker distance must not rise by more than
      ``n_se`` standard errors.

    The likely causes are named from the pattern of failures: a diverged solve (not converged, cost
    up, or reprojection after above ``diverged_px``) or gross per-marker rises point to the board's
    legacy pattern and spec first; residuals rising for some cameras only to their board videos'
    synchronisation and intrinsics.

    Args:
        report: ``BARefinement.report``.
        rig: the refined rig (its extrinsics and sizes are checked for finite values).

    Returns:
        :class:`BAVerdict`.
    """
    bad: list[tuple[str | None, str]] = []
    checks: dict[str, dict[str, dict[str, float]]] = {}
    s = report["solver"]
    diverged = False
    if not s.get("success"):
        first = str(s.get("result")).split(". ")[0].rstrip(".")       # optimistix's message, first sentence
        bad.append((None, f"the solver did not converge (result {first!r})"))
        diverged = True
    c0, c1 = s.get("cost_before"), s.get("cost_after")
    if _fin(c0) and (not _fin(c1) or c1 > c0 * (1 + rel_tol)):
        bad.append((None, f"the robust cost rose from {c0:.6g} to {c1:.6g}"))
        diverged = True
    gross_rise = False
    cams_worse: set[str] = set()
    for n, c in report["cameras"].items():
        rb, ra = c["reprojection_before"]["rms_px"], c["reprojection_after"]["rms_px"]
        rows = [("reprojection RMS", "px", rb, ra, (rb or 0.0) * rel_tol)]
        b, a = c.get("registered_before"), c.get("registered_after")
        wb, wa = c.get("registered_board_before"), c.get("registered_board_after")
        if b is not None and a is not None:
            rows += [("registered-marker angle (per-marker poses)", "deg", b.get("mean_deg"), a.get("mean_deg"),
                      (b.get("mean_deg") or 0.0) * gross),
                     ("registered-marker distance (per-marker poses)", "mm", b.get("mean_mm"), a.get("mean_mm"),
                      (b.get("mean_mm") or 0.0) * gross)]
        if wb is not None and wa is not None and (wb.get("n") or 0) > 0:
            rows += [("registered-marker distance (whole-board poses)", "mm", wb["mean_mm"], wa.get("mean_mm"),
                      max(wb["mean_mm"] * rel_tol, n_se * np.hypot(_se(wb, "sd_mm"), _se(wa, "sd_mm")))),
                     ("registered-marker angle (whole-board poses)", "deg", wb["mean_deg"], wa.get("mean_deg"),
                      max(wb["mean_deg"] * rel_tol, n_se * np.hypot(_se(wb, "sd_deg"), _se(wa, "sd_deg"))))]
        elif b is not None and a is not None:
            rows.append(("registered-marker distance (per-marker poses, within noise)", "mm", b.get("mean_mm"),
                         a.get("mean_mm"), n_se * _se(b, "sd_mm")))
        checks[n] = {}
        for what, unit, before, after, slack in rows:
            if not _fin(before):
                continue
            checks[n][what] = {"before": float(before), "after": float(after) if _fin(after) else float("nan"),
                               "slack": float(slack), "unit": unit}
            if not _fin(after) or after > before + slack:
                bad.append((n, f"camera {n!r}: the {what} rose from {before:.3f} to "
                               f"{after if _fin(after) else float('nan'):.3f} {unit}"))
                cams_worse.add(n)
                if "per-marker" in what and _fin(after) and after > 2.0 * before + 1.0:
                    gross_rise = True
        if _fin(ra) and ra > diverged_px and ra > 2 * (rb or 0.0):
            diverged = True
    if rig is not None:
        for n, c in rig.cameras.items():
            vals = [c.marker_size_mm or 1.0] + ([c.R_to_ref, c.T_to_ref] if c.has_extrinsics else [])
            if not all(np.isfinite(np.asarray(v, dtype=np.float64)).all() for v in vals):
                bad.append((n, f"camera {n!r}: the refinement gave non-finite values"))
                diverged = True
    causes: list[str] = []
    if bad:
        board = any("registered_before" in c or "registered_board_before" in c for c in report["cameras"].values())
        some = 0 < len(cams_worse) < max(1, len(report["cameras"]) - 1)    # not every non-reference camera
        if not board:
            causes = [CAUSE_START, "the hand videos' synchronisation", CAUSE_INTRINSICS]
        elif diverged or gross_rise:
            causes = [CAUSE_PATTERN, CAUSE_SPEC, CAUSE_SYNC]
        elif some:
            causes = [f"{CAUSE_SYNC}, for camera(s) {', '.join(map(repr, sorted(cams_worse)))}", CAUSE_INTRINSICS,
                      CAUSE_PATTERN, CAUSE_SPEC]
        else:
            causes = [CAUSE_SYNC, CAUSE_PATTERN, CAUSE_SPEC, CAUSE_INTRINSICS]
    return BAVerdict(not bad, bad, causes, checks)
