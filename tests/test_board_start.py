"""The start of a board bundle adjustment: the rig as given, or the closed form where extrinsics lack."""

import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from tensorhand.io.rig import CameraModel, Rig
from tensorhand.pipeline.calibration import board_start_rig

sys.path.insert(0, str(Path(__file__).parent / "ba"))
from _fixture import make_board_session  # noqa: E402


def _without_extrinsics(rig: Rig, name: str) -> Rig:
    c = rig.cameras[name]
    cams = dict(rig.cameras)
    cams[name] = CameraModel(name, c.K, c.dist, c.width, c.height, None, None, c.marker_size_mm)
    return Rig(rig.reference_camera, rig.marker_size_mm, cams)


def test_a_complete_rig_is_the_start_and_a_missing_camera_gets_the_closed_form():
    det, truth, board, _ = make_board_session(n_frames=10, n_cams=3, noise_px=0.2, seed=4)
    start, warn = board_start_rig(det, truth, board)
    assert start is truth and warn == []
    other = next(n for n in det.camera_names if n != truth.reference_camera)
    start, warn = board_start_rig(det, _without_extrinsics(truth, other), board)
    assert start.cameras[other].has_extrinsics
    assert repr(other) in warn[0] and "closed-form" in warn[0]
    # against the session's true extrinsics (which board_start_rig was not given for this camera)
    c, t = start.cameras[other], truth.cameras[other]
    angle = np.degrees(Rotation.from_matrix(c.R_to_ref @ t.R_to_ref.T).magnitude())
    assert angle < 0.5 and np.linalg.norm(c.T_to_ref - t.T_to_ref) < 5.0
