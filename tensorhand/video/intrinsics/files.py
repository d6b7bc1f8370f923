"""Intrinsics files: OpenCV ``FileStorage`` YAML, readable by OpenCV tools.

File format: ``camera_matrix`` (3×3), ``distortion_coefficients`` (1×5), ``image_width``,
``image_height``, ``rms`` (px), plus ``n_views`` and ``square_mm``; with a
coverage also ``distortion_model``, ``heldout_rms_<model>`` (px),
``coverage_counts`` (GY×GX corners per region, row 0 at the image top),
``coverage_fraction``, ``uncertainty_px`` (1×8: image corners TL, TR, BR, BL,
then edge midpoints top, right, bottom, left), ``uncertainty_grid_px`` (GY×GX,
at the region centres) and ``bootstrap_resamples``. Readers that know only the
first keys ignore the others. Values are checked on reading; errors name the
file (and camera) and the key.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from ...errors import InputError
from ...io._atomic import atomic_path
from .model import DISTORTION_MODELS, CalibrationCoverage, Intrinsics

__all__ = ["save_intrinsics", "load_intrinsics"]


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
        cov = intr.coverage
        if cov is not None:
            fs.write("distortion_model", str(cov.distortion_model))
            for m, v in cov.heldout_rms.items():
                fs.write(f"heldout_rms_{m}", float(v))
            fs.write("coverage_counts", np.asarray(cov.counts, np.int32))
            fs.write("coverage_fraction", float(cov.fraction))
            fs.write("uncertainty_px", np.asarray(cov.spread_px, np.float64).reshape(1, -1))
            if cov.spread_grid_px is not None:
                fs.write("uncertainty_grid_px", np.asarray(cov.spread_grid_px, np.float64))
            fs.write("bootstrap_resamples", int(cov.n_resamples))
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


def _load_coverage(fs: "cv2.FileStorage", who: str, w: int, h: int) -> CalibrationCoverage | None:
    """The optional coverage keys of :func:`save_intrinsics` (None where ``coverage_counts`` is absent)."""
    counts = _fs_matrix(fs, ("coverage_counts",), who)
    if counts is None:
        return None
    if counts.ndim != 2 or counts.size == 0 or (counts < 0).any() or not np.isfinite(counts).all() or not w or not h:
        raise InputError(f"{who}: key 'coverage_counts' must be a GY x GX matrix of counts (and image_width, "
                         f"image_height given), got shape {counts.shape}")
    node = fs.getNode("distortion_model")
    model = node.string() if not node.empty() and node.isString() else "k1k2p1p2k3"
    if model not in DISTORTION_MODELS:
        raise InputError(f"{who}: key 'distortion_model' must be one of {list(DISTORTION_MODELS)}, got {model!r}")
    held = {}
    for m in DISTORTION_MODELS:
        node = fs.getNode(f"heldout_rms_{m}")
        if node.empty():
            continue
        if not (node.isReal() or node.isInt()):
            raise InputError(f"{who}: key 'heldout_rms_{m}' must be a number")
        held[m] = float(node.real())  # inf / NaN allowed: not fitted / not validated
    spread = _fs_matrix(fs, ("uncertainty_px",), who)
    spread = np.full(8, np.nan) if spread is None else spread.reshape(-1)
    if spread.size != 8:
        raise InputError(f"{who}: key 'uncertainty_px' must hold 8 numbers, got {spread.size}")
    grid = _fs_matrix(fs, ("uncertainty_grid_px",), who)
    if grid is not None and grid.shape != counts.shape:
        raise InputError(f"{who}: key 'uncertainty_grid_px' must have the shape of coverage_counts "
                         f"{counts.shape}, got {grid.shape}")
    nb = _fs_number(fs, "bootstrap_resamples", who, integer=True)
    return CalibrationCoverage(counts=counts.astype(np.int64), width=w, height=h, distortion_model=model,
                               heldout_rms=held, spread_px=spread, spread_grid_px=grid, n_resamples=int(nb or 0))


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
                          rms=float("nan") if rms is None else rms, n_views=int(nv or 0),
                          coverage=_load_coverage(fs, who, int(w or 0), int(h or 0)))
    finally:
        fs.release()
