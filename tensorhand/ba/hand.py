"""Hand-session bundle adjustment (SPEC §7): one pose per (frame, marker).

:func:`hand_problem` builds the problem (the counterpart of
:func:`tensorhand.ba.api.board_problem`), :func:`refine_hand_session` solves
it and reports.

Objects and groups (see :mod:`tensorhand.ba.problem`): without plug-in
residuals every seen (frame, marker) is its own group (P = 1); with them
(the joint-limit prior couples the markers of a frame) a group is a frame
and its P = M objects are the marker slots. A slot not observed in a frame
then has no residual at all: its pose stays at its start (the solver pins
parameters no residual touches, :func:`tensorhand.ba.inner.pin_unconstrained`)
and the joint-limit terms that would read it are masked.

Cameras (each gets a status in the report): the reference camera is fixed;
a camera without extrinsics in the rig (calibrated from nothing) is left
alone — its observations are not used and its extrinsics and marker size
are copied unchanged; a camera that saw nothing, or shares fewer than
``min_shared`` observations with the reference's group, is left unrefined.

Convention: rotations marker→reference, positions in mm in the reference
camera's frame; marker sizes in mm (``σ_j = s_j / s0``).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import torch

from .._checks import check_shape
from ..errors import InputError
from ..geometry.camera_graph import linked_cameras
from ..geometry.square import square_object_points
from ..io.detections import Detections
from ..io.rig import Rig
from ..layout import HandLayout
from .model import pad_dist, project_opencv
from .problem import BAArrays, BAConfig, PriorTerm, prior_residuals
from .session import (BARefinement, camera_arrays, camera_extrinsics, camera_status, finite_or_raise,
                      object_poses_np, rig_from_theta, session_report)
from .solver import solve

__all__ = ["hand_problem", "refine_hand_session", "hand_start_poses"]

#: Squared-error clip (px²) per corner when scoring the starting-pose candidates.
_SCORE_CLIP_PX2 = 2500.0


def hand_start_poses(corners: np.ndarray, vis: np.ndarray, K: np.ndarray, dist: np.ndarray, R_to: np.ndarray,
                     T_to: np.ndarray, rho: np.ndarray, s_true: float) -> tuple[np.ndarray, np.ndarray]:
    """Starting marker poses in the reference frame, one per (frame, marker).

    Both planar-pose solutions of every camera (:func:`tensorhand.pose.solve_marker_poses`)
    are mapped to the reference frame; each marker takes the candidate with the
    lowest (clipped) reprojection error over all cameras that see it.

    Args:
        corners: (F, C, M, 4, 2) distorted pixels (NaN = unseen).
        vis: bool (F, C, M) entries to use.
        K: (C, 3, 3); dist: (C, D) OpenCV coefficients.
        R_to, T_to: (C, 3, 3), (C, 3) camera→reference (``X_ref = R_to X_cam − T_to``).
        rho: (C,) apparent / true marker side of each camera.
        s_true: true printed marker side (mm).

    Returns:
        R0 (F, M, 3, 3) marker→reference, t0 (F, M, 3) mm; NaN where no camera sees the marker.
    """
    from ..pose import solve_marker_poses

    d = check_shape(corners, "F C M 4 2", "corners")
    check_shape(vis, "F C M", "vis", d)
    F, C, M = d["F"], d["C"], d["M"]
    sol = solve_marker_poses(torch.as_tensor(np.where(vis[..., None, None], corners, np.nan)),
                             torch.as_tensor(K), torch.as_tensor(dist), s_true)
    Rm = sol.R.numpy()                                                  # (F, C, M, 2, 3, 3) marker → camera
    tm = sol.t.numpy() * rho[None, :, None, None, None]                 # PnP at the apparent side
    Rcand = np.einsum("cij,fcmujk->fmcuik", R_to, Rm).reshape(F, M, 2 * C, 3, 3)
    tcand = (np.einsum("cij,fcmuj->fmcui", R_to, tm) - T_to[None, None, :, None]).reshape(F, M, 2 * C, 3)
    # score every candidate in every camera (robustly clipped squared error)
    sq = square_object_points(s_true).numpy()
    Xc = (np.einsum("fmkij,cpj->fmkcpi", np.nan_to_num(Rcand), rho[:, None, None] * sq)
          + np.nan_to_num(tcand)[..., None, None, :])                  # each camera's apparent square
    Rc0 = np.swapaxes(R_to, 1, 2)
    tc0 = np.einsum("cji,cj->ci", R_to, T_to)
    Y = np.einsum("cij,fmkcpj->fmkcpi", Rc0, Xc) + tc0[None, None, None, :, None, :]
    Kb = np.broadcast_to(K, Y.shape[:4] + (3, 3))
    db = np.broadcast_to(pad_dist(dist), Y.shape[:4] + (14,))
    uv = np.asarray(jax.jit(project_opencv)(jnp.asarray(Y), jnp.asarray(Kb[..., 0, 0]), jnp.asarray(Kb[..., 1, 1]),
                                   jnp.asarray(Kb[..., 0, 2]), jnp.asarray(Kb[..., 1, 2]), jnp.asarray(db)))
    obs_uv = np.moveaxis(corners, 1, 2)[:, :, None]                     # (F, M, 1, C, 4, 2)
    e2 = np.minimum(np.nansum((uv - obs_uv) ** 2, axis=-1), _SCORE_CLIP_PX2).sum(-1)   # (F, M, 2C, C)
    score = np.where(np.moveaxis(vis, 1, 2)[:, :, None, :], e2, 0.0).sum(-1)
    score = np.where(np.isfinite(Rcand).all((-1, -2)), score, np.inf)
    best = np.argmin(score, axis=2)
    R0 = np.take_along_axis(Rcand, best[..., None, None, None], 2)[:, :, 0]
    t0 = np.take_along_axis(tcand, best[..., None, None], 2)[:, :, 0]
    seen = vis.any(1)
    R0[~seen], t0[~seen] = np.nan, np.nan
    return R0, t0


def _with_seen(term: PriorTerm, seen: np.ndarray) -> PriorTerm:
    """Add the per-frame marker visibility (G, M) to a joint-limit term's data (other terms unchanged)."""
    if term.name != "joint_limits" or not isinstance(term.data, dict) or "pair_seen" in term.data:
        return term
    return dataclasses.replace(term, data={**term.data, "seen": jnp.asarray(seen.astype(np.float64))})


def hand_problem(det: Detections, rig: Rig, layout: HandLayout | None = None, *,
                 marker_size_mm: float | None = None, refine_cameras: bool = True, refine_sizes: bool = True,
                 priors: Sequence[PriorTerm] = (), joint_limits: bool = False, joint_limit_weight: float = 1.0,
                 joint_limit_scale_deg: float = 2.0, min_shared: int = 12, cfg: BAConfig | None = None,
                 source: str = "detections") -> tuple[BAArrays, BAConfig, dict]:
    """Build the hand-session problem (one pose per (frame, marker)).

    Args: see :func:`refine_hand_session`.

    Returns:
        ``(arrays, cfg, meta)``; ``meta`` has the camera names, the reference
        index, which cameras are refined / sized and each camera's status,
        ``frames`` (G,) and ``objects`` (G, P, 2) (frame, marker slot) of every
        object, ``seen`` (G, P) objects with an observation, observation counts and warnings.
    """
    from .priors import joint_limit_prior

    cfg = cfg or BAConfig()
    names = list(det.camera_names)
    C = len(names)
    if rig.reference_camera not in names:
        raise InputError(f"{source}: the rig's reference camera {rig.reference_camera!r} is not among the "
                         f"detections' cameras {names}")
    ref = names.index(rig.reference_camera)
    corners = np.asarray(det.corners, np.float64)
    d = check_shape(corners, "F C M 4 2", f"{source}: corners", {"C": C})
    F, M = d["F"], d["M"]
    s0 = rig.marker_size_mm
    s_true = float(marker_size_mm or s0)
    if not (np.isfinite(s_true) and s_true > 0):
        raise InputError(f"{source}: marker_size_mm must be a positive number of mm, got {marker_size_mm!r}")
    warn: list[str] = []
    K, dist, sigma0 = camera_arrays(rig, names)
    has_ext, R_to, T_to = camera_extrinsics(rig, names)
    finite = np.isfinite(corners).all((-1, -2))                         # (F, C, M)
    vis = finite & has_ext[None, :, None]
    for j, n in enumerate(names):
        if not has_ext[j]:
            warn.append(f"camera {n!r} has no extrinsics in the rig: left alone (its views are not used, its "
                        "extrinsics and marker size are kept)")
        elif not vis[:, j].any():
            warn.append(f"camera {n!r} saw no marker: left unrefined")
    rho = sigma0 * s0 / s_true                     # apparent / true marker side per camera (problem.py)
    R0, t0 = hand_start_poses(corners, vis, K, dist, R_to, T_to, rho, s_true)
    seen = vis.any(1)                                                   # (F, M)

    # camera graph over shared (frame, marker) observations
    v2 = vis.transpose(1, 0, 2).reshape(C, -1).astype(np.int64)
    linked = linked_cameras(v2 @ v2.T, ref, min_shared) & has_ext & vis.any((0, 2))
    for j, n in enumerate(names):
        if has_ext[j] and j != ref and vis[:, j].any() and not linked[j]:
            warn.append(f"camera {n!r} shares fewer than {min_shared} marker observations with the reference's "
                        "camera group: extrinsics left unrefined")
    terms = list(priors)
    if joint_limits:
        if layout is None:
            from ..layout import load_layout
            layout = load_layout("right_hand")
        terms.append(joint_limit_prior(layout, det.marker_ids, weight=joint_limit_weight,
                                       scale_deg=joint_limit_scale_deg))
    f_idx, c_idx, m_idx = np.nonzero(vis)
    if f_idx.size == 0:
        raise InputError(f"{source}: no marker is seen by a camera with extrinsics; nothing to refine")
    if terms:                                   # one dense group per frame, P = M
        frames = np.flatnonzero(seen.any(1))
        g_of_frame = np.full(F, -1, np.int64)
        g_of_frame[frames] = np.arange(frames.size)
        g_idx, o_idx = g_of_frame[f_idx], m_idx
        obj_seen = seen[frames]
        Ro0 = np.where(obj_seen[..., None, None], np.nan_to_num(R0[frames]), np.eye(3))
        to0 = np.where(obj_seen[..., None], np.nan_to_num(t0[frames]), 0.0)
        objects = np.stack(np.meshgrid(frames, np.arange(M), indexing="ij"), -1)
        terms = [_with_seen(t, obj_seen) for t in terms]   # joint-limit terms skip unseen markers
    else:                                       # one group per seen (frame, marker), P = 1
        fm = np.argwhere(seen)
        gid = np.full((F, M), -1, np.int64)
        gid[fm[:, 0], fm[:, 1]] = np.arange(len(fm))
        g_idx, o_idx = gid[f_idx, m_idx], np.zeros_like(f_idx)
        Ro0, to0 = R0[fm[:, 0], fm[:, 1]][:, None], t0[fm[:, 0], fm[:, 1]][:, None]
        frames, objects, obj_seen = fm[:, 0], fm[:, None, :], np.ones((len(fm), 1), bool)
    n_obs = np.bincount(c_idx, minlength=C)
    ext_free = np.array([j for j in range(C) if refine_cameras and linked[j] and j != ref], dtype=np.int64)
    # the reference camera's factor stays: a common scale of all σ and of the scene leaves every image unchanged
    size_free = np.array([j for j in range(C) if refine_sizes and refine_cameras and linked[j] and n_obs[j] >= 12
                          and j != ref], dtype=np.int64)
    if refine_cameras and ext_free.size == 0:
        warn.append("no camera besides the reference can be refined: the rig is unchanged (only the marker "
                    "poses are adjusted)")
    cfg = dataclasses.replace(cfg, priors=tuple(terms),
                              tilt=dist.shape[1] >= 14 and bool(np.any(dist[:, 12:14] != 0)))
    uvs = corners[f_idx, c_idx, m_idx]
    G, P = Ro0.shape[:2]
    o_flat = g_idx * P + o_idx
    sq = square_object_points(s_true).numpy()
    a = BAArrays(
        obs_group=jnp.asarray(g_idx), obs_obj=jnp.asarray(o_idx), obs_cam=jnp.asarray(c_idx),
        obs_part=jnp.zeros_like(jnp.asarray(g_idx)), obs_uv=jnp.asarray(np.transpose(uvs, (2, 1, 0))),
        obs_w=jnp.ones(len(g_idx)), geometry=jnp.asarray(sq.T[:, :, None]), fx=jnp.asarray(K[:, 0, 0]),
        fy=jnp.asarray(K[:, 1, 1]), cx=jnp.asarray(K[:, 0, 2]), cy=jnp.asarray(K[:, 1, 2]),
        dist=jnp.asarray(pad_dist(dist).T), Rc0=jnp.asarray(np.swapaxes(R_to, 1, 2)),
        tc0=jnp.asarray(np.einsum("cji,cj->ci", R_to, T_to)), sigma0=jnp.asarray(sigma0),
        size_per_sigma=jnp.asarray(s0 / s_true), Ro0=jnp.asarray(Ro0), to0=jnp.asarray(to0),
        Ro0_obs=jnp.asarray(np.transpose(Ro0.reshape(-1, 3, 3)[o_flat], (1, 2, 0))),
        to0_obs=jnp.asarray(to0.reshape(-1, 3)[o_flat].T), ext_free=jnp.asarray(ext_free),
        size_free=jnp.asarray(size_free), loss_scale=jnp.asarray(float(cfg.loss_scale_px)),
        prior_data=tuple(t.data for t in terms),
    )
    refined = [bool(j in set(ext_free.tolist())) for j in range(C)]
    sized = [bool(j in set(size_free.tolist())) for j in range(C)]
    status = camera_status(names, ref, has_ext, vis.any((0, 2)), linked, refined)
    meta = dict(names=names, ref=ref, frames=frames, objects=objects, seen=obj_seen, refined=refined, sized=sized,
                status=status, n_obs=n_obs, n_frames_cam=(vis.sum(2) > 0).sum(0), warnings=warn, s_true=s_true)
    return a, cfg, meta


def refine_hand_session(det: Detections, rig: Rig, layout: HandLayout | None = None, *,
                        marker_size_mm: float | None = None, refine_cameras: bool = True,
                        refine_sizes: bool = True, priors: Sequence[PriorTerm] = (), joint_limits: bool = False,
                        joint_limit_weight: float = 1.0, joint_limit_scale_deg: float = 2.0, loss: str = "huber",
                        loss_scale_px: float = 2.0, max_steps: int = 60, min_shared: int = 12,
                        source: str = "detections", cfg: BAConfig | None = None) -> BARefinement:
    """Bundle-adjust a hand session: one pose per (frame, marker) in the reference frame.

    Args:
        det: hand detections, corners (F, C, M, 4, 2) px; rig: intrinsics and extrinsics
            (cameras without extrinsics are left alone, see the module docstring).
        layout: hand layout (needed for the joint-limit prior; default ``right_hand``).
        marker_size_mm: true printed marker size (fixes the scale); default
            the rig's nominal size.
        refine_cameras, refine_sizes: free the extrinsics / size factors
            (else only the marker poses are adjusted).
        priors: extra plug-in residuals (:class:`~tensorhand.ba.problem.PriorTerm`,
            acting on the (frame, marker) poses; they make each frame one dense group).
        joint_limits: add :func:`~tensorhand.ba.priors.joint_limit_prior` of ``layout``.
        joint_limit_weight, joint_limit_scale_deg: its weight and scale (deg per px-equivalent).
        loss, loss_scale_px: robust loss and its scale (px).
        max_steps: outer LM steps.
        min_shared: (frame, marker) observations a camera must share with
            the reference's camera group to have its extrinsics refined.

    Returns:
        :class:`~tensorhand.ba.session.BARefinement`; ``R_obj``/``t_obj`` are (G, P, …)
        with ``meta["objects"]`` (frame, marker slot) of every object and ``meta["seen"]``.
    """
    base = cfg or BAConfig()
    cfg = dataclasses.replace(base, loss=loss, loss_scale_px=float(loss_scale_px), outer_max_steps=int(max_steps))
    a, cfg, meta = hand_problem(det, rig, layout, marker_size_mm=marker_size_mm, refine_cameras=refine_cameras,
                                refine_sizes=refine_sizes, priors=priors, joint_limits=joint_limits,
                                joint_limit_weight=joint_limit_weight, joint_limit_scale_deg=joint_limit_scale_deg,
                                min_shared=min_shared, cfg=cfg, source=source)
    sol = solve(a, cfg)
    finite_or_raise(sol, source)
    names = meta["names"]
    new = rig_from_theta(rig, names, sol.theta, a, meta["refined"], meta["sized"])
    report = session_report(rig_before=rig, rig_after=new, a=a, cfg=cfg, sol=sol, meta=meta)
    if cfg.priors:
        pr = np.asarray(prior_residuals(jnp.asarray(sol.xi), a, cfg))
        report["priors"] = {"names": [p.name for p in cfg.priors],
                            "residual_rms_after": float(np.sqrt(np.mean(pr ** 2))) if pr.size else 0.0}
    new.extra["bundle_adjustment"] = report
    R, t = object_poses_np(sol.xi, a)
    return BARefinement(new, report, sol, meta["frames"], R, t, meta)
