"""Joint angles by the three methods of SPEC §4.6, batched over frames.

* :func:`pos_angles` — segment vectors from mean marker positions in the
  reference frame (:func:`mean_marker_positions`);
* :func:`orient_x_angles` — segment vectors from the proximal markers'
  x-axes in the reference frame (:func:`mean_x_axes`);
* :func:`orient_mat_angles` — per camera, the relative rotation of the two
  segments' proximal markers, decomposed as YZX Euler angles, then combined
  over cameras.

All three return degrees in the reported convention. These are the angle
stage of the engine (its compiled chunk kernel calls them with the layout as
:class:`AngleIndices`); a :class:`tensorhand.layout.LayoutIndices` is accepted
too and converted.

Convention (SPEC §2, §4.6): flexion positive (the distal segment bends
toward the palm), radial deviation positive (toward the thumb side), for both
hands. Last axis of every angle tensor = DOF ``(flex_ext, rad_uln,
self_rot)``; vector methods leave ``self_rot`` NaN (not measurable).
Orient-mat: ``J = R_prxᵀ R_dis = R_y(β) R_z(γ) R_x(α)`` with β = flex_ext,
γ = rad_uln, α = self_rot. Left hands (``handedness_sign = −1``) have
marker y-axes pointing ulnarly: rad_uln and self_rot are negated, and the
hand frame of the vector methods is mirrored (z = −unit(V_plane × V_x)) so
that z stays dorsal.

Why one module: it is the one implementation of SPEC §4.6 (issue 9 asked for
the angle stage to exist once); the three methods share :class:`AngleIndices`,
the sign convention above and the resting-pose handling, and the engine's
compiled angle kernel calls them together, so §4.6 reads here top to bottom.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from ._checks import check_shape
from .geometry.rotations import project_to_so3, yzx_angles
from .layout import LayoutIndices

__all__ = [
    "AngleIndices",
    "mean_marker_positions",
    "mean_x_axes",
    "signed_vector_angle",
    "hand_frame",
    "segment_vector_angles",
    "vector_method_angles",
    "pos_angles",
    "orient_x_angles",
    "relative_rotations",
    "combine_orient_mat",
    "orient_mat_angles",
    "view_precision",
    "zero_reference",
    "ORIENT_MAT_VARIANTS",
    "VECTOR_VARIANTS",
]

VECTOR_VARIANTS = ("paper", "projected")
ORIENT_MAT_VARIANTS = ("mean", "rotavg", "median", "weighted")
#: ``weighted`` orient-mat reports a joint only where one camera sees both of its markers at least this tilted (°).
WEIGHTED_MIN_TILT_DEG = 20.0


class AngleIndices(NamedTuple):
    """A hand layout as the angle functions use it: index tensors on the data's device.

    A NamedTuple of tensors and Python numbers, so that it passes through ``torch.compile`` (the engine's
    chunk kernel builds one); :meth:`of` converts a :class:`tensorhand.layout.LayoutIndices`.

    Attributes:
        seg_prox, seg_dist: long (S,) marker slots (indices into M) of each segment's proximal / distal marker.
        joint_prox, joint_dist: long (J,) segment indices of each joint's proximal / distal segment.
        hand_x, hand_plane: the segments that define CS_hand (MC3, MC4).
        handedness_sign: +1 right hand, −1 left.
    """

    seg_prox: torch.Tensor
    seg_dist: torch.Tensor
    joint_prox: torch.Tensor
    joint_dist: torch.Tensor
    hand_x: int
    hand_plane: int
    handedness_sign: float

    @staticmethod
    def of(idx: "LayoutIndices | AngleIndices", device: torch.device | str | None = None) -> "AngleIndices":
        """``idx`` as :class:`AngleIndices` on ``device`` (an :class:`AngleIndices` is returned as is)."""
        if isinstance(idx, AngleIndices):
            return idx
        t = lambda a: torch.as_tensor(a, dtype=torch.long, device=device)  # noqa: E731
        return AngleIndices(t(idx.seg_prox), t(idx.seg_dist), t(idx.joint_prox), t(idx.joint_dist),
                            int(idx.hand_x), int(idx.hand_plane), float(idx.handedness_sign))


def mean_marker_positions(t_cam: torch.Tensor, valid: torch.Tensor, R_cam: torch.Tensor,
                          T_cam: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """pos's marker positions: each camera's marker centre mapped into the RCS, averaged over cameras.

    Convention: camera j → RCS as ``P_ref = R_j p_j − T_j`` (SPEC §4.4, Eq. 2); ``t_cam`` already scaled by
    each camera's size factor (SPEC §4.3).

    Args:
        t_cam: (F, C, M, 3) selected marker centres in each camera's frame, mm (any values where not valid).
        valid: bool (F, C, M) visible in a registered camera.
        R_cam, T_cam: (C, 3, 3), (C, 3) camera → RCS.

    Returns:
        P̄ (F, M, 3) mm (NaN where no camera counts), n_cameras (F, M).
    """
    s = check_shape(t_cam, "F C M 3", "t_cam")
    check_shape(valid, "F C M", "valid", s)
    P = torch.einsum("cij,fcmj->fcmi", R_cam, t_cam) - T_cam[None, :, None, :]
    n = valid.sum(1)
    return torch.where(valid[..., None], P, torch.zeros_like(P)).sum(1) / n[..., None], n


def mean_x_axes(R_seg: torch.Tensor, valid: torch.Tensor, R_cam: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """orient-x's axes: each segment's proximal-marker x-axis in the RCS, averaged over cameras, normalised.

    Args:
        R_seg: (F, C, S, 3, 3) selected marker → camera rotations of each segment's proximal marker.
        valid: bool (F, C, S) visible and decided in a registered camera.
        R_cam: (C, 3, 3) camera → RCS rotations.

    Returns:
        OX̄ (F, S, 3) unit (NaN where no camera counts), n_cameras (F, S).
    """
    s = check_shape(R_seg, "F C S 3 3", "R_seg")
    check_shape(valid, "F C S", "valid", s)
    X = torch.einsum("cij,fcsj->fcsi", R_cam, R_seg[..., :, 0])
    n = valid.sum(1)
    Xm = torch.where(valid[..., None], X, torch.zeros_like(X)).sum(1) / n[..., None]
    return Xm / torch.linalg.norm(Xm, dim=-1, keepdim=True), n


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / torch.linalg.norm(v, dim=-1, keepdim=True)


def signed_vector_angle(
    v_prx: torch.Tensor, v_dis: torch.Tensor, v_ref: torch.Tensor, projected: bool = False
) -> torch.Tensor:
    """The paper's Eq. 3: ``sign((V_prx × V_dis)·V_ref) · arccos(V_prx·V_dis)``.

    Args:
        v_prx, v_dis: (..., 3) segment vectors (any length).
        v_ref: (..., 3) unit reference axis (y of CS_hand for flexion, z for
            deviation).
        projected: first project both vectors onto the plane normal to
            ``v_ref`` (separates the DOFs at 2-DOF joints).

    Returns:
        (...) radians. Note: with ``projected=False`` the magnitude is the full
        3-D angle between the vectors whatever the DOF (the paper's method).

    Examples:
        >>> import torch
        >>> x, y, z = torch.eye(3, dtype=torch.float64)
        >>> round(float(signed_vector_angle(x, y, z)), 4), round(float(signed_vector_angle(x, y, -z)), 4)
        (1.5708, -1.5708)
    """
    check_shape(v_prx, "* 3", "v_prx")
    if projected:
        v_prx = v_prx - (v_prx * v_ref).sum(-1, keepdim=True) * v_ref
        v_dis = v_dis - (v_dis * v_ref).sum(-1, keepdim=True) * v_ref
    a, b = _unit(v_prx), _unit(v_dis)
    mag = torch.arccos((a * b).sum(-1).clamp(-1.0, 1.0))
    d = (torch.linalg.cross(a, b, dim=-1) * v_ref).sum(-1)
    sgn = torch.where(torch.isnan(d), d, torch.sign(d))  # torch.sign(NaN) is 0: keep NaN (not measurable)
    return sgn * mag


def hand_frame(v_x: torch.Tensor, v_plane: torch.Tensor, handedness_sign: float = 1.0) -> torch.Tensor:
    """CS_hand: x = unit(V_x), z = ± unit(V_plane × V_x), y = z × x.

    Args:
        v_x: (..., 3) segment vector of the x segment (MC3).
        v_plane: (..., 3) segment vector of the plane segment (MC4).
        handedness_sign: +1 right hand, −1 left (keeps z dorsal).

    Returns:
        (..., 3, 3) with rows x, y, z.
    """
    x = _unit(v_x)
    z = handedness_sign * _unit(torch.linalg.cross(v_plane, v_x, dim=-1))
    y = torch.linalg.cross(z, x, dim=-1)
    return torch.stack([x, y, z], -2)


def segment_vector_angles(
    seg_vectors: torch.Tensor, joint_prox: torch.Tensor, joint_dist: torch.Tensor, hand_x: int, hand_plane: int,
    handedness_sign: float = 1.0, variant: str = "paper",
) -> torch.Tensor:
    """Joint angles from segment vectors, the layout given as index tensors (see :func:`vector_method_angles`).

    Args:
        seg_vectors: (F, S, 3) segment vectors in the reference frame, NaN where not measured.
        joint_prox, joint_dist: long (J,) segment index of each joint's proximal / distal segment.
        hand_x, hand_plane: segments defining CS_hand (MC3, MC4).
        handedness_sign: +1 right hand, −1 left.
        variant: ``"paper"`` (Eq. 3) or ``"projected"``.

    Returns:
        (F, J, 3) degrees; ``self_rot`` is NaN.
    """
    if variant not in VECTOR_VARIANTS:
        raise ValueError(f"vector-method variant must be one of {VECTOR_VARIANTS}, got {variant!r}")
    hf = hand_frame(seg_vectors[:, hand_x], seg_vectors[:, hand_plane], handedness_sign)  # (F, 3, 3)
    vp, vd = seg_vectors[:, joint_prox], seg_vectors[:, joint_dist]  # (F, J, 3)
    proj = variant == "projected"
    flex = signed_vector_angle(vp, vd, hf[:, None, 1].expand_as(vp), proj)
    dev = signed_vector_angle(vp, vd, hf[:, None, 2].expand_as(vp), proj) * handedness_sign
    return torch.rad2deg(torch.stack([flex, dev, torch.full_like(flex, float("nan"))], -1))


def vector_method_angles(seg_vectors: torch.Tensor, idx: LayoutIndices | AngleIndices,
                         variant: str = "paper") -> torch.Tensor:
    """Joint angles from segment vectors (the common core of pos and orient-x).

    Args:
        seg_vectors: (F, S, 3) segment vectors in the reference frame, NaN
            where not measured.
        idx: the layout resolved to marker slots (segment / joint indices).
        variant: ``"paper"`` (Eq. 3) or ``"projected"``.

    Returns:
        (F, J, 3) degrees; ``self_rot`` is NaN.
    """
    check_shape(seg_vectors, "F S 3", "seg_vectors")
    ai = AngleIndices.of(idx, seg_vectors.device)
    return segment_vector_angles(seg_vectors, ai.joint_prox, ai.joint_dist, ai.hand_x, ai.hand_plane,
                                 ai.handedness_sign, variant)


def pos_angles(positions: torch.Tensor, idx: LayoutIndices | AngleIndices, variant: str = "paper") -> torch.Tensor:
    """pos-based angles (SPEC §4.6): segment vectors ``P̄_dis − P̄_prx`` of the mean marker positions.

    Args:
        positions: (F, M, 3) mean marker positions P̄ in the reference frame
            (mm, :func:`mean_marker_positions`), NaN where no registered camera sees the marker.
        idx: layout indices.
        variant: ``"paper"`` or ``"projected"``.

    Returns:
        (F, J, 3) degrees.
    """
    check_shape(positions, "F M 3", "positions")
    ai = AngleIndices.of(idx, positions.device)
    return vector_method_angles(positions[:, ai.seg_dist] - positions[:, ai.seg_prox], ai, variant)


def orient_x_angles(x_axes: torch.Tensor, idx: LayoutIndices | AngleIndices, variant: str = "paper") -> torch.Tensor:
    """orient-x-based angles (SPEC §4.6): the segments' proximal-marker x-axes as segment vectors.

    Args:
        x_axes: (F, S, 3) camera-averaged x-axes OX̄ of each segment's proximal marker in the reference
            frame (unit, :func:`mean_x_axes`), NaN where not measured.
        idx: layout indices.
        variant: ``"paper"`` or ``"projected"``.

    Returns:
        (F, J, 3) degrees.
    """
    check_shape(x_axes, "F S 3", "x_axes")
    return vector_method_angles(x_axes, idx, variant)


def relative_rotations(R_prx: torch.Tensor, R_dis: torch.Tensor) -> torch.Tensor:
    """``J = R_prxᵀ R_dis`` for batches of rotations (elementwise under ``torch.compile``, so that it fuses).

    Args:
        R_prx, R_dis: (..., 3, 3) marker→camera rotations of a joint's proximal and distal segments.

    Returns:
        (..., 3, 3).
    """
    if torch.compiler.is_compiling():  # fused into one loop by inductor
        return (R_prx[..., :, :, None] * R_dis[..., :, None, :]).sum(-3)
    return R_prx.transpose(-1, -2) @ R_dis  # eager: one batched matmul, no (…, 3, 3, 3) temporary


def combine_orient_mat(
    J: torch.Tensor, ok: torch.Tensor, handedness_sign: float = 1.0, variant: str = "mean",
    weight: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Combine per-camera relative rotations into orient-mat angles (SPEC §4.6).

    Args:
        J: (F, C, J, 3, 3) per-camera ``R_prxᵀ R_dis``.
        ok: bool (F, C, J) cameras that see both markers (decided).
        handedness_sign: +1 right hand, −1 left (flips rad_uln and self_rot).
        variant: ``"mean"``, ``"median"``, ``"rotavg"`` or ``"weighted"`` (see :func:`orient_mat_angles`).
        weight: (F, C, J) ≥ 0 per-camera weights (inverse variances) for ``"weighted"`` (required there,
            ignored otherwise); a joint whose cameras all weigh 0 falls back to the equal-weight mean.

    Returns:
        angles: (F, J, 3) degrees, NaN where no camera sees both markers;
        n_cameras: int (F, J).

    Examples:
        Two cameras see a joint flexed by 0.2 and 0.4 rad about its y axis; the paper's mean:

        >>> import math, torch
        >>> def Ry(b):
        ...     c, s = math.cos(b), math.sin(b)
        ...     return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=torch.float64)
        >>> J = torch.stack([Ry(0.2), Ry(0.4)])[None, :, None]  # (F=1, C=2, J=1, 3, 3)
        >>> ang, n = combine_orient_mat(J, torch.ones(1, 2, 1, dtype=torch.bool))
        >>> [round(a, 4) + 0.0 for a in ang[0, 0].tolist()], n.tolist()
        ([17.1887, 0.0, 0.0], [[2]])
    """
    s = check_shape(J, "F C J 3 3", "J")
    check_shape(ok, "F C J", "ok", s)
    if variant not in ORIENT_MAT_VARIANTS:
        raise ValueError(f"orient-mat variant must be one of {ORIENT_MAT_VARIANTS}, got {variant!r}")
    dev = J.device
    n = ok.sum(1)
    flip = torch.tensor([1.0, handedness_sign, handedness_sign], dtype=J.dtype, device=dev)
    nan = torch.tensor(float("nan"), dtype=J.dtype, device=dev)
    if variant == "rotavg":
        Jm = torch.where(ok[..., None, None], J, torch.zeros_like(J)).sum(1) / n[..., None, None]
        ang = yzx_angles(project_to_so3(Jm))
    elif variant == "weighted":
        if weight is None:
            raise ValueError("orient-mat variant 'weighted' needs per-camera weights")
        check_shape(weight, "F C J", "weight", s)
        a = yzx_angles(J)  # (F, C, J, 3)
        w = torch.where(ok & torch.isfinite(weight) & (weight > 0), weight.to(J.dtype), torch.zeros((), dtype=J.dtype,
                                                                                                      device=dev))
        w = torch.where((w.sum(1, keepdim=True) > 0), w, ok.to(J.dtype))  # no usable weight: equal weights
        ang = torch.where(w[..., None] > 0, a * w[..., None], torch.zeros_like(a)).sum(1) / w.sum(1)[..., None]
        ang = torch.where((n > 0)[..., None], ang, nan)
    else:
        a = torch.where(ok[..., None], yzx_angles(J), nan)  # (F, C, J, 3)
        # nanquantile(0.5) averages the two middle values for an even camera count (nanmedian takes the lower)
        ang = a.nanmean(1) if variant == "mean" else a.nanquantile(0.5, dim=1)
        ang = torch.where((n > 0)[..., None], ang, nan)
    return torch.rad2deg(ang) * flip, n


def view_precision(R: torch.Tensor, t: torch.Tensor, min_tilt_deg: float = 8.0) -> torch.Tensor:
    """Relative precision (inverse variance) of a single-view planar rotation: ``sin²(tilt) / |t|²``.

    A square seen at tilt θ (angle between its normal and the line of sight) changes its image to first order
    in ``sin θ`` when it tilts further, so the out-of-plane rotation error of IPPE grows as ``1 / sin θ`` towards
    head-on (where the two solutions merge), and as the distance over the apparent size. Only ratios between
    cameras matter (the focal lengths of one rig differ by a few per cent; they are left out). The tilt is
    clipped below at ``min_tilt_deg``: nearer head-on the error stops growing as ``1 / sin θ`` (perspective still
    constrains the rotation; with the better of the two IPPE solutions, 0.3 px noise, a 32 px square: 7.7° RMS
    at 5°, 6.1° at 10°, 2.1° at 30° — ``tests/test_orient_weighted.py`` checks the model against OpenCV).

    Args:
        R: (..., 3, 3) marker → camera rotations; t: (..., 3) marker centres in the camera frame (any length unit).
        min_tilt_deg: the smallest tilt the weight distinguishes.

    Returns:
        (...) ≥ 0, NaN where R or t is not finite.
    """
    check_shape(R, "* 3 3", "R")
    check_shape(t, "* 3", "t")
    z = R[..., :, 2]
    d2 = (t * t).sum(-1)
    cos = (-(z * t).sum(-1) / d2.sqrt()).clamp(-1.0, 1.0)
    s_min = torch.sin(torch.deg2rad(torch.tensor(float(min_tilt_deg), dtype=R.dtype, device=R.device)))
    sin2 = (1.0 - cos * cos).clamp(min=s_min * s_min)
    return sin2 / d2


def orient_mat_angles(
    R_seg: torch.Tensor, valid: torch.Tensor, idx: LayoutIndices | AngleIndices, variant: str = "mean",
    J_ref: torch.Tensor | None = None, t_seg: torch.Tensor | None = None, min_tilt_deg: float = WEIGHTED_MIN_TILT_DEG,
) -> tuple[torch.Tensor, torch.Tensor]:
    """orient-mat-based angles (SPEC §4.6), per camera then combined.

    Args:
        R_seg: (F, C, S, 3, 3) selected marker→camera rotations of each segment's proximal marker.
        valid: bool (F, C, S) visible and decided.
        idx: layout indices.
        variant: ``"mean"`` (the paper: mean of the per-camera angles),
            ``"median"`` (per-DOF median over cameras), ``"rotavg"``
            (mean of J over cameras projected to SO(3), then decomposed) or ``"weighted"`` (not the paper:
            mean of the per-camera angles weighted by the inverse variance of each camera's ``J``,
            ``1 / (1/p_prx + 1/p_dis)`` with ``p`` the markers' :func:`view_precision` — a head-on camera's
            poorly determined rotation weighs little where a tilted view exists).
        J_ref: optional (J, 3, 3) reference rotations: each camera's ``J = R_prxᵀ R_dis`` becomes
            ``J_refᵀ J`` before it is decomposed (the rotation relative to a resting rotation,
            :func:`tensorhand.rest.rest_relative_rotations`); None = absolute.
        t_seg: (F, C, S, 3) the same markers' centres in the camera frame; needed by ``"weighted"`` only.
        min_tilt_deg: ``"weighted"`` only: a joint is reported (the others NaN) only where at least one of its
            cameras sees both markers at least this far from head-on (0 = always); a joint seen only head-on has
            a rotation that its one view does not determine (errors of 10–15° at 15° tilt on rendered video).

    Returns:
        angles: (F, J, 3) degrees, NaN where no camera sees both markers.
        n_cameras: int (F, J) cameras that contributed.
    """
    s = check_shape(R_seg, "F C S 3 3", "R_seg")
    check_shape(valid, "F C S", "valid", s)
    if variant not in ORIENT_MAT_VARIANTS:
        raise ValueError(f"orient-mat variant must be one of {ORIENT_MAT_VARIANTS}, got {variant!r}")
    ai = AngleIndices.of(idx, R_seg.device)
    J = relative_rotations(R_seg[:, :, ai.joint_prox], R_seg[:, :, ai.joint_dist])  # (F, C, J, 3, 3)
    if J_ref is not None:
        check_shape(J_ref, "J 3 3", "J_ref", {"J": J.shape[2]})
        J = relative_rotations(J_ref, J)
    ok = valid[:, :, ai.joint_prox] & valid[:, :, ai.joint_dist]  # (F, C, J)
    weight = None
    if variant == "weighted":
        if t_seg is None:
            raise ValueError("orient-mat variant 'weighted' needs the markers' centres t_seg")
        check_shape(t_seg, "F C S 3", "t_seg", s)
        p = view_precision(R_seg, t_seg.to(R_seg.dtype))  # (F, C, S)
        pp, pd = p[:, :, ai.joint_prox], p[:, :, ai.joint_dist]
        weight = pp * pd / (pp + pd)  # 1 / (1/p_prx + 1/p_dis): the variances of the two markers add
        if min_tilt_deg > 0:
            z = R_seg[..., :, 2]
            tt = t_seg.to(R_seg.dtype)
            cos = -(z * tt).sum(-1) / torch.linalg.norm(tt, dim=-1)  # (F, C, S) cos of each marker's tilt
            c_max = torch.maximum(cos[:, :, ai.joint_prox], cos[:, :, ai.joint_dist])  # the less tilted marker
            tilted = c_max <= math.cos(math.radians(float(min_tilt_deg)))
            seen = (ok & tilted).any(1)  # (F, J)
            ok = ok & seen[:, None]
    return combine_orient_mat(J, ok, ai.handedness_sign, variant, weight)


def zero_reference(angles: torch.Tensor, mode: str | tuple[int, int] = "first") -> tuple[torch.Tensor, torch.Tensor]:
    """Angles relative to the resting pose.

    Args:
        angles: (F, ...) absolute angles (deg), NaN where not measured.
        mode: ``"first"`` — subtract each series' value at its first
            measured frame (the default resting pose); ``"absolute"`` — leave
            as is; ``(f0, f1)`` — subtract the mean over frames f0..f1
            (inclusive).

    Returns:
        (relative angles, reference frame per series (first measured frame;
        −1 if never measured, or for window/absolute modes the window start
        / −1)).
    """
    F = angles.shape[0]
    if mode == "absolute":
        return angles, torch.full(angles.shape[1:], -1, dtype=torch.long, device=angles.device)
    if isinstance(mode, (tuple, list)):
        f0, f1 = int(mode[0]), int(mode[1])
        if not 0 <= f0 <= f1 < F:
            raise ValueError(f"zero window {mode} outside the session's frames 0..{F - 1}")
        ref = angles[f0 : f1 + 1].nanmean(0)
        return angles - ref, torch.full(angles.shape[1:], f0, dtype=torch.long, device=angles.device)
    if mode != "first":
        raise ValueError(f"zero mode must be 'first', 'absolute' or (f0, f1), got {mode!r}")
    finite = torch.isfinite(angles)
    has = finite.any(0)
    first = torch.where(has, finite.to(torch.int8).argmax(0), torch.full_like(has, -1, dtype=torch.long))
    ref = torch.take_along_dim(angles, first.clamp(min=0)[None], dim=0)[0]
    return angles - ref, first
