"""The robust resting reference (tensorhand.rest): window median of well-measured frames."""

import math

import pytest
import torch

from tensorhand.errors import ShapeError
from tensorhand.rest import rest_reference, rest_relative_rotations


def _series(F=200, S=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    rest = torch.randn(S, generator=g, dtype=torch.float64) * 20  # true absolute rest angles
    t = torch.arange(F, dtype=torch.float64)[:, None]
    motion = torch.where(t < 40, torch.zeros_like(t), 30 * torch.sin((t - 40) / 25))  # still for 40 frames
    noise = 0.3 * torch.randn(F, S, generator=g, dtype=torch.float64)
    return rest[None] + motion + noise, rest, motion


def test_window_median_ignores_a_wrong_first_frame():
    A, rest, motion = _series()
    A[0, 0] += 23.0  # the first frame of series 0 is 23 deg off (a head-on single-camera view)
    rel, info = rest_reference(A, window=15)
    assert torch.allclose(info.value_deg, rest, atol=0.4)
    err = rel - motion  # relative angles should follow the motion
    assert err[1:].abs().mean() < 0.5
    first_frame_zero = A - A[0][None]
    assert (first_frame_zero - motion)[:, 0].abs().mean() > 20  # the paper's zero carries the 23 deg
    assert info.first.tolist() == [0, 0, 0, 0] and info.last.tolist() == [14] * 4
    assert info.n_frames.tolist() == [15] * 4
    assert (info.spread_deg < 1.0).all()
    assert info.used.shape == A.shape and int(info.used.sum()) == 60


def test_prefers_frames_seen_by_two_cameras_when_they_come_early():
    A, rest, motion = _series(S=2)
    n = torch.ones(A.shape, dtype=torch.long)
    n[5:, :] = 2
    A[:5, 0] += 40.0  # the single-camera frames are wrong
    rel, info = rest_reference(A, n, window=10, min_cameras=2)
    assert info.first.tolist() == [5, 5] and info.last.tolist() == [14, 14]
    assert info.min_cameras.tolist() == [2, 2]
    assert abs(float(info.value_deg[0] - rest[0])) < 0.5


def test_falls_back_to_any_camera_when_two_cameras_come_late():
    A, rest, _ = _series(S=1)
    n = torch.ones(A.shape, dtype=torch.long)
    n[150:] = 2  # two cameras only once the hand moves
    rel, info = rest_reference(A, n, window=10, min_cameras=2, max_delay=30)
    assert info.first.tolist() == [0] and info.min_cameras.tolist() == [1]
    assert abs(float(info.value_deg[0] - rest[0])) < 0.5


def test_gaps_and_never_measured_series():
    A, rest, _ = _series(S=3)
    A[:20, 1] = float("nan")  # measured from frame 20 on
    A[21:200:7, 1] = float("nan")  # with gaps
    A[:, 2] = float("nan")  # never measured
    rel, info = rest_reference(A, window=15, max_span=45)
    assert info.first.tolist() == [0, 20, -1] and info.last[2] == -1
    assert info.n_frames[1] == 15 and info.last[1] <= 20 + 45
    assert math.isnan(float(info.value_deg[2])) and torch.isnan(rel[:, 2]).all()
    assert info.min_cameras[2] == 0


def test_multi_dim_series_and_per_joint_camera_counts():
    F, J = 60, 3
    A = torch.zeros(F, J, 3, dtype=torch.float64) + torch.arange(J * 3, dtype=torch.float64).reshape(J, 3)
    n = torch.full((F, J), 2)
    rel, info = rest_reference(A, n[..., None], window=5)
    assert info.value_deg.shape == (J, 3) and torch.equal(info.value_deg, A[0])
    assert torch.count_nonzero(rel) == 0


def test_span_limits_sparse_series():
    F = 300
    A = torch.full((F, 1), float("nan"), dtype=torch.float64)
    A[0, 0] = 1.0
    A[100:, 0] = 50.0  # measured once at rest, then only much later while moved
    _, info = rest_reference(A, window=15, max_span=45)
    assert info.n_frames.tolist() == [1] and info.value_deg.tolist() == [1.0]


def test_rejects_scalar_input():
    with pytest.raises(ShapeError):
        rest_reference(torch.tensor(1.0))
    with pytest.raises(ValueError):
        rest_reference(torch.zeros(3, 2), window=0)


def test_device_and_dtype(device, dtype):
    A, rest, _ = _series(S=2)
    rel, info = rest_reference(A.to(device=device, dtype=dtype), window=15)
    assert rel.device.type == torch.device(device).type and rel.dtype == dtype
    assert torch.allclose(info.value_deg.cpu().double(), rest, atol=0.5)


def test_zero_series_modes_agree_with_their_definitions():
    from tensorhand.rest import zero_series

    A, _, _ = _series(F=80, S=6)
    A = A.reshape(80, 2, 3)
    A[:3, 0, 0] = float("nan")
    n = torch.full((80, 2), 3)
    rel, first, info = zero_series(A, n, "first")
    assert info is None and first[0, 0] == 3 and torch.allclose(rel[3, 0, 0], torch.zeros((), dtype=A.dtype))
    rel, first, info = zero_series(A, n, "absolute")
    assert torch.allclose(rel, A, equal_nan=True) and (first == -1).all()
    rel, first, info = zero_series(A, n, "rest")
    assert info is not None and first[0, 0] == 3 and info.n_frames[0, 0] == 15
    assert torch.allclose(rel + info.value_deg[None], A, equal_nan=True)
    rel, first, info = zero_series(A, n, (10, 19))
    assert torch.allclose(rel[10:20].nanmean(0), torch.zeros(2, 3, dtype=A.dtype), atol=1e-12)


def test_rest_relative_rotations_remove_a_large_resting_rotation():
    """J = M_pᵀ B_rest B(θ) M_d: the angles of J_restᵀ J are θ (up to M_d), the Euler difference is not."""
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    from tensorhand.geometry.rotations import yzx_angles

    def R(aa):
        return axis_angle_to_rotation_matrix(torch.as_tensor(aa, dtype=torch.float64).reshape(-1, 3))

    def ry(b):
        return R(torch.stack([torch.zeros_like(b), b, torch.zeros_like(b)], -1))

    F = 80
    theta = torch.cat([torch.zeros(20), torch.linspace(0, 1.0, 60)]).double()  # flexion only, rad
    B = ry(theta)  # (F, 3, 3)
    B_rest = R([0.5, -0.4, 0.7])[0]  # a thumb-like resting rotation, ~55 deg
    M_p, M_d = R([0.0, 0.0, 0.0])[0], R([0.0, 0.0, 0.0])[0]
    J = (M_p.T @ B_rest @ B @ M_d)[:, None]  # (F, 1, 3, 3)
    rel, info = rest_relative_rotations(J, torch.full((F, 1), 2))
    assert torch.allclose(rel[:, 0, 0], torch.rad2deg(theta), atol=1e-9)
    assert rel[:, 0, 1:].abs().max() < 1e-9
    assert info.first.tolist() == [[0, 0, 0]] and info.n_frames.tolist() == [[15, 15, 15]]
    euler = torch.rad2deg(yzx_angles(J))[:, 0]
    assert (euler - euler[0] - torch.stack([torch.rad2deg(theta)] + [torch.zeros(F, dtype=torch.float64)] * 2,
                                         -1)).abs().max() > 5  # the paper's subtraction mixes the axes
    # left hand: rad_uln and self_rot flip sign, flexion does not
    rel_l, _ = rest_relative_rotations(J, None, handedness_sign=-1.0)
    assert torch.allclose(rel_l[..., 0], rel[..., 0]) and torch.allclose(rel_l[..., 1:], -rel[..., 1:])
    # never measured joint: NaN
    Jn = torch.cat([J, torch.full_like(J, float("nan"))], 1)
    rel_n, info_n = rest_relative_rotations(Jn, None)
    assert torch.isnan(rel_n[:, 1]).all() and torch.isnan(info_n.value_deg[1]).all()


def test_empty_session():
    rel, info = rest_reference(torch.zeros(0, 2, 3, dtype=torch.float64))
    assert rel.shape == (0, 2, 3) and (info.first == -1).all() and (info.last == -1).all()
    assert torch.isnan(info.value_deg).all()
