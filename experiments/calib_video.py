"""Calibration default and sub-frame offsets on a rendered session (issue 9, items 5 and 6).

Usage: python experiments/calib_video.py RENDER_DIR [--out DIR] [--reuse]

Runs ``tensorhand process`` (defaults, but ``subframe=False`` so that the raw
rounded-offset detections are kept; the sub-frame resampling is then applied
here to the same detections) and reports, against the renderer's truth
(truth.npz: true extrinsics; truth_render.json: true offsets):

* rig errors per camera (rotation deg, translation mm, marker size % of the
  true printed size) of ``rig_closed_form.json`` and of ``rig.json`` (board BA),
  both from the rounded-offset board detections, and of both again from the
  board detections resampled to the reference's frame times (the default path);
* the registered-marker residuals (the paper's Table 2) and reprojection RMS
  before/after the BA, BA compile and solve time;
* angle RMSE of every method against the true marker-pose angles (relative to
  the true rest pose, and with each series' median error removed) with the
  closed-form rig / the refined rig, with and without sub-frame resampling.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path

import numpy as np

from tensorhand.engine import EngineOptions, run_engine
from tensorhand.io import Detections, load_detections, load_rig
from tensorhand.layout import load_layout
from tensorhand.video.process import ProcessOptions, process_session
from tensorhand.video.subframe import resample_to_reference_times, subframe_shifts

DOFS = ["flex_ext", "rad_uln", "self_rot"]


def rig_errors(rig, truth, true_size):
    names = [str(n) for n in truth["camera_names"]]
    out = {}
    for j, n in enumerate(names):
        c = rig.cameras.get(n)
        if c is None or not c.has_extrinsics:
            out[n] = None
            continue
        dR = truth["R_to_ref"][j].T @ c.R_to_ref
        ang = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
        out[n] = {"rot_deg": ang, "trans_mm": float(np.linalg.norm(c.T_to_ref - truth["T_to_ref"][j])),
                  "size_mm": float(c.marker_size_mm or rig.marker_size_mm),
                  "size_pct": 100 * ((c.marker_size_mm or rig.marker_size_mm) / true_size - 1)}
    return out


TRUTH_KEY = {"orient_mat": ("angles_orient_mat", DOFS), "fused": ("angles_orient_mat", DOFS),
             "pos": ("angles_pos_paper", DOFS[:2]), "orient_x": ("angles_orient_x_paper", DOFS[:2])}


def rmse_vs_truth(df, truth, method):
    """Per DOF: RMSE (deg) against the truth relative to the true rest pose (frame 0), and the same
    with each series' median error removed (``debiased``: what is left once the zero is right)."""
    key, dofs = TRUTH_KEY[method]
    jn = [str(x) for x in truth["joint_names"]]
    T = truth[key]
    res = {}
    for d in dofs:
        errs, deb = [], []
        for j, g in df[(df["method"] == method) & (df["dof"] == d)].groupby("joint", observed=True):
            a, f = g["angle_deg"].to_numpy(), g["frame"].to_numpy()
            ok = np.isfinite(a)
            if not ok.any():
                continue
            t = T[f, jn.index(j), dofs.index(d)] - T[0, jn.index(j), dofs.index(d)]
            e = a[ok] - t[ok]
            errs.append(e)
            deb.append(e - np.median(e))
        if errs:
            e, b = np.concatenate(errs), np.concatenate(deb)
            res[d] = {"rmse": float(np.sqrt(np.mean(e ** 2))), "debiased": float(np.sqrt(np.mean(b ** 2))),
                      "n": int(e.size)}
    return res


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("render", type=Path)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--reuse", action="store_true", help="reuse an existing processed folder")
    ap.add_argument("--jobs", type=int, default=1)
    args = ap.parse_args()
    out = args.out or args.render / "proc_calib"
    warnings.simplefilter("ignore")
    if not (args.reuse and (out / "process_report.json").exists()):
        t = time.perf_counter()
        process_session(args.render / "session.yaml", out,
                        ProcessOptions(jobs=args.jobs, progress=False, plots=False, subframe=False))
        print(f"process: {time.perf_counter() - t:.1f} s")
    truth = dict(np.load(args.render / "truth.npz"))
    tr = json.loads((args.render / "truth_render.json").read_text())
    true_size = float(json.loads(json.dumps(tr["sim_config"]))["marker_size_mm"])
    rep = json.loads((out / "process_report.json").read_text())
    board = json.loads((out / "board_report.json").read_text())
    cf, rf = load_rig(out / "rig_closed_form.json"), load_rig(out / "rig.json")
    import subprocess
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                           text=True).stdout.split()[1::2]
    res = {"code": {"git_head": head, "modified": dirty, "time_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())},
           "rig_used": board.get("rig_used"), "timings": rep["timings"],
           "rig_errors": {"closed_form": rig_errors(cf, truth, true_size)}}
    ba = board.get("bundle_adjustment", {})
    res["ba_solver"] = ba.get("solver")
    res["problems"] = [p for p in rep["problems"] if p["stage"].startswith("board")]
    # the refined rig (rerun here when process rejected it)
    if board.get("rig_used") == "bundle_adjustment":
        ba_rig, ba_cams = rf, ba["cameras"]
    else:
        from tensorhand.ba import refine_board_session
        from tensorhand.board import BoardSpec
        det_b = load_detections(out / "board_detections.npz")
        bspec = BoardSpec(**json.loads((out / "board.json").read_text()))
        ref = refine_board_session(det_b, cf, bspec)
        ba_rig, ba_cams = ref.rig, ref.report["cameras"]
    res["rig_errors"]["bundle_adjustment"] = rig_errors(ba_rig, truth, true_size)
    # the default path: the board detections resampled to the reference's frame times too (the board moves)
    from tensorhand.ba import refine_board_session
    from tensorhand.board import BoardSpec
    from tensorhand.video.process import refinement_regressions
    det_b = load_detections(out / "board_detections.npz")
    sb = subframe_shifts(det_b.extra["frame_offsets_exact"], det_b.extra["frame_offsets"])
    cb, _ = resample_to_reference_times(det_b.corners, sb)
    det_bs = Detections(cb, det_b.marker_ids, det_b.camera_names, det_b.fps, dict(det_b.extra))
    from tensorhand.intercalib import calibrate_rig_from_board
    cf_s = calibrate_rig_from_board(det_bs, cf, BoardSpec(**json.loads((out / "board.json").read_text())))[0]
    t = time.perf_counter()
    ref_s = refine_board_session(det_bs, cf_s, BoardSpec(**json.loads((out / "board.json").read_text())))
    res["ba_subframe_board"] = {"wall_s": time.perf_counter() - t, "solver": ref_s.report["solver"],
                                "accepted": not refinement_regressions(ref_s.report),
                                "regressions": refinement_regressions(ref_s.report),
                                "board_shift_frames": dict(zip(det_b.camera_names, sb.tolist()))}
    res["rig_errors"]["closed_form_subframe_board"] = rig_errors(cf_s, truth, true_size)
    res["rig_errors"]["bundle_adjustment_subframe_board"] = rig_errors(ref_s.rig, truth, true_size)
    res["table2"] = {n: {k: c.get(k) for k in ("registered_before", "registered_after", "registered_board_before",
                                                 "registered_board_after", "reprojection_before",
                                                 "reprojection_after")} for n, c in ba_cams.items()}
    # angles: closed form vs refined rig, rounded vs sub-frame offsets
    det = load_detections(out / "detections.npz")
    exact = np.array([rep.get("subframe", {}).get("hand", {}).get("shift_frames", {}).get(n, 0.0)
                      for n in det.camera_names])
    res["subframe_shift_frames"] = dict(zip(det.camera_names, exact.tolist()))
    layout = load_layout("right_hand")
    resampled, interp = resample_to_reference_times(det.corners, exact)
    det_s = Detections(resampled, det.marker_ids, det.camera_names, det.fps, dict(det.extra))
    res["interpolated_fraction"] = float(interp.sum() / max(det.visible.sum(), 1))
    ang = {}
    for rn, rig in (("closed_form", cf), ("bundle_adjustment", ba_rig),
                    ("bundle_adjustment_subframe_board", ref_s.rig)):
        for dn, d in (("rounded", det), ("subframe", det_s)):
            df = run_engine(d, rig, layout, EngineOptions(progress=False)).angles
            ang[f"{rn}/{dn}"] = {m: rmse_vs_truth(df, truth, m) for m in TRUTH_KEY if (df["method"] == m).any()}
    res["angle_rmse_deg"] = ang
    print(json.dumps(res, indent=1, default=float))
    (out / "calib_video.json").write_text(json.dumps(res, indent=1, default=float))


if __name__ == "__main__":
    main()
