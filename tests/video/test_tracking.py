"""Keyframe + ROI detection (tensorhand.video.tracking): same corners as the whole-frame search, recall, rules."""

from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from tensorhand.errors import InputError
from tensorhand.video.detect import DetectorSettings, detect_markers, make_detector
from tensorhand.video.tracking import MarkerTracker, track_frames

DATA = Path(__file__).resolve().parents[1] / "data" / "aruco_lib_testdata" / "single"
CHESSBOARD = Path(__file__).resolve().parents[1] / "data" / "aruco_lib_testdata" / "chessboard" / "chessboard.avi"


def _track(frames, settings, ids, chunk=64):
    det = make_detector(settings)
    tr = MarkerTracker(det, ids, settings)
    out = []
    for i, g in enumerate(frames):
        if i % chunk == 0 and i:
            tr.end_chunk()
        out.append(tr.detect(g, i))
    tr.end_chunk()
    return np.array(out), tr


def _paste_video(n_frames=40, W=640, H=360, seed=0, gap_marker=False):
    """Markers pasted on a textured background with known corners (the truth is the pasting, not a detector).

    Marker 1..4 move slowly across the frame and are always visible; marker 5 appears at frame 5 (away from
    the others) and stays; marker 6 is visible only in frames 20-23 and right next to marker 1; marker 7
    (alone in a corner) is visible in frames 0-15 and 17-30 only. With ``gap_marker``, marker 8 (still, alone
    at the bottom) is visible in frames 2-5 and 10-30 only.
    """
    rng = np.random.default_rng(seed)
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    bg = cv2.GaussianBlur(rng.normal(128, 40, (H // 4, W // 4)).astype(np.float32), (0, 0), 1.5)
    bg = cv2.resize(bg, (W, H), interpolation=cv2.INTER_CUBIC)
    side = 36
    q = side // 6
    src = {m: cv2.copyMakeBorder(cv2.aruco.generateImageMarker(d, m, side), q, q, q, q, cv2.BORDER_CONSTANT,
                                 value=255).astype(np.float32) for m in range(1, 9)}
    S = side + 2 * q
    src_c = np.array([[q, q], [q + side, q], [q + side, q + side], [q, q + side]], np.float64) - 0.5
    start = {1: (120, 100), 2: (300, 110), 3: (480, 120), 4: (200, 250), 5: (560, 280), 6: (120 + 70, 100),
             7: (60, 300), 8: (400, 320)}
    vel = {1: (1.5, 0.5), 2: (-1.0, 1.0), 3: (0.5, 1.5), 4: (2.0, -0.5), 5: (-1.0, -0.5), 6: (1.5, 0.5), 7: (0.5, -0.5),
           8: (0.0, 0.0)}
    frames, truth = [], np.full((n_frames, 9 if gap_marker else 8, 4, 2), np.nan)
    for f in range(n_frames):
        img = bg.copy()
        for m in range(1, 9 if gap_marker else 8):
            if ((m == 5 and f < 5) or (m == 6 and not 20 <= f <= 23) or (m == 7 and (f == 16 or f > 30))
                    or (m == 8 and not (2 <= f <= 5 or 10 <= f <= 30))):
                continue
            ang = 0.2 * np.sin(0.1 * f + m)
            x, y = np.add(start[m], np.multiply(vel[m], f))
            A = cv2.getRotationMatrix2D((S / 2 - 0.5, S / 2 - 0.5), np.degrees(ang), 1.0)
            A[:, 2] += (x - S / 2, y - S / 2)
            patch = cv2.warpAffine(src[m], A, (W, H), flags=cv2.INTER_LINEAR, borderValue=0)
            mask = cv2.warpAffine(np.ones((S, S), np.float32), A, (W, H), flags=cv2.INTER_LINEAR, borderValue=0)
            img = img * (1 - mask) + patch * mask
            truth[f, m] = cv2.transform(src_c[None], A)[0]
        img = cv2.GaussianBlur(img, (0, 0), 0.8) + rng.normal(0, 2, img.shape)
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
    return frames, truth


@pytest.fixture(scope="module")
def pasted():
    return _paste_video()


def test_interval_one_is_the_whole_frame_search(pasted):
    frames, _ = pasted
    st = DetectorSettings(keyframe_interval=1)
    det = make_detector(st)
    trk, tr = _track(frames, st, range(8))
    whole = np.array([detect_markers(g, det, range(8)) for g in frames])
    np.testing.assert_array_equal(trk, whole)
    assert tr.counts["roi_frames"] == 0


def test_tracked_markers_match_truth_and_the_whole_frame_corners(pasted):
    frames, truth = pasted
    st = DetectorSettings(keyframe_interval=16, edge_tracking=False)
    det = make_detector(st)
    trk, tr = _track(frames, st, range(8), chunk=40)
    whole = np.array([detect_markers(g, det, range(8)) for g in frames])
    vis_t, vis_w = np.isfinite(trk).all((-1, -2)), np.isfinite(whole).all((-1, -2))
    vis_truth = np.isfinite(truth).all((-1, -2))
    assert vis_w[vis_truth].mean() > 0.97  # the scene is detectable
    both = vis_t & vis_w
    np.testing.assert_array_equal(trk[both], whole[both])  # same corners, bit for bit
    assert not (vis_t & ~vis_truth).any()  # nothing invented
    # against the pasted truth (not the detector's own output)
    err = np.linalg.norm(trk[vis_t] - truth[vis_t], axis=-1)
    assert np.median(err) < 0.25 and err.max() < 1.0
    # marker 5 appears at frame 5, away from every box: found at the keyframe at 16, then the backward sweep
    # fills frames 5..15 in
    np.testing.assert_array_equal(vis_t[:, 5], vis_w[:, 5])
    assert vis_t[5:16, 5].all() and tr.counts["recovered"] >= 10
    # marker 6 (frames 20-23) shows next to marker 1: its box finds it although no keyframe sees it
    np.testing.assert_array_equal(vis_t[18:26, 6], vis_w[18:26, 6])
    assert tr.counts["roi_frames"] > tr.counts["keyframes"] * 5  # most frames were searched in boxes only


@pytest.mark.parametrize("edge_tracking", [False, True])
def test_refining_several_frames_at_once_changes_nothing(pasted, monkeypatch, edge_tracking):
    """The tracker refines REFINE_FRAMES frames' OpenCV markers per edge-fit call; one frame per call gives the same
    corners bit for bit, the backward sweeps' fills included, with and without edge tracking (whose followed
    markers are fitted frame by frame, in place before the batch fills the others)."""
    from tensorhand.video import tracking

    frames, _ = pasted
    st = DetectorSettings(keyframe_interval=16, edge_tracking=edge_tracking)
    batched, tb = _track(frames, st, range(8), chunk=40)
    monkeypatch.setattr(tracking, "REFINE_FRAMES", 1)
    single, ts = _track(frames, st, range(8), chunk=40)
    np.testing.assert_array_equal(batched, single)
    assert tb.counts == ts.counts and tb.counts["recovered"] >= 10
    assert tb.counts["edge_followed"] >= 100 if edge_tracking else tb.counts["edge_followed"] == 0


def test_edge_tracking_follows_markers_to_the_truth(pasted):
    """With edge tracking (the default) the markers between keyframes come from the edge fit alone: as close to the pasted
    truth as the whole-frame search's, found where it finds them, nothing invented."""
    frames, truth = pasted
    st = DetectorSettings(keyframe_interval=16)
    trk, tr = _track(frames, st, range(8), chunk=40)
    det = make_detector(DetectorSettings())
    whole = np.array([detect_markers(g, det, range(8)) for g in frames])
    vis_t, vis_w = np.isfinite(trk).all((-1, -2)), np.isfinite(whole).all((-1, -2))
    vis_truth = np.isfinite(truth).all((-1, -2))
    assert not (vis_t & ~vis_truth).any()
    assert (vis_t & vis_w).sum() >= 0.98 * vis_w.sum()
    assert tr.counts["edge_followed"] > 0.8 * tr.counts["roi_frames"] * 4  # most markers followed, not searched
    err_t = np.linalg.norm(trk[vis_t] - truth[vis_t], axis=-1)
    err_w = np.linalg.norm(whole[vis_w] - truth[vis_w], axis=-1)
    assert np.median(err_t) < 0.25 and err_t.max() < 1.0
    assert np.mean(err_t) < np.mean(err_w) + 0.02
    # followed corners are the fit's from another start: close to, not equal to, the whole-frame search's
    both = vis_t & vis_w
    d = np.abs(trk[both] - whole[both]).max((-1, -2))
    assert np.median(d) < 0.2 and (d > 0).mean() > 0.5


def test_edge_tracking_drops_a_marker_whose_code_is_covered(pasted):
    """The middle of marker 2 covered by a skin-grey patch on frames 10-14, its black border left whole (the
    edge fit still fits it): its cells no longer show its code, so it is not followed there (nor found by
    OpenCV); it is found again once uncovered."""
    frames, truth = pasted
    frames = [f.copy() for f in frames]
    for f in range(10, 15):
        lo, hi = truth[f, 2].min(0), truth[f, 2].max(0)
        (x0, y0), (x1, y1) = np.round(lo + 0.35 * (hi - lo)).astype(int), np.round(lo + 0.65 * (hi - lo)).astype(int)
        frames[f][y0:y1, x0:x1] = 160
    st = DetectorSettings(keyframe_interval=16)
    trk, tr = _track(frames, st, range(8), chunk=40)
    vis = np.isfinite(trk).all((-1, -2))
    assert vis[5:10, 2].all() and not vis[10:15, 2].any() and vis[15:20, 2].all()
    assert tr.counts["edge_lost"] >= 1


def test_the_backward_sweep_does_not_search_a_frame_twice_for_a_marker(pasted):
    """A marker OpenCV already searched for on a frame (whole frame, or a box on the way forwards) is not searched
    for there again by a backward sweep; the sweeps still fill in marker 5 (frames 5-15, in no box until found)."""
    frames, _ = pasted
    st = DetectorSettings(keyframe_interval=16, edge_tracking=False)
    tr = MarkerTracker(make_detector(st), range(8), st)
    calls = []
    boxes = tr._boxes

    def logged(img, corners, motion, margin, slots, fresh):
        calls.extend((id(img), int(m)) for m in slots)
        return boxes(img, corners, motion, margin, slots, fresh)

    tr._boxes = logged
    out = []
    for i, g in enumerate(frames):
        if i % 40 == 0 and i:
            tr.end_chunk()
        out.append(tr.detect(g, i))
    tr.end_chunk()
    assert len(calls) == len(set(calls)) and tr.counts["sweeps"] > 0
    assert np.isfinite(np.array(out)[5:16, 5]).all()


def test_a_chunk_starts_from_the_markers_of_the_frame_before(pasted):
    """Chunks of 16 frames: marker 7 shows on frame 15 (the end of chunk 0), not on 16 or 31 (chunk 1's
    keyframes), and on 17-30, away from every other marker: only the prior (the whole-frame search of frame
    15) gives it a box in chunk 1. A tracker that starts on chunk 1 seeded from frame 15 gives the same."""
    frames, truth = pasted
    st = DetectorSettings(keyframe_interval=16, edge_tracking=False)
    trk = track_frames(frames, range(8), st, chunk_frames=16)
    vis = np.isfinite(trk).all((-1, -2))
    assert vis[17:31, 7].all() and not vis[[16, 31], 7].any()
    tr = MarkerTracker(make_detector(st), range(8), st)
    tr.seed(frames[15], 15)
    part = [tr.detect(g, 16 + i) for i, g in enumerate(frames[16:32])]
    tr.end_chunk()
    np.testing.assert_array_equal(np.array(part), trk[16:32])
    # without the prior: nothing shows marker 7 in chunk 1
    tr = MarkerTracker(make_detector(st), range(8), st)
    alone = [tr.detect(g, 16 + i) for i, g in enumerate(frames[16:32])]
    tr.end_chunk()
    assert not np.isfinite(np.array(alone)[:, 7]).all((-1, -2)).any()


def test_the_backward_sweep_gives_up_after_sweep_misses_frames_without_the_marker():
    """Marker 8 shows in frames 2-5 and 10-30, away from every other marker, on no keyframe before 16: only
    the sweep back from keyframe 16 finds it before 16. It finds 10-15, then misses 6-9 (4 frames): with
    ``sweep_misses=4`` it stops there and frames 2-5 stay empty; with 5 (or more) it reaches frame 5 and
    fills 2-5 with the whole-frame search's corners. Checked against the pasting's visibility."""
    frames, truth = _paste_video(gap_marker=True)
    seen = np.isfinite(truth[:, 8]).all((-1, -2))
    det = make_detector(DetectorSettings())
    whole = np.array([detect_markers(g, det, range(9)) for g in frames])
    assert np.array_equal(np.isfinite(whole[:17, 8]).all((-1, -2)), seen[:17])  # found whenever shown up to 16
    vis = {}
    for n in (4, 5, 32):
        trk, _ = _track(frames, DetectorSettings(keyframe_interval=16, sweep_misses=n, edge_tracking=False), range(9), chunk=40)
        vis[n] = np.isfinite(trk[:, 8]).all((-1, -2))
        both = vis[n] & seen
        np.testing.assert_array_equal(trk[both, 8], whole[both, 8])
        assert not (vis[n] & ~seen).any()
    assert vis[4][10:17].all() and not vis[4][:10].any()
    np.testing.assert_array_equal(vis[5][:17], seen[:17])
    np.testing.assert_array_equal(vis[32][:17], seen[:17])


def _real_video_whole_frame(path, frames_with_markers, per_frame):
    """Frames of a real testdata video and its whole-frame detections, checked against the MANIFEST's counts."""
    frames = [f.to_ndarray(format="gray") for f in av.open(str(path)).decode(video=0)]
    st1 = DetectorSettings(dictionary="DICT_ARUCO_ORIGINAL", keyframe_interval=1)
    det = make_detector(st1)
    whole = np.array([detect_markers(g, det, range(1024)) for g in frames])
    vis_w = np.isfinite(whole).all((-1, -2))
    assert vis_w.any(1).sum() == frames_with_markers and abs(vis_w.sum(1).mean() - per_frame) < 0.1  # MANIFEST
    return frames, whole, vis_w, st1


def test_recall_and_corners_on_real_video():
    """Real hand-held camera video (aruco testdata, 145 frames, fast motion): the whole-frame search gives the
    MANIFEST's counts; the tracked search keeps >= 99 % of its detections with identical corners."""
    frames, whole, vis_w, _ = _real_video_whole_frame(DATA / "video.avi", 143, 5.4)
    ids = range(1024)
    trk = track_frames(frames, ids, DetectorSettings(dictionary="DICT_ARUCO_ORIGINAL", edge_tracking=False),
                       chunk_frames=32)
    vis_t = np.isfinite(trk).all((-1, -2))
    assert not (vis_t & ~vis_w).any()
    assert (vis_t & vis_w).sum() >= 0.99 * vis_w.sum()
    np.testing.assert_array_equal(trk[vis_t], whole[vis_t])
    # edge tracking (the default): the same detections but one, corners within 0.3 px of the whole-frame search's
    edge = track_frames(frames, ids, DetectorSettings(dictionary="DICT_ARUCO_ORIGINAL"), chunk_frames=32)
    vis_e = np.isfinite(edge).all((-1, -2))
    assert (vis_e & vis_w).sum() >= 0.99 * vis_w.sum() and (vis_e & ~vis_w).sum() <= 2
    d = np.linalg.norm(edge[vis_e & vis_w] - whole[vis_e & vis_w], axis=-1)
    assert np.median(d) < 0.05 and d.max() < 0.5


def test_real_chessboard_video_interval_one_and_tracked():
    """Real hand-held marker chessboard (13.5 markers a frame): keyframe_interval=1 is exactly the whole-frame
    search (no backward sweep may add what a crop finds and the whole frame does not), and the tracked search
    in 64-frame chunks keeps >= 99 % of the whole-frame detections."""
    frames, whole, vis_w, st1 = _real_video_whole_frame(CHESSBOARD, 147, 13.5)
    ids = range(1024)
    np.testing.assert_array_equal(track_frames(frames, ids, st1, chunk_frames=64), whole)
    trk = track_frames(frames, ids, DetectorSettings(dictionary="DICT_ARUCO_ORIGINAL", edge_tracking=False),
                       chunk_frames=64)
    vis_t = np.isfinite(trk).all((-1, -2))
    assert (vis_t & vis_w).sum() >= 0.99 * vis_w.sum()
    both = vis_t & vis_w
    assert (trk[both] == whole[both]).all((-1, -2)).mean() > 0.999


def test_edge_tracking_on_the_real_chessboard_video_keeps_the_marker_borders():
    """Real marker chessboard: edge tracking (the default) finds every whole-frame detection; where its corners
    differ from the whole-frame search's by more than 3 px (before the fit's wider retry, 26 detections, 1 %:
    fits from a poor OpenCV contour that fell back to cornerSubPix, ~4 px inside the marker; now a handful), the
    followed corners lie on the border: the image is darker just inside their edges and lighter just outside than
    along the whole-frame search's edges."""
    frames, whole, vis_w, _ = _real_video_whole_frame(CHESSBOARD, 147, 13.5)
    edge = track_frames(frames, range(1024), DetectorSettings(dictionary="DICT_ARUCO_ORIGINAL"), chunk_frames=64)
    vis_e = np.isfinite(edge).all((-1, -2))
    both = vis_e & vis_w
    assert both.sum() >= 0.99 * vis_w.sum()
    d = np.where(both, np.linalg.norm(edge - whole, axis=-1).max(-1), 0.0)
    worst = np.argwhere(d > 3.0)
    assert len(worst) <= 0.005 * both.sum()

    def step(img, c):  # mean (outside − inside) grey step across the 4 edges, 1.5 px either side of them
        steps = []
        for e in range(4):
            a, b = c[e], c[(e + 1) % 4]
            t = np.linspace(0.2, 0.8, 15)[:, None]
            p = a + t * (b - a)
            n = np.array([(b - a)[1], -(b - a)[0]]) / np.linalg.norm(b - a)
            n = n if np.dot(n, (a + b) / 2 - c.mean(0)) > 0 else -n
            val = [cv2.remap(img.astype(np.float32), q[:, 0:1].astype(np.float32), q[:, 1:2].astype(np.float32),
                             cv2.INTER_LINEAR).ravel() for q in (p + 1.5 * n, p - 1.5 * n)]
            steps.append(np.mean(val[0] - val[1]))
        return np.mean(steps)

    better = [step(frames[f], edge[f, m]) > step(frames[f], whole[f, m]) for f, m in worst]
    assert not better or np.mean(better) >= 0.75


def test_bad_settings_are_input_errors():
    with pytest.raises(InputError, match="keyframe_interval"):
        DetectorSettings(keyframe_interval=0)
    with pytest.raises(InputError, match="roi_margin"):
        DetectorSettings(roi_margin=-1)
    with pytest.raises(InputError, match="roi_perimeter_fraction"):
        DetectorSettings(roi_perimeter_fraction=1.0)
    with pytest.raises(InputError, match="sweep_misses"):
        DetectorSettings(sweep_misses=0)
    # edge tracking needs edge-fit corners: with OpenCV's own refinement it does not apply
    assert DetectorSettings().follows_edges and not DetectorSettings(corner_refinement="subpix").follows_edges
    assert DetectorSettings(corner_refinement="subpix").to_dict()["edge_tracking"] is False


def test_marker_slots_is_the_definition():
    """marker_slots against its definition written out per ID: a found ID goes to its first listing on the
    marker axis; IDs found twice (ambiguous) and IDs not listed are left out."""
    from tensorhand.video.detect import marker_slots

    rng = np.random.default_rng(1)
    for _ in range(2000):
        listed = rng.choice(60, rng.integers(0, 12), replace=bool(rng.random() < 0.5))
        found = rng.integers(0, 70, rng.integers(0, 15))
        k, slot = marker_slots(found, listed)
        first = {}
        for j, m in enumerate(listed.tolist()):
            first.setdefault(m, j)
        counts = {m: found.tolist().count(m) for m in found.tolist()}
        want = [(i, first[m]) for i, m in enumerate(found.tolist()) if m in first and counts[m] == 1]
        assert list(zip(k.tolist(), slot.tolist())) == want
