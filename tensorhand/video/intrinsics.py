"""Camera intrinsics from a checkerboard video or images (SPEC §1; paper: 12×9 board).

Chessboard corners are found (``cv2.findChessboardCorners`` on a downscaled
copy for speed, refined with ``cv2.cornerSubPix`` at full resolution) on up to
``scan_frames`` evenly spaced frames; a well-spread subset of at most
``max_views`` views is chosen by farthest-point sampling over (board centre in
the image, apparent size, tilt) so that calibration does not drown in near
duplicates; ``cv2.calibrateCamera`` fits K and the distortion terms.

How far the model can be trusted (issue 15, item 1), computed with every
calibration (:func:`calibration_coverage`, kept in :attr:`Intrinsics.coverage`):

* **distortion terms chosen on held-out views**: k1k2, k1k2k3, k1k2p1p2 and
  k1k2p1p2k3 (OpenCV's default five) are each fitted on all but one fold of
  the views and scored by the RMS reprojection of the held-out views (their
  pose by ``cv2.solvePnP`` with the fitted model); a model with more terms is
  kept only when its held-out RMS is ``HELDOUT_TOLERANCE`` below that of every
  simpler one. A k3 fitted to central views only does not generalise and is
  dropped; a true k3 is kept (simulated k3 = 0.02: held-out 0.139 vs 0.777 px);
* **coverage**: checkerboard corners per image region (a ``grid`` of regions);
* **uncertainty where the board was not**: bootstrap over views (resample the
  views with replacement, refit with the chosen terms); the spread (RMS, px) of
  where the refits put the rays that the full fit sends to the image corners,
  edge midpoints and region centres. Where the full fit cannot be inverted
  (its distortion folds back before the image edge) the spread is ``inf``.

:func:`intrinsics_coverage_warnings` turns the coverage into warnings for the
hand markers a camera saw; :func:`intrinsics_summary` gives the per-camera
numbers of the run's final table.

File format (OpenCV ``FileStorage`` YAML, readable by OpenCV tools):
``camera_matrix`` (3×3), ``distortion_coefficients`` (1×5), ``image_width``,
``image_height``, ``rms`` (px), plus ``n_views`` and ``square_mm``; with a
coverage also ``distortion_model``, ``heldout_rms_<model>`` (px),
``coverage_counts`` (GY×GX corners per region, row 0 at the image top),
``coverage_fraction``, ``uncertainty_px`` (1×8: image corners TL, TR, BR, BL,
then edge midpoints top, right, bottom, left), ``uncertainty_grid_px`` (GY×GX,
at the region centres) and ``bootstrap_resamples``. Readers that know only the
first keys ignore the others.

Convention: pixel coordinates are OpenCV's (origin at the centre of the
top-left pixel, x right, y down); a region ``(iy, ix)`` of a GY×GX grid spans
``x ∈ [ix·W/GX, (ix+1)·W/GX)``, ``y ∈ [iy·H/GY, (iy+1)·H/GY)``.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np

from .._checks import check_shape
from ..errors import InputError
from ..problems import Problem
from ..io._atomic import atomic_path
from .media import iter_gray_frames, probe_video

__all__ = ["Intrinsics", "CalibrationCoverage", "find_chessboard", "select_views", "calibrate_views",
           "calibrate_from_video", "calibrate_from_images", "save_intrinsics", "load_intrinsics",
           "coverage_counts", "heldout_rms", "choose_distortion_model", "bootstrap_spread", "calibration_coverage",
           "coverage_warning", "intrinsics_coverage_warnings", "intrinsics_summary", "intrinsics_table",
           "model_error_px", "save_coverage_png", "DISTORTION_MODELS", "DEFAULT_RMS_WARN_PX",
           "DEFAULT_SPREAD_WARN_PX", "HELDOUT_TOLERANCE", "PROBE_NAMES"]

#: RMS reprojection error (px) above which calibration warns.
DEFAULT_RMS_WARN_PX = 1.0

#: Bootstrap spread (px) at an image corner or edge midpoint above which calibration warns. Half the 2 px that
#: matter: on simulated views the spread at the image corners was 0.7-9x the true error there (1.3-6.5x on
#: central views; ``experiments/calib_video.py --coverage``); on the renderer's checkerboard videos (30 views,
#: 86-94 % covered) 0.10 px against a rotation-aligned true error of 0.01-0.24 px.
DEFAULT_SPREAD_WARN_PX = 1.0

#: Distortion models tried by held-out validation, fewest terms first: name → ``cv2.calibrateCamera`` flags.
DISTORTION_MODELS: dict[str, int] = {
    "k1k2": cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "k1k2k3": cv2.CALIB_ZERO_TANGENT_DIST,
    "k1k2p1p2": cv2.CALIB_FIX_K3,
    "k1k2p1p2k3": 0,
}

#: A model with more terms is chosen only if its held-out RMS is lower than every simpler one's by this fraction.
HELDOUT_TOLERANCE = 0.02

#: The fixed probes of :attr:`CalibrationCoverage.spread_px`: image corners, then edge midpoints.
PROBE_NAMES = ("top-left corner", "top-right corner", "bottom-right corner", "bottom-left corner",
               "top edge", "right edge", "bottom edge", "left edge")


@dataclass
class Intrinsics:
    """An OpenCV camera model.

    Attributes:
        K: (3, 3) camera matrix.
        dist: (D,) distortion (k1, k2, p1, p2, k3, ...).
        width, height: image size (px).
        rms: RMS reprojection error of the calibration (px), NaN if unknown.
        n_views: views used.
        coverage: where the checkerboard constrained the model (None: not known, e.g. a
            file written by another tool).
    """

    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int
    rms: float = float("nan")
    n_views: int = 0
    coverage: "CalibrationCoverage | None" = None


@dataclass
class CalibrationCoverage:
    """Where a checkerboard calibration constrained its camera model.

    Attributes:
        counts: int (GY, GX) checkerboard corners (of the views used) per image region.
        width, height: image size (px).
        distortion_model: the terms fitted, a key of :data:`DISTORTION_MODELS`.
        heldout_rms: model name → held-out RMS reprojection (px); NaN where not validated.
        spread_px: (8,) bootstrap spread (px) at the probes of :data:`PROBE_NAMES`; ``inf``
            where the fit cannot be inverted, NaN where not computed.
        spread_grid_px: (GY, GX) the same at the region centres.
        n_resamples: bootstrap refits that converged.
    """

    counts: np.ndarray
    width: int
    height: int
    distortion_model: str = "k1k2p1p2k3"
    heldout_rms: dict[str, float] = field(default_factory=dict)
    spread_px: np.ndarray = field(default_factory=lambda: np.full(8, np.nan))
    spread_grid_px: np.ndarray | None = None
    n_resamples: int = 0

    @property
    def grid(self) -> tuple[int, int]:
        """(GX, GY) regions across / down."""
        return int(self.counts.shape[1]), int(self.counts.shape[0])

    @property
    def covered(self) -> np.ndarray:
        """bool (GY, GX): regions holding at least one checkerboard corner."""
        return np.asarray(self.counts) > 0

    @property
    def fraction(self) -> float:
        """Fraction of the image's regions holding checkerboard corners."""
        return float(self.covered.mean())

    def region_px(self, iy: int, ix0: int, ix1: int | None = None) -> tuple[int, int, int, int]:
        """Pixel bounds (x0, x1, y0, y1) of regions ``ix0..ix1`` (inclusive) of row ``iy``."""
        gx, gy = self.grid
        ix1 = ix0 if ix1 is None else ix1
        return (int(round(ix0 * self.width / gx)), int(round((ix1 + 1) * self.width / gx)),
                int(round(iy * self.height / gy)), int(round((iy + 1) * self.height / gy)))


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


def _board_points(inner: tuple[int, int], square_mm: float) -> np.ndarray:
    nx, ny = inner
    obj = np.zeros((nx * ny, 3), np.float32)
    obj[:, :2] = np.mgrid[0:nx, 0:ny].T.reshape(-1, 2) * float(square_mm)
    return obj


def _fit(obj: np.ndarray, pts: Sequence[np.ndarray], size: tuple[int, int], flags: int,
         guess: tuple[np.ndarray, np.ndarray] | None = None):
    """``cv2.calibrateCamera`` → (rms, K, dist (5,)); from ``guess`` (K, dist) when given (bootstrap refits)."""
    K0, d0 = (None, None) if guess is None else (guess[0].copy(), guess[1].reshape(1, -1).copy())
    f = flags | (cv2.CALIB_USE_INTRINSIC_GUESS if guess is not None else 0)
    rms, K, dist, _, _ = cv2.calibrateCamera([obj] * len(pts), [p.reshape(-1, 1, 2).astype(np.float32) for p in pts],
                                             tuple(int(v) for v in size), K0, d0, flags=f)
    return float(rms), K, dist.reshape(-1)[:5]


def calibrate_views(
    image_points: Sequence[np.ndarray], inner: tuple[int, int], square_mm: float, size: tuple[int, int],
    flags: int = 0,
) -> Intrinsics:
    """``cv2.calibrateCamera`` on chessboard views (one fixed distortion model, no coverage).

    Args:
        image_points: V arrays (N, 2) of inner corners (row-major, as found).
        inner: (columns, rows).
        square_mm: square side (any unit: it only scales extrinsics).
        size: (width, height) px.
        flags: ``cv2.calibrateCamera`` flags (e.g. a value of :data:`DISTORTION_MODELS`).
    """
    if len(image_points) < 3:
        raise InputError(f"intrinsics: the chessboard was found in only {len(image_points)} view(s); at least 3 "
                         "(better 20+) well-spread views are needed")
    rms, K, dist = _fit(_board_points(inner, square_mm), image_points, size, flags)
    return Intrinsics(K=K, dist=dist, width=int(size[0]), height=int(size[1]), rms=rms, n_views=len(image_points))


def coverage_counts(points_px: np.ndarray, size: tuple[int, int], grid: tuple[int, int] = (8, 8)) -> np.ndarray:
    """Points per image region.

    Args:
        points_px: (N, 2) pixel points (NaN rows ignored; outside the image: ignored).
        size: (width, height) px.
        grid: (GX, GY) regions across / down.

    Returns:
        int (GY, GX) counts, row 0 at the image top (see the module's Convention).
    """
    check_shape(points_px, "N 2", "points_px")
    p = np.asarray(points_px, np.float64)
    p = p[np.isfinite(p).all(1)]
    W, H = size
    gx, gy = grid
    h, _, _ = np.histogram2d(p[:, 1], p[:, 0], bins=(gy, gx), range=((0, H), (0, W)))
    return h.astype(np.int64)


def _heldout_sq_errors(obj, train, test, size, flags) -> np.ndarray:
    _, K, dist = _fit(obj, train, size, flags)
    errs = []
    for p in test:
        img = p.reshape(-1, 1, 2).astype(np.float64)
        ok, rv, tv = cv2.solvePnP(obj.astype(np.float64), img, K, dist)
        if not ok:
            errs.append(np.full(len(p), np.inf))
            continue
        pr = cv2.projectPoints(obj.astype(np.float64), rv, tv, K, dist)[0].reshape(-1, 2)
        errs.append(((pr - p.reshape(-1, 2)) ** 2).sum(1))
    return np.concatenate(errs)


def heldout_rms(image_points: Sequence[np.ndarray], inner: tuple[int, int], square_mm: float,
                size: tuple[int, int], flags: int, folds: int = 4, seed: int = 0) -> float:
    """RMS reprojection (px) of held-out views: fit on all folds but one, ``cv2.solvePnP`` + project the rest.

    Views are split into ``folds`` folds at random (``seed``); every view is held out once.
    NaN when there are fewer than ``folds + 3`` views (no fold leaves 3 views to fit on).
    """
    V = len(image_points)
    if V < folds + 3 or folds < 2:
        return float("nan")
    obj = _board_points(inner, square_mm)
    fold = np.random.default_rng(seed).permutation(V) % folds
    errs = []
    for k in range(folds):
        train = [image_points[i] for i in np.flatnonzero(fold != k)]
        test = [image_points[i] for i in np.flatnonzero(fold == k)]
        try:
            errs.append(_heldout_sq_errors(obj, train, test, size, flags))
        except cv2.error:
            return float("inf")
    return float(np.sqrt(np.mean(np.concatenate(errs))))


def choose_distortion_model(heldout: dict[str, float], tolerance: float = HELDOUT_TOLERANCE) -> str:
    """The model of :data:`DISTORTION_MODELS` order (fewest terms first) to use given held-out RMS values.

    A model is chosen over the simpler ones only when its held-out RMS is below ``(1 − tolerance)`` × every
    simpler one's; all NaN (not validated): ``k1k2p1p2k3`` (OpenCV's default five terms).
    """
    finite = {m: v for m, v in heldout.items() if np.isfinite(v)}
    if not finite:
        return "k1k2p1p2k3"
    chosen, best = None, np.inf
    for m in DISTORTION_MODELS:
        v = finite.get(m)
        if v is not None and v < best * (1 - tolerance):
            chosen, best = m, v
    return chosen or min(finite, key=finite.get)


def _probes(size: tuple[int, int], grid: tuple[int, int]) -> np.ndarray:
    """(8 + GY·GX, 2): image corners, edge midpoints (:data:`PROBE_NAMES`), then region centres row-major."""
    W, H = size
    x1, y1, xm, ym = W - 1.0, H - 1.0, (W - 1) / 2, (H - 1) / 2
    fixed = np.array([[0, 0], [x1, 0], [x1, y1], [0, y1], [xm, 0], [x1, ym], [xm, y1], [0, ym]], np.float64)
    gx, gy = grid
    cx = (np.arange(gx) + 0.5) * W / gx - 0.5
    cy = (np.arange(gy) + 0.5) * H / gy - 0.5
    centres = np.stack(np.meshgrid(cx, cy), -1).reshape(-1, 2)
    return np.concatenate([fixed, centres])


def _rays(px: np.ndarray, K: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised rays (P, 3) of pixels under (K, dist), and whether the model maps them back within 0.05 px."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    xy = cv2.undistortPointsIter(px.reshape(-1, 1, 2), K, dist, None, None, crit).reshape(-1, 2) \
        if hasattr(cv2, "undistortPointsIter") else \
        cv2.undistortPoints(px.reshape(-1, 1, 2), K, dist, criteria=crit).reshape(-1, 2)
    rays = np.concatenate([xy, np.ones((len(xy), 1))], 1)
    back = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, dist)[0].reshape(-1, 2)
    return rays, np.linalg.norm(back - px, axis=1) < 0.05


def model_error_px(px: np.ndarray, K_true: np.ndarray, dist_true: np.ndarray, K: np.ndarray,
                   dist: np.ndarray, align_px: np.ndarray | None = None) -> np.ndarray:
    """(P,) px: where (K, dist) puts the rays that (K_true, dist_true) sends to ``px`` (P, 2), distance from ``px``.

    The error of a fitted model against a known one (renderer truth) at chosen pixels. With
    ``align_px`` (Q, 2), the fitted model is first turned by the rotation that best maps its rays onto
    the true ones at those pixels (as :func:`bootstrap_spread` does: a common rotation, ≈ a principal
    point shift, is taken up by the extrinsics).
    """
    check_shape(px, "P 2", "px")
    Kt, dt = np.asarray(K_true, np.float64), np.asarray(dist_true, np.float64)
    K, dist = np.asarray(K, np.float64), np.asarray(dist, np.float64)
    rays, _ = _rays(np.asarray(px, np.float64), Kt, dt)
    rv = np.zeros(3)
    if align_px is not None and len(align_px) >= 3:
        a = np.asarray(align_px, np.float64)
        rt, _ = _rays(a, Kt, dt)
        rf, _ = _rays(a, K, dist)
        rv = cv2.Rodrigues(_kabsch(rt / np.linalg.norm(rt, axis=1, keepdims=True),
                                   rf / np.linalg.norm(rf, axis=1, keepdims=True)))[0].reshape(3)
    p = cv2.projectPoints(rays, rv, np.zeros(3), K, dist)[0].reshape(-1, 2)
    return np.linalg.norm(p - px, axis=1)


def _kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation R (3, 3) minimising Σ |R a_i − b_i|² over unit vectors a, b (N, 3)."""
    u, _, vt = np.linalg.svd(b.T @ a)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def bootstrap_spread(image_points: Sequence[np.ndarray], inner: tuple[int, int], square_mm: float,
                     size: tuple[int, int], flags: int, K: np.ndarray, dist: np.ndarray, probes_px: np.ndarray,
                     align_px: np.ndarray | None = None, n_resamples: int = 20, max_views: int = 20,
                     seed: int = 0) -> tuple[np.ndarray, int]:
    """Spread of a calibration at chosen pixels over bootstrap resamples of the views.

    The rays the full fit (K, dist) sends to ``probes_px`` (P, 2) are projected by models refitted
    (from the full fit, same ``flags``) on ``n_resamples`` resamples, with replacement, of ``m`` =
    at most ``max_views`` of the V views (a random subset: keeps it fast). Why: where no checkerboard
    corner was, only the model's form says where the rays go, and resamples disagree there.

    Each refit is first turned by the rotation that best maps its rays onto the full fit's at
    ``align_px`` (Q, 2), the pixels the data constrain (e.g. the covered region centres): a common
    rotation of all rays (≈ a principal-point shift) is taken up by the camera's extrinsics and
    is no error of the lens model. The spread of an m-view refit is scaled by √(m / V) to the
    V-view fit (variance ∝ 1 / views).

    Returns:
        (P,) RMS distance (px) of the refits' projections from the probes (``inf`` where the full
        fit cannot be inverted: its distortion folds back before that pixel), and the refits used.
    """
    check_shape(probes_px, "P 2", "probes_px")
    rng = np.random.default_rng(seed)
    obj = _board_points(inner, square_mm)
    V = len(image_points)
    m = min(V, max_views)
    sub = rng.choice(V, size=m, replace=False)
    probes = np.asarray(probes_px, np.float64)
    rays, ok = _rays(probes, K, dist)
    if align_px is not None and len(align_px) >= 3:
        ref_a, ok_a = _rays(np.asarray(align_px, np.float64), K, dist)
        ref_a = ref_a[ok_a] / np.linalg.norm(ref_a[ok_a], axis=1, keepdims=True)
        align = np.asarray(align_px, np.float64)[ok_a]
    else:
        align = None
    proj = []
    for _ in range(n_resamples):
        pick = rng.choice(sub, size=m, replace=True)
        if len(np.unique(pick)) < 3:
            continue
        try:
            _, Kb, db = _fit(obj, [image_points[i] for i in pick], size, flags, guess=(K, dist))
        except cv2.error:
            continue
        rv = np.zeros(3)
        if align is not None and len(align) >= 3:
            rb, _ = _rays(align, Kb, db)
            rv = cv2.Rodrigues(_kabsch(ref_a, rb / np.linalg.norm(rb, axis=1, keepdims=True)))[0].reshape(3)
        proj.append(cv2.projectPoints(rays, rv, np.zeros(3), Kb, db)[0].reshape(-1, 2))
    if not proj:
        return np.full(len(probes), np.nan), 0
    d2 = ((np.stack(proj) - probes[None]) ** 2).sum(-1)            # (B, P)
    spread = np.sqrt(d2.mean(0) * m / V)
    spread[~ok] = np.inf
    return spread, len(proj)


def calibration_coverage(
    image_points: Sequence[np.ndarray], inner: tuple[int, int], square_mm: float, size: tuple[int, int],
    grid: tuple[int, int] = (8, 8), distortion: str = "auto", folds: int = 4, n_resamples: int = 20,
    bootstrap_views: int = 20, seed: int = 0,
) -> tuple[Intrinsics, CalibrationCoverage]:
    """Calibrate with the distortion terms chosen on held-out views, and say where the model is constrained.

    Args:
        image_points: V arrays (N, 2) of inner corners.
        inner, square_mm, size: as :func:`calibrate_views`.
        grid: (GX, GY) coverage regions.
        distortion: ``"auto"`` (held-out validation, see the module doc) or a key of
            :data:`DISTORTION_MODELS` (validated all the same, for the report).
        folds: held-out folds.
        n_resamples, bootstrap_views: bootstrap refits and the views they resample (0: no bootstrap).
        seed: folds and resamples.

    Returns:
        the fitted :class:`Intrinsics` (its ``coverage`` set) and the coverage.
    """
    if distortion != "auto" and distortion not in DISTORTION_MODELS:
        raise InputError(f"intrinsics: distortion model {distortion!r} unknown; expected 'auto' or one of "
                         f"{list(DISTORTION_MODELS)}")
    if len(image_points) < 3:
        raise InputError(f"intrinsics: the chessboard was found in only {len(image_points)} view(s); at least 3 "
                         "(better 20+) well-spread views are needed")
    held = {m: heldout_rms(image_points, inner, square_mm, size, f, folds, seed) for m, f in DISTORTION_MODELS.items()}
    model = choose_distortion_model(held) if distortion == "auto" else distortion
    intr = calibrate_views(image_points, inner, square_mm, size, DISTORTION_MODELS[model])
    probes = _probes(size, grid)
    if n_resamples > 0:
        counts = coverage_counts(np.concatenate([np.asarray(p, np.float64).reshape(-1, 2) for p in image_points]),
                                 size, grid)
        spread, nb = bootstrap_spread(image_points, inner, square_mm, size, DISTORTION_MODELS[model], intr.K,
                                      intr.dist, probes, probes[8:][counts.reshape(-1) > 0], n_resamples,
                                      bootstrap_views, seed)
    else:
        spread, nb = np.full(len(probes), np.nan), 0
    gx, gy = grid
    cov = CalibrationCoverage(
        counts=coverage_counts(np.concatenate([np.asarray(p, np.float64).reshape(-1, 2) for p in image_points]),
                               size, grid),
        width=int(size[0]), height=int(size[1]), distortion_model=model, heldout_rms=held,
        spread_px=spread[:8], spread_grid_px=spread[8:].reshape(gy, gx), n_resamples=nb)
    intr.coverage = cov
    return intr, cov


def _uncovered_text(cov: CalibrationCoverage, cells: np.ndarray, limit: int = 4,
                    weight: np.ndarray | None = None) -> str:
    """Runs of flagged regions (``cells`` bool (GY, GX)) per row as pixel ranges, heaviest first.

    With ``weight`` (GY, GX) (hand corners per region) each run says how many corners it holds and the
    largest bootstrap spread at its region centres; runs are then ordered by corners, else by length.
    """
    runs = []  # (weight, row, first column, last column)
    for iy in range(cells.shape[0]):
        cols = np.flatnonzero(cells[iy])
        for run in np.split(cols, np.flatnonzero(np.diff(cols) > 1) + 1) if cols.size else []:
            w = float(weight[iy, run].sum()) if weight is not None else float(run.size)
            runs.append((w, iy, int(run[0]), int(run[-1])))
    runs.sort(key=lambda r: -r[0])
    parts = []
    for w, iy, i0, i1 in runs[:limit]:
        x0, x1, y0, y1 = cov.region_px(iy, i0, i1)
        txt = f"x {x0}–{x1}, y {y0}–{y1} px"
        if weight is not None:
            sp = np.asarray(cov.spread_grid_px[iy, i0:i1 + 1]) if cov.spread_grid_px is not None else np.array([])
            sp = sp[~np.isnan(sp)]
            unc = "" if not sp.size else ", model uncertainty unbounded" if np.isinf(sp).any() \
                else f", model uncertainty ±{sp.max():.1f} px"
            txt += f" ({int(w)} corners{unc})"
        parts.append(txt)
    if len(runs) > limit:
        parts.append(f"and {len(runs) - limit} more")
    return "; ".join(parts)


def coverage_warning(cov: CalibrationCoverage, spread_warn_px: float = DEFAULT_SPREAD_WARN_PX) -> str | None:
    """The calibration's own warning: the model is uncertain (bootstrap) at an image corner or edge midpoint.

    None when every probe's spread is at most ``spread_warn_px`` (or none was computed).
    """
    s = np.asarray(cov.spread_px, np.float64)
    bad = np.isinf(s) | (s > spread_warn_px)
    if not bad.any():
        return None
    worst = [f"{PROBE_NAMES[i]} {'unbounded (the fit folds back)' if np.isinf(s[i]) else f'{s[i]:.1f} px'}"
             for i in np.argsort(-np.nan_to_num(s, nan=-1.0, posinf=1e300))[:4] if bad[i]]
    gx, gy = cov.grid
    return (f"the checkerboard covered {100 * cov.fraction:.0f}% of the image ({gx}x{gy} regions) and the model "
            f"is uncertain where it did not reach (bootstrap spread over {cov.n_resamples} resamples, above "
            f"{spread_warn_px:g} px): {', '.join(worst)}; uncovered: {_uncovered_text(cov, ~cov.covered)}. "
            "Markers seen there are measured through an extrapolated lens model: record the checkerboard near "
            "the image edges and corners too")


def intrinsics_coverage_warnings(
    coverage: "CalibrationCoverage | Intrinsics | None", corners_px: np.ndarray, camera: str,
    min_fraction: float = 0.01, max_spread_px: float = 0.5,
) -> list[Problem]:
    """Warn where a camera's hand markers fall in image regions the checkerboard did not cover.

    A region counts as unconstrained when no checkerboard corner fell in it *and* the model's bootstrap
    spread at its centre exceeds ``max_spread_px`` (or is unknown): an empty region between or beside
    well-covered ones is pinned by its neighbours (a rendered test session with 80 % coverage: spread under
    0.1 px in its empty border regions), while an empty image corner beyond a central board is not.

    Args:
        coverage: the camera's calibration coverage (or its :class:`Intrinsics`); None (intrinsics from
            a file without coverage): no warning.
        corners_px: (N, 2) hand-marker corners (px) seen by the camera, any frames (NaN rows ignored).
        camera: its name (for the message).
        min_fraction: warn only when at least this fraction of the corners lie in uncovered regions.
        max_spread_px: uncovered regions whose bootstrap spread is at most this (px) are not flagged.

    Returns:
        zero or one :class:`~tensorhand.problems.Problem` (stage ``intrinsics``, not fatal) naming the camera
        and the pixel regions (with the corners there and the bootstrap uncertainty).
    """
    check_shape(corners_px, "N 2", "corners_px")
    cov = coverage.coverage if isinstance(coverage, Intrinsics) else coverage
    if cov is None:
        return []
    hand = coverage_counts(np.asarray(corners_px, np.float64), (cov.width, cov.height), cov.grid)
    total = int(hand.sum())
    flagged = (hand > 0) & ~cov.covered
    if cov.spread_grid_px is not None:
        spread = np.asarray(cov.spread_grid_px, np.float64)
        flagged &= ~(spread <= max_spread_px)  # NaN (not computed) stays flagged
    n = int(hand[flagged].sum())
    if total == 0 or n < min_fraction * total:
        return []
    return [Problem("intrinsics", f"camera {camera!r}: {n} of {total} hand-marker corners ({100 * n / total:.1f}%) "
                    "lie where the checkerboard never reached, so its lens model is extrapolated there: "
                    f"{_uncovered_text(cov, flagged, weight=hand)}; record the checkerboard in those regions too "
                    f"(intrinsics: {cov.distortion_model}, {100 * cov.fraction:.0f}% of the image covered)",
                    camera=camera)]


def intrinsics_summary(intr: Intrinsics) -> dict:
    """Per-camera numbers for the run's final table (JSON-ready; None where unknown).

    Keys: ``rms_px``, ``n_views``, ``distortion_model``, ``heldout_rms_px`` (of the chosen model),
    ``coverage_fraction``, ``uncertainty_corners_px`` (largest bootstrap spread over the four image
    corners; ``inf``: unbounded), ``uncertainty_edges_px`` (over the edge midpoints).
    """
    cov = intr.coverage
    out = {"rms_px": None if not np.isfinite(intr.rms) else float(intr.rms), "n_views": int(intr.n_views),
           "distortion_model": None, "heldout_rms_px": None, "coverage_fraction": None,
           "uncertainty_corners_px": None, "uncertainty_edges_px": None}
    if cov is None:
        return out
    s = np.asarray(cov.spread_px, np.float64)
    h = cov.heldout_rms.get(cov.distortion_model, float("nan"))
    out.update(distortion_model=cov.distortion_model, heldout_rms_px=float(h) if np.isfinite(h) else None,
               coverage_fraction=cov.fraction,
               uncertainty_corners_px=None if np.isnan(s[:4]).all() else float(np.nanmax(s[:4])),
               uncertainty_edges_px=None if np.isnan(s[4:]).all() else float(np.nanmax(s[4:])))
    return out


def intrinsics_table(intrinsics: "dict[str, Intrinsics]") -> dict[str, dict]:
    """:func:`intrinsics_summary` per camera name."""
    return {n: intrinsics_summary(i) for n, i in intrinsics.items()}


def save_coverage_png(path: str | os.PathLike, cov: CalibrationCoverage, title: str = "") -> Path:
    """Heat map of the checkerboard corners per region (log colour, counts written in), regions without
    corners hatched, and the bootstrap spread (px) at the region centres; written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gx, gy = cov.grid
    c = np.asarray(cov.counts)
    fig, ax = plt.subplots(figsize=(8, 8 * cov.height / max(cov.width, 1) + 0.8))
    im = ax.imshow(np.log10(1 + c), extent=(0, cov.width, cov.height, 0), cmap="viridis", vmin=0,
                   interpolation="nearest")
    fig.colorbar(im, ax=ax, fraction=0.03, label="log10(1 + corners)")
    for iy in range(gy):
        for ix in range(gx):
            x0, x1, y0, y1 = cov.region_px(iy, ix)
            txt = str(int(c[iy, ix]))
            if cov.spread_grid_px is not None and not np.isnan(cov.spread_grid_px[iy, ix]):
                sp = cov.spread_grid_px[iy, ix]
                txt += "\n±inf" if np.isinf(sp) else f"\n±{sp:.2g} px"
            if c[iy, ix] == 0:
                ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, hatch="//", ec="tab:red", lw=0))
            ax.text((x0 + x1) / 2, (y0 + y1) / 2, txt, ha="center", va="center", fontsize=7,
                    color="white" if c[iy, ix] < c.max() / 2 else "black")
    ax.set_xticks(np.linspace(0, cov.width, gx + 1))
    ax.set_yticks(np.linspace(0, cov.height, gy + 1))
    ax.tick_params(labelsize=7)
    ax.grid(color="w", lw=0.5)
    ax.set_title(f"{title}{' — ' if title else ''}checkerboard corners per region ({100 * cov.fraction:.0f}% "
                 f"covered), {cov.distortion_model}; ± = bootstrap spread", fontsize=9)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=100, format="png", bbox_inches="tight")
    plt.close(fig)
    return Path(path)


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
