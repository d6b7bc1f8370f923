"""``tensorhand compare --truth``: each series judged in its own segment frame and zero (midpoint fused).

The expected truths here are built with SciPy's rotation vectors and plain numpy, not with
``tensorhand.segment_frame`` (the code under test takes its half rotation from there).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from tensorhand.cli import main
from tensorhand.compare import load_truth, marker_truth, series_conventions
from tensorhand.layout import load_layout
from tensorhand.truth_angles import midpoint_segment_rotations, orient_mat_angles, truth_angle_arrays


def _rot(rng, n, deg):
    v = rng.normal(size=(n, 3))
    v *= np.deg2rad(deg) / np.linalg.norm(v, axis=-1, keepdims=True)
    return Rotation.from_rotvec(v).as_matrix()


def _angle_deg(A, B):
    """Rotation angle of Aᵀ B, (…) degrees."""
    t = np.einsum("...ij,...ij->...", A, B)
    return np.rad2deg(np.arccos(np.clip((t - 1) / 2, -1, 1)))


def test_midpoint_truth_pins_its_construction():
    rng = np.random.default_rng(3)
    F, S = 12, 4
    B = Rotation.random(F * S, random_state=4).as_matrix().reshape(F, S, 3, 3)  # bones
    sp, sd = np.arange(S), np.arange(S) + S  # marker slots: proximal 0..S-1, distal S..2S-1
    eye = np.broadcast_to(np.eye(3), (S, 3, 3))

    def markers(Mp, Md):
        R = np.empty((F, 2 * S, 3, 3))
        R[:, sp], R[:, sd] = B @ Mp, B @ Md
        return R

    # no mounting rotations: the midpoint frame is the proximal marker's (= the bone's)
    np.testing.assert_allclose(midpoint_segment_rotations(markers(eye, eye), sp, sd), B, atol=1e-12)
    # the proximal marker's mounting rotation only (8°): halfway between it and the bone, on the geodesic
    Mp = _rot(rng, S, 8.0)
    Rm = midpoint_segment_rotations(markers(Mp, eye), sp, sd)
    np.testing.assert_allclose(_angle_deg(Rm, B), 4.0, atol=1e-9)
    np.testing.assert_allclose(_angle_deg(Rm, B @ Mp), 4.0, atol=1e-9)
    # both: R_prx exp(½ log(R_prxᵀ R_dis)), by SciPy's rotation vectors
    Md = _rot(rng, S, 5.0)
    R = markers(Mp, Md)
    half = Rotation.from_rotvec(0.5 * Rotation.from_matrix(np.swapaxes(Mp, -1, -2) @ Md).as_rotvec()).as_matrix()
    np.testing.assert_allclose(midpoint_segment_rotations(R, sp, sd), B @ Mp @ half, atol=1e-12)
    # a nominal offset is taken out first: with R_nom = the true offset the frame stays proximal
    off = np.swapaxes(Mp, -1, -2) @ Md
    np.testing.assert_allclose(midpoint_segment_rotations(R, sp, sd, off), B @ Mp, atol=1e-12)
    # noise on the per-frame offset: the session mean is used (one offset per session, as the estimator)
    Rn = R.copy()
    Rn[1:, sd] = Rn[1:, sd] @ _rot(rng, (F - 1) * S, 0.5).reshape(F - 1, S, 3, 3)
    Rn[0, sd] = np.nan  # a frame without the distal marker is left out of the mean
    got = midpoint_segment_rotations(Rn, sp, sd)
    assert np.ptp(_angle_deg(np.swapaxes(Rn[:, sp], -1, -2) @ got, np.eye(3)), axis=0).max() < 1e-9  # one D


def test_midpoint_angles_equal_proximal_without_mounting_rotations():
    lay = load_layout("right_hand")
    rng = np.random.default_rng(5)
    ids = np.asarray(lay.marker_ids)
    F, M = 6, len(ids)
    ix = lay.indices(ids)
    Rseg = Rotation.random(F * len(ix.seg_prox), random_state=6).as_matrix().reshape(F, -1, 3, 3)
    R = np.empty((F, M, 3, 3))
    R[:, ix.seg_prox] = Rseg
    R[:, ix.seg_dist] = Rseg
    p = rng.normal(size=(F, M, 3))
    t = truth_angle_arrays(R, p, lay, ids)
    np.testing.assert_allclose(t["angles_orient_mat_midpoint"], t["angles_orient_mat"], atol=1e-9)
    R[:, ix.seg_dist] = Rseg @ _rot(rng, len(ix.seg_prox), 6.0)  # distal markers tilted: they differ
    t = truth_angle_arrays(R, p, lay, ids)
    assert np.abs(t["angles_orient_mat_midpoint"] - t["angles_orient_mat"]).max() > 0.5


def test_conventions_say_what_they_do_not_know():
    names = ["orient_mat/weighted", "fused/gn"]
    tn = ["orient_mat/mean", "orient_mat/midpoint", "orient_mat/mean_rest_rotation",
          "orient_mat/midpoint_rest_rotation", "kinematic/true"]
    c = series_conventions({"zero": {"mode": "rest", "orient_mat": "…"}, "fused_segment_frame": "midpoint"}, names)
    assert marker_truth("fused/gn", tn, c["fused/gn"]) == ("orient_mat/midpoint_rest_rotation", [])
    assert marker_truth("orient_mat/weighted", tn, c["orient_mat/weighted"]) == ("orient_mat/mean_rest_rotation", [])
    old = series_conventions({"zero": {"mode": "rest"}}, names)  # a result from before fused_segment_frame
    ts, notes = marker_truth("fused/gn", tn, old["fused/gn"])
    assert ts == "orient_mat/mean_rest_rotation" and "segment frame unknown" in notes[0]
    assert marker_truth("orient_mat/weighted", tn, old["orient_mat/weighted"])[0] == "orient_mat/mean"
    ts, notes = marker_truth("fused/gn", tn[:1] + tn[-1:], c["fused/gn"])  # a parquet truth: angles, proximal
    assert ts == "orient_mat/mean" and len(notes) == 2
    ts, notes = marker_truth("fused/gn", tn, series_conventions(None, names)["fused/gn"])
    assert ts == "orient_mat/mean" and len(notes) == 2


def _process(sim_cli: Path, out: Path, *extra: str) -> Path:
    assert main(["angles", str(sim_cli / "detections.npz"), "--rig", str(sim_cli / "rig.json"), "--out",
                 str(out), "--no-csv", "--methods", "orient_mat,fused", *extra]) == 0
    return out


@pytest.fixture(scope="module")
def processed(sim_cli, tmp_path_factory) -> Path:
    """The default zero (rest: fused and orient-mat as rotations relative to rest)."""
    return _process(sim_cli, tmp_path_factory.mktemp("cmp_mid_angles"))


def _expected_errors(angles: pd.DataFrame, truth: np.ndarray, joints: list[str], series: str) -> dict[str, float]:
    """Flexion/… RMS of ``series`` against a (F, J, 3) relative truth, pooled over joints, per DOF."""
    m, v = series.split("/")
    e = angles[(angles.method == m) & (angles.variant == v)]
    ji = e["joint"].map({j: i for i, j in enumerate(joints)}).to_numpy()
    di = e["dof"].map({"flex_ext": 0, "rad_uln": 1, "self_rot": 2}).to_numpy()
    d = e["angle_deg"].to_numpy() - truth[e["frame"].to_numpy(), ji, di]
    out = {}
    for k, dof in enumerate(("flex_ext", "rad_uln", "self_rot")):
        x = d[(di == k) & np.isfinite(d)]
        out[dof] = float(np.sqrt((x ** 2).mean())) if x.size else float("nan")
    return out


def test_fused_is_judged_in_midpoint_frames(sim_cli, processed, tmp_path):
    z = dict(np.load(sim_cli / "truth.npz"))
    assert "angles_orient_mat_midpoint" in z  # the simulator writes it
    sel = (processed / "selection.json").read_text()
    assert '"fused_segment_frame": "midpoint"' in sel
    got = {}
    old = tmp_path / "old_truth.npz"  # an older render: no midpoint key; compare computes it from R_marker
    np.savez(old, **{k: v for k, v in z.items() if k != "angles_orient_mat_midpoint"})
    for name, tp in (("new", sim_cli / "truth.npz"), ("old", old)):
        out = tmp_path / name
        assert main(["compare", str(processed), "--truth", str(tp), "--out", str(out), "--quiet", "--no-plots"]) == 0
        got[name] = pd.read_csv(out / "compare_truth.csv")
    pd.testing.assert_frame_equal(got["new"], got["old"])
    t = got["new"].set_index(["joint", "dof", "a", "b"])
    assert t.loc[("all", "flex_ext", "fused/gn", "truth:marker"), "truth_series"] == \
        "orient_mat/midpoint_rest_rotation"
    md = (tmp_path / "new" / "compare.md").read_text()
    assert "`fused/gn`: segment frame midpoint" in md

    # independently: the true joint rotations between midpoint frames (SciPy), relative to frame 0 as rotations
    lay = load_layout("right_hand")
    ix = lay.indices([int(m) for m in z["marker_ids"]])
    R = z["R_marker"]
    off = np.einsum("fsba,fsbc->fsac", R[:, ix.seg_prox], R[:, ix.seg_dist]).mean(0)
    U, _, Vt = np.linalg.svd(off)
    off = U @ Vt
    half = Rotation.from_rotvec(0.5 * Rotation.from_matrix(off).as_rotvec()).as_matrix()
    joints = [str(j) for j in z["joint_names"]]
    ang = pd.read_parquet(processed / "angles.parquet")
    exp = {}
    for frame, Rs in (("midpoint", R[:, ix.seg_prox] @ half), ("proximal", R[:, ix.seg_prox])):
        J = np.einsum("fjba,fjbc->fjac", Rs[:, ix.joint_prox], Rs[:, ix.joint_dist])
        exp[frame] = orient_mat_angles(np.broadcast_to(J[0], J.shape), J, float(z["handedness_sign"]))
    e_mid = _expected_errors(ang, exp["midpoint"], joints, "fused/gn")
    for dof, v in e_mid.items():
        assert t.loc[("all", dof, "fused/gn", "truth:marker"), "rms_deg"] == pytest.approx(v, abs=1e-9)
    e_om = _expected_errors(ang, exp["proximal"], joints, "orient_mat/weighted")  # orient-mat stays proximal
    for dof, v in e_om.items():
        assert t.loc[("all", dof, "orient_mat/weighted", "truth:marker"), "rms_deg"] == pytest.approx(v, abs=1e-9)
    # the truth table holds all four orient-mat truths
    tab = load_truth(sim_cli / "truth.npz", 0)
    assert {"mean", "midpoint", "mean_rest_rotation", "midpoint_rest_rotation"} <= \
        set(tab[tab.method == "orient_mat"].variant)


def test_fused_marker_error_is_small_in_midpoint_frames(sim_cli, tmp_path):
    """Absolute angles (no resting reference: the 30-frame simulated hand moves from its first frame on)."""
    processed = _process(sim_cli, tmp_path / "abs", "--zero", "absolute")
    z = dict(np.load(sim_cli / "truth.npz"))
    assert (np.trace(z["mounting_R"], axis1=-2, axis2=-1) < 3 - 1e-4).mean() > 0.9  # mounting rotations nonzero
    out = tmp_path / "cmp"
    assert main(["compare", str(processed), "--truth", str(sim_cli / "truth.npz"), "--out", str(out), "--quiet",
                 "--no-plots"]) == 0
    t = pd.read_csv(out / "compare_truth.csv").set_index(["joint", "dof", "a", "b"])
    assert t.loc[("all", "flex_ext", "fused/gn", "truth:marker"), "truth_series"] == "orient_mat/midpoint"
    ang = pd.read_parquet(processed / "angles.parquet")
    joints = [str(j) for j in z["joint_names"]]
    e_mid = _expected_errors(ang, z["angles_orient_mat_midpoint"], joints, "fused/gn")
    for dof, v in e_mid.items():
        assert t.loc[("all", dof, "fused/gn", "truth:marker"), "rms_deg"] == pytest.approx(v, abs=1e-9)
    # per joint and DOF (medians: a 3-camera 30-frame session has a joint or two with gross errors)
    per = {}
    for name, tr in (("midpoint", z["angles_orient_mat_midpoint"]), ("proximal", z["angles_orient_mat"])):
        per[name] = np.array([_expected_errors(ang[ang.joint == j], tr, joints, "fused/gn")[d]
                              for j in joints for d in ("rad_uln", "self_rot")
                              if ((ang.joint == j) & (ang.dof == d) & (ang.method == "fused")).any()])
    # the midpoint truth is closer to fused than the proximal one (mounting rotations 2° RMS per marker)
    print("median RMS rad_uln/self_rot vs midpoint / proximal truth", np.median(per["midpoint"]),
          np.median(per["proximal"]))
    assert np.median(per["midpoint"]) < 0.6 * np.median(per["proximal"]), per
    rows = t.reset_index()
    rows = rows[(rows.joint != "all") & (rows.a == "fused/gn")]
    mk, bn = (rows[rows.b == b].set_index(["joint", "dof"])["rms_deg"] for b in ("truth:marker", "truth:bone"))
    print("median RMS vs marker / bone truth", np.median(mk), np.median(bn.reindex(mk.index)))
    assert np.median(mk) < 0.7 * np.median(bn.reindex(mk.index))  # small: below its error against the bones
