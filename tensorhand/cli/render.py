"""``tensorhand render-session OUT``: a rendered multi-camera video session with ground truth."""

from __future__ import annotations

import argparse
from pathlib import Path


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
    p.add_argument("--cameras", type=int, default=None, help="number of cameras (small: 3)")
    p.add_argument("--frames", type=int, default=None, help="hand video frames (small: 75)")
    p.add_argument("--board-frames", type=int, default=None, help="board video frames (small: 60)")
    p.add_argument("--checker-frames", type=int, default=None, help="checkerboard video frames (small: 30)")
    p.add_argument("--size", default=None, help="image size WxH (small: 960x540)")
    p.add_argument("--focal-px", type=float, default=None, help="focal length in px (default scales with width)")
    p.add_argument("--marker-mm", type=float, default=None, help="marker side (small: 8)")
    p.add_argument("--distance-mm", type=float, default=None, help="camera distance (default 250)")
    p.add_argument("--calibrate-from-video", default="", help="comma-separated cameras (or 'all') whose session entry "
                                                              "uses their checkerboard video instead of true "
                                                              "intrinsics (realistic: all)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..video.rendered import PRESETS, render_session
    from .calibrate_intrinsics import parse_pair

    make_cfg, make_rc = PRESETS[args.preset]
    sim: dict = {"seed": args.seed}
    if args.cameras is not None:
        sim["n_cameras"] = args.cameras
    if args.size is not None:
        W, H = parse_pair(args.size, "--size")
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
    if cal:
        ren["calibrate_from_video"] = "all" if cal == ["all"] else cal
    rc = make_rc(**ren)
    r = render_session(args.out, cfg, rc, progress=True)
    print(f"tensorhand render-session: wrote {args.out} (session.yaml, videos/, calib/, truth.npz); "
          f"true offsets {r['offsets']}")
    return 0


def run_from_simulate(args: argparse.Namespace) -> int:
    """``tensorhand simulate OUT --video``: render-session with simulate's options (frames, cameras, seed, hand)."""
    from ..video.rendered import RenderConfig, render_session, small_sim_config

    cfg = small_sim_config(n_cameras=args.cameras, handedness=args.hand, seed=args.seed)
    rc = RenderConfig(n_frames=args.frames, board_frames=args.board_frames, seed=args.seed)
    r = render_session(args.out, cfg, rc, progress=True)
    print(f"tensorhand simulate --video: wrote {args.out} (session.yaml, videos/, calib/, truth.npz); "
          f"true offsets {r['offsets']}; next: tensorhand process {args.out}/session.yaml --out {args.out}/result")
    return 0
