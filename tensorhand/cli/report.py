"""``tensorhand report RESULT_DIR [--out FILE]``: the self-contained HTML session report."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..errors import InputError
from ._args import check_output, int_range


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report", help="self-contained HTML report of a result directory (opens offline)",
        description="Read a 'tensorhand process' (or 'tensorhand angles') result directory and write one HTML "
                    "file that opens offline: sync per camera, intrinsics, the rig's per-camera residuals and a "
                    "3-D view of cameras and markers, the solution selection, markers detected over time, every "
                    "joint's angles for all methods (zoomable) and the problems by stage. Sections whose files "
                    "are absent say so.")
    p.add_argument("result_dir", type=Path, help="result directory (the --out of process or angles)")
    p.add_argument("--out", type=Path, default=None, help="output HTML file (default RESULT_DIR/report.html)")
    p.add_argument("--max-points", type=int_range(10, 10**7), default=None,
                   help="most frames per plotted series; longer series are thinned for display (default 1500)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..io.outputs import JOURNAL, OutputLock
    from ..report import build_report
    from ..report.gather import DEFAULT_MAX_POINTS

    d: Path = args.result_dir
    if not d.is_dir():
        raise InputError(f"{d}: not a folder; expected a tensorhand result directory (the --out of "
                         "'tensorhand process' or 'tensorhand angles')")
    if (d / JOURNAL).exists():
        raise InputError(f"{d}: holds an interrupted commit ({d / JOURNAL}): rerun the command that wrote it to "
                         "complete it, then the report")
    out = args.out if args.out is not None else d / "report.html"
    check_output(out, "--out")
    lock = None
    if out.resolve().parent == d.resolve():  # writing into the result folder: not while a run commits there
        lock = OutputLock(d, " ".join(["tensorhand"] + sys.argv[1:]))
        lock.acquire()
    try:
        path = build_report(d, out, max_points=args.max_points or DEFAULT_MAX_POINTS)
    finally:
        if lock is not None:
            lock.release()
    print(f"tensorhand report: wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return 0
