"""A joint whose resting reference comes after the session's resting window is reported (not silently offset)."""

import dataclasses
import warnings

import numpy as np
import pytest
import torch

from tensorhand.engine import run_engine
from tensorhand.rest import late_rest_windows
from tensorhand.synth import SimConfig, simulate_session


def test_late_rest_windows_against_the_median_start():
    first = torch.tensor([[0, 0, 0], [0, 0, 0], [5, 5, 5], [0, 14, 15], [40, 40, -1], [-1, -1, -1]])
    late, start = late_rest_windows(first, window=15)
    assert start == 0  # the lower middle of the 14 measured starts
    assert late.tolist() == [[False] * 3, [False] * 3, [False] * 3, [False, False, True], [True, True, False],
                             [False] * 3]
    none, s = late_rest_windows(torch.full((2, 3), -1))
    assert s == -1 and not none.any()


@pytest.fixture(scope="module")
def sim():
    return simulate_session(SimConfig(n_frames=60, seed=2))


def _late_problems(res):
    return [m for _, m in res.problems if "resting reference" in m]


@pytest.mark.parametrize("hidden_until", [0, 20])
def test_a_joint_unseen_while_the_hand_rests_is_named(sim, hidden_until):
    """The distal segment of little_DIPJ (only that joint uses it; seen by 2 cameras in 26 of this session's
    frames 20-59) is hidden from every camera until frame ``hidden_until``: its resting window then starts at
    20 or later, after the others' (0–14), and the run names it; with nothing hidden, no joint is named."""
    layout = sim.layout
    joint = next(j for j in layout.joints if j.name == "little_DIPJ")
    seg = layout.segments[joint.distal]
    ids = sim.detections.marker_ids.tolist()
    corners = sim.detections.corners.copy()
    for m in (seg.proximal_marker, seg.distal_marker):
        corners[:hidden_until, :, ids.index(m)] = np.nan
    det = dataclasses.replace(sim.detections, corners=corners)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_engine(det, sim.rig, layout)
    msgs = _late_problems(res)
    if hidden_until == 0:
        assert msgs == []
    else:
        assert len(msgs) == 1 and msgs[0].startswith("joint little_DIPJ:") and "fused" in msgs[0]
        assert int(res.rest["fused"].first[[j.name for j in layout.joints].index("little_DIPJ"), 0]) >= hidden_until
        assert "resting reference" in " ".join(res.selection_report["warnings"])
