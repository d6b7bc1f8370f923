"""Zero-lag low-pass filtering of measured series, after estimation (issue 14).

The angles (and marker trajectories) the engine measures are noisy frame by frame; biomechanics tools and peers
(Pose2Sim) smooth them with a zero-lag Butterworth filter. Here:

* :func:`butterworth_filtfilt` — scipy's ``butter(order, cutoff, fs=fps, output="sos")`` run forward and backward
  (``sosfiltfilt``), so the phase is zero (no lag) and the gain is the single pass's squared:
  ``|H(f)|² = 1 / (1 + (tan(πf/fs) / tan(πfc/fs))^(2·order))`` (bilinear Butterworth), i.e. −6 dB at the
  cut-off ``fc``. The cut-off is the single pass's (no double-pass correction), as in scipy and Pose2Sim.
* **Gaps are never bridged**: each column is filtered per contiguous run of finite samples; NaN stays NaN. A run
  no longer than filtfilt's edge padding (:func:`min_run_length` − 1 samples: 15 for order 4) cannot be filtered
  and is **left raw** (copied unchanged) and counted in the report.
* :func:`fill_gaps` (optional, ``--fill-gaps N``) fills interior gaps of at most N frames (NaN runs with a finite
  sample on both sides; never the ends) by shape-preserving piecewise-cubic Hermite interpolation
  (scipy ``PchipInterpolator``, no overshoot) or linearly. Filling runs before the filter, so a filled gap joins
  its two runs.
* :func:`filter_angles_table` adds a column ``angle_filtered_deg`` to the engine's long angles table; the raw
  ``angle_deg`` is always kept.

Option syntax (:func:`parse_filter`): ``butterworth:FC`` or ``butterworth:FC:ORDER`` (FC in Hz, ORDER default 4).

Convention: arrays are ``(F, ...)`` with frames along axis 0, sampled at ``fps`` frames per second; units are
whatever the input's are (degrees for angles, mm for markers).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from scipy.interpolate import PchipInterpolator
from scipy.signal import butter, sosfiltfilt

from .errors import InputError

__all__ = ["FilterSpec", "parse_filter", "butterworth_sos", "min_run_length", "butterworth_filtfilt",
           "fill_gaps", "contiguous_runs", "filter_series", "filter_angles_table", "FILL_METHODS"]

#: Gap-filling methods of :func:`fill_gaps`.
FILL_METHODS = ("pchip", "linear")


@dataclass(frozen=True)
class FilterSpec:
    """A zero-lag low-pass filter: ``kind`` (``butterworth``), cut-off in Hz and order."""

    kind: str
    cutoff_hz: float
    order: int = 4

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "cutoff_hz": self.cutoff_hz, "order": self.order, "zero_lag": True}

    @property
    def tag(self) -> str:
        """A short file-name tag, e.g. ``butter6hz`` (``butter6hz_o2`` for a non-default order)."""
        return f"butter{self.cutoff_hz:g}hz" + ("" if self.order == 4 else f"_o{self.order}")


def parse_filter(text: str | FilterSpec, option: str = "--filter") -> FilterSpec:
    """``butterworth:FC[:ORDER]`` → :class:`FilterSpec` (FC > 0 Hz, ORDER an integer 1–10, default 4).

    Raises:
        InputError: naming ``option`` and what was expected.
    """
    if isinstance(text, FilterSpec):
        return text
    parts = [p.strip() for p in str(text).split(":")]
    if parts[0].lower() not in ("butterworth", "butter", "bw") or len(parts) not in (2, 3):
        raise InputError(f"{option}: expected butterworth:CUTOFF_HZ or butterworth:CUTOFF_HZ:ORDER "
                         f"(e.g. butterworth:6), got {text!r}")
    try:
        fc = float(parts[1])
    except ValueError:
        raise InputError(f"{option}: the cut-off must be a number in Hz, got {parts[1]!r} in {text!r}") from None
    if not np.isfinite(fc) or fc <= 0:
        raise InputError(f"{option}: the cut-off must be a positive frequency in Hz, got {parts[1]!r}")
    order = 4
    if len(parts) == 3:
        try:
            order = int(parts[2])
        except ValueError:
            raise InputError(f"{option}: the order must be an integer, got {parts[2]!r} in {text!r}") from None
        if not 1 <= order <= 10:
            raise InputError(f"{option}: the order must be between 1 and 10, got {order}")
    return FilterSpec("butterworth", fc, order)


def butterworth_sos(spec: FilterSpec, fps: float, option: str = "--filter") -> np.ndarray:
    """Second-order sections of the low-pass Butterworth ``spec`` at ``fps`` (scipy ``butter``).

    Raises:
        InputError: the cut-off is not below the Nyquist frequency ``fps / 2`` (names ``option``).
    """
    if not np.isfinite(fps) or fps <= 0:
        raise InputError(f"{option}: the session's frame rate must be positive to filter, got {fps}")
    if spec.cutoff_hz >= fps / 2:
        raise InputError(f"{option}: the cut-off {spec.cutoff_hz:g} Hz must be below the Nyquist frequency "
                         f"{fps / 2:g} Hz (half the frame rate {fps:g} fps)")
    return butter(spec.order, spec.cutoff_hz, btype="low", fs=fps, output="sos")


def min_run_length(sos: np.ndarray) -> int:
    """Shortest run ``sosfiltfilt`` filters with its default odd padding: ``padlen + 1`` samples.

    ``padlen = 3 · (2 · n_sections + 1 − min(#zero b₂, #zero a₂))`` as in scipy (16 samples for order 4).
    """
    n = 2 * len(sos) + 1 - min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum()))
    return 3 * n + 1


def contiguous_runs(valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Runs of True along axis 0 of a boolean ``(F, N)`` mask.

    Returns:
        start (R,), stop (R,) (exclusive) and column (R,) of every run, column-major order.
    """
    F, N = valid.shape
    pad = np.zeros((F + 2, N), dtype=np.int8)
    pad[1:-1] = valid
    d = np.diff(pad, axis=0).T  # (N, F + 1): +1 where a run starts, −1 one past where it ends
    col, start = np.nonzero(d == 1)  # row-major on the transpose: sorted by column, then frame
    _, stop = np.nonzero(d == -1)
    return start, stop, col


def butterworth_filtfilt(x: np.ndarray, fps: float, spec: FilterSpec,
                         option: str = "--filter") -> tuple[np.ndarray, np.ndarray]:
    """Zero-lag Butterworth of every column of ``x``, per contiguous finite run (module doc).

    Args:
        x: (F, ...) float series, NaN where not measured.
        fps: sampling rate (frames per second).
        spec: the filter.

    Returns:
        filtered (F, ...) float64 (NaN where ``x`` is NaN; runs too short for filtfilt copied raw) and
        short (F, ...) bool: the samples of such short runs.
    """
    sos = butterworth_sos(spec, fps, option)
    shape = x.shape
    X = np.asarray(x, dtype=np.float64).reshape(shape[0], -1)
    out = X.copy()
    short = np.zeros(X.shape, dtype=bool)
    start, stop, col = contiguous_runs(np.isfinite(X))
    length = stop - start
    min_len = min_run_length(sos)
    for L in np.unique(length):  # runs of one length filtered together: (L, k) blocks, no loop over columns
        sel = length == L
        rows = start[sel][None, :] + np.arange(L)[:, None]  # (L, k)
        cols = np.broadcast_to(col[sel][None, :], rows.shape)
        if L < min_len:
            short[rows, cols] = True
            continue
        out[rows, cols] = sosfiltfilt(sos, X[rows, cols], axis=0)
    return out.reshape(shape), short.reshape(shape)


def fill_gaps(x: np.ndarray, max_gap: int, method: str = "pchip",
              option: str = "--fill-gaps") -> tuple[np.ndarray, np.ndarray]:
    """Fill interior NaN gaps of at most ``max_gap`` frames in every column of ``x`` (module doc).

    A gap is filled only when finite samples lie on both sides (the series' ends are never extrapolated).
    ``pchip``: scipy's ``PchipInterpolator`` through the column's finite samples (shape-preserving, local: the
    filled values depend on the two samples either side of the gap and their neighbours); ``linear``: straight
    line between the gap's two neighbours.

    Args:
        x: (F, ...) float series, NaN where not measured.
        max_gap: longest gap (frames) to fill; 0 fills nothing.
        method: ``pchip`` (default) or ``linear``.

    Returns:
        filled (F, ...) float64 and was_filled (F, ...) bool.
    """
    if method not in FILL_METHODS:
        raise InputError(f"{option}: unknown gap-filling method {method!r}; methods are {', '.join(FILL_METHODS)}")
    if max_gap < 0:
        raise InputError(f"{option}: expected a number of frames ≥ 0, got {max_gap}")
    shape = x.shape
    X = np.asarray(x, dtype=np.float64).reshape(shape[0], -1)
    out = X.copy()
    filled = np.zeros(X.shape, dtype=bool)
    if max_gap == 0 or X.size == 0:
        return out.reshape(shape), filled.reshape(shape)
    finite = np.isfinite(X)
    start, stop, col = contiguous_runs(~finite)
    ok = (start > 0) & (stop < X.shape[0]) & (stop - start <= max_gap)  # interior and short enough
    for c in np.unique(col[ok]):  # only columns with something to fill
        g = ok & (col == c)
        frames = np.concatenate([np.arange(a, b) for a, b in zip(start[g], stop[g])])
        t = np.flatnonzero(finite[:, c])
        if method == "pchip" and len(t) >= 2:
            out[frames, c] = PchipInterpolator(t, X[t, c])(frames)
        else:
            out[frames, c] = np.interp(frames, t, X[t, c])
        filled[frames, c] = True
    return out.reshape(shape), filled.reshape(shape)


def filter_series(x: np.ndarray, fps: float, spec: FilterSpec | None, max_gap: int = 0,
                  fill_method: str = "pchip", option: str = "--filter") -> tuple[np.ndarray, dict[str, Any]]:
    """Gap filling (optional) then the zero-lag filter (optional) of ``(F, ...)`` series.

    Returns:
        the processed (F, ...) float64 series and a report: the filter, gap filling, and the counts of
        filled samples and of samples left raw in runs too short to filter (``short_run_samples``).
    """
    y, filled = fill_gaps(x, max_gap, fill_method)
    short = np.zeros(y.shape, dtype=bool)
    if spec is not None:
        y, short = butterworth_filtfilt(y, fps, spec, option)
    rep = {"filter": spec.to_dict() if spec is not None else None,
           "fill_gaps": {"max_frames": int(max_gap), "method": fill_method if max_gap else None},
           "filled_samples": int(filled.sum()), "short_run_samples": int(short.sum()),
           "min_run_frames": min_run_length(butterworth_sos(spec, fps, option)) if spec is not None else None,
           "fps": float(fps)}
    return y, rep


def filter_angles_table(df: pd.DataFrame, fps: float, spec: FilterSpec | None, max_gap: int = 0,
                        fill_method: str = "pchip", option: str = "--filter") -> tuple[pd.DataFrame, dict[str, Any]]:
    """The engine's long angles table with ``angle_filtered_deg`` added (raw ``angle_deg`` kept).

    Each (method, variant, joint, dof) series is filled and filtered over the table's frames (one row per
    frame and series, as the engine writes; a frame missing from a series counts as a gap).

    Returns:
        the new table (same rows and order) and the :func:`filter_series` report.
    """
    keys = [k for k in ("method", "variant", "joint", "dof") if k in df.columns]
    if df.empty:
        out = df.copy()
        out["angle_filtered_deg"] = np.array([], dtype=np.float64)
        return out, filter_series(np.zeros((0, 0)), fps, spec, max_gap, fill_method, option)[1]
    frames = np.sort(df["frame"].unique())
    fidx = np.searchsorted(frames, df["frame"].to_numpy())
    series = df.groupby(keys, sort=False, observed=True).ngroup().to_numpy()
    # a dense (F, S) block: frames along axis 0, one column per series (gaps NaN)
    full_frames = np.arange(frames[0], frames[-1] + 1)
    row = frames[fidx] - frames[0]
    X = np.full((len(full_frames), int(series.max()) + 1), np.nan)
    X[row, series] = df["angle_deg"].to_numpy(dtype=np.float64)
    Y, rep = filter_series(X, fps, spec, max_gap, fill_method, option)
    out = df.copy()
    out["angle_filtered_deg"] = Y[row, series]
    return out, rep
