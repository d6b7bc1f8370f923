"""The rig check on a simulated session (tensorhand.synth, 150 frames, 5 cameras, seed 1): each of two cameras
(cam1, and the reference cam2) rotated by 3° in the rig about a fixed axis; prints the flagged cameras, the
estimated rotation changes and the orient_mat / fused RMSE (absolute angles, deg) against the simulator's truth
with the true, the bumped and the recalibrated rig.

Usage: ``python experiments/rigcheck_sim.py``
"""

import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_rigcheck import bumped  # noqa: E402  (the tests' bump: the same construction)

from tensorhand.engine import EngineOptions, run_engine  # noqa: E402
from tensorhand.rigcheck import check_rig_on_detections, recalibrated_rig  # noqa: E402
from tensorhand.synth import SimConfig, simulate_session  # noqa: E402


def rmse(sim, rig, methods=("orient_mat", "fused")):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_engine(sim.detections, rig, sim.layout, EngineOptions(zero="absolute", methods=methods,
                                                                        progress=False))
    return {m: round(float(np.sqrt(np.nanmean((res.angle_tensors[m].numpy() - sim.truth["angles_orient_mat"]) ** 2))), 3)
            for m in methods}


def main() -> int:
    sim = simulate_session(SimConfig(n_frames=150, seed=1))
    t0 = time.perf_counter()
    chk = check_rig_on_detections(sim.detections, sim.rig)
    print(f"true rig: flagged {chk.flagged_names}, changes {chk.rotation_deg.numpy().round(3)} deg "
          f"({time.perf_counter() - t0:.1f} s); RMSE {rmse(sim, sim.rig)}")
    for name in ("cam1", sim.rig.reference_camera):
        rig = bumped(sim.rig, name, 3.0)
        chk = check_rig_on_detections(sim.detections, rig)
        print(f"{name} bumped 3 deg: flagged {chk.flagged_names}, changes {chk.rotation_deg.numpy().round(3)} deg; "
              f"RMSE bumped {rmse(sim, rig)}, recalibrated {rmse(sim, recalibrated_rig(rig, chk))}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
