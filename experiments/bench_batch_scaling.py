"""Benchmark: a detection-bound study on the Ray backend with 1 and 2 workers, and on the local pool (issue 12).

The study: ``--sessions`` rendered sessions (``tensorhand.synth.rendered``, 3 cameras at ``--size``,
``--hand-frames`` hand and ``--board-frames`` board frames each; rendered once and kept under ``--renders``).
Each configuration — ``ray`` and ``local`` with each of ``--workers`` — runs the whole study with
:func:`tensorhand.batch.run_study` into a fresh output folder (nothing reused: every chunk is detected
again, every session processed again), ``--repeat`` times interleaved (the fastest run of each counts: a
shared machine's slow spells hit every configuration alike). Per run:

* *wall_s*: ``run_study`` alone (the backend is started before and shut down after; its start-up is
  reported apart as *backend_start_s*: a Ray instance takes seconds, a study of real sessions hours);
* *frames_per_s*: video frames the detection tasks covered (hand + board, all cameras) / *wall_s* — the
  throughput of the study;
* *detect_share*: detection task seconds / (detection + session task seconds), summed over the
  workers: how detection-bound the study is (the rest is ``process`` after detection: sync, board
  calibration, the engine, the outputs).

Ratio: frames/s with the most workers / with 1 worker, per backend (issue target: Ray 2 workers >= 1.7x).
Every run must give the same angle tables (checked against the first run: ``identical``).

Usage::

    .venv/bin/python experiments/bench_batch_scaling.py               # 3 sessions 1920x1080, ray+local, 1/2 workers
    .venv/bin/python experiments/bench_batch_scaling.py --repeat 2    # on a quiet machine
    .venv/bin/python experiments/bench_batch_scaling.py --sessions 2 --hand-frames 40 --size 960x540  # smoke

Writes ``experiments/results/bench_batch_scaling.json`` and ``.md`` (with the command, git HEAD, the
machine's CPU count and load average before and after: figures taken under load say so).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tensorhand.io._atomic import write_text_atomic  # noqa: E402

RESULTS = ROOT / "experiments" / "results"
#: process options of every session: plots, the HTML report and the marker-size refinement off (a few
#: seconds per session that do not grow with the video: what scales here is the detection).
DEFAULTS = {"plots": False, "report": False, "no-refine": True}


def _git_head() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _render(renders: Path, n: int, size: tuple[int, int], hand: int, board: int) -> list[Path]:
    """The study's sessions (rendered once: a folder with its session.yaml is reused)."""
    from tensorhand.synth.rendered import RenderConfig, render_session, small_sim_config

    W, H = size
    out = []
    for seed in range(1, n + 1):
        d = renders / f"s{seed}_{W}x{H}_{hand}h{board}b"
        if not (d / "session.yaml").is_file():
            t0 = time.perf_counter()
            shutil.rmtree(d, ignore_errors=True)
            # focal length scaled with the image: the markers cover the same fraction of it at every size
            cfg = small_sim_config(image_size=(W, H), focal_px=1000.0 * W / 960, seed=seed)
            render_session(d, cfg, RenderConfig(n_frames=hand, board_frames=board, checker_frames=0,
                                                checker_cameras=[], seed=seed))
            print(f"rendered {d.name} in {time.perf_counter() - t0:.0f} s", flush=True)
        out.append(d / "session.yaml")
    return out


def _one_core_tasks(on: bool) -> None:
    """Experiment knob: every detection task decodes without the decoder thread (``overlap=False``; the
    decoder's threading is the batch's own, ``tensorhand.batch.run.detection_task_decoding``). On Ray this is
    now the default (one CPU per task, single-threaded decoding); on the local pool it only removes the
    decoder thread."""
    import tensorhand.batch.run as run
    from tensorhand.batch.plan import plan_session
    from tensorhand.video.frames import DecoderThreading

    def one_core(*args, **kwargs):
        plan = plan_session(*args, **kwargs)
        for t in plan.tasks:
            t.kwargs.update(decoder=DecoderThreading("NONE"), overlap=False)
        return plan

    run.plan_session = one_core if on else plan_session


def _run(kind: str, workers: int, study, out: Path, task_frames: int) -> dict:
    import pandas as pd

    from tensorhand.batch import make_backend, run_study

    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    backend = make_backend(kind, workers)
    t_start = time.perf_counter() - t0
    try:
        t1 = time.perf_counter()
        res = run_study(study, out, backend, quiet=True, task_frames=task_frames)
        wall = time.perf_counter() - t1
    finally:
        backend.shutdown()
    bad = [f"{s.name}: {s.reason}" for s in res.sessions if s.status != "done"]
    if bad:
        raise SystemExit(f"{kind} {workers}: sessions not done: {bad}")
    frames = sum(s.frames_detected for s in res.sessions)
    det = sum(s.detection_wall_s for s in res.sessions)
    ses = sum(s.wall_s for s in res.sessions)
    angles = {s.name: pd.read_parquet(out / s.name / "angles.parquet") for s in res.sessions}
    return {"backend": kind, "workers": workers, "wall_s": wall, "backend_start_s": t_start,
            "frames": frames, "frames_per_s": frames / wall, "detection_task_s": det, "session_task_s": ses,
            "detect_share": det / (det + ses) if det + ses > 0 else None, "tasks": res.submitted,
            "_angles": angles}


def _same(a: dict, b: dict) -> bool:
    import pandas as pd

    try:
        for k in a:
            pd.testing.assert_frame_equal(a[k], b[k])
    except (AssertionError, KeyError):
        return False
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sessions", type=int, default=3)
    ap.add_argument("--size", default="1920x1080", help="WxH of every camera (px)")
    ap.add_argument("--hand-frames", type=int, default=150)
    ap.add_argument("--board-frames", type=int, default=40)
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    ap.add_argument("--backends", default="ray,local")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--task-frames", type=int, default=64,
                    help="frames per detection task (the batch's default is 1800, a minute of video: the short "
                         "test videos are cut as finely as a real session's, so that the workers stay busy)")
    ap.add_argument("--renders", type=Path, default=Path("/work/renders/batch_scaling"))
    ap.add_argument("--name", default="bench_batch_scaling", help="results file stem")
    ap.add_argument("--render-only", action="store_true", help="render the sessions and stop")
    ap.add_argument("--one-core-tasks", action="store_true",
                    help="detection tasks decode without the decoder thread (see _one_core_tasks; on Ray the default)")
    a = ap.parse_args(argv)
    W, H = (int(v) for v in a.size.lower().split("x"))
    workers = [int(w) for w in a.workers.split(",")]
    backends = [b.strip() for b in a.backends.split(",")]

    from tensorhand.batch import study_from_paths

    a.renders.mkdir(parents=True, exist_ok=True)
    paths = _render(a.renders, a.sessions, (W, H), a.hand_frames, a.board_frames)
    if a.render_only:
        return 0
    study = study_from_paths(paths, DEFAULTS)
    _one_core_tasks(a.one_core_tasks)
    load_before = os.getloadavg()
    runs: list[dict] = []
    reference = None
    for r in range(a.repeat):
        for kind in backends:
            for w in workers:
                res = _run(kind, w, study, a.renders / "runs" / f"{kind}_{w}", a.task_frames)
                angles = res.pop("_angles")
                reference = reference if reference is not None else angles
                res["identical"] = _same(angles, reference)
                res["repeat"] = r
                runs.append(res)
                print(f"{kind:5s} {w} workers: {res['wall_s']:7.1f} s, {res['frames_per_s']:6.1f} frames/s, "
                      f"detection {100 * res['detect_share']:.0f} % of task time, identical {res['identical']}",
                      flush=True)
    load_after = os.getloadavg()
    best = {}
    for res in runs:
        k = (res["backend"], res["workers"])
        if k not in best or res["wall_s"] < best[k]["wall_s"]:
            best[k] = res
    ratios = {}
    for kind in backends:
        if (kind, 1) in best and (kind, max(workers)) in best and max(workers) > 1:
            ratios[kind] = best[(kind, max(workers))]["frames_per_s"] / best[(kind, 1)]["frames_per_s"]
    cmd = "python experiments/bench_batch_scaling.py " + " ".join(argv if argv is not None else sys.argv[1:])
    doc = {
        "command": cmd.strip(), "git_head": _git_head(), "cpu_count": os.cpu_count(),
        "python": platform.python_version(), "load_avg_before": load_before, "load_avg_after": load_after,
        "study": {"sessions": a.sessions, "cameras": 3, "size": [W, H], "hand_frames": a.hand_frames,
                  "board_frames": a.board_frames, "process_options": DEFAULTS,
                  "task_frames": a.task_frames, "one_core_tasks": a.one_core_tasks},
        "runs": runs, "best": [best[k] for k in sorted(best)],
        "ratio_max_over_1_worker": ratios, "target_ray_ratio": 1.7,
        "all_identical": all(r["identical"] for r in runs),
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    write_text_atomic(RESULTS / f"{a.name}.json", json.dumps(doc, indent=2) + "\n")
    loaded = max(load_before[0], load_after[0]) > 0.5 * (os.cpu_count() or 1)
    lines = [
        "# Batch scaling: Ray and local backends, 1 vs more workers", "",
        f"`{doc['command']}` at {doc['git_head']}; {doc['cpu_count']} CPUs; load average (1 min) "
        f"{load_before[0]:.1f} before, {load_after[0]:.1f} after"
        + (" — **taken under load** (the machine was shared), not a quiet figure." if loaded else "."), "",
        f"Study: {a.sessions} rendered sessions, 3 cameras at {W}x{H}, {a.hand_frames} hand + {a.board_frames} "
        f"board frames each; process options {DEFAULTS}; detection tasks of {a.task_frames} frames"
        + (" decoding single-threaded without the decoder thread (--one-core-tasks)" if a.one_core_tasks else
           " with the batch's decoding (tensorhand.batch.run.detection_task_decoding: on Ray one CPU per task, "
              "single-threaded without the decoder thread; locally the worker's share of the cores, a decoder "
              "thread beside the detector)") + "; "
        "fresh output folder per run (nothing reused). "
        f"Fastest of {a.repeat} interleaved run(s) per configuration.", "",
        "| backend | workers | wall s | video frames | frames/s | detection share | backend start s | identical |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for res in doc["best"]:
        lines.append(f"| {res['backend']} | {res['workers']} | {res['wall_s']:.1f} | {res['frames']} | "
                     f"{res['frames_per_s']:.1f} | {100 * res['detect_share']:.0f} % | "
                     f"{res['backend_start_s']:.1f} | {res['identical']} |")
    lines += ["", "Throughput ratio, most workers / 1 worker: " + (", ".join(
        f"{k} {v:.2f}x" for k, v in ratios.items()) or "n/a") + f" (target for Ray: >= {doc['target_ray_ratio']}x).",
        "", "*frames/s*: video frames detected (hand + board, every camera) per second of `run_study` wall time; "
        "*detection share*: detection task seconds / (detection + session task seconds), summed over workers."]
    write_text_atomic(RESULTS / f"{a.name}.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
