"""Board pattern auto-detection and board-spec checks (issue 15, item 2).

Rendered ChArUco videos (the renderer draws OpenCV's own board image, so the truth is the board it was given)
and a real ChArUco photo (OpenCV's tutorial, 5×7 squares, DICT_6X6_250).
"""

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from tensorhand.board import BoardSpec
from tensorhand.board_pattern import detect_board_pattern, layout_residual_px
from tensorhand.video.board_check import check_board_images, check_board_video
from tensorhand.errors import InputError
from tensorhand.synth.render import (DistortionMap, RenderCamera, background_texture, board_quad, board_texture,
                                     render_view, write_video)
from tensorhand.video.detect import DetectorSettings, detect_markers, make_detector

W, H = 960, 540
K = np.array([[1000.0, 0, W / 2 - 0.5], [0, 1000.0, H / 2 - 0.5], [0, 0, 1]])
DIST = np.array([-0.15, 0.04, 0, 0, 0])
REAL = Path(__file__).resolve().parent / "data" / "opencv_contrib_charuco" / "choriginal.jpg"
BOARD = BoardSpec(8, 10, 12.0, 9.0, "DICT_4X4_50")   # even squares_y: the two layouts differ


def _rot(rx, ry, rz):
    return cv2.Rodrigues(np.array([rx, ry, rz], np.float64))[0]


def _render(board: BoardSpec, path: Path, n: int = 6, seed: int = 0):
    """``n`` frames of ``board`` in front of a distorted 960×540 camera → (video path, grey frames)."""
    cam = RenderCamera("cam0", K, DIST, W, H)
    dm = DistortionMap.for_camera(cam)
    rng = np.random.default_rng(seed)
    bg = background_texture(*dm.ideal_size, rng)
    tex = board_texture(board)
    centre = np.array([board.squares_x, board.squares_y, 0]) * board.square_mm / 2
    frames = []
    for _ in range(n):
        R = _rot(*rng.uniform(-0.4, 0.4, 2), rng.uniform(-0.3, 0.3))
        t = np.array([*rng.uniform(-30, 30, 2), rng.uniform(330, 380)]) - R @ centre
        frames.append(render_view(cam, dm, bg, [tex], board_quad(R, t, tex, board), rng, 0.6, 2.0))
    write_video(path, iter(frames), 30.0, W, H, None)
    return path, frames


def _corners(frames, board: BoardSpec) -> np.ndarray:
    det = make_detector(DetectorSettings(board.dictionary))
    return np.stack([detect_markers(f, det, board.marker_ids) for f in frames])[:, None]  # (F, 1, M, 4, 2)


@pytest.fixture(scope="module")
def legacy_video(tmp_path_factory):
    return _render(dataclasses.replace(BOARD, legacy=True), tmp_path_factory.mktemp("b") / "legacy.mp4")


@pytest.fixture(scope="module")
def new_video(tmp_path_factory):
    return _render(BOARD, tmp_path_factory.mktemp("b") / "new.mp4", seed=1)


@pytest.mark.parametrize("printed_legacy", [True, False])
def test_the_wrong_legacy_value_is_detected_and_said(printed_legacy, legacy_video, new_video):
    _, frames = legacy_video if printed_legacy else new_video
    declared = dataclasses.replace(BOARD, legacy=not printed_legacy)
    c = _corners(frames, declared)                 # the IDs do not depend on the layout
    assert np.isfinite(c[..., 0, 0]).sum() >= 6 * 30
    pat = detect_board_pattern(c, declared, K[None], DIST[None], ["cam0"])
    assert pat.legacy is printed_legacy and pat.changed and pat.decided and pat.layouts_differ
    right, wrong = ("legacy", "new") if printed_legacy else ("new", "legacy")
    assert pat.residual_px[right] < 0.5 and pat.residual_px[wrong] > 10 * pat.residual_px[right]
    assert f"set legacy: {str(printed_legacy).lower()}" in pat.message()
    d = pat.to_dict()
    assert d["changed"] and d["camera_residual_px"][right]["cam0"] == pytest.approx(pat.residual_px[right])
    # declared right: kept, confirmed
    ok = detect_board_pattern(c, dataclasses.replace(BOARD, legacy=printed_legacy), K[None], DIST[None])
    assert ok.legacy is printed_legacy and not ok.changed and "confirmed" in ok.message()


def test_a_camera_filming_something_else_is_left_out(legacy_video):
    _, frames = legacy_video
    c = _corners(frames, BOARD)
    other = c[:, :, np.random.default_rng(0).permutation(40)]       # markers where the board has none
    pat = detect_board_pattern(np.concatenate([c, other, other], 1), BOARD, [K] * 3, [DIST] * 3, ["a", "b", "c"])
    assert pat.legacy and pat.decided and pat.misfit_cameras == ["b", "c"]
    assert "'b', 'c'" in pat.message() and pat.n_views == 6
    with pytest.raises(InputError, match="in any camera"):
        detect_board_pattern(other, BOARD, [K], [DIST])


def test_raw_pixels_still_tell_the_layouts_apart(legacy_video):
    _, frames = legacy_video
    pat = detect_board_pattern(_corners(frames, BOARD), BOARD)          # no intrinsics: distortion stays in
    assert pat.legacy and pat.residual_px["new"] > 3 * pat.residual_px["legacy"]


def test_wrong_squares_are_a_clear_error(legacy_video):
    path, frames = legacy_video
    swapped = BoardSpec(10, 8, 12.0, 9.0, "DICT_4X4_50")              # 40 markers too, other positions
    with pytest.raises(InputError, match=r"session.yaml: the board spec does not match.*10x8-square.*squares_x"):
        detect_board_pattern(_corners(frames, swapped), swapped, K[None], DIST[None])
    fewer = BoardSpec(8, 9, 12.0, 9.0, "DICT_4X4_50")                 # 36 markers: IDs 36..39 are not its
    with pytest.raises(InputError, match=r"keys 'squares_x', 'squares_y'.*\[36, 37, 38, 39\].*8x9-square"):
        check_board_video(path, fewer, "cam0", n_frames=6)
    assert check_board_video(path, dataclasses.replace(BOARD, legacy=True), "cam0")["ids_outside"] == []


def test_wrong_dictionary_is_a_clear_error(tmp_path):
    printed = BoardSpec(8, 10, 12.0, 9.0, "DICT_5X5_100")
    path, _ = _render(printed, tmp_path / "b5.mp4", n=3, seed=2)
    with pytest.raises(InputError, match=r"key 'dictionary'.*0 marker\(s\) of DICT_4X4_50.*DICT_5X5_50 fits"):
        check_board_video(path, BOARD, "cam0")
    assert check_board_video(path, printed, "cam0")["markers_seen"] >= 3 * 30


def test_real_charuco_photo():
    img = cv2.imread(str(REAL), cv2.IMREAD_GRAYSCALE)
    good = BoardSpec(5, 7, 40.0, 20.0, "DICT_6X6_250")
    c = _corners([img], good)
    assert np.isfinite(c[..., 0, 0]).sum() == 17
    pat = detect_board_pattern(c, good)
    assert not pat.layouts_differ and pat.decided and pat.residual_px["new"] < 1.0     # 5x7: one layout
    assert "same board" in pat.message()
    with pytest.raises(InputError, match="7x5-square"):
        detect_board_pattern(_corners([img], BoardSpec(7, 5, 40.0, 20.0, "DICT_6X6_250")),
                             BoardSpec(7, 5, 40.0, 20.0, "DICT_6X6_250"))
    with pytest.raises(InputError, match=r"key 'dictionary'.*17 of DICT_6X6 \(IDs 0–16\).*DICT_6X6_50 fits"):
        check_board_video(REAL, BoardSpec(5, 7, 40.0, 20.0, "DICT_4X4_50"))
    short = BoardSpec(5, 6, 40.0, 20.0, "DICT_6X6_250")                # one row short: IDs 15, 16 left over
    with pytest.raises(InputError, match=r"\[15, 16\]"):
        check_board_images([img], short)


def test_layout_residual_needs_four_markers():
    c = np.full((2, 3, 40, 4, 2), np.nan)
    obj = BOARD.marker_corners()[:, :, :2]
    c[0, 1, :5] = obj[:5] * 3 + 100                                      # a plane seen at 3 px/mm
    c[1, 2, :3] = obj[:3] * 3 + 100
    r = layout_residual_px(c, BOARD)
    assert r.shape == (2, 3) and r[0, 1] < 1e-6 and np.isnan(r).sum() == 5
    pat = detect_board_pattern(np.full((1, 1, 40, 4, 2), np.nan), BOARD)
    assert pat.n_views == 0 and pat.legacy == BOARD.legacy and not pat.decided
