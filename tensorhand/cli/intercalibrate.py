"""``tensorhand intercalibrate BOARD.npz --rig RIG.json --board BOARD.json --out RIG_OUT.json``."""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

from ..board import BoardSpec
from ..errors import InputError
from ..intercalib import calibrate_rig_from_board
from ..io import load_detections, load_rig, save_rig


def load_board(path: Path | None) -> BoardSpec:
    if path is None:
        return BoardSpec()
    if not path.exists():
        raise InputError(f"{path}: board file not found")
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON ({e})") from e
    return BoardSpec.from_dict(d, str(path))


def format_table(report: dict) -> str:
    rows = ["camera   size factor  s_j (mm)   n        mean±SD (mm)      mean±SD (deg)   path"]
    for name, c in report["cameras"].items():
        r = c["residuals"] or {}
        label = "  (reference)  " if c["path"] == [name] else "       —       "
        mm = f"{r.get('mean_mm', float('nan')):6.2f}±{r.get('sd_mm', float('nan')):5.2f}" if r else label
        dg = f"{r.get('mean_deg', float('nan')):6.2f}±{r.get('sd_deg', float('nan')):5.2f}" if r else ""
        rows.append(f"{name:8s} {c['size_factor']:11.4f} {c['marker_size_mm']:9.3f} {r.get('n', 0):6d}   {mm:16s}  "
                    f"{dg:14s}  {'→'.join(c['path']) or 'not registered'}")
    return "\n".join(rows)


def run(args: argparse.Namespace) -> int:
    det = load_detections(args.board_detections)
    rig = load_rig(args.rig)
    board = load_board(args.board)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        new, report = calibrate_rig_from_board(det, rig, board, estimate_sizes=not args.keep_sizes,
                                               min_shared=args.min_shared, device=args.device)
    for w in caught:
        print(f"warning: {w.message}")
    save_rig(args.out, new)
    print(format_table(report))
    print(f"wrote {args.out}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("intercalibrate", help="marker size per camera + extrinsics from a board session",
                       description="SPEC §4.3–§4.4: closed-form size factor and Kabsch extrinsics from board detections.")
    p.add_argument("board_detections", type=Path, help="detections.npz of the board video")
    p.add_argument("--rig", type=Path, required=True, help="rig.json with the intrinsics")
    p.add_argument("--board", type=Path, help="board.json (BoardSpec fields); default: 8x10, 12/9 mm, DICT_4X4_50")
    p.add_argument("--out", type=Path, required=True, help="rig.json to write")
    p.add_argument("--keep-sizes", action="store_true", help="do not estimate per-camera marker sizes")
    p.add_argument("--min-shared", type=int, default=12, help="minimum shared observations per camera pair")
    p.add_argument("--device", default="cpu")
    p.set_defaults(func=run)
