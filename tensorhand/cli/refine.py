"""``tensorhand refine``: bundle adjustment of a rig (SPEC §7).

Board session::

    tensorhand refine BOARD_DETECTIONS.npz --rig RIG.json --board board.json --out RIG_REFINED.json

Hand session::

    tensorhand refine --hand DETECTIONS.npz --rig RIG.json --out RIG_REFINED.json [--joint-limits]

The refined rig is written only when :func:`tensorhand.ba.verdict.refinement_verdict` accepts it (the solver
converged, the robust cost fell, no camera's reprojection RMS or registered-board residuals rose beyond
noise); otherwise the reasons and the likely causes (legacy pattern, board spec, sync) are printed, no
rig is written and the exit code is 2 — unless ``--force`` (written, exit 1). The before/after table is
printed, and with ``--report`` written as JSON, on every run.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

from ..errors import InputError
from ..io import load_detections, load_rig, save_rig


def _f(x, fmt="6.2f"):
    return format(x, fmt) if isinstance(x, (int, float)) and x == x else "   -  "


def format_table(report: dict) -> str:
    """The per-camera before/after table of a refinement report (one row per camera, then the solver line).

    The registered-point columns exist for board sessions; other rows say what
    happened to the camera (the reference, refined, or why it was left alone).
    """
    rows = ["camera   reproj RMS px (before → after)   registered mm mean±SD (before → after)      "
            "deg mean±SD (before → after)   size mm"]
    ref = report.get("reference_camera")
    for n, c in report["cameras"].items():
        b, a = c.get("registered_before") or {}, c.get("registered_after") or {}
        status = c.get("status") or ("reference" if n == ref else "")
        if b:
            reg = f"{_f(b.get('mean_mm'))}±{_f(b.get('sd_mm'), '5.2f')} → {_f(a.get('mean_mm'))}±{_f(a.get('sd_mm'), '5.2f')}"
            deg = f"{_f(b.get('mean_deg'))}±{_f(b.get('sd_deg'), '5.2f')} → {_f(a.get('mean_deg'))}±{_f(a.get('sd_deg'), '5.2f')}"
            if status not in ("refined", "reference"):
                deg += f" [{status}]"
        else:
            reg, deg = f"({status})" if status else "", ""
        s0, s1 = c["marker_size_mm_before"], c["marker_size_mm_after"]
        rows.append(f"{n:8s} {_f(c['reprojection_before']['rms_px'], '8.3f')} → {_f(c['reprojection_after']['rms_px'], '6.3f')}"
                    f"              {reg:40s} {deg:32s} {_f(s0, '.3f')} → {_f(s1, '.3f')}")
    s = report["solver"]
    v = report.get("verdict")
    tail = [] if v is None else [("verdict: accepted" if v["accepted"] else
                                  "verdict: REJECTED — " + "; ".join(r["message"] for r in v["reasons"]))]
    rows.append(f"solver: {s['result']}, {s['outer_steps']} LM steps, cost {s['cost_before']:.6g} → {s['cost_after']:.6g}, "
                f"{s['solve_s']:.1f} s (+ {s['compile_s']:.1f} s compile)")
    return "\n".join(rows + tail)


def run(args: argparse.Namespace) -> int:
    from .. import ba
    from ..ba.verdict import refinement_verdict
    from ..board import load_board

    rig = load_rig(args.rig)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if args.hand is not None:
            if args.board_detections is not None:
                raise InputError("give either BOARD_DETECTIONS or --hand DETECTIONS, not both")
            from ..layout import load_layout
            det = load_detections(args.hand)
            layout = load_layout(args.layout) if args.joint_limits else None
            res = ba.refine_hand_session(det, rig, layout, marker_size_mm=args.marker_size_mm,
                                         refine_sizes=not args.keep_sizes, joint_limits=args.joint_limits,
                                         joint_limit_weight=args.joint_limit_weight,
                                         joint_limit_scale_deg=args.joint_limit_scale_deg, loss=args.loss,
                                         loss_scale_px=args.loss_scale_px, max_steps=args.max_steps,
                                         source=str(args.hand))
        else:
            if args.board_detections is None:
                raise InputError("give BOARD_DETECTIONS (a board session) or --hand DETECTIONS")
            from ..pipeline.calibration import board_start_rig
            det = load_detections(args.board_detections)
            board = load_board(args.board)
            start, start_warnings = board_start_rig(det, rig, board)   # closed form where extrinsics lack
            res = ba.refine_board_session(det, start, board, refine_sizes=not args.keep_sizes,
                                          loss=args.loss, loss_scale_px=args.loss_scale_px,
                                          max_steps=args.max_steps, source=str(args.board_detections),
                                          start_warnings=start_warnings)
    for w in caught:
        print(f"warning: {w.message}")
    for w in res.report["warnings"]:
        print(f"warning: {w}")
    verdict = refinement_verdict(res.report, res.rig)
    res.report["verdict"] = verdict.as_dict()
    print(format_table(res.report))
    if args.report:  # every run, accepted or not: the before/after table as JSON
        from ..io._atomic import write_text_atomic
        write_text_atomic(args.report, json.dumps(res.report, indent=2, default=float) + "\n")
        print(f"wrote {args.report}")
    if not verdict.accepted and not args.force:
        kept = f"{args.out} not written; the starting rig {args.rig} stays the one to use"
        print(f"tensorhand refine: error: {verdict.message(kept)} (--force writes it anyway)", file=sys.stderr)
        return 2
    res.rig.extra["bundle_adjustment"] = res.report              # with the verdict
    if not verdict.accepted:
        print(f"warning: {verdict.message('written anyway: --force')}")
    save_rig(args.out, res.rig)
    print(f"wrote {args.out}" + ("" if verdict.accepted else " (REJECTED refinement, --force)"))
    return 0 if verdict.accepted else 1


def register(sub) -> None:
    p = sub.add_parser("refine", help="bundle adjustment of extrinsics and marker sizes (board or hand session)",
                       description="SPEC §7: refine the rig's extrinsics and per-camera marker sizes by "
                                   "Levenberg-Marquardt on the corners' reprojection error (JAX + optimistix).")
    p.add_argument("board_detections", type=Path, nargs="?", help="detections.npz of a board video")
    p.add_argument("--hand", type=Path, help="refine on a hand session's detections.npz instead")
    p.add_argument("--rig", type=Path, required=True, help="rig.json with a starting calibration "
                   "(cameras without extrinsics get the closed-form one first, board sessions only)")
    p.add_argument("--board", type=Path, help="board.json (BoardSpec fields); default: 8x10, 12/9 mm, DICT_4X4_50")
    p.add_argument("--out", type=Path, required=True, help="refined rig.json (report under 'bundle_adjustment')")
    p.add_argument("--report", type=Path, help="also write the report (before/after per camera, solver, verdict) "
                                               "as JSON here, accepted or not")
    p.add_argument("--force", action="store_true",
                   help="write --out even when the refinement is rejected (did not converge, raised the robust "
                        "cost or a camera's residuals); exit code 1. Default: exit 2 and write no rig")
    p.add_argument("--keep-sizes", action="store_true", help="do not refine the per-camera marker sizes")
    p.add_argument("--loss", choices=["huber", "cauchy", "linear"], default="huber", help="robust loss (default huber)")
    p.add_argument("--loss-scale-px", type=float, default=2.0, help="robust loss scale in px (default 2)")
    p.add_argument("--max-steps", type=int, default=60, help="outer LM steps (default 60)")
    p.add_argument("--marker-size-mm", type=float, help="hand: true printed marker size (default: the rig's)")
    p.add_argument("--joint-limits", action="store_true", help="hand: add the joint-limit prior of --layout")
    p.add_argument("--joint-limit-weight", type=float, default=1.0, help="hand: prior weight (default 1)")
    p.add_argument("--joint-limit-scale-deg", type=float, default=2.0,
                   help="hand: degrees beyond a limit that cost like a 1 px corner error (default 2)")
    p.add_argument("--layout", default="right_hand", help="hand: layout name or YAML (default right_hand)")
    p.set_defaults(func=run)
