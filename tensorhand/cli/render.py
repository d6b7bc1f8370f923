"""``tensorhand render-session OUT``: a rendered multi-camera video session with ground truth."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import InputError
from ._args import check_output, float_range, int_range, pair_type


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "render-session", help="render a simulated session as real video files (hand, board, checkerboard)",
        description="Simulate a hand and a board session (tensorhand.synth) and render them as H.264 MP4 videos "
                    "with lens distortion, blur, noise and an audio track per camera (claps at known offsets), "
                    "plus checkerboard videos, intrinsics YAML, session.yaml and ground truth. "
                    "Then: tensorhand process OUT/session.yaml --out OUT/result")
    p.add_argument("out", type=Path, help="output folder")
    p.add_argument("--preset", choices=("small", "realistic"), default="small",
                   help="small (default: 3 cameras, 960x540, 75 frames) or realistic (5 cameras, 2560x1440, the "
                        "paper's wide lens, 9 mm markers of ~26 px printed on paper on skin, blur 0.8 px, noise, "
                        "fractional audio offsets, 300 hand / 200 board / 60 checkerboard frames, every camera "
                        "calibrated from its checkerboard video); the options below override the preset")
    p.add_argument("--cameras", type=int_range(1, 64), default=None, help="number of cameras (small: 3)")
    p.add_argument("--frames", type=int_range(1, 100_000), default=None, help="hand video frames (small: 75)")
    p.add_argument("--board-frames", type=int_range(1, 100_000), default=None, help="board video frames (small: 60)")
    p.add_argument("--checker-frames", type=int_range(1, 100_000), default=None,
                   help="checkerboard video frames (small: 30)")
    p.add_argument("--size", default=None, type=pair_type(16, 8192), help="image size WxH (small: 960x540)")
    p.add_argument("--focal-px", type=float_range(0, 1e6, low_open=True), default=None,
                   help="focal length in px (default scales with width)")
    p.add_argument("--marker-mm", type=float_range(0, 1000, low_open=True), default=None,
                   help="marker side (small: 8)")
    p.add_argument("--distance-mm", type=float_range(0, 1e5, low_open=True), default=None,
                   help="camera distance (default 250)")
    p.add_argument("--calibrate-from-video", default="", help="comma-separated cameras (or 'all') whose session entry "
                                                              "uses their checkerboard video instead of true "
                                                              "intrinsics (realistic: all)")
    p.add_argument("--seed", type=int_range(0), default=0)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..synth.rendered import PRESETS, render_session
    from ._args import parse_pair

    make_cfg, make_rc = PRESETS[args.preset]
    sim: dict = {"seed": args.seed}
    if args.cameras is not None:
        sim["n_cameras"] = args.cameras
    if args.size is not None:
        W, H = args.size if isinstance(args.size, tuple) else parse_pair(args.size, "--size")
        base_W, base_f = make_cfg().image_size[0], make_cfg().focal_px
        sim["image_size"] = (W, H)
        sim["focal_px"] = args.focal_px or base_f * W / base_W
    elif args.focal_px is not None:
        sim["focal_px"] = args.focal_px
    sim.update({k: v for k, v in (("marker_size_mm", args.marker_mm), ("camera_distance_mm", args.distance_mm))
                if v is not None})
    cfg = make_cfg(**sim)
    ren: dict = {"seed": args.seed}
    ren.update({k: v for k, v in (("n_frames", args.frames), ("board_frames", args.board_frames),
                                  ("checker_frames", args.checker_frames)) if v is not None})
    cal = [c.strip() for c in args.calibrate_from_video.split(",") if c.strip()]
    unknown = [c for c in cal if c not in cfg.camera_names and c != "all"]
    if unknown or ("all" in cal and len(cal) > 1):
        raise InputError(f"--calibrate-from-video {args.calibrate_from_video!r}: "
                         + (f"unknown camera {unknown[0]!r}" if unknown else "'all' cannot be combined with names")
                         + f"; the cameras are {', '.join(cfg.camera_names)} (or 'all')")
    check_output(args.out, "out", folder=True)
    if cal:
        ren["calibrate_from_video"] = "all" if cal == ["all"] else cal
    rc = make_rc(**ren)
    r = render_session(args.out, cfg, rc, progress=True)
    print(f"tensorhand render-session: wrote {args.out} (session.yaml, videos/, calib/, truth.npz); "
          f"true offsets {r['offsets']}")
    return 0


def run_from_simulate(args: argparse.Namespace) -> int:
    """``tensorhand simulate OUT --video``: render-session with simulate's options (frames, cameras, seed, hand)."""
    from ..synth.rendered import RenderConfig, render_session, small_sim_config

    cfg = small_sim_config(n_cameras=args.cameras, handedness=args.hand, seed=args.seed)
    check_output(args.out, "out", folder=True)
    rc = RenderConfig(n_frames=args.frames, board_frames=args.board_frames, seed=args.seed)
    r = render_session(args.out, cfg, rc, progress=True)
    print(f"tensorhand simulate --video: wrote {args.out} (session.yaml, videos/, calib/, truth.npz); "
          f"true offsets {r['offsets']}; next: tensorhand process {args.out}/session.yaml --out {args.out}/result")
    return 0
