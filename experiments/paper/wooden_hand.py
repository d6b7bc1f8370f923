"""The wooden hand at goniometer angles 32° and −15° (SPEC §6 row 5): three methods, mean ± SD.

    python experiments/paper/wooden_hand.py --session RENDERED_SESSION --out DIR [--quick]

A rigid ("wooden") hand of the simulator's model with every joint at 0° except index PIPJ set to +32°
(flexion) and middle PIPJ to −15° (extension), as a goniometer would set them. It is recorded by the
five cameras of a rendered session (same SimConfig seed → the same cameras) in two takes: a few frames
straight (all joints 0°: the resting reference) and then, with the joints set, the whole hand moving
through the tracking volume (the simulator's global motion, ±20 mm / ±15°) so that the spread over
frames reflects the views. Frames are rendered with :mod:`tensorhand.synth.render` as the session's
videos are (paper on skin, blur, noise, the wide lens), detected with the process command's detector,
and measured by the engine (``run_engine``, pos / orient-x paper variants, orient-mat mean, fused) with
the session's *estimated* rig — intrinsics from its checkerboard videos, extrinsics and marker sizes
from its board video (``tensorhand process`` output ``rig.json``) — zeroed on the straight take.
No video encoding or audio sync here (frames are exactly simultaneous): those stages are covered by the
continuous-movement section, which runs the whole command.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _paper_common as C  # noqa: E402

SET = {"index_PIPJ": 32.0, "middle_PIPJ": -15.0}
PAPER = {32.0: {"pos": (31.84, 6.12), "orient_x": (32.05, 2.84), "orient_mat": (32.58, 1.79)},
         -15.0: {"pos": (-15.28, 4.05), "orient_x": (-15.49, 0.58), "orient_mat": (-15.07, 0.58)}}


def render_frames(session: Path, n_rest: int, n_set: int, seed: int = 5, cache: Path | None = None):
    """Render, detect; returns Detections, the truth dict, layout. ``cache``: an .npz of the detected corners
    (reused when it holds the same take: same session, frame counts and seed)."""
    from tensorhand.io.detections import Detections
    from tensorhand.synth import simulate_session
    from tensorhand.synth.config import SimConfig
    from tensorhand.synth.render import (QUIET_CELLS, DistortionMap, RenderCamera, background_texture,
                                         marker_quad, marker_texture, render_view, skin_texture)
    from tensorhand.video.detect import DetectorSettings, detect_markers, make_detector

    info = json.loads((session / "truth_render.json").read_text())
    cfg = SimConfig.from_dict(info["sim_config"]).replace(n_frames=n_rest + n_set)
    rc = info["render_config"]
    F = n_rest + n_set
    traj = {}
    for j, a in SET.items():
        v = np.zeros((F, 3))
        v[n_rest:, 0] = a
        traj[j] = v
    # straight take at t ≤ 0 (the global motion is at rest there), the set take moving over 4 s
    time_s = np.r_[np.zeros(n_rest), np.linspace(1.0, 5.0, n_set)]
    sess = simulate_session(cfg, joint_angles_deg=traj, time_s=time_s)
    tr = sess.truth
    K, dist = tr["K_true"], tr["dist_true"]
    assert np.allclose(K, np.asarray(info["K"])), "cameras differ from the rendered session's"
    W, H = cfg.image_size
    ids = tr["marker_ids"]
    M = len(ids)
    quiet = QUIET_CELLS if rc["paper_margin_mm"] is None else rc["paper_margin_mm"] / (cfg.marker_size_mm / 6.0)
    mtex = [marker_texture(int(m), "DICT_4X4_50", quiet_cells=quiet) for m in ids]
    r_skin = np.random.default_rng([seed, 21])
    stex = [skin_texture(rc["skin_level"], rc["skin_scale"], r_skin) for _ in range(M)]
    textures = stex + mtex
    layer = np.r_[np.zeros(M), np.ones(M)]
    det = make_detector(DetectorSettings())
    Cn = K.shape[0]
    names = [f"cam{j}" for j in range(Cn)]
    tag = f"{session.resolve()}|{n_rest}|{n_set}|{seed}"
    if cache is not None and cache.is_file():
        z = np.load(cache)
        if str(z["tag"]) == tag:
            return Detections(z["corners"], ids, names, cfg.fps), tr, sess.layout
    corners = np.full((F, Cn, M, 4, 2), np.nan, np.float32)
    R_mc, t_mc = tr["R_marker_cam"], tr["t_marker_cam"]
    for j in range(Cn):
        cam = RenderCamera(f"cam{j}", K[j], dist[j], W, H)
        dm = DistortionMap.for_camera(cam)
        bg = background_texture(*dm.ideal_size, np.random.default_rng([seed, 20 + j]), level=rc["background_level"])
        rng = np.random.default_rng([seed, 40, j])
        for f in range(F):
            q = marker_quad(R_mc[f, j], t_mc[f, j], cfg.marker_size_mm, mtex[0])
            under = t_mc[f, j] - 0.3 * R_mc[f, j][:, :, 2]
            q = np.concatenate([marker_quad(R_mc[f, j], under, cfg.marker_size_mm, stex[0]), q])
            img = render_view(cam, dm, bg, textures, q, rng, rc["blur_sigma_px"], rc["noise_sigma"], layer=layer)
            corners[f, j] = detect_markers(img, det, ids)
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(cache, corners=corners, tag=np.array(tag))
    return Detections(corners, ids, names, cfg.fps), tr, sess.layout


def run(out: Path, session: Path, rig_path: Path, quick: bool = False, work: Path | None = None) -> dict:
    from tensorhand.engine import EngineOptions, run_engine
    from tensorhand.io.rig import load_rig

    t0 = time.perf_counter()
    n_rest, n_set = (3, 4) if quick else (4, 16)
    cache = None if work is None else work / f"wooden_hand_{n_rest}_{n_set}.npz"
    det, truth, layout = render_frames(session, n_rest, n_set, cache=cache)
    rig = load_rig(rig_path)
    res = run_engine(det, rig, layout, EngineOptions(zero=(0, n_rest - 1)))
    df = res.angles
    jn = list(truth["joint_names"])
    rows = []
    for joint, a in SET.items():
        ji = jn.index(joint)
        sel = (df["joint"] == joint) & (df["dof"] == "flex_ext") & (df["frame"] >= n_rest)
        # marker-pose truth of each method, relative to the straight take (its mean)
        for m, v in (("pos", "paper"), ("orient_x", "paper"), ("orient_mat", "mean"), ("fused", "gn")):
            x = df[sel & (df["method"] == m)]["angle_deg"].to_numpy(np.float64)
            x = x[np.isfinite(x)]
            key = f"angles_{m}_{v}" if f"angles_{m}_{v}" in truth else "angles_orient_mat"
            tt = truth[key][:, ji, 0]
            t_rel = tt[n_rest:] - tt[:n_rest].mean()
            f = df[sel & (df["method"] == m)]
            fr = f["frame"].to_numpy()[np.isfinite(f["angle_deg"].to_numpy())]
            err = x - t_rel[fr - n_rest] if x.size else np.array([])
            rows.append({"joint": joint, "set_deg": a, "method": m, "n": int(x.size),
                         "mean": float(x.mean()) if x.size else float("nan"),
                         "sd": float(x.std(ddof=1)) if x.size > 1 else float("nan"),
                         "marker_truth_mean": float(t_rel.mean()),
                         "true_err_mean": float(err.mean()) if err.size else float("nan"),
                         "true_err_rms": float(np.sqrt((err ** 2).mean())) if err.size else float("nan")})
    png = _plot(df, n_rest, C.png_path(out, "wooden_hand"))
    C.write_json(out / "wooden_hand.json", {"rows": rows, "n_rest": n_rest, "n_set": n_set, "rig": str(rig_path),
                                            "visible_entries": int(np.isfinite(det.corners).all((-1, -2)).sum())})
    L = [f"Rigid hand, index PIPJ set to +32° and middle PIPJ to −15° (all other joints 0°), {n_set} frames of "
         f"the set take moving through the volume (±20 mm, ±15°) after {n_rest} straight frames (the zero), 5 "
         f"cameras 2560×1440 of the rendered session, the rig the process command estimated from its "
         f"calibration videos (`{rig_path}`). Mean ± SD over the set take's frames; true error = measured − the "
         "method's own angle on the true marker poses (which differs from the set angle by the markers' "
         "mounting rotations and, for the vector methods, by their definition).", "",
         "| set angle | method | ours mean ± SD ° | paper mean ± SD ° | marker truth ° | true error mean / RMS ° | n |",
         "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        p = PAPER[r["set_deg"]].get(r["method"])
        ps = f"{p[0]:.2f} ± {p[1]:.2f}" if p else "– (not in the paper)"
        L.append(f"| {r['set_deg']:+g}° ({r['joint']}) | {r['method']} | {C.fmt(r['mean'])} ± {C.fmt(r['sd'])} | {ps} | "
                 f"{C.fmt(r['marker_truth_mean'])} | {C.fmt(r['true_err_mean'])} / {C.fmt(r['true_err_rms'])} | "
                 f"{r['n']} |")
    L += ["", f"![wooden hand]({png.name})", ""]
    return {"title": "The wooden hand at goniometer angles 32° and −15°", "markdown": "\n".join(L) + "\n",
            "png": png, "rows": rows, "wall_s": time.perf_counter() - t0}


def _plot(df, n_rest, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.5, 3.0), layout="constrained")
    axs = fig.subplots(1, 2)
    for ax, (joint, a) in zip(axs, SET.items()):
        for m, c in (("pos", "tab:blue"), ("orient_x", "tab:orange"), ("orient_mat", "tab:green"),
                     ("fused", "tab:red")):
            g = df[(df["joint"] == joint) & (df["dof"] == "flex_ext") & (df["method"] == m)].sort_values("frame")
            ax.plot(g["frame"], g["angle_deg"], color=c, marker="o", ms=2, lw=0.8, label=m)
        ax.axhline(a, color="k", lw=0.8, ls="--", label=f"set {a:+g}°")
        ax.axvline(n_rest - 0.5, color="grey", lw=0.5)
        ax.set_title(f"{joint} flex_ext", fontsize=8)
        ax.set_xlabel("frame (straight take, then set take)", fontsize=7)
        ax.set_ylabel("deg", fontsize=7)
        ax.tick_params(labelsize=7)
    axs[0].legend(fontsize=6)
    fig.suptitle("Wooden hand at goniometer angles", fontsize=9)
    return C.save_fig(fig, path)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", type=Path, required=True, help="a rendered session (truth_render.json)")
    ap.add_argument("--rig", type=Path, default=None, help="rig.json (default: SESSION/out_default/rig.json)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--work", type=Path, default=None, help="cache of the detected corners")
    a = ap.parse_args()
    res = run(a.out, a.session, a.rig or a.session / "out_default" / "rig.json", a.quick, a.work)
    print(C.write_section(res, a.out, 'wooden_hand', 'wooden_hand'))
