"""Ground-truth joint angles from TRUE marker poses (SPEC §4.6 definitions).

Used by the simulator and renderer (:mod:`tensorhand.synth`, which write them into the
truth files) and by :mod:`tensorhand.compare` (which completes older truth files from their
marker rotations), so it sits with the maths, below both.

Written independently of :mod:`tensorhand.angles` (the engine): the engine
is checked against these numbers, so nothing here imports it.

All angles are ABSOLUTE (not relative to the resting pose), in degrees, in
the reported sign convention (flexion positive, radial deviation positive,
both hands), except :func:`rest_rotation_angles` (relative to a resting frame,
as a rotation).

One exception to the independence: the **midpoint** segment frame's truth
(:func:`midpoint_segment_rotations`, key ``angles_orient_mat_midpoint``) takes
the half rotation from :func:`tensorhand.segment_frame.midpoint_correction` —
the engine's own definition of that frame, applied to the true marker poses —
so that the truth and the fused method cannot disagree about what "midpoint"
means; the tests pin it against SciPy's rotation vectors.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ._checks import check_shape
from .layout import DOFS, HandLayout

__all__ = ["orient_mat_angles", "vector_angles", "hand_frame", "truth_angle_arrays", "truth_angles_table",
           "session_marker_offsets", "midpoint_segment_rotations", "rest_rotation_angles", "TRUTH_VARIANTS"]

#: (method, variant) pairs of the truth table, with the array key holding them.
TRUTH_VARIANTS = (
    ("orient_mat", "mean", "angles_orient_mat"),
    ("pos", "paper", "angles_pos_paper"),
    ("pos", "projected", "angles_pos_projected"),
    ("orient_x", "paper", "angles_orient_x_paper"),
    ("orient_x", "projected", "angles_orient_x_projected"),
    ("kinematic", "true", "joint_angles_kinematic"),
)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.sqrt(_dot(v, v))[..., None]


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def orient_mat_angles(R_prx: np.ndarray, R_dis: np.ndarray, handedness_sign: float = 1.0) -> np.ndarray:
    """Joint angles from two marker rotations (SPEC §4.6 orient-mat).

    ``J = R_prxᵀ R_dis = R_y(β) R_z(γ) R_x(α)``; β = atan2(−J₂₀, J₀₀),
    γ = asin(J₁₀), α = atan2(−J₁₂, J₁₁). Left hand (sign −1): γ, α negated.

    Args:
        R_prx, R_dis: (…, 3, 3) marker → common-frame rotations.

    Returns:
        (…, 3) (flex_ext, rad_uln, self_rot) in degrees.
    """
    J = np.einsum("...ji,...jk->...ik", R_prx, R_dis)
    beta = np.arctan2(-J[..., 2, 0], J[..., 0, 0])
    gamma = np.arcsin(np.clip(J[..., 1, 0], -1.0, 1.0))
    alpha = np.arctan2(-J[..., 1, 2], J[..., 1, 1])
    out = np.rad2deg(np.stack([beta, gamma, alpha], axis=-1))
    out[..., 1:] *= handedness_sign
    return out


def hand_frame(v_x: np.ndarray, v_plane: np.ndarray, handedness_sign: float = 1.0) -> np.ndarray:
    """CS_hand axes from the MC3 (``v_x``) and MC4 (``v_plane``) vectors, (…, 3) each.

    x = unit(V_MC3), z = hs · unit(V_MC4 × V_MC3), y = z × x.

    Returns:
        (…, 3, 3) with columns x, y, z.
    """
    x = _unit(v_x)
    z = handedness_sign * _unit(_cross(v_plane, v_x))
    y = _cross(z, x)
    return np.stack([x, y, z], axis=-1)


def _signed_angle(a: np.ndarray, b: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Eq. 3: sign((a × b)·ref) · angle(a, b), degrees; angle via atan2(|a×b|, a·b) (= arccos of the unit dot)."""
    cr = _cross(a, b)
    ang = np.arctan2(np.sqrt(_dot(cr, cr)), _dot(a, b))
    return np.rad2deg(np.sign(_dot(cr, ref)) * ang)


def vector_angles(V: np.ndarray, joint_prox: np.ndarray, joint_dist: np.ndarray, hand_x: int, hand_plane: int,
                  handedness_sign: float = 1.0, projected: bool = False) -> np.ndarray:
    """Vector-method joint angles (SPEC §4.6 pos / orient-x, Eq. 3).

    Args:
        V: (F, S, 3) one vector per segment (pos: distal − proximal marker
            position; orient-x: x-axis of the proximal marker), common frame.
        joint_prox, joint_dist: (J,) segment indices of each joint.
        hand_x, hand_plane: segment indices of MC3 and MC4 (CS_hand).
        projected: project both vectors onto the plane normal to V_ref first.

    Returns:
        (F, J, 2) (flex_ext, rad_uln) degrees; rad_uln negated on a left hand.
    """
    H = hand_frame(V[:, hand_x], V[:, hand_plane], handedness_sign)  # (F, 3, 3)
    a, b = V[:, joint_prox], V[:, joint_dist]  # (F, J, 3)
    out = []
    for k in (1, 2):  # y for flex_ext, z for rad_uln
        ref = H[:, None, :, k]
        if projected:
            aa = a - _dot(a, ref)[..., None] * ref
            bb = b - _dot(b, ref)[..., None] * ref
        else:
            aa, bb = a, b
        out.append(_signed_angle(aa, bb, ref))
    res = np.stack(out, axis=-1)
    res[..., 1] *= handedness_sign
    return res


def session_marker_offsets(R_marker: np.ndarray, seg_prox: np.ndarray, seg_dist: np.ndarray) -> np.ndarray:
    """Each segment's true distal-marker pose in its proximal marker's frame, one per session.

    ``R_off = R_prxᵀ R_dis`` per frame, then its chordal mean over the frames where it is finite, projected
    to SO(3) (SVD, :func:`tensorhand.geometry.rotations.project_to_so3`). The simulator mounts both markers
    rigidly on one bone, so the per-frame offsets agree to round-off (3.6e-6° spread on a rendered
    session) and the mean equals each of them; the mean is taken because the fused fit estimates one offset
    per session (:func:`tensorhand.fused.marker_offsets`), so it is the like-for-like truth should a
    simulation ever move the markers on the skin.

    Args:
        R_marker: (F, M, 3, 3) true marker → common frame rotations.
        seg_prox, seg_dist: int (S,) each segment's proximal / distal marker slot.

    Returns:
        (S, 3, 3) float64; NaN for a segment with no finite frame.

    Convention: ``R_off`` maps the distal marker's frame into the proximal marker's (SPEC §2).
    """
    import torch

    from .geometry.rotations import project_to_so3

    check_shape(R_marker, "F M 3 3", "R_marker")
    R = np.asarray(R_marker, np.float64)
    sp, sd = np.asarray(seg_prox, np.int64), np.asarray(seg_dist, np.int64)
    off = np.einsum("fsba,fsbc->fsac", R[:, sp], R[:, sd])  # (F, S, 3, 3)
    fin = np.isfinite(off).all((-1, -2))
    n = fin.sum(0)
    mean = np.where(fin[..., None, None], off, 0.0).sum(0) / np.maximum(n, 1)[:, None, None]
    out = project_to_so3(torch.from_numpy(mean)).numpy()
    out[n == 0] = np.nan
    return out


def midpoint_segment_rotations(R_marker: np.ndarray, seg_prox: np.ndarray, seg_dist: np.ndarray,
                               R_nominal: np.ndarray | None = None) -> np.ndarray:
    """The true segment rotations in **midpoint** frames (:mod:`tensorhand.segment_frame`), (F, S, 3, 3).

    ``R_mid = R_prx · D`` with ``D = exp(½ log(R_off R_nomᵀ))`` from the session's true offset
    (:func:`session_marker_offsets`: the mean over the session, as the estimator's one offset per session)
    and :func:`tensorhand.segment_frame.midpoint_correction` (the engine's definition of the half rotation).

    Args:
        R_marker: (F, M, 3, 3) true marker → common frame rotations.
        seg_prox, seg_dist: int (S,) each segment's proximal / distal marker slot.
        R_nominal: optional (S, 3, 3) or (3, 3) nominal offset; default identity, as the engine uses it
            (the bundled layouts glue a segment's two markers parallel, SPEC §5).

    Returns:
        (F, S, 3, 3) float64 segment → common frame; a segment without a finite offset keeps its proximal
        marker's frame (``D = I``, as the engine).

    Convention: rotations map segment (marker) → common frame; with zero mounting rotations (``R_off =
    R_nom``) ``R_mid`` is the proximal marker's rotation.
    """
    import torch

    from .segment_frame import midpoint_correction

    R = np.asarray(R_marker, np.float64)
    sp = np.asarray(seg_prox, np.int64)
    off = session_marker_offsets(R, sp, seg_dist)
    Rn = None if R_nominal is None else torch.as_tensor(np.asarray(R_nominal, np.float64))
    D = midpoint_correction(torch.from_numpy(off), Rn).numpy()
    return np.einsum("fsab,sbc->fsac", R[:, sp], D)


def rest_rotation_angles(R_seg: np.ndarray, joint_prox: np.ndarray, joint_dist: np.ndarray, rest_frame: int,
                         handedness_sign: float = 1.0) -> np.ndarray:
    """YZX angles of each joint rotation relative to its value at ``rest_frame``: ``yzx(J_restᵀ J)``, (F, J, 3).

    The truth side of the engine's ``zero="rest"`` for fused (and orient-mat zeroed on the fused rest),
    :func:`tensorhand.rest.rest_relative_rotations`, with one resting frame instead of the engine's window.
    ``J = R_seg[prox]ᵀ R_seg[dist]``; decomposed by :func:`orient_mat_angles`. Zero at ``rest_frame``.

    Args:
        R_seg: (F, S, 3, 3) segment → common frame rotations (proximal markers' or midpoint frames).
        joint_prox, joint_dist: int (J,) each joint's proximal / distal segment.
        rest_frame: the resting frame (0 ≤ rest_frame < F).

    Returns:
        (F, J, 3) degrees (flex_ext, rad_uln, self_rot); left hand (sign −1): rad_uln, self_rot negated.
    """
    s = check_shape(R_seg, "F S 3 3", "R_seg")
    if not 0 <= int(rest_frame) < s["F"]:
        raise ValueError(f"rest_frame {rest_frame} outside the truth's frames 0–{s['F'] - 1}")
    R = np.asarray(R_seg, np.float64)
    jp, jd = np.asarray(joint_prox, np.int64), np.asarray(joint_dist, np.int64)
    J = np.einsum("fjba,fjbc->fjac", R[:, jp], R[:, jd])  # (F, J, 3, 3)
    return orient_mat_angles(np.broadcast_to(J[int(rest_frame)][None], J.shape), J, handedness_sign)


def truth_angle_arrays(R_marker: np.ndarray, p_marker: np.ndarray, layout: HandLayout,
                       marker_ids: np.ndarray) -> dict[str, np.ndarray]:
    """All truth angle arrays from true marker poses.

    Args:
        R_marker: (F, M, 3, 3) marker → RCS; p_marker: (F, M, 3) centres (mm).
        marker_ids: (M,) IDs of the marker axis.

    Returns:
        ``angles_orient_mat`` (F, J, 3) (proximal markers' frames, SPEC §2),
        ``angles_orient_mat_midpoint`` (F, J, 3) (midpoint segment frames,
        :func:`midpoint_segment_rotations`), ``angles_pos_paper`` / ``_projected``
        (F, J, 2), ``angles_orient_x_paper`` / ``_projected`` (F, J, 2), degrees.
    """
    li = layout.indices(marker_ids)
    hs = layout.handedness_sign
    Rp = R_marker[:, li.seg_prox]  # (F, S, 3, 3)
    Rm = midpoint_segment_rotations(R_marker, li.seg_prox, li.seg_dist)
    out = {"angles_orient_mat": orient_mat_angles(Rp[:, li.joint_prox], Rp[:, li.joint_dist], hs),
           "angles_orient_mat_midpoint": orient_mat_angles(Rm[:, li.joint_prox], Rm[:, li.joint_dist], hs)}
    V_pos = p_marker[:, li.seg_dist] - p_marker[:, li.seg_prox]
    V_ox = Rp[..., :, 0]
    for key, V in (("pos", V_pos), ("orient_x", V_ox)):
        for var in ("paper", "projected"):
            out[f"angles_{key}_{var}"] = vector_angles(V, li.joint_prox, li.joint_dist, li.hand_x, li.hand_plane,
                                                       hs, projected=(var == "projected"))
    return out


def truth_angles_table(truth: dict[str, np.ndarray], layout: HandLayout) -> pd.DataFrame:
    """Long table of the truth angles: frame, joint, dof, method, variant, angle_deg.

    Rows: orient_mat (variant ``mean``, proximal markers' frames; the midpoint
    truth ``angles_orient_mat_midpoint`` stays in ``truth.npz`` only) for the
    joint's layout DOFs plus ``self_rot``; pos and orient_x (``paper``, ``projected``) for the layout
    DOFs; ``kinematic`` (variant ``true``, the commanded chain angles) for all
    three DOFs.
    """
    F = truth["angles_orient_mat"].shape[0]
    frames = np.arange(F, dtype=np.int64)
    blocks = []
    for method, variant, key in TRUTH_VARIANTS:
        arr = truth[key]
        for j, joint in enumerate(layout.joints):
            if method == "kinematic":
                dofs = DOFS
            elif method == "orient_mat":
                dofs = tuple(joint.dofs) + (("self_rot",) if "self_rot" not in joint.dofs else ())
            else:
                dofs = tuple(d for d in joint.dofs if d != "self_rot")
            for d in dofs:
                blocks.append((joint.name, d, method, variant, arr[:, j, DOFS.index(d)]))
    n = len(blocks)
    return pd.DataFrame({
        "frame": np.tile(frames, n),
        "joint": np.repeat([b[0] for b in blocks], F),
        "dof": np.repeat([b[1] for b in blocks], F),
        "method": np.repeat([b[2] for b in blocks], F),
        "variant": np.repeat([b[3] for b in blocks], F),
        "angle_deg": np.concatenate([b[4] for b in blocks]).astype(np.float64),
    })
