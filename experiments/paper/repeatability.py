"""Repeatability vs marker size (SPEC §6 row 1): one camera, 7 marker sizes, static positions.

    python experiments/paper/repeatability.py --out DIR [--quick]

A straight two-segment object (two markers per segment, joint angle 0°) is rendered at each static
position of the paper's 500 × 200 × 100 mm envelope (27 grid points, 3 frames each with fresh sensor
noise; quick: 2 points, 1 frame), detected and solved through the package (experiments/paper/_paper_common.py).
The measured joint angle — the unsigned angle between the two segment vectors (pos: marker positions;
orient-x: proximal markers' x-axes), plus orient-mat's flexion — is the error, since the truth is 0°:
we report its mean and SD over positions × frames, as the paper reports mean and SD of its repeated
measurements.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _paper_common as C  # noqa: E402

PAPER = {"orient_x": "mean 2.51–2.99°, SD 0.60–1.13°", "pos": "mean 4.45–19.43°, SD 2.64–13.11°"}
METHODS = ("pos", "orient_x", "orient_mat")


def run(out: Path, quick: bool = False, sizes=None, reuse: bool = False) -> dict:
    """Measure (or, with ``reuse``, read the rows of an earlier run with the same set-up from
    ``out/repeatability.json``), then write the figure and the section."""
    t0 = time.perf_counter()
    sizes = sizes or ((5.0, 9.0) if quick else C.SIZES_MM)
    frames = 1 if quick else 3
    pos = C.envelope_positions(quick)
    rows = C.reuse_rows(out / "repeatability.json", reuse, sizes=list(sizes), frames=frames, n_positions=len(pos))
    todo = sizes if rows is None else ()
    rows = [] if rows is None else rows
    rows += C.size_rows(todo, 0.0, pos, frames, 1, METHODS, value=np.abs)
    png = _plot(rows, C.png_path(out, "repeatability"))
    md = _markdown(rows, len(pos), frames, png)
    C.write_json(out / "repeatability.json", {"rows": rows, "positions": pos, "frames": frames, "sizes": list(sizes),
                                        "n_positions": len(pos)})
    return {"title": "Repeatability vs marker size (one camera)", "markdown": md, "png": png,
            "rows": rows, "wall_s": time.perf_counter() - t0}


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
        ax.axhspan(2.51, 2.99, color="tab:orange", alpha=0.15, label="paper orient-x mean")
        ax.axhspan(4.45, 19.43, color="tab:blue", alpha=0.08, label="paper pos mean")
        ax.set_xlabel("marker size (mm)", fontsize=8)
        ax.set_ylabel("|angle| at a straight joint (deg)", fontsize=8)
        ax.set_yscale("log")
        ax.tick_params(labelsize=7)
    axs[0].legend(fontsize=6)
    fig.suptitle("Repeatability: one camera, static positions (truth 0°)", fontsize=9)
    return C.save_fig(fig, path)


def _markdown(rows, n_pos, frames, png: Path) -> str:
    L = [f"One camera (5K, f = {C.PAPER_F:.0f} px, the paper's wide lens), {n_pos} static positions × {frames} "
         "frames per size. Angle of a straight joint (truth 0°): mean ± SD of |angle| over positions × frames. "
         "Automatic = the IPPE solution with the lower reprojection error; oracle = the solution nearer the true "
         "normal (the paper chose by hand in single-camera views).", "",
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
          "", f"Paper: orient-x {PAPER['orient_x']}; pos {PAPER['pos']} (over its 7 sizes).", "",
          f"![repeatability]({png.name})", ""]
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    res = run(a.out, a.quick)
    print(C.write_section(res, a.out, 'repeatability', 'repeatability'))
