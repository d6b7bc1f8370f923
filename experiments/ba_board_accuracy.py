"""Board-session accuracy of the bundle adjustment against the closed-form calibration.

Simulated 5-camera ChArUco session (tensorhand.synth, 0.3 px noise, 1 % focal
error in the rig → true per-camera size factors ≠ 1): the closed-form
calibration (tensorhand.pipeline.calibration.calibrate_rig_from_board) vs the BA started
from the closed-form extrinsics with marker sizes perturbed ±5 % around the
truth. Prints per camera the rotation / translation / size errors against the
truth, and the reprojection and registration (Table 2) residuals.

Usage: python experiments/ba_board_accuracy.py [N_FRAMES] [t2]
"""
import sys, time, warnings, pickle, numpy as np
warnings.simplefilter("ignore")
import tensorhand.ba as ba
from tensorhand.synth.session import simulate_board_session
from tensorhand.synth.config import SimConfig
from tensorhand.pipeline.calibration import calibrate_rig_from_board
from tensorhand.io.rig import Rig, CameraModel, save_rig, load_rig
import os
F = int(sys.argv[1]) if len(sys.argv) > 1 else 300
sb = simulate_board_session(SimConfig(n_frames=F, intrinsics_error_rel=0.01, seed=3))
tr = sb.truth
p = f"/tmp/tensorhand_cf_{F}.json"
if not os.path.exists(p):
    cf, rep = calibrate_rig_from_board(sb.detections, sb.rig, sb.board); save_rig(p, cf)
cf = load_rig(p)
rng = np.random.default_rng(0)
start = Rig(cf.reference_camera, cf.marker_size_mm, {n: CameraModel(n, c.K, c.dist, c.width, c.height, c.R_to_ref, c.T_to_ref,
        cf.marker_size_mm * sb.truth["size_factor_ideal"][j] * (1 + 0.05 * rng.choice([-1, 1]))) for j, (n, c) in enumerate(cf.cameras.items())})
t = time.time()
res = ba.refine_board_session(sb.detections, start, sb.board, table2=len(sys.argv) > 2)
print("total", time.time() - t, res.report["solver"], flush=True)
def err(rig):
    out = []
    for j, n in enumerate(sb.detections.camera_names):
        c = rig.cameras[n]
        dR = tr["R_to_ref"][j].T @ c.R_to_ref
        rot = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
        tr_e = np.linalg.norm(c.T_to_ref - tr["T_to_ref"][j])
        s = c.marker_size_mm / cf.marker_size_mm / tr["size_factor_ideal"][j] - 1
        out.append((n, rot, tr_e, 100 * s))
    return out
for a, b in zip(err(cf), err(res.rig)):
    print("%s closed: rot %.3f deg  T %.3f mm  size %+.3f %% | BA: rot %.4f  T %.4f  size %+.4f %%" % (a[0], *a[1:], *b[1:]))
for n, d in res.report["cameras"].items():
    print(n, d["reprojection_before"], d["reprojection_after"], d.get("registered_before"), d.get("registered_after"))
