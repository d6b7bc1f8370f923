"""Accuracy of a 90° angle between two marker sets (SPEC §6 row 2), per marker size.

    python experiments/paper/accuracy90.py --out DIR [--quick]

The two-segment object of repeatability.py with its second segment on a face at 90° (two faces of a
block, each seen at ~45°), at the same static positions (27; quick 2) × 3 frames (quick 1), rendered,
detected and solved through the package (experiments/paper/_paper_common.py). The measured angle between the
two marker sets: pos and orient-x (the unsigned angle between segment vectors), orient-mat (flexion β of
R_Aᵀ R_B); truth 90°.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _paper_common as C  # noqa: E402

PAPER = "orient-x 90.20–92.92° (SD 1.26–2.36°); pos much worse"
METHODS = ("pos", "orient_x", "orient_mat")


def run(out: Path, quick: bool = False, sizes=None, reuse: bool = False) -> dict:
    """Measure (or, with ``reuse``, read the rows of an earlier run with the same set-up from
    ``out/accuracy90.json``), then write the figure and the section."""
    t0 = time.perf_counter()
    sizes = sizes or ((5.0, 9.0) if quick else C.SIZES_MM)
    frames = 1 if quick else 3
    pos = C.envelope_positions(quick)
    rows = C.reuse_rows(out / "accuracy90.json", reuse, sizes=list(sizes), frames=frames, n_positions=len(pos))
    todo = sizes if rows is None else ()
    rows = [] if rows is None else rows
    rows += C.size_rows(todo, 90.0, pos, frames, 2, METHODS)
    png = _plot(rows, C.png_path(out, "accuracy90"))
    C.write_json(out / "accuracy90.json", {"rows": rows, "positions": pos, "frames": frames, "sizes": list(sizes),
                                        "n_positions": len(pos)})
    return {"title": "Accuracy of a 90° angle between two marker sets", "markdown": _markdown(rows, len(pos), frames, png),
            "png": png, "rows": rows, "wall_s": time.perf_counter() - t0}


def _plot(rows, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.5, 3.2), layout="constrained")
    axs = fig.subplots(1, 2)
    s = [r["size_mm"] for r in rows]
    for m, c in zip(METHODS, ("tab:blue", "tab:orange", "tab:green")):
        for ax, sel, title in ((axs[0], "", "automatic choice (u = 0)"), (axs[1], "_oracle", "manual choice (oracle)")):
            mu = np.array([r[m + sel][0] for r in rows])
            sd = np.array([r[m + sel][1] for r in rows])
            ax.errorbar(s, mu, yerr=sd, color=c, marker="o", ms=3, capsize=2, label=m)
            ax.set_title(title, fontsize=8)
    for ax in axs:
        ax.axhline(90, color="k", lw=0.8)
        ax.axhspan(90.20, 92.92, color="tab:orange", alpha=0.15, label="paper orient-x")
        ax.set_xlabel("marker size (mm)", fontsize=8)
        ax.set_ylabel("measured angle (deg)", fontsize=8)
        ax.tick_params(labelsize=7)
    axs[0].legend(fontsize=6)
    fig.suptitle("90° between two marker sets, one camera", fontsize=9)
    return C.save_fig(fig, path)


def _markdown(rows, n_pos, frames, png: Path) -> str:
    L = [f"One camera (5K, f = {C.PAPER_F:.0f} px), {n_pos} static positions × {frames} frames per size; truth "
         "90°. Mean ± SD of the measured angle over positions × frames; automatic and oracle choice as in the "
         "repeatability section.", "",
         "| size mm | detected % | pos auto | orient-x auto | orient-mat auto | pos oracle | orient-x oracle | "
         "orient-mat oracle |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        cells = [f"{C.fmt(r[k][0])} ± {C.fmt(r[k][1])}" for k in
                 ("pos", "orient_x", "orient_mat", "pos_oracle", "orient_x_oracle", "orient_mat_oracle")]
        L.append(f"| {r['size_mm']:g} | {100 * r['detected']:.0f} | " + " | ".join(cells) + " |")
    L += ["", "Detected %: frames with all four markers found. At 11–17 mm the object (8 marker sides long) reaches past "
          "the 5K frame at the envelope's near lateral positions (x = ±250 mm at 200 mm depth; for 17 mm the outer "
          "marker of 6 of the 27 positions lies outside the frame), and the smallest markers are missed at some "
          "positions; angles are over the frames where all four were found.",
          "", f"Paper: {PAPER}.", "", f"![accuracy90]({png.name})", ""]
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    res = run(a.out, a.quick)
    print(C.write_section(res, a.out, 'accuracy90', 'accuracy90'))
