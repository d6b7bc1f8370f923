"""``tensorhand calibrate-intrinsics VIDEO --inner 12x9 --square-mm S --out cam.yaml``."""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

from ._args import check_output, float_range, int_range, pair_type, parse_pair

_MODELS = ("auto", "k1k2", "k1k2k3", "k1k2p1p2", "k1k2p1p2k3")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate-intrinsics", help="camera intrinsics from a checkerboard video (or images) → OpenCV YAML",
        description="Find the chessboard on evenly spaced frames, keep a well-spread subset, choose the "
                    "distortion terms on held-out views, run cv2.calibrateCamera and write camera_matrix, "
                    "distortion_coefficients, image_width, image_height and rms (OpenCV FileStorage YAML), plus "
                    "the coverage of the image by checkerboard corners and the model's bootstrap uncertainty "
                    "(extra keys; a heat map OUT_coverage.png beside it).")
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
    p.add_argument("--distortion", choices=_MODELS, default="auto",
                   help="distortion terms: auto (default: the fewest terms that do as well on held-out views) or "
                        "a fixed set")
    p.add_argument("--grid", default="8x8", type=pair_type(1, 64),
                   help="coverage regions COLSxROWS (default 8x8)")
    p.add_argument("--bootstrap", type=int_range(0, 1000), default=20,
                   help="bootstrap refits for the model's uncertainty (default 20; 0: none)")
    p.add_argument("--spread-warn", type=float_range(0, 1000, low_open=True), default=1.0,
                   help="warn when the bootstrap spread at an image corner or edge midpoint exceeds this (px, "
                        "default 1.0)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..video.intrinsics import (PROBE_NAMES, calibrate_from_images, calibrate_from_video, save_coverage_png,
                                    save_intrinsics)

    inner = args.inner if isinstance(args.inner, tuple) else parse_pair(args.inner, "--inner")
    grid = args.grid if isinstance(args.grid, tuple) else parse_pair(args.grid, "--grid", low=1)
    check_output(args.out, "--out")
    opts = dict(distortion=args.distortion, grid=grid, n_resamples=args.bootstrap, spread_warn_px=args.spread_warn)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if len(args.inputs) == 1 and args.inputs[0].suffix.lower() not in (".png", ".jpg", ".jpeg", ".bmp", ".tif",
                                                                            ".tiff"):
            intr = calibrate_from_video(args.inputs[0], inner, args.square_mm, args.max_views, args.scan_frames,
                                        args.rms_warn, show_progress=True, **opts)
        else:
            intr = calibrate_from_images(args.inputs, inner, args.square_mm, args.max_views, args.rms_warn, **opts)
    save_intrinsics(args.out, intr, args.square_mm)
    png = args.out.with_name(args.out.stem + "_coverage.png")
    cov = intr.coverage
    save_coverage_png(png, cov, args.out.stem)
    K = intr.K
    tag = "calibrate-intrinsics"
    print(f"tensorhand {tag}: {intr.n_views} views, RMS {intr.rms:.4f} px, fx {K[0, 0]:.2f}, "
          f"fy {K[1, 1]:.2f}, cx {K[0, 2]:.2f}, cy {K[1, 2]:.2f} → {args.out}")
    held = ", ".join(f"{m} {v:.4f}" for m, v in cov.heldout_rms.items())
    print(f"tensorhand {tag}: distortion {cov.distortion_model} "
          f"({'chosen on held-out views' if args.distortion == 'auto' else 'as asked'}; held-out RMS px: {held})")
    sp = ", ".join(f"{n} {v:.2f}" for n, v in zip(PROBE_NAMES, cov.spread_px))
    print(f"tensorhand {tag}: coverage {100 * cov.fraction:.0f}% of {cov.grid[0]}x{cov.grid[1]} regions → {png}; "
          f"bootstrap spread ({cov.n_resamples} refits) px: {sp}")
    for w in caught:
        print(f"tensorhand {tag}: warning: {w.message}")
    return 0
