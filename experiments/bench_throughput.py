"""Throughput of the detection front end: decode alone, detect alone, decode + detect (old vs new path).

Test videos (made once, cached under ``/work/renders/throughput/``, not in the repo):
ArUco markers (DICT_4X4_50, 20 markers on a 5×4 grid, 2–3 % of the frame width, moving, rotating,
slightly tilted, never overlapping) pasted with a known homography on a smooth textured background
that drifts, optics blur σ = 1 px, fresh noise σ = 2 grey levels per frame; encoded
with PyAV as limited-range yuv420p, H.264 (libx264, preset veryfast, ~GoPro bit rate)
and HEVC (libx265, preset ultrafast, 8-bit), at 2560×1440 and 5120×2880. Truth = the
pasted markers' outer corners (OpenCV pixel convention) from the homographies.

Measured side by side in one run, per video (see the .md for what each row means):

- decode alone, old path: ``to_ndarray(format="gray")`` (swscale, range expansion),
  PyAV ``thread_type="AUTO"`` (what tensorhand did before);
- decode alone, new path: the luma plane read directly
  (:func:`tensorhand.video.media.iter_gray_frames`), for each decoder threading;
- detect alone: ``detect_markers`` on pre-decoded frames, one thread (``cv2.setNumThreads(1)``);
- decode + detect: the old pipeline (decode then detect in one thread, sequential) and the
  new one (decoder thread feeding a bounded queue, detection in the calling thread), as
  :func:`tensorhand.video.jobs.detect_video` runs them (``jobs=1``: one worker per camera);
- recall and corner error against the truth for the old and the new frames.

Usage::

    .venv/bin/python experiments/bench_throughput.py [--sizes 2560x1440,5120x2880] [--codecs h264,hevc]
        [--frames 90] [--out experiments/results/bench_throughput]
    # the hand videos alone, encoded again as a camera would (see reencode_like_camera):
    .venv/bin/python experiments/bench_throughput.py --sizes "" --hand-reencode \
        --out experiments/results/bench_throughput_hand_reencoded
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np

RENDERS = Path(os.environ.get("TENSORHAND_RENDERS", "/work/renders")) / "throughput"
N_MARKERS = 20
DICTIONARY = "DICT_4X4_50"
#: bit rate per pixel per frame (85 Mbit/s at 2560×1440×30 fps, the held-out session's H.264)
BITS_PER_PIXEL = 85e6 / (2560 * 1440 * 30)
#: frames per detection chunk in the pipelines (small, so that 2 workers split a 60-frame video in 2 ranges;
#: ``process`` uses 64: a tracked chunk of 32 frames has 2 keyframes, one of 64 has 3, so this is pessimistic)
CHUNK = 32
#: chunk of the hand-video rows: ``process``'s default (the tracker restarts on every chunk)
HAND_CHUNK = 64
HWACCEL: str | None = None  # --hwaccel
#: the rendered hand sessions of experiments/accuracy_video.py (used when present)
HAND_GLOB = str(Path(os.environ.get("TENSORHAND_RENDERS", "/work/renders")) / "accuracy_video" / "*" / "videos"
                / "cam*_hand.mp4")


def _camera_stream(out, codec: str, W: int, H: int):
    """A 30 fps output stream of ``out`` encoded about as an action camera does: yuv420p at :data:`BITS_PER_PIXEL`,
    a GOP of 30; H.264 by libx264 ``veryfast`` (High profile), HEVC by libx265 ``ultrafast`` (8-bit)."""
    if codec == "h264":
        st = out.add_stream("libx264", rate=30, options={"preset": "veryfast"})
    else:
        st = out.add_stream("libx265", rate=30, options={"preset": "ultrafast", "x265-params": "log-level=error"})
    st.width, st.height, st.pix_fmt = W, H, "yuv420p"
    st.bit_rate = int(BITS_PER_PIXEL * W * H * 30)
    st.gop_size = 30
    return st


def _marker_images(side: int) -> list[np.ndarray]:
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, DICTIONARY))
    return [cv2.aruco.generateImageMarker(d, i, side) for i in range(N_MARKERS)]


def make_video(path: Path, size: tuple[int, int], n_frames: int, codec: str, seed: int = 0) -> dict:
    """Write the test video and return its truth: corners (F, M, 4, 2) float64, visible (F, M)."""
    import av

    W, H = size
    rng = np.random.default_rng(seed)
    # background: smooth texture, larger than the frame, drifting
    pad = 64
    bg = rng.normal(0, 1, ((H + 2 * pad) // 8, (W + 2 * pad) // 8)).astype(np.float32)
    bg = cv2.resize(cv2.GaussianBlur(bg, (0, 0), 3), (W + 2 * pad, H + 2 * pad), interpolation=cv2.INTER_CUBIC)
    bg = np.clip(128 + 60 * bg / (bg.std() + 1e-6), 30, 225).astype(np.float32)
    side0 = rng.uniform(0.02, 0.03, N_MARKERS) * W
    gx, gy = np.meshgrid(np.linspace(0.2, 0.8, 5), np.linspace(0.2, 0.8, 4))  # a grid: markers never overlap
    centre0 = np.stack([gx.ravel() * W, gy.ravel() * H], -1)
    amp = rng.uniform(0.003, 0.01, (N_MARKERS, 2)) * W
    phase = rng.uniform(0, 2 * np.pi, (N_MARKERS, 3))
    omega = rng.uniform(0.05, 0.15, N_MARKERS)
    tilt = rng.uniform(-0.25, 0.25, (N_MARKERS, 2))
    src_side = int(np.ceil(side0.max() / 6)) * 6
    quiet = src_side // 6
    imgs = _marker_images(src_side)
    src = [cv2.copyMakeBorder(m, quiet, quiet, quiet, quiet, cv2.BORDER_CONSTANT, value=255).astype(np.float32)
           for m in imgs]
    S = src_side + 2 * quiet
    src_corners = np.array([[quiet - 0.5, quiet - 0.5], [quiet + src_side - 0.5, quiet - 0.5],
                            [quiet + src_side - 0.5, quiet + src_side - 0.5], [quiet - 0.5, quiet + src_side - 0.5]])
    truth = np.full((n_frames, N_MARKERS, 4, 2), np.nan)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp" + path.suffix)
    out = av.open(str(tmp), "w")
    st = _camera_stream(out, codec, W, H)
    for f in range(n_frames):
        dx = int(round(pad * 0.8 * np.sin(0.03 * f)))
        dy = int(round(pad * 0.5 * np.cos(0.02 * f)))
        frame = bg[pad + dy:pad + dy + H, pad + dx:pad + dx + W].copy()
        for m in range(N_MARKERS):
            ang = 0.6 * np.sin(omega[m] * f + phase[m, 2])
            c = centre0[m] + amp[m] * np.sin(omega[m] * f + phase[m, :2])
            s = side0[m] / src_side
            R = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]]) * s
            A = np.eye(3)
            A[:2, :2] = R
            A[:2, 2] = c - R @ np.full(2, S / 2 - 0.5)
            P = np.eye(3)
            P[2, :2] = tilt[m] / S
            Hm = A @ np.linalg.inv(np.array([[1, 0, -(S / 2 - 0.5)], [0, 1, -(S / 2 - 0.5)], [0, 0, 1]])) @ P @ \
                np.array([[1, 0, -(S / 2 - 0.5)], [0, 1, -(S / 2 - 0.5)], [0, 0, 1]])
            full = cv2.perspectiveTransform(np.array([[[-0.5, -0.5], [S - 0.5, -0.5], [S - 0.5, S - 0.5],
                                                       [-0.5, S - 0.5]]]), Hm)[0]
            x0, y0 = np.floor(full.min(0)).astype(int) - 3
            x1, y1 = np.ceil(full.max(0)).astype(int) + 3
            if x0 < 0 or y0 < 0 or x1 > W or y1 > H:
                continue
            T = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]]) @ Hm
            roi = (x1 - x0, y1 - y0)
            patch = cv2.warpPerspective(src[m], T, roi, flags=cv2.INTER_LINEAR,
                                        borderValue=0)
            mask = cv2.warpPerspective(np.ones((S, S), np.float32), T, roi, flags=cv2.INTER_LINEAR, borderValue=0)
            sub = frame[y0:y1, x0:x1]
            sub[:] = sub * (1 - mask) + patch * mask
            truth[f, m] = cv2.perspectiveTransform(src_corners[None], Hm)[0]
        frame = cv2.GaussianBlur(frame, (0, 0), 1.0)
        frame += rng.normal(0, 2, frame.shape).astype(np.float32)
        g = np.clip(frame, 0, 255).astype(np.uint8)
        for p in st.encode(av.VideoFrame.from_ndarray(g, format="gray")):
            out.mux(p)
    for p in st.encode():
        out.mux(p)
    out.close()
    tmp.replace(path)
    return {"corners": truth}


def ensure_video(size: tuple[int, int], n_frames: int, codec: str) -> tuple[Path, np.ndarray, float]:
    """The cached test video (made if missing), its truth corners and the seconds spent making it."""
    name = f"markers_{size[0]}x{size[1]}_{n_frames}f_{codec}"
    path, tpath = RENDERS / f"{name}.mp4", RENDERS / f"{name}.truth.npz"
    t0 = time.perf_counter()
    if not (path.exists() and tpath.exists()):
        tr = make_video(path, size, n_frames, codec)
        np.savez(tpath, corners=tr["corners"])
    with np.load(tpath) as z:
        return path, z["corners"], time.perf_counter() - t0


def _cpu() -> float:
    """CPU seconds of this process and of its finished children (the pool workers)."""
    import resource

    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


def _timed(fn) -> tuple[object, float, float]:
    w, c = time.perf_counter(), _cpu()
    out = fn()
    return out, time.perf_counter() - w, _cpu() - c


def _accuracy(found: np.ndarray, truth: np.ndarray) -> dict:
    """Recall of the pasted markers and corner error (px) of those found, against the truth."""
    vis = np.isfinite(truth).all((-1, -2))
    ok = np.isfinite(found).all((-1, -2)) & vis
    err = np.linalg.norm(found[ok] - truth[ok], axis=-1).ravel()
    wrong = np.isfinite(found).all((-1, -2)) & ~vis
    return {"recall": round(float(ok.sum() / max(vis.sum(), 1)), 5), "false_positives": int(wrong.sum()),
            "corner_err_mean_px": round(float(err.mean()), 4) if err.size else None,
            "corner_err_p95_px": round(float(np.percentile(err, 95)), 4) if err.size else None,
            "corner_err_max_px": round(float(err.max()), 4) if err.size else None}


def _pipeline(path: Path, n: int, work: Path, old: bool, jobs: int = 1, ids=None,
              chunk: int = CHUNK, hwaccel: str | None = None, decoder=None, settings=None) -> tuple[np.ndarray, dict]:
    """Detection of the whole video as tensorhand runs it: old (sequential, swscale, whole frame on every frame)
    or new (overlapped, luma, the default tracked detection, or ``settings``)."""
    import shutil

    from tensorhand.video.detect import DetectorSettings
    from tensorhand.video.jobs import _collect, _detect_range, _prepare_dir, detect_cameras
    from tensorhand.video.media import DecoderThreading

    shutil.rmtree(work, ignore_errors=True)
    ids = list(range(N_MARKERS)) if ids is None else ids
    s = DetectorSettings(keyframe_interval=1) if old else (settings or DetectorSettings())
    if old:
        _prepare_dir(path, ids, s, chunk, work)
        (t, wall, cpu) = _timed(lambda: _detect_range(path, ids, work, "cam", s, chunk, overlap=False,
                                                      luma="swscale", decoder=DecoderThreading("AUTO", 0)))
        found = _collect(path, ids, work, "cam", n)[0]
        dec, det, wk = t["decode_busy_s"], t["detect_busy_s"], t["wall_s"]
        label = "old: decode then detect (whole frame every frame) in one thread, swscale grey, AUTO/auto"
    else:
        tim: dict = {}
        res, wall, cpu = _timed(lambda: detect_cameras({"cam": path}, ids, work, s, chunk, jobs=jobs,
                                                       show_progress=False, timings=tim, hwaccel=hwaccel,
                                                       decoder=decoder))
        found = res["cam"][0]
        dec, det, wk = tim["cam"]["decode_busy_s"], tim["cam"]["detect_busy_s"], tim["cam"]["worker_s"]
        label = (f"new: decoder thread + tracked detection{'' if s.edge_tracking else ' without edge tracking'}, luma "
                 f"plane, {tim['cam']['decoder']}, {jobs} worker(s)"
                 f"{' (frame ranges, spawned processes: start-up included)' if jobs > 1 else ''}")
    # overlap: 0 = decoding and detection in turn (wall = decode + detect busy), 1 = the shorter one hidden
    return found, {"label": label, "fps": round(n / wall, 2), "cpu_ms_per_frame": round(cpu / n * 1e3, 1),
                   "wall_s": round(wall, 2), "decode_busy_s": round(dec, 2), "detect_busy_s": round(det, 2),
                   "overlap": round((dec + det - wk) / max(min(dec, det), 1e-9), 3)}


def track_frames(frames: list, ids, chunk: int = CHUNK, settings=None) -> np.ndarray:
    """The tracked detection (default settings unless given) of pre-decoded frames, in chunks as the
    detection jobs run it."""
    from tensorhand.video.detect import DetectorSettings
    from tensorhand.video.tracking import track_frames as track

    return track(frames, ids, settings or DetectorSettings(), chunk_frames=chunk)


def tracked_vs_whole(trk: np.ndarray, whole: np.ndarray) -> dict:
    """Recall of the tracked detection relative to the whole-frame search, and whether common corners agree."""
    vt, vw = np.isfinite(trk).all((-1, -2)), np.isfinite(whole).all((-1, -2))
    both = vt & vw
    same = (trk[both] == whole[both]).all((-1, -2))
    diff = np.abs(trk[both] - whole[both]).max((-1, -2)) if both.any() else np.zeros(0)
    return {"whole_frame_detections": int(vw.sum()), "tracked_detections": int(vt.sum()),
            "recall_vs_whole": round(float(both.sum() / max(vw.sum(), 1)), 5), "extra": int((vt & ~vw).sum()),
            "common_corners_identical": bool(same.all()), "common_identical_fraction": round(float(same.mean()), 6)
            if same.size else None, "common_not_identical": int((~same).sum()),
            "common_max_abs_diff_px": round(float(diff.max()), 4) if diff.size else None}


def bench_one(size: tuple[int, int], n_frames: int, codec: str, work: Path) -> dict:
    import av

    from tensorhand.video.detect import DetectorSettings, detect_markers, make_detector
    from tensorhand.video.media import DecoderThreading, DecodeStats, iter_gray_frames, luma_frame

    path, truth, t_make = ensure_video(size, n_frames, codec)
    n = n_frames
    row: dict = {"size": f"{size[0]}x{size[1]}", "codec": codec, "frames": n, "video": str(path),
                 "mbit_s": round(path.stat().st_size * 8 / (n / 30) / 1e6, 1), "make_s": round(t_make, 1)}
    # frames for detect-alone and the luma check (untimed pass)
    exact, raw, identical, fmt = [], [], True, None
    with av.open(str(path)) as c:
        for fr in c.decode(video=0):
            fmt = fr.format.name
            e, _ = luma_frame(fr, "exact")
            identical &= bool(np.array_equal(e, fr.to_ndarray(format="gray")))
            exact.append(np.ascontiguousarray(e))
            raw.append(np.array(luma_frame(fr, "raw")[0]))
    row["pix_fmt"], row["luma_exact_equals_swscale"] = fmt, identical
    # decode alone
    dec = []

    def decode(th, luma):
        st = DecodeStats()
        for _ in iter_gray_frames(path, threading=th, luma=luma, stats=st):
            pass
        return st.frames

    for label, th, luma in [("old: to_ndarray gray, AUTO/auto", DecoderThreading("AUTO", 0), "swscale")] + \
            [(f"new: luma plane, {t.label()}", t, "exact") for t in
             (DecoderThreading("AUTO", 0), DecoderThreading("FRAME", 0), DecoderThreading("SLICE", 0),
              DecoderThreading("NONE", 1))] + [("new: raw luma (no range table), AUTO/auto",
                                               DecoderThreading("AUTO", 0), "raw")]:
        k, wall, cpu = _timed(lambda: decode(th, luma))
        dec.append({"label": label, "threading": th.label(), "luma": luma, "fps": round(k / wall, 2),
                    "cpu_ms_per_frame": round(cpu / k * 1e3, 1)})
    if HWACCEL:  # the hardware decoder: its speed, and whether its frames are the CPU decoder's
        th = DecoderThreading("AUTO", 0, HWACCEL)
        k, wall, cpu = _timed(lambda: decode(th, "exact"))
        dec.append({"label": f"hardware: luma plane, {th.label()}", "threading": th.label(), "luma": "exact",
                    "fps": round(k / wall, 2), "cpu_ms_per_frame": round(cpu / k * 1e3, 1), "hardware": True})
        hw = [np.array(f) for _, f in iter_gray_frames(path, threading=th)]
        row["hw_frames_equal_cpu"] = len(hw) == len(exact) and all(np.array_equal(a, b) for a, b in zip(hw, exact))
    row["decode"] = dec
    # detect alone (one thread, pre-decoded frames)
    cv2.setNumThreads(1)
    det = make_detector(DetectorSettings())
    ids = list(range(N_MARKERS))
    detect_markers(exact[0], det, ids)
    found_exact, wall, cpu = _timed(lambda: np.stack([detect_markers(g, det, ids) for g in exact]))
    row["detect_whole"] = {"label": "detect_markers (whole frame on every frame, the old default), 1 thread, "
                           "pre-decoded frames", "fps": round(n / wall, 2), "cpu_ms_per_frame": round(cpu / n * 1e3, 1)}
    found_trk, wall, cpu = _timed(lambda: track_frames(exact, ids))
    row["detect"] = {"label": f"tracked (default: keyframe every 32, edge tracking and ROIs between; chunks of "
                     f"{CHUNK}), 1 thread, pre-decoded frames", "fps": round(n / wall, 2), "cpu_ms_per_frame": round(cpu / n * 1e3, 1)}
    row["tracked_vs_whole"] = tracked_vs_whole(found_trk, found_exact)
    noedge = DetectorSettings(edge_tracking=False)
    found_noedge, wall, cpu = _timed(lambda: track_frames(exact, ids, settings=noedge))
    row["detect_no_edge"] = {"label": "tracked without edge tracking (`--no-edge-tracking`: every marker between "
                             "keyframes from an OpenCV search; the default before this run), 1 thread, pre-decoded "
                             "frames", "fps": round(n / wall, 2), "cpu_ms_per_frame": round(cpu / n * 1e3, 1)}
    row["no_edge_vs_whole"] = tracked_vs_whole(found_noedge, found_exact)
    _, wall, cpu = _timed(lambda: [det.detectMarkers(g) for g in exact])
    row["detect_opencv_only"] = {"label": "OpenCV detectMarkers alone (no edge-fit corners), 1 thread",
                                 "fps": round(n / wall, 2), "cpu_ms_per_frame": round(cpu / n * 1e3, 1)}
    found_raw = np.stack([detect_markers(g, det, ids) for g in raw])
    # for comparison only (not the default): OpenCV's detection on frames shrunk 2×, corners at full resolution
    det2 = make_detector(DetectorSettings(downscale=2.0))
    found_ds2, wall, cpu = _timed(lambda: np.stack([detect_markers(g, det2, ids, 2.0) for g in exact]))
    row["detect_downscale2"] = {"label": "detect_markers, DetectorSettings(downscale=2) (not the default), 1 thread",
                                "fps": round(n / wall, 2), "cpu_ms_per_frame": round(cpu / n * 1e3, 1)}
    # decode + detect
    found_old, p_old = _pipeline(path, n, work / "old", old=True)
    found_new, p_new = _pipeline(path, n, work / "new", old=False, jobs=1)
    found_new2, p_new2 = _pipeline(path, n, work / "new2", old=False, jobs=2)
    # the one-worker rule before session 6: one decoder thread per core (now FFmpeg's own count, one more)
    found_n, p_n = _pipeline(path, n, work / "newN", old=False, jobs=1,
                             decoder=DecoderThreading("AUTO", os.cpu_count() or 1))
    p_n["label"] += " (the one-worker rule before session 6)"
    found_e, p_e = _pipeline(path, n, work / "noedge", old=False, jobs=1, settings=noedge)
    cv2.setNumThreads(1)
    row["pipeline"] = [p_old, p_new, p_new2, p_n, p_e]
    row["no_edge_pipeline_equals_its_detection"] = bool(np.array_equal(found_e, found_noedge, equal_nan=True))
    if HWACCEL:
        found_hw, p_hw = _pipeline(path, n, work / "hw", old=False, jobs=1, hwaccel=HWACCEL)
        cv2.setNumThreads(1)
        p_hw["label"] += " (hardware decoder)"
        row["pipeline"].append(p_hw)
        row["hw_pipeline_equals_tracked"] = bool(np.array_equal(found_hw, found_trk, equal_nan=True))
    row["accuracy"] = {"old (swscale grey, whole frame)": _accuracy(found_old, truth),
                       "new (luma, exact, tracked)": _accuracy(found_new, truth),
                       "new, without edge tracking (--no-edge-tracking)": _accuracy(found_e, truth),
                       "whole frame, pre-decoded luma": _accuracy(found_exact, truth),
                       "new raw luma (limited range)": _accuracy(found_raw, truth),
                       "downscale=2 (not the default)": _accuracy(found_ds2, truth)}
    row["old_pipeline_equals_whole_frame"] = bool(np.array_equal(found_exact, found_old, equal_nan=True))
    row["new_pipelines_equal_tracked"] = bool(np.array_equal(found_new, found_trk, equal_nan=True)
                                              and np.array_equal(found_new2, found_trk, equal_nan=True)
                                              and np.array_equal(found_n, found_trk, equal_nan=True))
    best = max((d for d in dec if d["luma"] == "exact" and not d.get("hardware")), key=lambda d: d["fps"])
    dc, tc = best["cpu_ms_per_frame"], row["detect"]["cpu_ms_per_frame"]
    p_best = max(p_new, p_new2, key=lambda p: p["fps"])
    row["ratios"] = {
        "best_new_decode": best["label"],
        "pipeline_new_1worker_over_best_decode": round(p_new["fps"] / best["fps"], 3),
        "pipeline_best_new_over_best_decode": round(p_best["fps"] / best["fps"], 3),
        "pipeline_old_over_best_decode": round(p_old["fps"] / best["fps"], 3),
        "pipeline_new_over_old": round(p_best["fps"] / p_old["fps"], 3),
        "cpu_bound_ratio": round(dc / (dc + tc), 3),
        "cpu_bound_ratio_whole_frame": round(dc / (dc + row["detect_whole"]["cpu_ms_per_frame"]), 3),
        "cpu_bound_ratio_downscale2": round(dc / (dc + row["detect_downscale2"]["cpu_ms_per_frame"]), 3),
        "pipeline_no_edge_1worker_over_best_decode": round(p_e["fps"] / best["fps"], 3),
        "cpu_bound_ratio_no_edge": round(dc / (dc + row["detect_no_edge"]["cpu_ms_per_frame"]), 3),
    }
    return row


def reencode_like_camera(src: Path, dst: Path) -> Path:
    """``src`` decoded and encoded again as the grid videos are (libx264 ``veryfast``: High profile, CABAC, B-frames;
    :data:`BITS_PER_PIXEL`, i.e. 85 Mbit/s at 2560×1440, a GOP of 30), cached at ``dst``.

    Why: the rendered hand videos are written with ``ultrafast`` at crf 12 (Constrained Baseline, CAVLC), which
    decodes ~2.3× cheaper per frame than this encoding of the same frames (25.4 vs 58.3 CPU ms at 2560×1440,
    ``experiments/results/bench_throughput_hand_*.md``), so
    decode + detect / decode alone on them understates what a user's hand footage reaches."""
    import av

    if dst.exists():
        return dst
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_suffix(".tmp" + dst.suffix)
    with av.open(str(src)) as inp, av.open(str(tmp), "w") as out:
        vin = inp.streams.video[0]
        st = _camera_stream(out, "h264", vin.width, vin.height)
        for fr in inp.decode(vin):
            for pkt in st.encode(fr.reformat(format="yuv420p")):
                out.mux(pkt)
        for pkt in st.encode():
            out.mux(pkt)
    tmp.rename(dst)
    return dst


def bench_hand(paths: list[str], work: Path) -> dict:
    """Rendered hand videos (the accuracy_video sessions): decode alone, detect alone (whole frame / tracked),
    the new pipeline (1 worker), and the tracked detection's recall relative to the whole-frame search."""
    import av

    from tensorhand.video.detect import DetectorSettings, detect_markers, make_detector
    from tensorhand.video.media import DecoderThreading, DecodeStats, iter_gray_frames, luma_frame

    ids = list(range(50))
    tot = {k: [0.0, 0.0] for k in ("decode", "whole", "tracked", "tracked_window", "pipeline", "tracked_no_edge",
                                   "pipeline_no_edge")}  # wall s, CPU s
    n_all, cmp_all, cmp_window, cmp_noedge, per = 0, [], [], [], []
    for path in paths:
        path = Path(path)
        with av.open(str(path)) as c:
            vs = c.streams.video[0]
            enc = {"profile": vs.codec_context.profile, "fps": float(vs.average_rate or 30)}
            frames = [np.ascontiguousarray(luma_frame(fr, "exact")[0]) for fr in c.decode(video=0)]
        n = len(frames)

        def decode():
            st = DecodeStats()
            for _ in iter_gray_frames(path, threading=DecoderThreading("AUTO", 0), luma="exact", stats=st):
                pass
            return st.frames

        _, w, cp = _timed(decode)
        tot["decode"][0] += w
        tot["decode"][1] += cp
        cv2.setNumThreads(1)
        det = make_detector(DetectorSettings())
        whole, w, cp = _timed(lambda: np.stack([detect_markers(g, det, ids) for g in frames]))
        tot["whole"][0] += w
        tot["whole"][1] += cp
        trk, w, cp = _timed(lambda: track_frames(frames, ids, HAND_CHUNK))
        tot["tracked"][0] += w
        tot["tracked"][1] += cp
        # the backward sweep searching the whole kept window (sweep_misses = keyframe_interval: before e6c9fd1)
        trk_w, w, cp = _timed(lambda: track_frames(frames, ids, HAND_CHUNK, DetectorSettings(sweep_misses=32)))
        tot["tracked_window"][0] += w
        tot["tracked_window"][1] += cp
        cmp_window.append(tracked_vs_whole(trk_w, whole))
        noedge = DetectorSettings(edge_tracking=False)
        trk_e, w, cp = _timed(lambda: track_frames(frames, ids, HAND_CHUNK, noedge))
        tot["tracked_no_edge"][0] += w
        tot["tracked_no_edge"][1] += cp
        cmp_noedge.append(tracked_vs_whole(trk_e, whole))
        _, p_e = _pipeline(path, n, work / "hand_noedge", old=False, jobs=1, ids=ids, chunk=HAND_CHUNK,
                           settings=noedge)
        cv2.setNumThreads(1)
        tot["pipeline_no_edge"][0] += p_e["wall_s"]
        tot["pipeline_no_edge"][1] += p_e["cpu_ms_per_frame"] * n / 1e3
        found, p = _pipeline(path, n, work / "hand", old=False, jobs=1, ids=ids, chunk=HAND_CHUNK)
        cv2.setNumThreads(1)
        tot["pipeline"][0] += p["wall_s"]
        tot["pipeline"][1] += p["cpu_ms_per_frame"] * n / 1e3
        cmp = tracked_vs_whole(trk, whole)
        cmp["pipeline_equals_tracked"] = bool(np.array_equal(found, trk, equal_nan=True))
        per.append({"video": str(path), "frames": n, "profile": enc["profile"],
                    "mbit_s": round(path.stat().st_size * 8 * enc["fps"] / max(n, 1) / 1e6, 1), **cmp})
        cmp_all.append((trk, whole))
        n_all += n
        print(json.dumps(per[-1]), flush=True)
    rate = {k: {"fps": round(n_all / v[0], 2), "cpu_ms_per_frame": round(v[1] / n_all * 1e3, 1)} for k, v in tot.items()}
    vt = sum(int(np.isfinite(t).all((-1, -2)).sum()) for t, _ in cmp_all)
    vw = sum(int(np.isfinite(w).all((-1, -2)).sum()) for _, w in cmp_all)
    both = sum(int((np.isfinite(t).all((-1, -2)) & np.isfinite(w).all((-1, -2))).sum()) for t, w in cmp_all)
    dc = rate["decode"]["cpu_ms_per_frame"]
    return {"videos": len(paths), "frames": n_all, "rates": rate, "per_video": per,
            "recall_vs_whole": round(both / max(vw, 1), 5), "whole_frame_detections": vw, "tracked_detections": vt,
            "extra": vt - both, "common_corners_identical": all(v["common_corners_identical"] for v in per),
            "profiles": sorted({str(v["profile"]) for v in per}),
            "mbit_s_mean": round(float(np.mean([v["mbit_s"] for v in per])), 1),
            "common_not_identical": sum(v["common_not_identical"] for v in per),
            "common_max_abs_diff_px": max((v["common_max_abs_diff_px"] or 0) for v in per),
            "pipeline_equals_tracked": all(v["pipeline_equals_tracked"] for v in per),
            "no_edge_tracking": {"tracked_detections": sum(c["tracked_detections"] for c in cmp_noedge),
                              "common": sum(c["tracked_detections"] - c["extra"] for c in cmp_noedge),
                              "extra": sum(c["extra"] for c in cmp_noedge)},
            "window_sweep": {"tracked_detections": sum(c["tracked_detections"] for c in cmp_window),
                             "common": sum(c["tracked_detections"] - c["extra"] for c in cmp_window),
                             "common_not_identical": sum(c["common_not_identical"] for c in cmp_window)},
            "ratios": {"pipeline_over_decode": round(rate["pipeline"]["fps"] / rate["decode"]["fps"], 3),
                       "pipeline_no_edge_over_decode": round(rate["pipeline_no_edge"]["fps"] / rate["decode"]["fps"], 3),
                       "cpu_bound_ratio_no_edge": round(dc / (dc + rate["tracked_no_edge"]["cpu_ms_per_frame"]), 3),
                       "cpu_bound_ratio": round(dc / (dc + rate["tracked"]["cpu_ms_per_frame"]), 3),
                       "cpu_bound_ratio_whole_frame": round(dc / (dc + rate["whole"]["cpu_ms_per_frame"]), 3)}}


def _md(res: dict) -> str:
    L = [f"# Detection throughput: decode alone, detect alone, decode + detect\n",
         f"Command: `{res['command']}`  \ngit HEAD: `{res['git_head']}`  \nMachine: {res['machine']}  \n"
         f"Load: {res['load']}\n",
         "What the rows mean (2 cores here; every figure is wall-clock frames/s of one video, and CPU ms per "
         "frame summed over all threads and processes):\n",
         "- **decode alone**: the video decoded to grey frames and nothing else, the decoder free to use every "
         "core with the threading named (`AUTO/auto` = frame + slice threads, FFmpeg's own count: one frame thread more than the CPUs). "
         "This is the ceiling: on a machine where decoding takes all cores, decode + detect can only approach "
         "it if detection costs little CPU next to decoding.",
         "- **detect alone**: on pre-decoded frames, one thread (as in a worker), edge-fit corners: *whole "
         "frame* = `detect_markers`, OpenCV searching the whole frame on every frame (the default before "
         "tracking); *tracked* = the default `MarkerTracker` (whole frame on keyframes, every 32 frames and at "
         "the end of each chunk; in between, each marker found in the previous frame followed by the edge fit "
         "(edge tracking) and regions around the other recent markers; backward sweeps, each giving up on "
         "a marker after 8 kept frames without it). Without edge tracking (`--no-edge-tracking`, the default "
         "before this run) a marker found by both has the same corners bit for bit; with it, the followed markers "
         "have the edge fit's corners from another start; *recall vs whole* = the share of the whole-frame "
         "search's detections the tracked one also finds.",
         "- **decode + detect**: the whole detection of the video as `tensorhand process` runs it: *old* = "
         "the path before this change (decode, then detect, in one thread; swscale grey frames); *new* = luma "
         "plane, a decoder thread feeding a bounded queue, detection in the worker's thread; with 1 worker "
         "(in-process, decoder AUTO with FFmpeg's own thread count, one more than the cores; also with one per "
         "core, the rule before session 6) and 2 workers (2 spawned processes over 2 frame ranges, "
         "decoder AUTO/1 each; start-up of the processes included).",
         "- **overlap** (decode + detect rows) = (decoder busy s + detection busy s − worker wall s) / the "
         "smaller of the two busy times: 0 when decoding and detection run in turn, 1 when the shorter stage is "
         "entirely hidden behind the longer (on a loaded machine both threads wait for the same cores).",
         "- **cpu_bound_ratio** = decode CPU / (decode CPU + detect CPU) per frame: the best decode + detect "
         "can reach relative to decode alone when all cores are busy (both stages need the same cores). "
         "The issue's target (decode + detect ≥ 0.8 × decode alone) is reachable on a saturated machine only "
         "where this exceeds 0.8; where cores are idle during decoding (one video on many cores), the "
         "overlap hides detection behind decoding.\n"]
    for r in res["rows"]:
        L.append(f"## {r['size']} {r['codec']} ({r['frames']} frames, {r['mbit_s']} Mbit/s at 30 fps, "
                 f"{r['pix_fmt']})\n")
        L.append("| stage | path | frames/s | CPU ms/frame | overlap |\n| --- | --- | ---: | ---: | ---: |")
        for d in r["decode"]:
            L.append(f"| decode alone | {d['label']} | {d['fps']} | {d['cpu_ms_per_frame']} | |")
        for d in (r["detect_whole"], r["detect"], r["detect_opencv_only"], r["detect_downscale2"],
                  *([r["detect_no_edge"]] if "detect_no_edge" in r else [])):
            L.append(f"| detect alone | {d['label']} | {d['fps']} | {d['cpu_ms_per_frame']} | |")
        for p in r["pipeline"]:
            L.append(f"| decode + detect | {p['label']} | {p['fps']} | {p['cpu_ms_per_frame']} | "
                     f"{p.get('overlap', '')} |")
        q = r["ratios"]
        L.append(f"\nRatios: new decode + detect / best decode alone ({q['best_new_decode']}): "
                 f"1 worker {q['pipeline_new_1worker_over_best_decode']}, best of 1/2 workers "
                 f"{q['pipeline_best_new_over_best_decode']} (old pipeline: {q['pipeline_old_over_best_decode']}); "
                 f"new / old pipeline {q['pipeline_new_over_old']}×; cpu_bound_ratio {q['cpu_bound_ratio']} "
                 f"(whole-frame detection: {q['cpu_bound_ratio_whole_frame']}; downscale=2: "
                 f"{q['cpu_bound_ratio_downscale2']}).  ")
        tv = r["tracked_vs_whole"]
        L.append(f"Luma frames bit-identical to swscale's grey: {r['luma_exact_equals_swscale']}; old pipeline = "
                 f"whole-frame detection of the pre-decoded frames: {r['old_pipeline_equals_whole_frame']}; new "
                 f"pipelines (1 and 2 workers) = tracked detection of the pre-decoded frames: "
                 f"{r['new_pipelines_equal_tracked']}. Tracked vs whole frame: recall {tv['recall_vs_whole']} "
                 f"({tv['tracked_detections']} / {tv['whole_frame_detections']}, {tv['extra']} extra); common "
                 f"corners not bit-identical: {tv['common_not_identical']} (max |Δ| {tv['common_max_abs_diff_px']} "
                 f"px).  ")
        if "no_edge_vs_whole" in r:
            ev = r["no_edge_vs_whole"]
            L.append(f"Without edge tracking (`--no-edge-tracking`): 1 worker "
                     f"{q['pipeline_no_edge_1worker_over_best_decode']} of decode alone, cpu_bound_ratio "
                     f"{q['cpu_bound_ratio_no_edge']}; recall vs whole frame {ev['recall_vs_whole']} ({ev['extra']} "
                     f"extra); common corners not bit-identical to the whole-frame search's: "
                     f"{ev['common_not_identical']} (max |Δ| {ev['common_max_abs_diff_px']} px); its pipeline = its "
                     f"detection of the pre-decoded frames: {r['no_edge_pipeline_equals_its_detection']}.")
        L.append("")
        if "hw_frames_equal_cpu" in r:
            L.append(f"Hardware decoder: frames bit-identical to the CPU decoder's: {r['hw_frames_equal_cpu']}; its "
                     f"pipeline = tracked detection of the CPU's frames: {r.get('hw_pipeline_equals_tracked')}.\n")
        L.append("| frames | recall | false pos. | corner err mean / p95 / max (px) |\n| --- | ---: | ---: | --- |")
        for k, a in r["accuracy"].items():
            L.append(f"| {k} | {a['recall']} | {a['false_positives']} | {a['corner_err_mean_px']} / "
                     f"{a['corner_err_p95_px']} / {a['corner_err_max_px']} |")
        L.append("")
    h = res.get("hand")
    if h:
        L.append(f"## Rendered hand videos ({h['videos']} videos, {h['frames']} frames, 2560x1440 H.264, the "
                 "accuracy_video sessions" + (", encoded again as a camera would: libx264 veryfast, GOP 30, as the "
                 "grids" if res.get("hand_reencoded") else "") + (f"; profile {', '.join(h['profiles'])}, "
                 f"{h['mbit_s_mean']} Mbit/s on average" if "profiles" in h else "") + ")\n")
        L.append("| stage | frames/s | CPU ms/frame |\n| --- | ---: | ---: |")
        for k, lab in (("decode", "decode alone (luma plane, AUTO/auto)"),
                       ("whole", "detect alone, whole frame every frame, 1 thread"),
                       ("tracked", "detect alone, tracked (default), 1 thread, chunks of 64 (process's default)"),
                       ("tracked_window", "detect alone, tracked, backward sweep over the whole 32-frame window "
                                          "(`sweep_misses=32`, the default before e6c9fd1)"),
                       ("pipeline", "decode + detect, new pipeline (tracked), 1 worker"),
                       ("tracked_no_edge", "detect alone, tracked without edge tracking (`--no-edge-tracking`), 1 "
                                        "thread, chunks of 64"),
                       ("pipeline_no_edge", "decode + detect, new pipeline without edge tracking, 1 worker")):
            L.append(f"| {lab} | {h['rates'][k]['fps']} | {h['rates'][k]['cpu_ms_per_frame']} |")
        q = h["ratios"]
        L.append(f"\nRatios: decode + detect / decode alone {q['pipeline_over_decode']}; cpu_bound_ratio "
                 f"{q['cpu_bound_ratio']} (whole-frame detection: {q['cpu_bound_ratio_whole_frame']}). Tracked vs "
                 f"whole frame: recall {h['recall_vs_whole']} ({h['tracked_detections']} / "
                 f"{h['whole_frame_detections']}, {h['extra']} extra); common corners not bit-identical: "
                 f"{h['common_not_identical']} of {h['tracked_detections'] - h['extra']} (max |Δ| "
                 f"{h['common_max_abs_diff_px']} px); pipeline = tracked detection of the pre-decoded frames: "
                 f"{h['pipeline_equals_tracked']}. With the whole-window sweep: recall "
                 f"{round(h['window_sweep']['common'] / max(h['whole_frame_detections'], 1), 5)} "
                 f"({h['window_sweep']['common']} common, {h['window_sweep']['common_not_identical']} not "
                 f"bit-identical).  ")
        if "no_edge_tracking" in h:
            e = h["no_edge_tracking"]
            L.append(f"Without edge tracking: decode + detect / decode alone {q['pipeline_no_edge_over_decode']}, "
                     f"cpu_bound_ratio {q['cpu_bound_ratio_no_edge']}; recall vs whole frame "
                     f"{round(e['common'] / max(h['whole_frame_detections'], 1), 5)} ({e['extra']} extra).\n")
    return "\n".join(L)


def main() -> None:
    import platform
    import sys

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="2560x1440,5120x2880")
    ap.add_argument("--codecs", default="h264,hevc")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--out", default="experiments/results/bench_throughput")
    ap.add_argument("--hand", default=HAND_GLOB, help="glob of rendered hand videos ('' = none)")
    ap.add_argument("--hwaccel", default=None, metavar="DEVICE",
                    help="also decode on this hardware decoder (cuda = NVDEC): decode-alone and decode + detect rows, "
                         "and whether its frames equal the CPU's")
    ap.add_argument("--hand-reencode", action="store_true",
                    help="encode the hand videos again as a camera would (veryfast, 85 Mbit/s at 2560x1440) first")
    a = ap.parse_args()
    global HWACCEL
    HWACCEL = a.hwaccel
    root = Path(__file__).resolve().parents[1]
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True,
                          text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--", "tensorhand", "experiments/bench_throughput.py"],
                           cwd=root, capture_output=True, text=True).stdout.strip()
    res = {"command": "python experiments/bench_throughput.py " + " ".join(sys.argv[1:]),
           "git_head": head + (" (working tree differs)" if dirty else ""),
           "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
           "load": "load average {:.1f} / {:.1f} / {:.1f} at the start".format(*os.getloadavg()), "rows": []}
    t0 = time.perf_counter()
    for sz in filter(None, a.sizes.split(",")):
        w, h = (int(x) for x in sz.split("x"))
        for codec in a.codecs.split(","):
            r = bench_one((w, h), a.frames, codec, RENDERS / "work")
            res["rows"].append(r)
            print(json.dumps({k: r[k] for k in ("size", "codec", "ratios")}), flush=True)
    import glob as _glob

    hand = sorted(_glob.glob(a.hand)) if a.hand else []
    if hand and a.hand_reencode:
        hand = [str(reencode_like_camera(Path(p), RENDERS / "hand_reencoded" / Path(p).parent.parent.name
                                         / Path(p).name)) for p in hand]
        res["hand_reencoded"] = True
    if hand:
        res["hand"] = bench_hand(hand, RENDERS / "work")
        print(json.dumps({"hand": res["hand"]["ratios"], "recall_vs_whole": res["hand"]["recall_vs_whole"]}),
              flush=True)
    write_results(res, root / a.out, t0, _md)


def write_results(res: dict, out: Path, t0: float, md) -> None:
    """Finish ``res`` (the load at the end, the total time since ``t0``) and write it to ``out``.json and, by
    ``md(res)``, ``out``.md."""
    res["load"] += ", {:.1f} at the end".format(os.getloadavg()[0])
    res["total_s"] = round(time.perf_counter() - t0, 1)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(res, indent=1))
    out.with_suffix(".md").write_text(md(res))
    print(f"wrote {out}.json/.md in {res['total_s']} s")


if __name__ == "__main__":
    from tensorhand.errors import InputError

    try:
        main()
    except InputError as e:  # e.g. --hwaccel without such a device
        raise SystemExit(f"bench_throughput: {e}") from None
