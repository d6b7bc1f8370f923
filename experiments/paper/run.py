"""The paper's experiments (SPEC §6) on rendered video: one section per result, written to DIR/REPORT.md.

    python experiments/paper/run.py --out DIR [--quick] [--session RENDERED_SESSION] [--work CACHE]

Static single-camera results (repeatability, 90° accuracy, measurable range) render their own frames
(crops of the paper's 5K frame, experiments/paper/_paper_common.py). The multi-camera results (intercalibration,
wooden hand, continuous movement) use one rendered 5-camera session processed by ``tensorhand process``
(``out_paper`` = ``--paper``, ``out_default`` = the defaults): ``--session`` names one; without it the
session is rendered and processed under ``--work`` (experiments/accuracy_video.py's ``render_dir`` /
``run_process``: seed 0, 120 hand, 200 board, 60 checkerboard frames, 5 cameras, 2560×1440 — about 6 min
of rendering and 2 × 8 min of processing on 2 free cores), reused when complete. ``--quick`` (CI): the
static experiments reduced (2 positions, 1 frame, 2 sizes, 12° tilt steps); the session results only with
``--session``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import shlex
import sys
import time
import warnings
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import _paper_common as C  # noqa: E402

SESSION_CFG = dict(seed=0, frames=120, board_frames=200, checker_frames=60, cameras=5)


def _accuracy_video():
    spec = importlib.util.spec_from_file_location("accuracy_video", C.ROOT / "experiments" / "accuracy_video.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def ensure_session(work: Path) -> tuple[Path, dict]:
    """Render (or reuse) the session and run (or reuse) ``tensorhand process`` default and ``--paper`` on it."""
    av = _accuracy_video()
    c = SESSION_CFG
    rd = av.render_dir(work / "sessions", c["seed"], c["frames"], c["board_frames"], c["checker_frames"], c["cameras"])
    runs = {name: av.run_process(rd, name, flags, reuse=True, jobs=None)
            for name, flags in (("paper", ["--paper"]), ("default", []))}
    return rd, runs


def _session_runs_note(session: Path) -> str:
    L = []
    for name in ("out_paper", "out_default"):
        p = session / name / "run_code.json"
        if p.is_file():
            c = json.loads(p.read_text())
            L.append(f"`{name}` processed at `{c.get('git_head', '?')}` ({c.get('started_utc', c.get('finished_utc', '?'))})")
    return "; ".join(L)


# ----------------------------------------------------------------------------- agreement sentences


def _agree_repeatability(rows) -> str:
    pm = np.array([r["pos_oracle"][0] for r in rows])
    ox = np.array([r["orient_x_oracle"][0] for r in rows])
    worse = np.all(pm > ox)
    s = (f"Agreement: {'as in the paper, pos is worse than orient-x at every size' if worse else 'pos is not worse than orient-x at every size, unlike the paper'} "
         f"(manual/oracle choice: pos {C.fmt(pm.min())}–{C.fmt(pm.max())}°, orient-x {C.fmt(ox.min())}–{C.fmt(ox.max())}°; "
         f"at {rows[0]['size_mm']:g} mm pos/orient-x = {C.fmt(pm[0] / ox[0], 1)}×). ")
    oxa = np.array([r["orient_x"][0] for r in rows])
    pma = np.array([r["pos"][0] for r in rows])
    flip = [r["size_mm"] for r, a_, o_ in zip(rows, oxa, ox) if a_ > 2 * o_ + 0.5]
    if flip:
        s += (f"With the automatic choice, wrong IPPE solutions make orient-x several times worse at "
              f"{', '.join(format(x, 'g') for x in flip)} mm (e.g. {C.fmt(oxa[0])}° instead of {C.fmt(ox[0])}° at "
              f"{rows[0]['size_mm']:g} mm"
              + (", worse than pos at " + ", ".join(format(r['size_mm'], 'g') for r, a_, p_ in zip(rows, oxa, pma)
                                                  if a_ > p_) + " mm" if np.any(oxa > pma) else "")
              + "): the single-view ambiguity the paper resolved by hand and the multi-camera selection resolves "
              "automatically; pos hardly depends on the choice (both solutions share the centre). ")
    if np.nanmax(ox) < 2.51:
        s += ("Our orient-x values are below the paper's 2.51–2.99°: the rendered markers are ideally flat and "
              "printed, the intrinsics exact and the scene static, while the paper's fixture, print and calibration "
              "most likely add their own errors (not separated here); the trend with size, not the level, is what a renderer can reproduce.")
    return s


def _agree_acc90(rows) -> str:
    ox = np.array([r["orient_x_oracle"][0] for r in rows])
    oxs = np.array([r["orient_x_oracle"][1] for r in rows])
    pm = np.array([r["pos_oracle"][0] for r in rows])
    ps = np.array([r["pos_oracle"][1] for r in rows])
    return (f"Agreement: orient-x measures {C.fmt(ox.min())}–{C.fmt(ox.max())}° (SD {C.fmt(oxs.min())}–{C.fmt(oxs.max())}°; "
            f"paper 90.20–92.92°, SD 1.26–2.36°), pos {C.fmt(pm.min())}–{C.fmt(pm.max())}° with SD "
            f"{C.fmt(ps.min())}–{C.fmt(ps.max())}°: pos is {'much worse, as in the paper' if np.nanmean(ps) > 2 * np.nanmean(oxs) else 'not much worse here, unlike the paper'}"
            f"{'; our orient-x bias is smaller than the paper’s +0.2 to +2.9° (no fixture or print error in a render)' if np.nanmax(np.abs(ox - 90)) < 0.2 else ''}.")


def _agree_range(rows) -> str:
    r9 = [r for r in rows if r["size_mm"] == 9.0]
    if not r9:
        return ""
    spans = [r["range"][1] - r["range"][0] for r in r9]
    where = ("inside" if all(130 <= s <= 145 for s in spans) else
             "within 5° of" if all(125 <= s <= 150 for s in spans) else "outside")
    allspans = [r["range"][1] - r["range"][0] for r in rows]
    return (f"Agreement: a 9 mm marker is measurable over {', '.join(C.fmt(s, 0) for s in spans)}° of tilt "
            f"({where} the paper's 130–145° at our {4 if len(rows) > 2 else 12}° step); "
            f"over sizes the span goes {C.fmt(min(allspans), 0)}–{C.fmt(max(allspans), 0)}°, growing with the "
            "marker's size in pixels (the limit is where the foreshortened marker gets too thin to decode).")


def _agree_intercal(rows) -> str:
    pp = [r for r in rows if r["run"] == "out_paper" and not r["reference"]]
    dd = [r for r in rows if r["run"] == "out_default" and not r["reference"]]
    if not pp:
        return ""
    s = (f"Agreement: with the paper's pipeline (`--paper`: OpenCV corners, closed-form Kabsch) the position residuals "
         f"({C.fmt(min(r['mean_mm'] for r in pp))}–{C.fmt(max(r['mean_mm'] for r in pp))} mm) are of the paper's order "
         f"(2.7–7.6 mm) and the orientation residuals ({C.fmt(min(r['mean_deg'] for r in pp))}–"
         f"{C.fmt(max(r['mean_deg'] for r in pp))}°) larger than its 1.8–2.9°")
    if dd:
        s += (f"; the defaults (edge-fitted corners, board bundle adjustment) give {C.fmt(min(r['mean_mm'] for r in dd))}–"
              f"{C.fmt(max(r['mean_mm'] for r in dd))} mm and {C.fmt(min(r['mean_deg'] for r in dd))}–"
              f"{C.fmt(max(r['mean_deg'] for r in dd))}°, and their true registration errors "
              f"({C.fmt(max(r['true_rot_deg'] for r in dd), 3)}° / {C.fmt(max(r['true_trans_mm'] for r in dd))} mm at most, "
              f"against {C.fmt(max(r['true_rot_deg'] for r in pp))}° / {C.fmt(max(r['true_trans_mm'] for r in pp))} mm "
              "closed form) show that the residuals are dominated by the single-marker pose noise, not by the rig")
    return s + "."


def _agree_wooden(rows) -> str:
    om = [r for r in rows if r["method"] == "orient_mat"]
    within = all(abs(r["mean"] - r["set_deg"]) <= 1.0 for r in om)
    sds = {m: np.nanmean([r["sd"] for r in rows if r["method"] == m]) for m in ("pos", "orient_x", "orient_mat")}
    order = sorted(sds, key=sds.get)
    best, second = order[0], order[1]
    tie = sds[second] <= 1.1 * sds[best]
    prec = (f"{best} and {second} are about equally precise (mean SD {C.fmt(sds[best])}° and {C.fmt(sds[second])}°; "
            f"pos {C.fmt(sds['pos'])}°)" if tie and "pos" not in (best, second) else
            f"the most precise of the paper's three methods is {best} (mean SD "
            + ", ".join(f"{m} {C.fmt(v)}°" for m, v in sds.items()) + ")")
    paper_like = best == "orient_mat" and not tie
    return (f"Agreement: orient-mat's means are {', '.join(C.fmt(r['mean']) for r in om)}° for the set "
            f"{', '.join(format(r['set_deg'], '+g') for r in om)}° — {'within' if within else 'not within'} 1° of the set angles "
            f"(true errors {', '.join(C.fmt(r['true_err_mean']) for r in om)}°); {prec}"
            f"{', as in the paper' if paper_like else '; the paper found orient-mat the most precise (1.79° vs 2.84° at 32°), our rendered views leave orient-x as steady as orient-mat' if tie else ''}. "
            f"{'pos is the least precise, as in the paper,' if sds['pos'] == max(sds.values()) else 'pos is not the least precise'}"
            + " and, unlike the paper's, biased (true errors "
            + ", ".join(C.fmt(r["true_err_mean"]) for r in rows if r["method"] == "pos")
            + "°; the short-segment position noise of the continuous section). "
            + ("".join(f"orient-x's mean at {r['set_deg']:+g}° ({C.fmt(r['mean'])}°) is near its own definition on the "
                       f"true marker poses ({C.fmt(r['marker_truth_mean'])}°), not the set angle: Eq. 3 on the markers' "
                       "x-axes is not the joint rotation — most likely because the markers sit with small mounting "
                       "rotations (2° RMS in the simulator), so the resting angle is not 0 and the magnitudes do not "
                       "subtract. "
                       for r in rows if r["method"] == "orient_x"
                       and abs(r["mean"] - r["marker_truth_mean"]) < abs(r["mean"] - r["set_deg"]) - 1.0)))


def _agree_continuous(res) -> str:
    d = res.get("out_paper") or res.get("out_default")
    if not d:
        return ""
    vm = {(r["class"], r["dof"], r["a"]): r["rms_deg"] for r in d["vs_orient_mat"]}
    one = vm.get(("1-DOF (PIPJ, DIPJ, IPJ, thumb MPJ)", "flex_ext", "orient_x/paper"), np.nan)
    two_f = vm.get(("2-DOF (MCPJ, TMCJ)", "flex_ext", "orient_x/paper"), np.nan)
    two_r = vm.get(("2-DOF (MCPJ, TMCJ)", "rad_uln", "orient_x/paper"), np.nan)
    p1 = vm.get(("1-DOF (PIPJ, DIPJ, IPJ, thumb MPJ)", "flex_ext", "pos/paper"), np.nan)
    by = d.get("pos_by_cameras", {})
    bys = ", ".join(f"{C.fmt(v['rms_deg'], 0)}° with {k}" for k, v in sorted(by.items()))
    return (f"Agreement: orient-x agrees with orient-mat at the 1-DOF joints (RMS difference {C.fmt(one)}° in flexion) "
            f"and departs from it at the 2-DOF joints ({C.fmt(two_f)}° in flexion, {C.fmt(two_r)}° in deviation), where "
            "Eq. 3 gives both DOFs the full 3-D angle: the mixing of DOFs the paper describes, and the bone truth "
            "confirms it is the vector methods' error, not orient-mat's. Unlike the paper, pos does not agree with the "
            f"others even at 1-DOF joints (RMS difference {C.fmt(p1)}°): its error against its own definition on the true "
            f"marker poses falls with the cameras behind a value ({bys} camera(s)), i.e. it is the noise of single-marker "
            "positions (mostly in depth) over segment vectors whose markers sit only 10–22 mm apart on the phalanges, at our ~26 px markers; the paper's 5K "
            "frames give twice as many pixels per marker, which likely explains much of the difference (not tested here). "
            "With `--paper` each series is zeroed on its first measured frame, so one noisy first value offsets a whole "
            "pos series (visible in the figure); the defaults' resting-window median lowers pos's 1-DOF RMS difference "
            f"to {C.fmt(_p1(res, 'out_default'))}° (table `out_default`).")


def _p1(res, name) -> float:
    d = res.get(name) or {}
    for r in d.get("vs_orient_mat", []):
        if r["class"].startswith("1-DOF") and r["dof"] == "flex_ext" and r["a"] == "pos/paper":
            return r["rms_deg"]
    return float("nan")


#: section key → its agreement sentence (from the section's rows)
AGREE = {"repeatability": _agree_repeatability, "accuracy90": _agree_acc90, "range": _agree_range,
         "intercalibration": _agree_intercal, "wooden_hand": _agree_wooden, "continuous": _agree_continuous}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="report folder (REPORT.md, PNGs, JSON)")
    ap.add_argument("--quick", action="store_true", help="reduced static experiments; session ones only with --session")
    ap.add_argument("--session", type=Path, default=None,
                    help="a rendered session with tensorhand process outputs out_paper/ and out_default/")
    ap.add_argument("--work", type=Path, default=Path("/work/renders/paper"),
                    help="cache of rendered frames and sessions (default /work/renders/paper)")
    ap.add_argument("--reuse", action="store_true",
                    help="static sections: reuse the measurements an earlier run with the same set-up left in --out "
                         "(then only the figures and REPORT.md are rebuilt)")
    ap.add_argument("--note", default=None, help="a line added under the report's header (e.g. where reused data came from)")
    ap.add_argument("--only", nargs="*", default=None,
                    help="run only these sections (repeatability accuracy90 range intercalibration wooden_hand continuous)")
    a = ap.parse_args(argv)
    import accuracy90
    import continuous
    import intercalibration
    import range_tilt
    import repeatability
    import wooden_hand

    a.out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    session = a.session
    if session is None and not a.quick:
        session, _ = ensure_session(a.work)
    want = set(a.only) if a.only else None
    secs = []

    def do(key, fn, agree):
        if want is not None and key not in want:
            return
        t = time.perf_counter()
        r = fn()
        with warnings.catch_warnings():  # all-NaN columns (nothing detected at a size in --quick) are reported as –
            warnings.simplefilter("ignore", RuntimeWarning)
            r["agreement"] = agree(r["rows"])
        r["key"] = key
        print(f"{key}: {time.perf_counter() - t:.0f} s", file=sys.stderr)
        secs.append(r)

    do("repeatability", lambda: repeatability.run(a.out, a.quick, reuse=a.reuse), _agree_repeatability)
    do("accuracy90", lambda: accuracy90.run(a.out, a.quick, reuse=a.reuse), _agree_acc90)
    do("range", lambda: range_tilt.run(a.out, a.quick, reuse=a.reuse), _agree_range)
    if session is not None:
        do("intercalibration", lambda: intercalibration.run(a.out, session), _agree_intercal)
        do("wooden_hand", lambda: wooden_hand.run(a.out, session, session / "out_default" / "rig.json", a.quick,
                                                  a.work / "cache"), _agree_wooden)
        do("continuous", lambda: continuous.run(a.out, session), _agree_continuous)
    args = list(sys.argv[1:] if argv is None else argv)
    if "--note" in args[:-1]:
        args[args.index("--note") + 1] = "…"  # the note itself is printed below
    cmd = "python experiments/paper/run.py " + shlex.join(args)
    L = ["# The paper's experiments on rendered video (SPEC §6)", "",
         f"Command: `{cmd}`; code `{C.git_head()}`; {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; wall "
         f"{time.perf_counter() - t_all:.0f} s on {C.cpu_note()}" + (f"; session `{session}` ({_session_runs_note(session)})"
                                                                   if session is not None else "") + ".", "",
         "Yuan et al. (2022) measured with GoPro Hero 9 cameras at 5K; we render the same set-ups with the project's "
         "renderer and measure them through the package's own detection, pose and engine code, so next to the paper's "
         "spreads and agreements we can give true errors. Where we reduced the set-up:", "",
         "- static single-camera results: crops of the 5K frame around the markers (the same camera with its principal "
         "point moved: same focal length 1800 px, same distortion, the marker the same size in pixels), 27 positions "
         "× 3 frames per marker size (quick: 2 × 1); the 7 sizes 5–17 mm are our choice (SPEC §6 does not list the "
         "paper's); the paper chose the IPPE solution by hand in single views — we give the automatic choice (lower "
         "reprojection error) and the 'manual' one emulated by the true normal (oracle);",
         "- multi-camera results: one rendered session at 2560×1440 (the paper's field of view at half its resolution, "
         "markers of ~26 px: the realistic preset), 120 hand frames, not the paper's minutes of 5K video;",
         "- the wooden hand: the simulator's hand held rigid with two joints set, rendered in the session's cameras and "
         "measured with the rig `tensorhand process` estimated from that session's calibration videos (no video "
         "encoding or audio sync for these frames).", ""]
    if a.note:
        L += [a.note, ""]
    if a.reuse:
        L += ["With `--reuse`: the static sections' measurements were read from the JSON files an earlier full run "
              "with the same set-up left in this folder (see the commit that added them); figures and text rebuilt.", ""]
    if a.quick:
        L += ["**Quick run (CI smoke test): reduced sizes, positions and steps; not the report's numbers.**", ""]
    for r in secs:
        L += [f"## {r['title']}", "", r["markdown"], r["agreement"], "",
              f"(section: {r['wall_s']:.0f} s{', measurements reused' if a.reuse and r['key'] in ('repeatability', 'accuracy90', 'range') else ''})", ""]
    if session is None:
        L += ["The multi-camera sections (intercalibration, wooden hand, continuous movement) need a rendered session "
              "(`--session`, or a full run that renders one).", ""]
    (a.out / "REPORT.md").write_text("\n".join(L))
    print(f"wrote {a.out / 'REPORT.md'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
