"""``tensorhand print-board --out board.pdf``."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import InputError
from ._args import check_output, dictionary_size, dictionary_type, float_range, pair_type

#: The largest page the board is printed on (A0, mm, either orientation).
MAX_PAGE_MM = (841.0, 1189.0)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("print-board", help="PDF of the ChArUco board at exact physical size",
                       description="The ChArUco board (default 8x10 squares of 12 mm, 9 mm markers, DICT_4X4_50) "
                                   "at true size with a 50 mm scale bar. Print at 100 %%, glue on a rigid plate, "
                                   "measure the marker spacing and put it in session.yaml (board.spacing_mm).")
    p.add_argument("--squares", default="8x10", type=pair_type(2, 200), help="squares COLSxROWS (default 8x10)")
    p.add_argument("--square-mm", type=float_range(0, 1000, low_open=True), default=12.0,
                   help="square side in mm (default 12)")
    p.add_argument("--marker-mm", type=float_range(0, 1000, low_open=True), default=9.0,
                   help="marker side in mm (default 9; smaller than --square-mm)")
    p.add_argument("--dictionary", default="DICT_4X4_50", type=dictionary_type,
                   help="ArUco dictionary (default DICT_4X4_50)")
    p.add_argument("--legacy", action="store_true", help="OpenCV's legacy (< 4.6) pattern")
    p.add_argument("--out", type=Path, required=True, help="output PDF")
    p.set_defaults(func=run)


def check_board_args(squares: tuple[int, int], square_mm: float, marker_mm: float, dictionary: str) -> None:
    """The board's options fit together: markers smaller than squares, enough IDs, a printable page.

    Raises:
        InputError: naming the options and what was expected.
    """
    sx, sy = squares
    if not marker_mm < square_mm:
        raise InputError(f"--marker-mm {marker_mm:g} must be smaller than --square-mm {square_mm:g}")
    n = sx * sy // 2  # a ChArUco board holds a marker in every other square
    have = dictionary_size(dictionary)
    if n > have:
        raise InputError(f"--squares {sx}x{sy}: the board holds {n} markers but --dictionary {dictionary} has only "
                         f"{have}; use fewer squares or a larger dictionary (e.g. DICT_4X4_1000)")
    w, h = sx * square_mm + 30.0, sy * square_mm + 60.0  # the page's margins and caption (printables.board_figure)
    if min(w, h) > MAX_PAGE_MM[0] or max(w, h) > MAX_PAGE_MM[1]:
        raise InputError(f"--squares {sx}x{sy} with --square-mm {square_mm:g}: a {sx * square_mm:g} x "
                         f"{sy * square_mm:g} mm board needs a {w:g} x {h:g} mm page, larger than A0 "
                         f"({MAX_PAGE_MM[0]:g} x {MAX_PAGE_MM[1]:g} mm)")


def run(args: argparse.Namespace) -> int:
    from ..board import BoardSpec
    from ..video.printables import write_board_pdf
    from ._args import parse_pair

    sx, sy = args.squares if isinstance(args.squares, tuple) else parse_pair(args.squares, "--squares")
    check_board_args((sx, sy), args.square_mm, args.marker_mm, args.dictionary)
    check_output(args.out, "--out")
    board = BoardSpec(sx, sy, args.square_mm, args.marker_mm, args.dictionary, args.legacy)
    write_board_pdf(args.out, board)
    print(f"tensorhand print-board: wrote {args.out} (print at 100 %, check the 50 mm bar)")
    return 0
