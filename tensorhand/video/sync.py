"""Audio synchronisation of the cameras (SPEC §4.1).

Each camera's audio is cross-correlated with the reference camera's by a
whitened FFT correlation (GCC-PHAT: the cross-spectrum divided by its
magnitude, so the gains and colourations of different microphones do not
matter and a clap gives one sharp peak). The lag of the peak, in samples,
becomes a frame offset ``round(lag · fps / sample_rate)``.

Convention: a positive lag means the event appears *later* in camera j's audio
than in the reference's, i.e. camera j started recording earlier, and session
frame k (= reference frame k) is camera j's frame ``k + offset_j`` with
``offset_j = round(lag_j · fps / sample_rate) > 0``.

Confidence: peak-to-sidelobe ratio, ``(peak − mean) / std`` of the correlation
outside ±``exclude_s`` around the peak. A clap in noise gives values of 20 and
more; unrelated signals stay around 5. Results below ``min_confidence`` are
refused (:class:`~tensorhand.errors.InputError` naming camera and file) unless
``allow_low_confidence``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass


import numpy as np

from ..errors import InputError
from .media import read_audio_mono

__all__ = ["gcc_phat", "SyncResult", "audio_offsets", "DEFAULT_MIN_CONFIDENCE"]

#: Default peak-to-sidelobe ratio below which an offset is refused.
DEFAULT_MIN_CONFIDENCE = 8.0


def gcc_phat(
    x: np.ndarray, ref: np.ndarray, max_lag: int | None = None, exclude: int = 8, eps: float = 1e-12,
) -> tuple[float, float, np.ndarray]:
    """Whitened (PHAT) cross-correlation of ``x`` against ``ref``.

    Args:
        x, ref: float (S,) mono signals at the same sample rate.
        max_lag: search lags in [−max_lag, max_lag] samples (default: all).
        exclude: samples either side of the peak left out of the sidelobe statistics.

    Returns:
        ``(lag, psr, cc)``: lag in samples (sub-sample by parabolic interpolation;
        ``x(t) ≈ ref(t − lag)``), peak-to-sidelobe ratio, and the correlation over
        lags −max_lag…max_lag.
    """
    x = np.asarray(x, np.float64) - np.mean(x)
    ref = np.asarray(ref, np.float64) - np.mean(ref)
    n = int(2 ** np.ceil(np.log2(len(x) + len(ref))))
    X = np.fft.rfft(x, n)
    Y = np.fft.rfft(ref, n)
    G = X * np.conj(Y)
    G /= np.abs(G) + eps
    cc = np.fft.irfft(G, n)
    L = (n // 2 - 1) if max_lag is None else int(min(max_lag, n // 2 - 1))
    cc = np.concatenate([cc[-L:], cc[: L + 1]]) if L > 0 else cc[:1]
    i = int(np.argmax(cc))
    lag = float(i - L)
    if 0 < i < len(cc) - 1:
        a, b, c = cc[i - 1], cc[i], cc[i + 1]
        den = a - 2 * b + c
        if den != 0:
            lag += 0.5 * (a - c) / den
    mask = np.ones(len(cc), bool)
    mask[max(0, i - exclude): i + exclude + 1] = False
    side = cc[mask]
    psr = float((cc[i] - side.mean()) / (side.std() + eps)) if side.size > 1 else float("inf")
    return lag, psr, cc


@dataclass
class SyncResult:
    """Per-camera audio offsets.

    Attributes:
        offsets: camera → integer frame offset (session frame k = camera frame k + offset).
        lags_s: camera → lag (s), sub-sample precision.
        offsets_exact: camera → ``lag · fps`` before rounding (frames).
        confidence: camera → peak-to-sidelobe ratio (reference: inf).
        sample_rate: the rate used for the correlation (Hz).
    """

    offsets: dict[str, int]
    lags_s: dict[str, float]
    offsets_exact: dict[str, float]
    confidence: dict[str, float]
    sample_rate: int

    def to_dict(self) -> dict:
        return {"offsets": self.offsets, "lags_s": self.lags_s, "offsets_exact": self.offsets_exact,
                "confidence": {k: (None if not np.isfinite(v) else v) for k, v in self.confidence.items()},
                "sample_rate": self.sample_rate}


def audio_offsets(
    videos: dict[str, str | os.PathLike],
    reference: str,
    fps: float,
    sample_rate: int = 8000,
    max_offset_s: float = 60.0,
    max_seconds: float | None = 600.0,
    min_confidence: float = DEFAULT_MIN_CONFIDENCE,
    allow_low_confidence: bool = False,
) -> SyncResult:
    """Frame offsets of every camera relative to the reference from their audio tracks.

    Args:
        videos: camera → video file.
        reference: the reference camera (offset 0).
        fps: session frame rate.
        sample_rate: rate the audio is resampled to before correlating (Hz).
        max_offset_s: largest |offset| searched (s).
        max_seconds: only the first this many seconds of audio are used.
        min_confidence: peak-to-sidelobe ratio needed to accept an offset.
        allow_low_confidence: accept low-confidence offsets (with the figure in the result).

    Raises:
        InputError: a video without audio, or a low-confidence offset (naming camera and file).
    """
    if reference not in videos:
        raise InputError(f"audio sync: reference camera {reference!r} has no video (cameras: {list(videos)})")
    audio = {n: read_audio_mono(p, sample_rate, camera=n, max_seconds=max_seconds) for n, p in videos.items()}
    ref = audio[reference]
    res = SyncResult({}, {}, {}, {}, sample_rate)
    for n, x in audio.items():
        if n == reference:
            res.offsets[n], res.lags_s[n], res.offsets_exact[n], res.confidence[n] = 0, 0.0, 0.0, float("inf")
            continue
        lag, psr, _ = gcc_phat(x, ref, max_lag=int(max_offset_s * sample_rate), exclude=int(0.01 * sample_rate))
        exact = lag / sample_rate * fps
        res.offsets[n] = int(round(exact))
        res.lags_s[n] = lag / sample_rate
        res.offsets_exact[n] = exact
        res.confidence[n] = psr
        if psr < min_confidence and not allow_low_confidence:
            raise InputError(
                f"audio sync: camera {n!r} ({videos[n]}): low confidence {psr:.1f} < {min_confidence} "
                f"(peak-to-sidelobe ratio of the correlation with reference {reference!r}); "
                "record a clap at the start, or give frame offsets in session.yaml (sync: {offsets: ...}), "
                "or pass --allow-low-sync-confidence")
    return res
