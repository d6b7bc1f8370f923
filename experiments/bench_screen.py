"""Benchmark: the corner screening's cost against the engine it runs in (issue 10, item 3).

Same simulated input as ``bench_fused.py`` (``tensorhand.synth``, 5 cameras, 40 markers, default rig), F frames
(default 10,000). In one process, interleaved ``--repeat`` times (the fastest of each counting): ``screen`` =
:func:`tensorhand.engine.screen_detections` alone; ``engine`` = ``run_engine`` with the paper's three methods
and selection (``fused_selection=False``; screening included, as always). Reports both and the ratio.

Usage::

    .venv/bin/python experiments/bench_screen.py [--frames 10000] [--repeat 3] [--threads 1] [--compile]

Writes ``experiments/results/bench_screen.json`` (``bench_screen_compiled.json`` with ``--compile``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from tensorhand.engine import EngineOptions, run_engine, screen_detections  # noqa: E402
from tensorhand.io._atomic import write_text_atomic  # noqa: E402
from tensorhand.io.detections import Detections  # noqa: E402
from tensorhand.synth import SimConfig, simulate_session  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--compile", action="store_true", help="the engine's compile=True (the screening stays eager)")
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    sess = simulate_session(SimConfig(n_frames=a.frames, n_cameras=5, seed=0))
    opt = EngineOptions(methods=("pos", "orient_x", "orient_mat"), fused_selection=False, compile=a.compile)
    screen, engine = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for n in (50, sess.detections.shape[0]):  # warm-up (compiles on two lengths: dynamic shapes)
            run_engine(Detections(sess.detections.corners[:n], sess.detections.marker_ids,
                                  sess.detections.camera_names, sess.detections.fps), sess.rig, sess.layout, opt)
        for _ in range(a.repeat):
            t0 = time.perf_counter()
            _, sc, _ = screen_detections(sess.detections, sess.rig)
            t1 = time.perf_counter()
            run_engine(sess.detections, sess.rig, sess.layout, opt)
            t2 = time.perf_counter()
            screen.append(t1 - t0)
            engine.append(t2 - t1)
    rep = {"frames": a.frames, "visible_fraction": float(sess.detections.visible.mean()),
           "dropped": sum(sc["dropped_per_camera"].values()), "screen_s": min(screen), "engine_s": min(engine),
           "screen_over_engine": min(screen) / min(engine), "screen_runs_s": screen, "engine_runs_s": engine,
           "compile": a.compile, "threads": a.threads, "load_average_1_5_15": list(os.getloadavg()),
           "command": "python experiments/bench_screen.py " + " ".join(argv if argv is not None else sys.argv[1:])}
    print(f"{a.frames} frames: screening {rep['screen_s']:.2f} s, engine (paper methods, screening included) "
          f"{rep['engine_s']:.2f} s: {100 * rep['screen_over_engine']:.0f} % of it (compile={a.compile}, {a.threads} thread(s), "
          f"load {rep['load_average_1_5_15'][0]:.1f})")
    a.out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(a.out / ("bench_screen_compiled.json" if a.compile else "bench_screen.json"),
                      json.dumps(rep, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
