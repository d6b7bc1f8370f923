"""``tensorhand angles DETECTIONS.npz --rig RIG.json --out DIR``."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ..engine import METHODS, EngineOptions, run_engine
from ..errors import InputError
from ..io import load_detections, load_rig
from ..io.outputs import write_outputs
from ..layout import load_layout
from ..selection import load_overrides


#: The paper-faithful configuration (``--paper``): its methods, variants and zero. ``process --paper`` adds the
#: paper's detector corners (OpenCV sub-pixel refinement), the closed-form rig and whole-frame offsets.
PAPER_METHODS = ("pos", "orient_x", "orient_mat")
PAPER_VARIANTS = {"pos": "paper", "orient_x": "paper", "orient_mat": "mean"}
PAPER_ZERO = "first"


def parse_zero(text: str):
    if text in ("rest", "first", "absolute"):
        return text
    try:
        a, b = (int(x) for x in text.split(":"))
    except ValueError:
        raise InputError(f"--zero: expected 'rest', 'first', 'absolute' or F0:F1 (a frame window), "
                         f"got {text!r}") from None
    return (a, b)


def parse_variants(items: list[str]) -> dict[str, str]:
    out = {}
    for it in items:
        if "=" not in it:
            raise InputError(f"--variant: expected METHOD=VARIANT (e.g. pos=projected), got {it!r}")
        k, v = it.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def add_engine_options(p: argparse.ArgumentParser, layout: bool = True, chunks: bool = True) -> None:
    """The engine's options, shared by ``angles`` and ``process`` (which has its own layout and chunks)."""
    if layout:
        p.add_argument("--layout", default="right_hand", help="bundled layout name or YAML path (default right_hand)")
    p.add_argument("--methods", default=None,
                   help=f"comma-separated subset of {','.join(METHODS)} (default: all; with --paper: "
                        f"{','.join(PAPER_METHODS)})")
    p.add_argument("--variant", action="append", default=[], metavar="METHOD=VARIANT",
                   help="pos/orient_x: paper|projected; orient_mat: mean|rotavg|median (repeatable)")
    p.add_argument("--zero", default=None,
                   help="resting pose: rest (default: median over the first well-measured frames of each series), "
                        "first (the paper: the first measured frame; default with --paper), absolute, or F0:F1")
    p.add_argument("--paper", action="store_true",
                   help="the paper-faithful configuration (Yuan et al. 2022), for method comparisons: its three "
                        "methods and variants, first-frame zero" + (
                            "; with process also OpenCV sub-pixel corners, the closed-form rig (no bundle "
                            "adjustment) and whole-frame sync offsets" if not layout else ""))
    p.add_argument("--overrides", type=Path, help="manual-override CSV: camera,marker,first_frame,last_frame,u")
    p.add_argument("--delta", type=int, default=15, help="Algorithm 2 half window in frames (default 15)")
    p.add_argument("--device", default="cpu", help="torch device: cpu (default), cuda, cuda:1, …")
    if chunks:
        p.add_argument("--chunk-frames", type=int, default=2048, help="frames per chunk (memory bound)")
    p.add_argument("--compile", action="store_true",
                   help="fuse the pose, Algorithm 1 and angle kernels with torch.compile (long sessions; one-off "
                        "compile of ~30-60 s, cached)")
    p.add_argument("--threads", type=int, default=0,
                   help="torch CPU threads (default: torch's, = cores); 1 is faster on a busy shared machine")


def engine_options(args: argparse.Namespace, progress: bool = True, chunks: bool = True) -> EngineOptions:
    """EngineOptions from the options :func:`add_engine_options` added (same ``chunks``)."""
    if getattr(args, "threads", 0):
        import torch
        if args.threads < 0:
            raise InputError(f"--threads: expected a positive number, got {args.threads}")
        torch.set_num_threads(args.threads)
    paper = bool(getattr(args, "paper", False))
    if args.methods is None:
        methods = PAPER_METHODS if paper else tuple(METHODS)
    else:
        methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    variants = {**(PAPER_VARIANTS if paper else {}), **parse_variants(args.variant)}
    zero = parse_zero(args.zero if args.zero is not None else (PAPER_ZERO if paper else "rest"))
    extra = {"chunk_frames": args.chunk_frames} if chunks else {}
    return EngineOptions(
        methods=methods, variants=variants, zero=zero, fused_selection=not paper,
        overrides=load_overrides(args.overrides) if args.overrides else (), delta=args.delta,
        device=args.device, progress=progress, compile=args.compile, **extra,
    )


def _device_check(device: str) -> None:
    import torch
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"--device {device}: CUDA is not available in this torch build/machine")


def run(args: argparse.Namespace) -> int:
    _device_check(args.device)
    det = load_detections(args.detections)
    rig = load_rig(args.rig)
    layout = load_layout(args.layout)
    t0 = time.perf_counter()
    res = run_engine(det, rig, layout, engine_options(args), source=str(args.detections))
    paths = write_outputs(args.out, res, csv=not args.no_csv)
    rep = res.selection_report
    d = rep["decided"]
    print(f"{det.shape[0]} frames, {len(det.camera_names)} cameras, {rep['n_visible']} visible entries: "
          f"{d['across_cameras']} by Algorithm 1, {d['along_time']} by Algorithm 2, {d['override']} overridden, "
          f"{d['undecided']} undecided ({100 * rep['undecided_fraction']:.2f} %) in {time.perf_counter() - t0:.1f} s")
    for p in paths:
        print(f"wrote {p}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("angles", help="joint angles from detections.npz + rig.json",
                       description="Poses, solution selection and joint angles (SPEC §4.2, §4.5, §4.6).")
    p.add_argument("detections", type=Path, help="detections.npz")
    p.add_argument("--rig", type=Path, required=True, help="rig.json")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--no-csv", action="store_true", help="write angles.parquet only")
    add_engine_options(p)
    p.set_defaults(func=run)
