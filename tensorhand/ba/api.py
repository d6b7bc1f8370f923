"""Refine a rig on a board session or a hand session (SPEC §7).

:func:`refine_board_session` — ``Detections`` of a ChArUco board + a rig
with a starting calibration (closed-form §4.3–§4.4 from
:func:`tensorhand.intercalib.calibrate_rig_from_board`, run automatically
when the rig lacks extrinsics) → refined extrinsics and marker-size factors,
with a before/after report per camera like the paper's Table 2.

:func:`refine_hand_session` — the same on hand-marker detections, one pose
per (frame, marker), optionally with plug-in residuals such as the
joint-limit prior (:func:`tensorhand.ba.priors.joint_limit_prior`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any, Sequence

import jax.numpy as jnp
import numpy as np
import torch

from ..board import BoardSpec
from ..errors import InputError
from ..geometry.camera import undistort_to_normalized
from ..io.detections import Detections
from ..io.rig import CameraModel, Rig
from .model import pad_dist
from .problem import BAArrays, BAConfig, PriorTerm, cameras, object_poses, raw_errors
from .solver import BASolution, _compiled, solve

__all__ = ["BARefinement", "refine_board_session", "refine_hand_session", "board_problem", "rig_from_theta",
           "planar_poses"]


@dataclass
class BARefinement:
    """Result of a refinement.

    Attributes:
        rig: the refined rig (``extra["bundle_adjustment"]`` holds the report).
        report: per-camera before/after table, solver status, warnings.
        solution: the raw solver output.
        frames: int (G,) session frame of each group.
        R_obj, t_obj: (G, P, 3, 3), (G, P, 3) refined object→reference poses (mm).
    """

    rig: Rig
    report: dict[str, Any]
    solution: BASolution
    frames: np.ndarray
    R_obj: np.ndarray
    t_obj: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)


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
    B, N = xy.shape[:2]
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
    U, _, Vt = np.linalg.svd(M)
    D = np.ones((B, 3))
    D[:, 2] = np.sign(np.linalg.det(U @ Vt))
    R = (U * D[:, None, :]) @ Vt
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


# --------------------------------------------------------------------------- rig <-> state


def _camera_arrays(rig: Rig, names: Sequence[str]):
    cams = [rig.camera(n) for n in names]
    K = np.stack([c.K for c in cams]).astype(np.float64)
    D = max(len(c.dist) for c in cams)
    dist = np.zeros((len(cams), D))
    for i, c in enumerate(cams):
        dist[i, : len(c.dist)] = c.dist
    sigma = np.array([(c.marker_size_mm or rig.marker_size_mm) / rig.marker_size_mm for c in cams])
    return K, dist, sigma


def rig_from_theta(rig: Rig, names: Sequence[str], theta: np.ndarray, a: BAArrays,
                   refined: Sequence[bool], sized: Sequence[bool]) -> Rig:
    """A copy of ``rig`` with the extrinsics / sizes of the refined cameras replaced."""
    R_c, t_c, sigma = (np.asarray(v) for v in cameras(jnp.asarray(theta), a))
    cams = dict(rig.cameras)
    for j, n in enumerate(names):
        c = rig.cameras[n]
        R, T, s = c.R_to_ref, c.T_to_ref, c.marker_size_mm
        if refined[j] or n == rig.reference_camera:
            R = R_c[j].T
            T = R_c[j].T @ t_c[j]
            if n == rig.reference_camera:
                R, T = np.eye(3), np.zeros(3)
        if sized[j]:
            s = float(sigma[j] * rig.marker_size_mm)
        cams[n] = CameraModel(n, c.K, c.dist, c.width, c.height, R, T, s, dict(c.extra))
    return Rig(rig.reference_camera, rig.marker_size_mm, cams, dict(rig.extra))


def _connected(covis: np.ndarray, ref: int, min_frames: int) -> np.ndarray:
    """bool (C,): cameras linked to ``ref`` through pairs sharing ≥ min_frames frames."""
    C = covis.shape[0]
    adj = covis >= min_frames
    seen = np.zeros(C, bool)
    seen[ref] = True
    frontier = [ref]
    while frontier:
        j = frontier.pop()
        for k in np.flatnonzero(adj[j] & ~seen):
            seen[k] = True
            frontier.append(int(k))
    return seen


# --------------------------------------------------------------------------- board


def board_problem(det: Detections, rig: Rig, board: BoardSpec, *, refine_sizes: bool = True,
                  min_markers: int = 2, min_shared_frames: int = 3, cfg: BAConfig | None = None,
                  source: str = "board detections"):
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
    corners = np.asarray(det.corners, np.float64)[:, :, [slot[int(bids[i])] for i in keep_b]]
    F, _, M = corners.shape[:3]
    scale = board.true_spacing_mm / (2.0 * board.square_mm)
    G = board.marker_corners()[keep_b] * scale
    G = G - board.marker_corners().reshape(-1, 3).mean(0) * scale     # centroid of the full board
    s_true = board.marker_mm * scale
    s0 = rig.marker_size_mm
    warn: list[str] = []

    K, dist, sigma0 = _camera_arrays(rig, names)
    has_ext = np.array([rig.cameras[n].has_extrinsics or j == ref for j, n in enumerate(names)])
    R_to = np.stack([rig.cameras[n].R_to_ref if has_ext[j] and j != ref else np.eye(3) for j, n in enumerate(names)])
    T_to = np.stack([rig.cameras[n].T_to_ref if has_ext[j] and j != ref else np.zeros(3) for j, n in enumerate(names)])
    vis = np.isfinite(corners).all((-1, -2))                           # (F, C, M)
    for j, n in enumerate(names):
        if not has_ext[j] and vis[:, j].any():
            warn.append(f"camera {n!r} has no extrinsics in the rig: left out of the refinement")
    usable = has_ext & vis.any((0, 2))
    for j, n in enumerate(names):
        if not vis[:, j].any():
            warn.append(f"camera {n!r} never saw the board: left unrefined")
    vis &= usable[None, :, None]
    count = vis.sum(2)                                                 # (F, C)
    seen = count >= min_markers
    covis = np.einsum("fi,fj->ij", seen.astype(np.int64), seen.astype(np.int64))
    linked = _connected(covis, ref, min_shared_frames) & usable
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
    cfg = BAConfig(**{**cfg.__dict__, "tilt": tilt})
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
    meta = dict(names=names, ref=ref, frames=frames, obs=(frames[g_idx], c_idx, np.asarray(keep_b)[m_idx]),
                refined=[bool(j in set(ext_free.tolist())) for j in range(C)],
                sized=[bool(j in set(size_free.tolist())) for j in range(C)],
                n_obs=n_obs_cam, n_frames_cam=n_frames_cam, warnings=warn, s_true=s_true, keep_markers=keep_b)
    return a, cfg, meta


def _reproj_table(errs: np.ndarray, cam_idx: np.ndarray, C: int) -> list[dict[str, float]]:
    """Per-camera RMS / median corner error (px) from (N, 4, 2) errors."""
    n = np.linalg.norm(errs, axis=-1)                                  # (N, 4)
    out = []
    for j in range(C):
        e = n[cam_idx == j].reshape(-1)
        out.append({"rms_px": float(np.sqrt(np.mean(e**2))) if e.size else float("nan"),
                    "median_px": float(np.median(e)) if e.size else float("nan")})
    return out


def registration_table(det: Detections, rig: Rig, board: BoardSpec) -> list[dict[str, float]] | None:
    """The paper's Table 2 for a rig: per camera, registered marker positions vs the reference's.

    Per-marker planar poses (:func:`tensorhand.pose.solve_marker_poses` at each
    camera's apparent side, σ_j × the board markers' true side), mapped by the
    rig's extrinsics; mean ± SD of the distance (mm) and of the rotation angle
    (deg) to the reference camera's.
    """
    try:
        from ..intercalib import registration_residuals, select_board_solutions
        from ..pose import solve_marker_poses
    except ImportError:  # pragma: no cover - the engine is missing
        return None
    names = list(det.camera_names)
    slot = {int(m): i for i, m in enumerate(det.marker_ids)}
    keep = [slot[int(m)] for m in board.marker_ids if int(m) in slot]
    rt = rig.tensors(names)
    s_board = board.marker_mm * board.true_spacing_mm / (2.0 * board.square_mm)   # true printed side
    sol = solve_marker_poses(torch.as_tensor(det.corners[:, :, keep]), rt.K, rt.dist, s_board)
    u = select_board_solutions(sol.R, sol.visible)
    t = torch.take_along_dim(sol.t, u[..., None, None], dim=3)[..., 0, :]
    Rs = torch.take_along_dim(sol.R, u[..., None, None, None], dim=3)[..., 0, :, :]
    pos = t * rt.size_factor[None, :, None, None]
    return registration_residuals(pos, sol.visible, rt.R, rt.T, rt.reference, Rs)


def _finite_or_raise(sol: BASolution, what: str) -> None:
    if not (np.isfinite(sol.theta).all() and np.isfinite(sol.xi).all() and np.isfinite(sol.cost)):
        from ..errors import TensorhandError
        raise TensorhandError(f"{what}: the solver produced non-finite values (result {sol.result}); "
                              "check the starting calibration")


def refine_board_session(det: Detections, rig: Rig, board: BoardSpec, *, refine_sizes: bool = True,
                         loss: str = "huber", loss_scale_px: float = 2.0, max_steps: int = 60,
                         min_markers: int = 2, table2: bool = True, source: str = "board detections",
                         cfg: BAConfig | None = None) -> BARefinement:
    """Bundle-adjust extrinsics and marker sizes on a board session.

    Args:
        det: board detections (board marker IDs; others ignored).
        rig: intrinsics and a starting calibration. Cameras without
            extrinsics get the closed-form one first
            (:func:`tensorhand.intercalib.calibrate_rig_from_board`).
        board: board geometry; ``spacing_mm`` (caliper) fixes the scale.
        refine_sizes: also refine the per-camera marker-size factors.
        loss, loss_scale_px: robust loss and its scale (px).
        max_steps: outer LM steps.
        min_markers: markers a camera must see in a frame for that view to
            start the board pose / link cameras.
        table2: compute the registration residuals before/after: the paper's Table 2
            (``registered_*``, one planar pose per marker) and the whole-board version
            (``registered_board_*``, :func:`tensorhand.intercalib.board_registration_residuals`).

    Returns:
        :class:`BARefinement`; ``rig.extra["bundle_adjustment"]`` holds the report.
    """
    names = list(det.camera_names)
    missing = [n for n in names if n != rig.reference_camera and n in rig.cameras
               and not rig.cameras[n].has_extrinsics]
    pre_warn: list[str] = []
    if missing:
        from ..intercalib import calibrate_rig_from_board
        rig0, _ = calibrate_rig_from_board(det, rig, board)
        pre_warn.append(f"cameras {missing} had no extrinsics: started from the closed-form calibration")
        rig = rig0
    base = cfg or BAConfig()
    cfg = BAConfig(**{**base.__dict__, "loss": loss, "loss_scale_px": float(loss_scale_px),
                      "outer_max_steps": int(max_steps)})
    a, cfg, meta = board_problem(det, rig, board, refine_sizes=refine_sizes, min_markers=min_markers, cfg=cfg,
                                 source=source)
    sol = solve(a, cfg)
    _finite_or_raise(sol, source)
    new = rig_from_theta(rig, names, sol.theta, a, meta["refined"], meta["sized"])
    report = _report(det, rig, new, board, a, cfg, sol, meta, pre_warn, table2)
    new.extra["bundle_adjustment"] = report
    R, t = (np.asarray(v) for v in object_poses(jnp.asarray(sol.xi), a.Ro0, a.to0))
    return BARefinement(new, report, sol, meta["frames"], R, t, meta)


def _report(det, rig, new, board, a, cfg, sol, meta, pre_warn, table2) -> dict[str, Any]:
    names, C = meta["names"], len(meta["names"])
    G = a.Ro0.shape[0]
    th0, xs = jnp.zeros(sol.theta.shape), jnp.asarray(sol.xi_start)
    err = _compiled("raw_errors", cfg, False, lambda: (lambda t_, x_, a_: raw_errors(t_, x_, a_, cfg)), th0, xs, a)
    e0 = np.asarray(err(th0, xs, a))
    e1 = np.asarray(err(jnp.asarray(sol.theta), jnp.asarray(sol.xi), a))
    cam = np.asarray(a.obs_cam)
    rp0, rp1 = _reproj_table(e0, cam, C), _reproj_table(e1, cam, C)
    reg0 = reg1 = brd0 = brd1 = None
    if table2 and board is not None:
        from ..intercalib import board_registration_residuals

        reg0, reg1 = registration_table(det, rig, board), registration_table(det, new, board)
        brd0, brd1 = board_registration_residuals(det, rig, board), board_registration_residuals(det, new, board)
    cams = {}
    for j, n in enumerate(names):
        c0, c1 = rig.cameras[n], new.cameras[n]
        d = {"refined_extrinsics": meta["refined"][j], "refined_size": meta["sized"][j],
             "observations": int(meta["n_obs"][j]), "frames": int(meta["n_frames_cam"][j]),
             "reprojection_before": rp0[j], "reprojection_after": rp1[j],
             "marker_size_mm_before": c0.marker_size_mm or rig.marker_size_mm,
             "marker_size_mm_after": c1.marker_size_mm or rig.marker_size_mm}
        if c0.has_extrinsics and c1.has_extrinsics:
            dR = c0.R_to_ref.T @ c1.R_to_ref
            d["rotation_change_deg"] = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
            d["translation_change_mm"] = float(np.linalg.norm(c1.T_to_ref - c0.T_to_ref))
        if reg0 is not None and j != meta["ref"]:
            d["registered_before"], d["registered_after"] = reg0[j], reg1[j]
            d["registered_board_before"], d["registered_board_after"] = brd0[j], brd1[j]
        cams[n] = d
    return {"method": "bundle adjustment (variable projection, optimistix LM)",
            "loss": cfg.loss, "loss_scale_px": cfg.loss_scale_px,
            "solver": {"stages_loss_scale_px": sol.stages, "result": sol.result, "success": sol.success, "outer_steps": sol.n_steps,
                       "cost_before": sol.cost0, "cost_after": sol.cost, "inner_converged": sol.inner_converged,
                       "compile_s": sol.compile_s, "solve_s": sol.solve_s},
            "frames_used": int(G), "observations": int(cam.size), "cameras": cams,
            "warnings": pre_warn + meta["warnings"]}


def _marker_square(size_mm: float) -> np.ndarray:
    """(4, 3) marker corners in the marker frame (SPEC §2 order)."""
    h = size_mm / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def _project_np(Y: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(..., P, 3) camera points with (..., 3, 3) / (..., 14) per-leading-entry intrinsics → (..., P, 2)."""
    from .model import project_opencv

    return np.asarray(project_opencv(jnp.asarray(Y), jnp.asarray(K[..., 0, 0]), jnp.asarray(K[..., 1, 1]),
                                     jnp.asarray(K[..., 0, 2]), jnp.asarray(K[..., 1, 2]), jnp.asarray(dist)))


def refine_hand_session(det: Detections, rig: Rig, layout=None, *, marker_size_mm: float | None = None,
                        refine_cameras: bool = True, refine_sizes: bool = True,
                        priors: Sequence[PriorTerm] = (), joint_limits: bool = False,
                        joint_limit_weight: float = 1.0, joint_limit_scale_deg: float = 2.0,
                        loss: str = "huber", loss_scale_px: float = 2.0, max_steps: int = 60,
                        min_shared: int = 12, source: str = "detections",
                        cfg: BAConfig | None = None) -> BARefinement:
    """Bundle-adjust a hand session: one pose per (frame, marker) in the reference frame.

    Starting poses: both planar-pose solutions of every camera
    (:func:`tensorhand.pose.solve_marker_poses`) mapped to the reference
    frame; each marker takes the candidate with the lowest reprojection
    error over all cameras that see it.

    Args:
        det: hand detections; rig: with extrinsics (cameras without are left out).
        layout: hand layout (needed for the joint-limit prior).
        marker_size_mm: true printed marker size (fixes the scale); default
            the rig's nominal size.
        refine_cameras, refine_sizes: free the extrinsics / size factors
            (else only the marker poses are adjusted).
        priors: extra plug-in residuals (:class:`~tensorhand.ba.problem.PriorTerm`,
            acting on the (frame, marker) poses; they make each frame one dense group).
        joint_limits: add :func:`~tensorhand.ba.priors.joint_limit_prior` of ``layout``.
        joint_limit_weight, joint_limit_scale_deg: its weight and scale.
        min_shared: (frame, marker) observations a camera must share with
            the reference's camera group to have its extrinsics refined.

    Returns:
        :class:`BARefinement`; ``R_obj``/``t_obj`` are (G, P, …) with
        ``meta["objects"]`` (frame, marker slot) of every object.
    """
    from ..pose import solve_marker_poses
    from .priors import joint_limit_prior

    names = list(det.camera_names)
    C = len(names)
    if rig.reference_camera not in names:
        raise InputError(f"{source}: the rig's reference camera {rig.reference_camera!r} is not among the "
                         f"detections' cameras {names}")
    ref = names.index(rig.reference_camera)
    corners = np.asarray(det.corners, np.float64)
    F, _, M = corners.shape[:3]
    s0 = rig.marker_size_mm
    s_true = float(marker_size_mm or s0)
    warn: list[str] = []
    K, dist, sigma0 = _camera_arrays(rig, names)
    has_ext = np.array([rig.cameras[n].has_extrinsics or j == ref for j, n in enumerate(names)])
    for j, n in enumerate(names):
        if not has_ext[j]:
            warn.append(f"camera {n!r} has no extrinsics in the rig: left out of the refinement")
    R_to = np.stack([rig.cameras[n].R_to_ref if has_ext[j] and j != ref else np.eye(3) for j, n in enumerate(names)])
    T_to = np.stack([rig.cameras[n].T_to_ref if has_ext[j] and j != ref else np.zeros(3) for j, n in enumerate(names)])
    vis = np.isfinite(corners).all((-1, -2)) & has_ext[None, :, None]
    for j, n in enumerate(names):
        if has_ext[j] and not vis[:, j].any():
            warn.append(f"camera {n!r} saw no marker: left unrefined")
    rho = sigma0 * s0 / s_true                     # apparent / true marker side per camera (problem.py)
    sol = solve_marker_poses(torch.as_tensor(np.where(vis[..., None, None], corners, np.nan)),
                             torch.as_tensor(K), torch.as_tensor(dist), s_true)
    Rm = sol.R.numpy()                                                  # (F, C, M, 2, 3, 3) marker → camera
    tm = sol.t.numpy() * rho[None, :, None, None, None]                 # PnP at the apparent side
    Rcand = np.einsum("cij,fcmujk->fmcuik", R_to, Rm).reshape(F, M, 2 * C, 3, 3)
    tcand = (np.einsum("cij,fcmuj->fmcui", R_to, tm) - T_to[None, None, :, None]).reshape(F, M, 2 * C, 3)
    # score every candidate in every camera (robustly clipped squared error)
    sq = _marker_square(s_true)
    Xc = (np.einsum("fmkij,cpj->fmkcpi", np.nan_to_num(Rcand), rho[:, None, None] * sq)
          + np.nan_to_num(tcand)[..., None, None, :])                  # each camera's apparent square
    Rc0 = np.swapaxes(R_to, 1, 2)
    tc0 = np.einsum("cji,cj->ci", R_to, T_to)
    Y = np.einsum("cij,fmkcpj->fmkcpi", Rc0, Xc) + tc0[None, None, None, :, None, :]
    uv = _project_np(Y, np.broadcast_to(K, Y.shape[:4] + (3, 3)), np.broadcast_to(pad_dist(dist), Y.shape[:4] + (14,)))
    obs_uv = np.moveaxis(corners, 1, 2)[:, :, None]                     # (F, M, 1, C, 4, 2)
    e2 = np.minimum(np.nansum((uv - obs_uv) ** 2, axis=-1), 2500.0).sum(-1)   # (F, M, 2C, C)
    score = np.where(np.moveaxis(vis, 1, 2)[:, :, None, :], e2, 0.0).sum(-1)
    score = np.where(np.isfinite(Rcand).all((-1, -2)), score, np.inf)
    best = np.argmin(score, axis=2)
    R0 = np.take_along_axis(Rcand, best[..., None, None, None], 2)[:, :, 0]   # (F, M, 3, 3)
    t0 = np.take_along_axis(tcand, best[..., None, None], 2)[:, :, 0]
    seen = vis.any(1)                                                   # (F, M)

    # camera graph over shared (frame, marker) observations
    v2 = vis.reshape(F, C, M).transpose(1, 0, 2).reshape(C, -1).astype(np.int64)
    linked = _connected(v2 @ v2.T, ref, min_shared) & has_ext & vis.any((0, 2))
    for j, n in enumerate(names):
        if has_ext[j] and vis[:, j].any() and not linked[j]:
            warn.append(f"camera {n!r} shares fewer than {min_shared} marker observations with the reference's "
                        "camera group: extrinsics left unrefined")
    terms = list(priors)
    if joint_limits:
        if layout is None:
            from ..layout import load_layout
            layout = load_layout("right_hand")
        terms.append(joint_limit_prior(layout, det.marker_ids, weight=joint_limit_weight,
                                       scale_deg=joint_limit_scale_deg))
    if terms:                                   # one dense group per frame, P = M
        frames = np.flatnonzero(seen.any(1))
        gi = {int(f): g for g, f in enumerate(frames)}
        f_idx, c_idx, m_idx = np.nonzero(vis)
        keep = np.isin(f_idx, frames)
        f_idx, c_idx, m_idx = f_idx[keep], c_idx[keep], m_idx[keep]
        g_idx = np.array([gi[int(f)] for f in f_idx], dtype=np.int64)
        o_idx = m_idx
        Ro0 = np.where(seen[frames][..., None, None], np.nan_to_num(R0[frames]), np.eye(3))
        to0 = np.where(seen[frames][..., None], np.nan_to_num(t0[frames]), 0.0)
        objects = np.stack(np.meshgrid(frames, np.arange(M), indexing="ij"), -1)
        # the joint-limit term skips joints with an unseen marker in a frame
        terms = [_with_seen(t, seen[frames]) for t in terms]
    else:                                       # one group per seen (frame, marker), P = 1
        fm = np.argwhere(seen)
        gid = -np.ones((F, M), np.int64)
        gid[fm[:, 0], fm[:, 1]] = np.arange(len(fm))
        f_idx, c_idx, m_idx = np.nonzero(vis)
        g_idx = gid[f_idx, m_idx]
        o_idx = np.zeros_like(g_idx)
        Ro0 = R0[fm[:, 0], fm[:, 1]][:, None]
        to0 = t0[fm[:, 0], fm[:, 1]][:, None]
        frames = fm[:, 0]
        objects = fm[:, None, :]
    if g_idx.size == 0:
        raise InputError(f"{source}: no marker is seen by a camera with extrinsics; nothing to refine")
    n_obs = np.bincount(c_idx, minlength=C)
    ext_free = np.array([j for j in range(C) if refine_cameras and linked[j] and j != ref], dtype=np.int64)
    # the reference camera's factor stays: a common scale of all σ and of the scene leaves every image unchanged
    size_free = np.array([j for j in range(C) if refine_sizes and refine_cameras and linked[j] and n_obs[j] >= 12
                          and j != ref], dtype=np.int64)
    base = cfg or BAConfig()
    cfg = BAConfig(**{**base.__dict__, "loss": loss, "loss_scale_px": float(loss_scale_px),
                      "outer_max_steps": int(max_steps), "priors": tuple(terms),
                      "tilt": dist.shape[1] >= 14 and bool(np.any(dist[:, 12:14] != 0))})
    uvs = corners[f_idx, c_idx, m_idx]
    G, P = Ro0.shape[:2]
    o_flat = g_idx * P + o_idx
    a = BAArrays(
        obs_group=jnp.asarray(g_idx), obs_obj=jnp.asarray(o_idx), obs_cam=jnp.asarray(c_idx),
        obs_part=jnp.zeros_like(jnp.asarray(g_idx)), obs_uv=jnp.asarray(np.transpose(uvs, (2, 1, 0))),
        obs_w=jnp.ones(len(g_idx)), geometry=jnp.asarray(sq.T[:, :, None]), fx=jnp.asarray(K[:, 0, 0]),
        fy=jnp.asarray(K[:, 1, 1]), cx=jnp.asarray(K[:, 0, 2]), cy=jnp.asarray(K[:, 1, 2]),
        dist=jnp.asarray(pad_dist(dist).T), Rc0=jnp.asarray(Rc0), tc0=jnp.asarray(tc0), sigma0=jnp.asarray(sigma0),
        size_per_sigma=jnp.asarray(s0 / s_true), Ro0=jnp.asarray(Ro0), to0=jnp.asarray(to0),
        Ro0_obs=jnp.asarray(np.transpose(Ro0.reshape(-1, 3, 3)[o_flat], (1, 2, 0))),
        to0_obs=jnp.asarray(to0.reshape(-1, 3)[o_flat].T), ext_free=jnp.asarray(ext_free),
        size_free=jnp.asarray(size_free), loss_scale=jnp.asarray(float(loss_scale_px)),
        prior_data=tuple(t.data for t in terms),
    )
    refined = [bool(j in set(ext_free.tolist())) for j in range(C)]
    sized = [bool(j in set(size_free.tolist())) for j in range(C)]
    meta = dict(names=names, ref=ref, frames=frames, objects=objects, refined=refined, sized=sized, n_obs=n_obs,
                n_frames_cam=(vis.sum(2) > 0).sum(0), warnings=warn, s_true=s_true)
    solu = solve(a, cfg)
    _finite_or_raise(solu, source)
    new = rig_from_theta(rig, names, solu.theta, a, refined, sized)
    report = _report(det, rig, new, None, a, cfg, solu, meta, [], False)
    if terms:
        pr = np.asarray(jax_prior_residuals(jnp.asarray(solu.xi), a, cfg))
        report["priors"] = {"residual_rms_after": float(np.sqrt(np.mean(pr ** 2))) if pr.size else 0.0}
    new.extra["bundle_adjustment"] = report
    R, t = (np.asarray(v) for v in object_poses(jnp.asarray(solu.xi), a.Ro0, a.to0))
    return BARefinement(new, report, solu, frames, R, t, meta)


def jax_prior_residuals(xi, a, cfg):
    from .problem import prior_residuals

    return prior_residuals(xi, a, cfg)


def _with_seen(term: PriorTerm, seen: np.ndarray) -> PriorTerm:
    """Add the per-frame marker visibility to a joint-limit term's data (other terms unchanged)."""
    if term.name != "joint_limits" or not isinstance(term.data, dict) or "pair_seen" in term.data:
        return term
    return PriorTerm(term.name, term.fn, term.weight, {**term.data, "seen": jnp.asarray(seen.astype(np.float64))})
