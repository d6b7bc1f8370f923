"""Argument checks of print-board, print-markers, render-session, simulate, calibrate-intrinsics, demo and
intercalibrate: every bad value is refused before any work with exit code 2 and a message naming the
option (never a traceback, never an internal error)."""

import os
from pathlib import Path

import pytest

from tensorhand.cli import main


@pytest.fixture
def afile(tmp_path) -> Path:
    """A plain file, used where a folder is expected."""
    p = tmp_path / "afile"
    p.write_text("x")
    return p


def _run(argv, capsys):
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err
    return rc, err


CASES = [
    # print-board
    (["print-board", "--squares", "30x40", "--out", "{tmp}/b.pdf"], "--squares 30x40: the board holds 600 markers"),
    (["print-board", "--squares", "8x10x3", "--out", "{tmp}/b.pdf"], "argument --squares"),
    (["print-board", "--squares", "1x10", "--out", "{tmp}/b.pdf"], "argument --squares"),
    (["print-board", "--square-mm", "0", "--out", "{tmp}/b.pdf"], "argument --square-mm"),
    (["print-board", "--square-mm", "nan", "--out", "{tmp}/b.pdf"], "argument --square-mm"),
    (["print-board", "--marker-mm", "20", "--out", "{tmp}/b.pdf"], "--marker-mm 20 must be smaller than --square-mm"),
    (["print-board", "--square-mm", "1000", "--marker-mm", "10", "--out", "{tmp}/b.pdf"], "larger than A0"),
    (["print-board", "--dictionary", "FOO", "--out", "{tmp}/b.pdf"], "argument --dictionary: unknown ArUco"),
    (["print-board", "--out", "{tmp}"], "--out"),
    (["print-board", "--out", "{afile}/b.pdf"], "is a file, not a folder"),
    # print-markers
    (["print-markers", "--size-mm", "0", "--out", "{tmp}/m.pdf"], "argument --size-mm"),
    (["print-markers", "--size-mm", "inf", "--out", "{tmp}/m.pdf"], "argument --size-mm"),
    (["print-markers", "--dictionary", "DICT_APRILTAG_16h5", "--out", "{tmp}/m.pdf"], "uses IDs up to 39"),
    (["print-markers", "--layout", "nosuch", "--out", "{tmp}/m.pdf"], "unknown layout 'nosuch'"),
    (["print-markers", "--out", "{afile}/m.pdf"], "--out"),
    # render-session
    (["render-session", "{tmp}/r", "--cameras", "0"], "argument --cameras"),
    (["render-session", "{tmp}/r", "--frames", "0"], "argument --frames"),
    (["render-session", "{tmp}/r", "--frames", "5000000"], "argument --frames"),
    (["render-session", "{tmp}/r", "--board-frames", "-3"], "argument --board-frames"),
    (["render-session", "{tmp}/r", "--checker-frames", "0"], "argument --checker-frames"),
    (["render-session", "{tmp}/r", "--size", "100000x100000"], "argument --size"),
    (["render-session", "{tmp}/r", "--size", "abc"], "argument --size"),
    (["render-session", "{tmp}/r", "--focal-px", "-5"], "argument --focal-px"),
    (["render-session", "{tmp}/r", "--marker-mm", "0"], "argument --marker-mm"),
    (["render-session", "{tmp}/r", "--distance-mm", "-1"], "argument --distance-mm"),
    (["render-session", "{tmp}/r", "--seed", "-1"], "argument --seed"),
    (["render-session", "{tmp}/r", "--calibrate-from-video", "camX"], "--calibrate-from-video 'camX': unknown camera"),
    (["render-session", "{afile}/r"], "is a file, not a folder"),
    # simulate
    (["simulate", "{tmp}/s", "--frames", "0"], "argument --frames"),
    (["simulate", "{tmp}/s", "--cameras", "0"], "argument --cameras"),
    (["simulate", "{tmp}/s", "--frames", "1000000000"], "argument --frames: expected a whole number in [1, 1000000]"),
    (["simulate", "{tmp}/s", "--noise", "nan"], "argument --noise"),
    (["simulate", "{tmp}/s", "--noise", "-1"], "argument --noise"),
    (["simulate", "{tmp}/s", "--intrinsics-error", "-2"], "argument --intrinsics-error"),
    (["simulate", "{tmp}/s", "--seed", "-1"], "argument --seed"),
    (["simulate", "{tmp}/s", "--video", "--frames", "0"], "argument --frames"),
    (["simulate", "{afile}/s"], "is a file, not a folder"),
    # calibrate-intrinsics (checked before the video is scanned)
    (["calibrate-intrinsics", "{tmp}/v.mp4", "--square-mm", "0", "--out", "{tmp}/c.yaml"], "argument --square-mm"),
    (["calibrate-intrinsics", "{tmp}/v.mp4", "--inner", "1x9", "--out", "{tmp}/c.yaml"], "argument --inner"),
    (["calibrate-intrinsics", "{tmp}/v.mp4", "--max-views", "0", "--out", "{tmp}/c.yaml"], "argument --max-views"),
    (["calibrate-intrinsics", "{tmp}/v.mp4", "--scan-frames", "0", "--out", "{tmp}/c.yaml"], "argument --scan-frames"),
    (["calibrate-intrinsics", "{tmp}/v.mp4", "--rms-warn", "-1", "--out", "{tmp}/c.yaml"], "argument --rms-warn"),
    (["calibrate-intrinsics", "{tmp}/v.mp4", "--out", "{afile}/c.yaml"], "--out"),
    (["calibrate-intrinsics", "{tmp}/v.mp4", "--out", "{tmp}/c.yaml"], "v.mp4: video file not found"),
    # demo
    (["demo", "--frames", "0"], "argument --frames"),
    (["demo", "--frames", "1e9"], "argument --frames"),
    (["demo", "--cameras", "0"], "argument --cameras"),
    (["demo", "--noise", "nan"], "argument --noise"),
    (["demo", "--board-frames", "0"], "argument --board-frames"),
    (["demo", "--seed", "-1"], "argument --seed"),
    (["demo", "--device", "tpu"], "argument --device: expected a torch device"),
    (["demo", "--out", "{afile}"], "--out"),
    # intercalibrate
    (["intercalibrate", "{tmp}/none.npz", "--rig", "{tmp}/r.json", "--out", "{tmp}/o.json", "--min-shared", "0"],
     "argument --min-shared"),
    (["intercalibrate", "{tmp}/none.npz", "--rig", "{tmp}/r.json", "--out", "{tmp}/o.json", "--device", "tpu"],
     "argument --device"),
    (["intercalibrate", "{tmp}/none.npz", "--rig", "{tmp}/r.json", "--out", "{afile}/o.json"], "--out"),
    (["intercalibrate", "{tmp}/none.npz", "--rig", "{tmp}/r.json", "--out", "{tmp}/o.json"], "none.npz"),
]


@pytest.mark.parametrize("argv,fragment", CASES, ids=[" ".join(c[0][:3]) for c in CASES])
def test_bad_argument_exit_2_naming_the_option(argv, fragment, tmp_path, afile, capsys):
    subs = {"{tmp}": str(tmp_path), "{afile}": str(afile)}

    def fill(a: str) -> str:
        for k, v in subs.items():
            a = a.replace(k, v)
        return a

    rc, err = _run([fill(a) for a in argv], capsys)
    assert rc == 2, err
    assert fill(fragment) in err
    assert "Traceback" not in err and "internal error" not in err
    assert not list(tmp_path.glob("*.pdf")) and not (tmp_path / "r").exists() and not (tmp_path / "s").exists()


def test_unwritable_output_folder_refused_before_work(tmp_path, capsys, monkeypatch):
    """A read-only --out folder (root can write anywhere, so os.access is what the check asks)."""
    import tensorhand.cli._args as ci

    ro = tmp_path / "ro"
    ro.mkdir()
    real = os.access
    monkeypatch.setattr(ci.os, "access", lambda p, mode: False if Path(p) == ro else real(p, mode))
    rc, err = _run(["print-board", "--out", ro / "b.pdf"], capsys)
    assert rc == 2 and f"--out {ro / 'b.pdf'}: the folder {ro} is not writable" in err
    rc, err = _run(["simulate", ro, "--frames", "5"], capsys)
    assert rc == 2 and "not writable" in err


def test_print_board_valid_values_still_write(tmp_path, capsys):
    rc, err = _run(["print-board", "--squares", "30x40", "--dictionary", "DICT_4X4_1000", "--square-mm", "6",
                    "--marker-mm", "4.5", "--out", tmp_path / "b.pdf"], capsys)
    assert rc == 0, err
    assert (tmp_path / "b.pdf").read_bytes()[:4] == b"%PDF"


def test_intercalibrate_refuses_hand_detections_as_a_board(tmp_path, capsys):
    """`simulate` writes the hand's detections.npz and the board's board_detections.npz with the same
    marker IDs 0..39: intercalibrate of the board succeeds, of the hand is refused naming the file."""
    d = tmp_path / "sim"
    assert main(["simulate", str(d), "--frames", "40", "--cameras", "3", "--board-frames", "60", "--seed", "1"]) == 0
    capsys.readouterr()
    rc, err = _run(["intercalibrate", d / "detections.npz", "--rig", d / "rig_intrinsics.json",
                    "--board", d / "board.json", "--out", tmp_path / "rig_hand.json"], capsys)
    assert rc == 2, err
    assert f"board detections ({d / 'detections.npz'})" in err and "do not fit the board's geometry" in err
    assert not (tmp_path / "rig_hand.json").exists()
    rc, err = _run(["intercalibrate", d / "board_detections.npz", "--rig", d / "rig_intrinsics.json",
                    "--board", d / "board.json", "--out", tmp_path / "rig_board.json"], capsys)
    assert rc == 0, err
    assert (tmp_path / "rig_board.json").exists()
