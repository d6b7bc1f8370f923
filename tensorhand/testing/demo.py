"""The demo / accuracy experiment: simulate → intercalibrate → engine → errors.

``tensorhand demo`` runs :func:`run_accuracy` once; ``experiments/accuracy.py``
runs it over several seeds and writes the README's table.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import replace
from typing import Any

import numpy as np

from ..angles import ORIENT_MAT_VARIANTS, VECTOR_VARIANTS
from ..engine import EngineOptions, compute_angles, run_engine
from .evaluate import (angle_errors, oracle_angles, oracle_choice, rest_relative_truth, rmse_table, selection_accuracy,
                       truth_angles)
from ..pipeline.calibration import calibrate_rig_from_board
from ..io.rig import CameraModel, Rig

__all__ = ["run_accuracy", "intrinsics_only", "format_report"]

VARIANTS = [("pos", v) for v in VECTOR_VARIANTS] + [("orient_x", v) for v in VECTOR_VARIANTS] + [
    ("orient_mat", v) for v in ORIENT_MAT_VARIANTS] + [("fused", "gn")]


def intrinsics_only(rig: Rig) -> Rig:
    """The rig without extrinsics and per-camera sizes (what a user has before intercalibration)."""
    cams = {n: CameraModel(c.name, c.K, c.dist, c.width, c.height) for n, c in rig.cameras.items()}
    return Rig(rig.reference_camera, rig.marker_size_mm, cams)


def _extrinsic_errors(rig: Rig, truth: dict) -> dict[str, dict[str, float]]:
    out = {}
    for j, name in enumerate([str(n) for n in truth["camera_names"]]):
        c = rig.cameras[name]
        if not c.has_extrinsics:
            out[name] = {"rotation_deg": float("nan"), "translation_mm": float("nan")}
            continue
        Rt, Tt = truth["R_to_ref"][j], truth["T_to_ref"][j]
        cosang = (np.trace(c.R_to_ref.T @ Rt) - 1) / 2
        out[name] = {"rotation_deg": float(np.degrees(np.arccos(np.clip(cosang, -1, 1)))),
                     "translation_mm": float(np.linalg.norm(c.T_to_ref - Tt)),
                     "marker_size_mm": rig.marker_size_of(name)}
    return out


def run_accuracy(cfg, extrinsics: str = "board", device: str = "cpu", board_frames: int | None = None,
                 progress: bool = False) -> dict[str, Any]:
    """Simulate a session, run the engine (every variant) and measure it against the truth.

    Args:
        cfg: a :class:`tensorhand.synth.SimConfig`.
        extrinsics: ``"board"`` — intercalibrate from a simulated board video
            (SPEC §4.3–§4.4, the realistic case); ``"true"`` — the simulator's
            true extrinsics.
        device: torch device for the engine.

    Returns:
        A dict: ``rmse`` rows (method, variant, dof, RMSE deg) for the paper's
        selection and for the oracle selection, ``selection`` accuracy,
        ``selection_report`` counts, ``intercalibration`` errors, timings.
    """
    from ..synth import simulate_board_session, simulate_session  # the truth's side

    t0 = time.perf_counter()
    sim = simulate_session(cfg)
    timings = {"simulate_s": time.perf_counter() - t0}
    rig = sim.rig
    ic_report = None
    if extrinsics == "board":
        t0 = time.perf_counter()
        board = simulate_board_session(cfg, n_frames=board_frames)
        timings["simulate_board_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rig, ic_report = calibrate_rig_from_board(board.detections, intrinsics_only(sim.rig), board.board,
                                                      device=device)
        timings["intercalibrate_s"] = time.perf_counter() - t0
    elif extrinsics != "true":
        raise ValueError(f"extrinsics must be 'board' or 'true', got {extrinsics!r}")

    opt = EngineOptions(device=device, progress=progress)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_engine(sim.detections, rig, sim.layout, opt)
    timings["engine_s"] = time.perf_counter() - t0

    oracle = oracle_choice(res.session, sim.truth["R_marker_cam"])
    errors, oracle_errors = {}, {}
    for method, variant in VARIANTS:
        o = replace(opt, methods=(method,), variants={method: variant})
        ang, _, zeros, rest = compute_angles(res.session, sim.layout, o, with_rest=True)
        oang, _, ozeros, orest = oracle_angles(res, oracle, o, with_rest=True)
        if method == "fused" and o.zero == "rest":  # relative rotations to rest: the truth's own
            from .evaluate_video import true_segment_frames  # the fused segment frame's definition on the truth

            ix = sim.layout.indices([int(m) for m in sim.truth["marker_ids"]])
            tf = {**sim.truth, "R_marker": true_segment_frames(sim.truth["R_marker"], ix.seg_prox, ix.seg_dist,
                                                               o.segment_frame)}
            errors[(method, variant)] = ang[method].cpu().numpy() - rest_relative_truth(
                tf, sim.layout, _used(rest, method))
            oracle_errors[(method, variant)] = oang[method].cpu().numpy() - rest_relative_truth(
                tf, sim.layout, _used(orest, method))
            continue
        tru = truth_angles(sim.truth, method, variant)
        errors[(method, variant)] = angle_errors(ang[method].cpu().numpy(), tru, zeros[method].cpu().numpy(),
                                                 _used(rest, method))
        oracle_errors[(method, variant)] = angle_errors(oang[method].cpu().numpy(), tru, ozeros[method].cpu().numpy(),
                                                        _used(orest, method))
    rows = rmse_table(errors, sim.layout)
    orows = rmse_table(oracle_errors, sim.layout)
    for r, o in zip(rows, orows):
        assert (r["method"], r["variant"], r["dof"]) == (o["method"], o["variant"], o["dof"])
        r["oracle_rmse_deg"] = o["rmse_deg"]
    return {
        "config": cfg.to_dict() if hasattr(cfg, "to_dict") else dict(vars(cfg)),
        "extrinsics": extrinsics,
        "coverage": sim.coverage(),
        "rmse": rows,
        "selection": selection_accuracy(res.session, oracle),
        "selection_report": {k: res.selection_report[k] for k in ("n_visible", "decided", "undecided_fraction",
                                                                 "alg2_iterations")},
        "intercalibration": {"errors": _extrinsic_errors(rig, sim.truth),
                             "residuals": {k: v["residuals"] for k, v in (ic_report or {"cameras": {}})["cameras"].items()}},
        "timings": timings,
    }


def _used(rest: dict, method: str):
    """The resting window's frames of ``method`` as a numpy mask (None when the zero was not ``rest``)."""
    return rest[method].used.cpu().numpy() if method in rest else None


def format_report(rep: dict[str, Any]) -> str:
    """Plain-text tables of :func:`run_accuracy`'s result."""
    cfg = rep["config"]
    lines = [f"simulated session: {cfg.get('n_frames')} frames, {cfg.get('n_cameras')} cameras, "
             f"{cfg.get('handedness')} hand, {cfg.get('marker_size_mm')} mm markers, "
             f"{cfg.get('pixel_noise_px')} px noise, seed {cfg.get('seed')}; extrinsics from {rep['extrinsics']}"]
    if rep["extrinsics"] == "board":
        lines.append("\nintercalibration (board video) vs the true extrinsics:")
        lines.append("  camera   rotation err (deg)  translation err (mm)  marker size (mm)")
        for n, e in rep["intercalibration"]["errors"].items():
            lines.append(f"  {n:8s} {e['rotation_deg']:18.3f}  {e['translation_mm']:20.3f}  "
                         f"{e.get('marker_size_mm', float('nan')):16.3f}")
    s, sr = rep["selection"], rep["selection_report"]
    d = sr["decided"]
    lines.append(f"\nselection: {sr['n_visible']} visible entries; Algorithm 1 {d['across_cameras']}, "
                 f"Algorithm 2 {d['along_time']}, from the fused poses {d.get('predicted', 0)}, undecided {d['undecided']} ({100 * sr['undecided_fraction']:.2f} %)")
    lines.append(f"  entries whose solutions differ by > {s['min_separation_deg']:g} deg: {s['separated_decided']} "
                 f"decided, {100 * s['accuracy']:.2f} % pick the solution closer to the truth")
    lines.append("\nerror against the truth of the marker poses (deg; relative to the resting pose):")
    lines.append("  method      variant    dof        RMSE   oracle RMSE   p95 |err|")
    for r in rep["rmse"]:
        lines.append(f"  {r['method']:11s} {r['variant']:10s} {r['dof']:9s} {r['rmse_deg']:6.2f}   "
                     f"{r['oracle_rmse_deg']:11.2f}   {r['p95_abs_deg']:9.2f}")
    t = rep["timings"]
    lines.append("\ntimings: " + ", ".join(f"{k} {v:.1f} s" for k, v in t.items()))
    return "\n".join(lines)
