"""Downstream effect of the bundle adjustment: joint-angle RMSE with the closed-form vs the refined rig.

Simulated 5-camera hand session + board video (tensorhand.synth, 0.3 px noise,
focal error ``--focal-error`` in the rig handed to the engine) → the
closed-form board calibration (SPEC §4.3–§4.4) and its BA refinement
(tensorhand.ba.refine_board_session, started from it) → the engine
(tensorhand.engine.run_engine) with each rig → RMSE of every method/variant
against the truth (tensorhand.demo's comparison).

Usage: python experiments/ba_downstream.py [--frames 300] [--board-frames 300] [--seed 0] [--focal-error 0.01]
"""

from __future__ import annotations

import argparse
import json
import warnings
from dataclasses import replace
from pathlib import Path

import tensorhand.ba as ba
from tensorhand.demo import VARIANTS, angle_errors, compute_angles, intrinsics_only, rmse_table, truth_angles
from tensorhand.engine import EngineOptions, run_engine
from tensorhand.intercalib import calibrate_rig_from_board
from tensorhand.synth import SimConfig
from tensorhand.synth.session import simulate_board_session, simulate_session


def rmse_rows(sim, rig):
    opt = EngineOptions()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_engine(sim.detections, rig, sim.layout, opt)
    errors = {}
    for method, variant in VARIANTS:
        o = replace(opt, methods=(method,), variants={method: variant})
        ang, _, zeros = compute_angles(res.session, sim.layout, o)
        errors[(method, variant)] = angle_errors(ang[method].cpu().numpy(), truth_angles(sim.truth, method, variant),
                                                 zeros[method].cpu().numpy())
    return rmse_table(errors, sim.layout)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--board-frames", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--focal-error", type=float, default=0.01)
    a = ap.parse_args()
    cfg = SimConfig(n_frames=a.frames, seed=a.seed, intrinsics_error_rel=a.focal_error)
    sim = simulate_session(cfg)
    board = simulate_board_session(cfg, n_frames=a.board_frames)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cf, _ = calibrate_rig_from_board(board.detections, intrinsics_only(sim.rig), board.board)
    refined = ba.refine_board_session(board.detections, cf, board.board, table2=False)
    out = {"closed_form": rmse_rows(sim, cf), "bundle_adjusted": rmse_rows(sim, refined.rig)}
    print("method      variant    dof        RMSE closed-form   RMSE after BA  (deg)")
    for r0, r1 in zip(out["closed_form"], out["bundle_adjusted"]):
        print(f"{r0['method']:11s} {r0['variant']:10s} {r0['dof']:10s} {r0['rmse_deg']:12.3f} {r1['rmse_deg']:14.3f}")
    p = Path(__file__).parent / "results" / "ba_downstream.json"
    p.write_text(json.dumps({"args": vars(a), **out}, indent=2, default=float) + "\n")


if __name__ == "__main__":
    main()
