import numpy as np
import pytest
import torch

from tensorhand.errors import InputError
from tensorhand.io.overrides import Override, load_overrides
from tensorhand.selection import (
    _across_cameras_dense, across_cameras_from_normals, apply_overrides, select_across_cameras, select_along_time,
    selection_report,
)


def _unit(v):
    v = torch.as_tensor(v, dtype=torch.float64)
    return v / v.norm(dim=-1, keepdim=True)


def test_algorithm1_picks_the_consistent_pair():
    true = _unit([0.0, 0.0, -1.0])
    F, C, M = 1, 3, 1
    N = torch.zeros(F, C, M, 2, 3, dtype=torch.float64)
    # each camera: one candidate near the truth, one mirrored elsewhere; the truth is at u = 1 for camera 1
    N[0, 0, 0] = torch.stack([_unit([0.05, 0, -1]), _unit([0.6, 0, -1])])
    N[0, 1, 0] = torch.stack([_unit([-0.5, 0.3, -1]), _unit([0, 0.04, -1])])
    N[0, 2, 0] = torch.stack([_unit([0.02, -0.03, -1]), _unit([0.2, -0.7, -1])])
    vis = torch.ones(F, C, M, dtype=torch.bool)
    ch = select_across_cameras(N, vis)
    assert ch.flatten().tolist() == [0, 1, 0]
    # seen by one registered camera only -> undecided
    reg = torch.tensor([True, False, False])
    assert select_across_cameras(N, vis, reg).flatten().tolist() == [-1, -1, -1]
    vis[0, 2, 0] = False
    assert select_across_cameras(N, vis).flatten().tolist() == [0, 1, -1]


def test_fused_algorithm1_matches_the_gram_matrix_form():
    # the kernel compiled under --compile (run eagerly here: same function) against select_across_cameras on
    # camera-frame normals, with unregistered cameras, NaN poses of visible entries and exact ties
    g = torch.Generator().manual_seed(3)
    F, C, M = 60, 5, 7
    normals = _unit(torch.randn(F, C, M, 2, 3, dtype=torch.float64, generator=g))
    vis = torch.rand(F, C, M, generator=g) < 0.6
    normals[~vis] = float("nan")
    normals[5, 1, 2] = float("nan")  # visible, but its pose failed
    vis[5, 1, 2] = True
    normals[7, :, 3, 1] = normals[7, :, 3, 0]  # both solutions identical: a tie, u = 0
    R_cam = torch.linalg.qr(torch.randn(C, 3, 3, dtype=torch.float64, generator=g))[0]
    reg = torch.tensor([True, True, False, True, True])
    want = select_across_cameras(torch.einsum("cij,fcmuj->fcmui", R_cam, normals), vis, reg)
    got = _across_cameras_dense(normals, R_cam, vis, reg)
    assert got.dtype == torch.int8 and got.shape == (F, C, M)
    assert torch.equal(got, want)
    assert (want >= 0).sum() > 100 and (want[:, 2] == -1).all() and (want[7, :, 3][vis[7, :, 3] & reg] == 0).all()
    assert torch.equal(across_cameras_from_normals(normals, R_cam, vis, reg), want)


def test_algorithm2_propagates_to_a_fixed_point():
    F = 100
    true = _unit(torch.stack([0.5 * torch.sin(torch.arange(F) / 30.0), torch.zeros(F), -torch.ones(F)], -1))
    wrong = _unit(true * torch.tensor([-1.0, 1.0, 1.0]) + torch.tensor([0.0, 0.5, 0.0]))
    # truth at u = 0 in even frames, u = 1 in odd ones
    N = torch.stack([true, wrong], 1)
    odd = torch.arange(F) % 2 == 1
    N[odd] = N[odd].flip(1)
    N = N[:, None, None]  # (F, 1, 1, 2, 3)
    vis = torch.ones(F, 1, 1, dtype=torch.bool)
    vis[40:45] = False  # a gap shorter than delta does not stop propagation
    choice = torch.full((F, 1, 1), -1, dtype=torch.int8)
    choice[3] = 1  # one decided frame (odd: truth is u = 1)
    out, it = select_along_time(N, vis, choice, delta=15)
    expect = odd.to(torch.int8)
    assert (out[vis] == expect[vis[:, 0, 0]]).all()
    assert (out[~vis] == -1).all()
    assert it >= (F - 3) // 15  # needed several sweeps


def test_algorithm2_leaves_isolated_tracks_undecided():
    N = _unit(torch.randn(50, 1, 2, 2, 3, dtype=torch.float64))
    vis = torch.ones(50, 1, 2, dtype=torch.bool)
    choice = torch.full((50, 1, 2), -1, dtype=torch.int8)
    choice[:, 0, 0] = 0  # marker 0 decided, marker 1 never
    out, _ = select_along_time(N, vis, choice)
    assert (out[:, 0, 1] == -1).all() and (out[:, 0, 0] == 0).all()


def test_overrides_and_report(tmp_path):
    p = tmp_path / "o.csv"
    p.write_text("camera,marker,first_frame,last_frame,u\ncamB,7,2,4,1\n")
    ov = load_overrides(p)
    assert ov == [Override("camB", 7, 2, 4, 1)]
    choice = torch.full((6, 2, 2), -1, dtype=torch.int8)
    vis = torch.ones(6, 2, 2, dtype=torch.bool)
    vis[3, 1, 1] = False
    new, mask = apply_overrides(choice, vis, ov, ["camA", "camB"], [3, 7])
    assert new[:, 1, 1].tolist() == [-1, -1, 1, -1, 1, -1] and int(mask.sum()) == 2
    decided_by = torch.where(new >= 0, 3, 0).to(torch.int8)
    rep = selection_report(vis, decided_by, ["camA", "camB"], [3, 7])
    assert rep["decided"]["override"] == 2 and rep["decided"]["undecided"] == int(vis.sum()) - 2
    r = [x for x in rep["undecided_ranges"] if x["camera"] == "camB" and x["marker"] == 7]
    assert [(x["first_frame"], x["last_frame"]) for x in r] == [(0, 1), (5, 5)]
    with pytest.raises(InputError, match="camera 'camC'"):
        apply_overrides(choice, vis, [Override("camC", 7, 0, 1, 0)], ["camA", "camB"], [3, 7])
    with pytest.raises(InputError, match="marker 9"):
        apply_overrides(choice, vis, [Override("camA", 9, 0, 1, 0)], ["camA", "camB"], [3, 7])


def test_bad_override_file(tmp_path):
    p = tmp_path / "o.csv"
    p.write_text("camera,marker,first,last,u\n")
    with pytest.raises(InputError, match="header"):
        load_overrides(p)
    p.write_text("camera,marker,first_frame,last_frame,u\ncamA,1,5,2,0\n")
    with pytest.raises(InputError, match=r"o\.csv:2"):
        load_overrides(p)


def test_select_from_predicted_picks_the_nearer_solution_and_abstains_when_unsure():
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    from tensorhand.selection import select_from_predicted

    g = torch.Generator().manual_seed(0)
    N = 64
    R_true = axis_angle_to_rotation_matrix(torch.randn(N, 3, generator=g, dtype=torch.float64))
    flip = axis_angle_to_rotation_matrix(torch.tensor([[0.0, 0.6, 0.0]], dtype=torch.float64)).expand(N, 3, 3)
    R_wrong = R_true @ flip  # the other solution, ~34 deg away
    u_true = torch.randint(0, 2, (N,), generator=g)
    R = torch.where(u_true[:, None, None, None] == 0, torch.stack([R_true, R_wrong], 1),
                    torch.stack([R_wrong, R_true], 1))
    noise = axis_angle_to_rotation_matrix(0.05 * torch.randn(N, 3, generator=g, dtype=torch.float64))
    pred = R_true @ noise  # a prediction ~3 deg off the truth
    ch = select_from_predicted(R, pred)
    assert torch.equal(ch.long(), u_true)
    pred[:5] = float("nan")  # no prediction
    pred[5] = R_true[5] @ axis_angle_to_rotation_matrix(torch.tensor([[0.0, 0.3, 0.0]], dtype=torch.float64))[0]
    pred[6] = R_true[6] @ axis_angle_to_rotation_matrix(torch.tensor([[2.0, 0.0, 0.0]], dtype=torch.float64))[0]
    ch = select_from_predicted(R, pred)
    assert (ch[:5] == -1).all()
    assert ch[5] == -1  # halfway between the two solutions: no margin
    assert ch[6] == -1  # both solutions far from the prediction
    assert torch.equal(ch[7:].long(), u_true[7:])
