"""Result directories for the report tests: a rendered session through ``tensorhand process`` and a simulated
one through ``tensorhand angles`` (no sync, rig or board files). Both are made with the command line, once per
test run, and never written into by the tests."""

from pathlib import Path

import pytest

from tensorhand.cli import main


@pytest.fixture(scope="session")
def rendered_result(tmp_path_factory) -> Path:
    """A small rendered session (3 cameras, 960×540, 24 hand / 24 board frames, cam0 calibrated from its
    checkerboard video) processed with the closed-form rig (``--no-refine``: no bundle-adjustment compile)."""
    d = tmp_path_factory.mktemp("report_rendered")
    assert main(["render-session", str(d / "session"), "--frames", "24", "--board-frames", "24",
                 "--checker-frames", "12", "--calibrate-from-video", "cam0", "--seed", "3"]) == 0
    out = d / "result"
    assert main(["process", str(d / "session" / "session.yaml"), "--out", str(out), "--no-refine", "--jobs", "1",
                 "--no-plots", "--quiet"]) == 0
    return out


@pytest.fixture(scope="session")
def angles_result(sim_cli, tmp_path_factory) -> Path:
    """``tensorhand angles`` on the shared simulated session: angles.parquet and selection.json only."""
    out = tmp_path_factory.mktemp("report_angles") / "result"
    assert main(["angles", str(sim_cli / "detections.npz"), "--rig", str(sim_cli / "rig.json"), "--out", str(out),
                 "--allow-partial", "--no-csv"]) == 0
    return out
