"""The resting-pose reference of every angle series (SPEC §4.6 "relative to the resting pose"), made robust.

The paper reports angles relative to the first frame in which a joint is
measured. One frame is one sample of a noisy measurement: on rendered video a
joint whose first frame was seen by a single camera, head-on, was 23° wrong
there, and that error became a constant bias on its whole series. The resting
reference here is instead the **median over a window of well-measured
frames**: the first ``window`` frames of the series measured by at least
``min_cameras`` cameras (where such frames come early enough, else by any
camera), within ``max_span`` frames of the window's first frame, so that a
series whose good frames only come late is still zeroed near its start. The
median ignores up to half of the window being outliers (a wrong IPPE
solution, a head-on view) and the subject is asked to hold still there
(README, "record your own session").

Pure tensor maths, batched over every series at once (no loop over joints or
DOFs); NaN where a series is never measured.

Convention: angles in degrees, frames along dim 0; ``n_cameras`` counts the
cameras behind each value (broadcastable to the angles). The median of an
even count is the lower of the two middle values (torch's ``nanmedian``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .errors import ShapeError

__all__ = ["RestReference", "rest_reference", "rest_relative_rotations", "zero_series", "late_rest_windows",
           "ZERO_MODES", "REST_WINDOW", "REST_MIN_CAMERAS"]

#: Default number of frames in the resting window (0.5 s at 30 fps).
REST_WINDOW = 15
#: Default number of cameras a frame needs to count as well measured.
REST_MIN_CAMERAS = 2


@dataclass
class RestReference:
    """Where each series' resting reference came from (all shaped like one frame of the angles, ``S``).

    Attributes:
        value_deg: (S,) the subtracted reference (deg), NaN where never measured.
        first, last: int64 (S,) first and last frame of the window (−1 where never measured).
        n_frames: int64 (S,) frames that entered the median.
        min_cameras: int64 (S,) the camera count a frame needed (``min_cameras`` or 1 where the
            series had no such frame early enough; 0 where never measured).
        spread_deg: (S,) median absolute deviation of the window's values from the reference (deg):
            small when the subject held still and the measurement agreed with itself.
        used: bool (F, S) the frames that entered the median.
        rotation: (J, 3, 3) the resting rotation ``J_rest`` itself where the reference is a rotation
            (:func:`rest_relative_rotations`; NaN where never measured), else None.
    """

    value_deg: torch.Tensor
    first: torch.Tensor
    last: torch.Tensor
    n_frames: torch.Tensor
    min_cameras: torch.Tensor
    spread_deg: torch.Tensor
    used: torch.Tensor
    rotation: torch.Tensor | None = None


def rest_reference(
    angles: torch.Tensor,
    n_cameras: torch.Tensor | None = None,
    window: int = REST_WINDOW,
    min_cameras: int = REST_MIN_CAMERAS,
    max_span: int | None = None,
    max_delay: int | None = None,
) -> tuple[torch.Tensor, RestReference]:
    """Angles relative to a robust resting reference, per series.

    Args:
        angles: (F, *S) absolute angles (deg), NaN where not measured.
        n_cameras: cameras behind each value, broadcastable to ``angles`` (e.g. (F, J, 1) for
            per-joint counts of (F, J, 3) angles); None = every finite value counts as well measured.
        window: frames in the median (≥ 1).
        min_cameras: cameras a frame needs to count as well measured.
        max_span: the window ends at most this many frames after its first frame
            (default ``3 * window``), so a series measured only now and then is still
            zeroed near its start.
        max_delay: well-measured frames are used only if the first of them comes at most this many
            frames after the series' first measured frame (default ``2 * window``); otherwise the
            window starts at the first measured frame and takes any camera count (the hand is
            assumed at rest near the start, not later).

    Returns:
        (angles − reference, :class:`RestReference`).
    """
    if angles.ndim < 1:
        raise ShapeError(f"angles: expected shape (F, ...), got {tuple(angles.shape)}")
    if window < 1:
        raise ValueError(f"window must be ≥ 1 frame, got {window}")
    span = 3 * window if max_span is None else int(max_span)
    delay = 2 * window if max_delay is None else int(max_delay)
    F = angles.shape[0]
    S = angles.shape[1:]
    if F == 0:  # nothing measured: NaN references, no window
        none = torch.full(tuple(S), -1, dtype=torch.long, device=angles.device)
        nan = torch.full(tuple(S), float("nan"), dtype=angles.dtype, device=angles.device)
        return angles, RestReference(nan, none, none.clone(), torch.zeros_like(none), torch.zeros_like(none),
                                     nan.clone(), torch.zeros(angles.shape, dtype=torch.bool, device=angles.device))
    A = angles.reshape(F, math.prod(S))
    fin = torch.isfinite(A)
    if n_cameras is None:
        good = fin
    else:
        N = torch.as_tensor(n_cameras, device=angles.device).expand(angles.shape).reshape(F, math.prod(S))
        good = fin & (N >= min_cameras)
    none = torch.full((A.shape[1],), -1, dtype=torch.long, device=A.device)
    has_any, has_good = fin.any(0), good.any(0)
    first_any = torch.where(has_any, fin.to(torch.int8).argmax(0), none)
    first_good = torch.where(has_good, good.to(torch.int8).argmax(0), none)
    use_good = has_good & (first_good - first_any <= delay)
    mask = torch.where(use_good[None], good, fin)
    first = torch.where(use_good, first_good, first_any)
    frames = torch.arange(F, device=A.device)[:, None]
    cand = mask & (frames >= first[None]) & (frames < first[None] + span)
    used = cand & (torch.cumsum(cand.to(torch.int32), 0) <= window)
    # the medians over the span frames from each series' first (``used`` lies there), not over all F frames
    # (a median along a whole session is a sort of it); frames past the end are masked, not repeated
    k = first.clamp(min=0)[None] + torch.arange(span, device=A.device)[:, None]  # (span, S)
    inside = k < F
    k = k.clamp(max=F - 1)
    masked = torch.where(used.gather(0, k) & inside, A.gather(0, k), torch.full_like(A[:1], float("nan")))
    ref = masked.nanmedian(0).values
    spread = (masked - ref[None]).abs().nanmedian(0).values
    last = torch.where(has_any, torch.where(used, frames, torch.full_like(frames, -1)).amax(0), none)
    mc = torch.where(use_good, torch.full_like(none, int(min_cameras) if n_cameras is not None else 1),
                     torch.where(has_any, torch.ones_like(none), torch.zeros_like(none)))
    info = RestReference(
        value_deg=ref.reshape(S), first=first.reshape(S), last=last.reshape(S),
        n_frames=used.sum(0).reshape(S), min_cameras=mc.reshape(S), spread_deg=spread.reshape(S),
        used=used.reshape((F,) + tuple(S)),
    )
    return angles - ref.reshape(S)[None], info


def late_rest_windows(first: torch.Tensor, window: int = REST_WINDOW) -> tuple[torch.Tensor, int]:
    """Which series took their resting reference *after* the session's resting window.

    The session's resting window starts at the median of the series' first reference frames
    (the lower middle one; most series are measured while the hand rests at the start) and
    lasts ``window`` frames. A series whose own window starts at or after its end was not
    measured well while the hand rested: its reference is the pose at a later time, so if the
    joint had moved by then its whole series carries that offset (on rendered video, one joint
    of seed 0 whose rest fell into the movement was the worst series bias, −2.7°).

    Args:
        first: int64 (*S) first frame of each series' window (:attr:`RestReference.first`; −1 where
            never measured).
        window: frames of a resting window.

    Returns:
        (bool (*S) late series, the session window's first frame; −1 and nothing late where no
        series was measured).
    """
    f = first.reshape(-1)
    valid = f >= 0
    if not bool(valid.any()):
        return torch.zeros_like(first, dtype=torch.bool), -1
    start = int(f[valid].median())  # torch's median of an even count is the lower middle value
    return (first >= start + int(window)) & (first >= 0), start


#: Zero modes of :func:`zero_series` (besides a ``(f0, f1)`` frame window).
ZERO_MODES = ("rest", "first", "absolute")


def zero_series(
    angles: torch.Tensor, n_cameras: torch.Tensor | None, mode: str | tuple[int, int] = "rest",
    window: int = REST_WINDOW, min_cameras: int = REST_MIN_CAMERAS,
) -> tuple[torch.Tensor, torch.Tensor, RestReference | None]:
    """The engine's zero stage: angles relative to the resting pose as ``mode`` says.

    Args:
        angles: (F, J, 3) absolute angles (deg), NaN where not measured.
        n_cameras: (F, J) cameras behind each joint's value (used by ``"rest"``).
        mode: ``"rest"`` (default: :func:`rest_reference`), ``"first"`` (the paper: each series'
            first measured frame, :func:`tensorhand.angles.zero_reference`), ``"absolute"``, or a
            frame window ``(f0, f1)`` (mean over it).

    Returns:
        (relative angles (F, J, 3), int64 (J, 3) first frame of each series' reference (−1: none),
        the :class:`RestReference` for ``"rest"``, else None).
    """
    from .angles import zero_reference

    if mode == "rest":
        n = None if n_cameras is None else n_cameras[..., None]
        rel, info = rest_reference(angles, n, window=window, min_cameras=min_cameras)
        return rel, info.first, info
    rel, first = zero_reference(angles, mode)
    return rel, first, None


def rest_relative_rotations(
    J: torch.Tensor, n_cameras: torch.Tensor | None, handedness_sign: float = 1.0,
    window: int = REST_WINDOW, min_cameras: int = REST_MIN_CAMERAS,
) -> tuple[torch.Tensor, RestReference]:
    """Joint angles of the rotation relative to the resting rotation: ``yzx(J_restᵀ J)``.

    Subtracting Euler angles (the paper's zero) is exact only where the resting rotation is small. A marker
    sits on its bone with a fixed rotation, and some joints rest far from the identity (the thumb's MC2 → MC1
    by tens of degrees about two axes): with ``J = M_pᵀ B_rest B(θ) M_d`` (mounting rotations M, the joint's
    resting rotation B_rest, the anatomical rotation B(θ)), ``J_restᵀ J = M_dᵀ B(θ) M_d`` — the anatomical
    rotation seen in the distal marker's frame, free of B_rest and M_p. Its YZX angles are the joint angles
    up to the small mounting rotation M_d, whereas the difference of Euler angles mixes the axes by B_rest
    (9° RMSE at the rendered thumb TMCJ, against 0.1–0.2° at the fingers).

    ``J_rest`` is the chordal mean (projected to SO(3)) of J over the resting window that
    :func:`rest_reference` picks for the series (the same frames for all three DOFs of a joint).

    Args:
        J: (F, J, 3, 3) joint rotations ``R_prxᵀ R_dis`` (absolute), NaN where not measured.
        n_cameras: (F, J) cameras behind each value (None: every finite frame counts as well measured).
        handedness_sign: +1 right hand, −1 left (flips rad_uln and self_rot, as orient-mat).

    Returns:
        (angles (F, J, 3) degrees relative to rest, :class:`RestReference` with ``value_deg`` the
        resting rotation's own angles).
    """
    from .geometry.rotations import project_to_so3, yzx_angles

    flip = torch.tensor([1.0, handedness_sign, handedness_sign], dtype=J.dtype, device=J.device)
    absolute = torch.rad2deg(yzx_angles(J)) * flip  # (F, J, 3)
    n = None if n_cameras is None else n_cameras[..., None]
    _, info = rest_reference(absolute, n, window=window, min_cameras=min_cameras)
    used = info.used.all(-1)  # (F, J): the DOFs of a joint share their frames
    Jsum = torch.where(used[..., None, None], J, torch.zeros_like(J)).sum(0)
    J_rest = project_to_so3(Jsum / used.sum(0).clamp(min=1)[:, None, None])
    J_rest = torch.where(used.any(0)[:, None, None], J_rest, torch.full_like(J_rest, float("nan")))
    rel = torch.rad2deg(yzx_angles(J_rest.transpose(-1, -2)[None] @ J)) * flip
    info.value_deg = torch.rad2deg(yzx_angles(J_rest)) * flip
    info.rotation = J_rest
    return rel, info
