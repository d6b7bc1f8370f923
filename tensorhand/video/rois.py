"""Search regions for marker detection: boxes around markers, OpenCV on crops with the whole frame's limits.

Used by :class:`tensorhand.video.tracking.MarkerTracker` between keyframes. A marker
found in a box of :func:`roi_boxes` by :func:`detect_in_rois` gets the corners a
whole-frame search gives it (see :mod:`tensorhand.video.tracking` for why and for the
rare exception): the box keeps half a thresholding window and OpenCV's border
distance around the marker (:func:`threshold_pad_px`), a marker found nearer a box
edge is searched again in a box of its own, and OpenCV's perimeter limits, which are
relative to the image's larger side, are rescaled to the crop's
(:func:`crop_parameters`).

Convention: boxes are ``x0, y0, x1, y1`` integer pixels, half-open, in the image the
detector is given (the shrunk frame with ``downscale``); corners are OpenCV's (origin
at the centre of the top-left pixel), in that image's pixels.

No torch here: detection worker processes import this module.
"""

from __future__ import annotations

import cv2
import numpy as np

from .detect import opencv_markers

__all__ = ["roi_boxes", "copy_parameters", "crop_parameters", "detect_in_rois", "threshold_pad_px"]


def threshold_pad_px(params: "cv2.aruco.DetectorParameters") -> int:
    """Pixels a box must keep around a marker so its thresholding and contour are those of the whole frame:
    half the largest adaptive-threshold window, OpenCV's border distance, and 2 px."""
    return int(params.adaptiveThreshWinSizeMax) // 2 + int(params.minDistanceToBorder) + 2


def roi_boxes(corners: np.ndarray, motion: np.ndarray, image_shape: tuple[int, int], margin: float | np.ndarray,
              pad_px: int, return_perimeter: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Merged search boxes around K markers' predicted corners.

    Args:
        corners: (K, 4, 2) predicted corners (px).
        motion: (K,) px the marker may have moved beyond the prediction (its last frame-to-frame motion).
        image_shape: (H, W) of the image the boxes index.
        margin: box reach beyond the corners, in marker sides (mean side of each marker); scalar or (K,).
        pad_px: fixed extra reach (:func:`threshold_pad_px`).
        return_perimeter: also return each box's smallest marker perimeter (px).

    Returns:
        (B, 4) int64 boxes ``x0, y0, x1, y1`` (half-open, clipped to the image), pairwise disjoint:
        boxes that overlap are replaced by their bounding box until none overlap; with
        ``return_perimeter`` also (B,) float64: the smallest perimeter of the markers in each box.
    """
    H, W = image_shape
    c = np.asarray(corners, np.float64).reshape(-1, 4, 2)
    per = np.linalg.norm(c - np.roll(c, 1, axis=1), axis=-1).sum(1)  # (K,) px
    reach = np.asarray(margin, np.float64) * per / 4 + np.asarray(motion, np.float64) + pad_px
    lo = np.floor(c.min(1) - np.broadcast_to(reach, per.shape)[:, None])
    hi = np.ceil(c.max(1) + np.broadcast_to(reach, per.shape)[:, None]) + 1
    fin = np.isfinite(lo).all(1) & np.isfinite(hi).all(1)
    b = np.concatenate([np.maximum(lo[fin], 0), np.minimum(hi[fin], [W, H])], 1).astype(np.int64)
    per = per[fin]
    keep = (b[:, 2] > b[:, 0]) & (b[:, 3] > b[:, 1])
    b, per = b[keep], per[keep]
    while len(b) > 1:  # merge the connected groups of overlapping boxes; merging can create new overlaps
        ov = ((b[:, None, 0] < b[None, :, 2]) & (b[None, :, 0] < b[:, None, 2])
              & (b[:, None, 1] < b[None, :, 3]) & (b[None, :, 1] < b[:, None, 3]))
        reach_m = ov.copy()
        while True:  # transitive closure by repeated squaring (a handful of boxes)
            nxt = (reach_m.astype(np.uint8) @ reach_m.astype(np.uint8)) > 0
            if (nxt == reach_m).all():
                break
            reach_m = nxt
        lab = np.argmax(reach_m, axis=1)  # the lowest index of each group
        roots, lab = np.unique(lab, return_inverse=True)
        if len(roots) == len(b):
            break
        merged = np.empty((len(roots), 4), np.int64)
        merged[:, :2] = np.iinfo(np.int64).max
        merged[:, 2:] = np.iinfo(np.int64).min
        np.minimum.at(merged[:, 0], lab, b[:, 0])
        np.minimum.at(merged[:, 1], lab, b[:, 1])
        np.maximum.at(merged[:, 2], lab, b[:, 2])
        np.maximum.at(merged[:, 3], lab, b[:, 3])
        pm = np.full(len(roots), np.inf)
        np.minimum.at(pm, lab, per)
        b, per = merged, pm
    return (b, per) if return_perimeter else b


def copy_parameters(params: "cv2.aruco.DetectorParameters") -> "cv2.aruco.DetectorParameters":
    """A copy of OpenCV's detector parameters (every settable attribute)."""
    q = cv2.aruco.DetectorParameters()
    for name in dir(params):
        if not name.startswith("_"):
            v = getattr(params, name)
            if not callable(v):
                try:
                    setattr(q, name, v)
                except (AttributeError, TypeError):  # read-only or unsettable attributes
                    pass
    return q


def crop_parameters(params: "cv2.aruco.DetectorParameters", full_shape: tuple[int, int],
                    crop_shape: tuple[int, int], min_perimeter_px: float = 0.0,
                    out: "cv2.aruco.DetectorParameters | None" = None) -> "cv2.aruco.DetectorParameters":
    """A copy of ``params`` whose size limits on a crop equal ``params``' on the full image.

    OpenCV bounds a candidate's perimeter by ``rate × max(rows, cols)`` of the image it is
    given (truncated to an integer); the rates are rescaled so that the truncated pixel
    bounds of the crop are those of the full image, or the lower bound raised to
    ``min_perimeter_px`` where that is larger. ``out``: a :func:`copy_parameters` of ``params``
    to write the two rates into and return (a box loop copies once, not once per box).
    """
    q = copy_parameters(params) if out is None else out
    full, crop = max(full_shape), max(crop_shape)
    q.minMarkerPerimeterRate = (np.floor(max(params.minMarkerPerimeterRate * full, min_perimeter_px)) + 0.5) / crop
    q.maxMarkerPerimeterRate = (np.floor(params.maxMarkerPerimeterRate * full) + 0.5) / crop
    return q


def _detect_boxes(img: np.ndarray, detector: "cv2.aruco.ArucoDetector", boxes: np.ndarray,
                  params: "cv2.aruco.DetectorParameters", pad_px: int,
                  min_perimeter: np.ndarray | None = None,
                  scratch: "cv2.aruco.DetectorParameters | None" = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One ``detectMarkers`` per box: corners (K, 4, 2) in ``img`` px, IDs (K,), and (K,) whether the marker
    keeps ``pad_px`` from every box edge that is not an image edge (else its thresholding may differ)."""
    H, W = img.shape[:2]
    cs, ids, safe = [], [], []
    low = np.zeros(len(boxes)) if min_perimeter is None else np.asarray(min_perimeter, np.float64)
    q = copy_parameters(params) if scratch is None else scratch
    for (x0, y0, x1, y1), lp in zip(boxes.tolist(), low.tolist()):
        detector.setDetectorParameters(crop_parameters(params, img.shape, (y1 - y0, x1 - x0), lp, out=q))
        c, i = opencv_markers(img[y0:y1, x0:x1], detector)
        if len(i):
            c = c + np.float32([x0, y0])
            lo, hi = c.min(1), c.max(1)
            ok = (((lo[:, 0] >= x0 + pad_px) | (x0 == 0)) & ((lo[:, 1] >= y0 + pad_px) | (y0 == 0))
                  & ((hi[:, 0] < x1 - 1 - pad_px) | (x1 == W)) & ((hi[:, 1] < y1 - 1 - pad_px) | (y1 == H)))
            cs.append(c)
            ids.append(i)
            safe.append(ok)
    if not cs:
        return np.zeros((0, 4, 2), np.float32), np.zeros(0, np.int64), np.zeros(0, bool)
    return np.concatenate(cs), np.concatenate(ids), np.concatenate(safe)


def detect_in_rois(img: np.ndarray, detector: "cv2.aruco.ArucoDetector", boxes: np.ndarray,
                   params: "cv2.aruco.DetectorParameters", pad_px: int | None = None,
                   margin: float = 0.5, min_perimeter: np.ndarray | None = None,
                   scratch: "cv2.aruco.DetectorParameters | None" = None) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's markers in the (B, 4) ``boxes`` of ``img`` (one ``detectMarkers`` per box).

    A marker found closer than ``pad_px`` (default :func:`threshold_pad_px`) to a box edge
    inside the image may have been thresholded differently from the whole frame; it is
    searched for again in a box of its own (``margin`` marker sides, :func:`roi_boxes`) and
    kept only if found there away from the edges, so every marker returned has the
    whole-frame search's corners. ``min_perimeter`` (B,) px raises OpenCV's smallest
    candidate perimeter per box (fewer small contours to follow; see
    :class:`MarkerTracker`). ``scratch``: a :func:`copy_parameters` of ``params`` the boxes' limits are
    written into (a caller that searches boxes on every frame keeps one; default: a new copy).

    Returns:
        (K, 4, 2) float32 corners in ``img`` pixels and (K,) int64 IDs. ``detector``'s
        parameters are restored to ``params`` before returning.
    """
    pad = threshold_pad_px(params) if pad_px is None else int(pad_px)
    try:
        c, i, ok = _detect_boxes(img, detector, boxes, params, pad, min_perimeter, scratch)
        if not ok.all():
            redo, rp = roi_boxes(c[~ok], np.zeros(int((~ok).sum())), img.shape[:2], margin, pad, True)
            c2, i2, ok2 = _detect_boxes(img, detector, redo, params, pad,
                                        None if min_perimeter is None else rp * 0.5, scratch)
            want = np.isin(i2, i[~ok]) & ok2 & ~np.isin(i2, i[ok])
            c, i = np.concatenate([c[ok], c2[want]]), np.concatenate([i[ok], i2[want]])
    finally:
        detector.setDetectorParameters(params)
    return c, i
