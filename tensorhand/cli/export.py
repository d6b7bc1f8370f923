"""``tensorhand export RESULT_DIR --format c3d|mot|trc|all [--method fused] [--filter butterworth:6] [--out DIR]``."""

from __future__ import annotations

import argparse
from pathlib import Path

from ._args import device_type, int_range


def add_filter_options(p: argparse.ArgumentParser, what: str) -> None:
    """``--filter`` and ``--fill-gaps`` (shared by ``export`` and ``angles``)."""
    p.add_argument("--filter", default=None, metavar="butterworth:FC[:ORDER]",
                   help=f"zero-lag Butterworth low-pass of {what}: cut-off FC Hz, order (default 4), run forward and "
                        "backward per contiguous run, never across gaps (e.g. butterworth:6)")
    p.add_argument("--fill-gaps", type=int_range(0), default=0, metavar="N",
                   help="fill interior gaps of at most N frames first (PCHIP interpolation; default 0: none)")


def run(args: argparse.Namespace) -> int:
    from ..export import export_result
    from ..layout import load_layout

    paths = export_result(args.result_dir, args.format, method=args.method, filter_spec=args.filter,
                          fill_gaps=args.fill_gaps, out=args.out, layout=load_layout(args.layout),
                          detections=args.detections, rig=args.rig, device=args.device)
    for p in paths:
        print(f"wrote {p}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("export", help="C3D / OpenSim .mot / .trc files of a result folder",
                       description="Write a result folder's joint angles and marker-centre trajectories in the "
                                   "formats biomechanics tools read: C3D (markers in mm in the reference camera's "
                                   "frame and <joint>Angles points in degrees), OpenSim .mot (angles) and .trc "
                                   "(markers). Files go into RESULT_DIR unless --out says otherwise.")
    p.add_argument("result_dir", type=Path, help="folder written by tensorhand process or tensorhand angles")
    p.add_argument("--format", default="all", help="c3d, mot, trc, all, or a comma-separated list (default all)")
    p.add_argument("--method", default="fused", help="which method's angles (default fused)")
    add_filter_options(p, "the angles and marker trajectories")
    p.add_argument("--out", type=Path, default=None, help="output folder (default RESULT_DIR)")
    p.add_argument("--detections", type=Path, default=None,
                   help="detections.npz for the marker trajectories (default RESULT_DIR/detections.npz)")
    p.add_argument("--rig", type=Path, default=None, help="rig.json (default RESULT_DIR/rig.json)")
    p.add_argument("--layout", default="right_hand",
                   help="the session's layout: bundled name or YAML path (default right_hand); names the hand")
    p.add_argument("--device", default="cpu", type=device_type, help="torch device for the marker centres")
    p.set_defaults(func=run)
