"""The engine against the simulator's ground truth, and its handling of bad input."""

import dataclasses
import warnings

import numpy as np
import pytest
import torch

from tensorhand.testing.demo import run_accuracy
from tensorhand.engine import _ANGLES_KERNEL, _UNDISTORT_KERNEL, EngineOptions, run_engine
from tensorhand.fused import _LM_KERNEL
from tensorhand.errors import InputError
from tensorhand.testing.evaluate import angle_errors, oracle_choice, selection_accuracy, truth_angles
from tensorhand.io import Detections
from tensorhand.pose import _POSE_KERNEL
from tensorhand.selection import _ACROSS_KERNEL
from tensorhand.synth import SimConfig, simulate_session


@pytest.fixture(scope="module")
def accuracy():
    # the setting: 5 cameras, 9 mm markers ~250 mm away, 5K frames, 0.3 px noise; board intercalibration
    return run_accuracy(SimConfig(n_frames=240, seed=3), extrinsics="board", board_frames=150)


def _row(rep, method, variant, dof):
    return next(r for r in rep["rmse"] if (r["method"], r["variant"], r["dof"]) == (method, variant, dof))


def test_orient_mat_accuracy_and_oracle_gap(accuracy):
    r = _row(accuracy, "orient_mat", "mean", "flex_ext")
    assert r["rmse_deg"] <= 2.5
    assert r["rmse_deg"] - r["oracle_rmse_deg"] <= 0.6


def test_selection_quality(accuracy):
    s = accuracy["selection"]
    assert s["undecided_fraction"] < 0.02
    assert s["separated_decided"] > 1000 and s["accuracy"] >= 0.99


def test_intercalibration_from_the_board_is_close_to_the_truth(accuracy):
    for name, e in accuracy["intercalibration"]["errors"].items():
        assert e["rotation_deg"] < 0.5 and e["translation_mm"] < 3.0, name
        assert abs(e["marker_size_mm"] - 9.0) < 0.1, name


def test_orient_x_projected_beats_paper_at_2dof_joints(accuracy):
    # the paper's Eq. 3 mixes the DOFs of 2-DOF joints; projecting first separates them
    assert _row(accuracy, "orient_x", "projected", "rad_uln")["rmse_deg"] < \
        _row(accuracy, "orient_x", "paper", "rad_uln")["rmse_deg"]


@pytest.mark.parametrize("hand", ["right", "left"])
def test_sign_conventions_on_a_known_motion(hand):
    """Pure index MCP flexion then radial deviation: reported positive for both hands."""
    F = 60
    beta = np.r_[np.linspace(0, 40, 30), np.full(30, 40.0)]
    gamma = np.r_[np.zeros(30), np.linspace(0, 12, 30)]
    traj = {"index_MCPJ": np.stack([beta, gamma, np.zeros(F)], -1)}
    sim = simulate_session(SimConfig(n_frames=F, handedness=hand, seed=1, motion_scale=0.0,
                                     global_motion_mm=0.0, global_motion_deg=0.0), joint_angles_deg=traj)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # the motion starts at frame 0 (no resting period to take a median over): zero on the first frame
        res = run_engine(sim.detections, sim.rig, sim.layout, EngineOptions(zero="first"))
    j = [x.name for x in sim.layout.joints].index("index_MCPJ")
    om = res.angle_tensors["orient_mat"][:, j].numpy()
    assert np.nanmean(om[25:30, 0]) > 30  # flexion positive
    assert np.nanmean(om[55:, 1]) > 8  # radial deviation positive
    assert abs(np.nanmean(om[25:30, 1])) < 3  # and the DOFs do not leak
    px = res.angle_tensors["orient_x"][:, j].numpy()
    assert np.nanmean(px[25:30, 0]) > 30


def test_engine_result_matches_truth_table_layout():
    sim = simulate_session(SimConfig(n_frames=40, seed=2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_engine(sim.detections, sim.rig, sim.layout, EngineOptions(zero="absolute"))
    df = res.angles
    assert list(df.columns) == ["frame", "time_s", "joint", "dof", "method", "variant", "angle_deg", "n_cameras"]
    n_vec = sum(len(j.dofs) for j in sim.layout.joints)
    n_om = n_vec + sum("self_rot" not in j.dofs for j in sim.layout.joints)
    assert len(df) == 40 * (2 * n_vec + 2 * n_om)  # fused reports all three DOFs, like orient_mat
    assert set(df["method"].unique()) == {"pos", "orient_x", "orient_mat", "fused"}
    # absolute orient-mat and fused angles agree with the truth of the marker rotations
    for m in ("orient_mat", "fused"):
        e = angle_errors(res.angle_tensors[m].numpy(), truth_angles(sim.truth, m, "mean"), None)
        assert np.sqrt(np.nanmean(e[..., 0] ** 2)) < 2.5, m


def test_oracle_choice_is_at_least_as_good_as_the_selection():
    sim = simulate_session(SimConfig(n_frames=30, seed=4))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_engine(sim.detections, sim.rig, sim.layout)
    oc = oracle_choice(res.session, sim.truth["R_marker_cam"])
    acc = selection_accuracy(res.session, oc)
    assert acc["separated_decided"] > 0 and 0.95 <= acc["accuracy"] <= 1.0
    same = selection_accuracy(dataclasses.replace(res.session, choice=oc), oc)
    assert same["accuracy"] == 1.0


# ----------------------------------------------------------------------------- bad input

@pytest.fixture(scope="module")
def small():
    return simulate_session(SimConfig(n_frames=12, n_cameras=3, seed=5))


def _det(sim, **kw):
    d = sim.detections
    args = dict(corners=d.corners, marker_ids=d.marker_ids, camera_names=d.camera_names, fps=d.fps)
    args.update(kw)
    return Detections(**args)


def test_unknown_camera_name(small):
    det = _det(small, camera_names=["cam0", "camX", "cam2"])
    with pytest.raises(InputError, match=r"camera\(s\) \['camX'\].*not in the rig"):
        run_engine(det, small.rig, small.layout)


def test_missing_reference_camera(small):
    ref = small.rig.reference_camera
    keep = [i for i, n in enumerate(small.detections.camera_names) if n != ref]
    det = _det(small, corners=small.detections.corners[:, keep],
               camera_names=[small.detections.camera_names[i] for i in keep])
    with pytest.raises(InputError, match=f"reference camera '{ref}' has no detections"):
        run_engine(det, small.rig, small.layout)


def test_all_nan_camera_warns_and_is_ignored(small):
    c = small.detections.corners.copy()
    c[:, 0] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # returned as data (EngineResult.problems), not warned
        res = run_engine(_det(small, corners=c), small.rig, small.layout)
    assert any(cam == "cam0" and "camera 'cam0' detected no marker" in m for cam, m in res.problems)
    assert (res.session.choice[:, 0] == -1).all()
    assert np.isfinite(res.angles["angle_deg"]).any()


def test_marker_ids_not_in_layout_warn_and_missing_ids_give_nan(small):
    ids = small.detections.marker_ids.copy()
    ids[[22, 23]] = [100, 101]  # MC4's markers replaced by unknown IDs
    res = run_engine(_det(small, marker_ids=ids), small.rig, small.layout)
    msgs = " ".join(m for cam, m in res.problems if cam is None)  # marker IDs concern no single camera
    assert "[100, 101]" in msgs and "not in layout" in msgs and "[22, 23]" in msgs
    # CS_hand needs MC4: the vector methods are not measurable (NaN, not 0), orient_mat still is
    assert torch.isnan(res.angle_tensors["pos"]).all() and torch.isnan(res.angle_tensors["orient_x"]).all()
    ring = [j.name for j in small.layout.joints].index("index_PIPJ")
    assert torch.isfinite(res.angle_tensors["orient_mat"][:, ring]).any()


def test_unknown_method_and_variant(small):
    with pytest.raises(InputError, match="unknown method 'angles'"):
        run_engine(small.detections, small.rig, small.layout, EngineOptions(methods=("angles",)))
    with pytest.raises(InputError, match="unknown variant pos=fancy"):
        run_engine(small.detections, small.rig, small.layout, EngineOptions(variants={"pos": "fancy"}))


@pytest.mark.xfail(strict=True, raises=AssertionError, reason=(
    "engine gap: nothing decides the solution of a camera without extrinsics (Algorithm 1 and the fused "
    "prediction need its extrinsics, Algorithm 2 a decided entry of the same camera), so orient_mat never uses "
    "it (the engine's message says so; 12 simulated frames, 3 cameras: 0 of cam2's entries decided); a cue "
    "within the camera — each segment's two markers must agree with its offset — could seed Algorithm 2"))
def test_camera_without_extrinsics_still_feeds_orient_mat(small):
    """In the frames only the camera without extrinsics sees the hand, orient_mat comes from it: finite and
    equal to the simulated truth (the marker rotations) within the noise."""
    names = small.detections.camera_names
    cam = next(n for n in names if n != small.rig.reference_camera)
    j = names.index(cam)
    cams = dict(small.rig.cameras)
    cams[cam] = dataclasses.replace(cams[cam], R_to_ref=None, T_to_ref=None)
    rig = dataclasses.replace(small.rig, cameras=cams)
    c = small.detections.corners.copy()
    alone = slice(6, None)
    c[alone, [k for k in range(len(names)) if k != j]] = np.nan  # frames 6..: only `cam` sees the markers
    res = run_engine(_det(small, corners=c), rig, small.layout, EngineOptions(zero="absolute"))
    assert any(c_ == cam and "has no extrinsics" in m for c_, m in res.problems)
    om = res.angle_tensors["orient_mat"].numpy()[alone]
    e = angle_errors(om, truth_angles(small.truth, "orient_mat", "mean")[alone], None)
    measured = np.isfinite(small.truth["angles_orient_mat"][alone]) & ~np.isnan(e)
    assert measured[..., 0].mean() > 0.2  # with its extrinsics: 35 % of them, 0.37 deg RMSE
    assert np.sqrt(np.nanmean(e[..., 0] ** 2)) < 2.5


@pytest.mark.cuda
def test_cuda_engine_matches_cpu(small):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a = run_engine(small.detections, small.rig, small.layout)
        b = run_engine(small.detections, small.rig, small.layout, EngineOptions(device="cuda"))
    assert torch.equal(a.session.choice, b.session.choice.cpu())
    for m in a.angle_tensors:
        torch.testing.assert_close(b.angle_tensors[m].cpu(), a.angle_tensors[m], equal_nan=True, atol=1e-8, rtol=0)


def test_compiled_engine_matches_eager(small):
    """``compile=True`` (torch.compile of the pose, Algorithm 1 and angle kernels) = the eager engine."""
    det, rig, layout = small.detections, small.rig, small.layout
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        eager = run_engine(det, rig, layout, EngineOptions())
        fused = run_engine(det, rig, layout, EngineOptions(compile=True))
    # the kernels really ran compiled (a failed compilation warns once, then falls back to eager silently)
    assert not any(str(w.message).startswith("torch.compile of") for w in caught)
    assert not any(k._failed for k in (_POSE_KERNEL, _ACROSS_KERNEL, _ANGLES_KERNEL, _LM_KERNEL, _UNDISTORT_KERNEL))
    assert torch.equal(eager.session.choice, fused.session.choice)
    assert torch.equal(eager.session.decided_by, fused.session.decided_by)
    for m, a in eager.angle_tensors.items():
        b = fused.angle_tensors[m]
        assert torch.equal(torch.isnan(a), torch.isnan(b)), m
        assert float((a - b).nan_to_num().abs().max()) < 1e-8, m
        assert torch.equal(eager.n_cameras[m], fused.n_cameras[m]), m
    P, Q = eager.session.poses, fused.session.poses
    assert torch.equal(P.visible, Q.visible)
    torch.testing.assert_close(Q.R, P.R, rtol=0, atol=1e-10, equal_nan=True)
    torch.testing.assert_close(Q.t, P.t, rtol=0, atol=1e-8, equal_nan=True)
