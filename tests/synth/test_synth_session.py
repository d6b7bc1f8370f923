"""Simulated sessions: determinism, shapes, visibility rules, exact reprojection, coverage, board, files."""

import json

import cv2
import numpy as np
import pandas as pd
import pytest

from tensorhand.board import R_BOARD_MARKER, BoardSpec
from tensorhand.io import load_detections, load_rig
from tensorhand.synth import (SimConfig, marker_corners_local, simulate_board_session, simulate_session,
                              write_session)


@pytest.fixture(scope="module")
def sess():
    return simulate_session(SimConfig(n_frames=60, seed=7))


@pytest.fixture(scope="module")
def clean():
    """Noise- and dropout-free, for exact checks."""
    return simulate_session(SimConfig(n_frames=8, seed=5, pixel_noise_px=0.0, dropout_prob=0.0))


def _cam_points(sess, j, P_ref):
    """RCS points → camera j by inverting SPEC Eq. 2 (P_ref = R p_cam − T)."""
    cam = sess.rig_true.cameras[sess.detections.camera_names[j]]
    return (P_ref + cam.T_to_ref) @ cam.R_to_ref


def test_same_seed_same_session_other_seed_differs():
    cfg = SimConfig(n_frames=10, n_cameras=3, seed=1)
    a, b = simulate_session(cfg), simulate_session(cfg)
    np.testing.assert_array_equal(a.detections.corners, b.detections.corners)
    for k, v in a.truth.items():
        np.testing.assert_array_equal(np.asarray(v), np.asarray(b.truth[k]), err_msg=k)
    c = simulate_session(cfg.replace(seed=2))
    assert not np.allclose(np.nan_to_num(a.detections.corners), np.nan_to_num(c.detections.corners))


def test_shapes_dtypes_names(sess):
    det, t = sess.detections, sess.truth
    F, C, M = 60, 5, 40
    assert det.corners.shape == (F, C, M, 4, 2) and det.corners.dtype == np.float32
    assert list(det.marker_ids) == sess.layout.marker_ids
    assert det.camera_names == [f"cam{j}" for j in range(C)]
    assert det.fps == 30.0
    assert sess.rig.reference_camera == "cam2" and sess.layout.name == "right_hand"
    assert t["R_marker"].shape == (F, M, 3, 3) and t["p_marker"].shape == (F, M, 3)
    assert t["R_marker_cam"].shape == (F, C, M, 3, 3) and t["visible"].shape == (F, C, M)
    J = len(sess.layout.joints)
    assert t["joint_angles_kinematic"].shape == (F, J, 3) and t["angles_orient_mat"].shape == (F, J, 3)
    for k in ("angles_pos_paper", "angles_pos_projected", "angles_orient_x_paper", "angles_orient_x_projected"):
        assert t[k].shape == (F, J, 2), k
        assert np.isfinite(t[k]).all(), k


def test_visible_entries_finite_others_nan(sess):
    c = sess.detections.corners
    vis = sess.truth["visible"]
    assert np.isfinite(c[vis]).all()
    assert np.isnan(c[~vis]).all()
    np.testing.assert_array_equal(sess.detections.visible, vis)


def test_extrinsics_follow_spec_eq2(sess):
    t = sess.truth
    rig = sess.rig
    for j, n in enumerate(sess.detections.camera_names):
        cam = rig.cameras[n]
        R_ref = np.einsum("ij,fmjk->fmik", cam.R_to_ref, t["R_marker_cam"][:, j].astype(np.float64))
        np.testing.assert_allclose(R_ref, t["R_marker"], atol=1e-5)
        p_ref = t["t_marker_cam"][:, j].astype(np.float64) @ cam.R_to_ref.T - cam.T_to_ref
        np.testing.assert_allclose(p_ref, t["p_marker"], atol=1e-3)
    ref = rig.cameras[rig.reference_camera]
    np.testing.assert_allclose(ref.R_to_ref, np.eye(3))
    np.testing.assert_allclose(ref.T_to_ref, 0)
    # cameras sit about camera_distance_mm from the hand and ~70 deg apart at the ends
    centres = np.stack([-c.T_to_ref for c in rig.cameras.values()])  # camera centre in the RCS
    hand = t["p_marker"][0].mean(0)
    d = np.linalg.norm(centres - hand, axis=1)
    assert np.all((d > 200) & (d < 320))


def test_noiseless_corners_reproject_from_the_truth(clean):
    t, det = clean.truth, clean.detections
    local = marker_corners_local(clean.config.marker_size_mm)
    P = t["p_marker"][:, :, None] + np.einsum("fmij,kj->fmki", t["R_marker"], local)  # RCS corners
    for j, n in enumerate(det.camera_names):
        cam = clean.rig_true.cameras[n]
        vis = t["visible"][:, j]
        pc = _cam_points(clean, j, P[vis].reshape(-1, 3))
        uv = cv2.projectPoints(pc, np.zeros(3), np.zeros(3), cam.K, cam.dist)[0].reshape(-1, 4, 2)
        np.testing.assert_allclose(det.corners[:, j][vis], uv, atol=2e-3)


def test_solvepnp_recovers_the_true_marker_pose(clean):
    t, det = clean.truth, clean.detections
    obj = marker_corners_local(clean.config.marker_size_mm)
    vis = t["visible"]
    # most fronto-parallel visible entries first, plus a sample of the others
    cosang = -np.einsum("fcmi,fcmi->fcm", t["R_marker_cam"][..., :, 2], t["t_marker_cam"]) / np.linalg.norm(
        t["t_marker_cam"], axis=-1)
    order = np.argsort(-np.where(vis, cosang, -2).ravel())
    picks = np.concatenate([order[:5], order[5:vis.sum():37]])
    for flat in picks:
        f, j, m = np.unravel_index(flat, vis.shape)
        cam = clean.rig_true.cameras[det.camera_names[j]]
        n, rvecs, tvecs, err = cv2.solvePnPGeneric(obj, det.corners[f, j, m].astype(np.float64), cam.K, cam.dist,
                                                   flags=cv2.SOLVEPNP_IPPE_SQUARE)
        R_true = t["R_marker_cam"][f, j, m].astype(np.float64)
        errs = [np.rad2deg(np.arccos(np.clip((np.trace(cv2.Rodrigues(r)[0].T @ R_true) - 1) / 2, -1, 1)))
                for r in rvecs]
        u = int(np.argmin(errs))
        assert errs[u] < 0.05, (f, j, m, errs)
        np.testing.assert_allclose(tvecs[u].ravel(), t["t_marker_cam"][f, j, m], atol=0.02)


def test_visibility_rules_hold(sess):
    cfg = sess.config
    t = sess.truth
    vis = t["visible"]
    cosang = -np.einsum("fcmi,fcmi->fcm", t["R_marker_cam"][..., :, 2], t["t_marker_cam"]) / np.linalg.norm(
        t["t_marker_cam"], axis=-1)
    assert np.all(cosang[vis] > np.cos(np.deg2rad(cfg.max_view_angle_deg)))
    c = sess.detections.corners[vis]
    W, H = cfg.image_size
    tol = 2.0  # noise
    assert c[..., 0].min() > cfg.fov_margin_px - tol and c[..., 0].max() < W - 1 - cfg.fov_margin_px + tol
    assert c[..., 1].min() > cfg.fov_margin_px - tol and c[..., 1].max() < H - 1 - cfg.fov_margin_px + tol
    # markers are ~50-80 px wide at ~250 mm with f ~1800 px
    side = np.linalg.norm(c[:, 1] - c[:, 0], axis=-1)
    assert 20 < np.median(side) < 120
    # some entries fail the viewing-angle test only (grazing or facing away)
    assert (~vis & (cosang < np.cos(np.deg2rad(cfg.max_view_angle_deg)))).any()


def test_noise_level_and_dropout():
    cfg = SimConfig(n_frames=30, n_cameras=3, seed=9, dropout_prob=0.0)
    a = simulate_session(cfg.replace(pixel_noise_px=0.0))
    b = simulate_session(cfg)
    np.testing.assert_array_equal(a.truth["visible"], b.truth["visible"])
    d = (b.detections.corners - a.detections.corners)[a.truth["visible"]]
    assert abs(d.std() - 0.3) < 0.02 and abs(d.mean()) < 0.02
    c = simulate_session(cfg.replace(dropout_prob=0.2))
    lost = a.truth["visible"] & ~c.truth["visible"]
    assert not (c.truth["visible"] & ~a.truth["visible"]).any()
    assert 0.15 < lost.sum() / a.truth["visible"].sum() < 0.25


def test_coverage_is_plausible():
    s = simulate_session(SimConfig(n_frames=300, seed=0))
    cov = s.coverage()
    assert 0.3 < cov["entries_visible"] < 0.7
    assert 2.2 < cov["mean_cameras_per_seen_marker"] < 3.8
    assert 0.03 < cov["frac_seen_by_1"] < 0.25
    assert cov["frac_seen_by_2plus"] > 0.5
    assert 0.0 < cov["frac_seen_by_0"] < 0.4
    assert min(cov["per_camera"]) > 0.1
    n = s.truth["visible"].sum(1)  # (F, M)
    ids = list(s.detections.marker_ids)
    mc3 = ids.index(s.layout.segments["MC3"].proximal_marker)
    dp3 = ids.index(s.layout.segments["DP3"].distal_marker)
    assert n[:, mc3].mean() > 2.5 and (n[:, mc3] >= 2).mean() > 0.75
    assert n[:, dp3].mean() < n[:, mc3].mean()  # flexed fingertips are seen less


def test_small_rigs_and_left_hand_layout():
    s1 = simulate_session(SimConfig(n_frames=5, n_cameras=1))
    assert s1.detections.corners.shape[1] == 1 and s1.rig.reference_camera == "cam0"
    s3 = simulate_session(SimConfig(n_frames=5, n_cameras=3, handedness="left"))
    assert s3.layout.handedness == "left" and s3.rig.reference_camera == "cam1"


def test_intrinsics_error_changes_only_the_engine_focal():
    s = simulate_session(SimConfig(n_frames=3, n_cameras=4, intrinsics_error_rel=0.02, seed=4))
    for n in s.detections.camera_names:
        a, b = s.rig.cameras[n], s.rig_true.cameras[n]
        np.testing.assert_allclose(a.R_to_ref, b.R_to_ref)
        assert a.K[0, 0] != b.K[0, 0] and abs(a.K[0, 0] / b.K[0, 0] - 1) < 0.1
        np.testing.assert_allclose(a.K[:2, 2], b.K[:2, 2])
    np.testing.assert_allclose(s.truth["size_factor_ideal"], s.truth["K_true"][:, 0, 0] / s.truth["K_engine"][:, 0, 0])
    s0 = simulate_session(SimConfig(n_frames=3, n_cameras=4, seed=4))
    for n in s0.detections.camera_names:
        np.testing.assert_array_equal(s0.rig.cameras[n].K, s0.rig_true.cameras[n].K)


def test_board_geometry_matches_spec_marker_frames():
    b = BoardSpec()
    corners = b.marker_corners()
    centres = b.marker_centres()
    local = marker_corners_local(b.marker_mm)
    np.testing.assert_allclose(corners, centres[:, None] + local @ R_BOARD_MARKER.T, atol=1e-9)


def test_board_session():
    cfg = SimConfig(n_frames=10, seed=3, pixel_noise_px=0.0, dropout_prob=0.0)
    bs = simulate_board_session(cfg, n_frames=150)
    hs = simulate_session(cfg)
    board, t, det = bs.board, bs.truth, bs.detections
    assert det.corners.shape == (150, 5, board.marker_ids.size, 4, 2)
    np.testing.assert_array_equal(det.marker_ids, board.marker_ids)
    # same rig as the hand session of the same config
    for n in det.camera_names:
        np.testing.assert_array_equal(bs.rig.cameras[n].R_to_ref, hs.rig.cameras[n].R_to_ref)
        np.testing.assert_array_equal(bs.rig.cameras[n].K, hs.rig.cameras[n].K)
    # adjacent markers 2 squares apart, in every frame
    pairs = board.adjacent_pairs()
    d = np.linalg.norm(t["p_marker"][:, pairs[:, 0]] - t["p_marker"][:, pairs[:, 1]], axis=-1)
    np.testing.assert_allclose(d, 2 * board.square_mm, atol=1e-9)
    # marker poses = board pose · R_BOARD_MARKER
    np.testing.assert_allclose(t["R_marker"], np.broadcast_to((t["R"] @ R_BOARD_MARKER)[:, None], t["R_marker"].shape),
                               atol=1e-12)
    # noiseless corners reproject from the board pose and OpenCV's board geometry
    P = np.einsum("fij,mkj->fmki", t["R"], board.marker_corners()) + t["t"][:, None, None]
    for j in (0, 2, 4):
        cam = bs.rig_true.cameras[det.camera_names[j]]
        vis = t["visible"][:, j]
        pc = _cam_points(bs, j, P[vis].reshape(-1, 3))
        uv = cv2.projectPoints(pc, np.zeros(3), np.zeros(3), cam.K, cam.dist)[0].reshape(-1, 4, 2)
        np.testing.assert_allclose(det.corners[:, j][vis], uv, atol=2e-3)
    # many tilts, printed face toward the cameras, board well covered
    normal = -t["R"][:, :, 2]  # printed face normal in the RCS
    to_ref = -t["t"] / np.linalg.norm(t["t"], axis=-1, keepdims=True)
    tilt = np.rad2deg(np.arccos(np.einsum("fi,fi->f", normal, to_ref)))
    assert tilt.max() - tilt.min() > 30
    assert bs.coverage()["entries_visible"] > 0.4


def test_write_session_round_trip(tmp_path):
    cfg = SimConfig(n_frames=12, n_cameras=3, seed=6)
    s = simulate_session(cfg)
    b = simulate_board_session(cfg, n_frames=9)
    paths = write_session(tmp_path, s, b)
    for name in ("detections.npz", "rig.json", "rig_intrinsics.json", "rig_true.json", "truth.npz",
                 "truth_angles.parquet", "sim_config.json", "board_detections.npz", "board.json", "board_truth.npz"):
        assert (tmp_path / name).exists() and name in paths, name
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary files left
    det = load_detections(tmp_path / "detections.npz")
    np.testing.assert_array_equal(det.corners, s.detections.corners)
    np.testing.assert_array_equal(det.marker_ids, s.detections.marker_ids)
    assert det.camera_names == s.detections.camera_names and det.fps == cfg.fps
    rig = load_rig(tmp_path / "rig.json")
    for n in det.camera_names:
        np.testing.assert_allclose(rig.cameras[n].R_to_ref, s.rig.cameras[n].R_to_ref)
        np.testing.assert_allclose(rig.cameras[n].T_to_ref, s.rig.cameras[n].T_to_ref)
        np.testing.assert_allclose(rig.cameras[n].K, s.rig.cameras[n].K)
    intr = load_rig(tmp_path / "rig_intrinsics.json")
    assert not any(c.has_extrinsics or c.marker_size_mm for c in intr.cameras.values())
    true = load_rig(tmp_path / "rig_true.json")
    with np.load(tmp_path / "truth.npz") as z:
        assert set(z.files) == set(s.truth)
        np.testing.assert_allclose(z["K_true"], np.stack([true.cameras[n].K for n in det.camera_names]))
        np.testing.assert_array_equal(z["visible"], s.truth["visible"])
    tab = pd.read_parquet(tmp_path / "truth_angles.parquet")
    assert list(tab.columns) == ["frame", "joint", "dof", "method", "variant", "angle_deg"]
    assert set(tab.method) == {"orient_mat", "pos", "orient_x", "kinematic"}
    per_frame = len(tab) / cfg.n_frames
    n_dofs = sum(len(j.dofs) for j in s.layout.joints)
    J = len(s.layout.joints)
    assert per_frame == (n_dofs + J) + 4 * n_dofs + 3 * J
    row = tab[(tab.joint == "index_MCPJ") & (tab.dof == "rad_uln") & (tab.method == "orient_mat")]
    ji = [j.name for j in s.layout.joints].index("index_MCPJ")
    np.testing.assert_allclose(row.sort_values("frame").angle_deg, s.truth["angles_orient_mat"][:, ji, 1])
    assert tab[(tab.method == "pos") & (tab.dof == "self_rot")].empty
    cfg2 = SimConfig.from_dict(json.loads((tmp_path / "sim_config.json").read_text()))
    assert cfg2 == cfg
    assert BoardSpec.from_dict(json.loads((tmp_path / "board.json").read_text())) == b.board
    bdet = load_detections(tmp_path / "board_detections.npz")
    np.testing.assert_array_equal(bdet.marker_ids, b.board.marker_ids)
    # without a board session no board files
    write_session(tmp_path / "nob", s)
    assert not (tmp_path / "nob" / "board.json").exists()


def test_time_s_gives_the_scene_at_those_times():
    """Fractional scene times: same trajectories as the frame grid, the hand at rest for t <= 0."""
    cfg = SimConfig(n_frames=6, seed=2, n_cameras=2, pixel_noise_px=0.0, dropout_prob=0.0)
    grid = simulate_session(cfg)
    t = np.r_[np.arange(6) / cfg.fps, 2.5 / cfg.fps, -0.4, 0.0]
    at = simulate_session(cfg, time_s=t)
    assert at.truth["R_marker"].shape[0] == 9
    np.testing.assert_allclose(at.truth["R_marker"][:6], grid.truth["R_marker"], atol=1e-12)
    np.testing.assert_allclose(at.truth["joint_angles_kinematic"][:6], grid.truth["joint_angles_kinematic"],
                               atol=1e-12)
    # t = 2.5 frames lies between frames 2 and 3 (smooth motion: near their mean, not equal to either)
    k = at.truth["joint_angles_kinematic"]
    mid = 0.5 * (k[2] + k[3])
    assert np.abs(k[6] - mid).max() < 0.05 * np.abs(k[3] - k[2]).max() + 1e-9
    assert np.abs(k[3] - k[2]).max() > 0
    # before the motion starts the hand is at rest: kinematic angles 0, same pose as t = 0
    np.testing.assert_allclose(k[7], 0.0, atol=1e-12)
    np.testing.assert_allclose(at.truth["R_marker"][7], at.truth["R_marker"][8], atol=1e-12)
    b = simulate_board_session(cfg, time_s=t[:3])
    np.testing.assert_allclose(b.truth["R"], simulate_board_session(cfg, n_frames=3).truth["R"], atol=1e-12)
