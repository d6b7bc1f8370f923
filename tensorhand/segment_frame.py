"""Which frame stands for a segment: the proximal marker's, or the midpoint of both markers' (issue 9).

Each segment carries two markers glued on one bone, each with its own small mounting rotation (a few degrees,
different for every marker). SPEC §2 takes the **proximal** marker's frame as the segment frame, so that
marker's mounting error alone tilts the joint axes: the joint rotation relative to rest,
``J_restᵀ J``, is the bone's conjugated by the distal segment's frame error (``Bᵀ (J_b,restᵀ J_b) B``), which
moves flexion into radial deviation and self-rotation. The fused fit (:mod:`tensorhand.fused`) estimates the
distal marker's pose in the proximal marker's frame, ``R_off`` (fixed per session); with it both markers give
an estimate of the bone frame, and their geodesic **midpoint** averages the two independent mounting errors
(about 1/√2 of one marker's tilt):

    ``R_mid = R_prx · D``,  ``D = exp(½ log(R_off R_nomᵀ))``

where ``R_nom`` is the distal marker's *nominal* orientation in the proximal marker's frame (identity for the
bundled layouts, whose two markers of a segment share the bone's axes, SPEC §5). ``D`` is constant per
segment, so the change is a right-multiplication of every fused segment rotation after the fit.

* :func:`midpoint_correction` — ``D`` (S, 3, 3) from ``R_off``;
* :func:`apply_segment_frame` — segment rotations ``R_seg · D``;
* :func:`joint_rotation_to_proximal` — a joint rotation measured in midpoint frames expressed in the
  proximal markers' frames again (``D_p J D_dᵀ``), e.g. a resting rotation shared with orient-mat.

Convention: rotations map segment (or marker) → a common frame (RCS); ``R_off = R_prxᵀ R_dis`` maps the
distal marker's frame into the proximal marker's. The midpoint frame coincides with the proximal marker's
frame when both markers sit at their nominal orientations (``R_off = R_nom``), so angles stay in SPEC §2's
axes (x distal, z dorsal). Rotations are float64; a segment whose ``R_off`` is not finite (no offset estimate)
keeps the proximal frame (``D = I``).
"""

from __future__ import annotations

import torch
from kornia.geometry.conversions import quaternion_to_rotation_matrix, rotation_matrix_to_quaternion

from ._checks import check_shape
from .errors import InputError

__all__ = ["SEGMENT_FRAMES", "midpoint_correction", "apply_segment_frame", "joint_rotation_to_proximal",
           "check_segment_frame"]

#: the segment-frame definitions: ``proximal`` (SPEC §2, the paper's) and ``midpoint`` (of both markers)
SEGMENT_FRAMES = ("proximal", "midpoint")


def midpoint_correction(R_off: torch.Tensor, R_nominal: torch.Tensor | None = None) -> torch.Tensor:
    """The rotation ``D = exp(½ log(R_off R_nomᵀ))`` that turns the proximal marker's frame into the midpoint.

    The half rotation is taken on the unit quaternion (``q`` with ``w ≥ 0``: the shorter way), as the
    normalised ``q + 1`` — the slerp halfway between the identity and ``q``, smooth at the identity (where
    the logarithm's axis is undefined).

    Args:
        R_off: (S, 3, 3) distal marker → proximal marker frame of each segment (e.g.
            :func:`tensorhand.fused.marker_offsets`); NaN rows allowed.
        R_nominal: optional (S, 3, 3) or (3, 3) nominal ``R_off`` of the layout (default identity: the two
            markers glued parallel).

    Returns:
        (S, 3, 3) float64 proper rotations; identity where ``R_off`` is not finite.
    """
    S = check_shape(R_off, "S 3 3", "R_off")["S"]
    R = R_off.to(torch.float64)
    if R_nominal is not None:
        Rn = R_nominal.to(device=R.device, dtype=torch.float64)
        if Rn.shape != (3, 3):
            check_shape(Rn, "S 3 3", "R_nominal", {"S": S})
        R = R @ Rn.transpose(-1, -2)
    good = torch.isfinite(R).all(-1).all(-1)
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    R = torch.where(good[:, None, None], R, eye)
    q = rotation_matrix_to_quaternion(R, eps=1e-12)  # (S, 4) w, x, y, z
    q = q * torch.where(q[:, :1] < 0, -1.0, 1.0)
    h = q + torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=R.dtype, device=R.device)
    h = h / torch.linalg.norm(h, dim=-1, keepdim=True)
    return quaternion_to_rotation_matrix(h)


def apply_segment_frame(R_seg: torch.Tensor, D: torch.Tensor) -> torch.Tensor:
    """Segment rotations in the corrected frame: ``R_seg · D`` per segment.

    Args:
        R_seg: (..., S, 3, 3) proximal-marker-frame segment → common frame rotations (NaN passes through).
        D: (S, 3, 3) :func:`midpoint_correction`.

    Returns:
        (..., S, 3, 3), ``R_seg``'s dtype.
    """
    s = check_shape(R_seg, "* S 3 3", "R_seg")
    check_shape(D, "S 3 3", "D", s)
    return R_seg @ D.to(R_seg.dtype)


def joint_rotation_to_proximal(J: torch.Tensor, D: torch.Tensor, joint_prox: torch.Tensor,
                               joint_dist: torch.Tensor) -> torch.Tensor:
    """A joint rotation between corrected segment frames, expressed between the proximal markers' frames.

    With ``R'_s = R_s D_s``, ``J' = R'_pᵀ R'_d = D_pᵀ J D_d``, so ``J = D_p J' D_dᵀ`` (exact: chordal means and
    SVD projections commute with this, so a resting rotation maps the same way).

    Args:
        J: (..., J, 3, 3) joint rotations in the corrected frames.
        D: (S, 3, 3) :func:`midpoint_correction`.
        joint_prox, joint_dist: long (J,) each joint's proximal / distal segment.

    Returns:
        (..., J, 3, 3) in the proximal markers' frames.
    """
    s = check_shape(J, "* J 3 3", "J")
    check_shape(D, "S 3 3", "D")
    check_shape(joint_prox, "J", "joint_prox", s)
    check_shape(joint_dist, "J", "joint_dist", s)
    Dd = D.to(J.dtype)
    return Dd[joint_prox] @ J @ Dd[joint_dist].transpose(-1, -2)


def check_segment_frame(name: str) -> str:
    """``name`` if it is one of :data:`SEGMENT_FRAMES`, else :class:`~tensorhand.errors.InputError`."""
    if name not in SEGMENT_FRAMES:
        raise InputError(f"segment_frame: expected one of {', '.join(SEGMENT_FRAMES)}, got {name!r}")
    return name
