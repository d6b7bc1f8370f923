"""The fused-pose selection stage (engine.select_from_fused): what Algorithms 1 and 2 leave undecided."""

import warnings

import numpy as np
import pytest
import torch

from tensorhand.engine import EngineOptions, run_engine
from tensorhand.testing.evaluate import oracle_choice
from tensorhand.selection import STAGE_PREDICTED
from tensorhand.synth import SimConfig, simulate_session


@pytest.fixture(scope="module")
def runs():
    sim = simulate_session(SimConfig(n_frames=300, seed=0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        paper = run_engine(sim.detections, sim.rig, sim.layout, EngineOptions(fused_selection=False,
                                                                              methods=("orient_mat",)))
        ours = run_engine(sim.detections, sim.rig, sim.layout, EngineOptions(methods=("orient_mat",)))
    return sim, paper, ours


def test_predicted_stage_decides_what_the_paper_leaves_and_picks_the_true_solution(runs):
    sim, paper, ours = runs
    p, o = paper.session, ours.session
    und0 = p.visible & (p.choice < 0)
    assert int(und0.sum()) > 10, "the fixture must leave entries undecided after Algorithms 1 and 2"
    # what Algorithms 1 and 2 decided is unchanged
    dec0 = p.visible & (p.choice >= 0)
    assert torch.equal(o.choice[dec0], p.choice[dec0])
    pred = o.visible & (o.decided_by == STAGE_PREDICTED)
    assert int(pred.sum()) > 0
    oracle = oracle_choice(o, sim.truth["R_marker_cam"])
    assert torch.equal(o.choice[pred], oracle[pred])  # the truth's solution, every time
    newly = und0 & (o.choice >= 0)
    assert torch.equal(o.choice[newly], oracle[newly])
    assert ours.selection_report["undecided_fraction"] < 0.5 * paper.selection_report["undecided_fraction"]
    assert ours.selection_report["decided"]["predicted"] == int(pred.sum())


def test_orient_mat_takes_the_fused_resting_reference_where_fused_has_one():
    """A joint orient-mat measures only once the hand moves is zeroed on the fused fit's resting pose.

    Where the fused fit has a resting rotation, the angle kernel has already made orient-mat's angles relative
    to it (they pass through unchanged); elsewhere orient-mat keeps its own window and Euler difference.
    """
    from tensorhand.engine import _zero_on_fused_rest
    from tensorhand.rest import rest_reference

    F = 90
    t = torch.arange(F, dtype=torch.float64)
    truth = torch.where(t < 20, torch.zeros_like(t), 1.0 * (t - 20))  # rest, then flexes 1 deg/frame
    absolute = (truth + 7.0)[:, None, None].repeat(1, 2, 3)  # the rest is at 7 deg absolute
    om = absolute.clone()
    om[:, 0] = truth[:, None]  # joint 0: relative to the fused rest already (kernel), ...
    om[:30, 0] = float("nan")  # ... and seen by orient-mat only from frame 30 on (moving)
    n = torch.full((F, 2), 2)
    _, fused_rest = rest_reference(absolute, n[..., None])
    fused_rest.rotation = torch.eye(3, dtype=torch.float64).repeat(2, 1, 1)
    fused_rest.rotation[1] = float("nan")  # joint 1: no fused rest -> orient-mat keeps its own window
    rel, first, info = _zero_on_fused_rest(om, n, fused_rest)
    assert torch.allclose(rel[30:, 0, 0], truth[30:])  # right despite no measurement at rest
    assert first[0, 0] == 0 and first[1, 0] == 0
    own, own_info = rest_reference(om, n[..., None])
    assert torch.allclose(rel[:, 1], own[:, 1], equal_nan=True)
    assert torch.allclose(rel[:, 1, 0], truth)  # its own window: the Euler difference to its own rest
    assert info.used[:, 0].any(0).all() and torch.equal(info.used[:, 1], own_info.used[:, 1])


def test_orient_mat_on_the_fused_rest_is_the_rotation_relative_to_rest():
    """With the fused method present, orient-mat reports ``yzx(J_restᵀ J)`` per camera: against the true
    rotation relative to rest it is far better than the paper's Euler difference at a joint that rests far
    from the identity (the thumb's TMC joint), and no worse elsewhere."""
    from tensorhand.testing.evaluate import rest_relative_truth, truth_angles, angle_errors

    sim = simulate_session(SimConfig(n_frames=80, seed=4))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        both = run_engine(sim.detections, sim.rig, sim.layout, EngineOptions(methods=("fused", "orient_mat")))
        alone = run_engine(sim.detections, sim.rig, sim.layout, EngineOptions(methods=("orient_mat",)))
    assert "orient_mat" in both.selection_report["zero"] and "orient_mat" not in alone.selection_report["zero"]
    names = [j.name for j in sim.layout.joints]
    used = both.rest["orient_mat"].used.numpy()
    rel_truth = rest_relative_truth(sim.truth, sim.layout, used)
    e_rot = both.angle_tensors["orient_mat"].numpy() - rel_truth
    # the paper's zero on its own truth (Euler difference of the true marker angles) ...
    eul_truth = truth_angles(sim.truth, "orient_mat", "mean")
    e_own = angle_errors(alone.angle_tensors["orient_mat"].numpy(), eul_truth,
                         alone.zero_frames["orient_mat"].numpy(), alone.rest["orient_mat"].used.numpy())
    # ... is the same measurement, but as a measure of the rotation relative to rest it carries the
    # Euler-difference error: compare both against the rotation relative to rest
    e_eul = alone.angle_tensors["orient_mat"].numpy() - rest_relative_truth(
        sim.truth, sim.layout, alone.rest["orient_mat"].used.numpy())
    rms = lambda e: np.sqrt(np.nanmean(e ** 2, axis=0))  # noqa: E731  (J, 3)
    tmc = names.index("thumb_TMCJ")
    assert rms(e_eul)[tmc, :2].max() > 2.0 * rms(e_rot)[tmc, :2].max(), (rms(e_eul)[tmc], rms(e_rot)[tmc])
    assert np.nanmean(rms(e_rot)[:, :2]) < np.nanmean(rms(e_eul)[:, :2])
    assert np.nanmean(rms(e_rot)[:, :2]) < 1.5 * np.nanmean(rms(e_own)[:, :2])  # as precise as the paper's own
