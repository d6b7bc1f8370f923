"""The rig checked against the hand session on rendered video sessions (issue 15 item 4).

For each rendered session already processed by ``experiments/accuracy_video.py`` (its
``out_default/detections.npz`` — corners detected in the rendered videos — and ``rig.json`` — the rig
``process`` estimated from the board videos), every camera in turn is "knocked" by 3° about a random
axis (about its own centre) between the board and the hand recording: the rig handed to the check is
the board rig with that camera's extrinsics rotated, the detections are unchanged (the hand recording
saw the camera where the board rig has it). Recorded per case:

* which cameras :func:`tensorhand.rigcheck.check_rig_on_detections` flags (unbumped: should be none),
* the estimated rotation change against the applied 3°, and the recalibrated extrinsics against the
  board rig (what the recalibration should restore) and against the renderer's true extrinsics,
* angle errors of the engine (default options, fused and orient_mat) against the renderer's truth
  (:func:`tensorhand.testing.evaluate_video.evaluate_process_output`: relative to the true rest pose) with
  the board rig, the bumped rig and the recalibrated rig.

Usage::

    python experiments/rigcheck_video.py [--sessions DIR ...] [--out experiments/results/rigcheck_video]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from tensorhand.engine import EngineOptions, run_engine
from tensorhand.io import load_detections, load_rig
from tensorhand.io.outputs import write_outputs
from tensorhand.io.rig import CameraModel, Rig
from tensorhand.layout import load_layout
from tensorhand.rigcheck import check_rig_on_detections, recalibrated_rig
from tensorhand.testing.evaluate_video import evaluate_process_output

DEFAULT_SESSIONS = [f"/work/renders/accuracy_video/real_c5_f120_b200_k60_s{s}" for s in range(3)]


def bumped(rig: Rig, name: str, deg: float, axis: np.ndarray) -> Rig:
    """The board rig of a camera rotated by ``deg`` about ``axis`` (its own frame, about its centre) after the
    board recording; for the reference camera, the others expressed in its rotated frame."""
    dR = Rotation.from_rotvec(np.deg2rad(deg) * axis).as_matrix()
    cams = dict(rig.cameras)
    if name == rig.reference_camera:
        for n, c in rig.cameras.items():
            if n != name and c.has_extrinsics:
                cams[n] = CameraModel(n, c.K, c.dist, c.width, c.height, dR.T @ c.R_to_ref, dR.T @ c.T_to_ref,
                                      c.marker_size_mm, c.extra)
    else:
        c = rig.cameras[name]
        cams[name] = CameraModel(name, c.K, c.dist, c.width, c.height, c.R_to_ref @ dR, c.T_to_ref,
                                 c.marker_size_mm, c.extra)
    return Rig(rig.reference_camera, rig.marker_size_mm, cams, dict(rig.extra))


def rot_deg(Ra, Rb) -> float:
    return float(np.degrees(Rotation.from_matrix(np.asarray(Ra) @ np.asarray(Rb).T).magnitude()))


def relative_rig_error(rig: Rig, ref_rig: Rig) -> dict[str, float]:
    """Largest rotation (deg) between the cameras' relative poses of two rigs (frame-independent)."""
    names = [n for n, c in rig.cameras.items() if c.has_extrinsics or n == rig.reference_camera]

    def R(r, n):
        c = r.cameras[n]
        return np.eye(3) if n == r.reference_camera else c.R_to_ref

    worst = 0.0
    for a in names:
        for b in names:
            if a < b:
                worst = max(worst, rot_deg(R(rig, a).T @ R(rig, b), R(ref_rig, a).T @ R(ref_rig, b)))
    return {"max_relative_rotation_deg": worst}


def angle_errors(det, rig: Rig, layout, rdir: Path) -> dict[str, float]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_engine(det, rig, layout, EngineOptions(progress=False))
    with tempfile.TemporaryDirectory() as tmp:
        write_outputs(Path(tmp), res)
        ev = evaluate_process_output(tmp, rdir)
    out = {}
    for r in ev["angles"]:
        if r["truth"] == "marker" and r["dof"] == "flex_ext" and r["method"] in ("fused", "orient_mat"):
            out[f"{r['method']}_flex_ext_rmse_deg"] = r["rmse_deg"]
    return out


def one_session(rdir: Path, rng: np.random.Generator) -> dict:
    out = rdir / "out_default"
    det = load_detections(out / "detections.npz")
    rig = load_rig(out / "rig.json")
    layout = load_layout("right_hand")
    with np.load(rdir / "truth.npz") as z:
        R_true = z["R_to_ref"]
    names = list(det.camera_names)
    t0 = time.perf_counter()
    chk0 = check_rig_on_detections(det, rig, layout.marker_ids)
    res = {"session": str(rdir), "cameras": names, "reference": rig.reference_camera,
           "check_s": time.perf_counter() - t0,
           "unbumped": {"flagged": chk0.flagged_names, "check": chk0.as_dict(),
                        "angles": angle_errors(det, rig, layout, rdir)},
           "board_rig_vs_truth_deg": {n: rot_deg(rig.cameras[n].R_to_ref if n != rig.reference_camera else np.eye(3),
                                                 R_true[j]) for j, n in enumerate(names)},
           "bumps": []}
    for n in names:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        rb = bumped(rig, n, 3.0, axis)
        chk = check_rig_on_detections(det, rb, layout.marker_ids)
        j = names.index(n)
        row = {"camera": n, "axis": axis.tolist(), "flagged": chk.flagged_names,
               "estimated_change_deg": float(chk.rotation_deg[j]),
               "estimated_change_se_deg": float(chk.rotation_se_deg[j]),
               "estimated_translation_change_mm": float(chk.translation_mm[j]),
               "angles_bumped": angle_errors(det, rb, layout, rdir)}
        if n in chk.flagged_names:
            rr = recalibrated_rig(rb, chk, [n])
            row["recalibrated_vs_board_rig"] = relative_rig_error(rr, rig)
            if n != rig.reference_camera:
                row["recalibrated_vs_truth_deg"] = rot_deg(rr.cameras[n].R_to_ref, R_true[j])
            row["angles_recalibrated"] = angle_errors(det, rr, layout, rdir)
            row["flagged_after_recalibration"] = check_rig_on_detections(det, rr, layout.marker_ids).flagged_names
        res["bumps"].append(row)
        print(f"{rdir.name} {n}: flagged {row['flagged']}, est {row['estimated_change_deg']:.2f} deg, "
              f"angles {row['angles_bumped']} -> {row.get('angles_recalibrated')}", flush=True)
    return res


def markdown(results: list[dict]) -> str:
    L = ["# Rig checked against the hand session: rendered video sessions", "",
         "Each camera in turn rotated by 3° (random axis) in the board rig; detections from the rendered "
         "videos (`experiments/accuracy_video.py` sessions, 5 cameras, 120 frames). flex_ext RMSE against the "
         "marker-pose truth (relative to the true rest pose), engine defaults.", "",
         "| session | camera | flagged | est. change (deg) | recal. vs board rig (deg) | recal. vs truth (deg) | "
         "fused RMSE board / bumped / recal. | orient_mat RMSE board / bumped / recal. |",
         "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        a0 = r["unbumped"]["angles"]
        L.append(f"| {Path(r['session']).name} | (none) | {', '.join(r['unbumped']['flagged']) or '-'} | | | | "
                 f"{a0.get('fused_flex_ext_rmse_deg', float('nan')):.2f} | "
                 f"{a0.get('orient_mat_flex_ext_rmse_deg', float('nan')):.2f} |")
        for b in r["bumps"]:
            ab, ar = b["angles_bumped"], b.get("angles_recalibrated", {})

            def g(d, k):
                v = d.get(k)
                return "-" if v is None else f"{v:.2f}"

            rv = b.get("recalibrated_vs_board_rig", {}).get("max_relative_rotation_deg")
            L.append(f"| {Path(r['session']).name} | {b['camera']}{' (ref)' if b['camera'] == r['reference'] else ''} | "
                     f"{', '.join(b['flagged']) or '-'} | {b['estimated_change_deg']:.2f} ± "
                     f"{b['estimated_change_se_deg']:.2f} | {'-' if rv is None else f'{rv:.2f}'} | "
                     f"{g(b, 'recalibrated_vs_truth_deg')} | "
                     f"{g(a0, 'fused_flex_ext_rmse_deg')} / {g(ab, 'fused_flex_ext_rmse_deg')} / "
                     f"{g(ar, 'fused_flex_ext_rmse_deg')} | {g(a0, 'orient_mat_flex_ext_rmse_deg')} / "
                     f"{g(ab, 'orient_mat_flex_ext_rmse_deg')} / {g(ar, 'orient_mat_flex_ext_rmse_deg')} |")
    return "\n".join(L) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sessions", nargs="*", default=DEFAULT_SESSIONS)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "rigcheck_video")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    results = [one_session(Path(s), rng) for s in args.sessions]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    Path(f"{args.out}.json").write_text(json.dumps({"commit": commit, "results": results}, indent=1, default=float))
    Path(f"{args.out}.md").write_text(markdown(results) + f"\nAt commit {commit}.\n")
    print(markdown(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
