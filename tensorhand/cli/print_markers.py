"""``tensorhand print-markers --layout right_hand --size-mm 9 --out markers.pdf``."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import InputError
from ._args import check_output, dictionary_size, dictionary_type, float_range


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("print-markers", help="PDF of the hand markers at exact physical size (A4)",
                       description="One page with every marker of the layout (black square of --size-mm), labelled "
                                   "with ID and segment, a segment legend and a 50 mm scale bar. Print at 100 %%.")
    p.add_argument("--layout", default="right_hand", help="bundled layout name or YAML path (default right_hand)")
    p.add_argument("--size-mm", type=float_range(0, 200, low_open=True), default=9.0,
                   help="marker side in mm (default 9)")
    p.add_argument("--dictionary", default="DICT_4X4_50", type=dictionary_type,
                   help="ArUco dictionary (default DICT_4X4_50)")
    p.add_argument("--out", type=Path, required=True, help="output PDF")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..layout import load_layout
    from ..video.printables import write_markers_pdf

    layout = load_layout(args.layout)
    have = dictionary_size(args.dictionary)
    top = int(max(layout.marker_ids))
    if top >= have:
        raise InputError(f"--dictionary {args.dictionary} holds marker IDs 0..{have - 1}, but layout "
                         f"{args.layout!r} uses IDs up to {top}; pick a dictionary with more markers")
    check_output(args.out, "--out")
    write_markers_pdf(args.out, layout, args.size_mm, args.dictionary)
    print(f"tensorhand print-markers: wrote {args.out} (print at 100 %, check the 50 mm bar)")
    return 0
