"""experiments/paper: the analysis functions on known inputs and the quick path of run.py (CI smoke test)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

PAPER = Path(__file__).resolve().parents[2] / "experiments" / "paper"
sys.path.insert(0, str(PAPER))

import _paper_common as C  # noqa: E402
import range_tilt  # noqa: E402  (experiments/paper/range_tilt.py)


@pytest.mark.parametrize("theta", [0.0, 32.0, 90.0])
def test_two_segment_scene_has_the_set_angle(theta):
    pos = C.envelope_positions(False)
    tilts = np.random.default_rng(0).uniform(-20, 20, (len(pos), 2))
    R, t = C.two_segment_scene(9.0, theta, pos, tilts)
    # the markers' true poses: every angle definition gives the set angle
    np.testing.assert_allclose(C.vec_angle_deg(t[:, 1] - t[:, 0], t[:, 3] - t[:, 2]), theta, atol=1e-5)  # arccos near 0: ~1e-6 deg of rounding
    np.testing.assert_allclose(C.vec_angle_deg(R[:, 0, :, 0], R[:, 2, :, 0]), theta, atol=1e-5)  # arccos near 0: ~1e-6 deg of rounding
    np.testing.assert_allclose(C.flex_deg(R[:, 0], R[:, 2]), theta, atol=1e-5)  # arccos near 0: ~1e-6 deg of rounding
    # both segments face the camera (their normals point back toward it)
    assert (np.einsum("pmi,pmi->pm", R[..., :, 2], t) < 0).all()


def test_measurable_range_is_the_contiguous_span_around_zero():
    tilts = np.arange(-80.0, 81.0, 10.0)
    ok = np.abs(tilts) <= 60
    ok[0] = True  # an isolated success beyond a failure does not extend the range
    assert range_tilt.measurable_range(tilts, ok) == (-60.0, 60.0)
    ok[tilts == 0] = False
    lo, hi = range_tilt.measurable_range(tilts, ok)
    assert np.isnan(lo) and np.isnan(hi)


def test_oracle_picks_the_solution_nearer_the_true_normal():
    R_true = np.eye(3)[None, None]
    flip = C.rot_y(30.0)
    R = np.stack([flip, np.eye(3)])[None, None]  # u = 0 is the wrong one
    assert C.oracle_u(R, R_true)[0, 0] == 1


def test_run_quick_renders_detects_and_reports(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("paper_run", PAPER / "run.py")  # "run" is too common a name
    run = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(run)

    assert run.main(["--out", str(tmp_path), "--quick", "--only", "repeatability"]) == 0
    rep = (tmp_path / "REPORT.md").read_text()
    assert "## Repeatability" in rep and "Paper:" in rep and "Agreement:" in rep
    assert (tmp_path / "repeatability.png").stat().st_size > 1000
    import json

    rows = json.loads((tmp_path / "repeatability.json").read_text())["rows"]
    r9 = next(r for r in rows if r["size_mm"] == 9.0)
    assert r9["detected"] > 0
    assert r9["orient_x_oracle"][0] < 5.0  # a straight joint (truth 0°) measured by orient-x
