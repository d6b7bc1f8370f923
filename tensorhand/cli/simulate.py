"""``tensorhand simulate OUT``: a simulated session with ground truth (tensorhand.synth)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ._args import check_output, float_range, int_range


def run(args: argparse.Namespace) -> int:
    from ..synth import SimConfig, simulate_board_session, simulate_session, write_session

    if getattr(args, "video", False):  # real video files (tensorhand.synth.rendered)
        from .render import run_from_simulate
        return run_from_simulate(args)
    check_output(args.out, "out", folder=True)
    cfg = SimConfig(n_frames=args.frames, n_cameras=args.cameras, handedness=args.hand, seed=args.seed,
                    pixel_noise_px=args.noise, intrinsics_error_rel=args.intrinsics_error)
    t0 = time.perf_counter()
    sess = simulate_session(cfg, progress=args.frames * args.cameras > 200_000)
    board = None if args.no_board else simulate_board_session(cfg, n_frames=args.board_frames)
    paths = write_session(args.out, sess, board)
    cov = sess.coverage()
    F, C, M = sess.detections.shape
    print(f"simulated {F} frames ({F / cfg.fps:.1f} s), {C} cameras (reference {sess.rig.reference_camera}), "
          f"{M} markers, {cfg.handedness} hand, seed {cfg.seed}, in {time.perf_counter() - t0:.1f} s")
    print(f"hand: {100 * cov['entries_visible']:.1f} % of entries visible, "
          f"{cov['mean_cameras_per_seen_marker']:.2f} cameras per seen marker; (frame, marker) seen by "
          f"0 / 1 / >=2 cameras: {100 * cov['frac_seen_by_0']:.1f} / {100 * cov['frac_seen_by_1']:.1f} / "
          f"{100 * cov['frac_seen_by_2plus']:.1f} %")
    if board is not None:
        bc = board.coverage()
        print(f"board: {board.detections.shape[0]} frames, {100 * bc['entries_visible']:.1f} % of entries visible, "
              f"{bc['mean_cameras_per_seen_marker']:.2f} cameras per seen marker")
    print(f"wrote {len(paths)} files to {args.out}")
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "simulate", help="simulate a hand session (+ board video) with ground truth",
        description="Simulate a multi-camera ArUco hand session with known joint angles: writes detections.npz, "
                    "rig.json (true extrinsics), rig_intrinsics.json, rig_true.json, truth.npz, "
                    "truth_angles.parquet, sim_config.json and, unless --no-board, board_detections.npz, "
                    "board.json, board_truth.npz.")
    p.add_argument("out", type=Path, help="output directory")
    p.add_argument("--frames", type=int_range(1, 1_000_000), default=300,
                   help="hand frames (default 300 = 10 s at 30 fps)")
    p.add_argument("--cameras", type=int_range(1, 64), default=5, help="number of cameras (default 5)")
    p.add_argument("--hand", choices=("right", "left"), default="right", help="handedness (default right)")
    p.add_argument("--seed", type=int_range(0), default=0, help="random seed (default 0)")
    p.add_argument("--noise", type=float_range(0, 100), default=0.3, help="corner noise SD in px (default 0.3)")
    p.add_argument("--intrinsics-error", type=float_range(0, 0.2), default=0.0,
                   help="relative SD of a focal-length error in the rig given to the engine, 0-0.2 (default 0)")
    p.add_argument("--no-board", action="store_true", help="do not simulate the ChArUco board video")
    p.add_argument("--board-frames", type=int_range(1, 1_000_000), default=300, help="board video frames (default 300)")
    p.add_argument("--video", action="store_true",
                   help="render real MP4 videos (hand, board, checkerboard, audio) plus session.yaml instead of "
                        "detections; same as `tensorhand render-session` (more options there)")
    p.set_defaults(func=run)
