"""Accuracy of an engine run against a simulator's ground truth.

The truth comes from :mod:`tensorhand.synth` (its own implementation of the
SPEC §4.6 definitions on the *true* marker poses), never from the engine. The numpy decompositions and the SVD projection
here are deliberately independent of :mod:`tensorhand.geometry.rotations`
(the code under test). Used by ``tensorhand demo``, ``experiments/accuracy.py`` and the tests.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import torch

from ..engine import EngineOptions, EngineResult, SessionTensors, compute_angles
from ..layout import DOFS

__all__ = ["truth_angles", "rest_relative_truth", "angle_errors", "oracle_choice", "selection_accuracy", "oracle_angles", "rmse_table"]


def truth_angles(truth: dict[str, np.ndarray], method: str, variant: str) -> np.ndarray:
    """Absolute truth angles (F, J, 3) deg for a method/variant (NaN where the method has no such DOF)."""
    if method in ("orient_mat", "fused"):  # fused measures the same proximal-marker rotations
        return np.asarray(truth["angles_orient_mat"], dtype=np.float64)
    if method == "kinematic":
        return np.asarray(truth["joint_angles_kinematic"], dtype=np.float64)
    a = np.asarray(truth[f"angles_{method}_{variant}"], dtype=np.float64)  # (F, J, 2)
    return np.concatenate([a, np.full(a.shape[:2] + (1,), np.nan)], -1)


def angle_errors(
    engine_deg: np.ndarray, truth_abs_deg: np.ndarray, zero_frames: np.ndarray | None,
    rest_used: np.ndarray | None = None,
) -> np.ndarray:
    """Engine minus truth (F, J, 3), the truth re-zeroed the way the engine zeroed.

    Args:
        engine_deg: (F, J, 3) engine angles (relative to ``zero_frames``, or
            absolute when ``zero_frames`` is None).
        truth_abs_deg: (F, J, 3) absolute truth.
        zero_frames: int (J, 3) the engine's reference frame per series (−1: never measured).
        rest_used: bool (F, J, 3) for the engine's ``zero="rest"``: the frames whose median is each
            series' reference (:class:`tensorhand.rest.RestReference` ``used``); the truth is re-zeroed
            by its median over the same frames (overrides ``zero_frames``).
    """
    t = truth_abs_deg
    if rest_used is not None:
        u = np.asarray(rest_used, bool)
        masked = torch.from_numpy(np.where(u, t, np.nan))
        ref = masked.nanmedian(0).values.numpy()  # torch's median (lower middle value), as the engine's
        return engine_deg - (t - np.where(u.any(0), ref, np.nan)[None])
    if zero_frames is not None:
        z = np.asarray(zero_frames)
        ref = np.take_along_axis(t, np.clip(z, 0, None)[None], 0)[0]
        t = t - np.where(z >= 0, ref, np.nan)[None]
    return engine_deg - t


def rest_relative_truth(truth: dict[str, np.ndarray], layout, used: np.ndarray | None) -> np.ndarray:
    """The true joint rotations relative to their resting rotation, as YZX angles (F, J, 3) deg.

    The truth side of the fused method's zero (``yzx(J_restᵀ J)``, :func:`tensorhand.rest.rest_relative_rotations`)
    computed from the simulator's true marker rotations with its own numpy decomposition
    (:func:`tensorhand.truth_angles.orient_mat_angles`): ``J = R_prxᵀ R_dis`` of the two segments' proximal
    markers, ``J_rest`` their chordal mean over the frames the engine used for its resting reference
    (``used`` (F, J, 3) bool; None = frame 0), projected to SO(3) by SVD.
    """
    from ..truth_angles import orient_mat_angles

    R = np.asarray(truth["R_marker"], dtype=np.float64)  # (F, M, 3, 3) marker → common frame
    idx = layout.indices([int(m) for m in truth["marker_ids"]])
    mp = np.asarray(idx.seg_prox)[np.asarray(idx.joint_prox)]
    md = np.asarray(idx.seg_prox)[np.asarray(idx.joint_dist)]
    J = np.einsum("fjba,fjbc->fjac", R[:, mp], R[:, md])  # (F, J, 3, 3)
    F, NJ = J.shape[:2]
    w = np.zeros((F, NJ), bool)
    if used is None:
        w[0] = True
    else:
        w = np.asarray(used, bool).any(-1)
    Jm = np.einsum("fj,fjab->jab", w.astype(np.float64), J) / np.maximum(w.sum(0), 1)[:, None, None]
    U, _, Vt = np.linalg.svd(Jm)
    d = np.sign(np.linalg.det(U @ Vt))
    J_rest = U @ (np.eye(3) * np.stack([np.ones_like(d), np.ones_like(d), d], -1)[:, None, :]) @ Vt
    hs = float(truth["handedness_sign"]) if "handedness_sign" in truth else float(layout.handedness_sign)
    out = orient_mat_angles(np.broadcast_to(J_rest[None], J.shape), J, hs)
    out[:, ~w.any(0)] = np.nan
    return out


def oracle_choice(st: SessionTensors, R_true_cam: np.ndarray | torch.Tensor) -> torch.Tensor:
    """Per entry, the solution whose rotation is closer to the true rotation (int8 (F, C, M), −1 invisible)."""
    Rt = torch.as_tensor(np.asarray(R_true_cam), dtype=torch.float64, device=st.poses.R.device)
    tr = (st.poses.R * Rt[..., None, :, :]).sum((-1, -2))  # trace(R_uᵀ R_true) per u: larger = closer
    ch = (tr[..., 1] > tr[..., 0]).to(torch.int8)
    return torch.where(st.poses.visible, ch, torch.full_like(ch, -1))


def _solution_separation_deg(st: SessionTensors) -> torch.Tensor:
    R = st.poses.R
    tr = (R[..., 0, :, :] * R[..., 1, :, :]).sum((-1, -2))
    return torch.rad2deg(torch.arccos(((tr - 1) / 2).clamp(-1, 1)))


def selection_accuracy(st: SessionTensors, oracle: torch.Tensor, min_separation_deg: float = 5.0) -> dict[str, Any]:
    """How often the selection picks the solution closer to the truth.

    Counted over decided visible entries whose two solutions differ by more
    than ``min_separation_deg`` (elsewhere the choice hardly matters).
    """
    sep = _solution_separation_deg(st)
    vis = st.poses.visible
    amb = vis & (sep > min_separation_deg)
    dec = amb & (st.choice >= 0)
    right = dec & (st.choice == oracle)
    return {
        "visible": int(vis.sum()),
        "separated_entries": int(amb.sum()),
        "separated_decided": int(dec.sum()),
        "correct": int(right.sum()),
        "accuracy": float(right.sum()) / max(1, int(dec.sum())),
        "undecided_fraction": float((vis & (st.choice < 0)).sum()) / max(1, int(vis.sum())),
        "min_separation_deg": min_separation_deg,
    }


def oracle_angles(result: EngineResult, oracle: torch.Tensor, options: EngineOptions, with_rest: bool = False):
    """Angles with the oracle's choice for every entry (the best any selection could do)."""
    st = replace(result.session, choice=oracle, fused=None)  # fused poses belong to the engine's own choice
    return compute_angles(st, result.layout, options, with_rest=with_rest)


def rmse_table(
    errors: dict[tuple[str, str], np.ndarray], layout, joints_mask=None
) -> list[dict[str, Any]]:
    """RMSE (deg) over frames and joints per (method, variant, dof), for the DOFs the layout reports.

    ``errors[(method, variant)]`` is (F, J, 3); orient_mat and fused also report ``self_rot``.
    """
    rows = []
    for (method, variant), e in errors.items():
        for di, dof in enumerate(DOFS):
            use = np.array([dof in j.dofs or (method in ("orient_mat", "fused", "oracle") and dof == "self_rot")
                            for j in layout.joints])
            if not use.any():
                continue
            x = e[:, use, di]
            x = x[np.isfinite(x)]
            if x.size == 0:
                continue
            rows.append({"method": method, "variant": variant, "dof": dof, "n": int(x.size),
                         "rmse_deg": float(np.sqrt(np.mean(x ** 2))), "mean_deg": float(x.mean()),
                         "p95_abs_deg": float(np.percentile(np.abs(x), 95))})
    return rows
