"""The rendered session's media files: a clap soundtrack and H.264 MP4 videos (PyAV).

:func:`clap_audio` makes the audio the synchronisation stage listens to (noise
and decaying broadband claps at known samples); :func:`write_video` encodes the
renderer's grey frames (:func:`tensorhand.synth.render.render_view`), with that
audio, atomically. Both are re-exported by :mod:`tensorhand.synth.render`.
"""

from __future__ import annotations

import os
from fractions import Fraction
from typing import Iterable

import numpy as np

from ..io._atomic import atomic_path

__all__ = ["clap_audio", "write_video"]


# ----------------------------------------------------------------------------- audio


def clap_audio(
    n_samples: int, sample_rate: int, clap_at_samples: Iterable[int], rng: np.random.Generator,
    noise_level: float = 0.02, clap_level: float = 0.8,
) -> np.ndarray:
    """Mono float32 audio: background noise plus decaying broadband claps at given sample indices."""
    x = rng.normal(0.0, noise_level, n_samples).astype(np.float32)
    L = int(0.08 * sample_rate)
    env = np.exp(-np.arange(L) / (0.012 * sample_rate)).astype(np.float32)
    for s in clap_at_samples:
        s = int(s)
        burst = clap_level * env * rng.standard_normal(L).astype(np.float32)
        a, b = max(s, 0), min(s + L, n_samples)
        if b > a:
            x[a:b] += burst[a - s:b - s]
    return np.clip(x, -1, 1)


# ----------------------------------------------------------------------------- video files


def write_video(
    path: str | os.PathLike,
    frames: Iterable[np.ndarray],
    fps: float,
    width: int,
    height: int,
    audio: np.ndarray | None = None,
    sample_rate: int = 48000,
    audio_codec: str = "aac",
    crf: int = 12,
    preset: str = "ultrafast",
) -> None:
    """Write grey frames as an H.264 (yuv420p) MP4 with an optional mono audio track (PyAV).

    The file is written under a temporary name and renamed when complete.

    Args:
        path: output ``.mp4``.
        frames: uint8 (H, W) images.
        fps: frame rate.
        width, height: frame size (px, even).
        audio: float32 (S,) mono samples in [−1, 1], or None for no audio track.
        sample_rate: audio rate (Hz).
        audio_codec: ``"aac"`` (GoPro-like) or ``"pcm_s16le"``.
        crf, preset: libx264 quality settings.
    """
    import av

    with atomic_path(path, suffix=".mp4") as tmp:
        with av.open(str(tmp), "w", format="mp4") as out:
            vs = out.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
            vs.width, vs.height, vs.pix_fmt = int(width), int(height), "yuv420p"
            vs.options = {"crf": str(crf), "preset": preset}
            as_ = None
            if audio is not None:
                as_ = out.add_stream(audio_codec, rate=int(sample_rate))
                as_.layout = "mono"
            for img in frames:
                fr = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="gray").reformat(format="yuv420p")
                for pkt in vs.encode(fr):
                    out.mux(pkt)
            for pkt in vs.encode():
                out.mux(pkt)
            if as_ is not None:
                a = np.asarray(audio, np.float32).reshape(-1)
                fmt = "fltp" if audio_codec == "aac" else "s16"
                data = a if fmt == "fltp" else (np.clip(a, -1, 1) * 32767).astype(np.int16)
                step = 1024
                for k in range(0, len(data), step):
                    chunk = np.ascontiguousarray(data[k:k + step].reshape(1, -1))
                    fr = av.AudioFrame.from_ndarray(chunk, format=fmt, layout="mono")
                    fr.sample_rate = int(sample_rate)
                    fr.pts = k
                    for pkt in as_.encode(fr):
                        out.mux(pkt)
                for pkt in as_.encode():
                    out.mux(pkt)
