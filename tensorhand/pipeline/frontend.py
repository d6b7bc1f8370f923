"""The video front end of ``process``: videos checked, intrinsics, sync, detection, sub-frame resampling.

Each function handles every camera of one kind of video (``hand`` or
``board``) and reports what it cannot use as a problem of its stage
(:class:`~tensorhand.problems.Problems`), leaving that camera out, instead of
stopping the run.
"""

from __future__ import annotations

import dataclasses

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..io.outputs import write_json
from ..problems import Problems
from ..video.detect import DetectorSettings
from ..video.jobs import assemble_detections, detect_cameras, throughput_summary
from ..video.intrinsics import Intrinsics, calibrate_from_video, load_intrinsics, save_intrinsics
from ..video.media import probe_video
from ..video.session import Session
from ..video.subframe import resample_to_reference_times, subframe_shifts
from ..video.sync import DEFAULT_MIN_CONFIDENCE, audio_offsets
from .options import ProcessOptions

__all__ = ["log", "check_videos", "session_intrinsics", "sync_videos", "exact_offsets", "resample_subframe",
           "detector_settings", "detect_videos"]


def log(progress: bool, msg: str) -> None:
    """Print ``msg`` as a ``tensorhand process`` progress line when ``progress``."""
    if progress:
        print(f"tensorhand process: {msg}", flush=True)


def check_videos(sess: Session, kind: str, problems: Problems, tol: float) -> dict[str, Path]:
    """camera → video path of the cameras whose ``kind`` video is usable."""
    ok: dict[str, Path] = {}
    for n, c in sess.cameras.items():
        p = c.hand_video if kind == "hand" else c.board_video
        if p is None:
            if kind == "board":
                problems.add("board", n, f"camera {n!r}: no board_video in {sess.source}: no size factor, "
                                         "no extrinsics: the camera contributes to orient_mat only through "
                                         "manual overrides")
            continue
        try:
            info = probe_video(p, n)
        except InputError as e:
            problems.add(kind, n, str(e), p)
            continue
        if abs(info.fps - sess.fps) > tol * sess.fps:
            problems.add(kind, n, f"camera {n!r} ({p}): frame rate {info.fps:.3f} fps differs from the session's "
                                  f"{sess.fps:g} fps (set 'fps' in {sess.source} or re-encode); camera left out", p)
            continue
        if info.n_frames <= 0:
            problems.add(kind, n, f"camera {n!r} ({p}): the video holds no frames; camera left out", p)
            continue
        ok[n] = p
    return ok


def session_intrinsics(sess: Session, out: Path, names: list[str], problems: Problems,
                       progress: bool) -> dict[str, Intrinsics]:
    """camera → intrinsics of ``names``: given files, or calibrated from the checkerboard video.

    Calibrations are cached under ``out/intrinsics`` and reused while the video and
    the board geometry are unchanged; a camera that fails is reported and left out.
    """
    res: dict[str, Intrinsics] = {}
    for n in names:
        c = sess.cameras[n]
        try:
            if c.intrinsics is not None:
                intr = load_intrinsics(c.intrinsics, n)
            else:
                cache = out / "intrinsics" / f"{n}.yaml"
                stamp = out / "intrinsics" / f"{n}.source.json"
                src = {"video": str(c.checkerboard_video), "inner": list(sess.checkerboard_inner or ()),
                       "square_mm": sess.checkerboard_square_mm,
                       "mtime_ns": c.checkerboard_video.stat().st_mtime_ns if c.checkerboard_video.exists() else 0}
                if cache.exists() and stamp.exists() and json.loads(stamp.read_text()) == src:
                    intr = load_intrinsics(cache, n)
                else:
                    log(progress, f"calibrating {n} from {c.checkerboard_video}")
                    intr = calibrate_from_video(c.checkerboard_video, sess.checkerboard_inner,
                                                sess.checkerboard_square_mm, camera=n, show_progress=progress)
                    save_intrinsics(cache, intr, sess.checkerboard_square_mm)
                    write_json(stamp, src)
                    log(progress, f"{n}: RMS {intr.rms:.3f} px, fx {intr.K[0, 0]:.2f} from {intr.n_views} views")
            res[n] = intr
        except InputError as e:
            problems.add("intrinsics", n, f"camera {n!r}: {e}; camera left out")
    return res


def sync_videos(sess: Session, kind: str, videos: dict[str, Path], problems: Problems,
                opt: ProcessOptions) -> tuple[dict[str, int], dict]:
    """Offsets of the usable cameras (those failing audio sync are dropped)."""
    if sess.sync == "none":
        return {n: 0 for n in videos}, {"method": "none"}
    if sess.sync == "offsets":
        return {n: sess.offsets[kind][n] for n in videos}, {"method": "offsets"}
    ref = sess.reference_camera
    if ref not in videos:
        raise InputError(f"{sess.source}: the reference camera {ref!r} has no usable {kind} video; "
                         "cannot synchronise")
    usable = dict(videos)
    thr = sess.sync_min_confidence or DEFAULT_MIN_CONFIDENCE
    # find cameras without audio first (each reported, then left out)
    for n in list(usable):
        try:
            info = probe_video(usable[n], n)
            if not info.has_audio:
                raise InputError(f"camera {n!r} ({usable[n]}): the video has no audio track; audio sync needs one "
                                 f"(set sync: none or give frame offsets in {sess.source})")
        except InputError as e:
            if n == ref:
                raise
            problems.add(f"sync-{kind}", n, f"{e}; camera left out of the {kind} stage", usable[n])
            usable.pop(n)
    offsets: dict[str, int] = {}
    report: dict[str, Any] = {"method": "audio", "min_confidence": thr, "cameras": {}}
    for n in usable:
        if n == ref:
            continue
        try:
            r = audio_offsets({ref: usable[ref], n: usable[n]}, ref, sess.fps, min_confidence=thr,
                              allow_low_confidence=opt.allow_low_sync_confidence)
        except InputError as e:
            problems.add(f"sync-{kind}", n, f"{e}; camera left out of the {kind} stage", usable[n])
            continue
        offsets[n] = r.offsets[n]
        if not r.confidence[n] >= thr:  # accepted only because the user asked for it: say so
            problems.add(f"sync-{kind}", n, f"camera {n!r} ({usable[n]}): audio offset {r.offsets[n]} frames "
                                            f"accepted at confidence {r.confidence[n]:.2f}, below the threshold "
                                            f"{thr:g} (--allow-low-sync-confidence); check the offset", usable[n])
        report["cameras"][n] = {"offset_frames": r.offsets[n], "offset_exact_frames": r.offsets_exact[n],
                                "lag_s": r.lags_s[n], "confidence": r.confidence[n],
                                "correlation": r.correlation[n]}
    offsets[ref] = 0
    report["cameras"][ref] = {"offset_frames": 0, "offset_exact_frames": 0.0, "reference": True}
    return {n: offsets[n] for n in usable if n in offsets}, report


def exact_offsets(det, report: dict) -> np.ndarray:
    """(C,) audio offsets before rounding (the rounded ones where sync was not by audio)."""
    rounded = det.extra["frame_offsets"].astype(np.float64)
    cams = report.get("cameras", {})
    return np.array([float(cams.get(n, {}).get("offset_exact_frames", rounded[j]))
                     for j, n in enumerate(det.camera_names)])


def resample_subframe(det, report: dict, opt: ProcessOptions) -> dict[str, Any]:
    """Resample ``det``'s corners in place to the reference's frame times; returns a summary."""
    exact = exact_offsets(det, report)
    shift = subframe_shifts(exact, det.extra["frame_offsets"])
    det.extra["frame_offsets_exact"] = exact
    if not opt.subframe:
        return {"applied": False, "shift_frames": dict(zip(det.camera_names, shift.tolist()))}
    det.corners, interp = resample_to_reference_times(det.corners, shift, opt.subframe_min_shift)
    det.extra["subframe_shift"] = shift
    n = interp.sum((0, 2))
    return {"applied": True, "min_shift_frames": opt.subframe_min_shift,
            "shift_frames": dict(zip(det.camera_names, shift.tolist())),
            "interpolated_entries": dict(zip(det.camera_names, (int(v) for v in n)))}


def detector_settings(opt: ProcessOptions, dictionary: str) -> DetectorSettings:
    """The detector settings ``process`` uses for markers of ``dictionary`` (also ``tensorhand batch``'s plan)."""
    return dataclasses.replace(opt.detector or DetectorSettings(), dictionary=dictionary)


def detect_videos(kind: str, videos: dict[str, Path], offsets: dict[str, int], ids, dictionary: str,
                  sess: Session, out: Path, opt: ProcessOptions, problems: Problems,
                  throughput: dict | None = None):
    """Detections of ``ids`` in the synchronised ``videos`` (parallel, resumable under ``out/work/<kind>``).

    ``throughput``, if given, gets ``throughput[kind]``: frames/s of decoding and of decode +
    detect per camera and in total (:func:`~tensorhand.video.jobs.throughput_summary`).
    """
    settings = detector_settings(opt, dictionary)
    names = [n for n in sess.camera_names if n in videos and n in offsets]
    timings: dict = {}
    t0 = time.perf_counter()
    res = detect_cameras({n: videos[n] for n in names}, ids, out / "work" / kind, settings, opt.chunk_frames,
                         opt.jobs, opt.progress, opt.max_new_chunks, desc=f"detect {kind}", timings=timings,
                         hwaccel=opt.hwaccel)
    if throughput is not None:
        throughput[kind] = throughput_summary(timings, time.perf_counter() - t0, opt.jobs or os.cpu_count() or 1)
    for n, (_, msgs) in res.items():
        for m in msgs:
            problems.add(f"detect-{kind}", n, m, videos[n])
    ref = sess.reference_camera if sess.reference_camera in res else None
    det = assemble_detections({n: r[0] for n, r in res.items()}, names, ids, sess.fps, offsets,
                              reference_camera=ref)
    return det
