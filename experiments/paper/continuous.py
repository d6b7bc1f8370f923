"""Continuous movement of all joints (SPEC §6 row 6, the paper's Fig. 14 grid).

    python experiments/paper/continuous.py --session RENDERED_SESSION --out DIR

The rendered session's hand moves every joint (flexion–extension, abduction–adduction, the whole hand
through the volume); ``tensorhand process`` measured it from its videos (``out_paper``: ``--paper``, the
paper's pipeline; ``out_default``: the defaults). With :mod:`tensorhand.compare`: per joint the agreement
of the vector methods with orient-mat (RMS difference) and every method's RMS error against the bone
(kinematic) truth, split into 1-DOF joints (PIPJ, DIPJ, thumb IPJ) and the 2-DOF joints (finger MCPJ,
thumb TMCJ; thumb MPJ moves in flexion only in our model) where the paper's vector methods report the
full 3-D angle for both DOFs (only the sign differs, SPEC §4.6) and so mix them.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _paper_common as C  # noqa: E402

PAPER = ("all three methods agree except at 2-DOF joints (MCPJ, TMCJ, MPJ), where vector methods mix DOFs")


def joint_class(j: str) -> str:
    if j.endswith("MCPJ") or j == "thumb_TMCJ":
        return "2-DOF (MCPJ, TMCJ)"
    if j == "wrist":
        return "wrist"
    return "1-DOF (PIPJ, DIPJ, IPJ, thumb MPJ)"


def summarise(session: Path, out_name: str) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    from tensorhand import compare as CMP

    angles = CMP.load_angles(session / out_name / "angles.parquet")
    truth = CMP.relative_truth(CMP.load_truth(session / "truth.npz"), 0)
    tm = CMP.compare_methods(angles)
    tt = CMP.compare_truth(angles, truth)
    tm, tt = tm[tm.joint != "all"].copy(), tt[tt.joint != "all"].copy()
    tm["class"] = tm.joint.map(joint_class)
    tt["class"] = tt.joint.map(joint_class)
    # RMS pooled over a class's joints: sqrt(Σ n·rms² / Σ n)
    def pool(t, by):
        t = t[t.n > 0].assign(ss=lambda d: d.n * d.rms_deg ** 2)
        g = t.groupby(by, observed=True)[["ss", "n"]].sum()
        return np.sqrt(g.ss / g.n).rename("rms_deg").reset_index()
    vm = tm[tm.b == "orient_mat/mean"]
    return angles, pool(vm, ["class", "dof", "a"]), pool(tt[tt.b == "truth:bone"], ["class", "dof", "a"])


def pos_error_by_cameras(session: Path, out_name: str) -> dict:
    """RMS of pos/paper flexion − the pos truth on the true marker poses, per ``n_cameras`` of the value."""
    from tensorhand import compare as CMP

    a = pd.read_parquet(session / out_name / "angles.parquet")
    a = a[(a["method"].astype(str) == "pos") & (a["dof"].astype(str) == "flex_ext")].copy()
    a["joint"] = a["joint"].astype(str)
    t = CMP.relative_truth(CMP.load_truth(session / "truth.npz"), 0)
    t = t[(t["method"] == "pos") & (t["variant"] == "paper") & (t["dof"] == "flex_ext")]
    m = a.merge(t[["frame", "joint", "angle_deg"]], on=["frame", "joint"], suffixes=("", "_t"))
    m["e"] = m["angle_deg"] - m["angle_deg_t"]
    m = m[np.isfinite(m["e"])]
    return {int(k): {"rms_deg": float(np.sqrt((g["e"] ** 2).mean())), "n": int(len(g))}
            for k, g in m.groupby("n_cameras")}


def run(out: Path, session: Path) -> dict:
    from tensorhand import compare as CMP
    from tensorhand.video.plots import plot_joint_angles

    t0 = time.perf_counter()
    L = [f"Rendered session `{session.name}`: 5 cameras, 2560×1440, {len(np.load(session / 'truth.npz')['time_s'])} "
         "hand frames, every joint moving (random smooth flexion–extension and abduction–adduction within the "
         "model's ranges) and the hand moving ±20 mm / ±15°; measured by `tensorhand process` from the videos. "
         "RMS over frames × joints of a class (degrees): vector method − orient-mat, and method − bone truth "
         "(relative to the resting frame).", ""]
    pngs = []
    res = {}
    for name in ("out_paper", "out_default"):
        if not (session / name / "angles.parquet").is_file():
            continue
        angles, vm, vt = summarise(session, name)
        res[name] = {"vs_orient_mat": vm.to_dict("records"), "vs_bone": vt.to_dict("records")}
        L += [f"### `{name}`", "", "| joint class | dof | " + " | ".join(
            f"{a} − orient-mat" for a in ("pos/paper", "orient_x/paper")) + " | " + " | ".join(
            f"{a} − bone" for a in sorted(set(vt.a), key=lambda s: ("pos", "orient_x", "orient_mat", "fused").index(
                s.split("/")[0]))) + " |"]
        meths = sorted(set(vt.a), key=lambda s: ("pos", "orient_x", "orient_mat", "fused").index(s.split("/")[0]))
        L.append("| --- | --- | " + " | ".join("---" for _ in range(2 + len(meths))) + " |")
        for cls in ("1-DOF (PIPJ, DIPJ, IPJ, thumb MPJ)", "2-DOF (MCPJ, TMCJ)", "wrist"):
            for dof in ("flex_ext", "rad_uln"):
                a = vm[(vm["class"] == cls) & (vm.dof == dof)].set_index("a").rms_deg
                b = vt[(vt["class"] == cls) & (vt.dof == dof)].set_index("a").rms_deg
                if a.empty and b.empty:
                    continue
                L.append(f"| {cls} | {dof} | " + " | ".join(C.fmt(a.get(k, np.nan)) for k in
                                                            ("pos/paper", "orient_x/paper")) + " | "
                         + " | ".join(C.fmt(b.get(k, np.nan)) for k in meths) + " |")
        by = pos_error_by_cameras(session, name)
        res[name]["pos_by_cameras"] = by
        L += ["", "pos/paper flexion − its own definition on the true marker poses, by the fewest cameras behind a "
              "value (`n_cameras`): " + ", ".join(f"{k} camera(s) RMS {C.fmt(v['rms_deg'])}° (n {v['n']})"
                                                 for k, v in by.items()) + ".", ""]
        if name == "out_paper" or not pngs:
            truth = CMP.relative_truth(CMP.load_truth(session / "truth.npz"), 0)
            tb = truth[(truth.method == "kinematic")]
            for dof in ("flex_ext", "rad_uln"):
                p = out / f"continuous_{name}_{dof}.png"
                plot_joint_angles(angles, p, dof=dof, truth=tb[tb.dof == dof], dpi=55,
                                  title=f"{name}: joint angles ({dof}), methods and bone truth (dashed)")
                pngs.append(p)
    C.write_json(out / "continuous.json", res)
    L += [f"![continuous {p.stem}]({p.name})" for p in pngs] + [""]
    return {"title": "Continuous movement (Fig. 14 grid)", "markdown": "\n".join(L) + "\n", "png": pngs[0] if pngs
            else None, "pngs": pngs, "rows": res, "wall_s": time.perf_counter() - t0}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--session", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    res = run(a.out, a.session)
    print(C.write_section(res, a.out, 'continuous', 'continuous'))
