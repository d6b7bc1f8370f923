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

Confidence: the *peak ratio*, the correlation's highest value over its highest
value outside ±10 ms of that peak. Two recordings of one take share the
waveform: one peak stands far above the rest. Two different takes that both
start with claps share only the claps' envelopes: the correlation holds a
cluster of random peaks where the envelopes line up, its top barely above the
next one, although its peak-to-sidelobe ratio ``(peak − mean) / std`` (gated
before, still reported as ``psr``) is as high as that of a weak true match.
The default threshold comes from rendered sessions
(experiments/results/sync_confidence.md: same take ≥ 2.1 with synthetic noise,
reverberation and band-limiting, ≥ 10 without; different takes ≤ 1.8).
Results below ``min_confidence`` are refused
(:class:`~tensorhand.errors.InputError` naming both cameras and files) unless
``allow_low_confidence``; so is an offset that leaves less than
``min_overlap`` of the shorter recording overlapping the other, and a silent
audio track.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from .media import probe_video, read_audio_mono

__all__ = ["gcc_phat", "peak_ratio", "overlap_fraction", "correlation_window", "SyncResult", "audio_offsets", "DEFAULT_MIN_CONFIDENCE",
           "DEFAULT_MIN_OVERLAP"]

#: Default peak ratio (highest correlation peak / highest value outside ±10 ms of it) below which an
#: offset is refused; chosen from experiments/results/sync_confidence.md.
DEFAULT_MIN_CONFIDENCE = 2.0

#: Default least fraction of the shorter recording that must overlap the other at the found offset.
DEFAULT_MIN_OVERLAP = 0.5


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


def peak_ratio(cc: np.ndarray, exclude: int) -> float:
    """The highest value of a correlation over its highest value outside ±``exclude`` samples of it.

    Args:
        cc: float (N,) correlation (from :func:`gcc_phat`).
        exclude: guard band (samples) either side of the peak.

    Returns:
        The ratio (≥ 1 for a positive peak); 0 when the correlation has no positive
        peak (silence), inf when nothing lies outside the guard band.
    """
    cc = np.asarray(cc, np.float64)
    i = int(np.argmax(cc))
    if not cc[i] > 0:
        return 0.0
    mask = np.ones(len(cc), bool)
    mask[max(0, i - exclude): i + exclude + 1] = False
    if not mask.any():
        return float("inf")
    second = float(cc[mask].max())
    return float(cc[i] / second) if second > 0 else float("inf")


def overlap_fraction(lag_s: float, duration_x_s: float, duration_ref_s: float) -> float:
    """Fraction of the shorter of two recordings that overlaps the other at lag ``lag_s``.

    Convention: ``x(t) ≈ ref(t − lag)`` (as :func:`gcc_phat`): the reference's
    time u is x's time u + lag, so the common stretch in x's time is
    [max(0, lag), min(D_x, D_ref + lag)].
    """
    shorter = min(duration_x_s, duration_ref_s)
    if not shorter > 0:
        return 0.0
    common = min(duration_x_s, duration_ref_s + lag_s) - max(0.0, lag_s)
    return float(max(common, 0.0) / shorter)


@dataclass
class SyncResult:
    """Per-camera audio offsets.

    Attributes:
        offsets: camera → integer frame offset (session frame k = camera frame k + offset).
        lags_s: camera → lag (s), sub-sample precision.
        offsets_exact: camera → ``lag · fps`` before rounding (frames).
        confidence: camera → peak ratio (reference: inf).
        sample_rate: the rate used for the correlation (Hz).
        psr: camera → peak-to-sidelobe ratio (for information; not a gate).
        overlap: camera → fraction of the shorter recording overlapping the reference's.
        correlation: camera → the cross-correlation around its peak (:func:`correlation_window`).
    """

    offsets: dict[str, int]
    lags_s: dict[str, float]
    offsets_exact: dict[str, float]
    confidence: dict[str, float]
    sample_rate: int
    psr: dict[str, float] = field(default_factory=dict)
    overlap: dict[str, float] = field(default_factory=dict)
    correlation: dict[str, dict[str, list[float]]] = field(default_factory=dict)

    def to_dict(self) -> dict:
        def fin(d: dict) -> dict:
            return {k: (None if not np.isfinite(v) else v) for k, v in d.items()}

        return {"offsets": self.offsets, "lags_s": self.lags_s, "offsets_exact": self.offsets_exact,
                "confidence": fin(self.confidence), "sample_rate": self.sample_rate, "psr": fin(self.psr),
                "overlap": self.overlap, "correlation": self.correlation}


def correlation_window(cc: np.ndarray, sample_rate: float, half_width_s: float = 0.5,
                       max_points: int = 400) -> dict[str, list[float]]:
    """The part of an audio cross-correlation the report plots, in the form it reads from ``sync.json``.

    Args:
        cc: float (2L+1,) correlation over lags −L…L samples (as :func:`gcc_phat` returns it).
        sample_rate: Hz.
        half_width_s: window kept either side of the highest peak (s).
        max_points: most points kept; the window is cut into that many bins and each bin keeps its highest
            value (and that value's lag), so the peak and the strongest sidelobes survive the thinning.

    Returns:
        ``{"lag_s": [...], "value": [...]}``, lags in seconds (``x(t) ≈ ref(t − lag)``), as ``sync.json``
        stores it (``<kind>.cameras.<camera>.correlation``) for the session report.
    """
    cc = np.asarray(cc, np.float64).reshape(-1)
    L = (cc.size - 1) // 2
    i = int(np.argmax(cc))
    h = max(1, int(round(half_width_s * sample_rate)))
    lo, hi = max(0, i - h), min(cc.size, i + h + 1)
    w = cc[lo:hi]
    lags = (np.arange(lo, hi) - L) / float(sample_rate)
    k = max(1, -(-w.size // max(1, max_points)))  # the smallest stride leaving at most max_points
    nb = -(-w.size // k)
    pad = nb * k - w.size
    wb = np.concatenate([w, np.full(pad, -np.inf)]).reshape(nb, k)
    j = np.arange(nb) * k + wb.argmax(1)  # index of each bin's highest value
    return {"lag_s": lags[j].tolist(), "value": w[j].tolist()}


def _duration(path: str | os.PathLike, camera: str, audio: np.ndarray, sample_rate: int) -> float:
    """The recording's length (s): the container's duration, else the decoded audio's."""
    d = probe_video(path, camera).duration_s
    return float(d) if d and d > 0 else audio.size / sample_rate


def audio_offsets(
    videos: dict[str, str | os.PathLike],
    reference: str,
    fps: float,
    sample_rate: int = 8000,
    max_offset_s: float = 60.0,
    max_seconds: float | None = 600.0,
    min_confidence: float = DEFAULT_MIN_CONFIDENCE,
    allow_low_confidence: bool = False,
    min_overlap: float = DEFAULT_MIN_OVERLAP,
) -> SyncResult:
    """Frame offsets of every camera relative to the reference from their audio tracks.

    Args:
        videos: camera → video file.
        reference: the reference camera (offset 0).
        fps: session frame rate.
        sample_rate: rate the audio is resampled to before correlating (Hz).
        max_offset_s: largest |offset| searched (s).
        max_seconds: only the first this many seconds of audio are used.
        min_confidence: peak ratio (see the module) needed to accept an offset.
        allow_low_confidence: accept low-confidence offsets and small overlaps (with the
            figures in the result).
        min_overlap: least fraction of the shorter recording that must overlap the
            reference's at the found offset.

    Raises:
        InputError: a video without audio or with a silent one, a low-confidence offset, or
            an offset leaving too little overlap (naming both cameras and files).
    """
    if reference not in videos:
        raise InputError(f"audio sync: reference camera {reference!r} has no video (cameras: {list(videos)})")
    if not fps > 0:
        raise InputError(f"audio sync: fps must be > 0, got {fps!r}")
    audio = {n: read_audio_mono(p, sample_rate, camera=n, max_seconds=max_seconds) for n, p in videos.items()}
    for n, x in audio.items():
        if not np.abs(x).max() > 1e-6:
            raise InputError(f"audio sync: camera {n!r} ({videos[n]}): the audio track is silent; record a clap "
                             "at the start, or give frame offsets in session.yaml (sync: {offsets: ...})")
    ref = audio[reference]
    ref_dur = _duration(videos[reference], reference, ref, sample_rate)
    res = SyncResult({}, {}, {}, {}, sample_rate)
    exclude = int(0.01 * sample_rate)
    for n, x in audio.items():
        if n == reference:
            res.offsets[n], res.lags_s[n], res.offsets_exact[n], res.confidence[n] = 0, 0.0, 0.0, float("inf")
            res.psr[n], res.overlap[n] = float("inf"), 1.0
            continue
        lag, psr, cc = gcc_phat(x, ref, max_lag=int(max_offset_s * sample_rate), exclude=exclude)
        conf = peak_ratio(cc, exclude)
        exact = lag / sample_rate * fps
        ov = overlap_fraction(lag / sample_rate, _duration(videos[n], n, x, sample_rate), ref_dur)
        res.offsets[n] = int(round(exact))
        res.lags_s[n] = lag / sample_rate
        res.offsets_exact[n] = exact
        res.confidence[n] = conf
        res.psr[n] = psr
        res.overlap[n] = ov
        res.correlation[n] = correlation_window(cc, sample_rate)
        pair = (f"audio sync: camera {n!r} ({videos[n]}) against reference {reference!r} "
                f"({videos[reference]})")
        if allow_low_confidence:
            continue
        if not conf >= min_confidence:
            raise InputError(
                f"{pair}: low confidence {conf:.2f} < {min_confidence:g} (the correlation's highest peak, at "
                f"{exact:+.1f} frames, is only {conf:.2f}x its next highest value): the two recordings do not "
                "share a sound; are they of the same take (e.g. a board video given as a hand video)? Record a "
                "clap at the start, or give frame offsets in session.yaml (sync: {offsets: ...}), "
                "or pass --allow-low-sync-confidence")
        if not ov >= min_overlap:
            raise InputError(
                f"{pair}: the offset found, {exact:+.1f} frames ({lag / sample_rate:+.2f} s), leaves only "
                f"{100 * ov:.0f} % of the shorter recording overlapping the other (at least "
                f"{100 * min_overlap:.0f} % expected): are they of the same take? Give frame offsets in "
                "session.yaml (sync: {offsets: ...}), or pass --allow-low-sync-confidence")
    return res
