"""Accuracy of every method and variant against the simulator's ground truth.

Reproduces the README's accuracy table:

    python experiments/accuracy.py            # 3 right-hand seeds + 1 left-hand, 600 frames each
    python experiments/accuracy.py --frames 300 --seeds 0

Each run: simulated 5-camera session (9 mm markers ~250 mm away, 5120×2880,
0.3 px corner noise, 2 % drop-outs) and a simulated board video → board
intercalibration (SPEC §4.3–§4.4) → engine → RMSE against the truth of the
marker poses, for the paper's selection (Algorithms 1 + 2) and for an oracle
that picks, for every entry, the solution closer to the true rotation.
Writes experiments/results/accuracy.json and accuracy.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from tensorhand.testing.demo import run_accuracy
from tensorhand.io.outputs import write_json
from tensorhand.synth import SimConfig


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--left-seeds", type=int, nargs="*", default=[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    a = ap.parse_args(argv)
    runs = [("right", s) for s in a.seeds] + [("left", s) for s in a.left_seeds]
    reps = []
    for hand, seed in runs:
        rep = run_accuracy(SimConfig(n_frames=a.frames, handedness=hand, seed=seed), extrinsics="board",
                           device=a.device)
        reps.append(rep)
        o = next(r for r in rep["rmse"] if (r["method"], r["variant"], r["dof"]) == ("orient_mat", "mean", "flex_ext"))
        fu = next((r for r in rep["rmse"] if (r["method"], r["dof"]) == ("fused", "flex_ext")), None)
        print(f"{hand} hand, seed {seed}: orient_mat flex_ext RMSE {o['rmse_deg']:.2f} deg "
              f"(oracle {o['oracle_rmse_deg']:.2f})"
              + (f", fused {fu['rmse_deg']:.2f} deg" if fu else "")
              + f"; undecided {100 * rep['selection']['undecided_fraction']:.2f} %; "
              f"selection {100 * rep['selection']['accuracy']:.2f} % right", file=sys.stderr)
    keys = [(r["method"], r["variant"], r["dof"]) for r in reps[0]["rmse"]]
    table = []
    for k in keys:
        rows = [next(r for r in rep["rmse"] if (r["method"], r["variant"], r["dof"]) == k) for rep in reps]
        table.append({"method": k[0], "variant": k[1], "dof": k[2],
                      "rmse_deg": float(np.mean([r["rmse_deg"] for r in rows])),
                      "rmse_deg_max": float(np.max([r["rmse_deg"] for r in rows])),
                      "oracle_rmse_deg": float(np.mean([r["oracle_rmse_deg"] for r in rows])),
                      "p95_abs_deg": float(np.mean([r["p95_abs_deg"] for r in rows]))})
    sel = {k: float(np.mean([rep["selection"][k] for rep in reps])) for k in ("accuracy", "undecided_fraction")}
    sel["accuracy_min"] = float(min(rep["selection"]["accuracy"] for rep in reps))
    sel["undecided_fraction_max"] = float(max(rep["selection"]["undecided_fraction"] for rep in reps))
    ic = [e for rep in reps for e in rep["intercalibration"]["errors"].values()]
    lines = [
        f"Simulated 5-camera sessions ({a.frames} frames each; runs: "
        + ", ".join(f"{h} hand seed {s}" for h, s in runs) + "), extrinsics and marker sizes from a simulated "
        "board video. RMSE (deg) against the truth of the marker poses, relative to the resting pose; mean over "
        "runs (max in brackets). *Oracle*: the same engine with, for every entry, the solution closer to the "
        "true rotation. *fused*: one robust multi-view pose per segment from all corners of both markers "
        "(tensorhand.fused); its oracle column starts the fit from the oracle's solutions.",
        "",
        "| method | variant | DOF | RMSE (deg) | oracle RMSE (deg) | p95 abs error (deg) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for t in table:
        lines.append(f"| {t['method']} | {t['variant']} | {t['dof']} | {t['rmse_deg']:.2f} ({t['rmse_deg_max']:.2f}) "
                     f"| {t['oracle_rmse_deg']:.2f} | {t['p95_abs_deg']:.2f} |")
    lines += [
        "",
        f"Selection (Algorithms 1 + 2, then the fused-pose stage): undecided {100 * sel['undecided_fraction']:.2f} % of visible entries "
        f"(max {100 * sel['undecided_fraction_max']:.2f} %); on entries whose two solutions differ by more than "
        f"5 deg, {100 * sel['accuracy']:.2f} % (min {100 * sel['accuracy_min']:.2f} %) pick the solution closer to "
        "the truth.",
        f"Board intercalibration vs true extrinsics: rotation error max {max(e['rotation_deg'] for e in ic):.2f} deg, "
        f"translation error max {max(e['translation_mm'] for e in ic):.2f} mm, marker size "
        f"{min(e['marker_size_mm'] for e in ic):.2f}–{max(e['marker_size_mm'] for e in ic):.2f} mm (true 9.00).",
    ]
    md = "\n".join(lines) + "\n"
    a.out.mkdir(parents=True, exist_ok=True)
    write_json(a.out / "accuracy.json", {"runs": reps, "table": table, "selection": sel,
                                         "command": "python experiments/accuracy.py " + " ".join(argv or sys.argv[1:])})
    (a.out / "accuracy.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
