"""``tensorhand demo``: simulate a session, run the engine, print errors against the truth."""

from __future__ import annotations

import argparse
from pathlib import Path

from ._args import check_output, device_type, float_range, int_range


def run(args: argparse.Namespace) -> int:
    from ..testing.demo import format_report, run_accuracy
    from ..io.outputs import write_json
    from ..synth import SimConfig

    if args.out:
        check_output(Path(args.out) / "demo_report.json", "--out")
    cfg = SimConfig(n_frames=args.frames, n_cameras=args.cameras, handedness=args.hand, seed=args.seed,
                    pixel_noise_px=args.noise)
    rep = run_accuracy(cfg, extrinsics=args.extrinsics, device=args.device, board_frames=args.board_frames,
                       progress=True)
    print(format_report(rep))
    if args.out:
        write_json(Path(args.out) / "demo_report.json", rep)
        print(f"\nwrote {Path(args.out) / 'demo_report.json'}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("demo", help="simulate a session, run the engine, print errors against the ground truth",
                       description="Simulated 5-camera session (9 mm markers, 5K frames, 0.3 px noise) → board "
                                   "intercalibration → poses, selection, all angle methods → error table.")
    p.add_argument("--frames", type=int_range(1, 1_000_000), default=600)
    p.add_argument("--cameras", type=int_range(1, 64), default=5)
    p.add_argument("--hand", choices=("right", "left"), default="right")
    p.add_argument("--seed", type=int_range(0), default=0)
    p.add_argument("--noise", type=float_range(0, 100), default=0.3, help="corner noise SD (px)")
    p.add_argument("--extrinsics", choices=("board", "true"), default="board",
                   help="intercalibrate from a simulated board video (default) or use the true extrinsics")
    p.add_argument("--board-frames", type=int_range(1, 1_000_000), default=None)
    p.add_argument("--device", default="cpu", type=device_type)
    p.add_argument("--out", type=Path, help="also write demo_report.json here")
    p.set_defaults(func=run)
