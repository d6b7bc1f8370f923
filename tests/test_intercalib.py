import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from tensorhand.intercalib import intercalibrate, kabsch, marker_size_factors, pairwise_kabsch, to_reference


def _rt(seed):
    R = torch.tensor(Rotation.random(random_state=seed).as_matrix())
    T = torch.tensor(np.random.default_rng(seed).normal(0, 100, 3))
    return R, T


def test_kabsch_recovers_a_known_transform_with_weights(dtype):
    R, T = _rt(0)
    p = torch.randn(2, 50, 3, dtype=torch.float64) * 40
    q = torch.einsum("ij,bnj->bni", R, p) - T
    q[:, :5] += 1000.0  # outliers with zero weight
    w = torch.ones(2, 50, dtype=torch.float64)
    w[:, :5] = 0
    Rk, Tk, ok = kabsch(p.to(dtype), q.to(dtype), w.to(dtype))
    tol = 1e-10 if dtype == torch.float64 else 1e-3
    assert ok.all()
    torch.testing.assert_close(Rk, R.to(dtype).expand(2, 3, 3), atol=tol, rtol=0)
    torch.testing.assert_close(Tk, T.to(dtype).expand(2, 3), atol=tol * 1000, rtol=0)


def test_kabsch_never_returns_a_reflection():
    p = torch.randn(1, 30, 3, dtype=torch.float64)
    q = p * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)  # a mirror image
    Rk, _, ok = kabsch(p, q)
    assert ok.all() and torch.linalg.det(Rk).item() == pytest.approx(1.0)


def test_kabsch_degenerate_gives_nan_and_not_ok():
    p = torch.zeros(2, 10, 3, dtype=torch.float64)
    p[0, :, 0] = torch.arange(10.0)  # collinear
    w = torch.ones(2, 10, dtype=torch.float64)
    w[1, 2:] = 0  # only two points
    p[1, :2] = torch.randn(2, 3, dtype=torch.float64)
    R, T, ok = kabsch(p, p + 1.0, w)
    assert not ok.any() and torch.isnan(R).all() and torch.isnan(T).all()


def test_kabsch_gradcheck():
    R, T = _rt(1)
    p = torch.randn(1, 12, 3, dtype=torch.float64) * 10
    q = (torch.einsum("ij,bnj->bni", R, p) - T + 0.1 * torch.randn(1, 12, 3, dtype=torch.float64)).requires_grad_()
    torch.autograd.gradcheck(lambda x: kabsch(p, x)[0], (q,))


def _observations(F=40, C=4, M=12, seed=0):
    """A rigid point set moving in front of C cameras with known extrinsics."""
    rng = np.random.default_rng(seed)
    Rs, Ts = zip(*[_rt(seed + 10 + j) for j in range(C)])
    Rs, Ts = torch.stack(Rs), torch.stack(Ts)
    Rs[0], Ts[0] = torch.eye(3, dtype=torch.float64), 0
    obj = torch.tensor(rng.normal(0, 30, (M, 3)))
    pos_ref = torch.stack([obj @ torch.tensor(Rotation.random(random_state=seed + 100 + f).as_matrix()).T
                           + torch.tensor(rng.normal(0, 50, 3)) for f in range(F)])  # (F, M, 3)
    # p_cam = R^T (P_ref + T)
    p = torch.einsum("cji,fcmj->fcmi", Rs, pos_ref[:, None].expand(F, C, M, 3) + Ts[None, :, None])
    return p, Rs, Ts


def test_intercalibrate_direct_and_chained():
    p, Rs, Ts = _observations()
    vis = torch.ones(p.shape[:3], dtype=torch.bool)
    # camera 3 never shares a view with the reference 0: frames where 3 sees something, 0 sees nothing
    vis[:20, 3] = False
    vis[20:, 0] = False
    vis[20:, 1] = False  # ... and camera 2 links them
    p = torch.where(vis[..., None], p, torch.nan)
    ic = intercalibrate(p, vis, reference=0, min_shared=10)
    assert ic.ok.all()
    assert ic.path[3] == [3, 2, 0] and ic.path[1] == [1, 0]
    torch.testing.assert_close(ic.R, Rs, atol=1e-9, rtol=0)
    torch.testing.assert_close(ic.T, Ts, atol=1e-7, rtol=0)
    back = to_reference(torch.nan_to_num(p), ic.R, ic.T)
    assert (back[:20, 1] - back[:20, 0]).abs().max() < 1e-7


def test_unreachable_camera_is_not_ok():
    p, _, _ = _observations(C=3)
    vis = torch.ones(p.shape[:3], dtype=torch.bool)
    vis[:, 2] = False
    ic = intercalibrate(torch.where(vis[..., None], p, torch.nan), vis, reference=0)
    assert ic.ok.tolist() == [True, True, False] and ic.path[2] == [] and torch.isnan(ic.R[2]).all()


def test_pairwise_counts():
    p, _, _ = _observations(F=5, C=3, M=4)
    vis = torch.ones(p.shape[:3], dtype=torch.bool)
    vis[0, 1] = False
    _, _, _, n = pairwise_kabsch(torch.where(vis[..., None], p, torch.nan), vis)
    assert n[0, 1] == 16 and n[0, 2] == 20 and n[1, 1] == 16


def test_marker_size_factor_closed_form():
    # camera 1 sees the board at a wrong scale (as if its focal length were 4 % off)
    F, M = 6, 3
    t = torch.zeros(F, 2, M, 3, dtype=torch.float64)
    t[..., 0] = torch.arange(M, dtype=torch.float64) * 24.0
    t[..., 2] = 250.0
    t[:, 1] *= 1.04
    vis = torch.ones(F, 2, M, dtype=torch.bool)
    vis[0, 0, 1] = False
    f, n = marker_size_factors(t, vis, torch.tensor([[0, 1], [1, 2]]), 24.0)
    torch.testing.assert_close(f, torch.tensor([1.0, 1 / 1.04], dtype=torch.float64))
    assert n.tolist() == [10, 12]


def test_board_registration_residuals_measure_the_extrinsics():
    """Whole-board registration: ~0 for the true rig (noise-free corners), the perturbation for a perturbed one."""
    import sys
    from pathlib import Path

    import cv2
    from tensorhand.intercalib import board_registration_residuals
    from tensorhand.io.rig import CameraModel, Rig

    sys.path.insert(0, str(Path(__file__).parent / "ba"))
    from _fixture import make_board_session

    det, rig, board, _ = make_board_session(n_frames=10, n_cams=3, noise_px=0.0, seed=2)
    res = board_registration_residuals(det, rig, board)
    ref = det.camera_names.index(rig.reference_camera)
    for j, r in enumerate(res):
        if j != ref:
            assert r["n"] >= 4 and r["mean_mm"] < 0.01 and r["mean_deg"] < 0.01, r
    n = det.camera_names[0]
    c = rig.cameras[n]
    bad = dict(rig.cameras)
    bad[n] = CameraModel(n, c.K, c.dist, c.width, c.height, cv2.Rodrigues(np.array([0.0, 0.0, np.radians(0.5)]))[0]
                         @ c.R_to_ref, c.T_to_ref + np.array([2.0, 0.0, 0.0]), c.marker_size_mm)
    res_bad = board_registration_residuals(det, Rig(rig.reference_camera, rig.marker_size_mm, bad), board)
    assert abs(res_bad[0]["mean_deg"] - 0.5) < 0.01 and res_bad[0]["mean_mm"] > 1.0
