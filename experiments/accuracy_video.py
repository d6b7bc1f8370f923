"""Accuracy on rendered video through the user's command path (the headline accuracy table).

    python experiments/accuracy_video.py                      # 3 seeds, 5 cameras, 2560×1440, 300 hand frames
    python experiments/accuracy_video.py --quick              # 1 seed, 60 hand frames (a smoke run)
    python experiments/accuracy_video.py --variant paper="--paper"   # also a run with extra CLI flags

Per seed: a realistic rendered session (:func:`tensorhand.synth.rendered.realistic_sim_config` /
``realistic_render_config``: 9 mm markers of ~26 px on paper on skin, the paper's wide lens, blur,
noise, fractional audio offsets; every camera's intrinsics from its checkerboard video, offsets from
audio — nothing true is passed on), cached under ``--work`` and reused when complete. Then
``tensorhand process session.yaml --out …`` as a subprocess with its defaults (plus ``--quiet
--no-plots``, which change no number), and once more per ``--variant``. Everything is judged from the
output files only (:func:`tensorhand.testing.evaluate_video.evaluate_process_output`): angles of every
method/variant in ``angles.parquet`` against the truth relative to the true resting pose, both the
marker-pose truth (each method's own definition on the true marker poses) and the bone (kinematic)
truth; rig vs truth per camera; detected vs true corners (head-on vs tilted); audio offsets; undecided
entries. Writes ``experiments/results/accuracy_video.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
    except Exception as e:  # not a git checkout
        return f"unavailable ({e})"


def render_dir(work: Path, seed: int, frames: int, board_frames: int, checker_frames: int, cameras: int) -> Path:
    """Render (or reuse) one realistic session; complete when ``READY`` exists."""
    from tensorhand.synth.rendered import realistic_render_config, realistic_sim_config, render_session

    d = work / f"real_c{cameras}_f{frames}_b{board_frames}_k{checker_frames}_s{seed}"
    lock = d / "RENDERING"
    while lock.exists() and not (d / "READY").exists() and _alive(int(lock.read_text() or 0)):
        time.sleep(10)  # another process is rendering this session: wait for it
    if (d / "READY").exists():
        return d
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    lock.write_text(str(os.getpid()))
    t = time.perf_counter()
    render_session(d, realistic_sim_config(n_cameras=cameras, seed=seed),
                   realistic_render_config(n_frames=frames, board_frames=board_frames, checker_frames=checker_frames,
                                           seed=seed))
    (d / "render_time_s.txt").write_text(f"{time.perf_counter() - t:.1f}\n")
    (d / "READY").touch()
    lock.unlink()
    return d


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except (OSError, ValueError):
        return False
    return pid > 0


def run_process(rdir: Path, name: str, flags: list[str], reuse: bool, jobs: int | None) -> dict:
    """``tensorhand process rdir/session.yaml --out rdir/out_<name> <flags>`` as a subprocess."""
    out = rdir / f"out_{name}"
    cmd = [sys.executable, "-m", "tensorhand", "process", str(rdir / "session.yaml"), "--out", str(out),
           "--quiet", "--no-plots", *flags]
    if jobs:
        cmd += ["--jobs", str(jobs)]
    info = out / "run_code.json"
    if reuse and (out / "angles.parquet").exists() and (out / "process_report.json").exists():
        done = time.gmtime((out / "process_report.json").stat().st_mtime)
        code = json.loads(info.read_text()) if info.exists() else {
            "git_head": "unrecorded (reused output)", "finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", done)}
        return {"command": shlex.join(cmd), "reused": True, "returncode": 0, "code": code}
    if out.exists():
        shutil.rmtree(out)
    # the code this run used (the tree may change while other work goes on)
    code = {"git_head": _git("rev-parse", "--short", "HEAD"),
            "git_status": [x for x in _git("status", "--short").splitlines() if x.strip()],
            "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    t = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if out.exists():
        info.write_text(json.dumps(code, indent=1))
    return {"command": shlex.join(cmd), "reused": False, "returncode": p.returncode, "wall_s": wall, "code": code,
            "stdout_tail": p.stdout[-2000:], "stderr_tail": p.stderr[-3000:]}


def _agg(vals: list, fn) -> float | None:
    v = [x for x in vals if x is not None and np.isfinite(x)]
    return float(fn(v)) if v else None


def aggregate(runs: list[dict]) -> dict:
    """Mean / max over seeds per configuration × method × variant × truth × DOF, and the summaries."""
    by_cfg: dict[str, list[dict]] = {}
    for r in runs:
        if r.get("eval") is not None:
            by_cfg.setdefault(r["config"], []).append(r["eval"])
    table, rig, corners, sync, sel = [], {}, {}, {}, {}
    for cfg, evs in by_cfg.items():
        keys = sorted({(a["method"], a["variant"], a["truth"], a["dof"]) for e in evs for a in e["angles"]})
        for k in keys:
            rows = [a for e in evs for a in e["angles"] if (a["method"], a["variant"], a["truth"], a["dof"]) == k]
            wb = [a["worst_bias_deg"] for a in rows if a["worst_bias_deg"] is not None]
            table.append({"config": cfg, "method": k[0], "variant": k[1], "truth": k[2], "dof": k[3],
                          "n_seeds": len(rows),
                          "rmse_deg": _agg([a["rmse_deg"] for a in rows], np.mean),
                          "rmse_deg_max": _agg([a["rmse_deg"] for a in rows], np.max),
                          "p95_abs_deg": _agg([a["p95_abs_deg"] for a in rows], np.mean),
                          "worst_bias_deg": float(max(wb, key=abs)) if wb else None,
                          "coverage": _agg([a["coverage"] for a in rows], np.mean),
                          "coverage_min": _agg([a["coverage"] for a in rows], np.min),
                          "joints": rows[0].get("joints"),
                          "rmse_per_joint_deg": [_agg([a["rmse_per_joint_deg"][j] for a in rows], np.mean)
                                                 for j in range(len(rows[0].get("rmse_per_joint_deg") or []))]})
        cams = [c for e in evs if "rig" in e for c in e["rig"].values() if not c.get("reference")]
        if cams:
            rig[cfg] = {"rot_deg_mean": _agg([c["rot_deg"] for c in cams], np.mean),
                        "rot_deg_max": _agg([c["rot_deg"] for c in cams], np.max),
                        "trans_mm_mean": _agg([c["trans_mm"] for c in cams], np.mean),
                        "trans_mm_max": _agg([c["trans_mm"] for c in cams], np.max),
                        "size_mm_min": _agg([c["size_mm"] for c in cams], np.min),
                        "size_mm_max": _agg([c["size_mm"] for c in cams], np.max),
                        "size_rel_err_max_abs": _agg([abs(c["size_rel_err"]) for c in cams], np.max)}
        cs = [e["corners"] for e in evs if "corners" in e]
        if cs:
            corners[cfg] = {g: {"median_px": _agg([c[g]["median_px"] for c in cs], np.mean),
                                "inward_bias_px": _agg([c[g]["inward_bias_px"] for c in cs], np.mean),
                                "n_markers": int(sum(c[g]["n_markers"] for c in cs))}
                            for g in ("all", "head_on", "tilted")}
            corners[cfg]["truth_basis"] = sorted({c.get("truth_basis", "?") for c in cs})
        ss = [e["sync"] for e in evs if "sync" in e]
        if ss:
            sync[cfg] = {"used_max_abs_frames": _agg([abs(v) for s in ss for v in s["used_error"].values()], np.max),
                         "exact_max_abs_frames": _agg([abs(v) for s in ss for v in s["exact_error"].values()],
                                                      np.max)}
        us = [e.get("undecided_fraction") for e in evs]
        sel[cfg] = {"undecided_pct_mean": _agg([100 * u for u in us if u is not None], np.mean),
                    "undecided_pct_max": _agg([100 * u for u in us if u is not None], np.max)}
    return {"angles": table, "rig": rig, "corners": corners, "sync": sync, "selection": sel}


def _f(x, nd=2) -> str:
    return "–" if x is None else f"{x:.{nd}f}"


def markdown(res: dict) -> str:
    s = res["summary"]
    L = ["# Accuracy on rendered video (`tensorhand process`, defaults and variants)", "",
         f"Command: `{res['command']}`", "",
         f"Code: `{res['git_head']}`; working tree changes at the run: "
         f"{', '.join(res['git_status']) if res['git_status'] else 'none'}.", "",
         f"Sessions: seeds {res['seeds']}, {res['cameras']} cameras, {res.get('image_size', '?')}, {res['frames']} "
         "hand frames "
         f"(+{res['board_frames']} board, {res['checker_frames']} checkerboard frames per camera); intrinsics from "
         "the checkerboard videos, offsets from audio. Configurations: "
         + "; ".join(f"`{k}` = `tensorhand process session.yaml --out …{(' ' + v) if v else ''}`"
                     for k, v in res["configs"].items()) + ".", "",
         "Angle errors against the truth relative to the true resting pose (session frame 0, the hand at rest). "
         "RMSE: mean over seeds [max]; p95 |error| mean over seeds; worst bias: the largest |mean error| of one "
         "joint series over all seeds (signed); coverage: frames × reported series with a finite value.", ""]
    for truth, title in (("bone", "Against the bone (kinematic) truth"),
                         ("marker", "Against the marker-pose truth (each method's definition on the true poses)")):
        floor = {(r["config"], r["method"], r["variant"], r["dof"]): r for r in s["angles"]
                 if r["truth"] == "bone_floor"}
        fl = truth == "bone"
        L += [f"## {title}", "", "| config | method | variant | dof | seeds | RMSE ° | p95 ° | worst bias ° | "
              "coverage % |" + (" floor RMSE ° |" if fl else ""), "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"
              + (" --- |" if fl else "")]
        for r in s["angles"]:
            if r["truth"] != truth:
                continue
            fr = floor.get((r["config"], r["method"], r["variant"], r["dof"]), {})
            L.append(f"| {r['config']} | {r['method']} | {r['variant']} | {r['dof']} | {r['n_seeds']} | {_f(r['rmse_deg'])} "
                     f"[{_f(r['rmse_deg_max'])}] | {_f(r['p95_abs_deg'])} | {_f(r['worst_bias_deg'])} | "
                     f"{_f(None if r['coverage'] is None else 100 * r['coverage'], 1)} |"
                     + (f" {_f(fr.get('rmse_deg'))} |" if fl else ""))
        if fl:
            L += ["", "Floor: the method's own definition evaluated on the *true* marker poses, against the bones "
                  "(what a perfect measurement would score; mounting rotations and the thumb's rest rotation make "
                  "relative marker angles differ from relative bone angles)."]
        L.append("")
    pj = [r for r in s["angles"] if r["truth"] in ("bone", "bone_floor") and r["dof"] == "flex_ext"
          and r.get("joints")]
    if pj:
        joints = pj[0]["joints"]
        L += ["## flex_ext RMSE per joint against the bone truth (mean over seeds)", "",
              "| config | method | variant | " + " | ".join(joints) + " |",
              "| --- | --- | --- | " + " | ".join("---" for _ in joints) + " |"]
        for r in pj:
            name = r["method"] + (" (floor)" if r["truth"] == "bone_floor" else "")
            L.append(f"| {r['config']} | {name} | {r['variant']} | "
                     + " | ".join(_f(v, 1) for v in r["rmse_per_joint_deg"]) + " |")
        L.append("")
    L += ["## Rig vs truth (all non-reference cameras of all seeds)", "",
          "| config | rotation ° mean / max | translation mm mean / max | marker size mm min – max | "
          "max size error % |", "| --- | --- | --- | --- | --- |"]
    for c, r in s["rig"].items():
        L.append(f"| {c} | {_f(r['rot_deg_mean'])} / {_f(r['rot_deg_max'])} | {_f(r['trans_mm_mean'])} / "
                 f"{_f(r['trans_mm_max'])} | {_f(r['size_mm_min'])} – {_f(r['size_mm_max'])} | "
                 f"{_f(None if r['size_rel_err_max_abs'] is None else 100 * r['size_rel_err_max_abs'])} |")
    L += ["", "## Corners: detected vs true (median distance px, mean signed inward bias px; head-on < "
          f"{res['head_on_deg']:.0f}°)", "",
          "| config | all: median / inward | head-on: median / inward (n) | tilted: median / inward (n) | "
          "truth at |", "| --- | --- | --- | --- | --- |"]
    for c, r in s["corners"].items():
        L.append(f"| {c} | {_f(r['all']['median_px'], 3)} / {_f(r['all']['inward_bias_px'], 3)} | "
                 f"{_f(r['head_on']['median_px'], 3)} / {_f(r['head_on']['inward_bias_px'], 3)} "
                 f"({r['head_on']['n_markers']}) | {_f(r['tilted']['median_px'], 3)} / "
                 f"{_f(r['tilted']['inward_bias_px'], 3)} ({r['tilted']['n_markers']}) | "
                 f"{', '.join(r['truth_basis'])} |")
    L += ["", "## Sync and selection", "",
          "| config | integer offset (sync.json) max abs error (frames) | exact audio offset max abs error (frames) | "
          "corners resampled to reference times | undecided % mean / max |", "| --- | --- | --- | --- | --- |"]
    for c in s["selection"]:
        y = s["sync"].get(c, {})
        u = s["selection"][c]
        tb = s["corners"].get(c, {}).get("truth_basis") or []
        rs = {("reference_frame_times",): "yes", ("camera_frame_times",): "no"}.get(tuple(tb), "some seeds")
        L.append(f"| {c} | {_f(y.get('used_max_abs_frames'), 3)} | {_f(y.get('exact_max_abs_frames'), 4)} | {rs} | "
                 f"{_f(u['undecided_pct_mean'], 3)} / {_f(u['undecided_pct_max'], 3)} |")
    L += ["", "## Runs", "", "| seed | config | code (git HEAD at the process run) | process wall s |",
          "| --- | --- | --- | --- |"]
    for r in res["runs"]:
        c = r["process"].get("code", {})
        dirty = f" + {len(c['git_status'])} uncommitted paths" if c.get("git_status") else ""
        L.append(f"| {r['seed']} | {r['config']} | {c.get('git_head', '?')}{dirty} "
                 f"{c.get('started_utc', c.get('finished_utc', ''))} | {_f(r['process'].get('wall_s'), 0)} |")
    fails = [r for r in res["runs"] if r["process"]["returncode"] != 0]
    if fails:
        L += ["", "## Failed runs", ""] + [f"- seed {r['seed']} `{r['config']}`: rc {r['process']['returncode']}: "
                                           f"{r['process'].get('stderr_tail', '')[-300:]!r}" for r in fails]
    return "\n".join(L) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=None, help="default 0 1 2 (quick: 0)")
    ap.add_argument("--frames", type=int, default=None, help="hand frames (default 300, quick 60)")
    ap.add_argument("--board-frames", type=int, default=None, help="board frames (default 200, quick 80)")
    ap.add_argument("--checker-frames", type=int, default=None, help="checkerboard frames (default 60, quick 25)")
    ap.add_argument("--cameras", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="one seed, short videos")
    ap.add_argument("--variant", action="append", default=[], metavar='NAME="--flag ..."',
                    help="an extra configuration: process with these CLI flags (repeatable)")
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "tensorhand_accuracy_video",
                    help="where rendered sessions and process outputs are cached (default: under the system's "
                         "temporary folder; this project's runs used /work/renders/accuracy_video)")
    ap.add_argument("--reuse-process", action="store_true",
                    help="reuse complete process outputs (process_report.json written) in the work folder "
                         "(default: rerun process on this code)")
    ap.add_argument("--jobs", type=int, default=None, help="detection processes passed to process (default: its own)")
    ap.add_argument("--parallel", type=int, default=1, help="process runs at the same time (default 1)")
    ap.add_argument("--head-on-deg", type=float, default=10.0)
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results",
                    help="results folder (accuracy_video.json / .md)")
    a = ap.parse_args(argv)
    from tensorhand.testing.evaluate_video import evaluate_process_output

    seeds = a.seeds if a.seeds is not None else ([0] if a.quick else [0, 1, 2])
    frames = a.frames or (60 if a.quick else 300)
    board_frames = a.board_frames or (80 if a.quick else 200)
    checker_frames = a.checker_frames or (25 if a.quick else 60)
    configs = {"default": ""}
    for v in a.variant:
        if "=" not in v:
            ap.error(f"--variant needs NAME=FLAGS, got {v!r}")
        k, flags = v.split("=", 1)
        configs[k.strip()] = flags.strip().strip('"').strip("'")
    res = {"command": "python experiments/accuracy_video.py " + shlex.join(sys.argv[1:] if argv is None else argv),
           "git_head": _git("rev-parse", "--short", "HEAD"),
           "git_status": [x for x in _git("status", "--short").splitlines() if x.strip()],
           "seeds": seeds, "cameras": a.cameras, "frames": frames, "board_frames": board_frames,
           "checker_frames": checker_frames, "configs": configs, "head_on_deg": a.head_on_deg, "runs": []}
    a.work.mkdir(parents=True, exist_ok=True)
    from tensorhand.io.outputs import write_json

    def save() -> None:
        res["summary"] = aggregate(res["runs"])
        a.out.mkdir(parents=True, exist_ok=True)
        write_json(a.out / "accuracy_video.json", res)
        (a.out / "accuracy_video.md").write_text(markdown(res))

    jobs = []
    for seed in seeds:
        t = time.perf_counter()
        rd = render_dir(a.work, seed, frames, board_frames, checker_frames, a.cameras)
        print(f"seed {seed}: session {rd} ({time.perf_counter() - t:.0f} s)", file=sys.stderr)
        res["image_size"] = "×".join(str(v) for v in
                                     json.loads((rd / "truth_render.json").read_text())["sim_config"]["image_size"])
        jobs += [(seed, rd, name, flags) for name, flags in configs.items()]

    def one(job):
        seed, rd, name, flags = job
        pr = run_process(rd, name, shlex.split(flags), a.reuse_process, a.jobs)
        ev = evaluate_process_output(rd / f"out_{name}", rd, a.head_on_deg) if pr["returncode"] == 0 else None
        return {"seed": seed, "config": name, "render_dir": str(rd), "process": pr, "eval": ev}

    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=max(1, a.parallel)) as ex:  # process runs are subprocesses
        for r in ex.map(one, jobs):
            res["runs"].append(r)
            if r["eval"] is not None:
                row = next((x for x in r["eval"]["angles"] if x["truth"] == "bone" and x["dof"] == "flex_ext"
                            and x["method"] == "orient_mat"), None)
                print(f"seed {r['seed']} {r['config']}: process {r['process'].get('wall_s', 0):.0f} s; orient_mat "
                      f"flex_ext RMSE vs bone {_f(row and row['rmse_deg'])}", file=sys.stderr)
            else:
                print(f"seed {r['seed']} {r['config']}: process failed rc {r['process']['returncode']}:\n"
                      f"{r['process']['stderr_tail']}", file=sys.stderr)
            save()  # results so far, after every run
    print(markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
