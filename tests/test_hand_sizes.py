"""Marker-size factors from a hand session (intercalib.hand_size_factors, board_refine.hand_marker_sizes)."""

import dataclasses

import numpy as np
import pytest
import torch

from tensorhand.intercalib import hand_size_factors
from tensorhand.io import Detections
from tensorhand.pipeline.board_refine import hand_marker_sizes
from tensorhand.synth import SimConfig, simulate_session


@pytest.fixture(scope="module")
def sim():
    return simulate_session(SimConfig(n_frames=40, seed=5, pixel_noise_px=0.2))


def _scaled_corners(corners: np.ndarray, cam: int, k: float) -> np.ndarray:
    """Camera ``cam`` sees every marker ``k`` times its printed side about its centre (in undistorted space
    this is what a corner bias does; the simulator's lens distortion makes the image-space scaling a close
    stand-in at these marker sizes)."""
    c = corners.copy()
    ctr = c[:, cam].mean(axis=-2, keepdims=True)  # NaN where not detected, and stays NaN
    c[:, cam] = ctr + k * (c[:, cam] - ctr)
    return c


def test_hand_sizes_recover_a_known_apparent_size(sim):
    """One camera's markers drawn 1.5 % larger, another's 1 % smaller: the factors come back within 0.2 % of
    what was imposed, the untouched cameras at 1 within 0.2 % (the simulator's truth: printed size, exact rig)."""
    k = {1: 1.015, 3: 0.99}
    c = np.asarray(sim.detections.corners, np.float64)
    for j, kj in k.items():
        c = _scaled_corners(c, j, kj)
    det = dataclasses.replace(sim.detections, corners=c.astype(np.float32))
    rig, rep = hand_marker_sizes(det, sim.rig, min_observations=50)
    names = list(det.camera_names)
    for j, n in enumerate(names):
        want = k.get(j, 1.0) * sim.rig.marker_size_mm
        got = rig.marker_size_of(n)
        assert rep["cameras"][n]["used"] == "hand" and rep["cameras"][n]["n"] >= 50
        assert abs(got / want - 1) < 2e-3, (n, got, want)


def test_a_camera_without_evidence_keeps_its_factor(sim):
    names = list(sim.detections.camera_names)
    cams = {n: dataclasses.replace(c, marker_size_mm=9.3) for n, c in sim.rig.cameras.items()}
    rig0 = dataclasses.replace(sim.rig, cameras=cams)
    rig, rep = hand_marker_sizes(sim.detections, rig0, min_observations=10 ** 6)
    assert all(rep["cameras"][n]["used"] == "rig" and rig.marker_size_of(n) == 9.3 for n in names)


def test_factors_are_scale_free_and_ignore_unregistered_cameras():
    """Pure geometry: points seen by three cameras; t of camera 0 solved at a side 2 % too small (t × 0.98)."""
    g = torch.Generator().manual_seed(0)
    F, M = 30, 6
    P = torch.randn(F, M, 3, generator=g, dtype=torch.float64) * 20 + torch.tensor([0.0, 0.0, 250.0])
    ang = torch.tensor([0.0, 0.6, -0.5], dtype=torch.float64)
    R = torch.stack([torch.linalg.matrix_exp(torch.tensor([[0, 0, a], [0, 0, 0], [-a, 0, 0]], dtype=torch.float64))
                     for a in ang.tolist()])  # camera→reference rotations about y
    T = torch.tensor([[0.0, 0, 0], [-140.0, 0, -30], [120.0, 0, -25]], dtype=torch.float64)
    # p_cam = Rᵀ (P + T)  (P_ref = R p − T)
    t = torch.einsum("cji,fcmj->fcmi", R, P[:, None] + T[None, :, None])
    t[:, 0] *= 0.98
    vis = torch.ones(F, 3, M, dtype=torch.bool)
    fac, n, _ = hand_size_factors(t, vis, R, T, torch.ones(3, dtype=torch.bool))
    torch.testing.assert_close(fac, torch.tensor([1 / 0.98, 1.0, 1.0], dtype=torch.float64), rtol=1e-9, atol=0)
    assert n.tolist() == [F * M] * 3
    fac2, n2, _ = hand_size_factors(t, vis, R, T, torch.tensor([True, True, False]))
    assert torch.isnan(fac2[2]) and n2[2] == 0
    torch.testing.assert_close(fac2[:2], fac[:2], rtol=1e-9, atol=0)  # two cameras still triangulate
