"""The fused method's segment frame: proximal marker vs the midpoint of both markers (issue 9)."""

import dataclasses
import warnings

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from tensorhand.engine import EngineOptions, run_engine
from tensorhand.errors import InputError
from tensorhand.segment_frame import apply_segment_frame, joint_rotation_to_proximal, midpoint_correction
from tensorhand.synth import SimConfig, simulate_session
from tensorhand.testing.evaluate import rest_relative_truth
from tensorhand.testing.evaluate_video import true_segment_frames


def _rot_err_deg(A, B):
    tr = (torch.as_tensor(A, dtype=torch.float64) * torch.as_tensor(B, dtype=torch.float64)).sum((-1, -2))
    return torch.rad2deg(torch.arccos(((tr - 1) / 2).clamp(-1, 1)))


def test_midpoint_is_the_half_rotation():
    r = Rotation.random(64, random_state=0)  # any angle up to 180 deg
    rv = r.as_rotvec()
    rv[np.linalg.norm(rv, axis=-1) > np.deg2rad(175)] *= 0.9  # the half rotation is ambiguous at exactly 180
    r = Rotation.from_rotvec(rv)
    D = midpoint_correction(torch.tensor(r.as_matrix()))
    ref = Rotation.from_rotvec(0.5 * r.as_rotvec()).as_matrix()  # SciPy, independent of the quaternion form
    assert D.dtype == torch.float64
    assert float((D - torch.tensor(ref)).abs().max()) < 1e-12
    assert float((D @ D - torch.tensor(r.as_matrix())).abs().max()) < 1e-12  # D² = R_off


def test_nominal_orientation_and_missing_offsets():
    rn = Rotation.from_euler("z", [[30.0], [-50.0]], degrees=True)
    err = Rotation.from_rotvec([[0.02, -0.01, 0.03], [0.0, 0.04, -0.02]])
    R_off = torch.tensor((err * rn).as_matrix())  # distal marker nominally turned, with a small error
    D = midpoint_correction(R_off, torch.tensor(rn.as_matrix()))
    ref = Rotation.from_rotvec(0.5 * err.as_rotvec()).as_matrix()
    assert float((D - torch.tensor(ref)).abs().max()) < 1e-12
    assert float((midpoint_correction(torch.tensor(rn.as_matrix()), torch.tensor(rn.as_matrix()))
                  - torch.eye(3)).abs().max()) < 1e-12  # at the nominal orientation: the proximal frame
    nan = torch.full((1, 3, 3), float("nan"), dtype=torch.float64)
    assert torch.equal(midpoint_correction(nan), torch.eye(3, dtype=torch.float64)[None])
    with pytest.raises(Exception):
        midpoint_correction(torch.eye(3))  # (3, 3): not (S, 3, 3)


def test_joint_rotation_round_trip():
    S, F = 5, 7
    R = torch.tensor(Rotation.random(F * S, random_state=2).as_matrix()).reshape(F, S, 3, 3)
    D = midpoint_correction(torch.tensor(Rotation.random(S, random_state=3).as_matrix()))
    jp, jd = torch.tensor([0, 1, 2, 0]), torch.tensor([1, 2, 3, 4])
    Rm = apply_segment_frame(R, D)
    J_mid = Rm[:, jp].transpose(-1, -2) @ Rm[:, jd]
    J_prox = R[:, jp].transpose(-1, -2) @ R[:, jd]
    assert float((joint_rotation_to_proximal(J_mid, D, jp, jd) - J_prox).abs().max()) < 1e-12


def test_midpoint_correction_gradcheck():
    w = torch.tensor([[0.3, -0.2, 0.5], [0.01, 0.02, -0.03], [1.5, 0.4, -0.9]], dtype=torch.float64,
                     requires_grad=True)

    def f(w):
        from kornia.geometry.conversions import axis_angle_to_rotation_matrix
        return midpoint_correction(axis_angle_to_rotation_matrix(w))

    assert torch.autograd.gradcheck(f, (w,), eps=1e-6, atol=1e-7)


def test_midpoint_averages_independent_mounting_errors():
    """Two markers glued on one bone with independent random mounting rotations: the midpoint frame is
    nearer the bone frame than the proximal marker's (RMS ratio about 1/√2), judged against the bones."""
    n = 4000
    B = Rotation.random(n, random_state=4)

    def mount(seed):
        v = np.random.default_rng(seed).normal(0.0, np.deg2rad(2.0) / np.sqrt(3), (n, 3))
        return Rotation.from_rotvec(v)
    Rp, Rd = B * mount(5), B * mount(6)
    R = torch.tensor(np.stack([Rp.as_matrix(), Rd.as_matrix()], 1))  # (n, 2, 3, 3): one segment per row
    R_off = R[:, 0].transpose(-1, -2) @ R[:, 1]
    Rm = R[:, 0] @ midpoint_correction(R_off)
    e_prox = _rot_err_deg(R[:, 0], torch.tensor(B.as_matrix()))
    e_mid = _rot_err_deg(Rm, torch.tensor(B.as_matrix()))
    ratio = float(torch.sqrt((e_mid ** 2).mean() / (e_prox ** 2).mean()))
    assert 0.65 < ratio < 0.77
    # the evaluation's own (SciPy) definition of the truth side agrees with the engine's
    Rt = true_segment_frames(R.numpy(), np.array([0]), np.array([1]), "midpoint")  # n frames, 2 markers
    assert float(np.abs(Rt[:, 0] - Rm.numpy()).max()) < 1e-12
    assert np.array_equal(Rt[:, 1], R.numpy()[:, 1])
    assert np.array_equal(true_segment_frames(R.numpy(), np.array([0]), np.array([1]), "proximal"), R.numpy())


@pytest.fixture(scope="module")
def runs():
    """A clean simulated session with large mounting errors (4 deg RMS), engine run with both frames."""
    cfg = SimConfig(n_frames=40, seed=5, mounting_rot_deg=4.0)
    sim = simulate_session(cfg)
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for f in ("proximal", "midpoint"):
            out[f] = run_engine(sim.detections, sim.rig, sim.layout, EngineOptions(segment_frame=f))
    return sim, out


def _relative_truth(sim, res, frame):
    """The true joint rotations between ``frame`` segment frames (``bone``: the bones' own; else the markers'
    by :func:`true_segment_frames`) relative to their mean over the engine's resting frames, as YZX angles."""
    idx = sim.layout.indices([int(m) for m in sim.truth["marker_ids"]])
    if frame == "bone":
        R = np.array(sim.truth["R_marker"], np.float64)
        R[:, idx.seg_prox] = sim.truth["R_segment"]
    else:
        R = true_segment_frames(sim.truth["R_marker"], idx.seg_prox, idx.seg_dist, frame)
    return rest_relative_truth({**sim.truth, "R_marker": R}, sim.layout, res.rest["fused"].used.numpy())


def test_midpoint_frame_is_closer_to_the_bones_end_to_end(runs):
    sim, out = runs
    rms = {}
    for f, res in out.items():
        e = res.angle_tensors["fused"].numpy() - _relative_truth(sim, res, "bone")
        rms[f] = np.sqrt(np.nanmean(e ** 2, axis=(0, 1)))  # (3,) flex_ext, rad_uln, self_rot
    # a segment frame's tilt moves flexion into rad_uln and self_rot: their joint error (per seed either one
    # may go either way — the midpoint of two independent errors is smaller on average, not always)
    tilt = {f: float(np.hypot(r[1], r[2])) for f, r in rms.items()}
    assert tilt["midpoint"] < 0.85 * tilt["proximal"]
    assert rms["midpoint"][0] < rms["proximal"][0] + 0.1  # flex_ext hardly depends on the tilt
    # each result against its own definition on the true marker poses: both measure what they define
    for f, res in out.items():
        own = _relative_truth(sim, res, f)
        assert np.sqrt(np.nanmean((res.angle_tensors["fused"].numpy() - own) ** 2)) < 0.6


def test_orient_mat_and_the_report(runs):
    sim, out = runs
    a, b = out["proximal"], out["midpoint"]
    # orient_mat is zeroed on the fused resting rotation mapped back to the proximal markers' frames: unchanged
    assert torch.allclose(a.angle_tensors["orient_mat"], b.angle_tensors["orient_mat"], atol=1e-6, equal_nan=True)
    assert b.selection_report["fused_segment_frame"] == "midpoint"
    assert a.selection_report["fused_segment_frame"] == "proximal"


def test_unknown_segment_frame_is_an_input_error(runs):
    sim, _ = runs
    with pytest.raises(InputError, match="segment_frame"):
        run_engine(sim.detections, sim.rig, sim.layout, dataclasses.replace(EngineOptions(), segment_frame="bone"))
