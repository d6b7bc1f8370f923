"""Benchmark: the batched engine vs the plain reference loop (issue 2, item "Benchmark").

Same simulated input for both (``tensorhand.synth``, C = 5 cameras, M = 40
markers, 0.3 px noise, default rig):

1. F = 1,000 and 10,000 frames: wall time of ``run_engine`` in the paper's
   configuration (poses, Algorithms 1 + 2, its three angle methods, the long
   table and the selection report; the fused method and stage: bench_fused.py) and of ``tensorhand.testing.reference.reference_angles`` (the
   same pipeline as per-entry OpenCV / NumPy loops), in the same process,
   and their ratio. Engine and reference runs are interleaved (``--repeat``
   engine runs, ``--ref-repeat`` reference runs) and the fastest of each
   counts, so that a slow spell of a shared machine does not favour either. The reference is timed on the first ``--ref-frames``
   frames and, where that is fewer than F, **extrapolated linearly** to F
   (marked ``"ref_extrapolated": true`` and with a ``*`` in the table). On
   the timed subset the engine's result is also compared with the
   reference's (choices, max |Δangle|).
2. F = 100,000 frames (about 55 min of 30 fps video) through the engine in a
   fresh child process: wall time per stage and peak memory. Peak memory is
   the child's ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` (peak resident
   set size of the whole process, so it *includes* the loaded input, Python,
   torch and every CPU tensor — torch's CPU allocations are plain heap
   memory and show up there); the RSS right after loading the input is
   reported too, and ``torch.cuda.max_memory_allocated`` with
   ``--device cuda``. The input is simulated in another child process and
   handed over as ``detections.npz`` in a temporary folder.

Usage::

    .venv/bin/python experiments/bench_engine.py                       # everything (several minutes)
    .venv/bin/python experiments/bench_engine.py --frames 1000 --big-frames 0   # quick
    .venv/bin/python experiments/bench_engine.py --device cuda
    .venv/bin/python experiments/bench_engine.py --no-compile         # the eager engine

The engine runs with ``EngineOptions(compile=True)`` (its fast path) unless ``--no-compile``; the one-off
compilation (cached on disk by torch) happens in a warm-up on two session lengths and is reported apart.

Writes ``experiments/results/bench_engine.json`` (atomically) and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from tensorhand.engine import EngineOptions, compute_angles, prepare, run_engine  # noqa: E402
from tensorhand.io._atomic import write_text_atomic  # noqa: E402
from tensorhand.io.detections import Detections, load_detections, save_detections  # noqa: E402
from tensorhand.io.rig import load_rig, save_rig  # noqa: E402
from tensorhand.layout import load_layout  # noqa: E402
from tensorhand.testing.reference import reference_angles  # noqa: E402
from tensorhand.synth import SimConfig, simulate_session  # noqa: E402

TARGET_SPEEDUP_AT_10K = 100.0
TARGET_BIG_S = 60.0
TARGET_BIG_GB = 8.0


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _maxrss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2  # Linux: KiB


def _subset(det: Detections, n: int) -> Detections:
    return Detections(det.corners[:n], det.marker_ids, det.camera_names, det.fps)


def _sim(n_frames: int, n_cameras: int, seed: int):
    return simulate_session(SimConfig(n_frames=n_frames, n_cameras=n_cameras, seed=seed))


COMPILE = False  # set from --compile in main()


def _options(device: str, compile: bool) -> EngineOptions:
    """The paper's pipeline, which the reference loop implements: its three methods, Algorithms 1 + 2 only (the
    fused method and its selection stage are benchmarked in bench_fused.py)."""
    return EngineOptions(device=device, compile=compile, methods=("pos", "orient_x", "orient_mat"),
                         fused_selection=False)


def _time_engine(det, rig, layout, device: str, repeat: int) -> tuple[float, list[float], object]:
    times, res = [], None
    for _ in range(repeat):
        _sync(device)
        t0 = time.perf_counter()
        res = run_engine(det, rig, layout, _options(device, COMPILE))
        _sync(device)
        times.append(time.perf_counter() - t0)
    return min(times), times, res


def _compare(res, ref) -> dict:
    """Engine vs reference on the same input: choice mismatches and max |Δ| of angles (deg)."""
    out = {"choice_mismatches": int((res.session.choice.cpu().numpy() != ref["choice"]).sum())}
    for m, b in ref["angles"].items():
        a = res.angle_tensors[m].cpu().numpy()
        both = np.isfinite(a) & np.isfinite(b)
        out[f"max_abs_diff_deg_{m}"] = float(np.abs(a[both] - b[both]).max()) if both.any() else None
        out[f"nan_pattern_mismatches_{m}"] = int((np.isnan(a) != np.isnan(b)).sum())
    return out


def bench_ratio(F: int, args) -> dict:
    """Engine vs reference on the same session. The runs are interleaved (engine, reference, engine, …) and the
    fastest of each counts, so that a slow spell of a shared machine hits both sides alike."""
    sess = _sim(F, args.cameras, args.seed)
    det, rig, layout = sess.detections, sess.rig, sess.layout
    n_ref = F if args.ref_frames <= 0 else min(F, args.ref_frames)
    sub = _subset(det, n_ref)
    eng_runs, ref_runs, ref = [], [], None
    for i in range(max(args.repeat, 0 if args.skip_ref else args.ref_repeat)):
        if i < args.repeat:
            eng_runs += _time_engine(det, rig, layout, args.device, 1)[1]
        if not args.skip_ref and i < args.ref_repeat:
            t0 = time.perf_counter()
            o = _options(args.device, args.compile)  # the same definitions: methods, variants, δ, zero
            ref = reference_angles(sub, rig, layout, methods=o.methods, variants=dict(o.variants), delta=o.delta,
                                   zero=o.zero, undistort_iters=o.undistort_iters)
            ref_runs.append(time.perf_counter() - t0)
    t_eng = min(eng_runs)
    row = {"frames": F, "cameras": det.shape[1], "markers": det.shape[2],
           "visible_fraction": float(det.visible.mean()), "engine_s": t_eng, "engine_runs_s": eng_runs}
    if args.skip_ref:
        return row
    t_ref = min(ref_runs)
    res_sub = run_engine(sub, rig, layout, _options(args.device, args.compile))
    row.update({
        "ref_frames_timed": n_ref, "ref_timed_s": t_ref, "ref_runs_s": ref_runs, "ref_extrapolated": n_ref < F,
        "ref_s": t_ref * F / n_ref, "speedup": t_ref * F / n_ref / t_eng,
        "agreement_on_ref_frames": _compare(res_sub, ref),
    })
    return row


# --------------------------------------------------------------------------- 100k child processes


def _warm_up(det: Detections, rig, layout, opt: EngineOptions) -> None:
    """Run the engine on two prefixes of different lengths, the longer one with a full and a partial chunk.

    torch.compile specialises on the first shapes it sees and recompiles once with dynamic shapes when they
    change; two distinct warm-up shapes make that recompilation happen here, not in the timed runs.
    """
    for n in (50, 2 * opt.chunk_frames + 100):
        run_engine(_subset(det, min(n, det.shape[0])), rig, layout, opt)


def _child_generate(args) -> None:
    sess = _sim(args.big_frames, args.cameras, args.seed)
    save_detections(Path(args.child_dir) / "detections.npz", sess.detections)
    save_rig(Path(args.child_dir) / "rig.json", sess.rig)
    print(json.dumps({"layout": sess.layout.name, "visible_fraction": float(sess.detections.visible.mean())}))


def _child_engine(args) -> None:
    if args.threads:
        torch.set_num_threads(args.threads)
    d = Path(args.child_dir)
    det = load_detections(d / "detections.npz")
    rig = load_rig(d / "rig.json")
    layout = load_layout(args.layout)
    rss_input = _maxrss_gb()
    opt = _options(args.device, args.compile)
    warm_s = 0.0
    if args.compile:  # the one-off compilation (cached on disk by torch) stays out of the timing
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _warm_up(det, rig, layout, opt)
        warm_s = time.perf_counter() - t0
    dev = args.device
    if dev.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    stages = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _sync(dev)
        t0 = time.perf_counter()
        if args.stages:  # the stages of run_engine, timed one by one
            st, _ = prepare(det, rig, layout, opt)
            _sync(dev)
            stages["poses_selection_s"] = time.perf_counter() - t0
            t1 = time.perf_counter()
            compute_angles(st, layout, opt)
            _sync(dev)
            stages["angles_s"] = time.perf_counter() - t1
            total = time.perf_counter() - t0
        else:
            res = run_engine(det, rig, layout, opt)
            _sync(dev)
            total = time.perf_counter() - t0
            stages["table_rows"] = int(len(res.angles))
            stages["undecided_fraction"] = float(res.selection_report["undecided_fraction"])
    out = {"frames": det.shape[0], "engine_s": total, "peak_rss_gb": _maxrss_gb(), "rss_after_input_gb": rss_input,
           "threads": torch.get_num_threads(), "compile_warmup_s": warm_s, **stages}
    if dev.startswith("cuda"):
        out["cuda_max_allocated_gb"] = torch.cuda.max_memory_allocated() / 1024**3
    print(json.dumps(out))


def _run_child(mode: str, args, extra: list[str]) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), f"--_child={mode}", "--child-dir", args.child_dir,
           "--big-frames", str(args.big_frames), "--cameras", str(args.cameras), "--seed", str(args.seed),
           "--device", args.device, "--threads", str(args.threads), *(["--compile"] if args.compile else ["--no-compile"]), *extra]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if p.returncode != 0:
        raise RuntimeError(f"child {mode} failed ({p.returncode}):\n{p.stderr[-4000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def bench_big(args) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench_engine_") as tmp:
        args.child_dir = tmp
        t0 = time.perf_counter()
        gen = _run_child("generate", args, [])
        gen_s = time.perf_counter() - t0
        full = _run_child("engine", args, ["--layout", gen["layout"]])
        staged = _run_child("engine", args, ["--layout", gen["layout"], "--stages"]) if args.big_stages else None
    out = {"simulate_s": gen_s, "visible_fraction": gen["visible_fraction"], **full}
    if staged:
        out["stages"] = {k: staged[k] for k in ("poses_selection_s", "angles_s")}
        out["stages_peak_rss_gb"] = staged["peak_rss_gb"]
    return out


# --------------------------------------------------------------------------- main


def _git_state() -> dict:
    def git(*a: str) -> str:
        try:
            return subprocess.run(["git", *a], capture_output=True, text=True, cwd=ROOT, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""
    files = ["tensorhand/pose.py", "tensorhand/selection.py", "tensorhand/angles.py", "tensorhand/engine.py",
             "tensorhand/intercalib.py", "tensorhand/geometry/camera.py", "tensorhand/testing/reference.py"]
    return {"commit": git("rev-parse", "HEAD"), "engine_files_modified": git("status", "--short", "--", *files).splitlines()}


def _table(rows: list[dict], big: dict | None, device: str) -> str:
    lines = [f"device: {device}",
             f"{'frames':>8} {'engine s':>10} {'reference s':>13} {'speedup':>9}  agreement on the reference's frames",
             "-" * 96]
    for r in rows:
        if "ref_s" in r:
            star = "*" if r["ref_extrapolated"] else " "
            ag = r["agreement_on_ref_frames"]
            worst = max(v for k, v in ag.items() if k.startswith("max_abs") and v is not None)
            lines.append(f"{r['frames']:>8} {r['engine_s']:>10.2f} {r['ref_s']:>12.1f}{star} {r['speedup']:>8.0f}x  "
                         f"choices differ: {ag['choice_mismatches']}, max |Δangle| {worst:.1e} deg")
        else:
            lines.append(f"{r['frames']:>8} {r['engine_s']:>10.2f} {'-':>13} {'-':>9}")
    if any(r.get("ref_extrapolated") for r in rows):
        n = [r["ref_frames_timed"] for r in rows if r.get("ref_extrapolated")]
        lines.append(f"* reference timed on the first {n[0]} frames and extrapolated linearly to F")
    if big:
        lines.append(f"{big['frames']:>8} {big['engine_s']:>10.2f} {'':>13} {'':>9}  peak RSS {big['peak_rss_gb']:.2f} GB "
                     f"(input loaded: {big['rss_after_input_gb']:.2f} GB)"
                     + (f", CUDA peak {big['cuda_max_allocated_gb']:.2f} GB" if "cuda_max_allocated_gb" in big else ""))
        if "stages" in big:
            s = big["stages"]
            lines.append(f"{'':>8} stages: poses + Algorithms 1/2 {s['poses_selection_s']:.1f} s, "
                         f"three angle methods {s['angles_s']:.1f} s")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, nargs="*", default=[1000, 10000], help="session lengths for the ratio")
    ap.add_argument("--ref-frames", type=int, default=1000,
                    help="frames the reference is timed on (then extrapolated linearly); 0 = all")
    ap.add_argument("--big-frames", type=int, default=100_000, help="engine-only session length; 0 = skip")
    ap.add_argument("--big-stages", action="store_true", help="also time the 100k stages in a second child")
    ap.add_argument("--cameras", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch's default)")
    ap.add_argument("--repeat", type=int, default=3, help="engine runs per size (the fastest counts)")
    ap.add_argument("--ref-repeat", type=int, default=2,
                    help="reference runs per size, interleaved with the engine's (the fastest counts)")
    ap.add_argument("--skip-ref", action="store_true")
    ap.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True,
                    help="EngineOptions(compile=True): the torch.compile'd kernels, the engine's fast path (default; "
                         "the one-off compilation is reported apart); --no-compile times the eager engine")
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results" / "bench_engine.json"))
    ap.add_argument("--_child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child-dir", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--layout", default="right_hand", help=argparse.SUPPRESS)
    ap.add_argument("--stages", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._child == "generate":
        _child_generate(args)
        return 0
    if args._child == "engine":
        _child_engine(args)
        return 0
    if args.threads:
        torch.set_num_threads(args.threads)
    global COMPILE
    COMPILE = args.compile
    warnings.simplefilter("ignore")  # the engine's input warnings (e.g. cameras without detections)

    meta = {
        "command": " ".join([Path(sys.executable).name, "experiments/bench_engine.py", *(argv or sys.argv[1:])]),
        "device": args.device, "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
        "loadavg_start": os.getloadavg(), "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "memory_measure": "ru_maxrss of a fresh child process (peak RSS, includes the loaded input)",
        "git": _git_state(),
    }
    if args.device.startswith("cuda"):
        meta["gpu"] = torch.cuda.get_device_name()
    # warm-up: first-call costs (imports, allocator, kernels, torch.compile's (re)compilations) out of the timings
    wopt = _options(args.device, args.compile)
    w = _sim(2 * wopt.chunk_frames + 100, args.cameras, args.seed + 1)
    t0 = time.perf_counter()
    _warm_up(w.detections, w.rig, w.layout, wopt)
    meta["warmup_s"] = time.perf_counter() - t0  # includes torch.compile's one-off compilation with --compile
    meta["compile"] = args.compile

    rows = []
    for F in args.frames:
        print(f"[bench] F = {F} ...", file=sys.stderr, flush=True)
        rows.append(bench_ratio(F, args))
    big = None
    if args.big_frames > 0:
        print(f"[bench] F = {args.big_frames} (engine only, child process) ...", file=sys.stderr, flush=True)
        big = bench_big(args)
    meta["loadavg_end"] = os.getloadavg()
    targets = {}
    r10 = [r for r in rows if r["frames"] == 10000 and "speedup" in r]
    if r10:
        targets["speedup_at_10k"] = {"value": r10[0]["speedup"], "target": TARGET_SPEEDUP_AT_10K,
                                     "met": r10[0]["speedup"] >= TARGET_SPEEDUP_AT_10K}
    if big and big["frames"] == 100_000:
        targets["100k_wall_s"] = {"value": big["engine_s"], "target": TARGET_BIG_S, "met": big["engine_s"] < TARGET_BIG_S}
        targets["100k_peak_gb"] = {"value": big["peak_rss_gb"], "target": TARGET_BIG_GB,
                                   "met": big["peak_rss_gb"] < TARGET_BIG_GB}
    result = {"meta": meta, "ratio_runs": rows, "big_run": big, "targets": targets}
    write_text_atomic(args.out, json.dumps(result, indent=2) + "\n")
    print(_table(rows, big, args.device))
    for k, v in targets.items():
        print(f"target {k}: {v['value']:.3g} vs {v['target']} -> {'met' if v['met'] else 'MISSED'}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
