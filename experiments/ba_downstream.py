"""Downstream effect of the bundle adjustment: joint-angle RMSE with the closed-form vs the refined rig.

Issue 4's downstream criterion: pos-based angle RMSE against the truth drops
after refinement. Per seed, a simulated 5-camera hand session + board video
(tensorhand.synth, 0.3 px noise, focal error ``--focal-error`` in the rig
handed to the engine, so the true per-camera size factors s_j/s0 ≠ 1) and
six rigs, each fed to the engine (tensorhand.engine.run_engine) with the
RMSE of every method/variant against the truth (tensorhand.testing.demo's comparison):

* ``true_K``     — the simulator's true intrinsics and extrinsics, no size
  factors (the floor that only marker-pose noise and selection leave);
* ``truth``      — the engine's (focal-error) intrinsics with the true
  extrinsics and the ideal size factors s_j/s0 (what a perfect calibration
  of this rig can give the engine; the BA's target);
* ``cf``         — start (b): the closed-form calibration (SPEC §4.3 sizes from
  the board spacing, §4.4 Kabsch);
* ``cf+ba``      — tensorhand.ba.refine_board_session started from ``cf``;
* ``pert``       — start (a), the paper's chain with a wrong size guess:
  per-camera marker sizes perturbed ±5 % around the truth (random sign per
  camera, as experiments/ba_board_accuracy.py does), and the Kabsch
  extrinsics computed *with those sizes* (``estimate_sizes=False``), so
  the translations are off too;
* ``pert+ba``    — the refinement started from ``pert``.

Besides the angle RMSE it reports, per rig, the extrinsic / size errors per
camera and the error of the engine's mean marker positions P̄ (SPEC §4.6,
what the pos method uses) against the true marker centres: per camera, the
camera mean, and the segment vector P̄_dis − P̄_pro (mm and direction in deg,
split by whether the two markers are averaged over the same camera set —
there an error common to a camera cancels — or not), to show which error
dominates the pos-based angles; and the per-camera PnP position error in
camera coordinates split into depth (along the line of sight) and lateral.
A noise-free copy of each session (``pixel_noise_px = 0``) run with the
``true_K`` and ``truth`` rigs separates pixel noise from the model error of
the focal-error rig.

A sweep over the size error (Kabsch with sizes wrong by ±x %, no BA) shows
how large the rig error must be before the pos method notices it.

Usage: python experiments/ba_downstream.py [--seeds 0 1 2] [--frames 300] [--board-frames 300]
       [--focal-error 0.01] [--size-error 0.05] [--sweep 0.005 0.01 0.02 0.05 0.1]
Writes experiments/results/ba_downstream.json and ba_downstream.md.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

import tensorhand.ba as ba
from tensorhand.testing.demo import VARIANTS, intrinsics_only
from tensorhand.engine import EngineOptions, compute_angles, run_engine, selected
from tensorhand.testing.evaluate import angle_errors, rmse_table, truth_angles
from tensorhand.intercalib import to_reference
from tensorhand.pipeline.calibration import calibrate_rig_from_board
from tensorhand.io._atomic import write_text_atomic
from tensorhand.io.rig import CameraModel, Rig
from tensorhand.synth import SimConfig
from tensorhand.synth.session import simulate_board_session, simulate_session

RIGS = ("true_K", "truth", "cf", "cf+ba", "pert", "pert+ba")


def with_sizes(rig: Rig, factors: np.ndarray, names: list[str], truth: dict | None = None) -> Rig:
    """A copy of ``rig`` with camera marker sizes s0·factor (and the true extrinsics if ``truth`` is given)."""
    cams = {}
    for j, n in enumerate(names):
        c = rig.cameras[n]
        R, T = (truth["R_to_ref"][j], truth["T_to_ref"][j]) if truth is not None else (c.R_to_ref, c.T_to_ref)
        cams[n] = CameraModel(n, c.K, c.dist, c.width, c.height, R, T, float(rig.marker_size_mm * factors[j]),
                              dict(c.extra))
    return Rig(rig.reference_camera, rig.marker_size_mm, cams, dict(rig.extra))


def rig_errors(rig: Rig, truth: dict, ideal: np.ndarray) -> list[dict]:
    """Per camera: rotation (deg), translation (mm) and size-factor (%) error against the truth
    (``ideal``: (C,) the s_j/s0 that is right for this rig's intrinsics)."""
    out = []
    for j, n in enumerate([str(x) for x in truth["camera_names"]]):
        c = rig.cameras[n]
        if not c.has_extrinsics:
            out.append({"camera": n, "rotation_deg": float("nan"), "translation_mm": float("nan"),
                        "size_pct": float("nan")})
            continue
        dR = truth["R_to_ref"][j].T @ c.R_to_ref
        out.append({"camera": n,
                    "rotation_deg": float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))),
                    "translation_mm": float(np.linalg.norm(c.T_to_ref - truth["T_to_ref"][j])),
                    "size_pct": float(100 * ((c.marker_size_mm or rig.marker_size_mm) / rig.marker_size_mm
                                             / ideal[j] - 1))})
    return out


def position_errors(res, sim) -> dict:
    """Errors of the pos method's inputs against the true marker centres (mm / deg).

    ``P`` — per-camera RCS positions P_ij (each camera alone); ``Pbar`` — the
    camera mean P̄_i; ``seg`` — segment vectors P̄_dis − P̄_pro vs the true
    ones: RMS length error of the difference vector (mm) and RMS direction
    error (deg); ``seg_same_cams`` / ``seg_diff_cams`` — the direction error
    split by whether the two markers' P̄ come from the same camera set.
    """
    st = res.session
    _, t, _ = selected(st)
    vis = (st.poses.visible & st.registered[None, :, None]).cpu().numpy()
    P = to_reference(t, st.R_cam, st.T_cam).cpu().numpy()           # (F, C, M, 3)
    p_true = np.asarray(sim.truth["p_marker"], np.float64)            # (F, M, 3)
    e = P - p_true[:, None]
    per_cam = np.where(vis[..., None], e, np.nan)
    n = vis.sum(1)
    Pbar = np.where(vis[..., None], P, 0).sum(1) / np.where(n > 0, n, np.nan)[..., None]
    eb = Pbar - p_true
    idx = sim.layout.indices(st.marker_ids)
    sp, sd = np.asarray(idx.seg_prox), np.asarray(idx.seg_dist)
    v = Pbar[:, sd] - Pbar[:, sp]
    vt = p_true[:, sd] - p_true[:, sp]
    cosang = (v * vt).sum(-1) / (np.linalg.norm(v, axis=-1) * np.linalg.norm(vt, axis=-1))
    ang = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    same = (vis[:, :, sd] == vis[:, :, sp]).all(1)

    def rms(x):
        x = x[np.isfinite(x)]
        return float(np.sqrt(np.mean(x ** 2))) if x.size else float("nan")

    return {"P_rms_mm": rms(np.linalg.norm(per_cam, axis=-1)),
            "P_rms_mm_per_camera": [rms(np.linalg.norm(per_cam[:, j], axis=-1)) for j in range(per_cam.shape[1])],
            "Pbar_rms_mm": rms(np.linalg.norm(eb, axis=-1)),
            "seg_vector_rms_mm": rms(np.linalg.norm(v - vt, axis=-1)),
            "seg_length_true_mean_mm": float(np.nanmean(np.linalg.norm(vt, axis=-1))),
            "seg_direction_rms_deg": rms(ang),
            "seg_direction_rms_deg_same_cams": rms(np.where(same, ang, np.nan)),
            "seg_direction_rms_deg_diff_cams": rms(np.where(~same, ang, np.nan)),
            "seg_fraction_diff_cams": float((~same & np.isfinite(ang)).sum() / max(1, np.isfinite(ang).sum()))}


def camera_errors(res, sim) -> dict:
    """Per-camera PnP centre errors in camera coordinates (mm): depth along the line of sight and lateral."""
    st = res.session
    _, t, _ = selected(st)
    t = t.cpu().numpy()
    vis = st.poses.visible.cpu().numpy()
    tt = np.asarray(sim.truth["t_marker_cam"], np.float64)
    e = t - tt
    d = np.linalg.norm(tt, axis=-1)
    u = tt / d[..., None]
    dep = (e * u).sum(-1)
    lat = np.linalg.norm(e - dep[..., None] * u, axis=-1)
    out = {"depth_rms_mm": [], "depth_bias_pct": [], "depth_sd_pct": [], "lateral_rms_mm": [], "distance_mm": []}
    for j in range(t.shape[1]):
        m = vis[:, j]
        out["depth_rms_mm"].append(float(np.sqrt(np.mean(dep[:, j][m] ** 2))))
        out["depth_bias_pct"].append(float(100 * np.mean(dep[:, j][m] / d[:, j][m])))
        out["depth_sd_pct"].append(float(100 * np.std(dep[:, j][m] / d[:, j][m])))
        out["lateral_rms_mm"].append(float(np.sqrt(np.mean(lat[:, j][m] ** 2))))
        out["distance_mm"].append(float(np.mean(d[:, j][m])))
    return out


def evaluate(sim, rig) -> tuple[list[dict], dict]:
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
    return rmse_table(errors, sim.layout), {**position_errors(res, sim), "camera": camera_errors(res, sim)}


def run_seed(seed: int, a) -> dict:
    t0 = time.perf_counter()
    cfg = SimConfig(n_frames=a.frames, seed=seed, intrinsics_error_rel=a.focal_error)
    sim = simulate_session(cfg)
    board = simulate_board_session(cfg, n_frames=a.board_frames)
    names = list(board.detections.camera_names)
    tr = sim.truth
    base = intrinsics_only(sim.rig)
    rigs: dict[str, Rig] = {"true_K": sim.rig_true, "truth": with_sizes(base, tr["size_factor_ideal"], names, tr)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rigs["cf"], _ = calibrate_rig_from_board(board.detections, base, board.board)
        rng = np.random.default_rng([seed, 77])
        signs = rng.choice([-1.0, 1.0], len(names))
        guess = tr["size_factor_ideal"] * (1 + a.size_error * signs)
        rigs["pert"], _ = calibrate_rig_from_board(board.detections, with_sizes(base, guess, names), board.board,
                                                   estimate_sizes=False)
    solver = {}
    for start in ("cf", "pert"):
        t1 = time.perf_counter()
        ref = ba.refine_board_session(board.detections, rigs[start], board.board, table2=False)
        solver[start + "+ba"] = {**{k: v for k, v in ref.report["solver"].items() if isinstance(v, (int, float, str, list))},
                                 "wall_s": time.perf_counter() - t1}
        rigs[start + "+ba"] = ref.rig
    out = {"seed": seed, "size_signs": signs.tolist(), "ideal_size_factor": tr["size_factor_ideal"].tolist(), "solver": solver, "rigs": {}}
    for name in RIGS:
        rows, pos = evaluate(sim, rigs[name])
        out["rigs"][name] = {"rmse": rows, "rig_errors": rig_errors(
            rigs[name], tr, np.ones(len(names)) if name == "true_K" else tr["size_factor_ideal"]), "positions": pos}
    out["sweep"] = []
    for level in a.sweep:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rig, _ = calibrate_rig_from_board(board.detections, with_sizes(
                base, tr["size_factor_ideal"] * (1 + level * signs), names), board.board, estimate_sizes=False)
        rows, pos = evaluate(sim, rig)
        out["sweep"].append({"size_error": level, "rmse": [r for r in rows if r["method"] == "pos"],
                             "translation_mm_mean": float(np.mean([c["translation_mm"] for c in rig_errors(
                                 rig, tr, tr["size_factor_ideal"])])),
                             "seg_direction_rms_deg_diff_cams": pos["seg_direction_rms_deg_diff_cams"],
                             "seg_direction_rms_deg": pos["seg_direction_rms_deg"]})
    clean = simulate_session(replace(cfg, pixel_noise_px=0.0))
    out["noise_free"] = {}
    for name in ("true_K", "truth"):
        rig = clean.rig_true if name == "true_K" else with_sizes(intrinsics_only(clean.rig),
                                                                 clean.truth["size_factor_ideal"], names, clean.truth)
        rows, pos = evaluate(clean, rig)
        out["noise_free"][name] = {"rmse": rows, "positions": pos}
    out["wall_s"] = time.perf_counter() - t0
    return out


def summarise(runs: list[dict]) -> list[dict]:
    """Rows (method, variant, dof) with the per-seed and mean RMSE of every rig."""
    keys = [(r["method"], r["variant"], r["dof"]) for r in runs[0]["rigs"]["truth"]["rmse"]]
    table = []
    for i, (m, v, d) in enumerate(keys):
        row = {"method": m, "variant": v, "dof": d}
        for name in RIGS:
            vals = [run["rigs"][name]["rmse"][i]["rmse_deg"] for run in runs]
            assert all((run["rigs"][name]["rmse"][i]["method"], run["rigs"][name]["rmse"][i]["dof"]) == (m, d)
                       for run in runs)
            row[name] = {"mean": float(np.mean(vals)), "per_seed": vals}
        table.append(row)
    return table


def markdown(a, runs, table) -> str:
    seeds = [r["seed"] for r in runs]
    mean = lambda f: float(np.mean([f(r) for r in runs]))  # noqa: E731
    L = [f"# BA downstream: engine angle RMSE (deg) vs the truth, mean over seeds {seeds}",
         "",
         f"`python experiments/ba_downstream.py --seeds {' '.join(map(str, seeds))} --frames {a.frames} "
         f"--board-frames {a.board_frames} --focal-error {a.focal_error} --size-error {a.size_error}`",
         "",
         "Rigs: true_K = true intrinsics + extrinsics; truth = the engine's intrinsics (focal error) + true "
         "extrinsics + ideal sizes; cf = closed-form (sizes from the board spacing, Kabsch); "
         f"pert = sizes ±{100 * a.size_error:g} % wrong, Kabsch with them; +ba = refine_board_session from that start.",
         "",
         "| method | variant | dof | true_K | truth | cf | cf+ba | pert | pert+ba | per seed cf→cf+ba | "
         "per seed pert→pert+ba |",
         "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- | --- |"]
    for r in table:
        L.append(f"| {r['method']} | {r['variant']} | {r['dof']} | " + " | ".join(
            f"{r[n]['mean']:.2f}" for n in RIGS) + " | " + ", ".join(
            f"{p:.2f}→{q:.2f}" for p, q in zip(r["cf"]["per_seed"], r["cf+ba"]["per_seed"])) + " | " + ", ".join(
            f"{p:.2f}→{q:.2f}" for p, q in zip(r["pert"]["per_seed"], r["pert+ba"]["per_seed"])) + " |")
    L += ["", "## Rig errors vs the truth (per seed: mean over the 5 cameras, reference included as 0; "
          "then mean over seeds)", "",
          "| rig | rotation (deg) | translation (mm) | max translation (mm) | abs size error (%) |",
          "| --- | ---: | ---: | ---: | ---: |"]
    for n in RIGS:
        e = lambda k, red=np.mean: mean(lambda r: red([abs(c[k]) for c in r["rigs"][n]["rig_errors"]]))  # noqa: E731
        L.append(f"| {n} | {e('rotation_deg'):.3f} | {e('translation_mm'):.2f} | {e('translation_mm', np.max):.2f} "
                 f"| {e('size_pct'):.3f} |")
    pos_header = ["| rig | P_ij RMS (mm) | P̄ RMS (mm) | segment vector RMS (mm) | segment direction RMS (deg) "
                  "| same (deg) | different (deg) | depth RMS (mm) | depth SD (%) | lateral RMS (mm) |",
                  "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    L += ["", "## Inputs of the pos method vs the true marker centres (mean over seeds)", "",
          "P_ij: each camera's marker centre in the reference frame; P̄: camera mean; segment = P̄_dis − P̄_pro; "
          "'same'/'different' = the two markers' P̄ come from the same / different camera sets.", "",
          *pos_header]

    def prow(n, src):
        g = lambda k: mean(lambda r: src(r)[n]["positions"][k])  # noqa: E731
        c = lambda k: mean(lambda r: np.mean(src(r)[n]["positions"]["camera"][k]))  # noqa: E731
        return (f"| {n} | {g('P_rms_mm'):.2f} | {g('Pbar_rms_mm'):.2f} | {g('seg_vector_rms_mm'):.2f} | "
                f"{g('seg_direction_rms_deg'):.2f} | {g('seg_direction_rms_deg_same_cams'):.2f} | "
                f"{g('seg_direction_rms_deg_diff_cams'):.2f} | {c('depth_rms_mm'):.2f} | {c('depth_sd_pct'):.2f} | "
                f"{c('lateral_rms_mm'):.2f} |")
    for n in RIGS:
        L.append(prow(n, lambda r: r["rigs"]))
    L += ["", "Noise-free copies of the same sessions (pixel_noise_px = 0):", "",
          *pos_header]
    for n in ("true_K", "truth"):
        L.append(prow(n, lambda r: r["noise_free"]).replace(f"| {n} |", f"| {n} (noise-free) |", 1))
    keys = [(x["method"], x["variant"], x["dof"]) for x in runs[0]["sweep"][0]["rmse"]] if runs[0]["sweep"] else []
    L += ["", "## Size-error sweep: Kabsch with per-camera sizes wrong by ±x % (same signs), no BA; mean over seeds",
          "", "The BA converges to the same rig from every start here (the cf+ba / pert+ba rows above).", "",
          "| size error | mean translation error (mm) | segment direction RMS (deg) | different camera sets (deg) | "
          + " | ".join(f"{m} {v} {d}" for m, v, d in keys) + " |",
          "| ---: | ---: | ---: | ---: | " + " | ".join("---:" for _ in keys) + " |"]
    for i, lev in enumerate(a.sweep):
        g = lambda k: mean(lambda r: r["sweep"][i][k])  # noqa: E731
        L.append(f"| {100 * lev:g} % | {g('translation_mm_mean'):.2f} | {g('seg_direction_rms_deg'):.2f} | "
                 f"{g('seg_direction_rms_deg_diff_cams'):.2f} | " + " | ".join(
                     f"{mean(lambda r: r['sweep'][i]['rmse'][k]['rmse_deg']):.2f}" for k in range(len(keys))) + " |")
    ref = [next(x for x in table if (x["method"], x["variant"], x["dof"]) == k)["pert+ba"]["mean"] for k in keys]
    if keys:
        pb = lambda k: mean(lambda r: r["rigs"]["pert+ba"]["positions"][k])  # noqa: E731
        tb = mean(lambda r: np.mean([c["translation_mm"] for c in r["rigs"]["pert+ba"]["rig_errors"]]))
        L.append(f"| after BA | {tb:.2f} | {pb('seg_direction_rms_deg'):.2f} | "
                 f"{pb('seg_direction_rms_deg_diff_cams'):.2f} | " + " | ".join(f"{v:.2f}" for v in ref) + " |")
    nf = {n: {(x["method"], x["variant"], x["dof"]): x["rmse_deg"] for x in runs[0]["noise_free"][n]["rmse"]}
          for n in ("true_K", "truth")}
    L += ["", "Noise-free angle RMSE (deg), mean over seeds:", "",
          "| method | variant | dof | true_K | truth |", "| --- | --- | --- | ---: | ---: |"]
    for k in nf["truth"]:
        v = [mean(lambda r: {(x["method"], x["variant"], x["dof"]): x["rmse_deg"]
                             for x in r["noise_free"][n]["rmse"]}[k]) for n in ("true_K", "truth")]
        L.append(f"| {k[0]} | {k[1]} | {k[2]} | {v[0]:.2f} | {v[1]:.2f} |")
    L += ["", "Per-camera lateral RMS (mm) with the truth rig, noise-free, seed "
          f"{runs[0]['seed']}: " + ", ".join(f"{x:.2f}" for x in runs[0]["noise_free"]["truth"]["positions"]["camera"]
                                              ["lateral_rms_mm"]) + "; focal error of the engine rig (ideal s_j/s0 − 1, %): "
          + ", ".join(f"{100 * (x - 1):+.2f}" for x in runs[0]["ideal_size_factor"]),
          "", f"Mean true segment length {mean(lambda r: r['rigs']['truth']['positions']['seg_length_true_mean_mm']):.1f}"
          f" mm; {100 * mean(lambda r: r['rigs']['truth']['positions']['seg_fraction_diff_cams']):.0f} % of measured "
          "segment vectors mix camera sets.", ""]
    return "\n".join(L)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--board-frames", type=int, default=300)
    ap.add_argument("--focal-error", type=float, default=0.01)
    ap.add_argument("--size-error", type=float, default=0.05)
    ap.add_argument("--sweep", type=float, nargs="*", default=[0.005, 0.01, 0.02, 0.05, 0.1],
                    help="size errors (relative) for the no-BA sweep of Kabsch with wrong sizes")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "ba_downstream.json")
    a = ap.parse_args()
    torch.set_num_threads(max(1, torch.get_num_threads()))
    runs = []
    for seed in a.seeds:
        runs.append(run_seed(seed, a))
        print(f"seed {seed} done in {runs[-1]['wall_s']:.0f} s", flush=True)
    args = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()}
    table = summarise(runs)
    write_text_atomic(a.out, json.dumps({"args": args, "summary": table, "runs": runs}, indent=1, default=float) + "\n")
    md = markdown(a, runs, table)
    print(md)
    write_text_atomic(a.out.with_suffix(".md"), md)


if __name__ == "__main__":
    main()
