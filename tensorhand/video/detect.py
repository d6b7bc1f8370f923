"""ArUco detection in one frame (SPEC §4.2): the detector settings, the detector, the corners of the markers.

:mod:`tensorhand.video.jobs` runs it on every frame of every video (parallel,
resumable) and assembles ``detections.npz``.

Convention: ``corners`` are raw (distorted) pixels in ArUco order TL, TR, BR,
BL, NaN where a marker was not detected.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from ..board import aruco_dictionary
from ..errors import InputError

__all__ = ["DetectorSettings", "make_detector", "detect_markers", "finish_markers", "finish_markers_many",
           "default_refinement", "marker_slots", "opencv_markers"]


@dataclass(frozen=True)
class DetectorSettings:
    """ArUco detector settings (part of the resume fingerprint).

    Attributes:
        dictionary: OpenCV dictionary name.
        corner_refinement: ``"edges"`` (default: OpenCV's unrefined corners, then
            :func:`~tensorhand.video.corners.refine_corners_edges` on the full-resolution image:
            the most accurate and nearly unbiased on small blurred markers,
            experiments/results/corner_bias.md), ``"subpix"`` (OpenCV's
            ``CORNER_REFINE_SUBPIX``, the paper's corners), ``"contour"``, ``"apriltag"``
            (OpenCV's), ``"none"``.
        subpix_window: half-size of the sub-pixel window (px).
        min_marker_perimeter_rate: OpenCV's ``minMarkerPerimeterRate`` (relative to the
            image's larger side); lower finds smaller markers in big frames.
        downscale: detect on frames shrunk by this factor, refine at full resolution
            (see :func:`detect_markers`); 1 = off.
        relative_window: OpenCV's ``relativeCornerRefinmentWinSize`` (sub-pixel window as a
            fraction of a marker cell; OpenCV's default 0.3). On blurred small markers 0.3
            leaves the corners ~0.5 σ_blur inside the marker; 0.5 removes most of that bias
            (experiments/bench_detection.py).
        keyframe_interval: OpenCV searches the whole frame on every ``keyframe_interval``-th
            frame of a detection chunk (the chunk's first frame included) and, in between,
            only regions around the markers seen in the last ``keyframe_interval`` frames
            (:mod:`tensorhand.video.tracking`); a marker found there has exactly the corners a
            whole-frame search gives it. 1 = the whole frame on every frame (the paper's way,
            ``--paper``).
        roi_margin: a region reaches this many marker sides beyond a marker's predicted
            corners (plus the detector's thresholding window and its last motion).
        roi_perimeter_fraction: in a region, OpenCV ignores contours shorter than this
            fraction of the smallest perimeter of the markers the region was made for (most
            of its time goes into following small contours; a marker's perimeter changes
            little from frame to frame); 0 = OpenCV's own limit only.
        sweep_misses: the backward sweep (:class:`~tensorhand.video.tracking.MarkerTracker`)
            stops looking for a marker in older frames after this many kept frames in a row
            without it (a marker that appears between keyframes was mostly not visible before;
            searching the whole window for it was a third of the detection time on hand video).
        edge_tracking: between keyframes, a marker found in the previous frame is refitted by the
            edge fit from its corners there (moved by its last motion) instead of being searched
            for by OpenCV, and kept if its cells still show its code clearly
            (:meth:`~tensorhand.video.tracking.MarkerTracker._follow_edges`); the others are
            searched for as without it. Its corners are then the edge fit's from another start
            than OpenCV's contour, so they are not bit-identical to a whole-frame search's, but
            as close to the truth or closer (experiments/results/accuracy_video.md,
            bench_throughput.md; on real video it also avoids the edge fit's failures from
            OpenCV's worst contours). Applies with ``corner_refinement="edges"`` only (the
            others have no edge fit); ``False`` (``process --no-edge-tracking``): every marker
            between keyframes from an OpenCV search, the whole-frame search's corners bit for bit.
    """

    dictionary: str = "DICT_4X4_50"
    corner_refinement: str = "edges"
    subpix_window: int = 5
    min_marker_perimeter_rate: float = 0.02
    downscale: float = 1.0
    relative_window: float = 0.3
    keyframe_interval: int = 32
    roi_margin: float = 0.5
    roi_perimeter_fraction: float = 0.7
    sweep_misses: int = 8
    edge_tracking: bool = True

    def __post_init__(self) -> None:
        if int(self.keyframe_interval) < 1:
            raise InputError(f"keyframe_interval {self.keyframe_interval}: expected >= 1 (1 = whole frame always)")
        if not float(self.roi_margin) >= 0:
            raise InputError(f"roi_margin {self.roi_margin}: expected >= 0 (marker sides)")
        if not 0 <= float(self.roi_perimeter_fraction) < 1:
            raise InputError(f"roi_perimeter_fraction {self.roi_perimeter_fraction}: expected in [0, 1)")
        if int(self.sweep_misses) < 1:
            raise InputError(f"sweep_misses {self.sweep_misses}: expected >= 1 (kept frames)")

    def to_dict(self) -> dict:
        return dict(dictionary=self.dictionary, corner_refinement=self.corner_refinement,
                    subpix_window=self.subpix_window, min_marker_perimeter_rate=self.min_marker_perimeter_rate,
                    downscale=self.downscale, relative_window=self.relative_window,
                    keyframe_interval=int(self.keyframe_interval), roi_margin=float(self.roi_margin),
                    roi_perimeter_fraction=float(self.roi_perimeter_fraction),
                    sweep_misses=int(self.sweep_misses), edge_tracking=self.follows_edges)

    @property
    def follows_edges(self) -> bool:
        """Whether the tracker follows markers by the edge fit: ``edge_tracking`` with edge-fit corners."""
        return bool(self.edge_tracking) and self.corner_refinement == "edges"


def make_detector(settings: DetectorSettings = DetectorSettings()) -> "cv2.aruco.ArucoDetector":
    """An ``cv2.aruco.ArucoDetector`` with the requested corner refinement.

    ``"edges"`` configures no OpenCV refinement (its unrefined corners start the edge fit
    closer to the truth than ``cornerSubPix``, which wanders by several px on head-on
    markers); the edge-line fit runs in :func:`detect_markers` (pass
    ``corner_refinement="edges"`` there).
    """
    p = cv2.aruco.DetectorParameters()
    methods = {
        "subpix": cv2.aruco.CORNER_REFINE_SUBPIX, "edges": cv2.aruco.CORNER_REFINE_NONE,
        "contour": cv2.aruco.CORNER_REFINE_CONTOUR, "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
        "none": cv2.aruco.CORNER_REFINE_NONE,
    }
    if settings.corner_refinement not in methods:
        raise ValueError(f"corner_refinement {settings.corner_refinement!r}: expected one of {sorted(methods)}")
    p.cornerRefinementMethod = methods[settings.corner_refinement]
    p.cornerRefinementWinSize = int(settings.subpix_window)
    p.minMarkerPerimeterRate = float(settings.min_marker_perimeter_rate)
    p.relativeCornerRefinmentWinSize = float(settings.relative_window)
    return cv2.aruco.ArucoDetector(aruco_dictionary(settings.dictionary), p)


def detect_markers(
    gray: np.ndarray, detector: "cv2.aruco.ArucoDetector", marker_ids: Sequence[int], downscale: float = 1.0,
    corner_refinement: str | None = None,
) -> np.ndarray:
    """Detect markers in one image and scatter them into the fixed marker axis.

    Args:
        gray: uint8 (H, W) image.
        detector: from :func:`make_detector`.
        marker_ids: the M IDs of interest (others are ignored).
        downscale: > 1 detects on a copy shrunk by this factor (``INTER_AREA``) and
            refines the corners with ``cv2.cornerSubPix`` on the full image (window a
            third of a marker cell): several times faster on 5K frames.
        corner_refinement: ``"edges"`` refines OpenCV's corners with
            :func:`~tensorhand.video.corners.refine_corners_edges` on the full-resolution
            image (after ``downscale`` too); markers whose edge fit is degenerate keep
            OpenCV's corners. Other values: the detector's own refinement only. None (default):
            ``"edges"`` when the detector does no OpenCV refinement of its own (as
            :func:`make_detector` builds it for the default ``DetectorSettings()``), else the
            detector's corners as they are — so a detector from :func:`make_detector` gives the
            corners its settings ask for without repeating the setting here.

    Returns:
        float32 (M, 4, 2) corners, NaN where a marker was not found. A marker ID
        found twice in one image is ambiguous and left NaN.
    """
    d = float(downscale)
    img = _shrink(gray, d)
    if corner_refinement is None:
        corner_refinement = default_refinement(detector)
    c, ids = opencv_markers(img, detector)
    return finish_markers(gray, img, c, ids, detector, marker_ids, corner_refinement)


def opencv_markers(img: np.ndarray, detector: "cv2.aruco.ArucoDetector") -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's markers in ``img``: float32 (K, 4, 2) corners (TL, TR, BR, BL) and int64 (K,) IDs, K ≥ 0."""
    corners, ids, _ = detector.detectMarkers(img)
    if ids is None or len(corners) == 0:
        return np.zeros((0, 4, 2), np.float32), np.zeros(0, np.int64)
    return (np.stack([np.asarray(x, np.float32).reshape(4, 2) for x in corners]),
            np.asarray(ids, np.int64).reshape(-1))


def default_refinement(detector: "cv2.aruco.ArucoDetector") -> str:
    """``"edges"`` when the detector does no OpenCV corner refinement of its own, else ``"opencv"``."""
    none = detector.getDetectorParameters().cornerRefinementMethod == cv2.aruco.CORNER_REFINE_NONE
    return "edges" if none else "opencv"


def _shrink(gray: np.ndarray, d: float) -> np.ndarray:
    """The frame shrunk by ``d`` (``INTER_AREA``) for detection; the frame itself for ``d <= 1``."""
    if d <= 1:
        return gray
    return cv2.resize(gray, (int(round(gray.shape[1] / d)), int(round(gray.shape[0] / d))),
                      interpolation=cv2.INTER_AREA)


def finish_markers(
    gray: np.ndarray, img: np.ndarray, c: np.ndarray, ids: np.ndarray, detector: "cv2.aruco.ArucoDetector",
    marker_ids: Sequence[int], corner_refinement: str,
) -> np.ndarray:
    """OpenCV's (K, 4, 2) corners ``c`` of markers ``ids`` (K,), found in ``img`` (``gray`` or a shrunk
    copy), refined on the full-resolution ``gray`` and scattered into the fixed marker axis (M, 4, 2).

    Shared by :func:`detect_markers` and the ROI tracker (:mod:`tensorhand.video.tracking`), so a marker
    gets the same corners whichever of the two found it; :func:`finish_markers_many` does the same for
    several sets at once.
    """
    return finish_markers_many([(gray, img, c, ids)], detector, marker_ids, corner_refinement)[0]


#: Reach and largest corner move (px) of the edge fit's second try, twice ``refine_corners_edges``' defaults: a fit
#: that fails from OpenCV's corners is tried once more with these. On the real marker-chessboard video (tests/data), 1 % of
#: the whole-frame detections (large markers, OpenCV's contour 3.5–4.4 px off) failed the fit and took
#: cornerSubPix's corners, ~4 px inside the marker; 85 % of them fit with the wider reach, within 0.5 px of the
#: corners the edge tracking follows there.
WIDE_REACH_PX, WIDE_SHIFT_PX = 8.0, 6.0


def finish_markers_many(
    sets: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]], detector: "cv2.aruco.ArucoDetector",
    marker_ids: Sequence[int], corner_refinement: str,
) -> list[np.ndarray]:
    """:func:`finish_markers` of several ``(gray, img, c, ids)`` sets (frames of one video) in one refinement.

    Each set's (M, 4, 2) result equals :func:`finish_markers` of that set alone: the edge fit of a marker
    does not depend on the other markers or frames of its call
    (:func:`~tensorhand.video.corners.refine_corners_edges`), whose cost is mostly per call, so the
    tracker refines several frames' markers at once. The frames must share one size.
    """
    ids_arr = np.asarray(marker_ids, np.int64)
    outs = [np.full((len(ids_arr), 4, 2), np.nan, np.float32) for _ in sets]
    cs = []
    for gray, img, c, ids in sets:
        c = np.asarray(c, np.float32).reshape(-1, 4, 2)
        if len(c) and img.shape != gray.shape:
            sx, sy = gray.shape[1] / img.shape[1], gray.shape[0] / img.shape[0]
            c = (c + 0.5) * np.array([sx, sy], np.float32) - 0.5
        cs.append(c)
    n = np.array([len(c) for c in cs], np.intp)
    if not n.sum():
        return outs
    live = np.flatnonzero(n)
    grays = [sets[j][0] for j in live]
    which = np.repeat(np.arange(len(live)), n[live])
    c = np.concatenate([cs[j] for j in live])
    if corner_refinement == "edges":
        from .corners import refine_corners_edges

        cells = int(detector.getDictionary().markerSize) + 2
        r, ok = refine_corners_edges(grays, c, image_index=which, cells_across=cells, return_ok=True)
        if not ok.all():  # OpenCV's contour further off than the fit reaches: once more, reaching twice as far
            bad = np.flatnonzero(~ok)
            r2, ok2 = refine_corners_edges(grays, c[bad], image_index=which[bad], cells_across=cells, return_ok=True,
                                           reach_px=WIDE_REACH_PX, max_shift_px=WIDE_SHIFT_PX)
            r[bad[ok2]], ok[bad[ok2]] = r2[ok2], True
        c = r.astype(np.float32)
        for u in np.unique(which[~ok]):  # degenerate edge fits: OpenCV's sub-pixel corners instead
            sel = np.flatnonzero(~ok & (which == u))
            c[sel] = _subpix_full_res(grays[u], c[sel])
    else:
        for u, j in enumerate(live):
            if sets[j][1].shape != sets[j][0].shape:
                sel = which == u
                c[sel] = _subpix_full_res(grays[u], c[sel])
    parts = np.split(c, np.cumsum(n[live])[:-1])
    for j, cj in zip(live, parts):
        k, slot = marker_slots(sets[j][3], ids_arr)
        outs[j][slot] = cj[k]
    return outs


def marker_slots(ids: np.ndarray, marker_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Which of K found ``ids`` go where on the marker axis ``marker_ids`` (M,).

    Returns ``(k, slot)``: indices into the found markers and their positions in
    ``marker_ids`` (the first, if an ID is listed twice); IDs found more than once in the
    image (ambiguous) and IDs not of interest are left out. Called several times per frame
    by the tracker, so it looks slots up in a table over the IDs (:func:`_slot_table`).
    """
    ids = np.asarray(ids, np.int64).reshape(-1)
    table = _slot_table(np.asarray(marker_ids, np.int64).tobytes())
    if not len(ids) or not len(table):
        return np.zeros(0, np.intp), np.zeros(0, np.intp)
    known = (ids >= 0) & (ids < len(table))
    at = np.where(known, ids, 0)
    slot = np.where(known, table[at], -1)
    once = np.bincount(ids[known], minlength=len(table))[at] == 1
    k = np.flatnonzero((slot >= 0) & once)
    return k, slot[k]


@functools.lru_cache(maxsize=16)
def _slot_table(marker_ids_bytes: bytes) -> np.ndarray:
    """(max ID + 1,) position of each ID on the marker axis (its first listing), −1 where not of interest
    (read-only; keyed by the int64 bytes of the marker axis)."""
    m = np.frombuffer(marker_ids_bytes, np.int64)
    m = m[m >= 0]
    t = np.full(int(m.max()) + 1 if len(m) else 0, -1, np.intp)
    pos = np.flatnonzero(np.frombuffer(marker_ids_bytes, np.int64) >= 0)
    t[m[::-1]] = pos[::-1]  # the first listing wins
    t.flags.writeable = False
    return t


def _subpix_full_res(gray: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``cv2.cornerSubPix`` of (K, 4, 2) corners on the full image, window ≈ a third of a marker cell."""
    c = np.array(c, np.float32)
    if c.shape[0] == 0:
        return c
    side = np.linalg.norm(c - np.roll(c, 1, axis=1), axis=-1).mean(1)  # (K,) px
    win = np.clip(np.round(side / 18), 2, 12).astype(int)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    for w in np.unique(win):  # one call per window size (a handful), not per marker
        sel = np.flatnonzero(win == w)
        pts = np.ascontiguousarray(c[sel].reshape(-1, 1, 2))
        c[sel] = cv2.cornerSubPix(gray, pts, (int(w), int(w)), (-1, -1), crit).reshape(-1, 4, 2)
    return c
