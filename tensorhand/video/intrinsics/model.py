"""The camera model a checkerboard calibration gives, and its one fit (``cv2.calibrateCamera``).

:class:`Intrinsics` (K, distortion, image size, RMS, views) and
:class:`CalibrationCoverage` (where the checkerboard constrained the model,
:mod:`tensorhand.video.intrinsics.coverage`); :func:`calibrate_views` fits
one fixed distortion model to chessboard views. The thresholds and the
distortion models tried are here too, shared by the calibration, the coverage
and the warnings.

Convention: pixel coordinates are OpenCV's (origin at the centre of the
top-left pixel, x right, y down); a region ``(iy, ix)`` of a GY×GX grid spans
``x ∈ [ix·W/GX, (ix+1)·W/GX)``, ``y ∈ [iy·H/GY, (iy+1)·H/GY)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np

from ...errors import InputError

__all__ = ["Intrinsics", "CalibrationCoverage", "calibrate_views", "DISTORTION_MODELS", "DEFAULT_RMS_WARN_PX",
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
