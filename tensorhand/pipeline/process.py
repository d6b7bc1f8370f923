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
5. engine → ``DIR/angles.parquet``, ``DIR/angles.csv``, ``DIR/selection.json``
   (optionally filtered after estimation, ``filter``: ``angle_filtered_deg`` beside
   the raw ``angle_deg``; ``export``: C3D / .mot / .trc into ``DIR/export/``);
6. plots → ``DIR/plots/*.png``; ``DIR/process_report.json`` (problems,
   offsets, timings, the per-camera table); ``DIR/report.html`` (``report``: the
   self-contained session report, :mod:`tensorhand.report`).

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

Why one module: it is the one place that reads top to bottom in the order the stages above run (each stage's
work lives in :mod:`~tensorhand.pipeline.frontend`, :mod:`~tensorhand.pipeline.calibration`,
:mod:`~tensorhand.pipeline.board_refine`, the engine and the writers); splitting the sequence itself would
make a reader follow one run across files.
"""

from __future__ import annotations

import dataclasses
import errno
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..board_pattern import detect_board_pattern
from ..errors import InputError
from ..io import CameraModel, Rig, save_detections, save_rig
from ..io.outputs import PROCESS_FILES, OutputSet, describe_os_error, output_dir, write_json
from ..problems import (
    OutcomeError, Problem, Problems, check_angles, check_cameras_left, check_detections, check_registration,
    check_zero_window,
)
from ..video.board_check import check_board_video
from ..video.intrinsics import intrinsics_coverage_warnings
from ..video.media import probe_video
from ..video.session import Session, load_session
from .board_refine import hand_marker_sizes, jax_compilation_cache, refine_board_rig
from .camera_checks import board_residuals, camera_summary_table, hand_rig_check, intrinsics_table, sync_summary
from .frontend import check_videos, detect_videos, log, resample_subframe, session_intrinsics, sync_videos
from .options import ProcessOptions

__all__ = ["ProcessOptions", "process_session"]


def _plots(out: Path, result, det, truth=None) -> list[str]:
    """The marker-count plot and one joint-angle plot per measured DOF under ``out/plots``."""
    from ..video.plots import plot_joint_angles, plot_marker_counts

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
    from .calibration import calibrate_rig_from_board
    from ..io.outputs import write_outputs

    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    ref = sess.reference_camera
    eopt = opt.engine or EngineOptions(progress=opt.progress)
    stage = oset.path  # every final file is written into the staging folder, committed at the end
    spec = _check_filter_and_export(opt, eopt, sess.fps)

    # 1. videos and intrinsics
    hand_videos = check_videos(sess, "hand", problems, opt.fps_tolerance)
    board_videos = check_videos(sess, "board", problems, opt.fps_tolerance)
    if ref not in hand_videos:
        raise InputError(f"{sess.source}: the reference camera {ref!r} has no usable hand video "
                         f"({sess.cameras[ref].hand_video}); "
                         + ("; ".join(p.message for p in problems.items if p.camera == ref) or "see the problems"))
    if opt.hwaccel:  # before any work: a decoder device that cannot be opened is the run's error, not a camera's
        from ..video.media import check_hwaccel

        check_hwaccel(hand_videos[ref], ref, opt.hwaccel)
    intr = session_intrinsics(sess, out, [n for n in sess.camera_names if n in hand_videos or n in board_videos],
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
    off_h, rep_h = sync_videos(sess, "hand", hand_videos, problems, opt)
    off_b, rep_b = (sync_videos(sess, "board", board_videos, problems, opt) if ref in board_videos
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
    log(opt.progress, f"offsets hand {off_h}, board {off_b}")

    # 3. detection
    t2 = time.perf_counter()
    det_b = None
    subframe: dict[str, Any] = {}
    throughput: dict[str, Any] = {}
    if off_b:
        first = ref if ref in off_b else next(iter(off_b))  # the board spec against a few raw frames of one
        try:                                                   # camera (IDs, dictionary)
            check_board_video(board_videos[first], sess.board, first, source=str(sess.source))
        except InputError as e:
            if not opt.allow_partial:
                raise InputError(f"{e}; --allow-partial goes on without the board stage") from None
            problems.add("board", first, str(e), str(board_videos[first]))
        det_b = detect_videos("board", board_videos, off_b, sess.board.marker_ids, sess.board.dictionary, sess,
                              out, opt, problems, throughput)
        subframe["board"] = resample_subframe(det_b, rep_b, opt)
        save_detections(stage("board_detections.npz"), det_b)
    det_h = detect_videos("hand", hand_videos, off_h, layout.marker_ids, sess.dictionary, sess, out, opt, problems,
                          throughput)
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
        from ..io.overrides import load_overrides

        eopt = dataclasses.replace(eopt, overrides=load_overrides(
            opt.overrides_file, det_h.camera_names, det_h.marker_ids.tolist(), det_h.shape[0]))
    for j, n in enumerate(det_h.camera_names):  # hand markers where the checkerboard never reached
        problems.extend(intrinsics_coverage_warnings(intr[n], det_h.corners[:, j].reshape(-1, 2), n))
    subframe["hand"] = resample_subframe(det_h, rep_h, opt)
    save_detections(stage("detections.npz"), det_h)
    timings["detection_s"] = time.perf_counter() - t2

    # 4. board stage
    t3 = time.perf_counter()
    board_report: dict[str, Any] = {}
    rig = rig0
    board = sess.board
    if det_b is not None:
        bfiles = {n: str(sess.cameras[n].board_video) for n in det_b.camera_names}
        try:
            pattern = detect_board_pattern(det_b.corners, sess.board, [rig0.cameras[n].K for n in det_b.camera_names],
                                           [rig0.cameras[n].dist for n in det_b.camera_names], det_b.camera_names,
                                           str(sess.source))
        except InputError as e:  # the board spec fits no camera's board views
            if not opt.allow_partial:
                raise InputError(f"{e}; --allow-partial goes on without the board stage") from None
            pattern = None
            problems.add("board", None, f"{e}; no camera registered")
            det_b, board_report = None, {"error": str(e), "rig_used": None}
    if det_b is not None and pattern is not None:
        board = dataclasses.replace(sess.board, legacy=pattern.legacy)  # the layout the board videos show
        log(opt.progress, pattern.message(str(sess.source)))
        if pattern.changed or not pattern.decided or pattern.misfit_cameras:
            problems.add("board", None, pattern.message(str(sess.source)))
        try:
            rig, board_report = calibrate_rig_from_board(det_b, rig0, board, videos=bfiles)
            for bp in board_report["problems"]:  # the cameras it could not use fully, as data
                problems.add("board", bp["camera"], bp["message"], bfiles.get(bp["camera"]))
            board_report["pattern"] = pattern.to_dict()
        except InputError as e:  # e.g. no camera saw the board at all: the outcome check below decides
            problems.add("board", None, f"{e}; no camera registered")
            det_b, rig, board_report = None, rig0, {"error": str(e), "rig_used": None}
    if det_b is not None:
        save_rig(stage("rig_closed_form.json"), rig)
        write_json(stage("board.json"), dataclasses.asdict(board))
        timings["board_closed_form_s"] = time.perf_counter() - t3
        board_report["rig_used"] = "closed_form"
        if opt.refine:
            log(opt.progress, "board bundle adjustment")
            jax_compilation_cache(out / "work" / "jax_cache")
            with problems.capture("board-refine", det_b.camera_names, bfiles):
                rig, board_report["bundle_adjustment"], found = refine_board_rig(det_b, rig, board,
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
    if opt.refine and det_b is not None and len(hand_cams) > 1:  # marker sizes as the hand session shows them
        rig, board_report["hand_marker_sizes"] = hand_marker_sizes(det_h, rig)
    outcome = check_cameras_left(hand_cams, [n for n in sess.camera_names if sess.cameras[n].hand_video is not None],
                                 ref, problems.items)
    outcome += check_registration(rig, hand_cams, hint=_board_hint(sess, [n for n in hand_cams if n != ref],
                                                                  board_videos))
    save_rig(stage("rig.json"), rig)
    write_json(stage("board_report.json"), board_report)
    timings["board_stage_s"] = time.perf_counter() - t3

    # 5. engine
    t4 = time.perf_counter()
    engine_rig = Rig(rig.reference_camera, rig.marker_size_mm, {n: rig.cameras[n] for n in hand_cams}, rig.extra)
    with problems.capture("engine", hand_cams):
        result = run_engine(det_h, engine_rig, layout, eopt, source=str(out / "detections.npz"))
    problems.extend([Problem("engine", m, c) for c, m in result.problems])  # returned as data, not warned
    rig_check: dict[str, Any] = {}
    if not fatal and len(hand_cams) > 2:  # 5b. the rig against the hand session (rigcheck, issue 15 item 4)
        rig_check, recal = hand_rig_check(det_h, engine_rig, layout.marker_ids, problems, opt.recalibrate_from_hand)
        if recal is not None:
            log(opt.progress, f"engine again with {rig_check['recalibrated']} re-estimated from the hand session")
            rig = Rig(rig.reference_camera, rig.marker_size_mm, {**rig.cameras, **recal.cameras},
                      {**rig.extra, **recal.extra})
            save_rig(stage("rig.json"), rig)
            with problems.capture("engine", hand_cams):
                result = run_engine(det_h, recal, layout, eopt, source=str(out / "detections.npz"))
            known = {p.message for p in problems.items if p.stage == "engine"}
            problems.extend([Problem("engine", m, c) for c, m in result.problems if m not in known])
    if not fatal:  # (with nothing detected, every method is NaN: said once already)
        outcome += check_angles(result.angles, opt.max_nan_fraction,
                                result.selection_report.get("undecided_fraction"))
    problems.extend(outcome)
    outcome += fatal
    if outcome and not opt.allow_partial:
        raise OutcomeError(outcome, problems.items)
    if spec is not None or opt.fill_gaps:  # after estimation; the raw angle_deg stays
        from ..filtering import filter_angles_table
        result.angles, result.selection_report["filter"] = filter_angles_table(result.angles, det_h.fps, spec,
                                                                               opt.fill_gaps)
    write_outputs(stage("angles.parquet").parent, result)
    if opt.export:
        from ..export import export_data_from_engine
        from ..export.result import write_export_files
        exp_dir = stage("export")
        exp_dir.mkdir(parents=True, exist_ok=True)
        write_export_files(export_data_from_engine(result, ref, opt.export_method, spec, opt.fill_gaps), exp_dir,
                           opt.export)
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
        "partial": bool(outcome), "timings": timings, "files": files, "rig_check": rig_check,
        "throughput": throughput,  # detection: frames/s of decoding vs decode + detect (video.jobs)
    }
    report["camera_table"] = camera_summary_table(
        det_h.camera_names, ref, intrinsics=intrinsics_table(intr),
        board=board_residuals(board_report), sync=sync_summary(rep_h, off_h), rig_check=rig_check,
        problems=report["problems"])
    if opt.report:
        report["files"] = sorted(report["files"] + [str(out / "report.html")])
    write_json(stage("process_report.json"), report)
    if opt.report:
        from ..report import build_report
        try:
            build_report(oset.staging, stage("report.html"), label=str(out), intrinsics_dir=out / "intrinsics")
        except Exception as e:  # a view of the files above: its failure costs the page, not the results
            problems.add("report", None, f"report.html not written ({type(e).__name__}: {e}); the other "
                         f"outputs are complete: rebuild it with `tensorhand report {out}`")
            report["problems"] = problems.as_dicts()
            report["files"].remove(str(out / "report.html"))
            write_json(stage("process_report.json"), report)
    oset.commit()
    return report


def _check_filter_and_export(opt: ProcessOptions, eopt, fps: float):
    """The filter spec (None: no filter) and the export options, checked before anything runs."""
    from ..filtering import butterworth_sos, parse_filter

    spec = None
    if opt.filter is not None:
        spec = parse_filter(opt.filter)
        butterworth_sos(spec, fps)  # a cut-off at or above Nyquist: InputError naming --filter
    if opt.export:
        from ..export.result import parse_formats
        parse_formats(list(opt.export), "--export")
        if opt.export_method not in tuple(eopt.methods):
            raise InputError(f"--export-method {opt.export_method!r}: not among the methods computed "
                             f"({', '.join(eopt.methods)}); add it to --methods or export another")
    return spec
