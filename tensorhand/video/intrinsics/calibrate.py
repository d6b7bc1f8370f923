"""Camera intrinsics from a checkerboard video or images (SPEC §1; paper: 12×9 board).

Chessboard corners are found (``cv2.findChessboardCorners`` on a downscaled
copy for speed, refined with ``cv2.cornerSubPix`` at full resolution) on up to
``scan_frames`` evenly spaced frames; a well-spread subset of at most
``max_views`` views is chosen by farthest-point sampling over (board centre in
the image, apparent size, tilt) so that calibration does not drown in near
duplicates; :func:`tensorhand.video.intrinsics.coverage.calibration_coverage`
chooses the distortion terms, fits K and them (``cv2.calibrateCamera``) and
says where the model can be trusted. Low RMS and coverage warnings are
``UserWarning``.

Convention: pixel coordinates are OpenCV's (origin at the centre of the
top-left pixel, x right, y down); a region ``(iy, ix)`` of a GY×GX grid spans
``x ∈ [ix·W/GX, (ix+1)·W/GX)``, ``y ∈ [iy·H/GY, (iy+1)·H/GY)``.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np

from ...errors import InputError
from ..media import iter_gray_frames, probe_video
from .coverage import calibration_coverage
from .model import DEFAULT_RMS_WARN_PX, DEFAULT_SPREAD_WARN_PX, Intrinsics
from .report import coverage_warning

__all__ = ["find_chessboard", "select_views", "calibrate_from_video", "calibrate_from_images"]


def find_chessboard(
    gray: np.ndarray, inner: tuple[int, int], max_side: int = 1280, subpix_win: int | None = None,
) -> np.ndarray | None:
    """Inner chessboard corners (N, 2) float32 px, or None when the board is not found whole.

    Args:
        gray: uint8 (H, W).
        inner: (columns, rows) of inner corners, e.g. (12, 9).
        max_side: the search runs on a copy downscaled to this longer side.
        subpix_win: half-size of the ``cornerSubPix`` window (px); default 0.4 × the
            smallest corner spacing, clipped to [3, 15] (a window reaching the
            neighbouring corners biases the result).
    """
    H, W = gray.shape[:2]
    s = min(1.0, max_side / max(H, W))
    small = cv2.resize(gray, (int(round(W * s)), int(round(H * s))), interpolation=cv2.INTER_AREA) if s < 1 else gray
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    ok, c = cv2.findChessboardCorners(small, tuple(int(v) for v in inner), flags=flags)
    if not ok:
        return None
    c = c.reshape(-1, 1, 2).astype(np.float32)
    if s < 1:
        c = (c + 0.5) / s - 0.5
    # refinement window: a fraction of the smallest corner spacing, at least 3 px
    d = np.linalg.norm(np.diff(c.reshape(inner[1], inner[0], 2), axis=1), axis=-1).min()
    win = int(subpix_win) if subpix_win else int(np.clip(0.4 * d, 3, 15))
    c = cv2.cornerSubPix(gray, c, (win, win), (-1, -1),
                         (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3))
    return c.reshape(-1, 2)


def _view_features(corners: np.ndarray, inner: tuple[int, int], size: tuple[int, int]) -> np.ndarray:
    W, H = size
    g = corners.reshape(inner[1], inner[0], 2)
    centre = corners.mean(0) / [W, H]
    quad = np.array([g[0, 0], g[0, -1], g[-1, -1], g[-1, 0]], np.float64)
    area = cv2.contourArea(quad.astype(np.float32)) / (W * H)
    # tilt: ratio of opposite sides (perspective foreshortening) in x and y
    top, bottom = np.linalg.norm(quad[1] - quad[0]), np.linalg.norm(quad[2] - quad[3])
    left, right = np.linalg.norm(quad[3] - quad[0]), np.linalg.norm(quad[2] - quad[1])
    tx = np.log(top / bottom)
    ty = np.log(left / right)
    return np.array([centre[0], centre[1], np.sqrt(area), 2 * tx, 2 * ty])


def select_views(features: np.ndarray, k: int) -> np.ndarray:
    """Farthest-point sampling of ``k`` rows of ``features`` (V, D); returns indices."""
    V = features.shape[0]
    if V <= k:
        return np.arange(V)
    f = (features - features.mean(0)) / (features.std(0) + 1e-9)
    chosen = [int(np.argmin(np.linalg.norm(f, axis=1)))]
    d = np.linalg.norm(f - f[chosen[0]], axis=1)
    for _ in range(k - 1):
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(f - f[i], axis=1))
    return np.sort(np.array(chosen))


def _calibrate_found(found: list[np.ndarray], inner, square_mm, size, max_views, rms_warn_px, source,
                     distortion: str = "auto", grid: tuple[int, int] = (8, 8), n_resamples: int = 20,
                     spread_warn_px: float = DEFAULT_SPREAD_WARN_PX, warn_source: str | None = None) -> Intrinsics:
    if not found:
        raise InputError(f"{source}: no {inner[0]}x{inner[1]} chessboard (inner corners) found; check --inner "
                         "(inner corners, columns x rows) and that the whole board is in view")
    feats = np.stack([_view_features(c, inner, size) for c in found])
    idx = select_views(feats, max_views)
    intr, cov = calibration_coverage([found[i] for i in idx], inner, square_mm, size, grid, distortion,
                                     n_resamples=n_resamples)
    source = warn_source or source  # warnings name the camera: a run attributes them to it
    if intr.rms > rms_warn_px:
        warnings.warn(f"{source}: calibration RMS reprojection error {intr.rms:.3f} px is above {rms_warn_px} px "
                      "(blurred frames, a wrong --inner, or a board that is not flat?)")
    w = coverage_warning(cov, spread_warn_px)
    if w:
        warnings.warn(f"{source}: {w}")
    return intr


def calibrate_from_video(
    path: str | os.PathLike, inner: tuple[int, int] = (12, 9), square_mm: float = 1.0, max_views: int = 40,
    scan_frames: int = 150, rms_warn_px: float = DEFAULT_RMS_WARN_PX, camera: str | None = None,
    show_progress: bool = False, distortion: str = "auto", grid: tuple[int, int] = (8, 8), n_resamples: int = 20,
    spread_warn_px: float = DEFAULT_SPREAD_WARN_PX,
) -> Intrinsics:
    """Calibrate from a checkerboard video (see the module doc); ``coverage`` set, warnings as ``UserWarning``.

    ``distortion``, ``grid``, ``n_resamples``: as :func:`calibration_coverage`; ``spread_warn_px``: as
    :func:`coverage_warning`.
    """
    from tqdm.auto import tqdm

    info = probe_video(path, camera)
    step = max(1, info.n_frames // max(scan_frames, 1))
    found = []
    bar = tqdm(total=info.n_frames, desc=f"chessboard {camera or Path(path).name}", disable=not show_progress)
    for idx, img in iter_gray_frames(path, camera):
        bar.update(1)
        if idx % step:
            continue
        c = find_chessboard(img, inner)
        if c is not None:
            found.append(c)
    bar.close()
    size = (info.width, info.height)
    return _calibrate_found(found, inner, square_mm, size, max_views, rms_warn_px, str(path), distortion, grid,
                            n_resamples, spread_warn_px, f"camera {camera!r} ({path})" if camera else None)


def calibrate_from_images(
    paths: Iterable[str | os.PathLike], inner: tuple[int, int], square_mm: float = 1.0, max_views: int = 40,
    rms_warn_px: float = DEFAULT_RMS_WARN_PX, subpix_win: int | None = None, distortion: str = "auto",
    grid: tuple[int, int] = (8, 8), n_resamples: int = 20, spread_warn_px: float = DEFAULT_SPREAD_WARN_PX,
) -> Intrinsics:
    """Calibrate from still images of a chessboard (options as :func:`calibrate_from_video`)."""
    found, size = [], None
    paths = list(paths)
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise InputError(f"{p}: cannot read image")
        if size is None:
            size = (img.shape[1], img.shape[0])
        elif size != (img.shape[1], img.shape[0]):
            raise InputError(f"{p}: image size {img.shape[1]}x{img.shape[0]} differs from the first image's {size}")
        c = find_chessboard(img, inner, subpix_win=subpix_win)
        if c is not None:
            found.append(c)
    return _calibrate_found(found, inner, square_mm, size or (0, 0), max_views, rms_warn_px,
                            f"{len(paths)} images", distortion, grid, n_resamples, spread_warn_px)
