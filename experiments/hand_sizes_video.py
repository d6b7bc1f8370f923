"""Marker sizes from the hand session vs from the board, on rendered video: sizes against the truth and the angles.

    python experiments/hand_sizes_video.py              # the 3 cached seeds of accuracy_video.py

Reuses the sessions and ``process`` outputs cached by ``experiments/accuracy_video.py`` under ``--cache``
(``real_c5_f120_b200_k60_s<seed>/out_default``: its hand detections and the board-refined rig.json, whose sizes
come from the board bundle adjustment). Per seed: :func:`tensorhand.pipeline.board_refine.hand_marker_sizes`
on those detections and that rig (what ``process`` now does before the engine) writes ``rig.json`` with the hand
sizes under ``--work/s<seed>_<config>/``; the engine runs through the user's command (``tensorhand angles
detections.npz --rig …``, defaults) on the board-size rig and on the hand-size rig; both are judged by
:func:`tensorhand.testing.evaluate_video.evaluate_process_output` (sizes vs the printed 9 mm, the rendered truth;
angles of every method vs the bone and marker truth). Writes ``experiments/results/hand_sizes_video.json/.md``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, default=Path("/work/renders/accuracy_video"))
    ap.add_argument("--work", type=Path, default=Path("/work/renders/h5/sizes"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    ap.add_argument("--code", default=None, help="code label for the results (default: git HEAD)")
    a = ap.parse_args(argv)
    from tensorhand.io import load_detections, load_rig, save_rig
    from tensorhand.pipeline.board_refine import hand_marker_sizes
    from tensorhand.testing.evaluate_video import evaluate_process_output

    runs = []
    for seed in a.seeds:
        rd = a.cache / f"real_c5_f120_b200_k60_s{seed}"
        src = rd / "out_default"
        rig_b = load_rig(src / "rig.json")
        rig_h, rep = hand_marker_sizes(load_detections(src / "detections.npz"), rig_b)
        for cfg, rig in (("board", rig_b), ("hand", rig_h)):
            dst = a.work / f"s{seed}_{cfg}"
            dst.mkdir(parents=True, exist_ok=True)
            save_rig(dst / "rig.json", rig)
            for name in ("detections.npz", "sync.json", "board.json"):
                if (src / name).exists() and not (dst / name).exists():
                    (dst / name).symlink_to(src / name)
            subprocess.run([sys.executable, "-m", "tensorhand", "angles", str(src / "detections.npz"), "--rig",
                            str(dst / "rig.json"), "--out", str(dst), "--no-csv", "--threads", "1"],
                           cwd=ROOT, check=True, capture_output=True, text=True)
            ev = evaluate_process_output(dst, rd, 10.0)
            runs.append({"seed": seed, "config": cfg, "sizes_report": rep if cfg == "hand" else None,
                         "rig": ev["rig"], "angles": [r for r in ev["angles"] if r["truth"] in ("bone", "marker")]})
            print(f"seed {seed} {cfg}: done", file=sys.stderr)
    sizes = {}
    for cfg in ("board", "hand"):
        cams = [c for r in runs if r["config"] == cfg for c in r["rig"].values()]
        e = [100 * c["size_rel_err"] for c in cams]
        sizes[cfg] = {"size_mm_min": float(min(c["size_mm"] for c in cams)),
                      "size_mm_max": float(max(c["size_mm"] for c in cams)),
                      "max_abs_err_pct": float(max(abs(x) for x in e)),
                      "per_camera_err_pct": {f"s{r['seed']}/{n}": 100 * c["size_rel_err"]
                                             for r in runs if r["config"] == cfg for n, c in r["rig"].items()}}
    table = []
    keys = sorted({(r2["method"], r2["variant"], r2["truth"], r2["dof"]) for r in runs for r2 in r["angles"]})
    for k in keys:
        row = {"method": k[0], "variant": k[1], "truth": k[2], "dof": k[3]}
        for cfg in ("board", "hand"):
            rs = [x for r in runs if r["config"] == cfg for x in r["angles"]
                  if (x["method"], x["variant"], x["truth"], x["dof"]) == k and x["rmse_deg"] is not None]
            if rs:
                row[cfg] = {"rmse_deg": float(np.mean([x["rmse_deg"] for x in rs])),
                            "rmse_deg_max": float(np.max([x["rmse_deg"] for x in rs])),
                            "worst_bias_deg": float(max((x["worst_bias_deg"] for x in rs), key=abs))}
        table.append(row)
    code = a.code or subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                    text=True).stdout.strip()
    res = {"command": "python experiments/hand_sizes_video.py " + " ".join(sys.argv[1:] if argv is None else argv),
           "code": code, "seeds": a.seeds, "sizes": sizes, "angles": table, "runs": runs}
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "hand_sizes_video.json").write_text(json.dumps(res, indent=1))
    L = ["# Marker sizes from the hand session vs the board bundle adjustment, rendered video", "",
         f"Command: `{res['command']}` (code `{code}`); seeds {a.seeds}, 5 cameras, 120 hand frames; the engine "
         "rerun by `tensorhand angles` on the cached `process` detections with each rig.", "",
         "## Marker sizes against the printed 9 mm (all cameras of all seeds)", "",
         "| sizes from | min – max mm | max error % |", "| --- | --- | --- |"]
    for cfg, s in sizes.items():
        L.append(f"| {cfg} | {s['size_mm_min']:.3f} – {s['size_mm_max']:.3f} | {s['max_abs_err_pct']:.2f} |")
    L += ["", "Per camera (error %): " + "; ".join(
        f"{k} {sizes['board']['per_camera_err_pct'][k]:+.2f} → {sizes['hand']['per_camera_err_pct'][k]:+.2f}"
        for k in sizes["board"]["per_camera_err_pct"]), "",
          "## Angles (RMSE ° mean over seeds [worst seed]; worst series bias °)", "",
          "| truth | method | variant | dof | board sizes | hand sizes |", "| --- | --- | --- | --- | --- | --- |"]
    for r in table:
        cell = [f"{r[c]['rmse_deg']:.2f} [{r[c]['rmse_deg_max']:.2f}]; {r[c]['worst_bias_deg']:+.2f}" if c in r
                else "–" for c in ("board", "hand")]
        L.append(f"| {r['truth']} | {r['method']} | {r['variant']} | {r['dof']} | {cell[0]} | {cell[1]} |")
    (a.out / "hand_sizes_video.md").write_text("\n".join(L) + "\n")
    print("\n".join(L))
    return 0


if __name__ == "__main__":
    sys.exit(main())
