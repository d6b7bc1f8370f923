"""Hand-session bundle adjustment on a simulated session: run time, convergence, angles vs truth, joint limits.

Simulates a hand session (``tensorhand.synth``, markers come and go: about a
quarter of the (frame, marker) pairs are seen by no camera) and runs
:func:`tensorhand.ba.refine_hand_session` without and with the joint-limit
prior (``--joint-limits`` of ``tensorhand refine --hand``), from the true rig
and from the closed-form rig of the simulated board session. Reports per run:
wall time (compile and solve), outer LM steps, the optimistix result, the
rig error vs the truth, the orient-mat angles (SPEC §4.6) from the refined
marker poses vs the simulator's truth (same definition, from the true marker
poses), and the fraction of (frame, joint, DOF) angles outside the layout's
``limits_deg`` (by more than 0.5°), before (the starting poses) and after.

Usage::

    python experiments/bench_hand_ba.py [--frames 300] [--cameras 5] [--seed 0] [--starts true,closed_form]

Writes ``experiments/results/hand_ba.json`` and prints a Markdown table
(copied into ``experiments/results/hand_ba.md``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
import warnings
from pathlib import Path

import numpy as np

import tensorhand.ba as ba
import jax.numpy as jnp

from tensorhand.ba.hand import hand_problem
from tensorhand.ba.session import object_poses_np
from tensorhand.layout import DOFS
from tensorhand.synth import SimConfig, simulate_board_session, simulate_session

OUT = Path(__file__).parent / "results" / "hand_ba.json"
TOL_DEG = 0.5


def _poses_fm(R: np.ndarray, objects: np.ndarray, seen: np.ndarray, F: int, M: int) -> np.ndarray:
    """(G, P, 3, 3) object rotations → (F, M, 3, 3), NaN where unseen."""
    out = np.full((F, M, 3, 3), np.nan)
    o, s = objects.reshape(-1, 2), seen.reshape(-1)
    out[o[s, 0], o[s, 1]] = R.reshape(-1, 3, 3)[s]
    return out


def _angles(R_fm: np.ndarray, layout, marker_ids) -> np.ndarray:
    idx = layout.indices(marker_ids)
    prx, dis = idx.seg_prox[idx.joint_prox], idx.seg_prox[idx.joint_dist]
    return np.asarray(ba.orient_mat_angles(jnp.asarray(R_fm[:, prx]), jnp.asarray(R_fm[:, dis]),
                                           layout.handedness_sign))


def _limits(layout) -> tuple[np.ndarray, np.ndarray]:
    J = len(layout.joints)
    lo, hi = np.full((J, 3), -np.inf), np.full((J, 3), np.inf)
    for k, j in enumerate(layout.joints):
        for d, (a, b) in j.limits_deg.items():
            lo[k, DOFS.index(d)], hi[k, DOFS.index(d)] = a, b
    return lo, hi


def _angle_stats(ang: np.ndarray, truth: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> dict:
    ok = np.isfinite(ang) & np.isfinite(truth)
    err = np.abs(ang - truth)[ok]
    has = np.broadcast_to(np.isfinite(lo) & np.isfinite(hi), ang.shape) & ok
    out_ = has & ((ang < lo - TOL_DEG) | (ang > hi + TOL_DEG))
    exceed = np.maximum(lo - ang, ang - hi)[out_]
    return {"n": int(ok.sum()), "mae_deg": float(err.mean()), "rmse_deg": float(np.sqrt((err ** 2).mean())),
            "p95_deg": float(np.percentile(err, 95)), "max_deg": float(err.max()),
            "outside_frac": float(out_.sum() / max(has.sum(), 1)), "outside_n": int(out_.sum()),
            "outside_max_deg": float(exceed.max()) if exceed.size else 0.0}


def _outside_by_joint(ang: np.ndarray, truth: np.ndarray, lo: np.ndarray, hi: np.ndarray, layout) -> dict:
    """Per (joint, DOF) with any angle outside its limits: fractions outside (after, truth) and MAE vs truth."""
    out = {}
    ok = np.isfinite(ang) & np.isfinite(truth)
    for k, j in enumerate(layout.joints):
        for d in range(3):
            if not (np.isfinite(lo[k, d]) and np.isfinite(hi[k, d])):
                continue
            m = ok[:, k, d]
            a, t = ang[m, k, d], truth[m, k, d]
            fa = float(np.mean((a < lo[k, d] - TOL_DEG) | (a > hi[k, d] + TOL_DEG))) if m.any() else 0.0
            ft = float(np.mean((t < lo[k, d] - TOL_DEG) | (t > hi[k, d] + TOL_DEG))) if m.any() else 0.0
            if fa or ft:
                out[f"{j.name}.{DOFS[d]}"] = {"outside_frac": fa, "truth_outside_frac": ft,
                                               "mae_deg": float(np.abs(a - t).mean())}
    return out


def _rig_error(rig, truth) -> dict:
    dr, dt = [], []
    for n, c in truth.cameras.items():
        if n == truth.reference_camera or not rig.cameras[n].has_extrinsics:
            continue
        r = rig.cameras[n]
        dR = c.R_to_ref.T @ r.R_to_ref
        dr.append(float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))))
        dt.append(float(np.linalg.norm(r.T_to_ref - c.T_to_ref)))
    return {"rot_deg_max": max(dr), "trans_mm_max": max(dt), "rot_deg_mean": float(np.mean(dr)),
            "trans_mm_mean": float(np.mean(dt))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--cameras", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--starts", default="true,closed_form")
    ap.add_argument("--weight", type=float, default=1.0, help="joint-limit prior weight (CLI default 1)")
    ap.add_argument("--scale-deg", type=float, default=2.0, help="joint-limit prior scale (default 2 deg)")
    ap.add_argument("--no-free", action="store_true", help="skip the runs without the prior")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()

    sim = simulate_session(SimConfig(n_frames=args.frames, n_cameras=args.cameras, seed=args.seed))
    det, layout = sim.detections, sim.layout
    F, C, M = det.corners.shape[:3]
    truth = sim.truth["angles_orient_mat"]
    lo, hi = _limits(layout)
    seen = np.isfinite(det.corners).all((-1, -2)).any(1)
    starts = {}
    for s in args.starts.split(","):
        if s == "true":
            starts[s] = sim.rig
        elif s == "closed_form":
            from tensorhand.pipeline.calibration import calibrate_rig_from_board

            board = simulate_board_session(SimConfig(n_frames=args.frames, n_cameras=args.cameras, seed=args.seed))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                starts[s] = calibrate_rig_from_board(board.detections, board.rig, board.board)[0]
        else:
            raise SystemExit(f"unknown start {s!r}")
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "tensorhand"], capture_output=True, text=True).stdout
    res = {"frames": F, "cameras": C, "markers": M, "seed": args.seed, "git": head, "tensorhand_modified": dirty.split("\n"),
           "unseen_frame_marker_frac": float((~seen).mean()),
           "truth_outside": _angle_stats(truth, truth, lo, hi), "runs": []}
    print(f"{F} frames, {C} cameras, {M} markers; (frame, marker) seen by no camera: {(~seen).mean():.1%}; "
          f"truth outside limits: {res['truth_outside']['outside_frac']:.1%}", flush=True)
    for sname, rig0 in starts.items():
        a0, _, meta0 = hand_problem(det, rig0)
        R0, _ = object_poses_np(np.zeros(a0.Ro0.shape[:2] + (6,)), a0)
        start_stats = _angle_stats(_angles(_poses_fm(R0, meta0["objects"], meta0["seen"], F, M), layout,
                                           det.marker_ids), truth, lo, hi)
        for jl in ((True,) if args.no_free else (False, True)):
            t0 = time.perf_counter()
            r = ba.refine_hand_session(det, rig0, layout, joint_limits=jl, joint_limit_weight=args.weight,
                                       joint_limit_scale_deg=args.scale_deg)
            wall = time.perf_counter() - t0
            ang = _angles(_poses_fm(r.R_obj, r.meta["objects"], r.meta["seen"], F, M), layout, det.marker_ids)
            s = r.solution
            row = {"start": sname, "joint_limits": jl, "weight": args.weight if jl else None,
                   "scale_deg": args.scale_deg if jl else None, "wall_s": wall, "compile_s": s.compile_s,
                   "solve_s": s.solve_s, "outer_steps": s.n_steps, "result": s.result, "success": s.success,
                   "stages_px": s.stages, "cost_before": s.cost0, "cost_after": s.cost,
                   "inner_converged": s.inner_converged, "rig_before": _rig_error(rig0, sim.rig),
                   "rig_after": _rig_error(r.rig, sim.rig), "angles_start": start_stats,
                   "angles_after": _angle_stats(ang, truth, lo, hi),
                   "outside_by_joint_dof": _outside_by_joint(ang, truth, lo, hi, layout),
                   "status": {n: c["status"] for n, c in r.report["cameras"].items()}}
            res["runs"].append(row)
            print(f"start {sname:11s} joint_limits={jl!s:5s}: {wall:6.1f} s ({s.compile_s:.1f} compile, "
                  f"{s.solve_s:.1f} solve), {s.n_steps} steps, {s.result}; angle MAE vs truth "
                  f"{start_stats['mae_deg']:.3f} -> {row['angles_after']['mae_deg']:.3f} deg; outside limits "
                  f"{start_stats['outside_frac']:.2%} -> {row['angles_after']['outside_frac']:.2%}", flush=True)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
