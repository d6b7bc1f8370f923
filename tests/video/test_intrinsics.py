"""Intrinsics: real chessboard images (reference figures), rendered checkerboard video, YAML round trip."""

from pathlib import Path

import numpy as np
import pytest

from tensorhand.errors import InputError
from tensorhand.video.intrinsics import (Intrinsics, calibrate_from_images, calibrate_from_video, load_intrinsics,
                                         save_intrinsics, select_views)

DATA = Path(__file__).resolve().parents[1] / "data"

LEFT = sorted((DATA / "opencv_samples_stereo_chessboard").glob("left*.jpg"))


def test_real_images_match_reference_figures():
    assert len(LEFT) == 13
    # MANIFEST reference (findChessboardCorners + cornerSubPix 11×11): RMS 0.4087, fx 536.07, fy 536.02
    ref = calibrate_from_images(LEFT, (9, 6), subpix_win=11, distortion="k1k2p1p2k3", n_resamples=0)
    assert abs(ref.rms - 0.4087) < 0.003 and abs(ref.K[0, 0] - 536.07) < 0.2 and abs(ref.K[1, 1] - 536.02) < 0.2
    # default adaptive window (does not reach the neighbouring corners): lower error, same camera
    ours = calibrate_from_images(LEFT, (9, 6))
    assert ours.rms < ref.rms and abs(ours.K[0, 0] / 536.07 - 1) < 0.005
    assert ours.n_views == 13 and (ours.width, ours.height) == (640, 480)


def test_rendered_checkerboard_video_focal_within_1pct(rendered):
    v = rendered["dir"] / "videos" / "cam0_checker.mp4"
    intr = calibrate_from_video(v, (9, 6), 20.0)
    K = rendered["K"][0]
    assert abs(intr.K[0, 0] / K[0, 0] - 1) < 0.01 and abs(intr.K[1, 1] / K[1, 1] - 1) < 0.01
    assert abs(intr.K[0, 2] - K[0, 2]) < 5 and abs(intr.K[1, 2] - K[1, 2]) < 5
    assert intr.rms < 0.5


def test_yaml_round_trip_and_errors(tmp_path):
    i = Intrinsics(np.array([[500.0, 0, 320], [0, 501, 240], [0, 0, 1]]), np.array([-0.1, 0.01, 0, 0, 0]), 640, 480,
                   0.12, 20)
    save_intrinsics(tmp_path / "c.yaml", i, 25.0)
    j = load_intrinsics(tmp_path / "c.yaml")
    np.testing.assert_allclose(j.K, i.K)
    np.testing.assert_allclose(j.dist, i.dist)
    assert (j.width, j.height, j.n_views) == (640, 480, 20) and abs(j.rms - 0.12) < 1e-12
    with pytest.raises(InputError, match="camera 'c9'.*not found"):
        load_intrinsics(tmp_path / "none.yaml", "c9")
    (tmp_path / "bad.yaml").write_text("%YAML:1.0\n---\nfoo: 1\n")
    with pytest.raises(InputError, match="camera_matrix"):
        load_intrinsics(tmp_path / "bad.yaml")


def test_no_chessboard_is_a_clear_error():
    with pytest.raises(InputError, match="no 12x9 chessboard"):
        calibrate_from_images(LEFT[:2], (12, 9))


def test_select_views_spreads():
    f = np.concatenate([np.zeros((50, 2)), np.array([[5.0, 5.0], [-5.0, 5.0]])])
    idx = select_views(f, 3)
    assert 50 in idx and 51 in idx
