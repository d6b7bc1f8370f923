"""A few raw frames of a board recording checked against the board spec (issue 15, item 2).

What the detections cannot show: marker IDs beyond the board's (a board with
more squares than declared) and markers of another dictionary.
:func:`check_board_images` looks at grey frames, :func:`check_board_video`
decodes a few from a board video (or reads one image file). The board record
is :class:`tensorhand.board.BoardSpec`; the layout (legacy / new pattern) is
told from the detections by :mod:`tensorhand.board_pattern`.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from ..board import BoardSpec, aruco_dictionary
from ..errors import InputError
from .media import iter_gray_frames, probe_video

__all__ = ["check_board_images", "check_board_video"]

#: Dictionaries tried (the largest of each family) when the board's own shows no marker.
_SURVEY_DICTIONARIES = ("DICT_4X4_1000", "DICT_5X5_1000", "DICT_6X6_1000", "DICT_7X7_1000", "DICT_ARUCO_ORIGINAL",
                        "DICT_APRILTAG_36h11")


def _detect_ids(gray: np.ndarray, dictionary: str) -> np.ndarray:
    det = cv2.aruco.ArucoDetector(aruco_dictionary(dictionary), cv2.aruco.DetectorParameters())
    _, ids, _ = det.detectMarkers(gray)
    return np.zeros(0, np.int64) if ids is None else np.asarray(ids).reshape(-1).astype(np.int64)


def _smallest_dictionary(family: str, max_id: int) -> str:
    """``DICT_5X5_1000`` and 37 → ``DICT_5X5_50``: the smallest predefined one holding IDs up to ``max_id``."""
    if not family.endswith("_1000"):
        return family
    for n in (50, 100, 250, 1000):
        if max_id < n:
            return family.replace("_1000", f"_{n}")
    return family


def check_board_images(images: "list[np.ndarray]", board: BoardSpec, source: str = "session.yaml",
                       what: str = "the board video") -> dict:
    """Check a few raw frames of a board recording against the board spec (IDs and dictionary).

    Args:
        images: uint8 (H, W) grey frames.
        board: the declared board.
        source: where the spec comes from; what: the frames' origin (both for messages).

    Returns:
        ``{"frames", "markers_seen", "ids_outside": sorted IDs beyond the board's, "dictionary"}``.

    Raises:
        InputError: naming the key of ``source``: ``dictionary`` when no (or hardly any) marker of the
            board's dictionary is seen but markers of another are (and which one fits); ``squares_x`` /
            ``squares_y`` when 5 % or more (and at least 2) of the markers seen carry IDs the board does not
            have (a board with more squares than declared).
    """
    board_ids = set(board.marker_ids.tolist())
    ids = [_detect_ids(g, board.dictionary) for g in images]
    all_ids = np.concatenate(ids) if ids else np.zeros(0, np.int64)
    inside = int(np.isin(all_ids, list(board_ids)).sum())
    outside = sorted(set(all_ids.tolist()) - board_ids)
    n_out = int(all_ids.size - inside)
    if inside < 4 * max(1, len(images)) and images:
        survey = {}
        for d in _SURVEY_DICTIONARIES:
            if d.split("_")[1] == board.dictionary.split("_")[1]:
                continue
            got = np.concatenate([_detect_ids(g, d) for g in images])
            survey[d] = got
        best = max(survey, key=lambda d: survey[d].size) if survey else None
        if best is not None and survey[best].size >= max(8, 5 * all_ids.size):
            fit = _smallest_dictionary(best, int(survey[best].max()))
            raise InputError(
                f"{source}: key 'dictionary': {what} shows {all_ids.size} marker(s) of {board.dictionary} in "
                f"{len(images)} frame(s) but {survey[best].size} of {best.rsplit('_', 1)[0]} (IDs "
                f"{int(survey[best].min())}–{int(survey[best].max())}): the board is printed with another "
                f"dictionary; {fit} fits")
    if n_out >= 2 and n_out >= 0.05 * all_ids.size:
        n_m = len(board_ids)
        raise InputError(
            f"{source}: keys 'squares_x', 'squares_y': {what} shows marker IDs {outside[:8]}"
            f"{' …' if len(outside) > 8 else ''} ({n_out} of {all_ids.size} markers seen) that a "
            f"{board.squares_x}x{board.squares_y}-square board ({n_m} markers, IDs "
            f"{min(board_ids)}–{max(board_ids)}) "
            "does not have: the printed board has more squares (count squares, not inner corners) or another "
            "first marker ID — or other markers of this dictionary are in view of the board video")
    return {"frames": len(images), "markers_seen": inside, "ids_outside": outside, "dictionary": board.dictionary}


def check_board_video(path: "str | os.PathLike", board: BoardSpec, camera: str | None = None, n_frames: int = 3,
                      max_frames: int = 60, source: str = "session.yaml") -> dict:
    """:func:`check_board_images` on ``n_frames`` evenly spaced frames among the first ``max_frames`` of a
    board video (or on one image file).

    The frames are decoded in order from the start: a seek in a video with few keyframes decodes from
    the start anyway, so seeking would cost more, not less.
    """
    p = Path(path)
    who = f"the board video of camera {camera!r} ({p})" if camera else f"the board video {p}"
    if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"):
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise InputError(f"{p}: cannot read image")
        return check_board_images([img], board, source, who.replace("video", "image"))
    info = probe_video(p, camera)
    last = max(0, min(info.n_frames, max_frames) - 1)
    want = set(np.unique(np.linspace(0, last, max(1, n_frames)).round().astype(int)).tolist())
    frames = []
    it = iter_gray_frames(p, camera)
    try:
        for i, img in it:
            if i in want:
                frames.append(img)
            if i >= last:
                break
    finally:
        it.close()
    return check_board_images(frames, board, source, who)
