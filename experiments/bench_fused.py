"""Benchmark: the fused method's cost against the rest of the engine (issue 9, item 3).

Same simulated input (``tensorhand.synth``, C = 5 cameras, M = 40 markers, 0.3 px noise, default rig):

1. F frames (default 10,000): in one process, interleaved ``--repeat`` times, the fastest of each counting
   (a shared machine's slow spells hit both alike):
   * *rest*: ``run_engine`` with ``pos``, ``orient_x``, ``orient_mat`` (poses, Algorithms 1 + 2, the three
     angle methods, table, report);
   * *fused*: ``compute_angles`` of ``fused`` alone on the same session tensors (marker offsets from the
     session, the fit in chunks, angles, zero reference);
   * *default*: ``run_engine`` with the defaults (the fused selection stage, whose fit the fused method reuses,
     and the four methods);
   and the ratios fused / rest (target ≤ 3) and default / rest. *rest* runs without the fused selection stage.
2. ``--big-frames`` (default 100,000) through ``run_engine`` with the default methods (fused included) in a
   fresh child process: wall time and peak RSS (``ru_maxrss`` of the child: input, torch and every tensor).
   The input is simulated in another child and handed over as ``detections.npz`` in a temporary folder.

3. ``--stages 20000,100000``: instead of 1 and 2, the default engine on the first n frames of one simulated
   session for each n, in one child process, with each stage's inclusive and exclusive seconds (the engine's
   stage functions wrapped by a timer): where the time beyond linear goes. Writes
   ``bench_fused_stages.json``; the child's stderr passes through (``TORCH_LOGS=recompiles`` shows there).

Usage::

    .venv/bin/python experiments/bench_fused.py                          # 10k ratio + 100k child (minutes)
    .venv/bin/python experiments/bench_fused.py --frames 2000 --big-frames 0   # quick
    .venv/bin/python experiments/bench_fused.py --no-compile              # the eager engine

``compile=True`` (the engine's fast path) unless ``--no-compile``; the one-off compilation happens in a warm-up
and is reported apart. Writes ``experiments/results/bench_fused.json`` and prints a summary.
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
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from tensorhand.engine import EngineOptions, compute_angles, run_engine  # noqa: E402
from tensorhand.io._atomic import write_text_atomic  # noqa: E402
from tensorhand.io.detections import Detections, load_detections, save_detections  # noqa: E402
from tensorhand.io.rig import load_rig, save_rig  # noqa: E402
from tensorhand.layout import load_layout  # noqa: E402
from tensorhand.synth import SimConfig, simulate_session  # noqa: E402

REST = ("pos", "orient_x", "orient_mat")


def _maxrss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2  # Linux: KiB


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _subset(det: Detections, n: int) -> Detections:
    return Detections(det.corners[:n], det.marker_ids, det.camera_names, det.fps)


def _warm(det, rig, layout, opt: EngineOptions) -> float:
    """Compile on two session lengths (torch.compile recompiles once with dynamic shapes), outside the timing."""
    t0 = time.perf_counter()
    for n in (50, 2 * opt.chunk_frames + 100):
        run_engine(_subset(det, min(n, det.shape[0])), rig, layout, opt)
    return time.perf_counter() - t0


def bench_ratio(args) -> dict:
    sess = simulate_session(SimConfig(n_frames=args.frames, n_cameras=args.cameras, seed=args.seed))
    det, rig, layout = sess.detections, sess.rig, sess.layout
    opt = EngineOptions(device=args.device, compile=args.compile)
    # rest: the engine without anything fused (the paper's selection); fused: the fused method alone on those
    # session tensors; default: the whole default engine (fused selection stage + the four methods)
    rest_opt = replace(opt, methods=REST, fused_selection=False)
    fused_opt = replace(opt, methods=("fused",))
    warm = _warm(det, rig, layout, opt) if args.compile else 0.0
    rest, fused, full = [], [], []
    for _ in range(args.repeat):
        _sync(args.device)
        t0 = time.perf_counter()
        res = run_engine(det, rig, layout, rest_opt)
        _sync(args.device)
        t1 = time.perf_counter()
        compute_angles(res.session, layout, fused_opt)
        _sync(args.device)
        t2 = time.perf_counter()
        run_engine(det, rig, layout, opt)
        _sync(args.device)
        t3 = time.perf_counter()
        rest.append(t1 - t0)
        fused.append(t2 - t1)
        full.append(t3 - t2)
    return {"frames": args.frames, "cameras": det.shape[1], "markers": det.shape[2],
            "visible_fraction": float(det.visible.mean()), "rest_s": min(rest), "fused_s": min(fused),
            "ratio": min(fused) / min(rest), "default_engine_s": min(full),
            "default_over_rest": min(full) / min(rest), "rest_runs_s": rest, "fused_runs_s": fused,
            "default_runs_s": full, "warmup_s": warm}


def _child_generate(args) -> None:
    sess = simulate_session(SimConfig(n_frames=args.big_frames, n_cameras=args.cameras, seed=args.seed))
    save_detections(Path(args.child_dir) / "detections.npz", sess.detections)
    save_rig(Path(args.child_dir) / "rig.json", sess.rig)
    print(json.dumps({"layout": sess.layout.name}))


def _child_engine(args) -> None:
    d = Path(args.child_dir)
    det, rig = load_detections(d / "detections.npz"), load_rig(d / "rig.json")
    layout = load_layout(args.layout)
    rss_input = _maxrss_gb()
    opt = EngineOptions(device=args.device, compile=args.compile)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        warm = _warm(det, rig, layout, opt) if args.compile else 0.0
        _sync(args.device)
        t0 = time.perf_counter()
        res = run_engine(det, rig, layout, opt)
        _sync(args.device)
        total = time.perf_counter() - t0
    print(json.dumps({"frames": det.shape[0], "engine_s": total, "warmup_s": warm, "rss_after_input_gb": rss_input,
                      "peak_rss_gb": _maxrss_gb(), "methods": list(res.angle_tensors)}))


#: engine stages timed by ``--stages`` (module attribute names the engine calls through)
_STAGES = {
    "tensorhand.engine": ["screen_detections", "corners_visible", "solve_visible_poses", "across_cameras_from_normals",
                          "select_along_time", "select_from_fused", "compute_angles", "fused_angles",
                          "_chunk_angles", "rest_relative_rotations", "zero_series", "_zero_on_fused_rest",
                          "selection_report", "angles_table"],
    "tensorhand.fused_stage": ["segment_offsets", "fused_poses", "_hypothesis_poses", "select_from_predicted",
                               "_fit_segments", "_selected_block", "select_along_time"],
    "tensorhand.fused": ["fuse_segment_poses", "initial_segment_poses", "marker_offsets"],
}


class _StageTimer:
    """Wraps the engine's stage functions: inclusive and exclusive (minus nested timed calls) seconds, calls."""

    def __init__(self) -> None:
        self.incl: dict[str, float] = {}
        self.excl: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self._stack: list[list[float]] = []
        import importlib
        for mod, names in _STAGES.items():
            m = importlib.import_module(mod)
            for n in names:
                setattr(m, n, self._wrap(n, getattr(m, n)))

    def _wrap(self, name, fn):
        def timed(*a, **k):
            self._stack.append([0.0])
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                dt = time.perf_counter() - t0
                nested = self._stack.pop()[0]
                if self._stack:
                    self._stack[-1][0] += dt
                self.incl[name] = self.incl.get(name, 0.0) + dt
                self.excl[name] = self.excl.get(name, 0.0) + dt - nested
                self.calls[name] = self.calls.get(name, 0) + 1
        return timed

    def take(self) -> dict:
        out = {n: {"incl_s": round(self.incl[n], 3), "excl_s": round(self.excl[n], 3), "calls": self.calls[n]}
               for n in sorted(self.incl, key=lambda n: -self.excl[n])}
        self.incl, self.excl, self.calls = {}, {}, {}
        return out


def _child_stages(args) -> None:
    """Stage timings of the default engine on the first n frames of the session, for each n of ``--stages``
    (one process: ratios between stages and sizes are comparable on a loaded machine)."""
    d = Path(args.child_dir)
    det, rig = load_detections(d / "detections.npz"), load_rig(d / "rig.json")
    layout = load_layout(args.layout)
    opt = EngineOptions(device=args.device, compile=args.compile)
    sizes = [int(x) for x in args.stages.split(",")]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        warm = _warm(det, rig, layout, opt) if args.compile else 0.0
        timer = _StageTimer()
        rows = []
        for n in sizes:
            sub = _subset(det, min(n, det.shape[0]))
            _sync(args.device)
            t0 = time.perf_counter()
            run_engine(sub, rig, layout, opt)
            _sync(args.device)
            rows.append({"frames": sub.shape[0], "engine_s": time.perf_counter() - t0, "stages": timer.take(),
                         "peak_rss_gb": _maxrss_gb()})
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    print(json.dumps({"warmup_s": warm, "runs": rows}))


def bench_stages(args) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        base = [sys.executable, __file__, "--child-dir", tmp, "--big-frames", str(max(int(x) for x in
                args.stages.split(","))), "--cameras", str(args.cameras), "--seed", str(args.seed), "--device",
                args.device, "--threads", str(args.threads), "--stages", args.stages]
        if not args.compile:
            base.append("--no-compile")
        gen = subprocess.run(base + ["--child", "generate"], capture_output=True, text=True, check=True)
        layout = json.loads(gen.stdout.strip().splitlines()[-1])["layout"]
        out = subprocess.run(base + ["--child", "stages", "--layout", layout], stdout=subprocess.PIPE, text=True,
                             check=True)  # stderr passes through: per-run lines, TORCH_LOGS=recompiles
        return json.loads(out.stdout.strip().splitlines()[-1])


def bench_big(args) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        base = [sys.executable, __file__, "--child-dir", tmp, "--big-frames", str(args.big_frames), "--cameras",
                str(args.cameras), "--seed", str(args.seed), "--device", args.device, "--threads", str(args.threads)]
        if not args.compile:
            base.append("--no-compile")
        gen = subprocess.run(base + ["--child", "generate"], capture_output=True, text=True, check=True)
        layout = json.loads(gen.stdout.strip().splitlines()[-1])["layout"]
        out = subprocess.run(base + ["--child", "engine", "--layout", layout], capture_output=True, text=True,
                             check=True)
        return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--big-frames", type=int, default=100_000)
    ap.add_argument("--cameras", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    ap.add_argument("--no-compile", dest="compile", action="store_false")
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    ap.add_argument("--stages", help="comma-separated frame counts: per-stage timings of the default engine "
                    "(one child process), written to bench_fused_stages.json instead of the benchmark")
    ap.add_argument("--child", choices=["generate", "engine", "stages"])
    ap.add_argument("--child-dir")
    ap.add_argument("--layout")
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    if a.child == "generate":
        _child_generate(a)
        return 0
    if a.child == "engine":
        _child_engine(a)
        return 0
    if a.child == "stages":
        _child_stages(a)
        return 0
    if a.stages:
        rep = {"stages": bench_stages(a), "compile": a.compile, "threads": a.threads, "torch": torch.__version__,
               "load_average_1_5_15": list(os.getloadavg()),
               "command": "python experiments/bench_fused.py " + " ".join(argv if argv is not None else sys.argv[1:])}
        for r in rep["stages"]["runs"]:
            print(f"{r['frames']} frames: {r['engine_s']:.1f} s; " + ", ".join(
                f"{k} {v['excl_s']:.2f}" for k, v in list(r["stages"].items())[:8]), flush=True)
        a.out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(a.out / "bench_fused_stages.json", json.dumps(rep, indent=2) + "\n")
        return 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ratio = bench_ratio(a) if a.frames > 0 else None
    if ratio:
        print(f"{ratio['frames']} frames x {ratio['cameras']} cameras x {ratio['markers']} markers: rest of the "
              f"engine {ratio['rest_s']:.2f} s, fused {ratio['fused_s']:.2f} s, ratio {ratio['ratio']:.2f}; "
              f"the default engine {ratio['default_engine_s']:.2f} s ({ratio['default_over_rest']:.2f}x the rest) "
              f"(compile={a.compile}, {torch.get_num_threads()} threads)", flush=True)
    big = bench_big(a) if a.big_frames > 0 else None
    if big:
        print(f"{big['frames']} frames, default methods (fused included): {big['engine_s']:.1f} s, peak RSS "
              f"{big['peak_rss_gb']:.2f} GB", flush=True)
    rep = {"ratio": ratio, "big": big, "compile": a.compile, "device": a.device, "torch": torch.__version__,
           "load_average_1_5_15": list(os.getloadavg()),
           "threads": torch.get_num_threads(), "machine": platform.platform(), "processor": platform.processor(),
           "command": "python experiments/bench_fused.py " + " ".join(argv if argv is not None else sys.argv[1:])}
    a.out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(a.out / "bench_fused.json", json.dumps(rep, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
