"""C3D export read back with two independent readers (the pure-Python ``c3d`` package and ezc3d): same markers,
frames and rate; angle points equal to angles.parquet within 1e-3°; gaps as residual −1; marker centres against
the simulator's true marker positions in the reference camera."""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd
import pytest

c3d = pytest.importorskip("c3d")
ezc3d = pytest.importorskip("ezc3d")

from tensorhand.export import export_result, write_c3d  # noqa: E402
from tensorhand.layout import load_layout  # noqa: E402

DOFS = ("flex_ext", "rad_uln", "self_rot")


def read_c3d_package(path):
    """-> rate, labels, frames (first, last), (F, P, 3) points, (F, P) residuals, parameter getter."""
    with open(path, "rb") as h, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "No analog data found in file."
        r = c3d.Reader(h)
        frames = [p[:, :5].copy() for _, p, _ in r.read_frames()]
        labels = [s.strip() for s in r.point_labels]
        meta = {"rate": r.point_rate, "first": r.first_frame, "last": r.last_frame,
                "units": r.get("POINT:UNITS").string_value.strip(),
                "angle_units": r.get("POINT:ANGLE_UNITS").string_value.strip(),
                "angles": [s.strip() for s in r.get("POINT:ANGLES").string_array],
                "cameras": r.get("TENSORHAND:CAMERAS").int16_value,
                "subjects": [s.strip() for s in r.get("SUBJECTS:NAMES").string_array],
                "prefixes": [s.strip() for s in r.get("SUBJECTS:LABEL_PREFIXES").string_array]}
    A = np.stack(frames)  # (F, P, 5): x, y, z, residual, camera mask
    meta["camera_mask"] = A[..., 4].astype(int)
    return meta, labels, A[..., :3], A[..., 3]


def parquet_block(res, method="fused"):
    df = pd.read_parquet(res / "angles.parquet")
    d = df[df.method == method]
    joints = [j.name for j in load_layout("right_hand").joints]
    F = int(df.frame.max()) + 1
    A = np.full((F, len(joints), 3), np.nan)
    defined = np.zeros((len(joints), 3), bool)
    ji = d.joint.astype(str).map({j: i for i, j in enumerate(joints)}).to_numpy()
    di = d.dof.astype(str).map({k: i for i, k in enumerate(DOFS)}).to_numpy()
    A[d.frame.to_numpy(), ji, di] = d.angle_deg.to_numpy()
    defined[ji, di] = True
    return joints, A, defined


@pytest.fixture(scope="module")
def exported(sim_result, tmp_path_factory):
    sim, res = sim_result
    out = tmp_path_factory.mktemp("c3d_out")
    paths = export_result(res, "c3d", method="fused", out=out)
    return sim, res, paths[0]


def test_c3d_reads_back_with_the_c3d_package(exported):
    sim, res, path = exported
    assert path.name == "fused.c3d"
    meta, labels, X, resid = read_c3d_package(path)
    joints, A, defined = parquet_block(res)
    det = np.load(res / "detections.npz")
    F, M = det["corners"].shape[0], len(det["marker_ids"])
    assert meta["rate"] == pytest.approx(float(det["fps"]))
    assert (meta["first"], meta["last"]) == (1, F)
    assert labels[:M] == [f"R_M{int(m):02d}" for m in det["marker_ids"]]
    assert labels[M:] == [f"R_{j}Angles" for j in joints] == meta["angles"]
    assert meta["units"] == "mm" and meta["angle_units"] == "deg"
    assert meta["cameras"] == len(det["camera_names"]) == 3
    assert meta["subjects"] == ["right_hand"] and meta["prefixes"] == ["R_"]

    # angle points: equal to angles.parquet (float32 file), gaps (any defined DOF NaN) as residual -1
    ang, r_ang = X[:, M:], resid[:, M:]
    gap = np.isnan(np.where(defined[None], A, 0.0)).any(-1)
    assert gap.any() and (~gap).any()
    np.testing.assert_array_equal(r_ang < 0, gap)
    ok = ~gap[..., None] & defined[None]
    assert np.abs(ang - np.nan_to_num(A))[np.broadcast_to(ok, ang.shape)].max() < 1e-3

    # markers: residual -1 exactly where no camera detected the marker (from the raw detections)
    seen = np.isfinite(det["corners"]).all((-1, -2)).any(1)  # (F, M)
    np.testing.assert_array_equal(resid[:, :M] >= 0, seen)
    assert (~seen).any()
    # only 0 (measured) and -1 (gap) are written: ezc3d and c3d disagree on the bytes of any other value
    assert set(np.unique(resid)) == {-1.0, 0.0} and (meta["camera_mask"][resid >= 0] == 0).all()


def test_c3d_markers_match_the_simulator_truth(exported):
    """Noise-free corners and the true rig: the marker centres are the true centres in the reference camera."""
    sim, res, path = exported
    _, _, X, resid = read_c3d_package(path)
    truth = np.load(sim / "truth.npz")
    P_true = truth["t_marker_cam"][:, int(truth["reference"])]  # (F, M, 3) mm, the reference camera's frame
    M = P_true.shape[1]
    ok = resid[:, :M] >= 0
    err = np.linalg.norm(X[:, :M] - P_true, axis=-1)[ok]
    # float32 corners and the iterative undistortion leave ~1e-4 mm typically, 0.1 mm at worst (grazing views)
    assert np.median(err) < 0.01 and err.max() < 0.5, (np.median(err), err.max())


def test_c3d_reads_back_with_ezc3d(exported):
    sim, res, path = exported
    c = ezc3d.c3d(str(path))
    joints, A, defined = parquet_block(res)
    det = np.load(res / "detections.npz")
    M = len(det["marker_ids"])
    pts = c["data"]["points"]  # (4, P, F)
    r = c["data"]["meta_points"]["residuals"][0]  # (P, F)
    assert c["parameters"]["POINT"]["RATE"]["value"][0] == pytest.approx(float(det["fps"]))
    assert c["parameters"]["TENSORHAND"]["CAMERAS"]["value"][0] == 3
    assert list(c["parameters"]["TENSORHAND"]["CAMERA_NAMES"]["value"]) == list(det["camera_names"])
    assert c["parameters"]["TENSORHAND"]["METHOD"]["value"][0] == "fused"
    assert c["parameters"]["POINT"]["LABELS"]["value"][M:] == [f"R_{j}Angles" for j in joints]
    ang = pts[:3, M:].transpose(2, 1, 0)  # (F, J, 3)
    gap = np.isnan(np.where(defined[None], A, 0.0)).any(-1)
    np.testing.assert_array_equal(r[M:].T < 0, gap)
    seen = np.isfinite(det["corners"]).all((-1, -2)).any(1)
    np.testing.assert_array_equal(r[:M].T < 0, ~seen)
    assert set(np.unique(r)) == {-1.0, 0.0}
    np.testing.assert_array_equal(np.isnan(pts[0, :M]).T, ~seen)  # ezc3d reads a gap as NaN
    ok = np.broadcast_to(~gap[..., None] & defined[None], ang.shape)
    assert np.abs(ang - np.nan_to_num(A))[ok].max() < 1e-3


def test_left_hand_and_undefined_dofs_named(tmp_path):
    """Pure layer: a left hand's labels and subject, a DOF the method lacks written as 0, gaps as -1."""
    F, M, J = 5, 2, 2
    rng = np.random.default_rng(3)
    xyz = rng.normal(0, 50, (F, M, 3))
    xyz[2, 1] = np.nan
    ang = rng.normal(0, 20, (F, J, 3))
    defined = np.array([[True, True, False], [True, False, False]])
    ang[3, 0, 1] = np.nan  # a defined DOF missing → the point is a gap in that frame
    ang[:, ~defined] = np.nan
    p = write_c3d(tmp_path / "left.c3d", fps=60.0, marker_xyz=xyz, marker_labels=["L_M00", "L_M01"],
                  angles=ang, angle_labels=["L_index_PIPJAngles", "L_wristAngles"],
                  angle_defined=defined, handedness="left", prefix="L_", camera_names=["a", "b"],
                  reference_camera="a", method="pos", variant="paper")
    meta, labels, X, resid = read_c3d_package(p)
    assert labels == ["L_M00", "L_M01", "L_index_PIPJAngles", "L_wristAngles"]
    assert meta["subjects"] == ["left_hand"] and meta["prefixes"] == ["L_"] and meta["rate"] == 60.0
    assert resid[2, 1] == -1 and resid[3, 2] == -1 and (resid[:, 3] == 0).all()
    np.testing.assert_allclose(X[:, 3, 0], ang[:, 1, 0], atol=1e-4)
    assert (X[:, 3, 1:] == 0).all()  # not defined by the method: 0
    np.testing.assert_allclose(X[np.arange(F) != 2, 1], xyz[np.arange(F) != 2, 1], atol=1e-3)
