"""``tensorhand simulate`` and the CLI frame."""

import numpy as np

from tensorhand.cli import build_parser, main
from tensorhand.io import load_detections, load_rig


def test_help_lists_simulate(capsys):
    p = build_parser()
    assert "simulate" in p.format_help()


def test_simulate_writes_the_session(tmp_path, capsys):
    out = tmp_path / "sim"
    rc = main(["simulate", str(out), "--frames", "15", "--cameras", "3", "--hand", "left", "--seed", "4",
               "--noise", "0.5", "--board-frames", "12"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "entries visible" in text and "cameras per seen marker" in text
    det = load_detections(out / "detections.npz")
    assert det.corners.shape[:2] == (15, 3)
    assert load_rig(out / "rig.json").reference_camera == "cam1"
    bdet = load_detections(out / "board_detections.npz")
    assert bdet.corners.shape[:2] == (12, 3)
    with np.load(out / "truth.npz") as z:
        assert float(z["handedness_sign"]) == -1.0


def test_simulate_no_board_and_bad_args(tmp_path, capsys):
    out = tmp_path / "nob"
    assert main(["simulate", str(out), "--frames", "5", "--cameras", "2", "--no-board"]) == 0
    assert (out / "detections.npz").exists() and not (out / "board_detections.npz").exists()
    assert main(["simulate", str(tmp_path / "bad"), "--frames", "0"]) == 2
    assert "error" in capsys.readouterr().err
