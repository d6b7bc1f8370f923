"""The video CLI commands, end to end on small inputs."""

from pathlib import Path

import yaml

from tensorhand.cli import main
from tensorhand.video.intrinsics import load_intrinsics
from tensorhand.video.session import load_session

ROOT = Path(__file__).resolve().parents[2]
LEFT = sorted((ROOT / "tests" / "data" / "opencv_samples_stereo_chessboard").glob("left*.jpg"))


def test_print_commands(tmp_path, capsys):
    assert main(["print-markers", "--size-mm", "9", "--out", str(tmp_path / "m.pdf")]) == 0
    assert main(["print-board", "--squares", "5x7", "--square-mm", "20", "--marker-mm", "15",
                 "--out", str(tmp_path / "b.pdf")]) == 0
    assert (tmp_path / "m.pdf").read_bytes()[:4] == b"%PDF" and (tmp_path / "b.pdf").stat().st_size > 1000
    assert main(["print-markers", "--size-mm", "-1", "--out", str(tmp_path / "x.pdf")]) == 2
    assert "size-mm" in capsys.readouterr().err


def test_calibrate_intrinsics_cli(tmp_path, capsys):
    out = tmp_path / "left.yaml"
    assert main(["calibrate-intrinsics", *map(str, LEFT), "--inner", "9x6", "--out", str(out)]) == 0
    i = load_intrinsics(out)
    assert abs(i.K[0, 0] / 536.07 - 1) < 0.005 and i.rms < 0.41
    assert "RMS" in capsys.readouterr().out
    assert main(["calibrate-intrinsics", str(LEFT[0]), "--inner", "nine", "--out", str(out)]) == 2


def test_render_session_cli_writes_a_valid_session(tmp_path):
    out = tmp_path / "s"
    assert main(["render-session", str(out), "--cameras", "2", "--frames", "4", "--board-frames", "3",
                 "--size", "320x180"]) == 0
    s = load_session(out / "session.yaml")
    assert s.camera_names == ["cam0", "cam1"] and all(c.hand_video.exists() for c in s.cameras.values())


def test_example_session_config_is_valid():
    s = load_session(ROOT / "configs" / "sessions" / "example.yaml")
    assert len(s.cameras) == 5 and s.cameras["cam0"].checkerboard_video is not None
