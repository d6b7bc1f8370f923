"""orient_mat on rendered video: the paper's equal-weight mean vs the inverse-variance ``weighted`` mean.

    python experiments/orient_weighted_video.py              # the 3 cached seeds of accuracy_video.py

Reuses the sessions and ``process`` outputs that ``experiments/accuracy_video.py`` cached under ``--cache``
(``real_c5_f120_b200_k60_s<seed>/out_default``: its detections — corners resampled to the reference's frame
times — rig.json and sync.json). For each seed and each orient_mat variant it reruns the engine through the
user's command, ``tensorhand angles detections.npz --rig rig.json --variant orient_mat=<v>`` (everything else at
its defaults), into ``--work/s<seed>_<v>/``, and judges the angles with the same evaluation as the headline table
(:func:`tensorhand.testing.evaluate_video.evaluate_process_output`, against the bone and the marker-pose truth
relative to the true resting pose). Writes ``experiments/results/orient_weighted_video.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
LINKED = ("rig.json", "detections.npz", "sync.json", "board.json", "process_report.json")


def run_variant(src: Path, dst: Path, variant: str) -> None:
    dst.mkdir(parents=True, exist_ok=True)
    for name in LINKED:
        if (src / name).exists() and not (dst / name).exists():
            (dst / name).symlink_to(src / name)
    cmd = [sys.executable, "-m", "tensorhand", "angles", str(src / "detections.npz"), "--rig", str(src / "rig.json"),
           "--out", str(dst), "--no-csv", "--threads", "1", "--variant", f"orient_mat={variant}"]
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, text=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, default=Path("/work/renders/accuracy_video"))
    ap.add_argument("--work", type=Path, default=Path("/work/renders/h5"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--variants", nargs="+", default=["mean", "weighted"])
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    a = ap.parse_args(argv)
    from tensorhand.testing.evaluate_video import evaluate_process_output

    rows = []
    for seed in a.seeds:
        rd = a.cache / f"real_c5_f120_b200_k60_s{seed}"
        for v in a.variants:
            dst = a.work / f"s{seed}_{v}"
            run_variant(rd / "out_default", dst, v)
            ev = evaluate_process_output(dst, rd, 10.0)
            for r in ev["angles"]:
                if r["method"] in ("orient_mat", "fused") and r["truth"] in ("bone", "marker"):
                    rows.append({"seed": seed, "orient_mat_variant": v, **{k: r[k] for k in (
                        "method", "variant", "truth", "dof", "rmse_deg", "worst_bias_deg", "coverage")}})
            print(f"seed {seed} {v}: done", file=sys.stderr)
    table = []
    keys = sorted({(r["orient_mat_variant"], r["method"], r["variant"], r["truth"], r["dof"]) for r in rows})
    for k in keys:
        rs = [r for r in rows if (r["orient_mat_variant"], r["method"], r["variant"], r["truth"], r["dof"]) == k]
        if k[1] == "fused" and k[0] != a.variants[0]:
            continue  # fused does not depend on the orient_mat variant
        rm = [r["rmse_deg"] for r in rs if r["rmse_deg"] is not None]
        wb = [r["worst_bias_deg"] for r in rs if r["worst_bias_deg"] is not None]
        table.append({"method": k[1], "variant": k[2], "truth": k[3], "dof": k[4], "n_seeds": len(rs),
                      "rmse_deg": float(np.mean(rm)), "rmse_deg_max": float(np.max(rm)),
                      "rmse_per_seed": rm, "worst_bias_deg": float(max(wb, key=abs)),
                      "coverage": float(np.mean([r["coverage"] for r in rs]))})
    git = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout
    res = {"command": "python experiments/orient_weighted_video.py " + " ".join(sys.argv[1:] if argv is None else argv),
           "git_head": git.strip(), "seeds": a.seeds, "table": table, "rows": rows}
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "orient_weighted_video.json").write_text(json.dumps(res, indent=1))
    L = ["# orient_mat: equal-weight mean (paper) vs inverse-variance weighted mean, rendered video", "",
         f"Command: `{res['command']}` (code `{res['git_head']}`); seeds {a.seeds}, 5 cameras, 120 frames; the "
         "engine rerun by `tensorhand angles` on the cached `process` detections and rig.", "",
         "| truth | method | variant | dof | RMSE ° mean [max] | per seed | worst series bias ° | coverage % |",
         "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for t in table:
        L.append(f"| {t['truth']} | {t['method']} | {t['variant']} | {t['dof']} | {t['rmse_deg']:.2f} "
                 f"[{t['rmse_deg_max']:.2f}] | {' / '.join(f'{x:.2f}' for x in t['rmse_per_seed'])} | "
                 f"{t['worst_bias_deg']:.2f} | {100 * t['coverage']:.1f} |")
    (a.out / "orient_weighted_video.md").write_text("\n".join(L) + "\n")
    print("\n".join(L))
    return 0


if __name__ == "__main__":
    sys.exit(main())
