"""Calibration default and sub-frame offsets on a rendered session (issue 9, items 5 and 6); intrinsics
coverage on simulated checkerboard views (issue 15, item 1).

Usage: python experiments/calib_video.py RENDER_DIR [--out DIR] [--reuse]
       python experiments/calib_video.py --coverage [--out FILE.json]

``--coverage``: simulated checkerboard corners (9x6 inner, 20 mm; ``cv2.projectPoints`` of the true camera
+ 0.1 px noise; 40 views) for two cameras (960x540 f 1000 k1 -0.15 k2 0.04; 2560x1440 f 900 k1 -0.3 k2 0.1)
and two view sets (``central``: every corner in the middle half of the image; ``spread``: board centres over
the middle half, 35-70 % of the width): the held-out RMS of each distortion model, the chosen one, the error
against the true model at the image corners and edge midpoints (px) of the chosen (also after the rotation that
best aligns it with the truth over the covered regions) and of every model, the
bootstrap spread there, the coverage fraction and the calibration's warning.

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
from tensorhand.pipeline.process import ProcessOptions, process_session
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


def coverage_experiment(out: Path | None) -> dict:
    from tensorhand.synth.render import RenderCamera, checkerboard_poses, project_truth
    from tensorhand.video.intrinsics import (DISTORTION_MODELS, PROBE_NAMES, calibrate_views, calibration_coverage,
                                             coverage_warning, model_error_px)
    from tensorhand.video.intrinsics.coverage import _probes

    inner, sq = (9, 6), 20.0
    obj = np.array([[(i + 1) * sq, (j + 1) * sq, 0] for j in range(inner[1]) for i in range(inner[0])], float)
    res = {"probes": list(PROBE_NAMES)}
    for W, H, f, k1, k2 in ((960, 540, 1000.0, -0.15, 0.04), (2560, 1440, 900.0, -0.3, 0.1)):
        K = np.array([[f, 0, W / 2 - 0.5], [0, f, H / 2 - 0.5], [0, 0, 1.0]])
        d = np.array([k1, k2, 0, 0, 0.0])
        cam = RenderCamera("c", K, d, W, H)
        for case in ("central", "spread"):
            rng = np.random.default_rng(1)
            central = case == "central"
            R, t = checkerboard_poses(cam, inner, sq, 400 if central else 40, rng,
                                      fill=(0.2, 0.3) if central else (0.35, 0.7))
            pts = []
            for Ri, ti in zip(R, t):
                p = project_truth(obj @ Ri.T + ti, cam)
                if central and not ((p[:, 0] > 0.25 * W) & (p[:, 0] < 0.75 * W) & (p[:, 1] > 0.25 * H)
                                    & (p[:, 1] < 0.75 * H)).all():
                    continue
                pts.append((p + rng.normal(0, 0.1, p.shape)).astype(np.float32))
                if len(pts) == 40:
                    break
            t0 = time.perf_counter()
            intr, cov = calibration_coverage(pts, inner, sq, (W, H))
            wall = time.perf_counter() - t0
            pr = _probes((W, H), (8, 8))[:8]
            per_model = {m: model_error_px(pr, K, d, (i := calibrate_views(pts, inner, sq, (W, H), fl)).K,
                                           i.dist).round(2).tolist() for m, fl in DISTORTION_MODELS.items()}
            key = f"{W}x{H}/{case}"
            res[key] = {"views": len(pts), "wall_s": wall, "chosen": cov.distortion_model,
                        "heldout_rms_px": cov.heldout_rms, "rms_px": intr.rms,
                        "error_px": model_error_px(pr, K, d, intr.K, intr.dist).round(2).tolist(),
                        "error_aligned_px": model_error_px(pr, K, d, intr.K, intr.dist, _probes((W, H), (8, 8))[8:][
                            cov.counts.reshape(-1) > 0]).round(2).tolist(),
                        "error_px_per_model": per_model, "spread_px": np.round(cov.spread_px, 2).tolist(),
                        "coverage_fraction": cov.fraction, "warning": coverage_warning(cov)}
            print(key, json.dumps({k: v for k, v in res[key].items() if k != "warning"}, default=float),
                  "warns" if res[key]["warning"] else "no warning")
    if out is not None:
        out.write_text(json.dumps(res, indent=1, default=float))
    return res


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--coverage", action="store_true", help="the intrinsics coverage experiment (no RENDER_DIR)")
    ap.add_argument("render", type=Path, nargs="?")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--reuse", action="store_true", help="reuse an existing processed folder")
    ap.add_argument("--jobs", type=int, default=1)
    args = ap.parse_args()
    if args.coverage:
        coverage_experiment(args.out)
        return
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
    from tensorhand.pipeline.board_refine import refinement_regressions
    det_b = load_detections(out / "board_detections.npz")
    sb = subframe_shifts(det_b.extra["frame_offsets_exact"], det_b.extra["frame_offsets"])
    cb, _ = resample_to_reference_times(det_b.corners, sb)
    det_bs = Detections(cb, det_b.marker_ids, det_b.camera_names, det_b.fps, dict(det_b.extra))
    from tensorhand.pipeline.calibration import calibrate_rig_from_board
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
