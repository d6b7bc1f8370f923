import cv2
import numpy as np
import pytest

import tensorhand.ba  # noqa: F401  (x64)
import jax
import jax.numpy as jnp

from tensorhand.ba.model import pad_dist, project_opencv, robust_scale, so3_exp


@pytest.mark.parametrize("dist", [
    [-0.30, 0.10, 0.001, -0.002, 0.0],
    [-0.25, 0.08, 0.0005, 0.001, -0.01, 0.02, 0.01, -0.003],
    [-0.2, 0.05, 0.001, 0.001, 0.01, 0.01, 0.0, 0.0, 0.001, -0.002, 0.0015, 0.0005],
    [-0.2, 0.05, 0.001, 0.001, 0.01, 0.01, 0.0, 0.0, 0.001, -0.002, 0.0015, 0.0005, 0.01, -0.02],
])
def test_projection_matches_cv2(dist):
    rng = np.random.default_rng(0)
    P = rng.uniform([-80, -60, 150], [80, 60, 400], size=(200, 3))
    K = np.array([[1800.0, 0, 2560.0], [0, 1790.0, 1440.0], [0, 0, 1]])
    rvec, tvec = np.zeros(3), np.zeros(3)
    ref, _ = cv2.projectPoints(P, rvec, tvec, K, np.asarray(dist, float))
    tilt = len(dist) == 14
    got = project_opencv(jnp.asarray(P), jnp.asarray(K[0, 0]), jnp.asarray(K[1, 1]), jnp.asarray(K[0, 2]),
                         jnp.asarray(K[1, 2]), jnp.asarray(pad_dist(np.asarray(dist))), tilt=tilt)
    np.testing.assert_allclose(np.asarray(got), ref[:, 0], atol=1e-6)


def test_so3_exp_matches_cv2_and_is_smooth_at_zero():
    rng = np.random.default_rng(1)
    w = rng.normal(size=(20, 3))
    R = np.asarray(so3_exp(jnp.asarray(w)))
    for i in range(20):
        np.testing.assert_allclose(R[i], cv2.Rodrigues(w[i])[0], atol=1e-12)
    J = jax.jacfwd(lambda v: so3_exp(v))(jnp.zeros(3))
    assert np.isfinite(np.asarray(J)).all()
    # d/dw exp(w) at 0 is the hat basis
    np.testing.assert_allclose(np.asarray(J[..., 2])[1, 0], 1.0)


def test_robust_scale_sum_of_squares_is_twice_rho():
    e = jnp.asarray(np.random.default_rng(2).normal(scale=3.0, size=(500, 2)))
    n = np.linalg.norm(np.asarray(e), axis=-1)
    d = 1.5
    f = np.asarray(robust_scale(e, "huber", d))
    rho = np.where(n <= d, 0.5 * n**2, d * (n - 0.5 * d))
    np.testing.assert_allclose((f * n) ** 2, 2 * rho, rtol=1e-10)
    f = np.asarray(robust_scale(e, "cauchy", d))
    np.testing.assert_allclose((f * n) ** 2, d**2 * np.log1p(n**2 / d**2), rtol=1e-10)
