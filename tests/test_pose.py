import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from tensorhand.errors import ShapeError
from tensorhand.geometry.square import square_homography, square_object_points
from tensorhand.pose import corners_visible, ippe_square, solve_marker_poses, solve_visible_poses

S = 9.0
OBJ = square_object_points(S).numpy()


def _random_poses(n, seed, max_tilt_deg=75.0):
    """Markers ~250 mm in front of the camera, facing it within max_tilt."""
    rng = np.random.default_rng(seed)
    t = np.c_[rng.uniform(-60, 60, (n, 2)), rng.uniform(150, 350, n)]
    # normal within max_tilt of the direction back to the camera
    tilt = np.deg2rad(rng.uniform(0, max_tilt_deg, n))
    az = rng.uniform(0, 2 * np.pi, n)
    face = Rotation.from_euler("x", 180, degrees=True)
    R = (Rotation.from_rotvec(np.c_[np.cos(az), np.sin(az), np.zeros(n)] * tilt[:, None])
         * face * Rotation.from_rotvec(np.c_[np.zeros((n, 2)), rng.uniform(-np.pi, np.pi, n)])).as_matrix()
    return R, t


def _project(R, t):
    P = np.einsum("nab,kb->nka", R, OBJ) + t[:, None]
    return P[..., :2] / P[..., 2:]


def test_homography_maps_the_square_corners():
    R, t = _random_poses(50, 0)
    xy = torch.tensor(_project(R, t))
    H = square_homography(xy, S / 2)
    X = torch.cat([torch.tensor(OBJ[:, :2]), torch.ones(4, 1, dtype=torch.float64)], 1)
    p = torch.einsum("nij,kj->nki", H, X)
    torch.testing.assert_close(p[..., :2] / p[..., 2:], xy, atol=1e-12, rtol=0)


@pytest.mark.parametrize("max_tilt", [75.0, 3.0])  # generic and near fronto-parallel markers
def test_both_solutions_match_opencv_ippe_square(max_tilt):
    R, t = _random_poses(400, 1, max_tilt)
    rng = np.random.default_rng(2)
    xy = _project(R, t) + rng.normal(0, 0.3 / 1800, (len(R), 4, 2))
    Rb, tb = ippe_square(torch.tensor(xy), S)
    for i in range(len(R)):
        _, rv, tv, _ = cv2.solvePnPGeneric(OBJ, xy[i], np.eye(3), None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        assert len(rv) == 2
        for r, tt in zip(rv, tv):
            Rc = cv2.Rodrigues(r)[0]
            d = [np.abs(Rb[i, u].numpy() - Rc).max() for u in range(2)]
            u = int(np.argmin(d))
            assert d[u] < 1e-7, (i, d)
            np.testing.assert_allclose(tb[i, u].numpy(), tt.ravel(), atol=1e-6, rtol=1e-9)


def test_noise_free_recovers_truth_and_solutions_are_rotations():
    R, t = _random_poses(300, 3)
    Rb, tb = ippe_square(torch.tensor(_project(R, t)), S)
    err = np.abs(Rb.numpy() - R[:, None]).max((-1, -2)).min(-1)
    assert err.max() < 1e-8
    np.testing.assert_allclose(tb.numpy()[np.arange(300), np.abs(Rb.numpy() - R[:, None]).max((-1, -2)).argmin(-1)],
                               t, atol=1e-7)
    I = torch.eye(3, dtype=torch.float64)
    torch.testing.assert_close(Rb.transpose(-1, -2) @ Rb, I.expand_as(Rb), atol=1e-10, rtol=0)
    torch.testing.assert_close(torch.linalg.det(Rb), torch.ones(300, 2, dtype=torch.float64), atol=1e-10, rtol=0)


def test_solve_marker_poses_order_errors_and_mask(device):
    R, t = _random_poses(60, 4)
    K = np.array([[1800.0, 0, 2560], [0, 1800, 1440], [0, 0, 1]])
    D = np.array([-0.3, 0.1, 0.0005, -0.0003, 0.0])
    px, _ = cv2.projectPoints(np.einsum("nab,kb->nka", R, OBJ).reshape(-1, 3) + np.repeat(t, 4, 0),
                              np.zeros(3), np.zeros(3), K, D)
    px = px.reshape(60, 4, 2) + np.random.default_rng(5).normal(0, 0.3, (60, 4, 2))
    corners = torch.full((3, 2, 20, 4, 2), float("nan"))
    corners[:, 1] = torch.tensor(px, dtype=torch.float32).reshape(3, 20, 4, 2)
    ps = solve_marker_poses(corners.to(device), torch.tensor(K).expand(2, 3, 3).to(device),
                            torch.tensor(D).expand(2, 5).to(device), S)
    assert ps.R.shape == (3, 2, 20, 2, 3, 3) and ps.R.dtype == torch.float64 and ps.R.device.type == device.type
    assert not ps.visible[:, 0].any() and ps.visible[:, 1].all()
    assert torch.isnan(ps.R[:, 0]).all() and torch.isnan(ps.reproj_err[:, 0]).all()
    e = ps.reproj_err[:, 1].cpu().reshape(60, 2)
    assert (e[:, 0] <= e[:, 1]).all()
    for i in range(60):
        _, rv, tv, errs = cv2.solvePnPGeneric(OBJ, px[i], K, D, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        # cv2's errors are the same RMS figure, for its (5-iteration) undistortion: same order of magnitude
        assert abs(float(errs.min()) - float(e[i, 0])) < 0.2
        Rc = cv2.Rodrigues(rv[0])[0]
        assert min(np.abs(ps.R[:, 1].cpu().reshape(60, 2, 3, 3)[i, u].numpy() - Rc).max() for u in range(2)) < 2e-3


def test_gradcheck_float64():
    R, t = _random_poses(3, 6, 60.0)
    xy = torch.tensor(_project(R, t), requires_grad=True)
    torch.autograd.gradcheck(lambda x: ippe_square(x, S)[0], (xy,), eps=1e-8, atol=1e-5)
    torch.autograd.gradcheck(lambda x: ippe_square(x, S)[1], (xy,), eps=1e-8, atol=1e-4)


def test_shape_errors():
    with pytest.raises(ShapeError, match="corners_px"):
        solve_marker_poses(torch.zeros(2, 3, 4, 2), torch.zeros(3, 3, 3), torch.zeros(3, 5), S)
    with pytest.raises(ShapeError, match="K"):
        solve_marker_poses(torch.zeros(2, 3, 4, 4, 2), torch.zeros(2, 3, 3), torch.zeros(3, 5), S)


@pytest.mark.cuda
def test_cuda_matches_cpu():
    R, t = _random_poses(100, 7)
    xy = torch.tensor(_project(R, t))
    Rc, tc = ippe_square(xy, S)
    Rg, tg = ippe_square(xy.cuda(), S)
    torch.testing.assert_close(Rg.cpu(), Rc, atol=1e-10, rtol=0)
    torch.testing.assert_close(tg.cpu(), tc, atol=1e-8, rtol=0)


def test_corners_visible_is_all_finite():
    c = torch.randn(7, 4, 2, dtype=torch.float32)
    c[1, 2, 0] = float("nan")
    c[2, 0, 1] = float("inf")
    c[3, 3, 1] = -float("inf")
    c[4] = 3e38  # finite but huge: a plain sum would overflow
    c[5] = float("nan")
    assert corners_visible(c).tolist() == torch.isfinite(c).all(-1).all(-1).tolist() == [
        True, False, False, False, True, False, True]
    assert corners_visible(c.reshape(7, 1, 1, 4, 2)).shape == (7, 1, 1)
    # more entries than one block of the implementation (2**18), with gaps on both sides of the block boundary
    big = torch.randn(300_000, 4, 2)
    big[torch.rand(300_000, 4, 2, generator=torch.Generator().manual_seed(0)) < 0.1] = float("nan")
    big[262_143:262_145] = float("inf")
    assert torch.equal(corners_visible(big), torch.isfinite(big).all(-1).all(-1))


def test_packed_poses_rows_and_dense_form():
    # packed rows of the visible entries, their slots per frame range, and the dense NaN-padded form agree
    R, t = _random_poses(40, 8)
    K = np.array([[1800.0, 0, 2560], [0, 1800, 1440], [0, 0, 1]])
    px = np.einsum("ab,nkb->nka", K[:2, :2], _project(R, t)) + K[:2, 2]
    corners = torch.tensor(px, dtype=torch.float32).reshape(5, 2, 4, 4, 2)
    vis = torch.rand(5, 2, 4, generator=torch.Generator().manual_seed(2)) < 0.5
    vis[0] = False  # a first frame with nothing visible: rows start at 0 after it
    corners[~vis] = float("nan")
    Kt, Dt = torch.tensor(K).expand(2, 3, 3), torch.zeros(2, 5, dtype=torch.float64)
    pk = solve_visible_poses(corners, Kt, Dt, S)
    dense = solve_marker_poses(corners, Kt, Dt, S)
    assert pk.R.shape == (int(vis.sum()), 2, 3, 3) and torch.equal(pk.index, vis.reshape(-1).nonzero()[:, 0])
    rows = pk.slots()
    assert torch.equal(rows >= 0, vis) and torch.equal(rows[vis], torch.arange(int(vis.sum())))
    for f0, f1 in ((0, 5), (1, 3), (3, 5), (2, 2)):
        assert torch.equal(pk.slots(f0, f1), rows[f0:f1])
    assert torch.equal(pk.R[rows[vis]], dense.R[vis]) and torch.isnan(dense.R[~vis]).all()
    d2 = pk.dense()
    for a, b in ((d2.R, dense.R), (d2.t, dense.t), (d2.reproj_err, dense.reproj_err)):
        assert torch.equal(a[vis], b[vis]) and torch.isnan(a[~vis]).all()
    # the rows hold the true poses (noise-free corners, float32 pixels): one of the two solutions is the truth
    Rt = torch.tensor(R).reshape(5, 2, 4, 3, 3)[vis]
    assert ((pk.R[rows[vis]] - Rt[:, None]).abs().amax((-1, -2)).amin(-1) < 1e-4).all()


def test_rational_distortion_model_matches_opencv():
    # an 8-coefficient (rational) model takes the fixed-point undistortion path, not the 5-coefficient kernel
    R, t = _random_poses(30, 11, max_tilt_deg=60.0)
    K = np.array([[1800.0, 0, 2560], [0, 1800, 1440], [0, 0, 1]])
    D = np.array([-0.25, 0.08, 0.0004, -0.0002, 0.0, 0.05, 0.01, 0.002])
    px, _ = cv2.projectPoints(np.einsum("nab,kb->nka", R, OBJ).reshape(-1, 3) + np.repeat(t, 4, 0),
                              np.zeros(3), np.zeros(3), K, D)
    px = px.reshape(30, 4, 2)
    ps = solve_marker_poses(torch.tensor(px, dtype=torch.float32).reshape(30, 1, 1, 4, 2), torch.tensor(K)[None],
                            torch.tensor(D)[None], S)
    Rs = ps.R.reshape(30, 2, 3, 3).numpy()
    for i in range(30):
        _, rv, _, _ = cv2.solvePnPGeneric(OBJ, px[i], K, D, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        for r in rv:  # each of OpenCV's solutions is one of ours
            assert min(np.abs(Rs[i, u] - cv2.Rodrigues(r)[0]).max() for u in range(2)) < 2e-3
    # and one of ours is the truth
    assert (np.abs(Rs - R[:, None]).max((-1, -2)).min(-1) < 2e-3).all()
