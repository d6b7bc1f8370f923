"""Ground truth of the simulator: rotation conventions, projection, and the sign conventions of SPEC §2/§4.6.

The physical checks (fingertip moves palmarly on flexion, toward the thumb on
radial deviation) look at marker *positions* only, so they do not reuse the
angle code they check.
"""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tensorhand.synth import SimConfig, orient_mat_angles, project_points, simulate_session
from tensorhand.synth.hand import joint_rotations, mirror_left

F = 13
RAMP = np.linspace(0.0, 60.0, F)


def _ids(sess, seg, which="proximal"):
    s = sess.layout.segments[seg]
    m = s.proximal_marker if which == "proximal" else s.distal_marker
    return list(sess.detections.marker_ids).index(m)


def _joint(sess, name):
    return [j.name for j in sess.layout.joints].index(name)


def _cfg(**kw):
    base = dict(n_frames=F, n_cameras=3, mounting_rot_deg=0.0, mounting_pos_mm=0.0, pixel_noise_px=0.0,
                dropout_prob=0.0, seed=3)
    base.update(kw)
    return SimConfig(**base)


def test_joint_rotations_match_scipy_intrinsic_yzx():
    a = np.random.default_rng(0).uniform(-80, 80, (50, 3))
    ref = Rotation.from_euler("YZX", a, degrees=True).as_matrix()
    np.testing.assert_allclose(joint_rotations(a), ref, atol=1e-12)
    # and R_y(b) R_z(g) R_x(a) explicitly
    b, g, al = np.deg2rad(a[0])
    Ry = Rotation.from_rotvec([0, b, 0]).as_matrix()
    Rz = Rotation.from_rotvec([0, 0, g]).as_matrix()
    Rx = Rotation.from_rotvec([al, 0, 0]).as_matrix()
    np.testing.assert_allclose(joint_rotations(a[0]), Ry @ Rz @ Rx, atol=1e-12)


def test_orient_mat_angles_invert_the_decomposition():
    rng = np.random.default_rng(1)
    a = np.column_stack([rng.uniform(-85, 85, 200), rng.uniform(-60, 60, 200), rng.uniform(-170, 170, 200)])
    R_prx = Rotation.random(200, random_state=2).as_matrix()
    R_dis = R_prx @ joint_rotations(a)
    np.testing.assert_allclose(orient_mat_angles(R_prx, R_dis), a, atol=1e-9)
    left = orient_mat_angles(R_prx, R_dis, -1.0)
    np.testing.assert_allclose(left, a * [1, -1, -1], atol=1e-9)


def test_project_points_matches_cv2():
    rng = np.random.default_rng(4)
    P = np.column_stack([rng.uniform(-300, 300, 500), rng.uniform(-200, 200, 500), rng.uniform(150, 400, 500)])
    K = np.array([[1790.0, 0, 2555.3], [0, 1791.0, 1441.2], [0, 0, 1]])
    d = np.array([-0.31, 0.105, 2e-4, -1e-4, 0.001])
    ref = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, d)[0][:, 0]
    np.testing.assert_allclose(project_points(P, K, d), ref, atol=1e-6)


def test_mirror_keeps_frames_right_handed():
    R = Rotation.random(20, random_state=5).as_matrix()
    p = np.random.default_rng(5).normal(size=(20, 3))
    Rm, pm = mirror_left(R, p)
    np.testing.assert_allclose(np.linalg.det(Rm), 1.0, atol=1e-12)
    S = np.diag([1.0, -1.0, 1.0])
    np.testing.assert_allclose(Rm, S @ R @ S, atol=1e-12)
    np.testing.assert_allclose(pm, p @ S, atol=1e-12)


@pytest.mark.parametrize("hand", ["right", "left"])
def test_pure_flexion_is_positive_and_moves_the_tip_palmarly(hand):
    ang = np.zeros((F, 3))
    ang[:, 0] = RAMP
    s = simulate_session(_cfg(handedness=hand), joint_angles_deg={"index_PIPJ": ang})
    t = s.truth
    j = _joint(s, "index_PIPJ")
    np.testing.assert_allclose(t["angles_orient_mat"][:, j], ang, atol=1e-9)
    np.testing.assert_allclose(t["joint_angles_kinematic"][:, j], ang, atol=1e-12)
    # the paper's pos / orient_x magnitude is the full 3-D angle: exact for a pure flexion
    np.testing.assert_allclose(t["angles_pos_paper"][:, j, 0], RAMP, atol=1e-7)
    np.testing.assert_allclose(t["angles_orient_x_paper"][:, j, 0], RAMP, atol=1e-7)
    assert np.all(t["angles_pos_projected"][1:, j, 0] > 0)
    np.testing.assert_allclose(t["angles_pos_projected"][:, j, 0], RAMP, atol=3.0)
    # every other joint stays at rest
    others = [k for k in range(len(s.layout.joints)) if k != j and s.layout.joints[k].name != "thumb_TMCJ"]
    np.testing.assert_allclose(t["angles_orient_mat"][:, others], 0.0, atol=1e-9)
    # physics: the DP2 tip marker goes palmarly (against the back-of-hand normal of MC2's marker)
    tip = t["p_marker"][:, _ids(s, "DP2", "distal")]
    dorsal = t["R_marker"][:, _ids(s, "MC2"), :, 2]
    h = np.einsum("fi,fi->f", tip - t["p_marker"][:, _ids(s, "MC2")], dorsal)
    assert np.all(np.diff(h) < 0)


@pytest.mark.parametrize("hand", ["right", "left"])
def test_radial_deviation_is_positive_and_moves_toward_the_thumb(hand):
    ang = np.zeros((F, 3))
    ang[:, 1] = np.linspace(0, 15, F)
    s = simulate_session(_cfg(handedness=hand), joint_angles_deg={"index_MCPJ": ang})
    t = s.truth
    j = _joint(s, "index_MCPJ")
    np.testing.assert_allclose(t["angles_orient_mat"][:, j], ang, atol=1e-9)
    assert np.all(t["angles_pos_paper"][1:, j, 1] > 0)
    assert np.all(t["angles_orient_x_projected"][1:, j, 1] > 0)
    # physics: the PP2 distal marker moves from the ring-finger side toward the index/thumb side
    p = t["p_marker"]
    radial = p[0, _ids(s, "MC2")] - p[0, _ids(s, "MC4")]
    move = p[:, _ids(s, "PP2", "distal")] - p[0, _ids(s, "PP2", "distal")]
    assert np.all(move[1:] @ radial > 0)
    # marker y points radially on a right hand, ulnarly on a left hand (SPEC §2)
    y = t["R_marker"][0, _ids(s, "MC3"), :, 1]
    assert np.sign(y @ radial) == (1 if hand == "right" else -1)
    np.testing.assert_allclose(np.linalg.det(t["R_marker"]), 1.0, atol=1e-9)


def test_left_hand_is_the_mirror_image_with_the_same_reported_angles():
    cfg = SimConfig(n_frames=40, n_cameras=3, seed=11, ease_s=0.2)
    r = simulate_session(cfg)
    l = simulate_session(cfg.replace(handedness="left"))
    for k in ("angles_orient_mat", "angles_pos_paper", "angles_pos_projected", "angles_orient_x_paper",
              "angles_orient_x_projected", "joint_angles_kinematic"):
        np.testing.assert_allclose(l.truth[k], r.truth[k], atol=1e-7, err_msg=k)
    assert l.layout.handedness == "left"
    # mirrored geometry: positions in the reference camera differ (different hand), not equal
    assert np.abs(l.truth["p_marker"] - r.truth["p_marker"]).max() > 5.0


def test_mounting_errors_are_small_and_fixed():
    cfg = SimConfig(n_frames=20, n_cameras=2, seed=2)
    ang = np.zeros((20, 3))
    ang[:, 0] = np.linspace(0, 50, 20)
    s = simulate_session(cfg, joint_angles_deg={"middle_PIPJ": ang})
    j = _joint(s, "middle_PIPJ")
    om = s.truth["angles_orient_mat"][:, j]
    assert np.abs(om[:, 0] - ang[:, 0]).max() < 8.0  # a few degrees from two 2° mountings
    assert np.abs(om[:, 0] - ang[:, 0]).max() > 0.01  # but not exact
    # the offset is (nearly) constant: the change of flexion follows the command
    np.testing.assert_allclose(om[:, 0] - om[0, 0], ang[:, 0], atol=0.5)
    ang_m = np.rad2deg(Rotation.from_matrix(s.truth["mounting_R"]).magnitude())
    assert 0.5 < np.sqrt(np.mean(ang_m ** 2)) < 4.0


def test_default_trajectories_start_at_rest_and_cover_the_ranges():
    s = simulate_session(SimConfig(n_frames=900, n_cameras=1, seed=0))
    k = s.truth["joint_angles_kinematic"]
    np.testing.assert_allclose(k[0], 0.0, atol=1e-12)
    names = [j.name for j in s.layout.joints]
    mcp = [names.index(f"{r}_MCPJ") for r in ("index", "middle", "ring", "little")]
    pip = [names.index(f"{r}_PIPJ") for r in ("index", "middle", "ring", "little")]
    assert k[:, mcp, 0].max() > 50 and k[:, mcp, 0].min() < 5
    assert k[:, pip, 0].max() > 60
    assert np.abs(k[:, mcp, 1]).max() > 8
    w = names.index("wrist")
    assert np.abs(k[:, w, 0]).max() > 20
    assert np.abs(k[:, :, 2]).max() > 2  # small self-rotations too
    assert np.abs(np.diff(k, axis=0)).max() < 6.0  # smooth: < 180 deg/s at 30 fps
