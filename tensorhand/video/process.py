"""``tensorhand process session.yaml --out DIR``: videos → joint angles in one run.

Stages (each one's output is written before the next starts, atomically):

1. check every video (exists, opens, frame rate = the session's) and load or
   calibrate the intrinsics (``DIR/intrinsics/<cam>.yaml`` for calibrated ones);
2. synchronise the hand videos and the board videos (audio, none, or given
   offsets) → ``DIR/sync.json``; the rounded offsets align the frames and the
   sub-frame remainders are removed by interpolating each camera's corners in
   time onto the reference's frame times (:mod:`tensorhand.video.subframe`;
   ``subframe``, the default);
3. detect the board markers and the hand markers in every frame of every video
   (parallel, resumable from ``DIR/work/``) → ``DIR/board_detections.npz``,
   ``DIR/detections.npz``;
4. board stage: per-camera marker size and extrinsics in closed form (SPEC
   §4.3–§4.4) → ``DIR/rig_closed_form.json``, then (``refine``, the default)
   the board bundle adjustment (SPEC §7) from there, kept only where it lowers
   the registered-marker residuals (the paper's Table 2) and the reprojection
   RMS of every camera → ``DIR/rig.json`` (the rig the engine uses),
   ``DIR/board.json`` (the board spec used), ``DIR/board_report.json``
   (closed-form report, ``bundle_adjustment`` report, ``rig_used``);
5. engine → ``DIR/angles.parquet``, ``DIR/angles.csv``, ``DIR/selection.json``;
6. plots → ``DIR/plots/*.png``; and ``DIR/process_report.json`` (problems,
   offsets, timings).

Bad input for one camera (missing or unreadable video, no audio, wrong frame
rate, board never seen, corrupt frames) is reported with the camera and the
file, and the camera is left out of what it cannot take part in; the run only
stops when nothing sensible is left (e.g. the reference camera's hand video).

Outcome checks (:mod:`tensorhand.problems`) run before anything is written:
no marker of the layout detected at all (always fatal: nothing to write), no
camera beyond the reference registered by the board stage, or a method with
more than half its values NaN make the run fail with :class:`OutcomeError`
unless ``allow_partial``. Every final file above goes through one
:func:`~tensorhand.io.outputs.output_dir` output set (staged, then committed as
a unit; a lock refuses a second run on the same ``DIR``), so a failed, crashed
or full-disk run leaves the previous run's files as they were. The resumable
detection work folder ``DIR/work/`` and the intrinsics cache ``DIR/intrinsics/``
are outside the set and written as before.

Problems are collected as data (:class:`~tensorhand.problems.Problems`: stage,
camera, file, message) and returned in the report; nothing is printed twice,
and library-internal warnings are only counted
(``suppressed_library_warnings``).
"""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..io import CameraModel, Rig, save_detections, save_rig
from ..io.outputs import PROCESS_FILES, OutputSet, describe_os_error, output_dir, write_json
from ..problems import (
    MAX_NAN_FRACTION, OutcomeError, Problem, Problems, check_angles, check_cameras_left, check_detections,
    check_registration, check_zero_window, is_own_warning,
)
from .detect import DetectorSettings, assemble_detections, detect_cameras
from .intrinsics import Intrinsics, calibrate_from_video, load_intrinsics, save_intrinsics
from .media import probe_video
from .session import Session, load_session
from .subframe import DEFAULT_MIN_SHIFT, resample_to_reference_times, subframe_shifts
from .sync import DEFAULT_MIN_CONFIDENCE, audio_offsets

__all__ = ["ProcessOptions", "process_session", "refine_board_rig", "refinement_regressions", "OutcomeError"]


@dataclass
class ProcessOptions:
    """Options of :func:`process_session`.

    Attributes:
        jobs: detection worker processes (default: CPU count).
        chunk_frames: frames per resumable detection chunk.
        allow_low_sync_confidence: accept low-confidence audio offsets.
        engine: :class:`tensorhand.engine.EngineOptions` (None = defaults).
        plots: write the PNG plots.
        progress: progress bars.
        fps_tolerance: relative frame-rate mismatch accepted between a video and the session.
        max_new_chunks: test hook: stop detection after writing this many new chunks per camera.
        detector: ArUco detector settings (the dictionary comes from the session).
        refine: run the board bundle adjustment after the closed-form rig (False:
            the closed-form rig of the paper, SPEC §4.3–§4.4).
        refine_max_steps: outer LM steps of that bundle adjustment.
        subframe: interpolate each camera's corners in time by its sub-frame offset
            remainder (False: rounded offsets only, as in the paper).
        subframe_min_shift: remainders (frames) below which a camera keeps its frames.
        allow_partial: write the outputs even when an outcome check fails (no camera
            beyond the reference registered, a method mostly NaN); the failures are
            in the report's problems with ``fatal: true``.
        max_nan_fraction: the largest fraction of NaN (joint, dof, frame) values a
            method may have before the outcome check fails.
        overrides_file: the manual-override CSV ``engine.overrides`` was read from: read
            again once the detections are known, so that its cameras, markers and
            frames are checked against them (errors name the file and line).
    """

    jobs: int | None = None
    chunk_frames: int = 64
    allow_low_sync_confidence: bool = False
    engine: Any = None
    plots: bool = True
    progress: bool = True
    fps_tolerance: float = 0.002
    max_new_chunks: int | None = None
    detector: DetectorSettings | None = None
    refine: bool = True
    refine_max_steps: int = 60
    subframe: bool = True
    subframe_min_shift: float = DEFAULT_MIN_SHIFT
    allow_partial: bool = False
    max_nan_fraction: float = MAX_NAN_FRACTION
    overrides_file: str | os.PathLike | None = None

    def validate(self) -> None:
        """InputError naming the option for values no run can use."""
        for name, ok, want in (("jobs", self.jobs is None or self.jobs >= 1, "a positive number of processes"),
                               ("chunk_frames", self.chunk_frames >= 1, "a positive number of frames"),
                               ("refine_max_steps", self.refine_max_steps >= 1, "a positive number of steps"),
                               ("max_nan_fraction", 0 <= self.max_nan_fraction <= 1, "a fraction in [0, 1]"),
                               ("fps_tolerance", self.fps_tolerance >= 0, "a non-negative fraction")):
            if not ok:
                raise InputError(f"process option {name}: expected {want}, got {getattr(self, name)!r}")



def _log(progress: bool, msg: str) -> None:
    if progress:
        print(f"tensorhand process: {msg}", flush=True)


def _check_videos(sess: Session, kind: str, problems: Problems, tol: float) -> dict[str, Path]:
    """camera → video path of the cameras whose ``kind`` video is usable."""
    ok: dict[str, Path] = {}
    for n, c in sess.cameras.items():
        p = c.hand_video if kind == "hand" else c.board_video
        if p is None:
            if kind == "board":
                problems.add("board", n, f"camera {n!r}: no board_video in {sess.source}: no size factor, "
                                         "no extrinsics (orient_mat still works)")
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


def _intrinsics(sess: Session, out: Path, names: list[str], problems: Problems, progress: bool) \
        -> dict[str, Intrinsics]:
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
                    _log(progress, f"calibrating {n} from {c.checkerboard_video}")
                    intr = calibrate_from_video(c.checkerboard_video, sess.checkerboard_inner,
                                                sess.checkerboard_square_mm, camera=n, show_progress=progress)
                    save_intrinsics(cache, intr, sess.checkerboard_square_mm)
                    write_json(stamp, src)
                    _log(progress, f"{n}: RMS {intr.rms:.3f} px, fx {intr.K[0, 0]:.2f} from {intr.n_views} views")
            res[n] = intr
        except InputError as e:
            problems.add("intrinsics", n, f"camera {n!r}: {e}; camera left out")
    return res


def _sync(sess: Session, kind: str, videos: dict[str, Path], problems: Problems, opt: ProcessOptions) \
        -> tuple[dict[str, int], dict]:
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
                                "lag_s": r.lags_s[n], "confidence": r.confidence[n]}
    offsets[ref] = 0
    report["cameras"][ref] = {"offset_frames": 0, "offset_exact_frames": 0.0, "reference": True}
    return {n: offsets[n] for n in usable if n in offsets}, report


def _exact_offsets(det, report: dict) -> np.ndarray:
    """(C,) audio offsets before rounding (the rounded ones where sync was not by audio)."""
    rounded = det.extra["frame_offsets"].astype(np.float64)
    cams = report.get("cameras", {})
    return np.array([float(cams.get(n, {}).get("offset_exact_frames", rounded[j]))
                     for j, n in enumerate(det.camera_names)])


def _subframe(det, report: dict, opt: ProcessOptions) -> dict[str, Any]:
    """Resample ``det``'s corners in place to the reference's frame times; returns a summary."""
    exact = _exact_offsets(det, report)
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


def _detect(kind: str, videos: dict[str, Path], offsets: dict[str, int], ids, dictionary: str, sess: Session,
            out: Path, opt: ProcessOptions, problems: Problems):
    settings = opt.detector or DetectorSettings()
    settings = DetectorSettings(dictionary, settings.corner_refinement, settings.subpix_window,
                                settings.min_marker_perimeter_rate, settings.downscale, settings.relative_window)
    names = [n for n in sess.camera_names if n in videos and n in offsets]
    res = detect_cameras({n: videos[n] for n in names}, ids, out / "work" / kind, settings, opt.chunk_frames,
                         opt.jobs, opt.progress, opt.max_new_chunks, desc=f"detect {kind}")
    for n, (_, msgs) in res.items():
        for m in msgs:
            problems.add(f"detect-{kind}", n, m, videos[n])
    ref = sess.reference_camera if sess.reference_camera in res else None
    det = assemble_detections({n: r[0] for n, r in res.items()}, names, ids, sess.fps, offsets,
                              reference_camera=ref)
    return det


def _jax_compilation_cache(path: Path) -> None:
    """Keep JAX's compiled executables under ``path`` unless the user configured a cache.

    A rerun of ``process`` on the same output folder (resuming, other engine
    options) then loads the board bundle adjustment instead of compiling it
    (measured on the rendered test session: 60 → 16 s of compile time; the
    rest is tracing, which is not cached). Executables depend on the problem's
    shapes, so another session compiles anew.
    """
    import jax

    if jax.config.jax_compilation_cache_dir is None:
        path.mkdir(parents=True, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", str(path))


def refinement_regressions(report: dict[str, Any], rel_tol: float = 1e-3, n_se: float = 2.0,
                           gross: float = 0.25) -> list[tuple[str | None, str]]:
    """What makes a board bundle adjustment worse than its start, from its report.

    A refinement is kept only when the solver reports success and, for every
    camera, neither the reprojection RMS (px) nor the registered-marker
    residuals (mean distance, mm, and angle, deg, of the board's markers
    registered to the reference through the rig) are higher after than before
    (``rel_tol`` relative slack for round-off).

    The registered-marker residuals used are the whole-board ones
    (``registered_board_*``: one board pose per camera view from all its
    marker centres, :func:`tensorhand.intercalib.board_registration_residuals`).
    The paper's Table 2 (``registered_*``: one planar pose per marker) only has
    to stay within ``gross`` (relative) of its value before: it is independent
    of the board's layout, so a board spec that does not match the video shows
    there as a gross rise (measured: the other ``legacy`` pattern, 1.2 → 14.8°
    and 1.2 → 27.6 mm), but its values are dominated by the depth noise and
    view-dependent bias of single 9 mm markers (SD 1.5–3 mm, 1–5°), which the
    closed-form Kabsch fit — the least-squares fit of exactly those positions —
    absorbs into the extrinsics. Measured on rendered sessions: a camera the
    bundle adjustment moves from 2.3 mm / 0.71° to 0.16 mm / 0.035° off the
    true extrinsics has its per-marker mean distance rise from 1.19 to 1.43 mm
    (whole-board residual 0.89 → 0.52 mm); one whose whole-board residual falls
    from 14.6 mm / 0.68° to 0.37 mm / 0.22° has its per-marker angle rise from
    1.69 to 1.72°. Where a camera shares no whole-board pose with the reference,
    its per-marker distance must not rise by more than ``n_se`` standard errors.

    Args:
        report: ``BARefinement.report`` (``refine_board_session(..., table2=True)``).

    Returns:
        ``(camera or None, message)`` for every failed check; empty = keep it.
    """
    bad: list[tuple[str | None, str]] = []
    if not report["solver"]["success"]:
        bad.append((None, f"bundle adjustment did not converge (result {report['solver']['result']!r})"))
    for n, c in report["cameras"].items():
        rb, ra = c["reprojection_before"]["rms_px"], c["reprojection_after"]["rms_px"]
        checks = [("reprojection RMS", "px", rb, ra, rb * rel_tol)]
        b, a = c.get("registered_before"), c.get("registered_after")
        wb, wa = c.get("registered_board_before"), c.get("registered_board_after")
        if b is not None:
            checks += [("registered-marker angle (per-marker poses)", "deg", b.get("mean_deg"), a.get("mean_deg"),
                        (b.get("mean_deg") or 0.0) * gross),
                       ("registered-marker distance (per-marker poses)", "mm", b["mean_mm"], a["mean_mm"],
                        b["mean_mm"] * gross)]
        if wb is not None and wb["n"] > 0:
            checks += [("registered-marker distance (whole-board poses)", "mm", wb["mean_mm"], wa["mean_mm"],
                        wb["mean_mm"] * rel_tol),
                       ("registered-marker angle (whole-board poses)", "deg", wb["mean_deg"], wa["mean_deg"],
                        wb["mean_deg"] * rel_tol)]
        elif b is not None:
            se = b["sd_mm"] / np.sqrt(max(b["n"], 1)) if np.isfinite(b.get("sd_mm", np.nan)) else 0.0
            checks.append(("registered-marker distance (per-marker poses)", "mm", b["mean_mm"], a["mean_mm"],
                           n_se * se))
        for what, unit, before, after, slack in checks:
            if before is None or not np.isfinite(before):
                continue
            if after is None or not np.isfinite(after) or after > before + slack:
                bad.append((n, f"camera {n!r}: the bundle adjustment raises the {what} "
                               f"from {before:.3f} to {after:.3f} {unit}"))
    return bad


def refine_board_rig(det_b, rig_cf: Rig, board, max_steps: int = 60) -> tuple[Rig, dict[str, Any],
                                                                              list[tuple[str | None, str]]]:
    """Board bundle adjustment from the closed-form rig, kept only if it is better for every camera.

    Returns:
        ``(rig, report, problems)``: the refined rig (its ``extra`` holds the
        report under ``bundle_adjustment``) or, when the solver fails, produces
        non-finite values or :func:`refinement_regressions` finds a camera it
        makes worse, ``rig_cf`` unchanged with the reasons in ``problems``
        (camera, message) — never a worse rig silently.
    """
    from ..ba import refine_board_session
    from ..errors import TensorhandError

    found: list[tuple[str | None, str]] = []
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            res = refine_board_session(det_b, rig_cf, board, max_steps=max_steps, source="board detections")
    except (TensorhandError, InputError) as e:
        return rig_cf, {"accepted": False, "error": str(e)}, [(None, f"{e}; the closed-form rig is kept")]
    report = dict(res.report)
    for w in caught:
        if not is_own_warning(w):  # library-internal text (JAX, numpy) is not a message for the user
            continue
        msg = str(w.message)
        found.append((next((n for n in det_b.camera_names if f"'{n}'" in msg), None), msg))
    worse = refinement_regressions(report)
    for n, c in res.rig.cameras.items():
        if c.has_extrinsics and not (np.isfinite(c.R_to_ref).all() and np.isfinite(c.T_to_ref).all()
                                     and np.isfinite(c.marker_size_mm or 1.0)):
            worse.append((n, f"camera {n!r}: the bundle adjustment gave non-finite values"))
    report["accepted"] = not worse
    if not report["accepted"]:
        cams = sorted({c for c, _ in worse if c is not None})
        return rig_cf, report, found + [(c, f"{m}; the closed-form rig is kept") for c, m in worse] + \
            ([(None, f"bundle adjustment rejected (cameras {cams}); rig.json is the closed-form rig")] if cams else [])
    return res.rig, report, found


def _plots(out: Path, result, det, truth=None) -> list[str]:
    from .plots import plot_joint_angles, plot_marker_counts

    recorded = None
    if "frame_offsets" in det.extra and "camera_frames" in det.extra:
        k = np.arange(det.shape[0])[:, None] + det.extra["frame_offsets"][None, :]
        recorded = (k >= 0) & (k < det.extra["camera_frames"][None, :])
    paths = [plot_marker_counts(det.visible, det.camera_names, out / "plots" / "marker_counts.png", recorded)]
    for dof in ("flex_ext", "rad_uln"):
        if (result.angles["dof"] == dof).any():
            paths.append(plot_joint_angles(result.angles, out / "plots" / f"angles_{dof}.png", dof, truth=truth))
    return [str(p) for p in paths]


def _board_hint(sess: Session, cams: list[str], board_videos: dict[str, Path]) -> str:
    """The likely cause when the board stage registered no camera beyond the reference."""
    given = {n: sess.cameras[n].board_video for n in cams if sess.cameras[n].board_video is not None}
    if not given:
        return (f"no board video is given for {', '.join(map(repr, cams))} in {sess.source}; without one "
                "only orient_mat can be measured (--methods orient_mat)")
    b = sess.board
    return (f"the board stage failed for every other camera: check the board's dictionary ({b.dictionary}), its "
            f"squares, square and marker sizes and legacy pattern ({b.legacy}) in {sess.source} against the "
            f"printed board, and that the board videos ({', '.join(str(v) for v in given.values())}) show it; "
            "see the board problems above")


def process_session(session_yaml: str | os.PathLike, out_dir: str | os.PathLike,
                    options: ProcessOptions | None = None) -> dict[str, Any]:
    """Run the whole front end and the engine on ``session.yaml`` (see the module doc).

    Returns:
        The process report (also written to ``DIR/process_report.json``).

    Raises:
        InputError: bad input (session, videos, options), an unwritable or locked ``DIR``, a full disk.
        OutcomeError: an outcome check failed (without ``allow_partial``); ``DIR`` keeps its previous files.
    """
    from ..layout import load_layout

    opt = options or ProcessOptions()
    opt.validate()
    sess = load_session(session_yaml)
    layout = load_layout(sess.layout)
    out = Path(out_dir)
    with output_dir(out, f"tensorhand process {sess.source}", PROCESS_FILES) as oset:
        problems = Problems()
        for note in oset.notes:
            problems.add("output", None, note)
        try:
            with problems.capture("process", sess.camera_names):
                return _process(sess, layout, out, oset, opt, problems)
        except OSError as e:  # the machine's, not the code's: full disk, read-only or forbidden files
            inside = e.filename is not None and Path(os.path.abspath(e.filename)).is_relative_to(out.absolute())
            if e.errno in (errno.ENOSPC, errno.EDQUOT, errno.EROFS) or (inside and e.errno in (errno.EACCES,
                                                                                             errno.EPERM)):
                raise InputError(f"{describe_os_error(e, f'the outputs into {out}')}; "
                                 "the previous outputs there are unchanged") from None
            if e.errno in (errno.EACCES, errno.EPERM):
                raise InputError(f"{e.filename or out}: permission denied") from None
            raise


def _process(sess: Session, layout, out: Path, oset: OutputSet, opt: ProcessOptions, problems: Problems) \
        -> dict[str, Any]:
    from ..engine import EngineOptions, run_engine
    from ..intercalib import calibrate_rig_from_board
    from ..io.outputs import write_outputs

    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    ref = sess.reference_camera
    eopt = opt.engine or EngineOptions(progress=opt.progress)
    stage = oset.path  # every final file is written into the staging folder, committed at the end

    # 1. videos and intrinsics
    hand_videos = _check_videos(sess, "hand", problems, opt.fps_tolerance)
    board_videos = _check_videos(sess, "board", problems, opt.fps_tolerance)
    if ref not in hand_videos:
        raise InputError(f"{sess.source}: the reference camera {ref!r} has no usable hand video "
                         f"({sess.cameras[ref].hand_video}); "
                         + ("; ".join(p.message for p in problems.items if p.camera == ref) or "see the problems"))
    intr = _intrinsics(sess, out, [n for n in sess.camera_names if n in hand_videos or n in board_videos],
                       problems, opt.progress)
    if ref not in intr:
        raise InputError(f"{sess.source}: no intrinsics for the reference camera {ref!r}; "
                         + ("; ".join(p.message for p in problems.items if p.camera == ref) or "see the problems"))
    sizes: dict[str, tuple[int, int]] = {}
    ref_frames = None
    for kind, vids in (("hand", hand_videos), ("board", board_videos)):
        for n in list(vids):
            if n not in intr:
                vids.pop(n)
                continue
            info = probe_video(vids[n], n)
            if kind == "hand" and n == ref:
                ref_frames = info.n_frames
            i = intr[n]
            if i.width and i.height and (i.width, i.height) != (info.width, info.height):
                problems.add("intrinsics", n, f"camera {n!r}: intrinsics are for {i.width}x{i.height} but "
                                              f"{vids[n]} is {info.width}x{info.height}; camera left out", vids[n])
                vids.pop(n)
                continue
            sizes.setdefault(n, (info.width, info.height))
    cams = {n: CameraModel(n, intr[n].K, intr[n].dist, *sizes[n]) for n in sess.camera_names if n in sizes}
    rig0 = Rig(ref, sess.marker_size_mm, cams, {"source": f"tensorhand process {sess.source}"})
    timings["check_and_intrinsics_s"] = time.perf_counter() - t0

    # 2. sync
    t1 = time.perf_counter()
    off_h, rep_h = _sync(sess, "hand", hand_videos, problems, opt)
    off_b, rep_b = (_sync(sess, "board", board_videos, problems, opt) if ref in board_videos
                    else ({}, {"method": sess.sync, "skipped": "reference camera has no usable board video"}))
    refused = [Problem("outcome", f"camera {n!r}: its {kind} video ({vids[n]}) could not be synchronised "
                                  "(see the sync problem above); pass --allow-low-sync-confidence to accept a weak "
                                  "offset, or --allow-partial to go on without this camera", n, str(vids[n]), True)
               for kind, vids, off in (("hand", hand_videos, off_h), ("board", board_videos, off_b))
               if sess.sync == "audio" and (kind == "hand" or off) for n in vids if n not in off]
    if refused and not opt.allow_partial:  # sync below its confidence: before the detection spends time on it
        problems.extend(refused)
        raise OutcomeError(refused, problems.items)
    if ref_frames is not None and ref in off_h:  # the session length, before the detection spends time on it
        check_zero_window(eopt.zero, ref_frames - off_h[ref], f"the reference camera's hand video "
                                                              f"{hand_videos[ref]}", approx=True)
    write_json(stage("sync.json"), {"hand": rep_h, "board": rep_b, "offsets": {"hand": off_h, "board": off_b}})
    timings["sync_s"] = time.perf_counter() - t1
    _log(opt.progress, f"offsets hand {off_h}, board {off_b}")

    # 3. detection
    t2 = time.perf_counter()
    det_b = None
    subframe: dict[str, Any] = {}
    if off_b:
        det_b = _detect("board", board_videos, off_b, sess.board.marker_ids, sess.board.dictionary, sess, out, opt,
                        problems)
        subframe["board"] = _subframe(det_b, rep_b, opt)
        save_detections(stage("board_detections.npz"), det_b)
    det_h = _detect("hand", hand_videos, off_h, layout.marker_ids, sess.dictionary, sess, out, opt, problems)
    fatal = check_detections(
        det_h, layout.marker_ids, "the hand videos",
        hint=f"check `dictionary` in {sess.source} (now {sess.dictionary}: the hand markers must be printed from "
             f"it) and that the markers' IDs are the layout's ({sess.layout}, IDs {min(layout.marker_ids)}–"
             f"{max(layout.marker_ids)})")
    problems.extend(fatal)
    if fatal and not opt.allow_partial:  # nothing to measure: fail before the board stage and the engine
        raise OutcomeError(fatal, problems.items)
    check_zero_window(eopt.zero, det_h.shape[0], "the hand videos")
    if opt.overrides_file is not None:
        from ..selection import load_overrides

        eopt = dataclasses.replace(eopt, overrides=load_overrides(
            opt.overrides_file, det_h.camera_names, det_h.marker_ids.tolist(), det_h.shape[0]))
    subframe["hand"] = _subframe(det_h, rep_h, opt)
    save_detections(stage("detections.npz"), det_h)
    timings["detection_s"] = time.perf_counter() - t2

    # 4. board stage
    t3 = time.perf_counter()
    board_report: dict[str, Any] = {}
    rig = rig0
    if det_b is not None:
        bfiles = {n: str(sess.cameras[n].board_video) for n in det_b.camera_names}
        try:
            with problems.capture("board", det_b.camera_names, bfiles, file_label="board video"):
                rig, board_report = calibrate_rig_from_board(det_b, rig0, sess.board)
        except InputError as e:  # e.g. no camera saw the board at all: the outcome check below decides
            problems.add("board", None, f"{e}; no camera registered")
            det_b, rig, board_report = None, rig0, {"error": str(e), "rig_used": None}
    if det_b is not None:
        save_rig(stage("rig_closed_form.json"), rig)
        write_json(stage("board.json"), dataclasses.asdict(sess.board))
        timings["board_closed_form_s"] = time.perf_counter() - t3
        board_report["rig_used"] = "closed_form"
        if opt.refine:
            _log(opt.progress, "board bundle adjustment")
            _jax_compilation_cache(out / "work" / "jax_cache")
            with problems.capture("board-refine", det_b.camera_names, bfiles):
                rig, board_report["bundle_adjustment"], found = refine_board_rig(det_b, rig, sess.board,
                                                                                max_steps=opt.refine_max_steps)
            for cam, msg in found:
                problems.add("board-refine", cam, msg, bfiles.get(cam) if cam else None)
            if board_report["bundle_adjustment"].get("accepted"):
                board_report["rig_used"] = "bundle_adjustment"
                rig.extra.pop("bundle_adjustment", None)     # the report lives in board_report.json
            timings["board_refine_s"] = time.perf_counter() - t3 - timings["board_closed_form_s"]
    elif not board_report:
        problems.add("board", None, "no usable board videos: no marker-size factors and no extrinsics; only "
                                    "orient_mat angles are meaningful")
    hand_cams = list(det_h.camera_names)
    outcome = check_cameras_left(hand_cams, [n for n in sess.camera_names if sess.cameras[n].hand_video is not None],
                                 ref, problems.items)
    outcome += check_registration(rig, hand_cams, hint=_board_hint(sess, [n for n in hand_cams if n != ref],
                                                                  board_videos))
    save_rig(stage("rig.json"), rig)
    write_json(stage("board_report.json"), board_report)
    timings["board_stage_s"] = time.perf_counter() - t3

    # 5. engine
    t4 = time.perf_counter()
    with problems.capture("engine", hand_cams):
        result = run_engine(det_h, Rig(rig.reference_camera, rig.marker_size_mm,
                                       {n: rig.cameras[n] for n in hand_cams}, rig.extra), layout, eopt,
                            source=str(out / "detections.npz"))
    if not fatal:  # (with nothing detected, every method is NaN: said once already)
        outcome += check_angles(result.angles, opt.max_nan_fraction,
                                result.selection_report.get("undecided_fraction"))
    problems.extend(outcome)
    outcome += fatal
    if outcome and not opt.allow_partial:
        raise OutcomeError(outcome, problems.items)
    write_outputs(stage("angles.parquet").parent, result)
    timings["engine_s"] = time.perf_counter() - t4

    # 6. plots and report
    if opt.plots:
        t5 = time.perf_counter()
        _plots(stage("plots").parent, result, det_h)
        timings["plots_s"] = time.perf_counter() - t5
    timings["total_s"] = time.perf_counter() - t0
    vis = det_h.visible
    files = sorted(str(out / p.relative_to(oset.staging)) for p in oset.staging.rglob("*") if p.is_file()) + \
        [str(out / "process_report.json")]
    report = {
        "session": str(sess.source), "out": str(out), "cameras": det_h.camera_names,
        "reference_camera": ref, "n_frames": int(det_h.shape[0]),
        "offsets": {"hand": off_h, "board": off_b}, "subframe": subframe,
        "rig_used": board_report.get("rig_used"),
        "detected_entries_per_camera": {n: int(vis[:, j].sum()) for j, n in enumerate(det_h.camera_names)},
        "problems": problems.as_dicts(), "suppressed_library_warnings": problems.suppressed,
        "partial": bool(outcome), "timings": timings, "files": files,
    }
    write_json(stage("process_report.json"), report)
    oset.commit()
    return report
