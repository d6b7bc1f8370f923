"""Camera intrinsics from a checkerboard video or images (SPEC §1; paper: 12×9 board).

Chessboard corners are found (``cv2.findChessboardCorners`` on a downscaled
copy for speed, refined with ``cv2.cornerSubPix`` at full resolution) on up to
``scan_frames`` evenly spaced frames; a well-spread subset of at most
``max_views`` views is chosen by farthest-point sampling over (board centre in
the image, apparent size, tilt) so that calibration does not drown in near
duplicates; ``cv2.calibrateCamera`` fits K and the 5 OpenCV distortion
coefficients.

File format (OpenCV ``FileStorage`` YAML, readable by OpenCV tools):
``camera_matrix`` (3×3), ``distortion_coefficients`` (1×5), ``image_width``,
``image_height``, ``rms`` (px), plus ``n_views`` and ``square_mm``.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np

from ..errors import InputError
from ..io._atomic import atomic_path
from .media import iter_gray_frames, probe_video

__all__ = ["Intrinsics", "find_chessboard", "select_views", "calibrate_views", "calibrate_from_video",
           "calibrate_from_images", "save_intrinsics", "load_intrinsics", "DEFAULT_RMS_WARN_PX"]

#: RMS reprojection error (px) above which calibration warns.
DEFAULT_RMS_WARN_PX = 1.0


@dataclass
class Intrinsics:
    """An OpenCV camera model.

    Attributes:
        K: (3, 3) camera matrix.
        dist: (D,) distortion (k1, k2, p1, p2, k3, ...).
        width, height: image size (px).
        rms: RMS reprojection error of the calibration (px), NaN if unknown.
        n_views: views used.
    """

    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int
    rms: float = float("nan")
    n_views: int = 0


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


def calibrate_views(
    image_points: Sequence[np.ndarray], inner: tuple[int, int], square_mm: float, size: tuple[int, int],
    flags: int = 0,
) -> Intrinsics:
    """``cv2.calibrateCamera`` on chessboard views.

    Args:
        image_points: V arrays (N, 2) of inner corners (row-major, as found).
        inner: (columns, rows).
        square_mm: square side (any unit: it only scales extrinsics).
        size: (width, height) px.
    """
    if len(image_points) < 3:
        raise InputError(f"intrinsics: the chessboard was found in only {len(image_points)} view(s); at least 3 "
                         "(better 20+) well-spread views are needed")
    nx, ny = inner
    obj = np.zeros((nx * ny, 3), np.float32)
    obj[:, :2] = np.mgrid[0:nx, 0:ny].T.reshape(-1, 2) * float(square_mm)
    rms, K, dist, _, _ = cv2.calibrateCamera([obj] * len(image_points),
                                             [p.reshape(-1, 1, 2).astype(np.float32) for p in image_points],
                                             tuple(size), None, None, flags=flags)
    return Intrinsics(K=K, dist=dist.reshape(-1), width=int(size[0]), height=int(size[1]), rms=float(rms),
                      n_views=len(image_points))


def _calibrate_found(found: list[np.ndarray], inner, square_mm, size, max_views, rms_warn_px, source) -> Intrinsics:
    if not found:
        raise InputError(f"{source}: no {inner[0]}x{inner[1]} chessboard (inner corners) found; check --inner "
                         "(inner corners, columns x rows) and that the whole board is in view")
    feats = np.stack([_view_features(c, inner, size) for c in found])
    idx = select_views(feats, max_views)
    intr = calibrate_views([found[i] for i in idx], inner, square_mm, size)
    if intr.rms > rms_warn_px:
        warnings.warn(f"{source}: calibration RMS reprojection error {intr.rms:.3f} px is above {rms_warn_px} px "
                      "(blurred frames, a wrong --inner, or a board that is not flat?)")
    return intr


def calibrate_from_video(
    path: str | os.PathLike, inner: tuple[int, int] = (12, 9), square_mm: float = 1.0, max_views: int = 40,
    scan_frames: int = 150, rms_warn_px: float = DEFAULT_RMS_WARN_PX, camera: str | None = None,
    show_progress: bool = False,
) -> Intrinsics:
    """Calibrate from a checkerboard video (see the module doc)."""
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
    return _calibrate_found(found, inner, square_mm, size, max_views, rms_warn_px, str(path))


def calibrate_from_images(
    paths: Iterable[str | os.PathLike], inner: tuple[int, int], square_mm: float = 1.0, max_views: int = 40,
    rms_warn_px: float = DEFAULT_RMS_WARN_PX, subpix_win: int | None = None,
) -> Intrinsics:
    """Calibrate from still images of a chessboard."""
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
                            f"{len(paths)} images")


def save_intrinsics(path: str | os.PathLike, intr: Intrinsics, square_mm: float | None = None) -> None:
    """Write OpenCV-style YAML atomically."""
    with atomic_path(path, suffix=".yaml") as tmp:
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", int(intr.width))
        fs.write("image_height", int(intr.height))
        fs.write("camera_matrix", np.asarray(intr.K, np.float64))
        fs.write("distortion_coefficients", np.asarray(intr.dist, np.float64).reshape(1, -1))
        fs.write("rms", float(intr.rms))
        fs.write("n_views", int(intr.n_views))
        if square_mm is not None:
            fs.write("square_mm", float(square_mm))
        fs.release()


_DIST_LENGTHS = (4, 5, 8, 12, 14)


def _fs_number(fs: "cv2.FileStorage", key: str, who: str, integer: bool, allow_nan: bool = False) -> float | None:
    """A scalar node of an OpenCV file: ``None`` where absent; an error where it is not a number."""
    node = fs.getNode(key)
    if node.empty():
        return None
    if node.isInt() or node.isReal():
        v = float(node.real())
        if (not np.isfinite(v) and not (allow_nan and np.isnan(v))) or (integer and not v.is_integer()):
            raise InputError(f"{who}: key {key!r} must be {'an integer' if integer else 'a finite number'}, got {v}")
        return v
    got = "null" if node.isNone() else "a string" if node.isString() else "a matrix or mapping" if node.isMap() \
        else "a list" if node.isSeq() else "no value"
    raise InputError(f"{who}: key {key!r} must be {'an integer' if integer else 'a number'}, got {got}")


def _fs_matrix(fs: "cv2.FileStorage", names: Sequence[str], who: str) -> np.ndarray | None:
    """The first present of ``names`` as a float64 array (an ``!!opencv-matrix`` or a list of numbers)."""
    for n in names:
        node = fs.getNode(n)
        if node.empty():
            continue
        if node.isMap():
            try:
                m = node.mat()
            except cv2.error:
                m = None
            if m is None:
                raise InputError(f"{who}: key {n!r} is a malformed OpenCV matrix (rows x cols must match the "
                                 "count of numbers in data, dt one of u, c, w, s, i, f, d)")
            return np.asarray(m, np.float64)
        if node.isSeq():
            vals = []
            for i in range(node.size()):
                e = node.at(i)
                if not (e.isInt() or e.isReal()):
                    raise InputError(f"{who}: key {n!r}: element {i} is not a number")
                vals.append(float(e.real()))
            return np.asarray(vals, np.float64)
        got = "null" if node.isNone() else "a string" if node.isString() else "a number"
        raise InputError(f"{who}: key {n!r} must be an OpenCV matrix (!!opencv-matrix) or a list of numbers, got {got}")
    return None


def load_intrinsics(path: str | os.PathLike, camera: str | None = None) -> Intrinsics:
    """Read OpenCV-style intrinsics YAML/XML (``camera_matrix`` and ``distortion_coefficients`` required;
    ``image_width``/``image_height`` optional, 0 where absent).

    Values are checked: K a finite [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with
    fx, fy > 0 (and, where the image size is given, fx and fy within 0.05 to
    50 image widths), 4/5/8/12/14 finite distortion coefficients, positive
    integer image sizes. A string, ``null`` or a list where a number belongs
    is an ``InputError`` naming the file and the key (OpenCV would read a
    string's "value" as 1.8e308).
    """
    who = f"camera {camera!r} ({path})" if camera else str(path)
    p = Path(path)
    if not p.exists():
        raise InputError(f"{who}: intrinsics file not found")
    if p.is_dir():
        raise InputError(f"{who}: is a folder; expected an intrinsics file")
    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    except Exception:  # cv2.error, or SystemError wrapping it for unparsable text
        raise InputError(f"{who}: not a readable OpenCV YAML/XML file (syntax error)") from None
    try:
        if not fs.isOpened():
            raise InputError(f"{who}: not a readable OpenCV YAML/XML file")
        K = _fs_matrix(fs, ("camera_matrix", "cameraMatrix", "K"), who)
        dist = _fs_matrix(fs, ("distortion_coefficients", "dist_coeffs", "distCoeffs", "D"), who)
        if K is None:
            raise InputError(f"{who}: key 'camera_matrix' (3x3) missing")
        if K.size == 9:
            K = K.reshape(3, 3)
        if K.shape != (3, 3) or not np.isfinite(K).all():
            raise InputError(f"{who}: key 'camera_matrix' must be 3x3 finite numbers, got shape {K.shape}")
        if dist is None:
            raise InputError(f"{who}: key 'distortion_coefficients' missing")
        dist = dist.reshape(-1)
        if dist.size not in _DIST_LENGTHS or not np.isfinite(dist).all():
            raise InputError(f"{who}: key 'distortion_coefficients' must be 4, 5, 8, 12 or 14 finite numbers, "
                             f"got {dist.size}")
        w = _fs_number(fs, "image_width", who, integer=True)
        h = _fs_number(fs, "image_height", who, integer=True)
        for key, v in (("image_width", w), ("image_height", h)):
            if v is not None and not 1 <= v <= 100_000:
                raise InputError(f"{who}: key {key!r} must be a positive image size in px, got {v:g}")
        if not (K[1, 0] == 0 and np.allclose(K[2], [0, 0, 1]) and K[0, 0] > 0 and K[1, 1] > 0):
            raise InputError(f"{who}: key 'camera_matrix' must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with "
                             f"fx, fy > 0, got {K.tolist()}")
        if w is not None:
            for key, f in (("fx", K[0, 0]), ("fy", K[1, 1])):
                if not 0.05 * w <= f <= 50 * w:
                    raise InputError(f"{who}: camera_matrix {key} = {f:g} px is implausible for an image {w:g} px "
                                     f"wide (expected 0.05 to 50 x width)")
        rms = _fs_number(fs, "rms", who, integer=False, allow_nan=True)  # NaN: unknown
        nv = _fs_number(fs, "n_views", who, integer=True)
        return Intrinsics(K=K, dist=dist, width=int(w or 0), height=int(h or 0),
                          rms=float("nan") if rms is None else rms, n_views=int(nv or 0))
    finally:
        fs.release()
