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
    p.add_argument("--cameras", type=int, default=3, help="number of cameras (default 3)")
    p.add_argument("--frames", type=int, default=75, help="hand video frames (default 75)")
    p.add_argument("--board-frames", type=int, default=60, help="board video frames (default 60)")
    p.add_argument("--size", default="960x540", help="image size WxH (default 960x540)")
    p.add_argument("--focal-px", type=float, default=None, help="focal length in px (default scales with width)")
    p.add_argument("--marker-mm", type=float, default=8.0, help="marker side (default 8)")
    p.add_argument("--distance-mm", type=float, default=250.0, help="camera distance (default 250)")
    p.add_argument("--calibrate-from-video", default="", help="comma-separated cameras whose session entry uses "
                                                              "their checkerboard video instead of true intrinsics")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..video.rendered import RenderConfig, render_session, small_sim_config
    from .calibrate_intrinsics import parse_pair

    W, H = parse_pair(args.size, "--size")
    f = args.focal_px or 1000.0 * W / 960.0
    cfg = small_sim_config(n_cameras=args.cameras, image_size=(W, H), focal_px=f, marker_size_mm=args.marker_mm,
                           camera_distance_mm=args.distance_mm, seed=args.seed)
    cal = [c.strip() for c in args.calibrate_from_video.split(",") if c.strip()]
    rc = RenderConfig(n_frames=args.frames, board_frames=args.board_frames, calibrate_from_video=cal, seed=args.seed)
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
