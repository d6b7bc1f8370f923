"""What the board and hand refinements share: rig ↔ state, the camera graph, the result and its report.

Convention: the rig stores camera→reference (``X_ref = R_to_ref X_cam −
T_to_ref``, SPEC Eq. 2), the solver reference→camera (``R_c = R_to_refᵀ``,
``t_c = R_to_refᵀ T_to_ref``); marker sizes in mm, ``σ_j = s_j / s0``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import TensorhandError
from ..io.rig import CameraModel, Rig
from .problem import BAArrays, BAConfig, cameras, object_poses, raw_errors
from .solver import BASolution, _compiled

__all__ = ["BARefinement", "camera_arrays", "camera_extrinsics", "rig_from_theta", "camera_status",
           "finite_or_raise", "object_poses_np", "reprojection_table", "session_report"]


@dataclass
class BARefinement:
    """Result of a refinement.

    Attributes:
        rig: the refined rig (``extra["bundle_adjustment"]`` holds the report).
        report: per-camera before/after table, solver status, warnings.
        solution: the raw solver output.
        frames: int (G,) session frame of each group.
        R_obj, t_obj: (G, P, 3, 3), (G, P, 3) refined object→reference poses (mm).
        meta: the problem builder's bookkeeping (camera names, status, objects, …).
    """

    rig: Rig
    report: dict[str, Any]
    solution: BASolution
    frames: np.ndarray
    R_obj: np.ndarray
    t_obj: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)


def camera_arrays(rig: Rig, names: Sequence[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Intrinsics of ``names`` (that order): K (C, 3, 3), dist (C, D) zero-padded, σ (C,) = s_j / s0."""
    a = rig.arrays(names)
    return a.K, a.dist, a.size_factor


def camera_extrinsics(rig: Rig, names: Sequence[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Extrinsics of ``names`` (that order) as the rig holds them: has (C,) bool (the reference counts as
    registered), R_to_ref (C, 3, 3) and T_to_ref (C, 3) — identity / zero for the reference and for cameras
    without extrinsics (``P_ref = R p − T``, SPEC Eq. 2)."""
    a = rig.arrays(names)
    return a.has_extrinsics, a.R, a.T


def rig_from_theta(rig: Rig, names: Sequence[str], theta: np.ndarray, a: BAArrays,
                   refined: Sequence[bool], sized: Sequence[bool]) -> Rig:
    """A copy of ``rig`` with the extrinsics / sizes of the refined cameras replaced (others untouched)."""
    # jitted: one small program instead of an XLA compilation per eager op (seconds in a fresh process)
    R_c, t_c, sigma = (np.asarray(v) for v in jax.jit(cameras)(jnp.asarray(theta), a))
    cams = dict(rig.cameras)
    for j, n in enumerate(names):
        c = rig.cameras[n]
        R, T, s = c.R_to_ref, c.T_to_ref, c.marker_size_mm
        if n == rig.reference_camera:
            R, T = np.eye(3), np.zeros(3)
        elif refined[j]:
            R, T = R_c[j].T, R_c[j].T @ t_c[j]
        if sized[j]:
            s = float(sigma[j] * rig.marker_size_mm)
        cams[n] = CameraModel(n, c.K, c.dist, c.width, c.height, R, T, s, dict(c.extra))
    return Rig(rig.reference_camera, rig.marker_size_mm, cams, dict(rig.extra))


def camera_status(names: Sequence[str], ref: int, has_ext: np.ndarray, saw: np.ndarray, linked: np.ndarray,
                  refined: Sequence[bool]) -> list[str]:
    """One word per camera for the report: reference, refined, or why it was left alone / unrefined."""
    out = []
    for j in range(len(names)):
        if j == ref:
            out.append("reference")
        elif not has_ext[j]:
            out.append("left alone (no extrinsics)")
        elif not saw[j]:
            out.append("unrefined (no observations)")
        elif not linked[j]:
            out.append("unrefined (too few shared observations)")
        elif refined[j]:
            out.append("refined")
        else:
            out.append("unrefined (fixed)")
    return out


def finite_or_raise(sol: BASolution, what: str) -> None:
    """Raise :class:`~tensorhand.errors.TensorhandError` if the solution has non-finite values."""
    if not (np.isfinite(sol.theta).all() and np.isfinite(sol.xi).all() and np.isfinite(sol.cost)):
        raise TensorhandError(f"{what}: the solver produced non-finite values (result {sol.result}); "
                              "check the starting calibration")


def object_poses_np(xi: np.ndarray, a: BAArrays) -> tuple[np.ndarray, np.ndarray]:
    """(G, P, 6) increments → NumPy object→reference R (G, P, 3, 3), t (G, P, 3) mm."""
    R, t = jax.jit(object_poses)(jnp.asarray(xi), a.Ro0, a.to0)
    return np.asarray(R), np.asarray(t)


def reprojection_table(errs: np.ndarray, cam_idx: np.ndarray, C: int) -> list[dict[str, float]]:
    """Per-camera RMS / median corner error (px) from (N, 4, 2) errors and (N,) camera indices."""
    n = np.linalg.norm(errs, axis=-1)                                  # (N, 4)
    out = []
    for j in range(C):
        e = n[cam_idx == j].reshape(-1)
        out.append({"rms_px": float(np.sqrt(np.mean(e**2))) if e.size else float("nan"),
                    "median_px": float(np.median(e)) if e.size else float("nan")})
    return out


def _rotation_change_deg(R0: np.ndarray, R1: np.ndarray) -> float:
    dR = R0.T @ R1
    return float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))


def session_report(*, rig_before: Rig, rig_after: Rig, a: BAArrays, cfg: BAConfig, sol: BASolution,
                   meta: dict[str, Any], warnings: Sequence[str] = (),
                   registered: tuple[list | None, list | None] | None = None,
                   registered_board: tuple[list | None, list | None] | None = None) -> dict[str, Any]:
    """The refinement's report: per camera status, reprojection RMS and sizes before/after, solver status.

    Args:
        rig_before, rig_after: the starting and the refined rig.
        a, cfg, sol, meta: the problem, its settings, the solver's output and the builder's ``meta``.
        warnings: extra warnings put before the builder's.
        registered, registered_board: optional (before, after) per-camera registration tables
            (board sessions: the paper's Table 2 and the whole-board version).
    """
    names, C = meta["names"], len(meta["names"])
    th0, xs = jnp.zeros(sol.theta.shape), jnp.asarray(sol.xi_start)
    err = _compiled("raw_errors", cfg, False, lambda: (lambda t_, x_, a_: raw_errors(t_, x_, a_, cfg)), th0, xs, a)
    e0 = np.asarray(err(th0, xs, a))
    e1 = np.asarray(err(jnp.asarray(sol.theta), jnp.asarray(sol.xi), a))
    cam = np.asarray(a.obs_cam)
    rp0, rp1 = reprojection_table(e0, cam, C), reprojection_table(e1, cam, C)
    status = meta.get("status") or ["reference" if j == meta["ref"] else
                                    ("refined" if meta["refined"][j] else "unrefined") for j in range(C)]
    cams = {}
    for j, n in enumerate(names):
        c0, c1 = rig_before.cameras[n], rig_after.cameras[n]
        d = {"status": status[j], "reference": j == meta["ref"],
             "refined_extrinsics": meta["refined"][j], "refined_size": meta["sized"][j],
             "observations": int(meta["n_obs"][j]), "frames": int(meta["n_frames_cam"][j]),
             "reprojection_before": rp0[j], "reprojection_after": rp1[j],
             "marker_size_mm_before": rig_before.marker_size_of(n),
             "marker_size_mm_after": rig_after.marker_size_of(n)}
        if c0.has_extrinsics and c1.has_extrinsics:
            d["rotation_change_deg"] = _rotation_change_deg(c0.R_to_ref, c1.R_to_ref)
            d["translation_change_mm"] = float(np.linalg.norm(c1.T_to_ref - c0.T_to_ref))
        if registered is not None and registered[0] is not None and j != meta["ref"]:
            d["registered_before"], d["registered_after"] = registered[0][j], registered[1][j]
        if registered_board is not None and j != meta["ref"]:
            d["registered_board_before"], d["registered_board_after"] = registered_board[0][j], registered_board[1][j]
        cams[n] = d
    return {"method": "bundle adjustment (variable projection, optimistix LM)",
            "reference_camera": names[meta["ref"]],
            "loss": cfg.loss, "loss_scale_px": cfg.loss_scale_px,
            "solver": {"stages_loss_scale_px": sol.stages, "result": sol.result, "success": sol.success,
                       "outer_steps": sol.n_steps, "cost_before": sol.cost0, "cost_after": sol.cost,
                       "inner_converged": sol.inner_converged, "compile_s": sol.compile_s, "solve_s": sol.solve_s},
            "frames_used": int(a.Ro0.shape[0]), "observations": int(cam.size), "cameras": cams,
            "warnings": list(warnings) + list(meta["warnings"])}

