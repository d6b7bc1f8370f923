"""Benchmark of the bundle adjustment (tensorhand.ba) against scipy.

The same board-session problem (simulated 5-camera ChArUco video,
tensorhand.synth, 0.3 px corner noise, 1 % focal error in the rig,
starting extrinsics from the closed-form calibration and marker sizes
perturbed by ±5 %) is solved

* by ``tensorhand.ba.solver.solve`` (variable projection: batched inner
  Gauss–Newton pose solves, optimistix LM on the cameras fed the
  Schur-complement reduced system), and
* by ``scipy.optimize.least_squares(method="trf", jac_sparsity=...)`` on the
  full joint problem (cameras + every board pose), with the same residual
  function (the JAX one, jitted; Huber δ = 2 px as a residual transform),

from the same start; the final costs and wall times (compile time apart)
are reported, then the BA's time at several session lengths. Both use the
machine's default threading (XLA's CPU thread pool; scipy/NumPy BLAS);
the 1-minute load average before each run is recorded with the result.

Usage::

    python experiments/bench_ba.py --frames 500 2000 8000 --scipy-frames 500 2000

Writes ``experiments/results/bench_ba.json`` (updated after every run).
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from pathlib import Path

import numpy as np

import tensorhand.ba  # noqa: F401  (x64)
import jax
import jax.numpy as jnp
import scipy.sparse as sp
from scipy.optimize import least_squares

from tensorhand.ba.api import board_problem
from tensorhand.ba.problem import BAConfig, full_residuals, n_theta
from tensorhand.ba.solver import solve
from tensorhand.pipeline.calibration import calibrate_rig_from_board
from tensorhand.io.rig import CameraModel, Rig
from tensorhand.synth.config import SimConfig
from tensorhand.synth.session import simulate_board_session

OUT = Path(__file__).parent / "results" / "bench_ba.json"


def make_problem(n_frames: int, seed: int = 3):
    sb = simulate_board_session(SimConfig(n_frames=n_frames, intrinsics_error_rel=0.01, seed=seed))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cf, _ = calibrate_rig_from_board(sb.detections, sb.rig, sb.board)
    rng = np.random.default_rng(0)
    start = Rig(cf.reference_camera, cf.marker_size_mm, {
        n: CameraModel(n, c.K, c.dist, c.width, c.height, c.R_to_ref, c.T_to_ref,
                       cf.marker_size_mm * sb.truth["size_factor_ideal"][j] * (1 + 0.05 * rng.choice([-1, 1])))
        for j, (n, c) in enumerate(cf.cameras.items())})
    a, cfg, meta = board_problem(sb.detections, start, sb.board, cfg=BAConfig(loss="huber", loss_scale_px=2.0))
    return a, cfg, meta


def sparsity(a, nt: int) -> sp.csr_matrix:
    """(8 N + 0) × (nt + 6 G) pattern: each residual row sees its camera's parameters and its frame's pose."""
    N = int(a.obs_cam.shape[0])
    G = int(a.Ro0.shape[0])
    cam = np.asarray(a.obs_cam)
    grp = np.asarray(a.obs_group)
    ext = {int(c): k for k, c in enumerate(np.asarray(a.ext_free))}
    siz = {int(c): k for k, c in enumerate(np.asarray(a.size_free))}
    E = len(ext)
    cols_per_obs = []
    for n_c in range(int(a.fx.shape[0])):
        cols = []
        if n_c in ext:
            k = ext[n_c]
            cols += [3 * k + i for i in range(3)] + [3 * E + 3 * k + i for i in range(3)]
        if n_c in siz:
            cols.append(6 * E + siz[n_c])
        cols_per_obs.append(cols)
    rows, cols = [], []
    obs = np.arange(N)
    for k in range(8):
        r = k * N + obs
        for c_id in range(int(a.fx.shape[0])):
            m = cam == c_id
            for col in cols_per_obs[c_id]:
                rows.append(r[m])
                cols.append(np.full(m.sum(), col))
        for i in range(6):
            rows.append(r)
            cols.append(nt + 6 * grp + i)
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    return sp.csr_matrix((np.ones(rows.size, np.int8), (rows, cols)), shape=(8 * N, nt + 6 * G))


def run_scipy(a, cfg, xi_start: np.ndarray) -> dict:
    nt = n_theta(a)
    G = int(a.Ro0.shape[0])
    a2 = a
    f = jax.jit(lambda x: full_residuals(x[:nt], x[nt:].reshape(G, 1, 6), a2, cfg))
    x0 = np.concatenate([np.zeros(nt), np.asarray(xi_start).reshape(-1)])
    t0 = time.perf_counter()
    f(jnp.asarray(x0)).block_until_ready()
    t_c = time.perf_counter() - t0
    S = sparsity(a, nt)
    t0 = time.perf_counter()
    r = least_squares(lambda x: np.asarray(f(jnp.asarray(x))), x0, jac_sparsity=S, method="trf", x_scale="jac")
    t = time.perf_counter() - t0
    return {"cost": float(r.cost), "wall_s": t, "compile_s": t_c, "nfev": int(r.nfev), "status": int(r.status),
            "message": r.message}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, nargs="+", default=[500, 2000, 8000])
    p.add_argument("--scipy-frames", type=int, nargs="*", default=[500, 2000])
    args = p.parse_args()
    OUT.parent.mkdir(parents=True, exist_ok=True)
    results = json.loads(OUT.read_text()) if OUT.exists() else {}
    for F in sorted(set(args.frames) | set(args.scipy_frames)):
        a, cfg, meta = make_problem(F)
        load0 = os.getloadavg()[0]
        sol = solve(a, cfg)
        row = {"frames": F, "frames_used": int(a.Ro0.shape[0]), "observations": int(a.obs_cam.shape[0]),
               "residuals": 8 * int(a.obs_cam.shape[0]), "n_theta": n_theta(a),
               "machine": {"cpus": os.cpu_count(), "loadavg_1min_before_ba": load0,
                           "XLA_FLAGS": os.environ.get("XLA_FLAGS", ""),
                           "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "")},
               "ba": {"cost": sol.cost, "cost0": sol.cost0, "wall_s": sol.solve_s, "compile_s": sol.compile_s,
                      "outer_steps": sol.n_steps, "result": sol.result, "stages": sol.stages}}
        print(f"F={F}: BA cost {sol.cost:.6g} in {sol.solve_s:.2f} s (+ compile {sol.compile_s:.1f} s), "
              f"{sol.n_steps} outer steps, {sol.result}", flush=True)
        if F in args.scipy_frames:
            row["machine"]["loadavg_1min_before_scipy"] = os.getloadavg()[0]
            s = run_scipy(a, cfg, sol.xi_start)
            row["scipy_trf"] = s
            row["cost_ratio"] = sol.cost / s["cost"]
            row["speedup"] = s["wall_s"] / sol.solve_s
            print(f"F={F}: scipy trf cost {s['cost']:.6g} in {s['wall_s']:.2f} s ({s['nfev']} evaluations); "
                  f"cost ratio BA/scipy {row['cost_ratio']:.5f}, speed-up {row['speedup']:.1f}x", flush=True)
        results[str(F)] = row
        OUT.write_text(json.dumps(results, indent=2) + "\n")
    Fs = sorted(int(k) for k in results)
    if len(Fs) > 1:
        t = [results[str(k)]["ba"]["wall_s"] for k in Fs]
        print("scaling (BA wall time per frame, ms):", {k: round(1000 * v / k, 3) for k, v in zip(Fs, t)})


if __name__ == "__main__":
    main()
