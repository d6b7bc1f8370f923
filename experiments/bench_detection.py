"""Detection benchmark: throughput (frames/s per core), recall and corner error on rendered frames.

Frames are rendered (tensorhand.synth.render) from a simulated 5-camera hand
session (tensorhand.synth, paper-like geometry: 9 mm markers ~250 mm away,
strong barrel distortion, optics blur σ = 1 px, noise σ = 2 grey levels), at
1920×1080 and 5120×2880 (focal length scaled
with the width). Truth = the simulator's marker poses projected with the true
camera model; a marker counts as *expected* where the simulator calls it
visible (in view, facing the camera within 70°, ≥ 12 px) — the simulator does
not model occlusion, so recall below 100 % includes markers hidden behind
others.

Throughput: ``detectMarkers`` (sub-pixel refinement, as tensorhand uses it) on
one thread (``cv2.setNumThreads(1)``) = frames per second per core; the same
with OpenCV's default threading in the same process for comparison; and the
same frames detected at half resolution with full-resolution sub-pixel
refinement (``DetectorSettings(downscale=2)``).

Usage::

    .venv/bin/python experiments/bench_detection.py [--frames 8] [--cameras 2] [--sizes 1920x1080,5120x2880]
"""

from __future__ import annotations

import argparse
import json
import time

import cv2
import numpy as np


def run(size: tuple[int, int], n_frames: int, n_cameras: int, variants=((1.0, 0.3),), seed: int = 0) -> list[dict]:
    from tensorhand.synth import SimConfig, simulate_session
    from tensorhand.video.detect import DetectorSettings, detect_markers, make_detector
    from tensorhand.synth.render import (DistortionMap, RenderCamera, background_texture, marker_corners_3d,
                                         marker_quad, marker_texture, project_truth, render_view)

    W, H = size
    cfg = SimConfig(n_frames=n_frames * 10, n_cameras=5, image_size=(W, H), focal_px=1800.0 * W / 5120,
                    pixel_noise_px=0.0, dropout_prob=0.0, seed=seed)
    sim = simulate_session(cfg)
    tr = sim.truth
    frames_idx = np.linspace(0, cfg.n_frames - 1, n_frames).astype(int)
    cams = [1, 3][:n_cameras] if n_cameras <= 2 else list(range(n_cameras))
    tex = [marker_texture(int(m)) for m in tr["marker_ids"]]
    ids = tr["marker_ids"]
    imgs, truths, expect = [], [], []
    t_render = time.perf_counter()
    for j in cams:
        cam = RenderCamera(f"cam{j}", tr["K_true"][j], tr["dist_true"][j], W, H)
        dm = DistortionMap.for_camera(cam)
        bg = background_texture(*dm.ideal_size, np.random.default_rng([seed, j]))
        rng = np.random.default_rng([seed, 100 + j])
        for f in frames_idx:
            R, t = tr["R_marker_cam"][f, j].astype(np.float64), tr["t_marker_cam"][f, j].astype(np.float64)
            imgs.append(render_view(cam, dm, bg, tex, marker_quad(R, t, cfg.marker_size_mm, tex[0]), rng,
                                    blur_sigma_px=1.0, noise_sigma=2.0))
            truths.append(project_truth(marker_corners_3d(R, t, cfg.marker_size_mm), cam))
            expect.append(tr["visible"][f, j])
    t_render = time.perf_counter() - t_render
    truths = np.stack(truths)
    expect = np.stack(expect)
    side = np.linalg.norm(truths[..., 1, :] - truths[..., 0, :], axis=-1)
    cen = truths.mean(-2, keepdims=True)
    big = expect & (side >= 30)
    rows = []
    for downscale, rel in variants:
        det = make_detector(DetectorSettings(relative_window=rel))
        res = {}
        for label, threads in (("1 thread", 1), ("default threads", -1)):
            cv2.setNumThreads(threads)
            detect_markers(imgs[0], det, ids, downscale)  # warm-up
            t0 = time.perf_counter()
            found = [detect_markers(im, det, ids, downscale) for im in imgs]
            res[label] = len(imgs) / (time.perf_counter() - t0)
        cv2.setNumThreads(-1)
        found = np.stack(found)
        ok = np.isfinite(found).all((-1, -2))
        err = np.linalg.norm(found - truths, axis=-1)[ok]
        radial = (((found - truths) * (truths - cen)).sum(-1) / np.linalg.norm(truths - cen, axis=-1))[ok]
        rows.append({
            "size": f"{W}x{H}", "downscale": downscale, "relative_window": rel, "frames": len(imgs), "render_s": round(t_render, 1),
            "fps_per_core": round(res["1 thread"], 2), "fps_default_threads": round(res["default threads"], 2),
            "expected_entries": int(expect.sum()),
            "recall": round(float((ok & expect).sum() / max(expect.sum(), 1)), 4),
            "recall_side_ge_30px": round(float((ok & big).sum() / max(big.sum(), 1)), 4),
            "found_not_expected": int((ok & ~expect).sum()),
            "median_marker_side_px": round(float(np.median(side[expect])), 1),
            "corner_err_median_px": round(float(np.median(err)), 3),
            "corner_err_p90_px": round(float(np.percentile(err, 90)), 3),
            "corner_err_p99_px": round(float(np.percentile(err, 99)), 3),
            "corner_radial_bias_px": round(float(np.mean(radial)), 3),
        })
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8, help="frames per camera")
    ap.add_argument("--cameras", type=int, default=2)
    ap.add_argument("--sizes", default="1920x1080,5120x2880")
    ap.add_argument("--variants", default="1:0.3,1:0.5,2:0.5",
                    help="DOWNSCALE:RELATIVE_WINDOW detector variants to compare (default 1:0.3,1:0.5,2:0.5)")
    ap.add_argument("--json", help="also write the results here")
    a = ap.parse_args()
    rows = []
    for s in a.sizes.split(","):
        W, H = (int(v) for v in s.split("x"))
        var = tuple(tuple(float(x) for x in v.split(":")) for v in a.variants.split(","))
        for r in run((W, H), a.frames, a.cameras, var):
            rows.append(r)
            print(json.dumps(r), flush=True)
    print()
    print("| size | downscale | rel. window | frames | fps/core | fps (all threads) | recall | recall (side ≥ 30 px) | median side px | "
          "corner err median / p90 / p99 px | radial bias px |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['size']} | {r['downscale']:g} | {r['relative_window']:g} | {r['frames']} | {r['fps_per_core']} | {r['fps_default_threads']} | {r['recall']} | "
              f"{r['recall_side_ge_30px']} | {r['median_marker_side_px']} | {r['corner_err_median_px']} / "
              f"{r['corner_err_p90_px']} / {r['corner_err_p99_px']} | {r['corner_radial_bias_px']} |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
