"""A small simulated session and its result folder (tensorhand angles' files plus detections.npz and rig.json, as
tensorhand process leaves them), shared by the export tests; tests must not write into it."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture(scope="session")
def sim_result(tmp_path_factory) -> tuple[Path, Path]:
    """(simulation folder with truth.npz, result folder): 60 frames, 3 cameras, noise-free corners, seed 11."""
    from tensorhand.engine import EngineOptions, run_engine
    from tensorhand.io import load_detections, load_rig
    from tensorhand.io.outputs import write_outputs
    from tensorhand.layout import load_layout
    from tensorhand.synth import SimConfig, simulate_session, write_session

    sim = tmp_path_factory.mktemp("export_sim")
    write_session(sim, simulate_session(SimConfig(n_frames=60, n_cameras=3, seed=11, pixel_noise_px=0.0)))
    res = tmp_path_factory.mktemp("export_result")
    det, rig = load_detections(sim / "detections.npz"), load_rig(sim / "rig.json")
    out = run_engine(det, rig, load_layout("right_hand"), EngineOptions(progress=False))
    write_outputs(res, out, csv=False)
    for name in ("detections.npz", "rig.json"):
        shutil.copy(sim / name, res / name)
    return sim, res
