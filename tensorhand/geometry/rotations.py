"""Rotations over batched tensors: YZX decomposition, nearest rotation, weighted Kabsch.

One copy of each formula for the engine's stages (angles, rest, fused,
intercalibration). Deliberately independent copies stay where independence
is the point: the reference loop (:mod:`tensorhand.testing.reference`), the
simulator and the evaluation (:mod:`tensorhand.synth`,
:mod:`tensorhand.testing.evaluate`) and the JAX-differentiable prior
(:mod:`tensorhand.ba.priors`).

Convention: rotations act on column vectors, ``p' = R @ p``; angles are in
radians; ``J = R_y(β) R_z(γ) R_x(α)`` is the orient-mat decomposition of
SPEC §4.6 (β = flex_ext, γ = rad_uln, α = self_rot).
"""

from __future__ import annotations

import torch

from .._checks import check_shape

__all__ = ["yzx_angles", "rotation_from_svd", "project_to_so3", "kabsch", "kabsch_from_moments"]


def yzx_angles(J: torch.Tensor) -> torch.Tensor:
    """Decompose ``J = R_y(β) R_z(γ) R_x(α)``.

    Args:
        J: (..., 3, 3) rotations.

    Returns:
        (..., 3) radians ``(β, γ, α)``: β = atan2(−J₂₀, J₀₀),
        γ = asin(J₁₀), α = atan2(−J₁₂, J₁₁).

    Examples:
        >>> import math, torch
        >>> c, s = math.cos(0.3), math.sin(0.3)
        >>> Ry = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=torch.float64)
        >>> [round(float(a), 6) + 0.0 for a in yzx_angles(Ry)]
        [0.3, 0.0, 0.0]
    """
    check_shape(J, "* 3 3", "J")
    beta = torch.atan2(-J[..., 2, 0], J[..., 0, 0])
    gamma = torch.asin(J[..., 1, 0].clamp(-1.0, 1.0))
    alpha = torch.atan2(-J[..., 1, 2], J[..., 1, 1])
    return torch.stack([beta, gamma, alpha], -1)


def rotation_from_svd(U: torch.Tensor, Vh: torch.Tensor) -> torch.Tensor:
    """``U diag(1, 1, d) Vh`` with ``d = sign det(U Vh)``: the proper rotation closest to ``U S Vh``.

    The one sign-corrected SVD product used by :func:`project_to_so3` and :func:`kabsch_from_moments`.

    Args:
        U, Vh: (..., 3, 3) orthogonal factors of an SVD.

    Returns:
        (..., 3, 3) rotations (det +1).
    """
    d = torch.sign(torch.linalg.det(U @ Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    return U @ D @ Vh


def project_to_so3(A: torch.Tensor) -> torch.Tensor:
    """Nearest rotation (Frobenius) to each matrix: ``U diag(1, 1, det) Vᵀ``.

    Args:
        A: (..., 3, 3).

    Returns:
        (..., 3, 3) rotations (NaN in, NaN out).

    Examples:
        >>> import torch
        >>> R = project_to_so3(torch.tensor([[2.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -3.0]]))
        >>> bool(torch.allclose(R @ R.T, torch.eye(3), atol=1e-6)), round(float(torch.linalg.det(R)), 6)
        (True, 1.0)
        >>> bool(project_to_so3(torch.full((3, 3), float("nan"))).isnan().all())
        True
    """
    check_shape(A, "* 3 3", "A")
    finite = torch.isfinite(A).all(-1).all(-1)
    A0 = torch.where(finite[..., None, None], A, torch.eye(3, dtype=A.dtype, device=A.device).expand_as(A))
    U, _, Vh = torch.linalg.svd(A0)
    R = rotation_from_svd(U, Vh)
    return torch.where(finite[..., None, None], R, torch.full_like(R, float("nan")))


def kabsch_from_moments(
    sw: torch.Tensor, sp: torch.Tensor, sq: torch.Tensor, spq: torch.Tensor, min_points: int = 3
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Weighted Kabsch fit from its moments, so that many fits share one batched SVD.

    Args:
        sw: (B,) Σ w; sp, sq: (B, 3) Σ w·p, Σ w·q; spq: (B, 3, 3) Σ w·p qᵀ (B any leading shape).
        min_points: less total weight gives NaN and ``ok = False``.

    Returns:
        R: (B, 3, 3), T: (B, 3) with ``q ≈ R p − T``; ok: bool (B,) (False, and NaN, where
        the fit is undetermined: too little weight or collinear points).
    """
    check_shape(sw, "*", "sw")
    pm = sp / sw[..., None]
    qm = sq / sw[..., None]
    H = spq - sw[..., None, None] * pm[..., :, None] * qm[..., None, :]  # Σ w (p - pm)(q - qm)^T
    ok = sw >= min_points
    H = torch.where(ok[..., None, None], H, torch.eye(3, dtype=H.dtype, device=H.device).expand_as(H))
    U, S, Vh = torch.linalg.svd(H)
    R = rotation_from_svd(Vh.transpose(-1, -2), U.transpose(-1, -2))  # V D Uᵀ
    # needs at least 3 non-collinear points: the second singular value must not vanish
    ok = ok & (S[..., 1] > 1e-9 * S[..., 0].clamp(min=1e-300))
    T = (R @ pm[..., None])[..., 0] - qm
    nan = torch.tensor(float("nan"), dtype=R.dtype, device=R.device)
    return torch.where(ok[..., None, None], R, nan), torch.where(ok[..., None], T, nan), ok


def kabsch(
    p: torch.Tensor, q: torch.Tensor, w: torch.Tensor | None = None, min_points: int = 3
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Weighted rigid fit without scale: ``argmin_{R,T} Σ w ‖(R p − T) − q‖²`` (SPEC Eq. 1).

    Convention: ``q ≈ R p − T`` (camera j → reference, SPEC Eq. 2), mm.

    Args:
        p: (B, N, 3) source points (camera j).
        q: (B, N, 3) target points (reference camera).
        w: (B, N) non-negative weights (0 = ignore; NaN points must have 0).
        min_points: fewer (total weight) gives NaN and ``ok = False``.

    Returns:
        R: (B, 3, 3) proper rotations, T: (B, 3) with ``q ≈ R p − T``,
        ok: bool (B,); NaN where the fit is undetermined (too few or
        collinear points).

    Examples:
        >>> import torch
        >>> p = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]], dtype=torch.float64)
        >>> Rz = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64)
        >>> q = p @ Rz.T - torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
        >>> R, T, ok = kabsch(p, q)
        >>> bool(torch.allclose(R[0], Rz)), [round(v, 9) for v in T[0].tolist()], ok.tolist()
        (True, [1.0, 2.0, 3.0], [True])
    """
    s = check_shape(p, "B N 3", "p")
    check_shape(q, "B N 3", "q", s)
    if w is None:
        w = torch.ones(p.shape[:2], dtype=p.dtype, device=p.device)
    check_shape(w, "B N", "w", s)
    w = w.to(p.dtype)
    good = w > 0
    p0 = torch.where(good[..., None], p, torch.zeros_like(p))
    q0 = torch.where(good[..., None], q, torch.zeros_like(q))
    sw = w.sum(-1)
    sp = (w[..., None] * p0).sum(-2)
    sq = (w[..., None] * q0).sum(-2)
    spq = torch.einsum("bn,bni,bnj->bij", w, p0, q0)
    return kabsch_from_moments(sw, sp, sq, spq, min_points)
