"""Decoding video and audio with PyAV (FFmpeg in its wheel: GoPro H.264/H.265 MP4, AVI, …).

Every failure to open or decode becomes an :class:`~tensorhand.errors.InputError`
naming the file (and the camera, where the caller passes one).

Convention: a frame's index is its presentation time times the frame rate,
counted from the stream's first frame (``round((pts − pts0) · time_base · fps)``),
so a frame lost to corruption leaves a gap instead of shifting all later frames.

Grey frames are the decoder's luma plane (:func:`~tensorhand.video.frames.luma_frame`:
bit-identical to swscale's grey for 8-bit YUV); decoder threading is a
:class:`~tensorhand.video.frames.DecoderThreading`, which :func:`probe_decoder_threading`
can pick by timing a few frames of each candidate.
"""

from __future__ import annotations

import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Literal

import numpy as np

from ..errors import InputError
from .frames import DecoderThreading, DecodeStats, hwaccel_devices, luma_frame, prefetch  # re-exported

__all__ = ["VideoInfo", "probe_video", "iter_gray_frames", "read_audio_mono", "DecoderThreading", "DecodeStats",
           "luma_frame", "probe_decoder_threading", "prefetch", "hwaccel_devices", "check_hwaccel"]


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


def _open(path: str | os.PathLike, camera: str | None, decoder: DecoderThreading | None = None):
    import av

    p = Path(path)
    if not p.exists():
        raise InputError(f"{_who(path, camera)}: video file not found")
    kw = decoder.open_options() if decoder is not None else {}
    try:
        return av.open(str(p), **kw)
    except Exception as e:  # av.error.InvalidDataError and friends; a hardware device that cannot be opened
        if kw:
            raise InputError(f"{_who(path, camera)}: cannot open the hardware decoder {decoder.hwaccel!r} "
                             f"({type(e).__name__}: {e}); is there such a device here? Decode on the CPU "
                             "without --hwaccel") from e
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
        threading: decoder threading and hardware decoder (default ``DecoderThreading()``: AUTO,
            FFmpeg's thread count, the CPU).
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
    with _open(path, camera, threading_) as c:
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
                if threading_.hwaccel and st.decoded == 0:  # no frame yet: the device cannot decode this stream
                    raise InputError(f"{_who(path, camera)}: the hardware decoder {threading_.hwaccel!r} cannot "
                                     f"decode this stream ({e}); decode on the CPU without --hwaccel") from e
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


def check_hwaccel(path: str | os.PathLike, camera: str | None, hwaccel: str) -> None:
    """Decode the first frame of ``path`` on the hardware decoder ``hwaccel``: an
    :class:`~tensorhand.errors.InputError` naming the file and the device when it cannot (no such
    device, a stream it cannot decode), before a run starts its work."""
    for _ in iter_gray_frames(path, camera, threading=DecoderThreading(hwaccel=hwaccel)):
        break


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
