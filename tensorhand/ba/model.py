"""Camera and rigid-motion model of the bundle adjustment, in ``jax.numpy``.

Everything here is pure, batched over leading axes, float64 and
differentiable (forward and reverse mode, safe at zero rotation).

Convention:
    * rotations as axis-angle vectors ``w`` (3,) in radians, ``R = exp([w]×)``;
    * camera coordinates are OpenCV's (x right, y down, z forward), millimetres;
    * pixels are OpenCV's (origin at the centre of the top-left pixel);
    * distortion coefficients are in OpenCV order, zero-padded to 14:
      ``(k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4, tau_x, tau_y)``.
      :func:`project_opencv` is OpenCV's ``projectPoints`` model (radial,
      rational, tangential, thin-prism and tilted-sensor terms), checked
      against ``cv2.projectPoints`` in ``tests/ba/test_model.py``.
"""

from __future__ import annotations

from typing import Sequence

import jax.numpy as jnp
import numpy as np

from .._checks import check_shape

__all__ = [
    "mm",
    "mv",
    "N_DIST",
    "pad_dist",
    "hat",
    "so3_exp",
    "so3_exp_cf",
    "mm_cf",
    "mv_cf",
    "distort_project_cf",
    "so3_log_np",
    "tilt_matrix",
    "project_opencv",
    "robust_scale",
    "robust_factor_sq",
]

#: Length of the padded OpenCV distortion vector.
N_DIST = 14

#: Smallest depth (mm) used in the perspective division; points behind the
#: camera are clamped there (their residuals are large but finite).
MIN_DEPTH_MM = 1e-3


def mm(A: jnp.ndarray, B: jnp.ndarray) -> jnp.ndarray:
    """Batched small matrix product (..., i, j) @ (..., j, k) as broadcast-multiply-sum.

    XLA on CPU runs batched ``dot_general`` over millions of 3×3 / 6×6 blocks
    one small GEMM at a time; the elementwise form fuses and is much faster (docs/DESIGN.md, "Bundle adjustment").
    """
    return jnp.sum(A[..., :, :, None] * B[..., None, :, :], axis=-2)


def mv(A: jnp.ndarray, v: jnp.ndarray) -> jnp.ndarray:
    """Batched (..., i, j) @ (..., j) → (..., i), elementwise (see :func:`mm`)."""
    return jnp.sum(A * v[..., None, :], axis=-1)


def pad_dist(dist: np.ndarray) -> np.ndarray:
    """(C, D) or (D,) OpenCV coefficients → zero-padded (..., 14) float64."""
    d = np.asarray(dist, dtype=np.float64)
    out = np.zeros(d.shape[:-1] + (N_DIST,))
    out[..., : d.shape[-1]] = d
    return out


def hat(w: jnp.ndarray) -> jnp.ndarray:
    """(..., 3) → (..., 3, 3) skew-symmetric cross-product matrices."""
    z = jnp.zeros_like(w[..., 0])
    return jnp.stack([
        jnp.stack([z, -w[..., 2], w[..., 1]], -1),
        jnp.stack([w[..., 2], z, -w[..., 0]], -1),
        jnp.stack([-w[..., 1], w[..., 0], z], -1),
    ], -2)


def so3_exp(w: jnp.ndarray) -> jnp.ndarray:
    """Rodrigues: axis-angle (..., 3) rad → rotation matrices (..., 3, 3).

    Uses Taylor series below 1e-4 rad so values and derivatives are exact
    and finite at ``w = 0`` (where the optimiser starts every increment).
    """
    th2 = jnp.sum(w * w, axis=-1)
    small = th2 < 1e-8
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
    W = hat(w)
    eye = jnp.eye(3, dtype=w.dtype)
    return eye + a[..., None, None] * W + b[..., None, None] * mm(W, W)


def so3_log_np(R: np.ndarray) -> np.ndarray:
    """NumPy rotation matrices (..., 3, 3) → axis-angle (..., 3) rad (for reports/init)."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=np.float64)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def so3_exp_cf(w: jnp.ndarray) -> jnp.ndarray:
    """Rodrigues in component-first layout: (3, ...) → (3, 3, ...).

    Same maths as :func:`so3_exp`; batch axes last, so XLA on CPU
    vectorises along them (the hot paths use this layout).
    """
    th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    small = th2 < 1e-8
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
    x, y, z = w[0], w[1], w[2]
    return jnp.stack([
        jnp.stack([1.0 - b * (y * y + z * z), -a * z + b * x * y, a * y + b * x * z]),
        jnp.stack([a * z + b * x * y, 1.0 - b * (x * x + z * z), -a * x + b * y * z]),
        jnp.stack([-a * y + b * x * z, a * x + b * y * z, 1.0 - b * (x * x + y * y)]),
    ])


def mm_cf(A: jnp.ndarray, B: jnp.ndarray) -> jnp.ndarray:
    """(3, 3, ...) @ (3, 3, ...) in component-first layout.

    Written as explicit sums of elementwise products: XLA on CPU reduces
    over a non-minor axis slowly, the unrolled form fuses into one loop.
    """
    return jnp.stack([jnp.stack([A[i, 0] * B[0, k] + A[i, 1] * B[1, k] + A[i, 2] * B[2, k] for k in range(3)])
                      for i in range(3)])


def mv_cf(A: jnp.ndarray, v: jnp.ndarray) -> jnp.ndarray:
    """(3, 3, ...) @ (3, ...) in component-first layout (unrolled, see :func:`mm_cf`)."""
    return jnp.stack([A[i, 0] * v[0] + A[i, 1] * v[1] + A[i, 2] * v[2] for i in range(3)])


def distort_project_cf(x: jnp.ndarray, y: jnp.ndarray, z: jnp.ndarray, fx: jnp.ndarray, fy: jnp.ndarray,
                       cx: jnp.ndarray, cy: jnp.ndarray, k: Sequence[jnp.ndarray], tilt: bool = False
                       ) -> tuple[jnp.ndarray, jnp.ndarray]:
    """OpenCV projection on component arrays (all broadcastable).

    Args:
        x, y, z: camera-frame coordinates (mm).
        fx, fy, cx, cy: intrinsics (px).
        k: sequence of the 14 padded distortion coefficients (arrays).
        tilt: apply the tilted-sensor terms.

    Returns:
        (u, v) pixels.
    """
    z = jnp.where(z > MIN_DEPTH_MM, z, MIN_DEPTH_MM)
    x = x / z
    y = y / z
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4, tx, ty = k
    r2 = x * x + y * y
    r4 = r2 * r2
    r6 = r4 * r2
    a1 = 2.0 * x * y
    a2 = r2 + 2.0 * x * x
    a3 = r2 + 2.0 * y * y
    radial = (1.0 + k1 * r2 + k2 * r4 + k3 * r6) / (1.0 + k4 * r2 + k5 * r4 + k6 * r6)
    xd = x * radial + p1 * a1 + p2 * a2 + s1 * r2 + s2 * r4
    yd = y * radial + p1 * a3 + p2 * a1 + s3 * r2 + s4 * r4
    if tilt:
        T = jnp.moveaxis(tilt_matrix(tx, ty), (-2, -1), (0, 1))
        v0 = T[0, 0] * xd + T[0, 1] * yd + T[0, 2]
        v1 = T[1, 0] * xd + T[1, 1] * yd + T[1, 2]
        v2 = T[2, 0] * xd + T[2, 1] * yd + T[2, 2]
        inv = jnp.where(v2 != 0, 1.0 / jnp.where(v2 != 0, v2, 1.0), 1.0)
        xd, yd = v0 * inv, v1 * inv
    return fx * xd + cx, fy * yd + cy


def tilt_matrix(tau_x: jnp.ndarray, tau_y: jnp.ndarray) -> jnp.ndarray:
    """OpenCV's tilted-sensor matrix (``computeTiltProjectionMatrix``), (..., 3, 3)."""
    cx, sx = jnp.cos(tau_x), jnp.sin(tau_x)
    cy, sy = jnp.cos(tau_y), jnp.sin(tau_y)
    o, z = jnp.ones_like(cx), jnp.zeros_like(cx)
    rot_x = jnp.stack([jnp.stack([o, z, z], -1), jnp.stack([z, cx, sx], -1), jnp.stack([z, -sx, cx], -1)], -2)
    rot_y = jnp.stack([jnp.stack([cy, z, -sy], -1), jnp.stack([z, o, z], -1), jnp.stack([sy, z, cy], -1)], -2)
    rxy = mm(rot_y, rot_x)
    proj_z = jnp.stack([
        jnp.stack([rxy[..., 2, 2], z, -rxy[..., 0, 2]], -1),
        jnp.stack([z, rxy[..., 2, 2], -rxy[..., 1, 2]], -1),
        jnp.stack([z, z, o], -1),
    ], -2)
    return mm(proj_z, rxy)


def project_opencv(
    points_cam: jnp.ndarray,
    fx: jnp.ndarray,
    fy: jnp.ndarray,
    cx: jnp.ndarray,
    cy: jnp.ndarray,
    dist: jnp.ndarray,
    tilt: bool = False,
) -> jnp.ndarray:
    """OpenCV projection of camera-frame points to distorted pixels.

    Args:
        points_cam: (..., P, 3) points in camera coordinates (mm).
        fx, fy, cx, cy: (...,) intrinsics (px), broadcast against the leading axes.
        dist: (..., 14) padded OpenCV distortion.
        tilt: apply the tilted-sensor terms (static; only needed when
            ``tau_x`` or ``tau_y`` is non-zero).

    Returns:
        (..., P, 2) pixels. Points with z ≤ 1e-3 mm are clamped to that depth.
    """
    check_shape(points_cam, "* P 3", "points_cam")
    check_shape(dist, f"* {N_DIST}", "dist")
    k = [dist[..., i : i + 1] for i in range(N_DIST)]  # each (..., 1) broadcasting over P
    u, v = distort_project_cf(points_cam[..., 0], points_cam[..., 1], points_cam[..., 2], fx[..., None],
                              fy[..., None], cx[..., None], cy[..., None], k, tilt)
    return jnp.stack([u, v], axis=-1)


def robust_scale(err: jnp.ndarray, loss: str, scale_px: float) -> jnp.ndarray:
    """Per-corner factor that turns a squared loss into a robust one.

    For a corner's reprojection error vector ``e`` (2,), with ``n = |e|``,
    the residual handed to the least-squares solver is ``f(n) · e`` with
    ``f(n)² n² = 2 ρ(n)``, so the sum of squares is exactly ``2 Σ ρ(|e|)``:

    * ``"huber"``: ρ(n) = n²/2 for n ≤ δ, δ (n − δ/2) beyond;
    * ``"cauchy"``: ρ(n) = δ²/2 · log(1 + n²/δ²);
    * ``"linear"``: ρ(n) = n²/2 (plain least squares).

    Args:
        err: (..., 2) pixel errors.
        loss: ``"huber"``, ``"cauchy"`` or ``"linear"``.
        scale_px: δ (px).

    Returns:
        (...,) factors in (0, 1].
    """
    return robust_factor_sq(jnp.sum(err * err, axis=-1), loss, scale_px)


def robust_factor_sq(n2: jnp.ndarray, loss: str, scale_px: float) -> jnp.ndarray:
    """:func:`robust_scale` from squared error norms ``n2`` (any shape); ``scale_px`` may be traced."""
    d = scale_px
    if loss == "linear":
        return jnp.ones_like(n2)
    if loss == "huber":
        big = n2 > d * d
        n = jnp.sqrt(jnp.where(big, n2, 1.0))
        return jnp.where(big, jnp.sqrt(jnp.maximum(2.0 * d * n - d * d, 0.0)) / n, 1.0)
    if loss == "cauchy":
        small = n2 < 1e-12 * d * d
        n2s = jnp.where(small, 1.0, n2)
        return jnp.where(small, 1.0 - n2 / (4 * d * d), jnp.sqrt(d * d * jnp.log1p(n2s / (d * d)) / n2s))
    raise ValueError(f"unknown robust loss {loss!r}; use 'huber', 'cauchy' or 'linear'")
