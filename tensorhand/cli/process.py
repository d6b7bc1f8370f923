"""``tensorhand process session.yaml --out DIR``: videos → sync → detection → board stage → engine → plots."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ._args import float_range, int_range
from .angles import add_engine_options
from .export import add_filter_options


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "process", help="run the whole pipeline on a session.yaml (videos → joint angles, rig, plots)",
        description="Synchronise (audio), detect markers in every frame of every video (parallel, resumable), "
                    "estimate marker sizes and extrinsics from the board videos, compute joint angles, and plot. "
                    "Rerunning after an interruption continues the detection where it stopped.")
    p.add_argument("session", type=Path, help="session.yaml")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--jobs", type=int_range(1), default=None, help="detection processes (default: CPU count)")
    p.add_argument("--chunk-frames", type=int_range(1), default=64,
                   help="frames per resumable detection chunk (default 64)")
    p.add_argument("--allow-low-sync-confidence", action="store_true",
                   help="accept audio offsets whose correlation peak is weak")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--detect-downscale", type=float_range(1.0, 64.0), default=1.0,
                   help="detect on frames shrunk by this factor, refine corners at full resolution "
                        "(2 is several times faster on 5K video; default 1 = off)")
    p.add_argument("--hwaccel", default=None, metavar="DEVICE",
                   help="decode the videos on a hardware decoder PyAV offers (cuda = NVDEC on an NVIDIA GPU); the "
                        "frames, hence the detections, are the same as on the CPU (default: decode on the CPU)")
    p.add_argument("--keyframe-interval", type=int_range(1), default=None,
                   help="search the whole frame every N frames and, in between, only regions around the markers "
                        "seen lately (default 32; 1 = the whole frame on every frame, the default with --paper)")
    p.add_argument("--no-edge-tracking", dest="edge_tracking", action="store_false",
                   help="between keyframes, search for every marker with OpenCV (the whole-frame search's corners "
                        "bit for bit) instead of following the markers seen in the previous frame with the edge fit "
                        "(default: follow them; as accurate or more, up to twice as fast where markers stay in "
                        "view, ~15 %% slower on hand video where they come and go; experiments/results/"
                        "accuracy_video.md, bench_throughput.md)")
    p.add_argument("--subpix-window", type=float_range(0.0, 1.0, low_open=True), default=0.3,
                   help="sub-pixel window as a fraction of a marker cell (OpenCV's default 0.3)")
    p.add_argument("--corner-refinement", choices=("edges", "subpix", "contour", "apriltag", "none"),
                   default=None, help="marker corners: 'edges' (default: fitted edge lines, unbiased on small "
                   "blurred markers), 'subpix' (OpenCV's sub-pixel corners, the paper's; default with --paper), "
                   "or OpenCV's others")
    p.add_argument("--no-refine", dest="refine", action="store_false",
                   help="keep the closed-form rig from the board (paper, SPEC §4.3-§4.4) instead of refining it "
                        "by the board bundle adjustment (default: refine; a refinement that is worse for any "
                        "camera is rejected and reported)")
    p.add_argument("--no-subframe", dest="subframe", action="store_false",
                   help="align the cameras by the rounded audio offsets only (default: interpolate each camera's "
                        "corners in time to the reference camera's frame times)")
    add_engine_options(p, layout=False, chunks=False)
    add_filter_options(p, "the angles (adds angle_filtered_deg to angles.*, also in the exports; angle_deg stays "
                          "raw)")
    p.add_argument("--export", default=None, metavar="FORMATS",
                   help="also write c3d, mot, trc (comma-separated) or all into DIR/export/ (tensorhand export)")
    p.add_argument("--export-method", default="fused", metavar="METHOD",
                   help="the method whose angles the exports carry (default fused)")
    p.add_argument("--no-report", dest="report", action="store_false",
                   help="skip DIR/report.html (the self-contained session report; tensorhand report rebuilds it)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--stop-after-chunks", type=int_range(1), default=None, help=argparse.SUPPRESS)  # test hook
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..pipeline.process import process_session
    from . import print_problems

    opt = options_from_args(args)
    rep = process_session(args.session, args.out, opt)
    print(f"tensorhand process: {rep['n_frames']} frames, cameras {rep['cameras']}, "
          f"offsets {json.dumps(rep['offsets'])}")
    print_problems("process", rep["problems"])
    if rep.get("camera_table"):
        print(rep["camera_table"])
    if rep.get("partial"):
        print("tensorhand process: wrote a partial result (--allow-partial): see the errors above")
    print(f"tensorhand process: rig from the board: {rep.get('rig_used') or 'none'}")
    entries = sorted({Path(f).relative_to(args.out).parts[0] + ("/" if len(Path(f).relative_to(args.out).parts) > 1
                                                                    else "") for f in rep.get("files", [])})
    print(f"tensorhand process: wrote {args.out} ({', '.join(entries)})")
    return 0


def options_from_args(args: argparse.Namespace):
    """The :class:`~tensorhand.pipeline.options.ProcessOptions` of parsed ``tensorhand process`` arguments
    (also used by ``tensorhand batch`` for a study's options)."""
    from ..video.detect import DetectorSettings
    from ..export.result import parse_formats
    from ..pipeline.process import ProcessOptions
    from .angles import engine_options

    eopt = engine_options(args, progress=not args.quiet, chunks=False)
    if args.paper:  # the paper's corners, closed-form rig and whole-frame offsets (the engine part: engine_options)
        args.refine, args.subframe = False, False
    corners = args.corner_refinement or ("subpix" if args.paper else "edges")
    keyframes = args.keyframe_interval or (1 if args.paper else DetectorSettings().keyframe_interval)
    opt = ProcessOptions(jobs=args.jobs, chunk_frames=args.chunk_frames,
                         allow_low_sync_confidence=args.allow_low_sync_confidence, engine=eopt,
                         plots=not args.no_plots, progress=not args.quiet, max_new_chunks=args.stop_after_chunks,
                         detector=DetectorSettings(downscale=args.detect_downscale,
                                                   relative_window=args.subpix_window,
                                                   corner_refinement=corners,
                                                   keyframe_interval=keyframes,
                                                   edge_tracking=args.edge_tracking),
                         refine=args.refine, subframe=args.subframe, allow_partial=args.allow_partial,
                         overrides_file=args.overrides, recalibrate_from_hand=args.recalibrate_from_hand,
                         filter=args.filter, fill_gaps=args.fill_gaps,
                         export=parse_formats(args.export, "--export") if args.export else (),
                         export_method=args.export_method, report=args.report, hwaccel=args.hwaccel)
    return opt
