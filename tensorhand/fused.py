"""Multi-view fused segment poses: one rigid pose per (frame, segment) from all corners (issue 9, item 3).

orient-mat (SPEC §4.6) uses one marker's IPPE rotation per camera and averages the cameras' angles with equal
weight. A small marker seen head-on has a poorly determined rotation (its two IPPE solutions nearly coincide and
both are noisy), while the rig (SPEC §4.4) says exactly how the cameras relate. Here every segment — a proximal
and a distal marker glued on one bone — gets one rigid pose in the reference frame (RCS) per frame, fitted to
the 8 corners of both markers in every registered camera that sees them:

* :func:`marker_offsets` — the distal marker's pose in the segment frame, estimated from the session itself
  (fixed per session: the markers are glued);
* :func:`segment_points` — the segment's 8 corners in the segment frame, per camera (the camera's size model);
* :func:`fuse_segment_poses` — batched robust Gauss–Newton (Levenberg–Marquardt with small damping, Huber
  IRLS) over all (frame, segment) problems at once;
* :func:`initial_segment_poses` — the starting point: the selected IPPE solution of the best camera, mapped
  into the RCS with the rig;
* :func:`fused_joint_angles` — joint angles from the fused segment rotations, by orient-mat's YZX
  decomposition and handedness handling (:func:`tensorhand.angles.combine_orient_mat`).

Convention: the segment frame is the proximal marker's frame (SPEC §2), so the fused joint rotation
``J = R_seg_prxᵀ R_seg_dis`` is the quantity orient-mat measures per camera. The engine then reports fused
joint angles between the midpoints of each segment's two markers by default (a constant right-multiplication
applied after the fit, :mod:`tensorhand.segment_frame`; ``EngineOptions.segment_frame``). Poses map segment → RCS:
``P_ref = R P_seg + t`` (mm). The rig maps camera j → RCS as ``P_ref = R_j p_j − T_j`` (SPEC §4.4, Eq. 2).
Translations from IPPE (solved at the nominal size s₀) are scaled by the camera's size factor s_j/s₀, as the
engine does (SPEC §4.3): camera j sees a marker of side s₀·s_j/s₀ at the scaled translation, so its corner
model uses that side; the marker-to-marker offset is in those (physical) mm. Residuals are reprojection errors
in pixels of the undistorted image (normalised error × focal length).

Why one module: the fit's inputs (offsets, segment points, starting poses), the fit itself and its outputs
(:class:`FusedPoses`, joint angles) are one method, read together and tested together; much of the length is
the normal equations written out from the Jacobian's structure (:func:`_evaluate`). The session-level
orchestration (chunks, selection, angles) is :mod:`tensorhand.fused_stage`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from ._checks import check_shape
from ._compile import CompiledOrEager
from .angles import combine_orient_mat
from .geometry.rotations import project_to_so3

__all__ = [
    "FusedPoses",
    "marker_offsets",
    "segment_points",
    "initial_segment_poses",
    "fuse_segment_poses",
    "fused_joint_angles",
    "view_tilt",
]


@dataclass
class FusedPoses:
    """Fused segment poses of a block of frames.

    Fields are (P, …) over problems (``frame · S + segment``) from :func:`fuse_segment_poses`; ``reshape(F, S)``
    gives the (F, S, …) form.

    Attributes:
        R: (P, 3, 3) segment → RCS rotations (float64), NaN where not fitted.
        t: (P, 3) segment origins (the proximal marker centre) in the RCS, mm.
        n_cameras: int (P,) registered cameras whose corners entered the fit.
        rms_px: (P,) final RMS reprojection error over the used corner coordinates (px, undistorted image).
        rot_std_deg: (P,) the fit's rotation uncertainty: square root of the largest eigenvalue of the
            rotation block of the Gauss–Newton covariance ``H⁻¹ σ²`` (σ² = Σ e² / (2n − 6), at least
            (0.1 px)²), degrees. Large for a segment seen head-on by one camera; small where several views
            constrain it.
        ok: bool (P,) fitted (≥ 4 corners) and converged: the Gauss–Newton step from the solution is below a
            tenth of the fit's own uncertainty in rotation and in translation (more iterations would not change
            it measurably).
    """

    R: torch.Tensor
    t: torch.Tensor
    n_cameras: torch.Tensor
    rms_px: torch.Tensor
    rot_std_deg: torch.Tensor
    ok: torch.Tensor

    def _fields(self) -> tuple[torch.Tensor, ...]:
        return (self.R, self.t, self.n_cameras, self.rms_px, self.rot_std_deg, self.ok)

    def slice(self, f0: int, f1: int) -> "FusedPoses":
        """The poses of frames f0…f1−1 (leading frame axis)."""
        return FusedPoses(*(x[f0:f1] for x in self._fields()))

    @staticmethod
    def cat(parts: "list[FusedPoses]") -> "FusedPoses":
        """Blocks of frames joined along the leading frame axis."""
        return FusedPoses(*(torch.cat(xs) for xs in zip(*(p._fields() for p in parts))))

    @staticmethod
    def where(mask: torch.Tensor, a: "FusedPoses", b: "FusedPoses") -> "FusedPoses":
        """Per problem (``mask`` shaped like ``ok``), the poses of ``a`` where True, else ``b``."""
        def w(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
            return torch.where(mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim)), x, y)
        return FusedPoses(*(w(x, y) for x, y in zip(a._fields(), b._fields())))

    @staticmethod
    def scatter(part: "FusedPoses", mask: torch.Tensor) -> "FusedPoses":
        """Poses of the problems where ``mask`` (bool (P,)) is True from ``part`` (one per True, in order); the
        others not fitted (NaN, 0 cameras, not ok)."""
        P = mask.shape[0]

        def full(x: torch.Tensor) -> torch.Tensor:
            fill = False if x.dtype == torch.bool else 0 if not x.is_floating_point() else float("nan")
            out = torch.full((P,) + tuple(x.shape[1:]), fill, dtype=x.dtype, device=x.device)
            out[mask] = x
            return out
        return FusedPoses(*(full(x) for x in part._fields()))

    def reshape(self, *lead: int) -> "FusedPoses":
        """The same poses with leading shape ``lead`` (e.g. ``(F, S)``)."""
        n = len(self.ok.shape)
        return FusedPoses(*(x.reshape(tuple(lead) + tuple(x.shape[n:])) for x in
                            (self.R, self.t, self.n_cameras, self.rms_px, self.rot_std_deg, self.ok)))


def view_tilt(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Angle between each marker's normal and the line of sight (0 = seen head-on), radians.

    Args:
        R: (..., 3, 3) marker → camera rotations; t: (..., 3) marker centres in the camera frame.

    Returns:
        (...) radians in [0, π] (NaN in, NaN out).
    """
    z = R[..., :, 2]
    c = -(z * t).sum(-1) / torch.linalg.norm(t, dim=-1)
    return torch.arccos(c.clamp(-1.0, 1.0))


def _chordal_mean(R: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Weighted chordal L2 mean over dim 0: (N, S, 3, 3), w (N, S) ≥ 0 → (S, 3, 3) (NaN where Σw = 0)."""
    Rz = torch.where(w[..., None, None] > 0, R, torch.zeros_like(R))
    ws = w.sum(0)
    A = (Rz * w[..., None, None]).sum(0) / ws[:, None, None]
    return project_to_so3(A)


def marker_offsets(
    R_prx: torch.Tensor, t_prx: torch.Tensor, R_dis: torch.Tensor, t_dis: torch.Tensor, ok: torch.Tensor,
    min_inlier_deg: float = 2.0, inlier_factor: float = 2.5, weight: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The distal marker's pose in the segment (= proximal marker) frame, robustly over samples.

    Each sample is one pair of poses of the two markers in a common frame — one camera seeing both markers of a
    segment in one frame with both solutions decided, or both markers' multi-view poses in the RCS:
    ``R_off = R_pᵀ R_d``, ``t_off = R_pᵀ (t_d − t_p)``. This is fixed per session (the markers are glued), so a
    few thousand frames suffice (the caller may subsample). Rotation: weighted chordal mean projected to SO(3),
    weight ``min(sin² tilt_p, sin² tilt_d)`` (a head-on marker's IPPE rotation is several times noisier than a
    tilted one's), then again over the inliers (within ``max(min_inlier_deg, inlier_factor × median
    deviation)`` of the first mean: drops wrongly selected solutions). Translation: per-axis median of the
    inliers.

    Args:
        R_prx, R_dis: (N, S, 3, 3) rotations of each segment's proximal / distal marker into a common frame.
        t_prx, t_dis: (N, S, 3) their centres in that frame, mm (size-scaled).
        ok: bool (N, S) samples where both are visible and decided (others are ignored; may hold NaN).
        weight: optional (N, S) sample weights instead of the tilt weights (e.g. inverse variances).

    Returns:
        R_off (S, 3, 3), t_off (S, 3) mm (NaN for a segment without samples), n_used int (S,) inliers.
    """
    s = check_shape(R_prx, "N S 3 3", "R_prx")
    check_shape(R_dis, "N S 3 3", "R_dis", s)
    check_shape(t_prx, "N S 3", "t_prx", s)
    check_shape(t_dis, "N S 3", "t_dis", s)
    check_shape(ok, "N S", "ok", s)
    Rp, Rd = R_prx.to(torch.float64), R_dis.to(torch.float64)
    Rrel = Rp.transpose(-1, -2) @ Rd  # (N, S, 3, 3)
    trel = (Rp.transpose(-1, -2) @ (t_dis - t_prx).to(torch.float64)[..., None])[..., 0]
    good = ok & torch.isfinite(Rrel).all(-1).all(-1) & torch.isfinite(trel).all(-1)
    sp, sd = torch.sin(view_tilt(Rp, t_prx.to(torch.float64))), torch.sin(view_tilt(Rd, t_dis.to(torch.float64)))
    w0 = torch.minimum(sp * sp, sd * sd).clamp(min=1e-3) if weight is None else weight.to(torch.float64)
    w = torch.where(good & torch.isfinite(w0), w0, torch.zeros_like(sp))
    R0 = _chordal_mean(Rrel, w)  # (S, 3, 3)
    tr = (Rrel * R0[None]).sum((-1, -2))
    dev = torch.arccos(((tr - 1) / 2).clamp(-1.0, 1.0))  # (N, S) angle to the first mean
    med = torch.where(good, dev, float("nan")).nanmedian(0).values  # (S,)
    thr = torch.clamp(inlier_factor * med, min=torch.deg2rad(torch.tensor(min_inlier_deg, dtype=med.dtype)))
    inl = good & (dev <= thr[None])
    R_off = _chordal_mean(Rrel, torch.where(inl, w, torch.zeros_like(w)))
    t_off = torch.where(inl[..., None], trel, float("nan")).nanmedian(0).values  # (S, 3)
    return R_off, t_off, inl.sum(0)


def segment_points(R_off: torch.Tensor, t_off: torch.Tensor, marker_size_mm: float,
                   size_factor: torch.Tensor) -> torch.Tensor:
    """The segment's 8 marker corners in the segment frame, per camera.

    Args:
        R_off, t_off: (S, 3, 3), (S, 3) distal marker in the segment frame (:func:`marker_offsets`).
        marker_size_mm: nominal side s₀.
        size_factor: (C,) each camera's s_j / s₀ (its corner model uses side s₀·s_j/s₀).

    Returns:
        (C, S, 8, 3) mm: the proximal marker's corners 0–3 then the distal marker's, SPEC §2 order.
    """
    S = check_shape(R_off, "S 3 3", "R_off")["S"]
    h = 0.5 * marker_size_mm
    dt, dev = R_off.dtype, R_off.device
    obj = torch.tensor([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]], dtype=dt, device=dev)
    obj = obj[None] * size_factor.to(dt)[:, None, None]  # (C, 4, 3)
    prx = obj[:, None].expand(-1, S, -1, -1)
    dis = torch.einsum("sab,ckb->cska", R_off, obj) + t_off[None, :, None, :]
    return torch.cat([prx, dis], 2)


def initial_segment_poses(
    R_sel: torch.Tensor, t_sel: torch.Tensor, ok: torch.Tensor, R_off: torch.Tensor, t_off: torch.Tensor,
    R_cam: torch.Tensor, T_cam: torch.Tensor, max_tilt_deg: float = 60.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Starting poses: the selected IPPE solution of the best camera, mapped into the RCS.

    Per (frame, segment, camera) a candidate comes from the proximal marker, or from the distal marker
    composed with the inverse offset where the proximal one is not decided. The best camera has the highest
    score: the candidate marker's tilt (clipped at ``max_tilt_deg``: beyond it corners foreshorten), +90° where
    the camera sees both markers (the fit's own two-marker constraint then starts close).

    Args:
        R_sel: (F, C, S, 2, 3, 3) selected marker → camera rotations of (proximal, distal) markers;
        t_sel: (F, C, S, 2, 3) their size-scaled centres (mm);
        ok: bool (F, C, S, 2) visible, decided and the camera registered;
        R_off, t_off: (S, 3, 3), (S, 3) distal marker in the segment frame;
        R_cam, T_cam: (C, 3, 3), (C, 3) camera → RCS (``P_ref = R_j p_j − T_j``).

    Returns:
        R0 (F, S, 3, 3), t0 (F, S, 3) segment → RCS; NaN where no camera has a candidate.
    """
    s = check_shape(R_sel, "F C S 2 3 3", "R_sel")
    check_shape(t_sel, "F C S 2 3", "t_sel", s)
    check_shape(ok, "F C S 2", "ok", s)
    Rp, Rd = R_sel[:, :, :, 0], R_sel[:, :, :, 1]
    Rs_d = Rd @ R_off.transpose(-1, -2)  # segment → camera from the distal marker
    ts_d = t_sel[:, :, :, 1] - (Rs_d @ t_off[..., None])[..., 0]
    use_p = ok[..., 0]
    Rs = torch.where(use_p[..., None, None], Rp, Rs_d)
    ts = torch.where(use_p[..., None], t_sel[:, :, :, 0], ts_d)
    tilt = torch.where(use_p, view_tilt(Rp, t_sel[:, :, :, 0]), view_tilt(Rd, t_sel[:, :, :, 1]))
    score = torch.rad2deg(tilt).clamp(max=max_tilt_deg) + 90.0 * (ok[..., 0] & ok[..., 1])
    have = ok.any(-1)
    score = torch.where(have & torch.isfinite(score), score, torch.full_like(score, -1.0))
    best = score.argmax(1)  # (F, S) camera index
    Rb = torch.take_along_dim(Rs, best[:, None, :, None, None], 1)[:, 0]  # (F, S, 3, 3)
    tb = torch.take_along_dim(ts, best[:, None, :, None], 1)[:, 0]
    Rc, Tc = R_cam[best], T_cam[best]  # (F, S, 3, 3), (F, S, 3)
    R0 = Rc @ Rb
    t0 = (Rc @ tb[..., None])[..., 0] - Tc
    found = have.any(1)
    return (torch.where(found[..., None, None], R0, float("nan")), torch.where(found[..., None], t0, float("nan")))


# (row, col) of the first 21 of the 27 sums of :func:`_evaluate`: H's upper triangle (H_ωω, H_ωτ, H_ττ); then g
_H_ENTRIES = [(i, j) for i in range(3) for j in range(i, 3)]  # H_ωω upper triangle: 6
_H_ENTRIES += [(i, 3 + j) for i in range(3) for j in range(3)]  # H_ωτ: 9
_H_ENTRIES += [(3 + i, 3 + j) for i in range(3) for j in range(i, 3)]  # H_ττ upper triangle: 6
# for each of H's 36 entries (row-major), the sum it is read from
_H_GATHER = [next(k for k, (r, c) in enumerate(_H_ENTRIES) if (r, c) == (min(i, j), max(i, j)))
             for i in range(6) for j in range(6)]


def _normal_equations(sums: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """H (P, 6, 6) and g (P, 6) from the (P, 27) sums of :func:`_evaluate` (21 of H's entries, then g)."""
    H = sums[:, torch.tensor(_H_GATHER, device=sums.device)].reshape(-1, 6, 6)
    return H, sums[:, 21:27]


def _evaluate(R: torch.Tensor, t: torch.Tensor, Xg: torch.Tensor, obs: torch.Tensor, m: torch.Tensor,
              cam: torch.Tensor, problem: torch.Tensor, n_problems: int, huber_px: float) -> tuple[torch.Tensor, ...]:
    """Robust cost, residual norms and IRLS normal equations, summed per problem.

    Everything is elementwise over the (4, G) corners of G marker observations (corner-major: the sums over
    a marker's corners are contiguous row additions), in components: cheap in eager mode, one fused loop
    under ``torch.compile``. The normal equations are not formed as ``JᵀWJ`` of a
    (G, 8, 6) Jacobian (a batched 8×6 product is slow on the CPU) but from its structure: each residual's
    Jacobian row in (ω, τ) is ``[p × a, a]`` (p the rotated segment point, a the projection's derivative row),
    so with ``M = w (a₁a₁ᵀ + a₂a₂ᵀ)`` per corner, ``H_ττ = Σ M``, ``H_ωτ = Σ [p]× M``,
    ``H_ωω = Σ [p]× M [p]×ᵀ``, and with ``s = w (a₁ r₁ + a₂ r₂)``, ``g_τ = Σ s``, ``g_ω = Σ p × s``. The 21
    independent entries of H and the 6 of g are summed over corners, then per problem by one ``index_add``.

    Args:
        R: (P, 9) row-major rotations; t: (P, 3); Xg: (3, 4, G) each observation's segment-frame corners;
        obs: (2, 4, G) observed undistorted normalised corners; m: (4, G) float mask;
        cam: (14, G) per observation: its camera's R_jᵀ (9, row-major), T_j (3), fx, fy;
        problem: long (G,) the observation's problem; n_problems: P; huber_px: Huber threshold (px).

    Returns:
        cost (P,), e (4, G) px, m (4, G) (also 0 behind the camera), H (P, 6, 6), g (P, 6).
    """
    Rg, tg = R[problem].T, t[problem].T  # (9, G), (3, G)
    r_ = [Rg[i] for i in range(9)]
    X, Y, Z = Xg[0], Xg[1], Xg[2]
    p = [r_[3 * i] * X + r_[3 * i + 1] * Y + r_[3 * i + 2] * Z for i in range(3)]  # rotated points (4, G)
    q = [p[i] + tg[i] + cam[9 + i] for i in range(3)]
    c = cam[:9]
    y = [c[3 * i] * q[0] + c[3 * i + 1] * q[1] + c[3 * i + 2] * q[2] for i in range(3)]  # camera frame
    front = y[2] > 1e-6
    m = m * front
    inv = 1.0 / torch.where(front, y[2], torch.ones_like(y[2]))
    u, v = y[0] * inv, y[1] * inv
    fx, fy = cam[12], cam[13]
    r0 = torch.where(m > 0, (u - obs[0]) * fx, torch.zeros_like(u))
    r1 = torch.where(m > 0, (v - obs[1]) * fy, torch.zeros_like(v))
    e = torch.sqrt(r0 * r0 + r1 * r1)
    big = e > huber_px
    cost_g = (m * torch.where(big, huber_px * (e - 0.5 * huber_px), 0.5 * e * e)).sum(0)
    w = m * torch.where(big, huber_px / e.clamp(min=1e-12), torch.ones_like(e))  # IRLS weights
    # d(u, v)/dY = [[1/z, 0, −u/z], [0, 1/z, −v/z]] (× f); dY = R_jᵀ (ω × p + τ): a₁, a₂ the rows of
    # (d(u, v)/dY) R_jᵀ
    a1 = [fx * inv * (c[j] - u * c[6 + j]) for j in range(3)]
    a2 = [fy * inv * (c[3 + j] - v * c[6 + j]) for j in range(3)]
    wa1, wa2 = [w * x for x in a1], [w * x for x in a2]
    M = {(i, j): wa1[i] * a1[j] + wa2[i] * a2[j] for i in range(3) for j in range(i, 3)}

    def Mf(i: int, j: int) -> torch.Tensor:
        return M[(i, j) if i <= j else (j, i)]

    # N = [p]× M, [p]× = [[0, −p₂, p₁], [p₂, 0, −p₀], [−p₁, p₀, 0]]
    N = [[p[1] * Mf(2, j) - p[2] * Mf(1, j) for j in range(3)],
         [p[2] * Mf(0, j) - p[0] * Mf(2, j) for j in range(3)],
         [p[0] * Mf(1, j) - p[1] * Mf(0, j) for j in range(3)]]

    def Nx(i: int, j: int) -> torch.Tensor:  # (N [p]×ᵀ)_ij = Σ_k N_ik ([p]×)_jk
        if j == 0:
            return p[1] * N[i][2] - p[2] * N[i][1]
        if j == 1:
            return p[2] * N[i][0] - p[0] * N[i][2]
        return p[0] * N[i][1] - p[1] * N[i][0]

    s = [wa1[j] * r0 + wa2[j] * r1 for j in range(3)]
    gw = [p[1] * s[2] - p[2] * s[1], p[2] * s[0] - p[0] * s[2], p[0] * s[1] - p[1] * s[0]]  # p × s
    terms = [Nx(i, j) for i in range(3) for j in range(i, 3)] + [N[i][j] for i in range(3) for j in range(3)]
    terms += [M[(i, j)] for i in range(3) for j in range(i, 3)] + gw + s
    per_obs = torch.stack([x.sum(0) for x in terms] + [cost_g], -1)  # (G, 28)
    dt, dev = R.dtype, R.device
    sums = torch.zeros((n_problems, 28), dtype=dt, device=dev).index_add_(0, problem, per_obs)
    H, g = _normal_equations(sums[:, :27])
    return sums[:, 27], e, m, H, g


def _lm(R: torch.Tensor, t: torch.Tensor, Xg: torch.Tensor, obs: torch.Tensor, m: torch.Tensor, cam: torch.Tensor,
        problem: torch.Tensor, valid: torch.Tensor, n_problems: int, huber_px: float, iters: int,
        damping: float) -> tuple[torch.Tensor, ...]:
    """The Levenberg–Marquardt iterations of :func:`fuse_segment_poses` (a pure function: compiles as a whole).

    Returns R (P, 3, 3), t (P, 3), e (4, G), m (4, G) at the solution, and its normal equations H (P, 6, 6),
    g (P, 6).
    """
    dt, dev = R.dtype, R.device
    cost, e, mm, H, g = _evaluate(R.reshape(-1, 9), t, Xg, obs, m, cam, problem, n_problems, huber_px)
    lam = torch.full_like(cost, damping)
    eye6 = torch.eye(6, dtype=dt, device=dev)
    for _ in range(iters):  # a fixed count for all problems at once (vectorised), not a loop over frames
        dH = torch.diagonal(H, dim1=-2, dim2=-1)
        A = H + torch.diag_embed(lam[:, None] * dH) + 1e-9 * eye6
        d = -torch.linalg.solve(A, g[..., None])[..., 0]  # (P, 6)
        Rn = axis_angle_to_rotation_matrix(d[:, :3]) @ R
        tn = t + d[:, 3:]
        cn, en, mn, Hn, gn = _evaluate(Rn.reshape(-1, 9), tn, Xg, obs, m, cam, problem, n_problems, huber_px)
        acc = (cn <= cost) & valid
        R = torch.where(acc[:, None, None], Rn, R)
        t = torch.where(acc[:, None], tn, t)
        cost = torch.where(acc, cn, cost)
        accg = acc[problem][None]
        e, mm = torch.where(accg, en, e), torch.where(accg, mn, mm)
        H = torch.where(acc[:, None, None], Hn, H)
        g = torch.where(acc[:, None], gn, g)
        lam = torch.where(acc, lam * 0.3, lam * 10.0)
    return R, t, e, mm, H, g


_LM_KERNEL = CompiledOrEager(_lm, "the fused-pose kernel")
#: fits with fewer problems or observations than this run eagerly even with ``compile``
_MIN_COMPILED = 64


def fuse_segment_poses(
    xy: torch.Tensor, problem: torch.Tensor, camera: torch.Tensor, marker: torch.Tensor, X: torch.Tensor,
    R_cam: torch.Tensor, T_cam: torch.Tensor, focal: torch.Tensor, R0: torch.Tensor, t0: torch.Tensor,
    iters: int = 3, huber_px: float = 1.0, damping: float = 1e-3, compile: bool = False,
    segment: torch.Tensor | None = None,
) -> FusedPoses:
    """Robust multi-view rigid pose of every (frame, segment) problem at once.

    Minimises ``Σ ρ(‖π(R_jᵀ (R X + t + T_j)) − x‖ · f_j)`` over (R, t) by Levenberg–Marquardt with IRLS Huber
    weights (``huber_px``) per corner, ``iters`` iterations for all problems together (a step is kept only where
    it lowers the robust cost; elsewhere the damping grows — converged problems just stop changing). The
    increment is ``R ← exp([ω]×) R``, ``t ← t + τ`` (rotation about the segment origin). Pixel residuals weight
    each view by what it actually determines: a head-on marker constrains its rotation weakly, so the other
    cameras' corners dominate it — the per-camera equal weighting of orient-mat disappears; where one camera
    sees the segment, both of its markers (8 corners, ~10–20 mm apart) constrain the pose together.

    The observations are packed: one row per (problem, camera, marker) seen, so that the cost grows with what
    is visible, not with the dense (frame, segment, camera) table.

    Args:
        xy: (G, 4, 2) undistorted normalised corners of G marker observations (SPEC §2 corner order); a row
            with a non-finite corner drops that corner.
        problem: long (G,) the observation's problem, ``frame · S + segment`` (P problems in all), or any
            numbering of the problems when ``segment`` gives each observation's segment.
        camera: long (G,) its camera; marker: long (G,) 0 = the segment's proximal marker, 1 = distal.
        X: (C, S, 8, 3) segment-frame corners per camera (:func:`segment_points`; NaN rows are dropped).
        R_cam, T_cam: (C, 3, 3), (C, 3) camera → RCS (``P_ref = R_j p_j − T_j``).
        focal: (C, 2) fx, fy (px): residuals in pixels.
        R0, t0: (P, 3, 3), (P, 3) starting poses (:func:`initial_segment_poses`), NaN = no start.
        iters: LM iterations (from the IPPE start, 2–3 reach the noise floor: on a rendered session the
            median rotation error is 0.54° after 2, 0.53° after 3 or 4; converged (``ok``) 48 %, 75 %, 87 %);
        huber_px: Huber threshold (px); damping: initial LM damping (relative to diag H);
        compile: run the iterations through ``torch.compile`` (the per-corner arithmetic fuses).
        segment: optional long (G,) each observation's segment (default ``problem % S``).

    Returns:
        :class:`FusedPoses` with (P, …) fields; NaN where fewer than 4 corners are used or no start exists.
    """
    G = check_shape(xy, "G 4 2", "xy")["G"]
    check_shape(problem, "G", "problem", {"G": G})
    s = check_shape(X, "C S 8 3", "X")
    P = check_shape(R0, "P 3 3", "R0")["P"]
    check_shape(t0, "P 3", "t0", {"P": P})
    dt = torch.float64
    dev = xy.device
    C, S = s["C"], s["S"]
    seg = problem % S if segment is None else segment
    start = torch.isfinite(R0).all(-1).all(-1) & torch.isfinite(t0).all(-1)
    Xg = X.to(dt).reshape(C, S, 2, 4, 3)[camera, seg, marker]  # (G, 4, 3)
    xy = xy.to(dt)
    m = torch.isfinite(xy).all(-1) & torch.isfinite(Xg).all(-1) & start[problem, None]
    zero = torch.zeros((), dtype=dt, device=dev)  # corner-major (…, 4, G) layout for _evaluate
    obs = torch.where(m[..., None], xy, zero).permute(2, 1, 0).contiguous()  # (2, 4, G)
    Xg = torch.where(m[..., None], Xg, zero).permute(2, 1, 0).contiguous()  # (3, 4, G)
    m = m.to(dt).T.contiguous()  # (4, G)
    npts = torch.zeros(P, dtype=dt, device=dev).index_add_(0, problem, m.sum(0))
    valid = npts >= 4
    Rc = R_cam.to(dt).transpose(-1, -2).reshape(C, 9)
    cam = torch.cat([Rc, T_cam.to(dt), focal.to(dt)], 1)[camera].T.contiguous()  # (14, G)
    eye3 = torch.eye(3, dtype=dt, device=dev)
    R = torch.where(valid[:, None, None], R0.to(dt), eye3)
    t = torch.where(valid[:, None], t0.to(dt), torch.zeros((), dtype=dt, device=dev))
    # small fits (the two-hypothesis refit of a few lost segments) stay eager: they are cheap, and sizes 0 and 1
    # would make torch.compile specialise and compile the kernel again (~1 min each, seen at 60,000 frames)
    kernel = _LM_KERNEL if compile and P >= _MIN_COMPILED and G >= _MIN_COMPILED else _lm
    R, t, e, mm, H, g = kernel(R, t, Xg, obs, m, cam, problem, valid, P, huber_px, iters, damping)
    used = mm.sum(0)  # corners per observation
    n_used = torch.zeros(P, dtype=dt, device=dev).index_add_(0, problem, used)
    sq = torch.zeros(P, dtype=dt, device=dev).index_add_(0, problem, (mm * e * e).sum(0))
    # σ² from the residuals with 2n − 6 degrees of freedom (at least (0.1 px)²): the rotation's covariance
    sig2 = (sq / (2.0 * n_used - 6.0).clamp(min=1.0)).clamp(min=0.01)
    rms = torch.sqrt(sq / (2.0 * n_used.clamp(min=1)))
    Hinv = torch.linalg.inv(H + 1e-9 * torch.eye(6, dtype=dt, device=dev))
    nxt = -(Hinv @ g[..., None])[..., 0]  # the Gauss–Newton step from the solution: what is left to converge
    cov = Hinv * sig2[:, None, None]
    std_w = torch.sqrt(_largest_eigenvalue_sym3(cov[:, :3, :3]).clamp(min=0))  # rad
    std_t = torch.sqrt(_largest_eigenvalue_sym3(cov[:, 3:, 3:]).clamp(min=0))  # mm
    rot_std = torch.rad2deg(std_w)
    pc = torch.zeros(P * C, dtype=dt, device=dev).index_add_(0, problem * C + camera, used)
    ncam = (pc.reshape(P, C) > 0).sum(-1)
    nan = torch.tensor(float("nan"), dtype=dt, device=dev)
    valid = valid & (n_used >= 4)
    ok = valid & (nxt[:, :3].norm(dim=-1) <= 0.1 * std_w) & (nxt[:, 3:].norm(dim=-1) <= 0.1 * std_t)
    ok = ok & torch.isfinite(rms)
    return FusedPoses(
        R=torch.where(valid[:, None, None], R, nan), t=torch.where(valid[:, None], t, nan),
        n_cameras=torch.where(valid, ncam, torch.zeros_like(ncam)), rms_px=torch.where(valid, rms, nan),
        rot_std_deg=torch.where(valid, rot_std, nan), ok=ok,
    )


def _largest_eigenvalue_sym3(A: torch.Tensor) -> torch.Tensor:
    """Largest eigenvalue (...,) of symmetric (..., 3, 3) matrices, in closed form (the trigonometric solution
    of the characteristic cubic, O. K. Smith 1961): elementwise, where ``torch.linalg.eigvalsh`` runs LAPACK
    once per matrix (a tenth of a fused chunk's fit). Agrees with ``eigvalsh`` to ~1e-14 relative, and to
    ~1e-8 where the two largest eigenvalues (nearly) coincide — the arccos is ill-conditioned there
    (tests/test_fused_eigen.py); NaN propagates. The fits' uncertainties need a few digits."""
    a00, a11, a22 = A[..., 0, 0], A[..., 1, 1], A[..., 2, 2]
    a01, a02, a12 = A[..., 0, 1], A[..., 0, 2], A[..., 1, 2]
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    p = torch.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1) / 6.0)
    ps = torch.where(p > 0, p, torch.ones_like(p))
    det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02))
    r = (det / (2.0 * ps ** 3)).clamp(-1.0, 1.0)
    return torch.where(p == 0, q, q + 2.0 * p * torch.cos(torch.arccos(r) / 3.0))  # p = 0: a multiple of I


def fused_joint_angles(
    R_seg: torch.Tensor, n_seg: torch.Tensor, joint_prox: torch.Tensor, joint_dist: torch.Tensor,
    handedness_sign: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Joint angles from fused segment rotations: ``J = R_seg_prxᵀ R_seg_dis``, orient-mat's YZX decomposition.

    Args:
        R_seg: (F, S, 3, 3) segment → RCS rotations, NaN where not fitted.
        n_seg: int (F, S) cameras behind each segment's fit (0 = not fitted).
        joint_prox, joint_dist: long (J,) each joint's proximal / distal segment.
        handedness_sign: +1 right hand, −1 left (flips rad_uln and self_rot, as orient-mat).

    Returns:
        angles (F, J, 3) degrees ``(flex_ext, rad_uln, self_rot)``, NaN where either segment is not fitted;
        n_cameras int (F, J): the fewer of the two segments' camera counts.
    """
    s = check_shape(R_seg, "F S 3 3", "R_seg")
    check_shape(n_seg, "F S", "n_seg", s)
    Rp, Rd = R_seg[:, joint_prox], R_seg[:, joint_dist]
    J = Rp.transpose(-1, -2) @ Rd  # (F, J, 3, 3)
    okj = (n_seg[:, joint_prox] > 0) & (n_seg[:, joint_dist] > 0) & torch.isfinite(J).all(-1).all(-1)
    ang, _ = combine_orient_mat(J[:, None], okj[:, None], handedness_sign, "mean")
    n = torch.minimum(n_seg[:, joint_prox], n_seg[:, joint_dist])
    return ang, torch.where(okj, n, torch.zeros_like(n))
