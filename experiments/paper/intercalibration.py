"""Intercalibration residuals, 5 cameras (SPEC §6 row 4, the paper's Table 2 layout).

    python experiments/paper/intercalibration.py --session RENDERED_SESSION --out DIR

Reads the board stage of ``tensorhand process`` runs on a rendered session (``board_report.json``: per
camera the residuals of the board markers' positions and orientations mapped into the reference camera,
Eq. 1–2, against the reference camera's own, mean and SD over all shared (marker, frame) observations) —
``out_paper`` (``--paper``: closed-form Kabsch, the paper's method) and ``out_default`` (board bundle
adjustment where it helps) — and, because the session is rendered, each camera's *true* registration
error (rotation, translation of ``rig.json`` against the renderer's rig).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _paper_common as C  # noqa: E402

PAPER = "2.7–7.6 mm, 1.8–2.9° mean"


def camera_rows(session: Path, out_name: str) -> list[dict]:
    from tensorhand.testing.evaluate_video import _load_rig_arrays, rig_errors

    out = session / out_name
    rep = json.loads((out / "board_report.json").read_text())
    names = list(rep["cameras"])
    with np.load(session / "truth.npz") as z:
        Rt, Tt = z["R_to_ref"], z["T_to_ref"]
    R, T, size = _load_rig_arrays(out / "rig.json", names)
    err = rig_errors(R, T, size, Rt, Tt, 9.0)
    rows = []
    for j, n in enumerate(names):
        c = rep["cameras"][n]
        r = c.get("residuals") or {}
        rows.append({"run": out_name, "camera": n, "reference": r == {}, "path": "→".join(c.get("path") or []),
                     "n": r.get("n"), "mean_mm": r.get("mean_mm"), "sd_mm": r.get("sd_mm"),
                     "mean_deg": r.get("mean_deg"), "sd_deg": r.get("sd_deg"),
                     "true_rot_deg": float(err["rot_deg"][j]), "true_trans_mm": float(err["trans_mm"][j]),
                     "size_mm": float(size[j]), "rig_used": rep.get("rig_used")})
    return rows


def run(out: Path, session: Path) -> dict:
    t0 = time.perf_counter()
    rows = []
    for name in ("out_paper", "out_default"):
        if (session / name / "board_report.json").is_file():
            rows += camera_rows(session, name)
    png = _plot(rows, C.png_path(out, "intercalibration"))
    C.write_json(out / "intercalibration.json", {"rows": rows, "session": str(session)})
    L = [f"Rendered session `{session.name}` (5 cameras on a ±70° semicircle at 250 mm, 2560×1440, board video of "
         "200 frames); residuals from each run's `board_report.json`, true errors from the renderer's rig.", "",
         "| run (rig) | camera | path | n obs | position residual mm mean ± SD | orientation residual ° mean ± SD | "
         "true rotation error ° | true translation error mm |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        if r["reference"]:
            L.append(f"| {r['run']} ({r['rig_used']}) | {r['camera']} | reference | – | – | – | 0 | 0 |")
            continue
        L.append(f"| {r['run']} ({r['rig_used']}) | {r['camera']} | {r['path']} | {r['n']} | {C.fmt(r['mean_mm'])} ± "
                 f"{C.fmt(r['sd_mm'])} | {C.fmt(r['mean_deg'])} ± {C.fmt(r['sd_deg'])} | {C.fmt(r['true_rot_deg'], 3)} | "
                 f"{C.fmt(r['true_trans_mm'], 2)} |")
    pp = [r for r in rows if r["run"] == "out_paper" and not r["reference"]]
    if pp:
        L += ["", f"Paper: {PAPER}. Ours (`--paper`, closed form): {C.fmt(min(r['mean_mm'] for r in pp))}–"
              f"{C.fmt(max(r['mean_mm'] for r in pp))} mm, {C.fmt(min(r['mean_deg'] for r in pp))}–"
              f"{C.fmt(max(r['mean_deg'] for r in pp))}° mean."]
    L += ["", f"![intercalibration]({png.name})", ""]
    return {"title": "Intercalibration residuals (5 cameras)", "markdown": "\n".join(L) + "\n", "png": png,
            "rows": rows, "wall_s": time.perf_counter() - t0}


def _plot(rows, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.5, 3.0), layout="constrained")
    axs = fig.subplots(1, 2)
    runs = list(dict.fromkeys(r["run"] for r in rows))
    for k, run in enumerate(runs):
        rr = [r for r in rows if r["run"] == run and not r["reference"]]
        x = np.arange(len(rr)) + 0.38 * k
        axs[0].bar(x, [r["mean_mm"] for r in rr], 0.36, yerr=[r["sd_mm"] for r in rr], capsize=2, label=run)
        axs[1].bar(x, [r["mean_deg"] for r in rr], 0.36, yerr=[r["sd_deg"] for r in rr], capsize=2, label=run)
        for ax in axs:
            ax.set_xticks(np.arange(len(rr)) + 0.19, [r["camera"] for r in rr], fontsize=7)
    axs[0].axhspan(2.7, 7.6, color="grey", alpha=0.2, label="paper (means)")
    axs[1].axhspan(1.8, 2.9, color="grey", alpha=0.2, label="paper (means)")
    axs[0].set_ylabel("position residual (mm)", fontsize=8)
    axs[1].set_ylabel("orientation residual (deg)", fontsize=8)
    for ax in axs:
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=6)
    fig.suptitle("Intercalibration residuals per camera (mean ± SD)", fontsize=9)
    return C.save_fig(fig, path)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    res = run(a.out, a.session)
    print(C.write_section(res, a.out, 'intercalibration', 'intercalibration'))
