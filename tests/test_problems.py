"""The outcome checks of tensorhand.problems on small hand-made inputs (pure functions)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tensorhand.errors import InputError
from tensorhand.io import load_detections, load_rig
from tensorhand.problems import (
    Problem, check_angles, check_cameras_left, check_detections, check_registration, check_zero_window,
)
from tensorhand.synth import SimConfig, simulate_session, write_session


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim_problems")
    write_session(d, simulate_session(SimConfig(n_frames=6, n_cameras=3, seed=2)))
    return load_detections(d / "detections.npz"), load_rig(d / "rig.json"), load_rig(d / "rig_intrinsics.json")


def test_check_detections(sim):
    det, _, _ = sim
    ids = det.marker_ids.tolist()
    assert check_detections(det, ids, "d.npz") == []
    det.corners[:, 1:] = np.nan  # one camera still sees markers
    assert check_detections(det, ids, "d.npz") == []
    det.corners[:] = np.nan
    (p,) = check_detections(det, ids, "d.npz", hint="check `dictionary`")
    assert p.fatal and "no marker of the layout was detected" in p.message and "check `dictionary`" in p.message
    (p,) = check_detections(det, [i + 100 for i in ids], "d.npz")
    assert p.fatal and "none of its marker IDs" in p.message


def test_check_registration(sim):
    det, rig, rig_intr = sim
    assert check_registration(rig, det.camera_names) == []
    (p,) = check_registration(rig_intr, det.camera_names, hint="the board stage failed")
    assert p.fatal and repr(rig_intr.reference_camera) in p.message and "the board stage failed" in p.message
    assert check_registration(rig_intr, [rig_intr.reference_camera]) == []  # one camera: nothing to register


def test_check_cameras_left():
    why = [Problem("sync-hand", "camera 'b': no audio", camera="b")]
    (p,) = check_cameras_left(["a"], ["a", "b", "c"], "a", why)
    assert p.fatal and "no audio" in p.message and "'c'" in p.message
    assert check_cameras_left(["a", "c"], ["a", "b", "c"], "a") == []
    assert check_cameras_left(["a"], ["a"], "a") == []


def test_check_angles():
    n = 100
    df = pd.DataFrame({"method": ["pos"] * n + ["orient_mat"] * n, "variant": ["paper"] * n + ["mean"] * n,
                       "angle_deg": np.r_[np.where(np.arange(n) < 50, np.nan, 1.0),
                                          np.where(np.arange(n) < 51, np.nan, 1.0)]})
    (p,) = check_angles(df, 0.5, undecided_fraction=0.4)  # 50 % passes, 51 % does not
    assert p.fatal and "orient_mat (mean): 51.0 %" in p.message and "40.0 % of the visible entries" in p.message
    assert check_angles(df, 0.6) == []
    assert check_angles(df.iloc[:0])[0].fatal


def test_check_zero_window():
    check_zero_window((0, 9), 10, "d")
    check_zero_window("rest", 0, "d")
    with pytest.raises(InputError, match=r"--zero 5:10: .*0\.\.9"):
        check_zero_window((5, 10), 10, "d")
    check_zero_window((5, 10), 10, "d", approx=True)  # a container's estimate: the detection checks exactly
    with pytest.raises(InputError, match="about 10 frames"):
        check_zero_window((5, 20), 10, "d", approx=True)
