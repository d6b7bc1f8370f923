"""``tensorhand angles DETECTIONS.npz --rig RIG.json --out DIR``."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ..engine import METHODS, EngineOptions, run_engine, screen_detections
from ..errors import InputError
from ..filtering import filter_angles_table
from ..io import load_detections, load_rig
from ..io.outputs import write_outputs
from ..layout import load_layout
from ..io.overrides import load_overrides
from ._args import device_type, int_range


#: The paper-faithful configuration (``--paper``): its methods, variants and zero. ``process --paper`` adds the
#: paper's detector corners (OpenCV sub-pixel refinement), the closed-form rig and whole-frame offsets.
PAPER_METHODS = ("pos", "orient_x", "orient_mat")
PAPER_VARIANTS = {"pos": "paper", "orient_x": "paper", "orient_mat": "mean"}
PAPER_ZERO = "first"


def _arg_error(msg: str) -> argparse.ArgumentTypeError:
    return argparse.ArgumentTypeError(msg)


def parse_zero(text: str | tuple[int, int]) -> str | tuple[int, int]:
    """``rest`` | ``first`` | ``absolute`` | ``F0:F1`` (a frame window, inclusive, 0 ≤ F0 ≤ F1).

    Raises ``argparse.ArgumentTypeError`` (as the parser's ``type=``); whether
    the window lies within the session is checked once its length is known
    (:func:`tensorhand.problems.check_zero_window`).
    """
    if isinstance(text, tuple):
        return text
    if text in ("rest", "first", "absolute"):
        return text
    try:
        a, b = (int(x) for x in text.split(":"))
    except ValueError:
        raise _arg_error(f"expected 'rest', 'first', 'absolute' or F0:F1 (a frame window), got {text!r}") from None
    if not 0 <= a <= b:
        raise _arg_error(f"the window F0:F1 needs 0 ≤ F0 ≤ F1 (first and last frame, inclusive), got {text!r}")
    return (a, b)


def parse_methods(text: str | tuple[str, ...]) -> tuple[str, ...]:
    """Comma-separated subset of the engine's methods (at least one, no unknown name)."""
    if isinstance(text, tuple):
        return text
    ms = tuple(dict.fromkeys(m.strip() for m in text.split(",") if m.strip()))
    if not ms:
        raise _arg_error(f"expected at least one of {','.join(METHODS)}, got {text!r}")
    bad = [m for m in ms if m not in METHODS]
    if bad:
        raise _arg_error(f"unknown method {bad[0]!r}; methods are {','.join(METHODS)}")
    return ms


def _variants_allowed() -> dict[str, tuple[str, ...]]:
    from .. import angles as A
    from ..engine import FUSED_VARIANTS

    return {"pos": A.VECTOR_VARIANTS, "orient_x": A.VECTOR_VARIANTS, "orient_mat": A.ORIENT_MAT_VARIANTS,
            "fused": FUSED_VARIANTS}


def parse_variant(text: str | tuple[str, str]) -> tuple[str, str]:
    """``METHOD=VARIANT`` with a known method and one of its variants."""
    if isinstance(text, tuple):
        return text
    if "=" not in text:
        raise _arg_error(f"expected METHOD=VARIANT (e.g. pos=projected), got {text!r}")
    k, v = (x.strip() for x in text.split("=", 1))
    allowed = _variants_allowed()
    if k not in allowed:
        raise _arg_error(f"unknown method {k!r} in {text!r}; methods are {','.join(METHODS)}")
    if v not in allowed[k]:
        raise _arg_error(f"unknown variant {v!r} of {k}; its variants are {','.join(allowed[k])}")
    return (k, v)


def parse_variants(items: list) -> dict[str, str]:
    return dict(parse_variant(it) for it in items)


def add_engine_options(p: argparse.ArgumentParser, layout: bool = True, chunks: bool = True) -> None:
    """The engine's options, shared by ``angles`` and ``process`` (which has its own layout and chunks)."""
    if layout:
        p.add_argument("--layout", default="right_hand", help="bundled layout name or YAML path (default right_hand)")
    p.add_argument("--methods", default=None, type=parse_methods,
                   help=f"comma-separated subset of {','.join(METHODS)} (default: all; with --paper: "
                        f"{','.join(PAPER_METHODS)})")
    p.add_argument("--variant", action="append", default=[], metavar="METHOD=VARIANT", type=parse_variant,
                   help="pos/orient_x: paper|projected; orient_mat: weighted (default)|mean (the paper)|rotavg|"
                        "median (repeatable)")
    p.add_argument("--zero", default=None, type=parse_zero,
                   help="resting pose: rest (default: median over the first well-measured frames of each series), "
                        "first (the paper: the first measured frame; default with --paper), absolute, or F0:F1")
    p.add_argument("--paper", action="store_true",
                   help="the paper-faithful configuration (Yuan et al. 2022), for method comparisons: its three "
                        "methods and variants, first-frame zero" + (
                            "; with process also OpenCV sub-pixel corners, the closed-form rig (no bundle "
                            "adjustment) and whole-frame sync offsets" if not layout else ""))
    p.add_argument("--segment-frame", choices=("proximal", "midpoint"), default=None,
                   help="fused segment frame: the proximal marker's (SPEC §2; the default with --paper) or the "
                        "midpoint of both markers' frames (their mounting errors average); default: the engine's")
    p.add_argument("--overrides", type=Path, help="manual-override CSV: camera,marker,first_frame,last_frame,u")
    p.add_argument("--delta", type=int_range(1), default=15,
                   help="Algorithm 2 half window in frames (default 15)")
    p.add_argument("--device", default="cpu", type=device_type, help="torch device: cpu (default), cuda, cuda:1, …")
    if chunks:
        p.add_argument("--chunk-frames", type=int_range(1), default=2048,
                       help="frames per chunk (memory bound)")
    p.add_argument("--compile", action="store_true",
                   help="fuse the pose, Algorithm 1 and angle kernels with torch.compile (long sessions; one-off "
                        "compile of ~30-60 s, cached)")
    p.add_argument("--threads", type=int_range(0), default=0,
                   help="torch CPU threads (default: torch's, = cores); 1 is faster on a busy shared machine")
    p.add_argument("--recalibrate-from-hand", action="store_true",
                   help="re-estimate from the hand markers (the other cameras fixed) the extrinsics of every camera "
                        "whose rig disagrees with the others beyond its noise, and rerun the engine with them "
                        "(default: such cameras are only reported)")
    p.add_argument("--allow-partial", action="store_true",
                   help="write the outputs even when the result is mostly unusable (no marker detected, no camera "
                        "beyond the reference registered, a method more than half NaN); default: exit with 2 and "
                        "keep the previous outputs")


def engine_options(args: argparse.Namespace, progress: bool = True, chunks: bool = True, det=None) -> EngineOptions:
    """EngineOptions from the options :func:`add_engine_options` added (same ``chunks``).

    With the session's detections ``det``, the override file's cameras, markers and frames are checked
    against them (errors name the file and line).
    """
    if getattr(args, "threads", 0):
        import torch
        if args.threads < 0:
            raise InputError(f"--threads: expected a positive number, got {args.threads}")
        torch.set_num_threads(args.threads)
    paper = bool(getattr(args, "paper", False))
    if args.methods is None:
        methods = PAPER_METHODS if paper else tuple(METHODS)
    else:
        methods = parse_methods(args.methods)
    variants = {**(PAPER_VARIANTS if paper else {}), **parse_variants(args.variant)}
    try:
        zero = parse_zero(args.zero if args.zero is not None else (PAPER_ZERO if paper else "rest"))
    except argparse.ArgumentTypeError as e:
        raise InputError(f"--zero: {e}") from None
    extra = {"chunk_frames": args.chunk_frames} if chunks else {}
    sf = getattr(args, "segment_frame", None) or ("proximal" if paper else None)
    extra.update({"segment_frame": sf} if sf else {})
    return EngineOptions(
        methods=methods, variants=variants, zero=zero, fused_selection=not paper,
        overrides=_overrides(args.overrides, det) if args.overrides else (), delta=args.delta,
        device=args.device, progress=progress, compile=args.compile, **extra,
    )


def _overrides(path: Path, det=None):
    if det is None:
        return load_overrides(path)
    return load_overrides(path, det.camera_names, det.marker_ids.tolist(), det.shape[0])


def run(args: argparse.Namespace) -> int:
    from ..io.outputs import ANGLES_FILES, output_dir
    from ..problems import OutcomeError, Problem, Problems, check_angles, check_detections, check_registration, \
        check_zero_window
    from . import print_problems

    det = load_detections(args.detections)
    eopt = engine_options(args, det=det)
    spec = _filter_spec(args, det.fps)
    rig = load_rig(args.rig)
    layout = load_layout(args.layout)
    src = str(args.detections)
    problems = Problems()
    # nothing the engine could measure: fail before it runs (and before --out is touched); the screening is
    # repeated by the engine, which reports its counts
    det_s, screened, _ = screen_detections(det, rig, src) if det.shape[0] else (det, None, [])
    fatal = check_detections(det_s, layout.marker_ids, src, screened=screened)
    helps = bool(np.isin(det.marker_ids, layout.marker_ids).any())  # else the engine refuses the file anyway
    if fatal and not (args.allow_partial and helps):
        raise OutcomeError(fatal, allow_partial_helps=helps)
    problems.extend(fatal)
    check_zero_window(eopt.zero, det.shape[0], src)
    t0 = time.perf_counter()
    with output_dir(args.out, f"tensorhand angles {src}", ANGLES_FILES) as oset:
        for note in oset.notes:
            problems.add("output", None, note)
        with problems.capture("engine", det.camera_names):
            res = run_engine(det, rig, layout, eopt, source=src)
        problems.extend([Problem("engine", m, c) for c, m in res.problems])  # returned as data, not warned
        if not fatal and len(det.camera_names) > 2:  # the rig against the hand session (tensorhand.rigcheck)
            from ..pipeline.camera_checks import hand_rig_check

            check, recal = hand_rig_check(det, rig, layout.marker_ids, problems, args.recalibrate_from_hand)
            if recal is not None:
                with problems.capture("engine", det.camera_names):
                    res = run_engine(det, recal, layout, eopt, source=src)
                known = {p.message for p in problems.items if p.stage == "engine"}
                problems.extend([Problem("engine", m, c) for c, m in res.problems if m not in known])
                from ..io.rig import rig_to_dict

                check["rig"] = rig_to_dict(recal)  # the recalibrated rig, in selection.json (rig.json format)
            res.selection_report["rig_check"] = check
        if spec is not None or getattr(args, "fill_gaps", 0):  # raw angle_deg kept, angle_filtered_deg added
            res.angles, res.selection_report["filter"] = filter_angles_table(res.angles, det.fps, spec,
                                                                             args.fill_gaps)
        rep = res.selection_report
        outcome = check_registration(rig, det.camera_names,
                                     hint=f"{args.rig} has extrinsics for no other camera (tensorhand "
                                          f"intercalibrate adds them; --methods orient_mat needs none)")
        outcome += check_angles(res.angles, undecided_fraction=rep.get("undecided_fraction")) if not fatal else []
        problems.extend(outcome)
        if outcome and not args.allow_partial:
            raise OutcomeError(outcome, problems.items)
        write_outputs(oset.staging, res, csv=not args.no_csv)
        paths = oset.commit()
    d = rep["decided"]
    print(f"{det.shape[0]} frames, {len(det.camera_names)} cameras, {rep['n_visible']} visible entries: "
          f"{d['across_cameras']} by Algorithm 1, {d['along_time']} by Algorithm 2, {d['override']} overridden, "
          f"{d['undecided']} undecided ({100 * rep['undecided_fraction']:.2f} %) in {time.perf_counter() - t0:.1f} s")
    print_problems("angles", problems.items)
    for p in paths:
        print(f"wrote {p}")
    return 0


def _filter_spec(args: argparse.Namespace, fps: float):
    """``--filter`` parsed and checked against the session's frame rate before anything runs (None: no filter)."""
    from ..filtering import butterworth_sos, parse_filter

    if getattr(args, "filter", None) is None:
        return None
    spec = parse_filter(args.filter)
    butterworth_sos(spec, fps)  # InputError: cut-off at or above the Nyquist frequency
    return spec


def register(sub) -> None:
    from .export import add_filter_options

    p = sub.add_parser("angles", help="joint angles from detections.npz + rig.json",
                       description="Poses, solution selection and joint angles (SPEC §4.2, §4.5, §4.6).")
    p.add_argument("detections", type=Path, help="detections.npz")
    p.add_argument("--rig", type=Path, required=True, help="rig.json")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--no-csv", action="store_true", help="write angles.parquet only")
    add_engine_options(p)
    add_filter_options(p, "the angles (adds angle_filtered_deg to angles.*; angle_deg stays raw)")
    p.set_defaults(func=run)
