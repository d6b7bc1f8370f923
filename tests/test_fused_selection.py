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
