"""Plug-in residuals for the bundle adjustment, and the joint-limit prior.

A plug-in is a :class:`~tensorhand.ba.problem.PriorTerm`::

    PriorTerm(name, fn, weight, data)

with ``fn(R, t, data) -> (G, n)``: residuals of each group (a hand frame) as
a function of its objects' poses in the reference frame — ``R`` (G, P, 3, 3)
object→reference rotations, ``t`` (G, P, 3) positions (mm); for hand
sessions object p is the marker in detection slot p. The solver appends
``weight · fn(...)`` to the reprojection residuals (px), so a residual of
1 costs as much as a 1 px corner error; pass a list of terms as ``priors=``
to :func:`tensorhand.ba.refine_hand_session`. ``fn`` must be written in
``jax.numpy`` (it is differentiated by forward mode); keep Python values
(indices, flags) in the closure or in ``data`` as arrays.

The first plug-in is :func:`joint_limit_prior`: a soft, one-sided penalty
on the orient-mat angles (SPEC §4.6) of every joint and DOF outside the
layout's anatomical ranges ``limits_deg`` (configs/layouts/*.yaml).
"""

from __future__ import annotations

from typing import Sequence

import jax.numpy as jnp
import numpy as np

from .._checks import check_shape
from ..errors import InputError
from ..layout import DOFS, HandLayout
from .problem import PriorTerm

__all__ = ["PriorTerm", "orient_mat_angles", "joint_limit_prior"]


def orient_mat_angles(R_prx: jnp.ndarray, R_dis: jnp.ndarray, handedness_sign: float = 1.0) -> jnp.ndarray:
    """Orient-mat joint angles (SPEC §4.6) in degrees.

    ``J = R_prxᵀ R_dis = R_y(β) R_z(γ) R_x(α)``; β = atan2(−J₂₀, J₀₀)
    (flex_ext), γ = asin(J₁₀) (rad_uln), α = atan2(−J₁₂, J₁₁) (self_rot);
    a left hand (``handedness_sign = −1``) flips γ and α.

    A deliberate JAX copy of :func:`tensorhand.geometry.rotations.yzx_angles`: the solver differentiates
    the prior in ``jax.numpy`` (forward mode), which the torch function cannot take part in; the asin
    argument is clipped just inside ±1 so that its derivative stays finite.

    Args:
        R_prx, R_dis: (..., 3, 3) marker→(any common frame) rotations of the
            proximal markers of the joint's proximal and distal segments.

    Returns:
        (..., 3) ``[flex_ext, rad_uln, self_rot]`` (deg).
    """
    check_shape(R_prx, "* 3 3", "R_prx")
    check_shape(R_dis, "* 3 3", "R_dis")
    J = jnp.swapaxes(R_prx, -1, -2) @ R_dis
    beta = jnp.arctan2(-J[..., 2, 0], J[..., 0, 0])
    gamma = jnp.arcsin(jnp.clip(J[..., 1, 0], -1.0 + 1e-12, 1.0 - 1e-12))
    alpha = jnp.arctan2(-J[..., 1, 2], J[..., 1, 1])
    s = float(handedness_sign)
    return jnp.degrees(jnp.stack([beta, s * gamma, s * alpha], axis=-1))


def joint_limit_prior(
    layout: HandLayout,
    marker_ids: Sequence[int],
    *,
    scale_deg: float = 2.0,
    weight: float = 1.0,
    rest_deg: np.ndarray | None = None,
    dofs: Sequence[str] = DOFS,
    seen: np.ndarray | None = None,
) -> PriorTerm:
    """Soft joint-limit prior on the orient-mat angles of every joint and DOF.

    Residual per (frame, joint, DOF): ``(max(0, lo − θ) + max(0, θ − hi)) /
    scale_deg`` with θ the angle relative to ``rest_deg`` — zero inside the
    range, growing linearly (cost quadratically) outside. With the default
    weight 1 and scale 2°, 2° beyond a limit cost as much as a 1 px corner
    error. Joints or DOFs without ``limits_deg`` in the layout are skipped.

    Args:
        layout: hand layout (segments, joints, ``limits_deg``, handedness).
        marker_ids: (M,) the detections' marker IDs (object p = slot p).
        scale_deg: angle (deg) that costs like one pixel.
        weight: overall weight.
        rest_deg: (J, 3) resting-pose angles the limits are relative to
            (default 0: limits on absolute angles).
        dofs: which DOFs to constrain.
        seen: optional bool (G, M): objects that exist per group; joints with
            an unseen marker are not penalised in that group.

    Returns:
        A :class:`PriorTerm` named ``"joint_limits"``.
    """
    idx = layout.indices(marker_ids)
    prx = idx.seg_prox[idx.joint_prox]
    dis = idx.seg_prox[idx.joint_dist]
    J = len(layout.joints)
    lo = np.full((J, 3), -np.inf)
    hi = np.full((J, 3), np.inf)
    for k, j in enumerate(layout.joints):
        for d, (a, b) in j.limits_deg.items():
            if d in dofs:
                lo[k, DOFS.index(d)], hi[k, DOFS.index(d)] = a, b
    has = np.isfinite(lo) & np.isfinite(hi)
    if not has.any():
        raise InputError(f"layout {layout.name!r}: no joint has limits_deg for DOFs {list(dofs)}")
    rest = np.zeros((J, 3)) if rest_deg is None else np.asarray(rest_deg, np.float64).reshape(J, 3)
    data = {"lo": jnp.asarray(np.where(has, lo, 0.0)), "hi": jnp.asarray(np.where(has, hi, 0.0)),
            "has": jnp.asarray(has.astype(np.float64)), "rest": jnp.asarray(rest)}
    if seen is not None:
        seen = np.asarray(seen, bool)
        data["pair_seen"] = jnp.asarray((seen[:, prx] & seen[:, dis]).astype(np.float64))
    sign = layout.handedness_sign
    prx_j, dis_j = jnp.asarray(prx), jnp.asarray(dis)
    s = float(scale_deg)

    def fn(R: jnp.ndarray, t: jnp.ndarray, d: dict) -> jnp.ndarray:
        ang = orient_mat_angles(R[:, prx_j], R[:, dis_j], sign) - d["rest"]      # (G, J, 3)
        r = (jnp.maximum(d["lo"] - ang, 0.0) + jnp.maximum(ang - d["hi"], 0.0)) * d["has"] / s
        if "pair_seen" in d:
            r = r * d["pair_seen"][..., None]
        if "seen" in d:  # (G, M) added by refine_hand_session
            r = r * (d["seen"][:, prx_j] * d["seen"][:, dis_j])[..., None]
        return r.reshape(R.shape[0], -1)

    # residual (joint k, DOF d) is column 3k + d of fn's output and reads the joint's two proximal markers
    reads = tuple((int(prx[k]), int(dis[k])) for k in range(J) for _ in range(3))
    return PriorTerm("joint_limits", fn, float(weight), data, objects=tuple(sorted({int(i) for i in (*prx, *dis)})),
                     reads=reads)
