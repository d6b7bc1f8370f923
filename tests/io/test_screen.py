"""screen_corners: corrupt entries injected into simulated detections are flagged, clean ones kept."""

import numpy as np
import pytest
import torch

from tensorhand.screen import REASONS, screen_corners, screen_report
from tensorhand.synth import SimConfig
from tensorhand.synth.session import simulate_session


@pytest.fixture(scope="module")
def sim():
    return simulate_session(SimConfig(n_frames=12, seed=3))


def _screen(corners, visible, rig, names, device="cpu"):
    cams = [rig.cameras[n] for n in names]
    W = torch.tensor([c.width for c in cams], device=device)
    H = torch.tensor([c.height for c in cams], device=device)
    return screen_corners(torch.as_tensor(corners, device=device), torch.as_tensor(visible, device=device), W, H)


def test_clean_simulated_detections_are_all_kept(sim, device):
    d = sim.detections
    s = _screen(d.corners, d.visible, sim.rig, d.camera_names, device)
    assert s.keep.device.type == device.type
    assert torch.equal(s.keep.cpu(), torch.as_tensor(d.visible))
    assert int(s.dropped.sum()) == 0 and screen_report(s, d.camera_names) == {}


def test_injected_corruptions_are_flagged_with_their_reason(sim):
    d = sim.detections
    c = d.corners.copy()
    vis = d.visible.copy()
    entries = np.argwhere(vis)
    rng = np.random.default_rng(0)
    picks = entries[rng.choice(len(entries), 6, replace=False)]
    (f0, j0, m0), (f1, j1, m1), (f2, j2, m2), (f3, j3, m3), (f4, j4, m4), (f5, j5, m5) = picks
    W = sim.rig.cameras[d.camera_names[j2]].width
    c[f0, j0, m0] = 1e30                                        # the "all corners 1e30"
    c[f1, j1, m1, 2] = np.nan                                   # partly NaN, passed as visible
    vis1 = vis.copy()
    c[f2, j2, m2, :, 0] += W + 5000                             # the whole quad far right of the image
    c[f3, j3, m3, 1] = c[f3, j3, m3, 0]                         # a repeated corner
    c[f4, j4, m4] = c[f4, j4, m4][[0, 2, 1, 3]] + [[0, 0], [0, 0], [3, 0], [0, 0]]  # a bow tie
    q = c[f5, j5, m5].astype(np.float64)
    c[f5, j5, m5, 1] = q.mean(0) - 0.2 * (q[1] - q.mean(0))     # TR pulled across the TL-BR diagonal: a reflex corner
    s = _screen(c, vis1, sim.rig, d.camera_names)
    truth = {(f0, j0, m0): "absurd", (f1, j1, m1): "nonfinite", (f2, j2, m2): "outside",
             (f3, j3, m3): "degenerate", (f4, j4, m4): ("degenerate", "nonconvex"), (f5, j5, m5): "nonconvex"}
    for (f, j, m), want in truth.items():
        got = REASONS[int(s.reason[f, j, m])]
        assert got in (want if isinstance(want, tuple) else (want,)), ((f, j, m), got, want)
        assert not s.keep[f, j, m]
    others = torch.as_tensor(vis1).clone()
    for f, j, m in truth:
        others[f, j, m] = False
    assert torch.equal(s.keep & others, others)  # nothing else dropped
    per_cam = np.zeros(len(d.camera_names), int)
    for _, j, _ in truth:
        per_cam[j] += 1
    assert s.dropped.tolist() == per_cam.tolist()
    assert sum(sum(v.values()) for v in screen_report(s, d.camera_names).values()) == 6
    assert s.counts[:, 0].sum() == int(others.sum())


def test_invisible_entries_are_neither_kept_nor_counted():
    c = torch.full((2, 1, 1, 4, 2), 1e30)
    vis = torch.zeros(2, 1, 1, dtype=torch.bool)
    s = screen_corners(c, vis, torch.tensor([640]), torch.tensor([480]))
    assert not s.keep.any() and int(s.counts.sum()) == 0 and (s.reason == 0).all()


def test_shapes_are_checked():
    from tensorhand.errors import ShapeError
    with pytest.raises(ShapeError, match="width"):
        screen_corners(torch.zeros(2, 3, 1, 4, 2), torch.ones(2, 3, 1, dtype=torch.bool), torch.tensor([1, 2]),
                       torch.tensor([1, 2, 3]))
