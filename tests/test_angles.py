import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from tensorhand.angles import orient_mat_angles, signed_vector_angle, vector_method_angles, zero_reference
from tensorhand.geometry.rotations import project_to_so3, yzx_angles
from tensorhand.layout import LayoutIndices

MIRROR = np.diag([1.0, -1.0, 1.0])


def _idx(sign=1.0):
    # segments: 0 = MC3 (hand x), 1 = MC4 (plane), 2 = proximal, 3 = distal; joint 2 -> 3
    return LayoutIndices(seg_prox=np.array([0, 2, 4, 6]), seg_dist=np.array([1, 3, 5, 7]),
                         joint_prox=np.array([2]), joint_dist=np.array([3]), hand_x=0, hand_plane=1,
                         handedness_sign=sign)


def _euler(beta, gamma, alpha):
    """J = R_y(beta) R_z(gamma) R_x(alpha), by scipy (intrinsic 'YZX')."""
    return Rotation.from_euler("YZX", [beta, gamma, alpha], degrees=True).as_matrix()


@pytest.mark.parametrize("bga", [(30, 10, -5), (-20, -15, 40), (80, 0, 0), (0, 25, 0)])
def test_yzx_round_trip_against_scipy(bga):
    J = torch.tensor(_euler(*bga))
    np.testing.assert_allclose(torch.rad2deg(yzx_angles(J)).numpy(), bga, atol=1e-10)


def test_yzx_gradcheck():
    J = torch.tensor(_euler(20, 10, 5), requires_grad=True)
    torch.autograd.gradcheck(yzx_angles, (J,))


def _hand_vectors(beta, gamma, world=np.eye(3)):
    """Segment vectors of a right hand (x distal, y radial, z dorsal) rotated into `world`."""
    mc3 = np.array([1.0, 0, 0])
    mc4 = Rotation.from_euler("z", -8, degrees=True).apply(mc3)  # ring metacarpal fans ulnarly
    prx = mc3  # aligned with the hand frame, so the joint axes are the hand axes
    dis = Rotation.from_matrix(_euler(beta, gamma, 0)).apply(mc3)
    V = np.stack([mc3, mc4, prx, dis]) * [[60], [55], [45], [27]]
    return V @ world.T


def test_flexion_and_radial_deviation_are_positive():
    # flexion bends the distal segment toward the palm (-z): positive
    V = torch.tensor(_hand_vectors(30, 0))[None]
    a = vector_method_angles(V, _idx())[0, 0]
    assert a[0] == pytest.approx(30, abs=1e-9)
    assert a[1] == pytest.approx(0, abs=1e-9)  # sign((Vp x Vd).z) = sign(0): the paper's Eq. 3 on an exact plane
    assert torch.isnan(a[2])
    V = torch.tensor(_hand_vectors(0, 12))[None]  # toward the thumb (+y): radial deviation
    a = vector_method_angles(V, _idx())[0, 0]
    assert a[1] == pytest.approx(12, abs=1e-9) and a[0] == pytest.approx(0, abs=1e-9)
    V = torch.tensor(_hand_vectors(-10, 0))[None]  # extension
    assert vector_method_angles(V, _idx())[0, 0, 0] == pytest.approx(-10, abs=1e-9)


def test_paper_mixes_dofs_projected_separates_them():
    V = torch.tensor(_hand_vectors(40, 15))[None]  # out of both planes: the paper gives the full angle to both
    paper = vector_method_angles(V, _idx(), "paper")[0, 0]
    proj = vector_method_angles(V, _idx(), "projected")[0, 0]
    full = np.degrees(np.arccos(np.cos(np.radians(40)) * np.cos(np.radians(15))))
    assert paper[0] == pytest.approx(full) and paper[1] == pytest.approx(full)
    assert proj[0] == pytest.approx(40, abs=1e-9)  # exact for R_y(beta) R_z(gamma)
    assert proj[1] == pytest.approx(np.degrees(np.arctan2(np.sin(np.radians(15)),
                                                          np.cos(np.radians(40)) * np.cos(np.radians(15)))))


def test_vector_methods_do_not_depend_on_the_world_frame():
    W = Rotation.random(random_state=3).as_matrix()
    a0 = vector_method_angles(torch.tensor(_hand_vectors(35, -7))[None], _idx(), "projected")
    a1 = vector_method_angles(torch.tensor(_hand_vectors(35, -7, W))[None], _idx(), "projected")
    torch.testing.assert_close(a0, a1, equal_nan=True)


def test_left_hand_mirror_reports_the_same_angles():
    V = _hand_vectors(25, 9, Rotation.random(random_state=4).as_matrix())
    for variant in ("paper", "projected"):
        right = vector_method_angles(torch.tensor(V)[None], _idx(1.0), variant)
        left = vector_method_angles(torch.tensor(V @ MIRROR.T)[None], _idx(-1.0), variant)
        torch.testing.assert_close(left, right, equal_nan=True)
    # orient-mat: mirrored marker frames keep x distal and z dorsal: R_left = M R_right M
    W = Rotation.random(random_state=5).as_matrix()
    Rp = W @ _euler(0, 3, 0)
    Rd = Rp @ _euler(25, 9, -6)
    R = torch.tensor(np.stack([Rp, Rp, Rd, Rd, Rp, Rp, Rd, Rd]))[None, None]  # (1, 1, 8, 3, 3)
    RL = torch.tensor(MIRROR) @ R @ torch.tensor(MIRROR)
    idx = LayoutIndices(np.array([0, 2]), np.array([1, 3]), np.array([0]), np.array([1]), 0, 0, 1.0)
    valid = torch.ones(1, 1, 8, dtype=torch.bool)
    sp = idx.seg_prox  # orient-mat takes each segment's proximal marker
    right, _ = orient_mat_angles(R[:, :, sp], valid[:, :, sp], idx)
    idx_l = LayoutIndices(np.array([0, 2]), np.array([1, 3]), np.array([0]), np.array([1]), 0, 0, -1.0)
    left, _ = orient_mat_angles(RL[:, :, sp], valid[:, :, sp], idx_l)
    np.testing.assert_allclose(right[0, 0].numpy(), [25, 9, -6], atol=1e-9)
    torch.testing.assert_close(left, right)


def _two_camera_rotations(noise_deg, seed):
    rng = np.random.default_rng(seed)
    out = []
    for c in range(3):
        Wc = Rotation.random(random_state=seed + c).as_matrix()  # each camera sees the hand differently
        Rp = Wc @ Rotation.from_rotvec(rng.normal(0, np.radians(noise_deg), 3)).as_matrix()
        Rd = Wc @ _euler(30, 5, 2) @ Rotation.from_rotvec(rng.normal(0, np.radians(noise_deg), 3)).as_matrix()
        out.append([Rp, Rd])
    return torch.tensor(np.array(out))[None]  # (1, C, 2, 3, 3)


@pytest.mark.parametrize("variant", ["mean", "rotavg", "median"])
def test_orient_mat_combines_cameras(variant):
    R = _two_camera_rotations(0.0, 7)
    idx = LayoutIndices(np.array([0, 1]), np.array([0, 1]), np.array([0]), np.array([1]), 0, 0, 1.0)
    valid = torch.ones(1, 3, 2, dtype=torch.bool)
    a, n = orient_mat_angles(R, valid, idx, variant)
    np.testing.assert_allclose(a[0, 0].numpy(), [30, 5, 2], atol=1e-9)  # independent of the camera
    assert n.item() == 3
    valid[0, 1, 1] = False
    valid[0, 2, 0] = False
    a, n = orient_mat_angles(R, valid, idx, variant)
    assert n.item() == 1 and np.allclose(a[0, 0].numpy(), [30, 5, 2])
    valid[0, 0, 0] = False
    a, n = orient_mat_angles(R, valid, idx, variant)
    assert n.item() == 0 and torch.isnan(a).all()


def test_rotation_average_is_a_rotation():
    A = torch.tensor(Rotation.random(4, random_state=1).as_matrix()).sum(0, keepdim=True)
    R = project_to_so3(A)
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64)[None])
    assert torch.linalg.det(R).item() == pytest.approx(1.0)


def test_signed_angle_sign_is_the_reference_axis():
    x, y, z = torch.eye(3, dtype=torch.float64)
    v = torch.tensor([np.cos(0.3), np.sin(0.3), 0.0], dtype=torch.float64)
    assert signed_vector_angle(x, v, z).item() == pytest.approx(0.3)
    assert signed_vector_angle(x, v, -z).item() == pytest.approx(-0.3)


def test_zero_reference_modes():
    a = torch.tensor([[np.nan, 5.0], [2.0, 6.0], [3.0, np.nan], [4.0, 9.0]])
    rel, first = zero_reference(a, "first")
    assert first.tolist() == [1, 0]
    torch.testing.assert_close(rel, torch.tensor([[np.nan, 0.0], [0.0, 1.0], [1.0, np.nan], [2.0, 4.0]]),
                               equal_nan=True)
    rel, _ = zero_reference(a, (1, 3))
    torch.testing.assert_close(rel[3], torch.tensor([1.0, 1.5]))
    assert zero_reference(a, "absolute")[0] is a
    with pytest.raises(ValueError):
        zero_reference(a, (2, 9))


def test_mean_marker_positions_and_x_axes_match_a_loop():
    """The pos / orient-x camera means (the engine's angle stage) against a plain loop over frames and cameras."""
    from tensorhand.angles import mean_marker_positions, mean_x_axes

    rng = np.random.default_rng(2)
    F, C, M = 3, 4, 5
    R_cam = torch.tensor(Rotation.random(C, random_state=3).as_matrix())
    T_cam = torch.tensor(rng.normal(0, 100, (C, 3)))
    t = torch.tensor(rng.normal(0, 50, (F, C, M, 3)))
    R = torch.tensor(Rotation.random(F * C * M, random_state=4).as_matrix()).reshape(F, C, M, 3, 3)
    valid = torch.tensor(rng.random((F, C, M)) > 0.4)
    valid[0, :, 0] = False  # a marker no camera counts: NaN
    P, n = mean_marker_positions(t, valid, R_cam, T_cam)
    X, nx = mean_x_axes(R, valid, R_cam)
    for f in range(F):
        for m in range(M):
            cams = [c for c in range(C) if valid[f, c, m]]
            assert n[f, m] == nx[f, m] == len(cams)
            if not cams:
                assert torch.isnan(P[f, m]).all() and torch.isnan(X[f, m]).all()
                continue
            p = np.mean([R_cam[c].numpy() @ t[f, c, m].numpy() - T_cam[c].numpy() for c in cams], 0)
            x = np.sum([R_cam[c].numpy() @ R[f, c, m, :, 0].numpy() for c in cams], 0)
            np.testing.assert_allclose(P[f, m].numpy(), p, atol=1e-9)
            np.testing.assert_allclose(X[f, m].numpy(), x / np.linalg.norm(x), atol=1e-12)


def test_orient_mat_relative_to_a_reference_rotation():
    """``J_ref``: each camera's J becomes J_refᵀ J — zero at the reference, scipy's angles of J_refᵀ J elsewhere."""
    W = Rotation.random(random_state=8).as_matrix()
    J_true = _euler(25, 9, -6)
    R = torch.tensor(np.stack([W, W @ J_true]))[None, None]  # (1, 1, 2, 3, 3): segments 0 -> 1
    idx = LayoutIndices(np.array([0, 1]), np.array([0, 1]), np.array([0]), np.array([1]), 0, 0, 1.0)
    valid = torch.ones(1, 1, 2, dtype=torch.bool)
    a, _ = orient_mat_angles(R, valid, idx, J_ref=torch.tensor(J_true)[None])
    np.testing.assert_allclose(a[0, 0].numpy(), 0.0, atol=1e-9)
    J_rest = _euler(15, 5, 0)
    a, _ = orient_mat_angles(R, valid, idx, J_ref=torch.tensor(J_rest)[None])
    expect = Rotation.from_matrix(J_rest.T @ J_true).as_euler("YZX", degrees=True)
    np.testing.assert_allclose(a[0, 0].numpy(), expect, atol=1e-9)


def test_orient_mat_gradcheck():
    W = Rotation.random(random_state=9).as_matrix()
    R = torch.tensor(np.stack([W, W @ _euler(20, 7, 4)]))[None, None].requires_grad_()
    idx = LayoutIndices(np.array([0, 1]), np.array([0, 1]), np.array([0]), np.array([1]), 0, 0, 1.0)
    valid = torch.ones(1, 1, 2, dtype=torch.bool)
    torch.autograd.gradcheck(lambda r: orient_mat_angles(r, valid, idx)[0], (R,))
