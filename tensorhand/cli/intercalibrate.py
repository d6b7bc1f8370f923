"""``tensorhand intercalibrate BOARD.npz --rig RIG.json --board BOARD.json --out RIG_OUT.json``."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..board import load_board
from ..errors import InputError
from ..pipeline.calibration import calibrate_rig_from_board
from ..io import load_detections, load_rig, save_rig
from ._args import check_output, device_type, int_range


def format_table(report: dict, reference: str | None = None) -> str:
    rows = ["camera   size factor  s_j (mm)   n        mean±SD (mm)      mean±SD (deg)   path"]
    for name, c in report["cameras"].items():
        r = c["residuals"] or {}
        is_ref = name == reference if reference is not None else c["path"] == [name]
        label = "  (reference)  " if is_ref else "       —       "
        mm = f"{r.get('mean_mm', float('nan')):6.2f}±{r.get('sd_mm', float('nan')):5.2f}" if r else label
        dg = f"{r.get('mean_deg', float('nan')):6.2f}±{r.get('sd_deg', float('nan')):5.2f}" if r else ""
        rows.append(f"{name:8s} {c['size_factor']:11.4f} {c['marker_size_mm']:9.3f} {r.get('n', 0):6d}   {mm:16s}  "
                    f"{dg:14s}  {'→'.join(c['path']) or 'not registered'}")
    return "\n".join(rows)


def run(args: argparse.Namespace) -> int:
    check_output(args.out, "--out")
    det = load_detections(args.board_detections)
    rig = load_rig(args.rig)
    board = load_board(args.board)
    rig.check_cameras(det.camera_names, str(args.board_detections), str(args.rig))
    new, report = calibrate_rig_from_board(det, rig, board, estimate_sizes=not args.keep_sizes,
                                           min_shared=args.min_shared, device=args.device,
                                           source=str(args.board_detections))
    for p in report["problems"]:
        print(f"warning: {p['message']}")
    others = [n for n, c in report["cameras"].items() if n != rig.reference_camera]
    registered = [n for n in others if report["cameras"][n]["registered"]]
    if others and not registered and not args.allow_partial:
        raise InputError(f"{args.board_detections}: no camera besides the reference {rig.reference_camera!r} could "
                         f"be registered ({len(others)} tried; see the warnings above); nothing written to "
                         f"{args.out} (--allow-partial writes the rig anyway)")
    save_rig(args.out, new)
    print(format_table(report, rig.reference_camera))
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
    p.add_argument("--min-shared", type=int_range(1), default=12,
                   help="minimum shared observations per camera pair")
    p.add_argument("--allow-partial", action="store_true",
                   help="write the rig even when no camera besides the reference could be registered")
    p.add_argument("--device", default="cpu", type=device_type)
    p.set_defaults(func=run)
