"""Decoding video and audio with PyAV (FFmpeg in its wheel: GoPro H.264/H.265 MP4, AVI, …).

Every failure to open or decode becomes an :class:`~tensorhand.errors.InputError`
naming the file (and the camera, where the caller passes one).

Convention: a frame's index is its presentation time times the frame rate,
counted from the stream's first frame (``round((pts − pts0) · time_base · fps)``),
so a frame lost to corruption leaves a gap instead of shifting all later frames.

Grey frames are the decoder's luma plane (:func:`luma_frame`): for 8-bit planar or
semi-planar YUV (yuv420p, yuvj420p, nv12, …) a view of ``frame.planes[0]`` with its
line stride, mapped through the same limited→full range table that FFmpeg's swscale
applies (``to_ndarray(format="gray")``, the grey frames tensorhand used before), so the
frames are bit-identical to those at the cost of one table look-up instead of a
swscale pass. 10-bit YUV (HEVC Main 10) is scaled to 8 bits without swscale's
dithering (differs from it by at most 1 grey level); other formats go through swscale.

Decoder threading (PyAV's ``thread_type`` / ``thread_count``) is a
:class:`DecoderThreading`; :func:`probe_decoder_threading` picks one by timing a few
frames of each candidate. Threading changes only the speed: decoding is bit-exact in
every mode.
"""

from __future__ import annotations

import os
import queue
import threading as _threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from functools import lru_cache
from typing import Iterator, Literal

import cv2
import numpy as np

from ..errors import InputError

__all__ = ["VideoInfo", "probe_video", "iter_gray_frames", "read_audio_mono", "DecoderThreading", "DecodeStats",
           "luma_frame", "probe_decoder_threading", "prefetch"]


def _who(path: str | os.PathLike, camera: str | None) -> str:
    return f"camera {camera!r} ({path})" if camera else str(path)


@dataclass
class VideoInfo:
    """What a video file holds.

    Attributes:
        path: the file.
        width, height: frame size (px).
        fps: average frame rate.
        n_frames: frame count from the container (an estimate when the container has none).
        has_audio: an audio stream exists.
        sample_rate: of the first audio stream (0 without audio).
        duration_s: container duration.
    """

    path: str
    width: int
    height: int
    fps: float
    n_frames: int
    has_audio: bool
    sample_rate: int
    duration_s: float


def _open(path: str | os.PathLike, camera: str | None):
    import av

    p = Path(path)
    if not p.exists():
        raise InputError(f"{_who(path, camera)}: video file not found")
    try:
        return av.open(str(p))
    except Exception as e:  # av.error.InvalidDataError and friends
        raise InputError(f"{_who(path, camera)}: cannot open video ({e})") from e


def probe_video(path: str | os.PathLike, camera: str | None = None) -> VideoInfo:
    """Read the stream headers of a video file (clear error when unreadable or without video)."""
    with _open(path, camera) as c:
        if not c.streams.video:
            raise InputError(f"{_who(path, camera)}: file has no video stream")
        vs = c.streams.video[0]
        rate = vs.average_rate or vs.guessed_rate or vs.base_rate
        fps = float(rate) if rate else 0.0
        dur = float(c.duration / 1e6) if c.duration else (float(vs.duration * vs.time_base) if vs.duration else 0.0)
        n = int(vs.frames) if vs.frames else int(round(dur * fps))
        a = c.streams.audio[0] if c.streams.audio else None
        return VideoInfo(str(path), int(vs.codec_context.width), int(vs.codec_context.height), fps, n,
                         a is not None, int(a.codec_context.sample_rate) if a is not None else 0, dur)


@dataclass(frozen=True)
class DecoderThreading:
    """PyAV/FFmpeg decoder threading (speed only: decoded frames are identical in every mode).

    Attributes:
        thread_type: ``"AUTO"`` (frame and slice threads where the codec has them),
            ``"FRAME"``, ``"SLICE"`` (helps only streams encoded with several slices) or ``"NONE"``.
        thread_count: decoder threads; 0 lets FFmpeg pick (the CPU count).
    """

    thread_type: str = "AUTO"
    thread_count: int = 0

    def __post_init__(self) -> None:
        if self.thread_type not in ("AUTO", "FRAME", "SLICE", "NONE"):
            raise InputError(f"decoder thread_type {self.thread_type!r}: expected AUTO, FRAME, SLICE or NONE")
        if int(self.thread_count) < 0:
            raise InputError(f"decoder thread_count {self.thread_count}: expected >= 0 (0 = FFmpeg's choice)")

    def apply(self, stream) -> None:
        """Set the threading of a PyAV video ``stream`` (before its first packet is decoded)."""
        stream.codec_context.thread_type = "NONE" if self.thread_type == "NONE" else self.thread_type
        stream.codec_context.thread_count = 1 if self.thread_type == "NONE" else int(self.thread_count)

    def label(self) -> str:
        return f"{self.thread_type}/{self.thread_count or 'auto'}"

    @staticmethod
    def for_workers(workers: int, cores: int | None = None) -> "DecoderThreading":
        """The default rule: ``AUTO`` with the worker's share of the cores (at least 1 thread).

        One worker (``jobs=1``) lets FFmpeg use every core; ``W`` workers on ``N`` cores give
        each decoder ``N // W`` threads, so decoders and detectors together do not ask for
        many more threads than there are cores (experiments/bench_throughput.md).
        """
        n = cores or os.cpu_count() or 1
        return DecoderThreading("AUTO", max(1, n // max(1, int(workers))))


@dataclass
class DecodeStats:
    """What one :func:`iter_gray_frames` call did (filled while it runs).

    Attributes:
        frames: frames yielded (frames decoded only to reach ``start_frame`` are not counted).
        decoded: frames decoded, those skipped included.
        busy_s: wall seconds spent demuxing, decoding and reading the luma plane (the time
            between a frame's request and its delivery, so not the consumer's time).
        threading: the decoder threading used.
        pix_fmt: the decoder's pixel format; ``luma``: how grey frames were read
            (``"view"``, ``"table"``, ``"scale10"``, ``"swscale"``).
    """

    frames: int = 0
    decoded: int = 0
    busy_s: float = 0.0
    threading: DecoderThreading | None = None
    pix_fmt: str = ""
    luma: str = ""


#: 8-bit YUV formats whose first plane is the luma at one byte per sample
_YUV8 = frozenset({"yuv420p", "yuvj420p", "yuv422p", "yuvj422p", "yuv444p", "yuvj444p", "yuv440p", "yuvj440p",
                   "yuv411p", "yuvj411p", "yuv410p", "nv12", "nv21", "nv16", "nv24", "nv42", "gray"})
#: 10-bit YUV formats: little-endian 16-bit luma samples, value in the low bits (shift 0) or high bits (P010)
_YUV10 = {"yuv420p10le": 0, "yuv422p10le": 0, "yuv444p10le": 0, "gray10le": 0, "p010le": 6}


@lru_cache(maxsize=4)
def _limited_to_full_table() -> np.ndarray:
    """swscale's own limited→full range luma mapping (256 entries), read off a frame holding every value."""
    import av

    y = np.arange(256, dtype=np.uint8).reshape(16, 16)
    fr = av.VideoFrame.from_ndarray(np.concatenate([y, np.full((8, 16), 128, np.uint8)]), format="yuv420p")
    fr.color_range = 1  # MPEG (limited)
    return np.ascontiguousarray(fr.to_ndarray(format="gray").reshape(256))


def _plane_view(frame, dtype) -> np.ndarray:
    p = frame.planes[0]
    item = np.dtype(dtype).itemsize
    return np.frombuffer(p, dtype).reshape(p.height, p.line_size // item)[:, :p.width]


def luma_frame(frame, mode: Literal["exact", "raw", "swscale"] = "exact") -> tuple[np.ndarray, str]:
    """The uint8 (H, W) grey image of a decoded PyAV video frame, read from its luma plane.

    Args:
        frame: ``av.VideoFrame``.
        mode: ``"exact"`` (default): the frames ``to_ndarray(format="gray")`` gives, bit for
            bit for 8-bit YUV: a view of the luma plane (full-range video: no copy) or its
            limited→full range look-up through swscale's own table; 10-bit: scaled to 8 bits
            and to full range with rounding (swscale dithers instead: ±1 grey level).
            ``"raw"``: the luma samples as they are (limited range stays 16–235; 10-bit: the
            top 8 bits), no copy for 8-bit. ``"swscale"``: ``to_ndarray(format="gray")``.

    Returns:
        ``(image, how)``: the image (may be a strided view into the frame's buffer, which it
        keeps alive) and ``"view"``, ``"table"``, ``"scale10"`` or ``"swscale"``.
    """
    name = frame.format.name
    if mode == "swscale" or (name not in _YUV8 and name not in _YUV10):
        return frame.to_ndarray(format="gray"), "swscale"
    full = name.startswith("yuvj") or name == "gray" or int(frame.color_range) == 2
    if name in _YUV8:
        y = _plane_view(frame, np.uint8)
        if mode == "raw" or full:
            return y, "view"
        return cv2.LUT(y, _limited_to_full_table()), "table"
    y16 = _plane_view(frame, "<u2")
    k = 1 << _YUV10[name]  # P010 keeps its 10 bits in the high bits
    if mode == "raw" or full:  # the top 8 bits (rounded)
        alpha, beta = 255.0 / (1023 * k), 0.0
    else:  # limited range: black 64, white 940 (of 1023)
        alpha, beta = 255.0 / (876 * k), -64 * 255.0 / 876
    # saturate_cast(round(alpha·y + beta)) in one pass (convertScaleAbs would fold negatives)
    return cv2.addWeighted(y16, alpha, y16, 0.0, beta, dtype=cv2.CV_8U), "scale10"


def iter_gray_frames(
    path: str | os.PathLike, camera: str | None = None, start_frame: int = 0, fps: float | None = None,
    on_error: list | None = None, threading: DecoderThreading | None = None,
    luma: Literal["exact", "raw", "swscale"] = "exact", stats: DecodeStats | None = None,
) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(frame_index, uint8 (H, W) grey image)`` for every decodable frame.

    Args:
        path: video file.
        camera: name used in messages.
        start_frame: skip frames before this index (seeks to the keyframe before it).
        fps: frame rate used to turn timestamps into indices (default: the stream's).
        on_error: list that collects messages about packets that failed to decode
            (corrupt data); decoding continues after them.
        threading: decoder threading (default ``DecoderThreading()``: AUTO, FFmpeg's thread count).
        luma: how grey images are read (:func:`luma_frame`; default ``"exact"``: the same
            images as ``to_ndarray(format="gray")`` for 8-bit video).
        stats: filled while decoding (:class:`DecodeStats`).

    The images may be read-only views into the decoder's frame buffers (each keeps its
    frame alive); copy one before writing into it.
    """
    import av

    threading_ = threading or DecoderThreading()
    st = stats if stats is not None else DecodeStats()
    st.threading = threading_
    t = time.perf_counter()
    with _open(path, camera) as c:
        if not c.streams.video:
            raise InputError(f"{_who(path, camera)}: file has no video stream")
        vs = c.streams.video[0]
        threading_.apply(vs)
        st.pix_fmt = str(vs.codec_context.pix_fmt or "")
        rate = fps or float(vs.average_rate or vs.guessed_rate or 30)
        tb = float(vs.time_base) if vs.time_base else None
        pts0 = vs.start_time if vs.start_time is not None else None
        if start_frame > 0 and tb and pts0 is not None:
            target = int(pts0 + (start_frame - 1) / rate / tb)
            try:
                c.seek(max(target, pts0), stream=vs, backward=True, any_frame=False)
            except av.error.FFmpegError:
                c.seek(0)
        count = 0
        for packet in c.demux(vs):
            try:
                frames = packet.decode()
            except av.error.FFmpegError as e:
                msg = f"{_who(path, camera)}: corrupt data near packet pts={packet.pts} skipped ({e})"
                if on_error is not None:
                    on_error.append(msg)
                else:
                    warnings.warn(msg)
                continue
            for fr in frames:
                if fr.pts is not None and tb and pts0 is not None:
                    idx = int(round((fr.pts - pts0) * tb * rate))
                else:
                    idx = count
                count = idx + 1
                st.decoded += 1
                if idx < start_frame:
                    continue
                img, st.luma = luma_frame(fr, luma)
                st.frames += 1
                st.busy_s += time.perf_counter() - t
                yield idx, img
                t = time.perf_counter()
        st.busy_s += time.perf_counter() - t


def probe_decoder_threading(
    path: str | os.PathLike, camera: str | None = None, frames: int = 24,
    candidates: tuple[DecoderThreading, ...] = (DecoderThreading("AUTO", 0), DecoderThreading("FRAME", 0),
                                                DecoderThreading("SLICE", 0), DecoderThreading("NONE", 1)),
) -> tuple[DecoderThreading, dict[str, float]]:
    """Pick the fastest decoder threading for a video by decoding its first ``frames`` frames with each.

    Returns:
        ``(best, fps)``: the candidate with the highest frames/s and the frames/s measured for
        each candidate (by :meth:`DecoderThreading.label`). Timings on a loaded machine vary
        from run to run; the choice changes only the speed.
    """
    fps: dict[str, float] = {}
    for cand in candidates:
        st = DecodeStats()
        for k, _ in iter_gray_frames(path, camera, threading=cand, stats=st):
            if st.frames >= frames:
                break
        fps[cand.label()] = st.frames / st.busy_s if st.busy_s > 0 else 0.0
    best = max(candidates, key=lambda c: fps[c.label()])
    return best, fps


def prefetch(items: Iterator, maxsize: int = 4) -> Iterator:
    """Run the iterator ``items`` in a background thread, ``maxsize`` items ahead of the consumer.

    Decoding (PyAV) and detection (OpenCV) release the GIL, so a decoder thread feeding
    a bounded queue overlaps the two. Exceptions of ``items`` are re-raised in the
    consumer; when the consumer stops early (``break``, ``close()``) the producer stops
    and ``items`` is closed in its own thread.
    """
    q: queue.Queue = queue.Queue(maxsize=max(1, int(maxsize)))
    stop = _threading.Event()
    end = object()

    def put(x) -> bool:
        while not stop.is_set():
            try:
                q.put(x, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def run() -> None:
        try:
            for x in items:
                if not put((None, x)):
                    break
        except BaseException as e:  # handed to the consumer
            put((e, None))
        finally:
            close = getattr(items, "close", None)
            if close is not None:
                close()
            put((None, end))

    th = _threading.Thread(target=run, name="tensorhand-decoder", daemon=True)
    th.start()
    try:
        while True:
            err, x = q.get()
            if err is not None:
                raise err
            if x is end:
                return
            yield x
    finally:
        stop.set()
        while True:  # unblock a producer waiting on a full queue
            try:
                q.get_nowait()
            except queue.Empty:
                break
        th.join(timeout=10)


def read_audio_mono(
    path: str | os.PathLike, sample_rate: int = 8000, camera: str | None = None, max_seconds: float | None = None,
) -> np.ndarray:
    """Decode the first audio stream, mixed down to mono float32 at ``sample_rate`` Hz.

    Sample 0 is the audio at the stream's start time relative to the first
    video frame (leading silence is padded, leading audio before the video cut),
    so lags between cameras are lags between their videos.

    Raises:
        InputError: naming the camera and file when there is no audio stream or it cannot be decoded.
    """
    import av

    with _open(path, camera) as c:
        if not c.streams.audio:
            raise InputError(f"{_who(path, camera)}: the video has no audio track; "
                             "audio sync needs one (set sync: none or give frame offsets in session.yaml)")
        a = c.streams.audio[0]
        v = c.streams.video[0] if c.streams.video else None
        shift_s = 0.0
        if v is not None and a.start_time is not None and v.start_time is not None:
            shift_s = float(a.start_time * a.time_base) - float(v.start_time * v.time_base)
        res = av.AudioResampler(format="flt", layout="mono", rate=int(sample_rate))
        chunks: list[np.ndarray] = []
        n = 0
        limit = None if max_seconds is None else int(max_seconds * sample_rate)
        try:
            for fr in c.decode(a):
                for out in res.resample(fr):
                    x = out.to_ndarray().reshape(-1)
                    chunks.append(x)
                    n += x.size
                if limit is not None and n >= limit:
                    break
            for out in res.resample(None):
                chunks.append(out.to_ndarray().reshape(-1))
        except av.error.FFmpegError as e:
            if not chunks:
                raise InputError(f"{_who(path, camera)}: cannot decode the audio track ({e})") from e
            warnings.warn(f"{_who(path, camera)}: audio decoding stopped early ({e})")
    x = np.concatenate(chunks).astype(np.float32) if chunks else np.zeros(0, np.float32)
    k = int(round(shift_s * sample_rate))
    if k > 0:
        x = np.concatenate([np.zeros(k, np.float32), x])
    elif k < 0:
        x = x[-k:]
    if limit is not None:
        x = x[:limit]
    if x.size == 0:
        raise InputError(f"{_who(path, camera)}: the audio track is empty")
    return x
