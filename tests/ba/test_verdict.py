"""BA with a verdict: refinement_verdict on reports, and on real refinements with the right and the wrong
board pattern (the board session is made with cv2.projectPoints, tests/ba/_fixture.py, not by the code
under test); ``tensorhand refine`` writes no rejected rig unless --force."""

import json
import sys
from pathlib import Path

import pytest

import tensorhand.ba as ba  # noqa: F401  (enables x64 first)
from tensorhand.ba.api import CAUSE_PATTERN, CAUSE_SYNC, refinement_verdict
from tensorhand.board import BoardSpec
from tensorhand.cli import main
from tensorhand.io import save_detections, save_rig

sys.path.insert(0, str(Path(__file__).parent))
from _fixture import make_board_session, perturb_rig  # noqa: E402


def _camera(board_after=(0.4, 0.2), marker_after=(1.4, 1.72), rms_after=0.3):
    return {"reprojection_before": {"rms_px": 2.0}, "reprojection_after": {"rms_px": rms_after},
           "registered_before": {"n": 5000, "mean_mm": 1.2, "sd_mm": 1.5, "mean_deg": 1.69},
           "registered_after": {"n": 5000, "mean_mm": marker_after[0], "mean_deg": marker_after[1]},
           "registered_board_before": {"n": 100, "mean_mm": 14.6, "sd_mm": 2.0, "mean_deg": 0.68, "sd_deg": 0.2},
           "registered_board_after": {"n": 100, "mean_mm": board_after[0], "sd_mm": 2.0, "mean_deg": board_after[1],
                                      "sd_deg": 0.2}}


def _report(board_after=(0.4, 0.2), marker_after=(1.4, 1.72), rms_after=0.3, success=True, cost=(10.0, 2.0)):
    cam = _camera(board_after, marker_after, rms_after)
    good = _camera((0.3, 0.1))
    ref = {"reprojection_before": {"rms_px": 1.0}, "reprojection_after": {"rms_px": 0.5}}
    return {"solver": {"success": success, "result": "successful" if success else "nonlinear_max_steps_reached",
                       "cost_before": cost[0], "cost_after": cost[1]},
            "cameras": {"cam0": cam, "cam1": ref, "cam2": good}}


def test_better_rig_is_accepted():
    v = refinement_verdict(_report())
    assert v.accepted and v.reasons == [] and v.causes == []
    assert v.checks["cam0"]["registered-marker distance (whole-board poses)"]["after"] == 0.4


def test_each_failure_names_the_camera_and_keeps_the_start():
    for kw, what in ((dict(board_after=(16.0, 0.2)), "whole-board"), (dict(board_after=(0.4, 0.8)), "whole-board"),
                     (dict(rms_after=2.5), "reprojection RMS"), (dict(marker_after=(1.4, 14.8)), "per-marker"),
                     (dict(marker_after=(27.6, 1.7)), "per-marker")):
        v = refinement_verdict(_report(**kw))
        assert not v.accepted and [c for c, _ in v.reasons] == ["cam0"] and what in v.reasons[0][1], (kw, v.reasons)
        assert "closed-form rig is kept" in v.message()


def test_noise_sized_rise_of_the_board_residual_is_plausible():
    """Whole-board residual 14.6 → 14.8 mm with SD 2 mm over 100 views: 0.2 < 2 SE (0.57 mm)."""
    assert refinement_verdict(_report(board_after=(14.8, 0.2))).accepted
    assert not refinement_verdict(_report(board_after=(15.4, 0.2))).accepted


def test_solver_and_cost_failures():
    v = refinement_verdict(_report(success=False))
    assert not v.accepted and v.reasons[0][0] is None and "did not converge" in v.reasons[0][1]
    assert "nonlinear_max_steps_reached" in v.reasons[0][1]
    long = _report(success=False)
    long["solver"]["result"] = "The maximum number of steps was reached in the nonlinear solver. The problem may not"
    assert "reached in the nonlinear solver')" in refinement_verdict(long).reasons[0][1]
    assert v.causes[0] == CAUSE_PATTERN                     # a diverged board solve: the pattern first
    v = refinement_verdict(_report(cost=(10.0, 12.0)))
    assert not v.accepted and "robust cost rose" in v.reasons[0][1]


def test_one_camera_worse_points_to_its_sync():
    v = refinement_verdict(_report(board_after=(15.4, 0.2)))
    assert v.causes[0].startswith(CAUSE_SYNC) and "'cam0'" in v.causes[0]


def test_hand_report_without_board_residuals():
    r = _report()
    for c in r["cameras"].values():
        for k in [k for k in c if k.startswith("registered")]:
            del c[k]
    assert refinement_verdict(r).accepted
    r["solver"]["cost_after"] = 20.0
    v = refinement_verdict(r)
    assert not v.accepted and "hand videos' synchronisation" in " ".join(v.causes)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """``tensorhand refine`` on a board printed with the legacy pattern: told the other pattern (without
    and with --force), then the printed one. One compilation (same shapes and settings), three solves."""
    tmp = tmp_path_factory.mktemp("verdict")
    printed = BoardSpec(legacy=True)
    det, rig, _, _ = make_board_session(n_frames=12, n_cams=3, noise_px=0.3, seed=5, board=printed)
    save_detections(tmp / "b.npz", det)
    save_rig(tmp / "start.json", perturb_rig(rig, rot_deg=1.0, trans_mm=3.0, size_rel=0.0, seed=2))
    out = {}
    for name, legacy, extra in (("wrong", False, []), ("forced", False, ["--force"]), ("right", True, [])):
        (tmp / f"{name}.board.json").write_text(json.dumps({"legacy": legacy}))
        args = ["refine", str(tmp / "b.npz"), "--rig", str(tmp / "start.json"), "--board",
                str(tmp / f"{name}.board.json"), "--out", str(tmp / f"{name}.json"), "--report",
                str(tmp / f"{name}.report.json"), "--max-steps", "20"] + extra
        rc = main(args)
        out[name] = dict(rc=rc, rig=tmp / f"{name}.json", report=json.loads((tmp / f"{name}.report.json").read_text()))
    return out


@pytest.mark.slow  # XLA compiles the solver once: 20-60 s of the file's time on 2 cores
def test_refine_with_the_printed_pattern_is_accepted(runs):
    r = runs["right"]
    assert r["rc"] == 0 and r["rig"].exists()
    assert r["report"]["verdict"]["accepted"] is True
    rig = json.loads(r["rig"].read_text())
    assert "verdict" in json.dumps(rig)


@pytest.mark.slow
def test_refine_with_the_other_pattern_writes_no_rig_and_names_the_pattern(runs):
    r = runs["wrong"]
    assert r["rc"] == 2 and not r["rig"].exists()
    v = r["report"]["verdict"]
    assert v["accepted"] is False and "legacy pattern" in v["likely_causes"][0], v
    assert set(r["report"]["cameras"]) == {"cam0", "cam1", "cam2"}       # before/after per camera, every run
    f = runs["forced"]
    assert f["rc"] == 1 and f["rig"].exists() and f["report"]["verdict"]["accepted"] is False
