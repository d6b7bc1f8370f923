"""``tensorhand compare RESULT_DIR [--truth TRUTH] [--out DIR]``: agreement between methods (tensorhand.compare)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..errors import InputError
from ._args import check_output, int_range

#: The entries ``compare`` writes (one output set, tensorhand.io.outputs).
COMPARE_FILES = ("compare.csv", "compare.md", "compare_truth.csv", "compare_plots")


def _angles_path(result: Path) -> Path:
    if result.is_file():
        return result
    if not result.is_dir():
        raise InputError(f"{result}: no such folder (expected the --out folder of tensorhand process or angles)")
    for name in ("angles.parquet", "angles.csv"):
        if (result / name).is_file():
            return result / name
    raise InputError(f"{result}: no angles.parquet or angles.csv in this folder (is it a processed session?)")


def _selection(result_dir: Path) -> dict | None:
    """The result's ``selection.json`` (None where it is missing or unreadable)."""
    try:
        d = json.loads((result_dir / "selection.json").read_text())
        return d if isinstance(d, dict) else None
    except (OSError, ValueError):
        return None


def _zero_mode(result_dir: Path) -> str | None:
    """The engine's zero mode from ``selection.json`` (None where the file does not say)."""
    z = (_selection(result_dir) or {}).get("zero", {})
    return z.get("mode") if isinstance(z, dict) else None


def _safe(name: str) -> str:
    return name.replace("/", "-").replace(":", "-")


def run(args: argparse.Namespace) -> int:
    from .. import compare as CMP
    from ..io.outputs import output_dir

    apath = _angles_path(Path(args.result))
    rdir = apath.parent
    angles = CMP.load_angles(apath)
    truth = None
    rest = None
    sel = _selection(rdir)
    conv = None
    if args.truth is not None:
        mode = _zero_mode(rdir)
        rest = None if (args.truth_absolute or mode == "absolute") else args.truth_rest_frame
        truth = CMP.relative_truth(CMP.load_truth(args.truth, rest), rest)
        conv = CMP.series_conventions(sel, CMP.series_names(CMP.wide_angles(angles)))
        if args.truth_absolute:
            conv = {s: {**c, "zero": "absolute", "source": "--truth-absolute"} for s, c in conv.items()}
    out = Path(args.out) if args.out is not None else rdir
    check_output(out, "--out", folder=True)
    table = CMP.compare_methods(angles)
    ttable = CMP.compare_truth(angles, truth, conv) if truth is not None else None
    if ttable is not None and ttable.empty:
        raise InputError(f"--truth {args.truth}: no (frame, joint, dof) in common with {apath}")
    with output_dir(out, f"tensorhand compare {apath}", COMPARE_FILES) as oset:
        table.to_csv(oset.path("compare.csv"), index=False)
        md = ["# Method comparison", "", f"Angles: `{apath}`", "",
              "Difference a − b (degrees); LoA = bias ± 1.96 SD; r = Pearson; joint `all` pools every joint of the "
              "DOF.", "", "## Between methods", "", CMP.markdown_table(table)]
        if ttable is not None:
            ttable.to_csv(oset.path("compare_truth.csv"), index=False)
            md += ["## Against the truth", "",
                   f"Truth: `{args.truth}`, "
                   + ("absolute angles" if rest is None else f"relative to its frame {rest}")
                   + "; `truth:marker` = the method's own definition on the true marker poses (in the series' "
                     "segment frame, zeroed as the engine zeroes it), `truth:bone` = the kinematic (bone) angles; "
                     "compare_truth.csv's `truth_series` names the truth each row used.", "",
                   CMP.conventions_markdown(CMP.series_names(CMP.wide_angles(angles)),
                                            CMP.series_names(CMP.wide_angles(truth)), conv), "",
                   CMP.markdown_table(ttable)]
        (oset.path("compare.md")).write_text("\n".join(md))
        if not args.no_plots:
            pd_ = oset.path("compare_plots")
            pd_.mkdir()
            wide = CMP.wide_angles(angles)
            twide = CMP.wide_angles(truth, wide.index.to_numpy()) if truth is not None else None
            names = CMP.series_names(wide)
            pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
            if truth is not None:
                pairs += [(a, b) for a in names for b in ("truth:marker", "truth:bone")]
            for a, b in pairs:
                pts = CMP.pair_points(angles, a, b, truth, wide, twide, conv)
                if any(len(v[0]) for v in pts.values()):
                    CMP.plot_bland_altman(pts, pd_ / f"ba_{_safe(a)}_vs_{_safe(b)}.png", f"Bland–Altman: {a} − {b}")
        for n in oset.notes:
            print(n)
        paths = oset.commit()
    if not args.quiet:
        print(CMP.markdown_table(table, ["all"] if not args.all_joints else None))
        if ttable is not None:
            print(CMP.markdown_table(ttable, ["all"] if not args.all_joints else None))
    for p in paths:
        print(f"wrote {p}")
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "compare", help="agreement between methods (Bland–Altman, RMS, r) of a processed session, and errors "
                        "against a truth",
        description="Per joint and DOF, for every pair of methods/variants in RESULT_DIR/angles.parquet: bias and "
                    "limits of agreement (Bland–Altman, ±1.96 SD), RMS difference, Pearson r, number of pairs; with "
                    "--truth the same against the truth (truth:marker: each series' own definition on the true marker poses, "
                    "in the segment frame and zero that RESULT_DIR/selection.json records; compare.md lists them "
                    "and says where it cannot know). Writes compare.csv, compare.md, compare_truth.csv (with "
                    "--truth) and compare_plots/ (Bland–Altman PNGs) into --out (default RESULT_DIR).")
    p.add_argument("result", type=Path, help="output folder of tensorhand process / angles (or an angles.parquet)")
    p.add_argument("--truth", type=Path, default=None,
                   help="truth_angles.parquet (tensorhand simulate), truth.npz (simulate or render-session) or a "
                        "folder holding one")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: RESULT_DIR)")
    p.add_argument("--truth-rest-frame", type=int_range(0), default=0,
                   help="the truth is taken relative to its value at this frame, as the engine's angles are "
                        "relative to rest (default 0: the simulated hand rests there)")
    p.add_argument("--truth-absolute", action="store_true",
                   help="compare with the absolute truth (for results of --zero absolute; automatic when "
                        "selection.json says so)")
    p.add_argument("--no-plots", action="store_true", help="no Bland–Altman PNGs")
    p.add_argument("--all-joints", action="store_true", help="print every joint's row (default: pooled rows)")
    p.add_argument("--quiet", action="store_true", help="print only the files written")
    p.set_defaults(func=run)
