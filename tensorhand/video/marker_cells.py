"""Following a marker by its edges: the edge fit from its last corners, kept if its cells still show its code.

Used by :class:`tensorhand.video.tracking.MarkerTracker` (``edge_tracking``, the default): a marker
followed from frame to frame by the edge fit alone (no OpenCV search) is kept only if the
image inside its fitted corners still shows *its* code, clearly: every border cell dark,
every code cell on the side of the threshold its ID says, with a margin. OpenCV's own
identification (``detectMarkers``) reads the cells the same way (perspective removal,
then a per-cell decision), but from a contour it found; here the quad comes from the fit,
so the check is stricter than OpenCV's (no error correction, a contrast margin per cell):
a marker partly covered by a finger, blurred out or turned edge-on fails it and is searched
for by OpenCV again.

Convention: corners in OpenCV pixels (origin at the centre of the top-left pixel), ArUco
order TL, TR, BR, BL; a marker of ``n × n`` code bits has ``n + 2`` cells across (one border
cell each side); bits are row-major from the TL cell, 1 = white, rotation 0 (the order
:func:`cv2.aruco.Dictionary.getBitsFromByteList` gives).

The shape checks here are inline: detection worker processes do not import torch.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from ..errors import ShapeError
from .corners import _Sampler, refine_corners_edges

__all__ = ["cell_means", "marker_bits", "cells_match", "refit_markers"]

#: Where each cell is read, as fractions of the cell (3 × 3 points in its middle third: clear of the
#: neighbouring cells' blur on markers of ~3 px cells).
_CELL_POINTS = (0.35, 0.5, 0.65)


def cell_means(gray: np.ndarray, corners_px: np.ndarray, cells: int) -> np.ndarray:
    """Mean grey level of the middle of each cell of K quads.

    Args:
        gray: (H, W) uint8 image.
        corners_px: (K, 4, 2) corners (TL, TR, BR, BL), px.
        cells: cells across the marker, border included (4×4 dictionary: 6).

    Returns:
        float64 (K, cells, cells), row-major from the TL cell; bilinear samples as
        :func:`~tensorhand.video.corners.refine_corners_edges` reads them.
    """
    c = np.asarray(corners_px, np.float64)
    if c.ndim != 3 or c.shape[1:] != (4, 2):
        raise ShapeError(f"corners_px: expected shape (K, 4, 2), got {tuple(c.shape)}")
    K = c.shape[0]
    if K == 0:
        return np.zeros((0, cells, cells))
    src = np.array([[0, 0], [cells, 0], [cells, cells], [0, cells]], np.float32)
    Hs = np.stack([cv2.getPerspectiveTransform(src, q.astype(np.float32)) for q in c])  # (K, 3, 3) cell → px
    u = (np.arange(cells)[:, None] + np.asarray(_CELL_POINTS)[None]).ravel()  # (cells·P,)
    gx, gy = np.meshgrid(u, u)
    pts = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)])  # (3, Q)
    q = Hs @ pts  # (K, 3, Q)
    x, y = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
    P = len(_CELL_POINTS)
    return _Sampler(gray)(x, y).reshape(K, cells, P, cells, P).mean((2, 4))


@functools.lru_cache(maxsize=8)
def _bits_table(dictionary_name: str) -> np.ndarray:
    """(N, n, n) bool bits (1 = white, rotation 0) of every marker of a predefined dictionary."""
    from ..board import aruco_dictionary

    d = aruco_dictionary(dictionary_name)
    n = int(d.markerSize)
    t = np.stack([cv2.aruco.Dictionary.getBitsFromByteList(d.bytesList[i:i + 1], n) for i in range(len(d.bytesList))])
    t = t.astype(bool)
    t.flags.writeable = False
    return t


def marker_bits(dictionary_name: str, ids: np.ndarray) -> np.ndarray:
    """(K, n, n) bool code bits of markers ``ids`` (K,) of the named dictionary (1 = white, rotation 0)."""
    return _bits_table(dictionary_name)[np.asarray(ids, np.intp)]


def cells_match(gray: np.ndarray, corners_px: np.ndarray, ids: np.ndarray, dictionary_name: str,
                min_contrast: float = 20.0, margin: float = 0.25) -> np.ndarray:
    """(K,) whether each quad clearly shows marker ``ids[k]`` in the orientation of its corners.

    The threshold is midway between the mean of the cells that should be dark (the border
    and the 0 bits) and of those that should be white; a quad passes when that contrast is at
    least ``min_contrast`` grey levels and every dark cell is below, every white cell above the
    threshold by ``margin`` × the contrast.
    """
    ids = np.asarray(ids, np.intp).reshape(-1)
    c = np.asarray(corners_px, np.float64)
    if c.shape != (len(ids), 4, 2):
        raise ShapeError(f"corners_px: expected shape ({len(ids)}, 4, 2) for {len(ids)} IDs, got {tuple(c.shape)}")
    bits = marker_bits(dictionary_name, ids)  # (K, n, n)
    n = bits.shape[1]
    v = cell_means(gray, c, n + 2).reshape(len(ids), -1)  # (K, (n+2)²)
    white = np.zeros((len(ids), n + 2, n + 2), bool)
    white[:, 1:-1, 1:-1] = bits
    white = white.reshape(len(ids), -1)
    with np.errstate(invalid="ignore", divide="ignore"):
        hi = np.where(white, v, 0).sum(1) / white.sum(1)
        lo = np.where(white, 0, v).sum(1) / (~white).sum(1)
        contrast = hi - lo
        thr = 0.5 * (hi + lo)
        dark_ok = np.where(white, -np.inf, v).max(1) < thr - margin * contrast
        white_ok = np.where(white, v, np.inf).min(1) > thr + margin * contrast
    return np.isfinite(c).all((1, 2)) & (contrast >= min_contrast) & dark_ok & white_ok


def refit_markers(gray: np.ndarray, start_px: np.ndarray, prev_px: np.ndarray, ids: np.ndarray,
                  dictionary_name: str, max_perimeter_change: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """The edge fit of L markers from corners near their true ones, and whether each fit still is the marker.

    Args:
        gray: (H, W) uint8 frame, full resolution.
        start_px: (L, 4, 2) corners to start from (a neighbouring frame's, moved by the marker's motion), px.
        prev_px: (L, 4, 2) the neighbouring frame's corners (their perimeter is the reference), px.
        ids: (L,) the markers' IDs.
        dictionary_name: their OpenCV dictionary.
        max_perimeter_change: largest accepted relative change of the perimeter from ``prev_px``'s.

    Returns:
        (L,) bool kept, and float32 (L, 4, 2) fitted corners
        (:func:`~tensorhand.video.corners.refine_corners_edges`, its two gradient passes and model pass). A
        fit is kept when the fit itself succeeded (it moved no corner by more than its ``max_shift_px``), the
        perimeter changed by at most ``max_perimeter_change`` and :func:`cells_match` holds.
    """
    ids = np.asarray(ids, np.intp).reshape(-1)
    if not len(ids):
        return np.zeros(0, bool), np.zeros((0, 4, 2), np.float32)
    n = int(_bits_table(dictionary_name).shape[1])
    prev = np.asarray(prev_px, np.float64)
    r, ok = refine_corners_edges(gray, np.asarray(start_px, np.float64), cells_across=n + 2, return_ok=True)
    per0 = np.linalg.norm(prev - np.roll(prev, 1, axis=1), axis=-1).sum(1)
    per1 = np.linalg.norm(r - np.roll(r, 1, axis=1), axis=-1).sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ok &= np.abs(per1 / per0 - 1) <= max_perimeter_change
    if ok.any():
        ok[ok] = cells_match(gray, r[ok], ids[ok], dictionary_name)
    return ok, r.astype(np.float32)
