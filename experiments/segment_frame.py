"""Fused segment frame, proximal marker vs midpoint of both markers, on the cached rendered sessions (issue 9).

For each cached session of ``experiments/accuracy_video.py`` (``--work``, default /work/renders/accuracy_video),
the engine reruns on the saved detections and rig of its ``out_default`` run (``tensorhand angles DET --rig RIG
--out … --segment-frame F``, nothing re-rendered or re-detected), once per segment frame, into ``--runs``; each
output is judged by :func:`tensorhand.testing.evaluate_video.evaluate_process_output` against the renderer's
truth (bones; the method's own definition on the true marker poses; and the floor: that definition on the
true poses against the bones). Writes ``experiments/results/segment_frame.json`` and ``.md``.

A second table repeats the floor over ``--draws`` fresh draws of the markers' mounting rotations (the
renderer's distribution: ``SimConfig.mounting_rot_deg`` RMS, independent per marker) on each session's true
bone trajectories: how often and by how much the midpoint frame beats the proximal one when only the mounting
draw changes (the three rendered sessions are three draws).

    python experiments/segment_frame.py            # 3 seeds x 2 frames, ~10 s per engine run; 200 draws
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FRAMES = ("proximal", "midpoint")
METHODS = ("fused", "orient_mat")


def run_angles(src: Path, out: Path, frame: str, threads: int) -> None:
    if out.exists():
        shutil.rmtree(out)
    cmd = [sys.executable, "-m", "tensorhand", "angles", str(src / "detections.npz"), "--rig", str(src / "rig.json"),
           "--out", str(out), "--segment-frame", frame, "--no-csv", "--threads", str(threads)]
    subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, text=True)


def mounting_draws(rd: Path, draws: int, seed: int = 0) -> dict:
    """Floors (fused definition on true marker poses vs the bones) of proximal and midpoint frames over fresh
    mounting draws on the session's true bone trajectories: per DOF the RMSE (D, 2) arrays."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    from tensorhand.layout import load_layout
    from tensorhand.testing.evaluate import rest_relative_truth
    from tensorhand.testing.evaluate_video import relative_truth, true_segment_frames

    with np.load(rd / "truth.npz") as z:
        truth = {k: z[k] for k in z.files}
    sc = json.loads((rd / "truth_render.json").read_text())["sim_config"]
    layout = load_layout(sc.get("layout") or f"{sc.get('handedness', 'right')}_hand")
    if layout.handedness != "right":
        raise SystemExit("mounting_draws: right-hand sessions only (mounting applies before the mirror)")
    idx = layout.indices([int(m) for m in truth["marker_ids"]])
    sp, sd = np.asarray(idx.seg_prox), np.asarray(idx.seg_dist)
    Rb = np.asarray(truth["R_segment"], np.float64)  # (F, S, 3, 3) bone frames
    bone = relative_truth(truth["joint_angles_kinematic"])
    rms_deg = float(sc.get("mounting_rot_deg", 2.0))
    rng = np.random.default_rng(seed)
    out = np.zeros((draws, 2, 3))
    R = np.array(truth["R_marker"], np.float64)
    for k in range(draws):  # an experiment's repetitions, not a hot path
        rv = rng.normal(0.0, np.deg2rad(rms_deg) / np.sqrt(3.0), (2, len(sp), 3))
        Mp, Md = (Rotation.from_rotvec(v).as_matrix() for v in rv)
        R[:, sp], R[:, sd] = Rb @ Mp, Rb @ Md
        for i, f in enumerate(FRAMES):
            t = rest_relative_truth({**truth, "R_marker": true_segment_frames(R, sp, sd, f)}, layout, None)
            out[k, i] = np.sqrt(np.nanmean((t - bone) ** 2, axis=(0, 1)))
    return {"mounting_rot_deg": rms_deg, "draws": draws, "rmse": out.tolist()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("/work/renders/accuracy_video"))
    ap.add_argument("--runs", type=Path, default=Path("/work/renders/h7"), help="engine outputs (outside the repo)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--reuse", action="store_true", help="evaluate existing engine outputs in --runs")
    ap.add_argument("--draws", type=int, default=200, help="mounting draws per session (0: skip)")
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    a = ap.parse_args(argv)
    from tensorhand.testing.evaluate_video import evaluate_process_output

    sessions = sorted(p for p in a.work.glob("real_*") if (p / "READY").exists() and (p / "out_default").exists())
    rows = []
    for rd in sessions:
        seed = rd.name.rsplit("_s", 1)[-1]
        for f in FRAMES:
            out = a.runs / f"{rd.name}_{f}"
            if not (a.reuse and (out / "angles.parquet").exists()):
                run_angles(rd / "out_default", out, f, a.threads)
            ev = evaluate_process_output(out, rd)
            for r in ev["angles"]:
                if r["method"] in METHODS:
                    rows.append({"session": rd.name, "seed": seed, "segment_frame": f, **{
                        k: r[k] for k in ("method", "variant", "truth", "dof", "rmse_deg", "worst_bias_deg",
                                          "worst_bias_series", "coverage")}})
            print(f"{rd.name} {f}: done", file=sys.stderr)
    mc = {rd.name.rsplit("_s", 1)[-1]: mounting_draws(rd, a.draws, seed=i) for i, rd in enumerate(sessions)} \
        if a.draws > 0 else {}
    res = {"command": "python experiments/segment_frame.py " + " ".join(sys.argv[1:] if argv is None else argv),
           "git_head": subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                      text=True).stdout.strip(), "rows": rows, "mounting_draws": mc}
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "segment_frame.json").write_text(json.dumps(res, indent=1))
    (a.out / "segment_frame.md").write_text(markdown(res))
    print(markdown(res))
    return 0


def _f(x) -> str:
    return "–" if x is None else f"{x:.2f}"


def markdown(res: dict) -> str:
    rows = res["rows"]
    seeds = sorted({r["seed"] for r in rows})
    L = ["# Fused segment frame: proximal marker (SPEC §2) vs midpoint of both markers", "",
         f"Command: `{res['command']}` (code `{res['git_head']}`). Engine rerun with `tensorhand angles` on each "
         "cached session's `out_default` detections and rig; truth from the renderer. RMSE ° per seed "
         f"({', '.join(seeds)}), then the mean; worst bias: the largest |mean error| of one joint series over the "
         "seeds (signed). `marker`: against the method's own definition on the true marker poses; `floor`: that "
         "definition on the true poses against the bones.", ""]
    for method in METHODS:
        for truth in ("bone", "marker", "bone_floor"):
            var = sorted({r["variant"] for r in rows if r["method"] == method})
            L += [f"## {method} ({', '.join(var)}) vs {truth}", "", "| dof | segment frame | " + " | ".join(f"seed {s}" for s in seeds)
                  + " | mean | worst bias ° (series) |", "| --- | --- | " + " | ".join("---" for _ in seeds)
                  + " | --- | --- |"]
            for dof in ("flex_ext", "rad_uln", "self_rot"):
                for f in FRAMES:
                    sel = [r for r in rows if r["method"] == method and r["truth"] == truth and r["dof"] == dof
                           and r["segment_frame"] == f]
                    if not sel:
                        continue
                    by = {r["seed"]: r for r in sel}
                    v = [by[s]["rmse_deg"] for s in seeds if s in by and by[s]["rmse_deg"] is not None]
                    wb = max((r for r in sel if r["worst_bias_deg"] is not None), key=lambda r: abs(r["worst_bias_deg"]),
                             default=None)
                    L.append(f"| {dof} | {f} | " + " | ".join(_f(by[s]["rmse_deg"]) if s in by else "–" for s in seeds)
                             + f" | {_f(sum(v) / len(v) if v else None)} | "
                             + (f"{_f(wb['worst_bias_deg'])} ({wb['worst_bias_series']}, seed {wb['seed']})" if wb
                                else "–") + " |")
            L.append("")
    mc = res.get("mounting_draws") or {}
    if mc:
        import numpy as np

        L += ["## Floor over fresh mounting draws (true bone trajectories of each session)", "",
              "| session seed | draws | dof | proximal RMSE ° mean [p90] | midpoint RMSE ° mean [p90] | "
              "midpoint better in % of draws | mean change ° |", "| --- | --- | --- | --- | --- | --- | --- |"]
        for s, m in mc.items():
            x = np.asarray(m["rmse"])  # (D, 2, 3)
            for di, dof in enumerate(("flex_ext", "rad_uln", "self_rot")):
                p, q = x[:, 0, di], x[:, 1, di]
                L.append(f"| {s} | {m['draws']} | {dof} | {p.mean():.2f} [{np.percentile(p, 90):.2f}] | "
                         f"{q.mean():.2f} [{np.percentile(q, 90):.2f}] | {100 * (q < p).mean():.0f} | "
                         f"{(q - p).mean():+.2f} |")
        L.append("")
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    sys.exit(main())
