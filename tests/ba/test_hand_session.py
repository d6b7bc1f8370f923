"""Hand-session BA on a simulated multi-frame session where markers come and go (issue 10 item 8).

Truth (extrinsics, orient-mat angles from the true marker poses) comes from the
simulator (``tensorhand.synth``), never from the code under test.
"""

import dataclasses

import cv2
import numpy as np
import pytest

import tensorhand.ba as ba
import jax.numpy as jnp

from tensorhand.cli.refine import format_table
from tensorhand.io.rig import CameraModel, Rig
from tensorhand.synth import SimConfig, simulate_session

JOINT, DOF, HI = "index_PIPJ", 0, 20.0          # flex_ext limited to [-15, 20] deg; the truth goes to 52


def _perturbed(rig: Rig, rot_deg: float = 1.0, trans_mm: float = 3.0, seed: int = 1) -> Rig:
    """The rig with every non-reference camera moved (sizes untouched)."""
    rng = np.random.default_rng(seed)
    cams = {}
    for n, c in rig.cameras.items():
        R, T = c.R_to_ref, c.T_to_ref
        if n != rig.reference_camera:
            R = cv2.Rodrigues(rng.normal(scale=np.radians(rot_deg) / np.sqrt(3), size=3))[0] @ R
            T = T + rng.normal(scale=trans_mm / np.sqrt(3), size=3)
        cams[n] = CameraModel(n, c.K, c.dist, c.width, c.height, R, T, c.marker_size_mm)
    return Rig(rig.reference_camera, rig.marker_size_mm, cams)


def _limited_layout(layout):
    """The simulator's layout with one limit only: JOINT's flex_ext at [-15, HI]."""
    joints = tuple(dataclasses.replace(j, limits_deg={"flex_ext": (-15.0, HI)} if j.name == JOINT else {})
                   for j in layout.joints)
    return dataclasses.replace(layout, joints=joints)


def _angles(res, layout, marker_ids, F: int) -> np.ndarray:
    """(F, J, 3) orient-mat angles from the refined marker poses (NaN where a marker is unseen)."""
    M = len(marker_ids)
    R = np.full((F, M, 3, 3), np.nan)
    obj = res.meta["objects"].reshape(-1, 2)
    seen = res.meta["seen"].reshape(-1)
    R[obj[seen, 0], obj[seen, 1]] = res.R_obj.reshape(-1, 3, 3)[seen]
    idx = layout.indices(marker_ids)
    prx, dis = idx.seg_prox[idx.joint_prox], idx.seg_prox[idx.joint_dist]
    return np.asarray(ba.orient_mat_angles(jnp.asarray(R[:, prx]), jnp.asarray(R[:, dis]),
                                           layout.handedness_sign))


@pytest.fixture(scope="module")
def session():
    sim = simulate_session(SimConfig(n_frames=24, n_cameras=3, seed=3, ease_s=0.0))
    seen = np.isfinite(sim.detections.corners).all((-1, -2)).any(1)            # (F, M)
    assert (~seen).any() and (seen.any(0) & ~seen.all(0)).any()              # markers come and go
    start = _perturbed(sim.rig)
    free = ba.refine_hand_session(sim.detections, start)
    layout = _limited_layout(sim.layout)
    # from the true rig: the test is about the prior (the free run above shows the camera recovery)
    limited = ba.refine_hand_session(sim.detections, sim.rig, layout, joint_limits=True,
                                     joint_limit_weight=10.0, joint_limit_scale_deg=1.0)
    return sim, start, layout, free, limited


def _rig_error(rig: Rig, truth: Rig) -> tuple[float, float]:
    """Worst rotation (deg) and translation (mm) error of the non-reference cameras."""
    dr, dt = [], []
    for n, c in truth.cameras.items():
        if n == truth.reference_camera:
            continue
        r = rig.cameras[n]
        dR = c.R_to_ref.T @ r.R_to_ref
        dr.append(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
        dt.append(np.linalg.norm(r.T_to_ref - c.T_to_ref))
    return max(dr), max(dt)


def test_hand_ba_without_prior_converges_to_the_true_rig(session):
    sim, start, _, free, _ = session
    assert free.solution.success, free.solution.result
    assert _rig_error(start, sim.rig)[1] > 1.0                                # the start was off
    rot, trans = _rig_error(free.rig, sim.rig)
    assert rot < 0.05 and trans < 0.3, (rot, trans)
    rep = free.report["cameras"]
    assert [n for n, c in rep.items() if c["reference"]] == [sim.rig.reference_camera]
    assert all(c["status"] == "refined" for n, c in rep.items() if n != sim.rig.reference_camera)


def test_joint_limits_converge_and_move_out_of_limit_angles_inside(session):
    sim, _, layout, free, limited = session
    F = sim.detections.corners.shape[0]
    sol = limited.solution
    assert sol.success, sol.result
    assert np.isfinite(sol.theta).all() and np.isfinite(sol.xi).all()
    assert not limited.meta["seen"].all()                   # unobserved (frame, marker) objects took part
    k = [j.name for j in layout.joints].index(JOINT)
    truth = sim.truth["angles_orient_mat"][:, k, DOF]
    before = _angles(free, layout, sim.detections.marker_ids, F)[:, k, DOF]
    after = _angles(limited, layout, sim.detections.marker_ids, F)[:, k, DOF]
    both = np.isfinite(before) & np.isfinite(after)
    out = both & (before > HI + 1.0)
    assert out.sum() >= 5, before                           # the data put these frames outside the limit
    assert np.nanmedian(np.abs(before - truth)) < 1.0       # …where the truth is
    assert np.all(after[out] <= HI + 1.0), after[out]       # the prior moved them inside
    inside = both & (truth < HI - 5.0)
    assert np.max(np.abs(after[inside] - truth[inside])) < 2.0   # angles inside the limits stay right
    rot, trans = _rig_error(limited.rig, sim.rig)
    assert rot < 0.1 and trans < 0.5, (rot, trans)


def test_camera_calibrated_from_nothing_is_left_alone(session):
    sim, start, _, _, _ = session
    ref = sim.rig.reference_camera
    cams = {n: (c if n == ref else CameraModel(n, c.K, c.dist, c.width, c.height, None, None, None))
            for n, c in start.cameras.items()}
    only_ref = Rig(ref, start.marker_size_mm, cams)
    res = ba.refine_hand_session(sim.detections, only_ref)
    for n, c in res.rig.cameras.items():
        assert c.marker_size_mm == only_ref.cameras[n].marker_size_mm        # no size changed
        if n != ref:
            assert not c.has_extrinsics
            assert res.report["cameras"][n]["status"].startswith("left alone")
    assert res.report["reference_camera"] == ref
    assert any("no camera besides the reference" in w for w in res.report["warnings"])
    table = format_table(res.report).splitlines()
    assert [row.split()[0] for row in table if "(reference)" in row] == [ref]
    assert sum("left alone" in row for row in table) == len(cams) - 1
