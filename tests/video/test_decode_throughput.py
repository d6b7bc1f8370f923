"""Decode-bound detection: luma-plane grey frames, decoder threading, the decoder thread, stage timings.

Ground truth: the test's own encoded frames (markers pasted at integer positions: the
outer corners are known exactly) and FFmpeg's swscale grey conversion (``to_ndarray(format="gray")``,
the frames tensorhand used before), which the code under test does not use on its new path.
"""

from __future__ import annotations

import json

import av
import cv2
import numpy as np
import pytest

from tensorhand.errors import InputError
from tensorhand.video.detect import DetectorSettings
from tensorhand.video.jobs import _detect_range, _prepare_dir, detect_cameras, throughput_summary
from tensorhand.video.media import (DecoderThreading, DecodeStats, iter_gray_frames, luma_frame, prefetch,
                                    probe_decoder_threading)

W, H, N, SIDE = 480, 320, 10, 64
IDS = [0, 1, 2]


def _frames_and_truth(seed: int = 0) -> tuple[list[np.ndarray], np.ndarray]:
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    frames, truth = [], np.full((N, len(IDS), 4, 2), np.nan)
    for f in range(N):
        img = (90 + 40 * np.sin(xx / 37.0 + f / 5) * np.cos(yy / 23.0)).astype(np.float32)
        for k, m in enumerate(IDS):
            x, y = 40 + 140 * k + 3 * f, 60 + 40 * k + 2 * f
            q = SIDE // 6
            mk = cv2.copyMakeBorder(cv2.aruco.generateImageMarker(d, m, SIDE), q, q, q, q, cv2.BORDER_CONSTANT,
                                    value=255)
            img[y - q:y + SIDE + q, x - q:x + SIDE + q] = mk
            truth[f, k] = np.array([[x, y], [x + SIDE, y], [x + SIDE, y + SIDE], [x, y + SIDE]]) - 0.5
        img = cv2.GaussianBlur(img, (0, 0), 1.0) + rng.normal(0, 2, img.shape)
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
    return frames, truth


def _encode(path, frames, codec="libx264", pix_fmt="yuv420p", options=None) -> None:
    with av.open(str(path), "w") as c:
        s = c.add_stream(codec, rate=30, options=options or {})
        s.width, s.height, s.pix_fmt = W, H, pix_fmt
        for g in frames:
            for p in s.encode(av.VideoFrame.from_ndarray(g, format="gray")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    frames, truth = _frames_and_truth()
    p = tmp_path_factory.mktemp("decode") / "markers.mp4"
    _encode(p, frames, options={"preset": "ultrafast", "crf": "10"})
    return p, truth


@pytest.mark.parametrize("fmt", ["yuv420p", "yuvj420p", "nv12", "yuv444p"])
@pytest.mark.parametrize("color_range", [0, 1, 2])
def test_luma_exact_is_bit_identical_to_swscale_for_8bit_yuv(fmt, color_range):
    rng = np.random.default_rng(1)
    shape = (3, 48, 64) if fmt == "yuv444p" else (72, 64)
    fr = av.VideoFrame.from_ndarray(rng.integers(0, 256, shape, dtype=np.uint8), format=fmt)
    fr.color_range = color_range
    img, how = luma_frame(fr)
    ref = fr.to_ndarray(format="gray")
    assert img.dtype == np.uint8 and img.shape == ref.shape
    np.testing.assert_array_equal(img, ref)
    full = fmt.startswith("yuvj") or color_range == 2
    assert how == ("view" if full else "table")
    raw, how_raw = luma_frame(fr, "raw")
    assert how_raw == "view" and not raw.flags.owndata  # a view into the frame's buffer, no copy
    y = np.frombuffer(fr.planes[0], np.uint8).reshape(fr.planes[0].height, -1)[:, :fr.planes[0].width]
    np.testing.assert_array_equal(raw, y)


@pytest.mark.parametrize("color_range", [1, 2])
def test_luma_10bit_within_one_grey_level_of_swscale(color_range):
    rng = np.random.default_rng(2)
    fr = av.VideoFrame.from_ndarray(rng.integers(0, 1024, (72, 64), dtype=np.uint16), format="yuv420p10le")
    fr.color_range = color_range
    img, how = luma_frame(fr)
    ref = fr.to_ndarray(format="gray")  # dithered by swscale
    assert how == "scale10" and img.dtype == np.uint8
    assert np.abs(img.astype(int) - ref).max() <= 1
    raw, _ = luma_frame(fr, "raw")
    y = np.frombuffer(fr.planes[0], "<u2").reshape(48, -1)[:, :64].astype(int)
    assert np.abs(raw.astype(int) - np.round(y * 255 / 1023)).max() <= 1


def test_other_pixel_formats_go_through_swscale():
    fr = av.VideoFrame.from_ndarray(np.random.default_rng(3).integers(0, 256, (20, 30, 3), dtype=np.uint8),
                                    format="rgb24")
    img, how = luma_frame(fr)
    assert how == "swscale"
    np.testing.assert_array_equal(img, fr.to_ndarray(format="gray"))


@pytest.mark.parametrize("threading", [DecoderThreading("AUTO", 0), DecoderThreading("FRAME", 2),
                                       DecoderThreading("SLICE", 0), DecoderThreading("NONE", 1)])
def test_decoded_frames_identical_in_every_threading_mode(video, threading):
    path, _ = video
    old = list(iter_gray_frames(path, luma="swscale"))
    st = DecodeStats()
    new = list(iter_gray_frames(path, threading=threading, stats=st))
    assert [i for i, _ in new] == [i for i, _ in old] == list(range(N))
    for (_, a), (_, b) in zip(new, old):
        np.testing.assert_array_equal(a, b)
    assert st.frames == st.decoded == N and st.busy_s > 0 and st.threading == threading
    assert st.pix_fmt == "yuv420p" and st.luma == "table"  # limited-range H.264


def test_start_frame_counts_only_the_frames_delivered(video):
    path, _ = video
    st = DecodeStats()
    got = [i for i, _ in iter_gray_frames(path, start_frame=4, stats=st)]
    assert got == list(range(4, N)) and st.frames == N - 4 and st.decoded >= st.frames


def test_decoder_threading_checked_and_the_worker_rule():
    with pytest.raises(InputError, match="thread_type"):
        DecoderThreading("FAST")
    with pytest.raises(InputError, match="thread_count"):
        DecoderThreading("AUTO", -1)
    assert DecoderThreading.for_workers(1, cores=8) == DecoderThreading("AUTO", 0)  # FFmpeg's own count
    assert DecoderThreading.for_workers(4, cores=8) == DecoderThreading("AUTO", 2)
    assert DecoderThreading.for_workers(16, cores=8) == DecoderThreading("AUTO", 1)


def test_probe_times_every_candidate_and_returns_one(video):
    path, _ = video
    cands = (DecoderThreading("AUTO", 0), DecoderThreading("NONE", 1))
    best, fps = probe_decoder_threading(path, frames=4, candidates=cands)
    assert best in cands and set(fps) == {"AUTO/auto", "NONE/1"} and all(v > 0 for v in fps.values())
    assert fps[best.label()] == max(fps.values())


def test_prefetch_keeps_order_reraises_and_stops_early():
    assert list(prefetch(iter(range(50)), maxsize=2)) == list(range(50))

    def boom():
        yield 1
        raise ValueError("decoder failed")

    with pytest.raises(ValueError, match="decoder failed"):
        list(prefetch(boom()))
    closed = []

    def endless():
        try:
            k = 0
            while True:
                yield k
                k += 1
        finally:
            closed.append(True)

    it = prefetch(endless(), maxsize=3)
    assert [next(it) for _ in range(5)] == [0, 1, 2, 3, 4]
    it.close()  # the consumer stops: the producer ends and closes its source
    assert closed == [True]


def _run(path, work, **kw):
    s = DetectorSettings()
    _prepare_dir(path, IDS, s, 4, work)
    t = _detect_range(path, IDS, work, "cam", s, 4, **kw)
    arr = np.concatenate([np.load(p)["corners"] for p in sorted(work.glob("chunk_*.npz"))])
    return arr, t


def test_overlapped_luma_detection_equals_the_old_sequential_swscale_path(video, tmp_path):
    path, truth = video
    new, t_new = _run(path, tmp_path / "new")                                          # decoder thread, luma
    old, t_old = _run(path, tmp_path / "old", overlap=False, luma="swscale", decoder=DecoderThreading("NONE", 1))
    np.testing.assert_array_equal(new, old)
    assert new.shape == (N, len(IDS), 4, 2) and np.isfinite(new).all()  # every marker in every frame
    assert np.abs(new - truth).max() < 0.5                                    # against the pasted corners
    for t in (t_new, t_old):
        assert t["frames"] == N and t["decode_busy_s"] > 0 and t["detect_busy_s"] > 0 and t["wall_s"] > 0
    assert t_new["luma"] == "table" and t_old["luma"] == "swscale" and t_old["decoder"] == "NONE/1"
    assert json.loads((tmp_path / "new" / "done.json").read_text())["n_frames"] == N


def test_detect_cameras_reports_timings_and_throughput(video, tmp_path):
    path, _ = video
    tim: dict = {}
    res = detect_cameras({"a": path, "b": path}, IDS, tmp_path, DetectorSettings(), 4, jobs=1,
                         show_progress=False, timings=tim)
    assert set(tim) == {"a", "b"} and all(np.isfinite(res[n][0]).all() for n in "ab")
    for n in "ab":
        assert tim[n]["frames"] == N and tim[n]["tasks"] == 1 and tim[n]["decoder"] == DecoderThreading.for_workers(
            1).label()
    summ = throughput_summary(tim, 2.0, 1)
    a = summ["cameras"]["a"]
    assert a["decode_fps"] == pytest.approx(N / tim["a"]["decode_busy_s"], rel=1e-2)
    assert a["decode_detect_fps"] == pytest.approx(N / tim["a"]["worker_s"], rel=1e-2)
    assert summ["total"]["frames"] == 2 * N and summ["total"]["decode_detect_fps"] == pytest.approx(N, rel=1e-2)
    tim2: dict = {}  # a rerun finds every chunk done: no frame detected, nothing decoded
    detect_cameras({"a": path, "b": path}, IDS, tmp_path, DetectorSettings(), 4, jobs=1, show_progress=False,
                   timings=tim2)
    assert tim2["a"]["frames"] == 0 and tim2["a"]["decode_busy_s"] == 0
    assert throughput_summary(tim2, 0.1, 1)["cameras"]["a"]["decode_fps"] is None


def test_detection_on_a_strided_luma_view_equals_a_contiguous_copy():
    """Full-range video: the grey image is a view whose rows are longer than the image (line stride)."""
    from tensorhand.video.detect import detect_markers, make_detector

    frames, truth = _frames_and_truth(seed=5)
    img = np.pad(frames[0], ((0, 0), (0, 6)), mode="edge")  # 486 px wide: the plane's rows get padded
    fr = av.VideoFrame.from_ndarray(img, format="gray").reformat(format="yuvj420p")
    v, how = luma_frame(fr)
    assert how == "view" and not v.flags.c_contiguous and v.shape == img.shape
    a = detect_markers(v, make_detector(), IDS)
    np.testing.assert_array_equal(a, detect_markers(np.ascontiguousarray(v), make_detector(), IDS))
    assert np.abs(a - truth[0]).max() < 0.5
