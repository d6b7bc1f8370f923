"""The rendered-video evaluation against hand-made numbers (tensorhand.testing.evaluate_video)."""

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from tensorhand.testing.evaluate_video import (angle_arrays, corner_errors, error_stats, marker_truth_key,
                                             relative_truth, rig_errors, series_present, sync_errors, true_corners,
                                             undecided_fraction)


def test_angle_arrays_pivot_and_presence():
    df = pd.DataFrame({"frame": [0, 1, 1, 2, 5], "joint": ["a", "a", "b", "a", "a"],
                       "dof": ["flex_ext", "flex_ext", "rad_uln", "flex_ext", "flex_ext"],
                       "method": ["orient_mat"] * 4 + ["orient_mat"], "variant": ["mean"] * 5,
                       "angle_deg": [1.0, 2.0, np.nan, 3.0, 9.0]})
    a = angle_arrays(df, ["a", "b"], 3)[("orient_mat", "mean")]
    assert a.shape == (3, 2, 3)
    np.testing.assert_array_equal(a[:, 0, 0], [1.0, 2.0, 3.0])  # frame 5 is outside the truth and dropped
    assert np.isnan(a[:, 1]).all()
    p = series_present(df, ["a", "b"])[("orient_mat", "mean")]
    assert p[0, 0] and p[1, 1] and p.sum() == 2  # b/rad_uln is reported even though it is NaN


def test_relative_truth_subtracts_rest():
    t = np.arange(12, dtype=float).reshape(2, 2, 3)
    r = relative_truth(t)
    np.testing.assert_array_equal(r[0], 0)
    np.testing.assert_array_equal(r[1], 6)


def test_error_stats_hand_made():
    F = 4
    truth = np.zeros((F, 2, 3))
    est = np.full((F, 2, 3), np.nan)
    est[:, 0, 0] = [1.0, -1.0, 1.0, -1.0]  # joint 0: RMSE 1, bias 0
    est[:, 1, 0] = [3.0, 3.0, np.nan, np.nan]  # joint 1: bias 3, half covered
    present = np.zeros((2, 3), bool)
    present[:, 0] = True
    s = error_stats(est, truth, present)
    assert set(s) == {"flex_ext"}
    fe = s["flex_ext"]
    assert fe["n"] == 6
    assert fe["rmse_deg"] == pytest.approx(np.sqrt((4 * 1 + 2 * 9) / 6))
    assert fe["worst_bias_deg"] == pytest.approx(3.0) and fe["worst_bias_joint"] == 1
    assert fe["coverage"] == pytest.approx(6 / 8)
    assert fe["p95_abs_deg"] == pytest.approx(np.percentile([1, 1, 1, 1, 3, 3], 95))
    assert fe["rmse_per_joint_deg"] == pytest.approx([1.0, 3.0])


def test_marker_truth_key():
    keys = {"angles_orient_mat", "angles_pos_paper", "angles_orient_x_projected"}
    assert marker_truth_key("pos", "paper", keys) == "angles_pos_paper"
    assert marker_truth_key("orient_x", "projected", keys) == "angles_orient_x_projected"
    assert marker_truth_key("fused", "gn", keys) == "angles_orient_mat"
    assert marker_truth_key("orient_mat", "median", keys) == "angles_orient_mat"


def test_rig_errors_hand_made():
    R_true = Rotation.from_rotvec([[0, 0, 0], [0.1, 0.2, 0.3]]).as_matrix()
    R_est = R_true.copy()
    R_est[1] = R_true[1] @ Rotation.from_rotvec([0, 0, np.deg2rad(2.0)]).as_matrix()
    T_true = np.array([[0.0, 0, 0], [100.0, 5, 3]])
    T_est = T_true + np.array([[0, 0, 0], [3.0, 4.0, 0]])
    e = rig_errors(R_est, T_est, np.array([9.0, 9.09]), R_true, T_true, 9.0)
    np.testing.assert_allclose(e["rot_deg"], [0.0, 2.0], atol=1e-6)
    np.testing.assert_allclose(e["trans_mm"], [0.0, 5.0])
    np.testing.assert_allclose(e["size_rel_err"], [0.0, 0.01], atol=1e-12)


def test_true_corners_head_on_pinhole():
    f, cx, cy = 800.0, 640.0, 360.0
    K = np.array([[[f, 0, cx], [0, f, cy], [0, 0, 1]]])
    R = np.diag([1.0, -1.0, -1.0])[None, None, None]  # marker z toward the camera, y up in the image
    t = np.array([0.0, 0.0, 250.0])[None, None, None]
    c = true_corners(R, t, 9.0, K, np.zeros((1, 5)))[0, 0, 0]
    h = f * 4.5 / 250.0
    np.testing.assert_allclose(c, [[cx - h, cy - h], [cx + h, cy - h], [cx + h, cy + h], [cx - h, cy + h]], atol=1e-9)


def test_corner_errors_inward_bias_and_head_on_split():
    sq = np.array([[0.0, 0], [10, 0], [10, 10], [0, 10]])
    truth = np.stack([sq, sq + 50])[None, None]  # (1, 1, 2, 4, 2): two markers
    inward = (sq.mean(0) - sq) / np.linalg.norm(sq.mean(0) - sq, axis=-1, keepdims=True)
    det = truth.copy()
    det[0, 0, 0] += 0.5 * inward  # marker 0 shrunk by 0.5 px per corner
    det[0, 0, 1] -= 0.2 * inward  # marker 1 grown by 0.2 px
    R = np.stack([np.diag([1.0, -1, -1]),  # head-on
                  np.diag([1.0, -1, -1]) @ Rotation.from_rotvec([np.deg2rad(30), 0, 0]).as_matrix()])[None, None]
    t = np.array([[0.0, 0, 250], [0, 0, 250]])[None, None]
    r = corner_errors(det, truth, R, t, head_on_deg=10.0)
    assert r["head_on"]["n_markers"] == 1 and r["tilted"]["n_markers"] == 1
    assert r["head_on"]["inward_bias_px"] == pytest.approx(0.5)
    assert r["tilted"]["inward_bias_px"] == pytest.approx(-0.2)
    assert r["all"]["median_px"] == pytest.approx(0.35)
    det[0, 0, 1] = np.nan  # undetected markers do not count
    assert corner_errors(det, truth, R, t)["all"]["n_markers"] == 1


def test_sync_and_undecided():
    e = sync_errors({"c0": 0, "c1": 3, "c2": None}, {"c0": 0.0, "c1": 2.6, "c2": 1.0, "c3": 4.0})
    assert e == pytest.approx({"c0": 0.0, "c1": 0.4})
    assert undecided_fraction({"n_visible": 200, "decided": {"undecided": 3}}) == pytest.approx(0.015)
    assert undecided_fraction({}) is None
