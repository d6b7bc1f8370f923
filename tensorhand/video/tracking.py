"""Marker detection between keyframes: OpenCV searches only regions around markers seen lately.

OpenCV's ``detectMarkers`` thresholds the whole frame at several window sizes and
follows every contour; on a 2560×1440 hand frame that is 60–90 ms, though the
markers cover a few per cent of it. :class:`MarkerTracker` therefore searches the
whole frame only on *keyframes* (every ``keyframe_interval``-th frame of a detection
chunk, its first frame included) and, on the frames between, only regions of
interest (ROIs): boxes around the markers seen in the last ``keyframe_interval``
frames, at their last corners moved by their last frame-to-frame motion, widened by
``roi_margin`` marker sides, by that motion, and by the detector's largest
thresholding window (:func:`~tensorhand.video.rois.roi_boxes`). Overlapping boxes are
merged (one OpenCV call per merged box, :func:`~tensorhand.video.rois.detect_in_rois`).

Why the corners do not change (without edge tracking, below): a marker found in a box
gets the corners a whole-frame search gives it. Its pixels and those around it within half a
thresholding window are the same in the crop (the box keeps that far from the
marker; a marker found nearer a box edge is searched again in a box of its own);
OpenCV's size limits, which are relative to the image's larger side, are rescaled
to the crop's (:func:`~tensorhand.video.rois.crop_parameters`), and the edge-fit refinement and the ID
bookkeeping are :func:`tensorhand.video.detect.finish_markers` on the full frame in
both cases. The exception, about 1 in 7,000 detections on rendered hand video
(experiments/results/bench_throughput.md): a marker OpenCV finds as several
near-identical candidates (one per thresholding window), between which its choice
depends on the image's extent, so the crop may pick another (1 px away). What can
change is *recall*: a marker that shows on no keyframe and in no box while it is
visible is missed (experiments/bench_throughput.py measures recall against the
whole-frame search on rendered hand video).

With ``DetectorSettings.edge_tracking`` (the default; ``process --no-edge-tracking`` turns
it off) a marker found in the previous frame is not searched for by OpenCV at all: the edge fit refits it
from its corners there moved by its last motion, and it is kept if its cells still show
its code (:meth:`MarkerTracker._follow_edges`,
:func:`~tensorhand.video.marker_cells.refit_markers`); only the others get boxes. Its
corners are then the fit's from another start (0.04–0.1 px, median, from the whole-frame
search's on rendered video) and as close to the truth (the edge-tracking rows of
experiments/results/accuracy_video.md and bench_throughput.md). It halves
detection time where markers stay in view from frame to frame (the 2560×1440 grids); on
hand video, where markers come and go, the keyframes, the boxes for the others (wider for
a marker not seen in the previous frame, :data:`GONE_MARGIN`) and the backward sweeps
remain, and it costs more (17.6 vs 15.0 ms a frame, experiments/results/bench_throughput.md).

Why the tracker restarts on every chunk: the detections of a chunk then depend
only on that chunk's frames and on the whole-frame search of the frame before it
(its *prior*, :meth:`MarkerTracker.seed`: the markers seen there get boxes in the
chunk's first interval), so a resumed run, any split of a video into frame ranges
over workers, and the local and Ray backends give identical results.

No torch here: detection worker processes import this module.
"""

from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from .detect import DetectorSettings, _shrink, finish_markers_many, make_detector, marker_slots, opencv_markers
from .marker_cells import refit_markers
from .rois import copy_parameters, crop_parameters, detect_in_rois, roi_boxes, threshold_pad_px

__all__ = ["MarkerTracker", "track_frames", "roi_boxes", "crop_parameters", "detect_in_rois"]


#: Most bytes of grey frames a tracker keeps for the backward search (caps the keyframe interval on huge frames).
BUFFER_BYTES = 512 << 20
#: Frames whose markers the tracker refines in one edge-fit call (its cost is mostly per call:
#: ~0.30 ms a marker for one 2560×1440 frame's 20 markers, ~0.18 for 8 frames').
REFINE_FRAMES = 8
#: With edge tracking, a marker not seen in the previous frame is searched for in a box this many times wider: it
#: is not where its last motion says (it flickered out of view), and no box of a followed neighbour covers it any
#: more (without edge tracking, those merged boxes usually did). 15 rendered hand videos, one thread: recall vs the
#: whole-frame search 0.9896 (×1) → 0.9953 (×3), 14.5 → 16.0 ms a frame; the grids have no such markers.
GONE_MARGIN = 3.0


class MarkerTracker:
    """Keyframe + ROI detection of the M markers of one video chunk, frame after frame.

    Forward: a keyframe searches the whole frame; the frames after it search boxes around
    the markers seen in the last ``keyframe_interval`` frames (module docstring).
    Backward: the last ``keyframe_interval`` frames are kept; on a keyframe, and on any
    frame that finds a marker not seen in that window, the kept frames are swept newest
    first (:meth:`_search_back`), searching each for the markers that a later frame of the
    window showed and it did not, and giving up on a marker after ``sweep_misses`` kept
    frames in a row without it. :meth:`end_chunk` makes the chunk's last frame a
    keyframe too. A marker is therefore missed only if it shows on no keyframe and in no
    box for as long as it is visible, moves out of its box, or shows between keyframes
    only before a gap of more than ``sweep_misses`` frames.

    State (explicit arrays over the marker axis, reset by :meth:`reset`): the last OpenCV
    corners of each marker in the detection image (M, 4, 2), the frame they were seen in
    (M,), their last frame-to-frame shift (M, 2) px, the kept frames (grey image, the
    corners returned for it, OpenCV's corners of it), and the OpenCV markers not yet refined
    (the edge fit runs on :data:`REFINE_FRAMES` frames' markers at once, :meth:`_refine`;
    tracking itself follows OpenCV's corners, so it does not wait for the fit).

    Convention: frames are indexed as in the video; a frame is a keyframe when it is the
    first after a :meth:`reset`, ``keyframe_interval`` (capped so that the kept frames fit
    :data:`BUFFER_BYTES`) frames after the last keyframe, or the last frame before
    :meth:`end_chunk`. The corners arrays returned by :meth:`detect` are those of
    :func:`~tensorhand.video.detect.detect_markers` (float32 (M, 4, 2), raw pixels of the
    full frame, NaN where not found) and are **filled in place** by the batched edge fit and
    the backward sweeps of later frames of the chunk: read them after :meth:`end_chunk`.
    """

    def __init__(self, detector: "cv2.aruco.ArucoDetector", marker_ids: Sequence[int],
                 settings: DetectorSettings = DetectorSettings()):
        self.detector = detector
        self.marker_ids = np.asarray(marker_ids, np.int64)
        self.settings = settings
        self.params = detector.getDetectorParameters()
        self.refinement = settings.corner_refinement  # as detect_video passes it to detect_markers
        self.pad_px = threshold_pad_px(self.params)
        self._scratch = copy_parameters(self.params)  # the boxes' size limits are written into this copy
        self.counts = {"keyframes": 0, "roi_frames": 0, "sweeps": 0, "recovered": 0, "edge_followed": 0,
                       "edge_lost": 0}
        self._prior: tuple[int, np.ndarray] | None = None
        # OpenCV markers to refine (_refine): (corners to fill, grey, detection image, corners, IDs, own frame's)
        self.pending: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]] = []
        self.reset()

    def reset(self) -> None:
        """Forget every marker and the kept frames (the next frame is a keyframe), after refining the
        markers found so far."""
        self._refine()
        M = len(self.marker_ids)
        self.last = np.full((M, 4, 2), np.nan)
        self.seen = np.full(M, np.iinfo(np.int64).min // 2, np.int64)
        self.shift = np.zeros((M, 2))
        # edge_tracking: each marker's last returned corners (full-resolution px), their frame, their last motion
        self.fit_last = np.full((M, 4, 2), np.nan)
        self.fit_seen = np.full(M, np.iinfo(np.int64).min // 2, np.int64)
        self.fit_shift = np.zeros((M, 4, 2))
        self.last_key: int | None = None
        # (frame, grey, returned corners, OpenCV corners in detection px (M, 4, 2), (M,) markers OpenCV searched
        # for there: all on a keyframe, the boxed ones between) of the last frames
        self.kept: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

    def interval(self, gray: np.ndarray) -> int:
        """The keyframe interval (and kept window) used for frames of ``gray``'s size."""
        return max(1, min(int(self.settings.keyframe_interval), BUFFER_BYTES // max(gray.nbytes, 1)))

    def seed(self, gray: np.ndarray, frame: int) -> None:
        """Let the next chunk start from the markers of ``frame``, the frame just before it.

        The markers a whole-frame search finds there are the *prior* of the next chunk: they
        count as seen at ``frame`` (no motion), so the boxes of the chunk's first interval
        include them even where its first keyframe does not show them. :meth:`end_chunk`
        keeps its closing keyframe (a whole-frame search of the chunk's last frame) as the prior,
        so after it this is a no-op for that frame; a worker that starts on a later chunk calls it
        on the frame before, and gets the same prior."""
        if self._prior is not None and self._prior[0] == frame:
            return
        c, i = opencv_markers(_shrink(gray, float(self.settings.downscale)), self.detector)
        self._prior = (int(frame), self._scatter(c, i))

    def detect(self, gray: np.ndarray, frame: int) -> np.ndarray:
        """The (M, 4, 2) corners of the markers in ``gray`` (uint8 (H, W)), frame index ``frame``."""
        K = self.interval(gray)
        img = _shrink(gray, float(self.settings.downscale))
        if self.last_key is None and self._prior is not None:
            f0, raw0 = self._prior
            self._prior = None
            if f0 < frame:  # the prior: markers seen on the frame before the chunk
                vis = np.isfinite(raw0).all((1, 2))
                self.last[vis], self.seen[vis], self.shift[vis] = raw0[vis], f0, 0.0
        key = self.last_key is None or K <= 1 or frame - self.last_key >= K or frame < self.last_key
        searched = np.ones(len(self.marker_ids), bool)
        if key:
            c, i = self._keyframe(img, frame)
            sweep = np.ones(len(self.marker_ids), bool)
        else:
            followed = self._follow_edges(gray, frame) if self.settings.follows_edges else None
            recent = np.flatnonzero(frame - self.seen < K)
            if followed is not None:
                recent = recent[~np.isin(recent, followed[0])]
            c, i = np.zeros((0, 4, 2), np.float32), np.zeros(0, np.int64)
            searched[:] = False
            searched[recent] = True
            if recent.size:
                dt = np.minimum(frame - self.seen[recent], 3)
                pred = self.last[recent] + self.shift[recent][:, None, :] * dt[:, None, None]
                motion = np.linalg.norm(self.shift[recent], axis=-1) * dt
                reach = float(self.settings.roi_margin) * dt * (1.0 if followed is None else
                                                                np.where(dt > 1, GONE_MARGIN, 1.0))
                c, i = self._boxes(img, pred, motion, reach, recent, self.seen[recent] == frame - 1)
            if followed is not None and len(i):  # a box may show a followed marker too: the fit's corners stand
                keep = ~np.isin(i, self.marker_ids[followed[0]])
                c, i = c[keep], i[keep]
            self.counts["roi_frames"] += 1
            k, s = marker_slots(i, self.marker_ids)
            sweep = np.zeros(len(self.marker_ids), bool)
            sweep[s[frame - self.seen[s] >= K]] = True  # found, not seen in the window: new here
            return self._record(gray, img, frame, c, i, sweep, K, followed=followed, searched=searched)
        return self._record(gray, img, frame, c, i, sweep, K)

    def _follow_edges(self, gray: np.ndarray, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """``edge_tracking``: the markers found in the previous frame, refitted from their corners there (the
        fitted ones, or OpenCV's where OpenCV found them) moved by their last motion
        (:func:`~tensorhand.video.marker_cells.refit_markers`, no OpenCV search).

        Returns (slots (L,), float32 corners (L, 4, 2) in full-resolution px) of the markers kept."""
        cont = np.flatnonzero(self.fit_seen == frame - 1)
        ok, r = refit_markers(gray, self.fit_last[cont] + self.fit_shift[cont], self.fit_last[cont],
                              self.marker_ids[cont], self.settings.dictionary)
        self.counts["edge_followed"] += int(ok.sum())
        self.counts["edge_lost"] += int((~ok).sum())
        return cont[ok], r[ok]

    def end_chunk(self) -> None:
        """Finish the chunk: its last frame becomes a keyframe (whole-frame search and backward sweep), then
        :meth:`reset`, keeping that frame's markers as the next chunk's prior (:meth:`seed`). Call before
        reading the corners returned for the chunk."""
        prior = None
        self._refine()
        if self.kept and self.kept[-1][0] != self.last_key:
            frame, gray, out, *_ = self.kept.pop()
            img = _shrink(gray, float(self.settings.downscale))
            c, i = self._keyframe(img, frame)
            self._record(gray, img, frame, c, i, np.ones(len(self.marker_ids), bool), self.interval(gray), out)
        if self.kept:  # the last frame is a keyframe now: its whole-frame search (later sweeps may add to it)
            prior = (self.last_key, self._key_raw)
        self.reset()
        self._prior = prior

    def _keyframe(self, img: np.ndarray, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """The whole-frame search of keyframe ``frame`` (its OpenCV corners kept for the next chunk's prior)."""
        c, i = opencv_markers(img, self.detector)
        self.counts["keyframes"] += 1
        self.last_key, self._key_raw = frame, self._scatter(c, i)
        return c, i

    def _scatter(self, c: np.ndarray, ids: np.ndarray) -> np.ndarray:
        """OpenCV's (K, 4, 2) corners of ``ids`` (K,) on the marker axis: float64 (M, 4, 2), NaN elsewhere."""
        raw = np.full((len(self.marker_ids), 4, 2), np.nan)
        k, s = marker_slots(ids, self.marker_ids)
        raw[s] = np.asarray(c, np.float64)[k]
        return raw

    def _boxes(self, img: np.ndarray, corners: np.ndarray, motion: np.ndarray, margin: float | np.ndarray,
               slots: np.ndarray, fresh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """OpenCV's markers in the merged boxes around the K markers ``slots`` (K,) at ``corners`` (K, 4, 2)
        (:func:`roi_boxes`). A ``fresh`` (K,) marker (shown by the neighbouring frame) that is not found is
        searched for once more in a box of twice the reach: OpenCV sometimes misses a marker in a tight crop
        that it finds in a wider one."""
        f = float(self.settings.roi_perimeter_fraction)
        reach = np.broadcast_to(np.asarray(margin, np.float64), (len(slots),))

        def run(sel: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
            boxes, per = roi_boxes(corners[sel], motion[sel] * scale, img.shape, reach[sel] * scale, self.pad_px, True)
            return detect_in_rois(img, self.detector, boxes, self.params, self.pad_px,
                                  float(self.settings.roi_margin), per * f if f > 0 else None, self._scratch)

        c, i = run(np.ones(len(slots), bool), 1.0)
        _, got = marker_slots(i, self.marker_ids)
        lost = fresh & ~np.isin(slots, got)
        if lost.any():
            c2, i2 = run(lost, 2.0)
            k2, s2 = marker_slots(i2, self.marker_ids)
            want = np.isin(s2, slots[lost]) & ~np.isin(s2, got)
            c, i = np.concatenate([c, c2[k2[want]]]), np.concatenate([i, i2[k2[want]]])
        return c, i

    def _record(self, gray: np.ndarray, img: np.ndarray, frame: int, c: np.ndarray, ids: np.ndarray,
                sweep: np.ndarray, K: int, out: np.ndarray | None = None,
                followed: tuple[np.ndarray, np.ndarray] | None = None,
                searched: np.ndarray | None = None) -> np.ndarray:
        """Sweep back for the ``sweep`` (M,) markers found here, update the state, keep the frame; its
        corners go into ``out`` (a new array by default; a frame searched again replaces its corners).
        ``followed``: (slots, full-resolution corners) of the markers :meth:`_follow_edges` kept;
        ``searched`` (M,): the markers OpenCV searched for here (default: all, a keyframe)."""
        raw = self._scatter(c, ids)
        if followed is not None and followed[0].size:  # in the detection image's px, as OpenCV's corners
            sx, sy = img.shape[1] / gray.shape[1], img.shape[0] / gray.shape[0]
            raw[followed[0]] = (followed[1].astype(np.float64) + 0.5) * [sx, sy] - 0.5
        start = sweep & np.isfinite(raw).all((1, 2))
        if K > 1 and self.kept and (start.any() or sweep.all()):  # K = 1: the whole frame, nothing else
            self._search_back(raw, sweep, min(K, int(self.settings.sweep_misses)))
        self._update(raw, frame)
        if out is None:
            out = np.full((len(self.marker_ids), 4, 2), np.nan, np.float32)
        out[...] = np.nan
        self.pending.append((out, gray, img, c, ids, True))
        self.kept.append((frame, gray, out, raw, np.ones(len(self.marker_ids), bool) if searched is None
                          else searched))
        del self.kept[:-K]
        if self.settings.follows_edges:
            # the next frame follows this one's markers from their corners here: the fitted ones where followed,
            # OpenCV's (in full-resolution px; refined later, with the batch) where found by OpenCV
            fx, fy = gray.shape[1] / img.shape[1], gray.shape[0] / img.shape[0]
            now = (raw + 0.5) * [fx, fy] - 0.5
            if followed is not None:
                out[followed[0]] = followed[1]
                now[followed[0]] = followed[1]
            vis = np.isfinite(now).all((1, 2))
            step = (self.fit_seen == frame - 1) & vis
            self.fit_shift = np.where(step[:, None, None], now - self.fit_last, 0.0)
            self.fit_last[vis], self.fit_seen[vis] = now[vis], frame
        if sum(p[5] for p in self.pending) >= REFINE_FRAMES:
            self._refine()
        return out

    def _refine(self) -> None:
        """Edge-fit the pending OpenCV markers in one call and fill them into their frames' corners, in the
        order they were found: a frame's own markers, then what later sweeps recovered there where it has
        none (each set is scattered as :func:`~tensorhand.video.detect.finish_markers` of it alone would)."""
        if not self.pending:
            return
        res = finish_markers_many([p[1:5] for p in self.pending], self.detector, self.marker_ids, self.refinement)
        for (out, *_, own), r in zip(self.pending, res):
            if own:  # where OpenCV found them (the markers the edge fit followed are in place already)
                fin = np.isfinite(r).all((1, 2))
                out[fin] = r[fin]
            else:
                fill = np.isfinite(r).all((1, 2)) & ~np.isfinite(out).all((1, 2))
                out[fill] = r[fill]
                self.counts["recovered"] += int(fill.sum())
        self.pending = []

    def _search_back(self, raw_now: np.ndarray, only: np.ndarray, memory: int) -> None:
        """Backward sweep over the kept frames, newest first, from this frame's OpenCV corners ``raw_now``
        (M, 4, 2), for the markers in ``only`` (M,): on kept frame j, a marker not found there but shown by
        one of the ``memory`` frames after it (``min(keyframe_interval, sweep_misses)``) is searched for in a
        box around its corners there (moved by its frame-to-frame shift); what is found is filled into frame
        j's corners. A marker OpenCV already searched for on frame j (its whole-frame search, or a box on
        the way forwards, or an earlier sweep) is not searched for there again: a second box almost never
        finds it (8 of 38,508 detections of the rendered hand videos and 2560 grids were lost), and those
        searches were a quarter of the detection time on hand video."""
        self.counts["sweeps"] += 1
        last = np.where(only[:, None, None], raw_now, np.nan)
        age = np.where(np.isfinite(last).all((1, 2)), 0, memory + 1)  # frames since a later frame showed it
        shift = np.zeros((len(only), 2))  # px per frame, backwards
        for _, gray, out, raw, searched in reversed(self.kept):
            age = age + 1
            cand = only & (age <= memory) & ~np.isfinite(raw).all((1, 2)) & ~searched
            if cand.any():
                img = _shrink(gray, float(self.settings.downscale))
                dt = np.minimum(age[cand], 3)
                cs = np.flatnonzero(cand)
                cf, idf = self._boxes(img, last[cand] + shift[cand][:, None, :] * dt[:, None, None],
                                      np.linalg.norm(shift[cand], axis=-1) * dt, float(self.settings.roi_margin) * dt,
                                      cs, age[cand] == 1)
                searched |= cand  # (in place: a later sweep does not search frame j for them again)
                kf, sf = marker_slots(idf, self.marker_ids)
                hit = cand[sf]
                if hit.any():  # refined with the next batch (_refine), filled where frame j has none
                    self.pending.append((out, gray, img, cf[kf[hit]], idf[kf[hit]], False))
                raw[sf[hit]] = np.asarray(cf, np.float64)[kf[hit]]
            found = only & np.isfinite(raw).all((1, 2))
            step = np.nan_to_num((raw - last).mean(1))
            shift = np.where((found & (age == 1))[:, None], step, np.where(found[:, None], 0.0, shift))
            last = np.where(found[:, None, None], raw, last)
            age = np.where(found, 0, age)
            if not (only & (age <= memory)).any():
                break

    def _update(self, raw: np.ndarray, frame: int) -> None:
        """Record the corners (detection-image px, (M, 4, 2), NaN where not found) of the markers found in
        ``frame``."""
        s = np.flatnonzero(np.isfinite(raw).all((1, 2)))
        ck = raw[s]
        cont = (self.seen[s] == frame - 1)[:, None]
        self.shift[s] = np.where(cont, (ck - self.last[s]).mean(1), 0.0)
        self.last[s] = ck
        self.seen[s] = frame


def track_frames(frames: Sequence[np.ndarray], marker_ids: Sequence[int],
                 settings: DetectorSettings = DetectorSettings(), chunk_frames: int = 64,
                 first_frame: int = 0) -> np.ndarray:
    """Tracked detection of decoded grey frames in memory, in chunks as the detection jobs run it.

    Args:
        frames: F uint8 (H, W) frames, consecutive, the first of them video frame ``first_frame``.
        marker_ids: the M IDs of interest.
        settings: detector settings (``keyframe_interval=1``: the whole frame on every frame).
        chunk_frames: the tracker restarts (with its prior) every this many frames, counted from frame 0.
        first_frame: video index of ``frames[0]`` (chunk boundaries are multiples of ``chunk_frames``).

    Returns:
        float32 (F, M, 4, 2) corners, NaN where not found: what ``detect_video`` writes for those frames
        (when ``frames[0]`` starts a chunk).
    """
    tr = MarkerTracker(make_detector(settings), marker_ids, settings)
    out = []
    for k, g in enumerate(frames):
        f = first_frame + k
        if f % chunk_frames == 0 and k:
            tr.end_chunk()
        out.append(tr.detect(g, f))
    tr.end_chunk()
    return np.stack(out) if out else np.zeros((0, len(marker_ids), 4, 2), np.float32)
