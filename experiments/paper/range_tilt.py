"""Measurable range of one camera vs marker tilt (SPEC §6 row 3).

    python experiments/paper/range_tilt.py --out DIR [--quick]

One marker 250 mm in front of the paper's camera (on the optical axis), tilted about its own y axis
(and, separately, its x axis) from −88° to +88° in 4° steps, 3 frames per tilt (quick: 12° steps, 1
frame), rendered, detected (the process command's detector) and solved; the lower-reprojection IPPE
solution's normal is compared with the true normal. The measurable range is the tilt span over which the
marker is detected in every frame with a normal error below 10° (the oracle choice's error: the solution
ambiguity is a selection question, treated by the multi-camera algorithms), from the negative to the
positive limit.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _paper_common as C  # noqa: E402

PAPER = "about 130–145°"
MAX_ERR_DEG = 10.0


def measure(size_mm: float, tilts: np.ndarray, axis: str, frames: int, seed: int = 3) -> dict:
    rend = C.StaticRenderer(size_mm, [7], seed=seed)
    tvec = np.array([0.0, 0.0, 250.0])
    Rl = C.look_rotation(tvec[None])[0]
    rot = C.rot_y if axis == "y" else C.rot_x
    Rt = np.einsum("ij,njk->nik", Rl, rot(tilts))  # (T, 3, 3)
    corners = np.stack([np.stack([rend.render_detect(Rt[i][None], tvec[None])[0] for _ in range(frames)])
                        for i in range(len(tilts))])  # (T, N, 4, 2)
    T = len(tilts)
    R, t, _ = C.solve_poses(corners.reshape(T * frames, 1, 4, 2), size_mm)
    Rtrue = np.repeat(Rt, frames, 0)[:, None]
    err = {}
    for name, u in (("auto", np.zeros((T * frames, 1), np.int64)), ("oracle", C.oracle_u(R, Rtrue))):
        Rs, _ = C.pick(R, t, u)
        err[name] = C.vec_angle_deg(Rs[:, 0, :, 2], Rtrue[:, 0, :, 2]).reshape(T, frames)
    det = np.isfinite(corners).all((-1, -2))
    return {"detected": det, "err_auto": err["auto"], "err_oracle": err["oracle"]}


def measurable_range(tilts: np.ndarray, ok: np.ndarray) -> tuple[float, float]:
    """The contiguous span of tilts around 0 where ``ok`` holds: (low, high) degrees (NaN if 0 fails)."""
    i0 = int(np.argmin(np.abs(tilts)))
    if not ok[i0]:
        return float("nan"), float("nan")
    lo = i0
    while lo > 0 and ok[lo - 1]:
        lo -= 1
    hi = i0
    while hi < len(tilts) - 1 and ok[hi + 1]:
        hi += 1
    return float(tilts[lo]), float(tilts[hi])


def _reuse(path: Path, tilts: np.ndarray, frames: int, sizes) -> dict | None:
    """Per-(size, axis) measurements of an earlier run with the same tilts, frames and sizes."""
    import json

    if not path.is_file():
        return None
    d = json.loads(path.read_text())
    keys = [f"{s:g}_{a}" for s in sizes for a in ("y", "x")]
    if not np.array_equal(np.asarray(d.get("tilts_deg")), tilts) or any(k not in d for k in keys):
        return None
    res = {k: {kk: np.asarray(vv, float) for kk, vv in d[k].items()} for k in keys}
    if any(v["detected"].shape != (len(tilts), frames) for v in res.values()):
        return None
    for v in res.values():
        v["detected"] = v["detected"].astype(bool)
    return res


def run(out: Path, quick: bool = False, reuse: bool = False) -> dict:
    """Measure (or, with ``reuse``, read an earlier run's measurements from ``out/range_tilt.json``), then
    write the figure and the section."""
    t0 = time.perf_counter()
    step = 12.0 if quick else 4.0
    tilts = np.arange(-88.0, 88.0 + 1e-9, step)
    frames = 1 if quick else 3
    sizes = (9.0,) if quick else (5.0, 9.0, 13.0)
    old = _reuse(out / "range_tilt.json", tilts, frames, sizes) if reuse else None
    res = {}
    rows = []
    for s in sizes:
        for axis in ("y", "x"):
            m = old[f"{s:g}_{axis}"] if old is not None else measure(s, tilts, axis, frames)
            ok = m["detected"].all(1) & (np.nan_to_num(m["err_oracle"], nan=1e9) < MAX_ERR_DEG).all(1)
            lo, hi = measurable_range(tilts, ok)
            det_lo, det_hi = measurable_range(tilts, m["detected"].all(1))
            res[f"{s:g}_{axis}"] = m
            rows.append({"size_mm": s, "axis": axis, "range": (lo, hi), "detect_range": (det_lo, det_hi),
                         "auto_flip_pct": float(100 * np.nanmean(m["err_auto"] > MAX_ERR_DEG))})
    png = _plot(tilts, res, C.png_path(out, "range_tilt"))
    C.write_json(out / "range_tilt.json", {"tilts_deg": tilts, "rows": rows,
                                           **{k: {kk: vv for kk, vv in v.items()} for k, v in res.items()}})
    L = [f"One marker 250 mm in front of the camera (5K, f = {C.PAPER_F:.0f} px), tilted about its y (or x) axis in "
         f"{step:g}° steps, {frames} frame(s) per tilt. Range: the span of tilts around 0° where the marker is "
         f"detected in every frame and the nearer pose solution's normal is within {MAX_ERR_DEG:g}° of the truth; "
         "detection range: detected only; automatic flips: % of detected frames where the lower-reprojection "
         f"solution is off by more than {MAX_ERR_DEG:g}° (the ambiguity the multi-camera selection resolves).", "",
         "| size mm | tilt axis | measurable range ° | detection range ° | automatic flips % |",
         "| --- | --- | --- | --- | --- |"]
    for r in rows:
        lo, hi = r["range"]
        dlo, dhi = r["detect_range"]
        L.append(f"| {r['size_mm']:g} | {r['axis']} | {C.fmt(hi - lo, 0)} ({C.fmt(lo, 0)} … {C.fmt(hi, 0)}) | "
                 f"{C.fmt(dhi - dlo, 0)} | {C.fmt(r['auto_flip_pct'], 1)} |")
    L += ["", f"Paper: {PAPER}.", "", f"![range]({png.name})", ""]
    return {"title": "Measurable range of one camera vs marker tilt", "markdown": "\n".join(L) + "\n", "png": png,
            "rows": rows, "wall_s": time.perf_counter() - t0}


def _plot(tilts, res, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.5, 3.0), layout="constrained")
    axs = fig.subplots(1, 2)
    for k, m in res.items():
        if not k.endswith("_y"):
            continue
        axs[0].plot(tilts, 100 * m["detected"].mean(1), marker="o", ms=2, label=f"{k[:-2]} mm")
        e = np.where(m["detected"], m["err_oracle"], np.nan)
        n = np.isfinite(e).sum(1)
        axs[1].plot(tilts, np.where(n > 0, np.nansum(e, 1) / np.maximum(n, 1), np.nan), marker="o", ms=2,
                    label=f"{k[:-2]} mm")
    axs[0].set_ylabel("detected %", fontsize=8)
    axs[1].set_ylabel("normal error (deg), nearer solution", fontsize=8)
    axs[1].set_yscale("log")
    for ax in axs:
        ax.axvspan(-72.5, -65, color="grey", alpha=0.2)
        ax.axvspan(65, 72.5, color="grey", alpha=0.2, label="paper's limits (130–145° span)")
        ax.set_xlabel("tilt about the marker's y axis (deg)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=6)
    fig.suptitle("Measurable range of one camera vs marker tilt", fontsize=9)
    return C.save_fig(fig, path)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    res = run(a.out, a.quick)
    print(C.write_section(res, a.out, 'range', 'range_tilt'))
