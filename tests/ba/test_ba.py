"""Bundle adjustment: gradients, exact recovery on noise-free data, degenerate input, the joint-limit prior."""

import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import tensorhand.ba as ba  # noqa: F401  (enables x64 first)
import jax
import jax.numpy as jnp

from tensorhand.ba.api import board_problem
from tensorhand.ba.problem import full_residuals, n_theta
from tensorhand.errors import InputError

sys.path.insert(0, str(Path(__file__).parent))
from _fixture import make_board_session, perturb_rig  # noqa: E402


@pytest.fixture(scope="module")
def noise_free():
    det, rig, board, poses = make_board_session(n_frames=16, n_cams=3, noise_px=0.0, seed=0)
    start = perturb_rig(rig, rot_deg=1.0, trans_mm=3.0, size_rel=0.05, seed=1)
    res = ba.refine_board_session(det, start, board, table2=False)
    return det, rig, start, board, poses, res


def test_residual_gradient_matches_finite_differences():
    det, rig, board, _ = make_board_session(n_frames=4, n_cams=3, noise_px=0.5, seed=3)
    a, cfg, _ = board_problem(det, perturb_rig(rig, seed=2), board)
    G = a.Ro0.shape[0]
    rng = np.random.default_rng(0)
    nt = n_theta(a)
    th = jnp.asarray(rng.normal(scale=1e-3, size=nt))
    xi = jnp.asarray(rng.normal(scale=1e-3, size=(G, 1, 6)))

    @jax.jit                                    # one program instead of ~60 eager passes (op by op)
    def cost(th, xi):
        return 0.5 * jnp.sum(full_residuals(th, xi, a, cfg) ** 2)

    g_th, g_xi = jax.jit(jax.grad(cost, argnums=(0, 1)))(th, xi)
    h = 1e-6
    for k in range(nt):
        e = jnp.zeros(nt).at[k].set(h)
        fd = (cost(th + e, xi) - cost(th - e, xi)) / (2 * h)
        assert abs(fd - g_th[k]) <= 1e-5 * max(1.0, abs(fd)), (k, fd, g_th[k])
    for k in range(6):
        e = jnp.zeros((G, 1, 6)).at[1, 0, k].set(h)
        fd = (cost(th, xi + e) - cost(th, xi - e)) / (2 * h)
        assert abs(fd - g_xi[1, 0, k]) <= 1e-5 * max(1.0, abs(fd))


def test_noise_free_board_session_recovers_truth(noise_free):
    det, rig, start, board, poses, res = noise_free
    assert res.solution.success, res.solution.result
    for n, c in rig.cameras.items():
        r = res.rig.cameras[n]
        s = start.cameras[n]
        if n != rig.reference_camera:
            assert np.linalg.norm(s.T_to_ref - c.T_to_ref) > 1.0          # the start was off
            np.testing.assert_allclose(r.R_to_ref, c.R_to_ref, atol=1e-6)
            np.testing.assert_allclose(r.T_to_ref, c.T_to_ref, atol=1e-3)  # float32 corners: ~1e-4 px
        assert abs(s.marker_size_mm / c.marker_size_mm - 1) > 0.04
        assert abs(r.marker_size_mm / c.marker_size_mm - 1) < 1e-5
    # board poses too (board frame = centroid-centred board frame of the fixture)
    Rb, tb = poses[3]
    k = int(np.flatnonzero(res.frames == 3)[0])
    np.testing.assert_allclose(res.R_obj[k, 0], Rb, atol=1e-6)
    rep = res.report["cameras"]
    assert all(rep[n]["reprojection_after"]["rms_px"] < 1e-3 for n in rep)
    assert all(np.isfinite(rep[n]["reprojection_before"]["rms_px"]) for n in rep)


def test_camera_without_observations_is_left_unrefined(noise_free):
    det, rig, start, board, _, _ = noise_free
    corners = det.corners.copy()
    corners[:, 0] = np.nan
    det2 = type(det)(corners, det.marker_ids, det.camera_names, det.fps)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a, cfg, meta = board_problem(det2, start, board)
    assert not meta["refined"][0] and not meta["sized"][0]
    assert any("never saw the board" in w for w in meta["warnings"])
    assert 0 not in np.asarray(a.obs_cam).tolist()


def test_too_few_frames_is_a_clear_error(noise_free):
    det, rig, start, board, _, _ = noise_free
    corners = det.corners.copy()
    corners[2:] = np.nan
    det2 = type(det)(corners, det.marker_ids, det.camera_names, det.fps)
    with pytest.raises(InputError, match="at least 3"):
        board_problem(det2, start, board)
