"""Rendered session → ``tensorhand process`` → angles against the simulator's truth.

Truth comes from the simulator (true marker rotations → orient-mat angles,
true start frames → offsets, true K), never from the code under test.
"""

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from tensorhand.cli import main
from tensorhand.io import load_detections, load_rig
from tensorhand.video.sync import DEFAULT_MIN_CONFIDENCE
from tensorhand.layout import load_layout
from tensorhand.video.detect import DetectorSettings
from tensorhand.video.jobs import assemble_detections, detect_cameras
from tensorhand.video.intrinsics import load_intrinsics
from tensorhand.pipeline.process import ProcessOptions, process_session
from tensorhand.synth.render import write_video

DOFS = ["flex_ext", "rad_uln", "self_rot"]
pytestmark = pytest.mark.slow  # renders and processes a small session (~20 s on 2 cores)


# ``processed`` (tests/conftest.py): the interrupted run, then the resumed one with filter and exports


def _rmse_vs_truth(df, truth, method="orient_mat", key="angles_orient_mat", out=None):
    """RMSE (deg) against the truth zeroed like the engine: over each series' resting window recorded in
    ``out/selection.json`` (``rest``: median of the frames it used) or, without it, at the first measured frame."""
    jn = list(truth["joint_names"])
    T = truth[key]
    rest = json.loads((out / "selection.json").read_text()).get("rest", {}).get(method, {}) if out else {}
    errs = []
    for (j, d), g in df[df["method"] == method].groupby(["joint", "dof"], observed=True):
        a = g["angle_deg"].to_numpy()
        f = g["frame"].to_numpy()
        ok = np.isfinite(a)
        if not ok.any():
            continue
        ji, di = jn.index(j), DOFS.index(d)
        w = rest.get(j, {}).get(d)
        if w is not None and w["n_frames"] > 0:
            win = f[ok][(f[ok] >= w["first_frame"]) & (f[ok] <= w["last_frame"])]
            zero = np.median(T[win, ji, di]) if win.size else T[f[ok][0], ji, di]
        else:
            zero = T[f[ok][0], ji, di]  # the engine reports relative to the first measured frame
        errs.append(a[ok] - (T[f, ji, di] - zero)[ok])
    e = np.concatenate(errs)
    return float(np.sqrt(np.mean(e ** 2))), e.size


def test_offsets_exact_to_the_frame(processed, rendered):
    out, rep = processed
    assert rep["offsets"] == rendered["offsets"]
    sync = json.loads((out / "sync.json").read_text())
    for kind in ("hand", "board"):
        for cam, c in sync[kind]["cameras"].items():
            if not c.get("reference"):
                assert abs(c["offset_exact_frames"] - rendered["offsets"][kind][cam]) < 0.1
                assert c["confidence"] > 3 * DEFAULT_MIN_CONFIDENCE  # far above the gate (the peak ratio)


def test_intrinsics_from_checkerboard_video_within_1pct(processed, rendered):
    out, _ = processed
    K = load_intrinsics(out / "intrinsics" / "cam0.yaml").K
    assert abs(K[0, 0] / rendered["K"][0][0, 0] - 1) < 0.01
    assert abs(K[1, 1] / rendered["K"][0][1, 1] - 1) < 0.01


def test_orient_mat_angles_within_3deg_rmse(processed, rendered):
    out, rep = processed
    df = pd.read_parquet(out / "angles.parquet")
    rmse, n = _rmse_vs_truth(df, rendered["truth"], out=out)
    assert n > 500  # most joints measured in most frames
    assert rmse < 3.0, rmse
    assert not [p for p in rep["problems"] if p["stage"] != "engine"], rep["problems"]  # front end: all clean


def test_outputs_written(processed):
    out, rep = processed
    for name in ("angles.parquet", "angles.csv", "rig.json", "rig_closed_form.json", "board.json", "detections.npz",
                 "board_detections.npz", "selection.json", "sync.json", "board_report.json", "process_report.json",
                 "plots/marker_counts.png", "plots/angles_flex_ext.png", "report.html",
                 "export/fused_butter6hz.c3d", "export/fused_butter6hz.mot", "export/markers_butter6hz.trc"):
        assert (out / name).is_file(), name
    assert str(out / "report.html") in rep["files"] and not any(p["stage"] == "report" for p in rep["problems"])
    html = (out / "report.html").read_text()
    assert "<html" in html.lower() and rep["reference_camera"] in html
    df = pd.read_parquet(out / "angles.parquet")
    sel = json.loads((out / "selection.json").read_text())
    assert sel["filter"] and "angle_filtered_deg" in df.columns
    raw, filt = df["angle_deg"].to_numpy(), df["angle_filtered_deg"].to_numpy()
    both = np.isfinite(raw) & np.isfinite(filt)
    assert both.mean() > 0.3 and 0 < np.abs(raw[both] - filt[both]).mean() < 2.0  # smoothed, not replaced
    rig = load_rig(out / "rig.json")
    assert all(c.has_extrinsics for c in rig.cameras.values())
    board = json.loads((out / "board_report.json").read_text())
    for cam, c in board["cameras"].items():
        if c["residuals"] is not None:  # the paper's Table 2: registered points, mean ± SD mm and deg
            assert c["residuals"]["n"] > 50 and c["residuals"]["mean_mm"] < 10 and c["residuals"]["mean_deg"] < 6


def test_resumed_detection_equals_uninterrupted_run(processed, rendered, tmp_path):
    out, rep = processed
    d = rendered["dir"]
    from tensorhand.board import BoardSpec
    sess = yaml.safe_load((d / "session.yaml").read_text())
    board = BoardSpec(**sess["board"])
    names = rendered["camera_names"]
    # the same chunks as the processed run (chunk_frames is part of the detection fingerprint: keyframes, and the
    # markers followed by the edge fit between them, depend on it)
    res = detect_cameras({n: d / "videos" / f"{n}_board.mp4" for n in names}, board.marker_ids, tmp_path,
                         DetectorSettings(), chunk_frames=16, jobs=1, show_progress=False)
    fresh = assemble_detections({n: r[0] for n, r in res.items()}, names, board.marker_ids, 30.0,
                                rendered["offsets"]["board"], reference_camera=sess["reference_camera"])
    resumed = load_detections(out / "board_detections.npz")
    np.testing.assert_array_equal(resumed.corners, fresh.corners)


def _strip_audio(src: Path, dst: Path) -> None:
    import av

    with av.open(str(src)) as i, av.open(str(dst), "w") as o:
        s_in = i.streams.video[0]
        s_out = o.add_stream_from_template(s_in) if hasattr(o, "add_stream_from_template") else \
            o.add_stream(template=s_in)
        for pkt in i.demux(s_in):
            if pkt.dts is None:
                continue
            pkt.stream = s_out
            o.mux(pkt)


def _session_absolute(d):
    """The rendered session.yaml as a dict, its per-camera paths made absolute (so it can be written elsewhere)."""
    sess = yaml.safe_load((d / "session.yaml").read_text())
    for c in sess["cameras"].values():
        for k in list(c):
            c[k] = str(d / c[k])
    return sess


def test_bad_input_named_and_rest_computed(processed, rendered, tmp_path, capsys):
    out, _ = processed
    d = rendered["dir"]
    sess = _session_absolute(d)
    _strip_audio(d / "videos" / "cam0_board.mp4", tmp_path / "cam0_board_silent.mp4")
    sess["cameras"]["cam0"]["board_video"] = str(tmp_path / "cam0_board_silent.mp4")
    sess["cameras"]["cam2"]["hand_video"] = str(tmp_path / "missing_cam2.mp4")
    write_video(tmp_path / "cam3_25fps.mp4", [np.zeros((540, 960), np.uint8)] * 5, 25, 960, 540, None)
    sess["cameras"]["cam3"] = {"hand_video": str(tmp_path / "cam3_25fps.mp4"),
                               "intrinsics": str(d / "calib" / "cam1.yaml")}
    yml = tmp_path / "session.yaml"
    yml.write_text(yaml.safe_dump(sess))
    res = tmp_path / "out"
    shutil.copytree(out / "work", res / "work")  # unchanged videos resume from the finished chunks
    shutil.copytree(out / "intrinsics", res / "intrinsics")
    assert main(["process", str(yml), "--out", str(res), "--jobs", "1", "--quiet", "--no-plots", "--no-refine",
                 "--allow-partial"]) == 0  # only the reference is registered: an outcome check fails
    rep = json.loads((res / "process_report.json").read_text())
    msgs = " | ".join(p["message"] for p in rep["problems"])
    assert "'cam2'" in msgs and "missing_cam2.mp4" in msgs and "not found" in msgs
    assert "'cam0'" in msgs and "cam0_board_silent.mp4" in msgs and "no audio" in msgs
    assert "'cam3'" in msgs and "cam3_25fps.mp4" in msgs and "25.000 fps" in msgs
    # what can be computed is: cam0 + cam1 hand detections, cam2's extrinsics from the board, angles
    assert rep["cameras"] == ["cam0", "cam1"]
    det = load_detections(res / "detections.npz")
    assert det.camera_names == ["cam0", "cam1"] and det.visible[:, 0].sum() > 100
    rig = load_rig(res / "rig.json")
    assert not rig.cameras["cam0"].has_extrinsics and rig.cameras["cam2"].has_extrinsics
    df = pd.read_parquet(res / "angles.parquet")
    # only the reference camera is registered, so Algorithm 1 cannot decide and the engine leaves the
    # orient-mat solutions undecided (the paper's manual step); the position method needs no choice
    assert df[df["method"] == "pos"]["angle_deg"].notna().sum() > 100
    assert "problem" in capsys.readouterr().out


@pytest.mark.parametrize("extra, needle", [(["--export", "c3d", "--methods", "orient_mat"], "--export-method"),
                                            (["--filter", "butterworth:20"], "--filter"),
                                            (["--export", "xyz"], "--export")])
def test_export_and_filter_options_checked_before_any_work(rendered, tmp_path, capsys, extra, needle):
    """A method not computed, a cut-off above Nyquist (30 fps), an unknown format: exit 2 at once, nothing
    written (no detection work folder either)."""
    res = tmp_path / "o"
    assert main(["process", str(rendered["dir"] / "session.yaml"), "--out", str(res), "--quiet"] + extra) == 2
    assert needle in capsys.readouterr().err
    assert not (res / "work").exists() and not (res / "angles.parquet").exists()


def test_reference_camera_without_video_is_fatal(rendered, tmp_path, capsys):
    sess = _session_absolute(rendered["dir"])
    sess["cameras"][sess["reference_camera"]]["hand_video"] = str(tmp_path / "gone.mp4")
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(sess))
    assert main(["process", str(tmp_path / "s.yaml"), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "reference camera" in err and "gone.mp4" in err


def test_explicit_offsets_give_the_same_detections(processed, rendered, tmp_path):
    out, _ = processed
    d = rendered["dir"]
    sess = _session_absolute(d)
    sess["sync"] = {"offsets": rendered["offsets"]}
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(sess))
    res = tmp_path / "out"
    shutil.copytree(out / "work", res / "work")
    shutil.copytree(out / "intrinsics", res / "intrinsics")
    process_session(tmp_path / "s.yaml", res, ProcessOptions(jobs=1, progress=False, chunk_frames=16, plots=False,
                                                             refine=False))
    np.testing.assert_array_equal(load_detections(res / "detections.npz").corners,
                                  load_detections(out / "detections.npz").corners)
    assert json.loads((res / "sync.json").read_text())["hand"]["method"] == "offsets"


def test_board_never_seen_by_a_camera(processed, rendered, tmp_path):
    out, _ = processed
    d = rendered["dir"]
    sess = _session_absolute(d)
    sess["cameras"]["cam2"]["board_video"] = str(d / "videos" / "cam0_checker.mp4")  # no ArUco marker in it
    sess["sync"] = {"offsets": rendered["offsets"]}
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(sess))
    res = tmp_path / "out"
    shutil.copytree(out / "work", res / "work")
    shutil.copytree(out / "intrinsics", res / "intrinsics")
    rep = process_session(tmp_path / "s.yaml", res, ProcessOptions(jobs=1, progress=False, chunk_frames=16,
                                                                   plots=False, refine=False))
    msgs = [p["message"] for p in rep["problems"] if p["stage"] == "board"]
    assert any("'cam2'" in m and "never saw the board" in m and "cam0_checker.mp4" in m for m in msgs), msgs
    rig = load_rig(res / "rig.json")
    assert not rig.cameras["cam2"].has_extrinsics and rig.cameras["cam0"].has_extrinsics
    df = pd.read_parquet(res / "angles.parquet")
    rmse, n = _rmse_vs_truth(df, rendered["truth"], out=res)
    assert n > 300 and rmse < 3.0  # cam0 + cam1 registered: the engine still decides and measures


def _rig_errors(rig, truth):
    """Per non-reference camera: (rotation deg, translation mm) against the renderer's true extrinsics."""
    out = {}
    for j, n in enumerate(str(x) for x in truth["camera_names"]):
        c = rig.cameras[n]
        dR = truth["R_to_ref"][j].T @ c.R_to_ref
        out[n] = (float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))),
                  float(np.linalg.norm(c.T_to_ref - truth["T_to_ref"][j])))
    return out


def test_board_bundle_adjustment_is_the_default_and_better(processed, rendered):
    """rig.json is the board BA's, closer to the renderer's truth than rig_closed_form.json, with lower
    reprojection RMS and registered-marker residuals (whole-board poses; the paper's per-marker angle too)."""
    out, rep = processed
    board = json.loads((out / "board_report.json").read_text())
    assert rep["rig_used"] == board["rig_used"] == "bundle_adjustment", rep["problems"]
    ba = board["bundle_adjustment"]
    assert ba["accepted"] and ba["solver"]["success"]
    truth = rendered["truth"]
    cf, rf = _rig_errors(load_rig(out / "rig_closed_form.json"), truth), _rig_errors(load_rig(out / "rig.json"), truth)
    ref = str(truth["camera_names"][int(truth["reference"])])
    for n in cf:
        if n == ref:
            continue
        assert rf[n][0] < 0.5 * cf[n][0] and rf[n][1] < 0.5 * cf[n][1], (n, cf[n], rf[n])
        assert rf[n][0] < 0.3 and rf[n][1] < 1.0, (n, rf[n])
        c = ba["cameras"][n]
        b, a = c["registered_before"], c["registered_after"]
        assert a["mean_deg"] < b["mean_deg"]
        wb, wa = c["registered_board_before"], c["registered_board_after"]
        assert wb["n"] > 5 and wa["mean_mm"] < wb["mean_mm"] and wa["mean_deg"] < wb["mean_deg"]
    for n, c in ba["cameras"].items():
        assert c["reprojection_after"]["rms_px"] < c["reprojection_before"]["rms_px"]
    # rig.json's sizes mean the same as the closed form's: apparent / true side x s0, within the corners' bias
    rig = load_rig(out / "rig.json")
    true_size = float(yaml.safe_load((rendered["dir"] / "session.yaml").read_text())["marker_size_mm"])
    assert all(abs(c.marker_size_mm / true_size - 1) < 0.05 for c in rig.cameras.values())
    from tensorhand.board import BoardSpec
    assert BoardSpec(**json.loads((out / "board.json").read_text())).marker_ids.size > 0


def test_a_worse_bundle_adjustment_is_rejected_with_a_problem(processed, rendered):
    """A board spec that does not match the video (the other marker pattern, ``legacy`` flipped) makes the
    BA worse: the closed-form rig is kept and the cameras are named."""
    from tensorhand.board import BoardSpec
    from tensorhand.pipeline.board_refine import refine_board_rig

    out, _ = processed
    good = BoardSpec(**json.loads((out / "board.json").read_text()))
    broken = BoardSpec(**{**json.loads((out / "board.json").read_text()), "legacy": not good.legacy})
    assert not np.allclose(broken.marker_corners(), good.marker_corners())
    det_b = load_detections(out / "board_detections.npz")
    cf = load_rig(out / "rig_closed_form.json")
    rig, report, problems = refine_board_rig(det_b, cf, broken)
    assert not report["accepted"]
    for n, c in cf.cameras.items():
        assert rig.cameras[n] is c
    named = {c for c, m in problems if c is not None and "closed-form rig is kept" in m}
    assert named, problems
