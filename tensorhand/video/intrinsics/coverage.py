"""How far a calibrated model can be trusted (issue 15, item 1): :func:`calibration_coverage`.

Computed with every calibration and kept in :attr:`Intrinsics.coverage`:

* **distortion terms chosen on held-out views** (:func:`heldout_rms`,
  :func:`choose_distortion_model`): k1k2, k1k2k3, k1k2p1p2 and k1k2p1p2k3
  (OpenCV's default five) are each fitted on all but one fold of the views and
  scored by the RMS reprojection of the held-out views (their pose by
  ``cv2.solvePnP`` with the fitted model); a model with more terms is kept only
  when its held-out RMS is ``HELDOUT_TOLERANCE`` below that of every simpler
  one. A k3 fitted to central views only does not generalise and is dropped; a
  true k3 is kept (simulated k3 = 0.02: held-out 0.139 vs 0.777 px);
* **coverage** (:func:`coverage_counts`): checkerboard corners per image region (a ``grid`` of regions);
* **uncertainty where the board was not** (:func:`bootstrap_spread`): bootstrap
  over views (resample the views with replacement, refit with the chosen
  terms); the spread (RMS, px) of where the refits put the rays that the full
  fit sends to the image corners, edge midpoints and region centres. Where the
  full fit cannot be inverted (its distortion folds back before the image edge)
  the spread is ``inf``.

:func:`model_error_px` measures a fitted model against a known one (renderer truth).

Convention: pixel coordinates are OpenCV's (origin at the centre of the
top-left pixel, x right, y down); a region ``(iy, ix)`` of a GY×GX grid spans
``x ∈ [ix·W/GX, (ix+1)·W/GX)``, ``y ∈ [iy·H/GY, (iy+1)·H/GY)``.
"""

from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from ..._checks import check_shape
from ...errors import InputError
from .model import (DISTORTION_MODELS, HELDOUT_TOLERANCE, CalibrationCoverage, Intrinsics, _board_points, _fit,
                    calibrate_views)

__all__ = ["coverage_counts", "heldout_rms", "choose_distortion_model", "bootstrap_spread", "calibration_coverage",
           "model_error_px"]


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
