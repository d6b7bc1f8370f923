"""orient_mat's ``weighted`` variant: its weight model against OpenCV's IPPE, and the engine against the truth."""

import cv2
import numpy as np
import pytest
import torch

from tensorhand.angles import combine_orient_mat, view_precision
from tensorhand.engine import EngineOptions, run_engine
from tensorhand.synth import SimConfig, simulate_session
from tensorhand.testing.evaluate import angle_errors, truth_angles


def _rot(axis, deg):
    return cv2.Rodrigues(np.asarray(axis, np.float64) * np.radians(deg))[0]


def test_view_precision_predicts_the_ippe_rotation_error():
    """The rotation error of OpenCV's IPPE (the better solution) on noisy corners has variance ∝ 1 / precision:
    ``err² × sin²(tilt) / |t|²`` is the same at every tilt (10–60°) and distance within the sampling error."""
    rng = np.random.default_rng(7)
    K = np.array([[900.0, 0, 640], [0, 900.0, 360], [0, 0, 1]])
    s = 9.0
    obj = np.array([[-s / 2, s / 2, 0], [s / 2, s / 2, 0], [s / 2, -s / 2, 0], [-s / 2, -s / 2, 0]])
    ratios = []
    for tilt, dist in [(10, 250), (20, 250), (35, 250), (60, 250), (30, 180), (30, 400)]:
        err2, prec = [], []
        for _ in range(300):
            axis = _rot([0, 0, 1], rng.uniform(0, 360)) @ np.array([1.0, 0, 0])
            R = _rot(axis, tilt) @ _rot([1, 0, 0], 180)  # marker z towards the camera, tilted about `axis`
            t = np.array([0.0, 0.0, dist])
            X = obj @ R.T + t
            uv = X[:, :2] / X[:, 2:] * 900.0 + K[:2, 2] + rng.normal(0, 0.3, (4, 2))
            _, Rs, _, _ = cv2.solvePnPGeneric(obj, uv, K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
            err2.append(min(np.linalg.norm(cv2.Rodrigues(cv2.Rodrigues(r)[0].T @ R)[0]) ** 2 for r in Rs))
            prec.append(float(view_precision(torch.as_tensor(R), torch.as_tensor(t))))
        assert np.allclose(prec, prec[0])
        ratios.append(np.mean(err2) * prec[0])
    ratios = np.asarray(ratios)
    # tilts 10–60° span a factor 25 in precision and distances 180–400 mm a factor 5; the model holds within 30 %
    assert ratios.max() / ratios.min() < 1.3, ratios


def test_weighted_combination_leans_on_the_precise_camera():
    """Two cameras measure the same flexion, one with an error: the weighted mean sits nearer the camera with
    the larger weight in proportion to the weights, and equal weights give the paper's mean."""
    def Ry(b):
        c, s_ = np.cos(b), np.sin(b)
        return np.array([[c, 0.0, s_], [0.0, 1.0, 0.0], [-s_, 0.0, c]])

    true_b, err = 0.3, 0.1
    J = torch.as_tensor(np.stack([Ry(true_b), Ry(true_b + err)]))[None, :, None]  # (1, 2, 1, 3, 3)
    ok = torch.ones(1, 2, 1, dtype=torch.bool)
    for w_bad in (1.0, 0.25, 0.0):
        w = torch.tensor([[[1.0], [w_bad]]], dtype=torch.float64)
        ang, n = combine_orient_mat(J, ok, 1.0, "weighted", w)
        assert np.isclose(np.radians(ang[0, 0, 0].item()), true_b + err * w_bad / (1 + w_bad))
        assert n.item() == 2
    with pytest.raises(ValueError, match="weights"):
        combine_orient_mat(J, ok, 1.0, "weighted")


@pytest.fixture(scope="module")
def session():
    return simulate_session(SimConfig(n_frames=120, seed=11, pixel_noise_px=0.4))


def test_weighted_orient_mat_beats_the_equal_weight_mean_on_the_simulator(session):
    """Against the simulator's marker-pose truth (not produced by the engine): the weighted variant has a lower
    flex_ext and self_rot RMSE than the paper's mean, and the entries it leaves out (joints seen only head-on)
    are the badly measured ones."""
    opts = dict(methods=("orient_mat",), zero="absolute")
    res = {v: run_engine(session.detections, session.rig, session.layout,
                         EngineOptions(variants={"orient_mat": v}, **opts)).angle_tensors["orient_mat"].numpy()
           for v in ("mean", "weighted")}
    truth = truth_angles(session.truth, "orient_mat", "mean")
    e = {v: angle_errors(a, truth, None) for v, a in res.items()}
    rmse = {v: np.sqrt(np.nanmean(x ** 2, axis=(0, 1))) for v, x in e.items()}
    assert rmse["weighted"][0] < rmse["mean"][0] and rmse["weighted"][2] < rmse["mean"][2], rmse
    dropped = np.isfinite(e["mean"]) & np.isnan(e["weighted"])
    kept = np.isfinite(e["mean"]) & np.isfinite(e["weighted"])
    assert 0 < dropped[..., 0].sum() < 0.2 * kept[..., 0].sum()
    assert np.sqrt(np.mean(e["mean"][dropped] ** 2)) > 1.5 * np.sqrt(np.mean(e["mean"][kept] ** 2))
    assert (np.isnan(e["weighted"]) >= np.isnan(e["mean"])).all()  # nothing measured that mean did not measure
