"""Sub-frame synchronisation: each camera's corners resampled onto the reference camera's frame times.

Audio gives every camera's offset to a small fraction of a frame
(:mod:`tensorhand.video.sync`), but a video only has whole frames:
:func:`~tensorhand.video.jobs.assemble_detections` aligns the cameras by the
rounded offset ``n_j = round(o_j)``, which leaves camera j up to half a frame
out of step with the reference — a moving finger is then seen at two different
moments by two cameras. :func:`resample_to_reference_times` removes the
remainder ``δ_j = o_j − n_j`` by linear interpolation in time between the
camera's two frames that bracket the reference's frame time.

Convention (the one of :mod:`tensorhand.video.sync`): session frame k (=
reference frame k) is camera j's fractional frame ``k + o_j``; after
:func:`assemble_detections` session row k holds camera frame ``k + n_j``, so
the reference time of row k is camera j's row ``k + δ_j`` (δ_j ∈ [−½, ½]).
"""

from __future__ import annotations

import numpy as np

from .._checks import check_shape

__all__ = ["subframe_shifts", "resample_to_reference_times", "DEFAULT_MIN_SHIFT"]

#: |δ| (frames) below which a camera keeps its nearest frame: at 30 fps a
#: 0.05-frame step is 1.7 ms, far below what a hand moves measurably, and it
#: keeps integer-offset sessions (audio error ~0.001–0.01 frame) bit-identical
#: to the rounded alignment.
DEFAULT_MIN_SHIFT = 0.05


def subframe_shifts(offsets_exact: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Remainders ``δ = o_exact − o_rounded`` (C,) in frames (float64)."""
    return np.asarray(offsets_exact, np.float64) - np.asarray(offsets, np.float64)


def resample_to_reference_times(corners: np.ndarray, shift: np.ndarray, min_shift: float = DEFAULT_MIN_SHIFT,
                                fallback: str = "nearest") -> tuple[np.ndarray, np.ndarray]:
    """Each camera's corners linearly interpolated in time to the reference's frame times.

    Row k of camera j becomes ``(1 − |δ_j|) · row[k] + |δ_j| · row[k + sign δ_j]``,
    exact for markers moving at constant image velocity over one frame and a no-op
    for static ones. Batched over (F, C, M): one gather along the frame axis.

    Args:
        corners: (F, C, M, 4, 2) pixel corners on the session's frame axis (rounded
            offsets, see the module doc), NaN where not detected.
        shift: (C,) remainders δ_j (frames, |δ| ≤ ½ for rounded offsets; any value in
            (−1, 1) works): the reference time of row k is camera row ``k + δ_j``.
        min_shift: cameras with |δ| below this keep their rows unchanged.
        fallback: where the bracketing neighbour frame has no detection (or lies
            outside the session): ``"nearest"`` keeps the row's own corners (at most
            ½ frame off, as without interpolation), ``"nan"`` drops the entry.

    Returns:
        ``(resampled, interpolated)``: (F, C, M, 4, 2) corners (input dtype) and
        bool (F, C, M) entries that were interpolated.
    """
    s = check_shape(corners, "F C M 4 2", "corners")
    shift = np.asarray(shift, np.float64)
    check_shape(shift, "C", "shift", s)
    if fallback not in ("nearest", "nan"):
        raise ValueError(f"fallback must be 'nearest' or 'nan', got {fallback!r}")
    F, C = s["F"], s["C"]
    a = np.abs(shift)
    step = np.where(a >= min_shift, np.sign(shift), 0.0).astype(np.int64)         # (C,)
    k = np.arange(F)[:, None] + step[None, :]                                      # (F, C) neighbour rows
    inside = (k >= 0) & (k < F)
    nb = corners[np.clip(k, 0, F - 1), np.arange(C)[None, :]]                      # (F, C, M, 4, 2)
    w = np.where(step != 0, a, 0.0)[None, :, None, None, None]
    x = corners.astype(np.float64)
    interp = (1.0 - w) * x + w * nb
    own = np.isfinite(x).all((-1, -2))
    both = own & np.isfinite(nb).all((-1, -2)) & inside[..., None] & (step != 0)[None, :, None]
    keep = own & ~both & (step == 0)[None, :, None] if fallback == "nan" else own & ~both
    out = np.where(both[..., None, None], interp, np.where(keep[..., None, None], x, np.nan))
    return out.astype(corners.dtype), both
