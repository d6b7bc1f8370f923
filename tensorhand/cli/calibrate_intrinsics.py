"""``tensorhand calibrate-intrinsics VIDEO --inner 12x9 --square-mm S --out cam.yaml``."""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

from ._args import check_output, float_range, int_range, pair_type, parse_pair


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate-intrinsics", help="camera intrinsics from a checkerboard video (or images) → OpenCV YAML",
        description="Find the chessboard on evenly spaced frames, keep a well-spread subset, run "
                    "cv2.calibrateCamera and write camera_matrix, distortion_coefficients, image_width, "
                    "image_height and rms (OpenCV FileStorage YAML).")
    p.add_argument("inputs", nargs="+", type=Path, help="a video, or several still images")
    p.add_argument("--inner", default="12x9", type=pair_type(2, 200),
                   help="inner corners COLSxROWS (default 12x9, the paper's board)")
    p.add_argument("--square-mm", type=float_range(0, 1000, low_open=True), default=1.0,
                   help="square side in mm (default 1)")
    p.add_argument("--out", type=Path, required=True, help="output YAML")
    p.add_argument("--max-views", type=int_range(3), default=40, help="views used for calibration (default 40)")
    p.add_argument("--scan-frames", type=int_range(1), default=150, help="frames of a video searched (default 150)")
    p.add_argument("--rms-warn", type=float_range(0, 1000, low_open=True), default=1.0,
                   help="warn above this RMS error in px (default 1.0)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..video.intrinsics import calibrate_from_images, calibrate_from_video, save_intrinsics

    inner = args.inner if isinstance(args.inner, tuple) else parse_pair(args.inner, "--inner")
    check_output(args.out, "--out")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if len(args.inputs) == 1 and args.inputs[0].suffix.lower() not in (".png", ".jpg", ".jpeg", ".bmp", ".tif",
                                                                            ".tiff"):
            intr = calibrate_from_video(args.inputs[0], inner, args.square_mm, args.max_views, args.scan_frames,
                                        args.rms_warn, show_progress=True)
        else:
            intr = calibrate_from_images(args.inputs, inner, args.square_mm, args.max_views, args.rms_warn)
    save_intrinsics(args.out, intr, args.square_mm)
    K = intr.K
    print(f"tensorhand calibrate-intrinsics: {intr.n_views} views, RMS {intr.rms:.4f} px, fx {K[0, 0]:.2f}, "
          f"fy {K[1, 1]:.2f}, cx {K[0, 2]:.2f}, cy {K[1, 2]:.2f} → {args.out}")
    for w in caught:
        print(f"tensorhand calibrate-intrinsics: warning: {w.message}")
    return 0
