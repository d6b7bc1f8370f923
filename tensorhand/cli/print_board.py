"""``tensorhand print-board --out board.pdf``."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("print-board", help="PDF of the ChArUco board at exact physical size",
                       description="The ChArUco board (default 8x10 squares of 12 mm, 9 mm markers, DICT_4X4_50) "
                                   "at true size with a 50 mm scale bar. Print at 100 %%, glue on a rigid plate, "
                                   "measure the marker spacing and put it in session.yaml (board.spacing_mm).")
    p.add_argument("--squares", default="8x10", help="squares COLSxROWS (default 8x10)")
    p.add_argument("--square-mm", type=float, default=12.0, help="square side in mm (default 12)")
    p.add_argument("--marker-mm", type=float, default=9.0, help="marker side in mm (default 9)")
    p.add_argument("--dictionary", default="DICT_4X4_50", help="ArUco dictionary (default DICT_4X4_50)")
    p.add_argument("--legacy", action="store_true", help="OpenCV's legacy (< 4.6) pattern")
    p.add_argument("--out", type=Path, required=True, help="output PDF")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..board import BoardSpec
    from ..video.printables import write_board_pdf
    from .calibrate_intrinsics import parse_pair

    sx, sy = parse_pair(args.squares, "--squares")
    board = BoardSpec(sx, sy, args.square_mm, args.marker_mm, args.dictionary, args.legacy)
    write_board_pdf(args.out, board)
    print(f"tensorhand print-board: wrote {args.out} (print at 100 %, check the 50 mm bar)")
    return 0
