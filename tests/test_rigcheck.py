"""The rig checked against the hand session (tensorhand.rigcheck) on simulated sessions with a known bump.

The simulator's rig holds the true extrinsics of the hand session; a camera "knocked after the board
recording" is a rig whose extrinsics for that camera are the true ones rotated (or shifted) by a known
amount. The truth the check is compared with is the simulator's rig and angles, never the check's own.
"""

import warnings

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from tensorhand.engine import EngineOptions, run_engine
from tensorhand.errors import InputError
from tensorhand.io.rig import CameraModel, Rig
from tensorhand.rigcheck import check_rig, check_rig_on_detections, marker_positions, marker_rays, recalibrated_rig
from tensorhand.rig_tensors import rig_tensors
from tensorhand.synth import SimConfig, simulate_session

AXIS = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])


@pytest.fixture(scope="module")
def sim():
    return simulate_session(SimConfig(n_frames=100, seed=1))


def bumped(rig: Rig, name: str, deg: float = 3.0, shift_mm=(0.0, 0.0, 0.0)) -> Rig:
    """The board rig of a camera moved before the hand session: its true pose is the rig's one moved by
    ``deg`` about AXIS (in its own frame, about its centre) and ``shift_mm``; for the reference camera the
    others are expressed in its moved frame instead."""
    dR = Rotation.from_rotvec(np.deg2rad(deg) * AXIS).as_matrix()
    cams = dict(rig.cameras)
    if name == rig.reference_camera:
        for n, c in rig.cameras.items():
            if n != name:
                cams[n] = CameraModel(n, c.K, c.dist, c.width, c.height, dR.T @ c.R_to_ref, dR.T @ c.T_to_ref,
                                      c.marker_size_mm, c.extra)
    else:
        c = rig.cameras[name]
        cams[name] = CameraModel(name, c.K, c.dist, c.width, c.height, c.R_to_ref @ dR,
                                 c.T_to_ref + np.asarray(shift_mm), c.marker_size_mm, c.extra)
    return Rig(rig.reference_camera, rig.marker_size_mm, cams, dict(rig.extra))


def rot_err_deg(Ra, Rb) -> float:
    return float(np.degrees(Rotation.from_matrix(np.asarray(Ra) @ np.asarray(Rb).T).magnitude()))


def fused_rmse(sim, rig) -> float:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_engine(sim.detections, rig, sim.layout, EngineOptions(zero="absolute", methods=("fused",),
                                                                        progress=False, segment_frame="proximal"))
    # absolute angles, true marker poses (the proximal markers' frames, as segment_frame above)
    e = res.angle_tensors["fused"].numpy() - sim.truth["angles_orient_mat"]
    return float(np.sqrt(np.nanmean(e**2)))


def test_unbumped_session_is_not_flagged(sim):
    chk = check_rig_on_detections(sim.detections, sim.rig)
    assert chk.flagged_names == [] and chk.excluded == []
    assert (chk.n_frames >= 10).all()
    assert float(chk.rotation_deg.max()) < 1.0


def test_bumped_camera_is_flagged_by_name_with_its_change(sim):
    chk = check_rig_on_detections(sim.detections, bumped(sim.rig, "cam1", 3.0))
    assert chk.flagged_names == ["cam1"]
    j = chk.camera_names.index("cam1")
    assert abs(float(chk.rotation_deg[j]) - 3.0) < 1.0
    # the estimate is the hand session's true pose (the simulator's rig), within 1°
    assert rot_err_deg(chk.R_est[j], sim.rig.cameras["cam1"].R_to_ref) < 1.0
    # the axis of the change, in the reference frame: R_rig dR R_rigᵀ's axis = R_rig AXIS, sign reversed
    # (the estimate undoes the bump)
    want = -3.0 * (sim.rig.cameras["cam1"].R_to_ref @ AXIS)
    assert np.linalg.norm(chk.rotvec_deg[j].numpy() - want) < 1.0
    msgs = chk.messages()
    assert len(msgs) == 1 and "'cam1'" in msgs[0] and "--recalibrate-from-hand" in msgs[0]
    assert chk.as_dict()["cameras"]["cam1"]["flagged"] is True


def test_bumped_reference_camera_is_flagged(sim):
    ref = sim.rig.reference_camera
    chk = check_rig_on_detections(sim.detections, bumped(sim.rig, ref, 3.0))
    assert chk.flagged_names == [ref]
    assert abs(float(chk.rotation_deg[chk.camera_names.index(ref)]) - 3.0) < 1.0


def test_shifted_camera_is_flagged_on_translation(sim):
    chk = check_rig_on_detections(sim.detections, bumped(sim.rig, "cam3", 0.0, shift_mm=(8.0, -6.0, 0.0)))
    j = chk.camera_names.index("cam3")
    assert chk.flagged_names == ["cam3"]
    assert abs(float(chk.translation_mm[j]) - 10.0) < 3.0


def test_recalibration_restores_the_unbumped_accuracy(sim):
    base = fused_rmse(sim, sim.rig)
    rig_b = bumped(sim.rig, "cam1", 3.0)
    worse = fused_rmse(sim, rig_b)
    chk = check_rig_on_detections(sim.detections, rig_b)
    rig_r = recalibrated_rig(rig_b, chk)
    assert rig_r.extra["recalibrated_from_hand"] == ["cam1"]
    assert rot_err_deg(rig_r.cameras["cam1"].R_to_ref, sim.rig.cameras["cam1"].R_to_ref) < 0.5
    fixed = fused_rmse(sim, rig_r)
    assert worse > 2 * base                      # the bump matters to the angles (the test can fail)
    assert abs(fixed - base) < 0.1 * base + 0.02, (base, worse, fixed)
    # the recalibrated rig passes the check
    assert check_rig_on_detections(sim.detections, rig_r).flagged_names == []


def test_recalibrated_reference_re_expresses_the_others(sim):
    ref = sim.rig.reference_camera
    rig_b = bumped(sim.rig, ref, 3.0)
    rig_r = recalibrated_rig(rig_b, check_rig_on_detections(sim.detections, rig_b))
    for n, c in sim.rig.cameras.items():
        if n != ref:
            assert rot_err_deg(rig_r.cameras[n].R_to_ref, c.R_to_ref) < 0.5, n
            assert np.linalg.norm(rig_r.cameras[n].T_to_ref - c.T_to_ref) < 5.0, n


def test_degenerate_inputs_give_nan_not_errors(sim):
    """A camera that shares nothing with the others has no estimate (NaN) and is never flagged."""
    rt = rig_tensors(sim.rig, sim.detections.camera_names)
    corners = torch.as_tensor(sim.detections.corners[:20])
    pos, vis = marker_positions(corners, rt.K, rt.dist, rt.size_factor, sim.rig.marker_size_mm)
    vis = vis.clone()
    vis[:, 0] = False
    chk = check_rig(marker_rays(corners, rt.K, rt.dist), pos, vis, rt.R, rt.T, rt.has_extrinsics, rt.reference,
                    min_frames=5)
    assert int(chk.n_frames[0]) == 0 and torch.isnan(chk.R_est[0]).all() and not bool(chk.flagged[0])
    with pytest.raises(InputError, match="cam0"):
        recalibrated_rig(sim.rig, chk, ["cam0"])


def test_angles_cli_reports_and_recalibrates(sim, tmp_path, capsys):
    import json

    from tensorhand.cli import main
    from tensorhand.io import save_detections, save_rig

    save_detections(tmp_path / "det.npz", sim.detections)
    save_rig(tmp_path / "bumped.json", bumped(sim.rig, "cam1", 3.0))
    args = ["angles", str(tmp_path / "det.npz"), "--rig", str(tmp_path / "bumped.json"), "--paper", "--methods",
            "orient_mat"]   # the cheapest engine run: the check and the rerun are what is tested here
    assert main(args + ["--out", str(tmp_path / "plain")]) == 0
    out = capsys.readouterr().out
    assert "problem [rig-check]: camera 'cam1'" in out and "--recalibrate-from-hand" in out
    plain = json.loads((tmp_path / "plain" / "selection.json").read_text())["rig_check"]
    assert plain["flagged"] == ["cam1"] and plain["recalibrated"] == []
    assert main(args + ["--out", str(tmp_path / "fixed"), "--recalibrate-from-hand"]) == 0
    fixed = json.loads((tmp_path / "fixed" / "selection.json").read_text())["rig_check"]
    assert fixed["recalibrated"] == ["cam1"] and fixed["after_recalibration"]["flagged"] == []
    R = np.asarray(fixed["rig"]["cameras"]["cam1"]["R_to_ref"])
    assert rot_err_deg(R, sim.rig.cameras["cam1"].R_to_ref) < 0.5


def test_camera_summary_table():
    from tensorhand.pipeline.camera_checks import camera_summary_table

    check = {"cameras": {"cam0": {"flagged": False, "rotation_change_deg": 0.12, "translation_change_mm": 0.4,
                                  "n_frames": 90},
                         "cam1": {"flagged": True, "rotation_change_deg": 2.98, "translation_change_mm": 0.3,
                                  "n_frames": 150}},
             "recalibrated": []}
    txt = camera_summary_table(
        ["cam0", "cam1"], "cam0",
        intrinsics={"cam0": {"rms_px": 0.091, "n_views": 40, "coverage_fraction": 0.25,
                            "uncertainty_corners_px": 514.0}, "cam1": {"rms_px": 0.0, "n_views": 0}},
        board={"cam1": {"mean_mm": 1.44, "sd_mm": 0.82, "mean_deg": 1.85, "sd_deg": 1.59}},
        sync={"cam0": {"offset_frames": 0.0, "reference": True}, "cam1": {"offset_frames": 12.37, "confidence": 8.2}},
        rig_check=check,
        problems=[{"stage": "rig-check", "camera": "cam1", "message": "moved"},
                  {"stage": "board", "camera": None, "message": "pattern"}])
    lines = txt.splitlines()
    assert lines[0].split()[0] == "camera" and len(lines) == 4
    assert "0.091" in lines[1] and "25" in lines[1] and "5.1e+02" in lines[1] and "ref" in lines[1]
    assert lines[2].split()[1] == "given"
    assert "1.44 ± 0.82" in lines[2] and "1.85 ± 1.59" in lines[2] and "12.37" in lines[2] and "8.2" in lines[2]
    assert "2.98" in lines[2] and "MOVED?" in lines[2] and lines[2].rstrip().endswith("1")
    assert lines[3].startswith("problems found: 2 (rig-check: 1, board: 1)")
    check["recalibrated"] = ["cam1"]
    assert "RECALIBRATED" in camera_summary_table(["cam0", "cam1"], "cam0", rig_check=check)
    assert camera_summary_table(["cam0"], "cam0").endswith("problems found: none")


def test_three_cameras_name_the_bumped_one():
    """With three cameras each check has two others; once the bumped one leaves, nobody else can be judged
    (one other camera triangulates nothing), and no innocent camera is flagged."""
    sim3 = simulate_session(SimConfig(n_frames=100, n_cameras=3, seed=2))
    assert check_rig_on_detections(sim3.detections, sim3.rig).flagged_names == []
    for cam in ("cam0", sim3.rig.reference_camera):
        chk = check_rig_on_detections(sim3.detections, bumped(sim3.rig, cam, 3.0))
        assert chk.flagged_names == [cam], (cam, chk.flagged_names)
        assert abs(float(chk.rotation_deg[chk.camera_names.index(cam)]) - 3.0) < 1.0
