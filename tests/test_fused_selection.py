"""The fused-pose selection stage (engine.select_from_fused): what Algorithms 1 and 2 leave undecided."""

import warnings

import pytest
import torch

from tensorhand.engine import EngineOptions, run_engine
from tensorhand.evaluate import oracle_choice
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
    """A joint orient-mat measures only once the hand moves is zeroed on the fused fit's resting pose."""
    from tensorhand.engine import _zero_on_fused_rest
    from tensorhand.rest import rest_reference

    F = 90
    t = torch.arange(F, dtype=torch.float64)
    truth = torch.where(t < 20, torch.zeros_like(t), 1.0 * (t - 20))  # rest, then flexes 1 deg/frame
    absolute = (truth + 7.0)[:, None, None].repeat(1, 2, 3)  # the rest is at 7 deg absolute
    fused_abs = absolute.clone()
    om = absolute.clone()
    om[:30, 0] = float("nan")  # joint 0: orient-mat sees it only from frame 30 on (moving)
    n = torch.full((F, 2), 2)
    _, fused_rest = rest_reference(fused_abs, n[..., None])
    fused_rest.value_deg[1] = float("nan")  # joint 1: no fused rest -> orient-mat keeps its own window
    rel, first, info = _zero_on_fused_rest(om, n, fused_rest)
    assert torch.allclose(rel[30:, 0, 0], truth[30:])  # right despite no measurement at rest
    assert first[0, 0] == 0 and first[1, 0] == 0
    own, own_info = rest_reference(om, n[..., None])
    assert torch.allclose(rel[:, 1], own[:, 1], equal_nan=True)
    assert info.used[:, 0].any(0).all() and torch.equal(info.used[:, 1], own_info.used[:, 1])
