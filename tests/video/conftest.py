"""A small rendered session shared by the video tests (rendered once per test run)."""

from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parents[1] / "data"


@pytest.fixture(scope="session")
def rendered(tmp_path_factory):
    """3 cameras, 960×540, 40 hand + 30 board frames; cam0 calibrates from its checkerboard video."""
    from tensorhand.synth.rendered import RenderConfig, render_session

    out = tmp_path_factory.mktemp("rendered")
    rc = RenderConfig(n_frames=40, board_frames=30, checker_frames=20, checker_cameras=["cam0"],
                      calibrate_from_video=["cam0"], seed=3)
    info = render_session(out, render=rc)
    info["dir"] = out
    return info
