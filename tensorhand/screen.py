"""Screening raw marker corners for entries no detector could have produced (issue 10, item 3).

A detections file can be well formed and still hold entries that are not a
marker: coordinates of 1e30 or -5000 px, a quad with repeated corners, a
bow tie. Such entries are data problems, not file errors: they are dropped
(``keep`` False) and counted per camera and reason so that the run reports
them instead of letting one of them shift a whole series (one corrupt entry
at frame 0 moved the zero of 348 rows by up to 13.9 deg).

Reasons, checked in this order (the first that applies is recorded):

=============  =====================================================
``nonfinite``  visible, but some coordinate is NaN or infinite
``absurd``     a coordinate beyond ``max_abs_px`` in absolute value
``outside``    a corner outside the image by more than ``margin_px``
``degenerate`` area below ``min_area_px2`` or two corners closer than
               ``min_side_px`` (repeated corners, a collapsed quad)
``nonconvex``  the quad is not strictly convex (self-intersecting, or
               a reflex corner): four corners of a planar square seen
               by a pinhole camera always form a convex quad
=============  =====================================================

Convention: pixel coordinates as OpenCV (x right, y down, pixel centres at
integers, so the image spans [-0.5, W - 0.5] x [-0.5, H - 0.5]); corners in
ArUco order TL, TR, BR, BL. Either winding is accepted (only consistency of
the turn direction is checked).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch

from ._checks import check_shape

__all__ = ["REASONS", "CornerScreen", "screen_corners", "screen_report"]

#: reason codes of :attr:`CornerScreen.reason` (index = code; 0 = kept or not visible)
REASONS = ("ok", "nonfinite", "absurd", "outside", "degenerate", "nonconvex")


@dataclass(frozen=True)
class CornerScreen:
    """Result of :func:`screen_corners`.

    Attributes:
        keep: bool (F, C, M): visible and passed every check.
        reason: int8 (F, C, M): index into :data:`REASONS` of the first failed check (0 where kept or not visible).
        counts: int64 (C, R): per camera, how many visible entries failed with each reason (column 0: kept).
    """

    keep: torch.Tensor
    reason: torch.Tensor
    counts: torch.Tensor

    @property
    def dropped(self) -> torch.Tensor:
        """int64 (C,): visible entries dropped per camera."""
        return self.counts[:, 1:].sum(-1)


def _reason_codes(p: torch.Tensor, W: torch.Tensor, H: torch.Tensor, margin_px: float, min_area_px2: float,
                  min_side_px: float, max_abs_px: float) -> torch.Tensor:
    """int8 (N,) reason code of each packed entry (N, 4, 2) with its image size W, H (N,).

    The corners are taken apart into component rows (x (4, N), y (4, N)), so that every check is elementwise
    over N with small reductions across rows — no reductions over the tiny trailing axes (slow in eager
    torch). It is not compiled: through ``torch.compile`` it was slower (docs/DESIGN.md, "Corner screening").
    """
    c = p.reshape(-1, 8).T.contiguous()  # (8, N): x0 y0 x1 y1 x2 y2 x3 y3 (rows contiguous: vectorised)
    finite = (c * 0).sum(0) == 0  # 0·x is NaN for ±inf and NaN
    q = torch.nan_to_num(c, nan=0.0, posinf=0.0, neginf=0.0)  # checks below stay defined
    absurd = c.abs().nan_to_num(nan=0.0).amax(0) > max_abs_px
    x, y = q[0::2], q[1::2]  # (4, N)
    outside = ((x.amin(0) < -0.5 - margin_px) | (x.amax(0) > W - 0.5 + margin_px)
               | (y.amin(0) < -0.5 - margin_px) | (y.amax(0) > H - 0.5 + margin_px))
    xn, yn = x.roll(-1, 0), y.roll(-1, 0)
    area = 0.5 * (x * yn - xn * y).sum(0).abs()  # shoelace
    ex, ey = xn - x, yn - y  # edges k -> k+1
    dx, dy = x[2:] - x[:2], y[2:] - y[:2]  # diagonals 0 -> 2 and 1 -> 3
    min_side2 = torch.minimum((ex * ex + ey * ey).amin(0), (dx * dx + dy * dy).amin(0))  # the 6 distances²
    degenerate = (area < min_area_px2) | (min_side2 < min_side_px * min_side_px)
    turn = ex * ey.roll(-1, 0) - ey * ex.roll(-1, 0)  # (4, N) z of edge_k x edge_k+1
    convex = (turn.amin(0) > 0) | (turn.amax(0) < 0)
    code = torch.zeros(c.shape[1], dtype=torch.int8, device=c.device)
    for k, bad in reversed(list(enumerate((~finite, absurd, outside, degenerate, ~convex), start=1))):
        code = torch.where(bad, torch.full_like(code, k), code)  # earlier checks win
    return code


def screen_corners(
    corners: torch.Tensor,
    visible: torch.Tensor,
    width: torch.Tensor,
    height: torch.Tensor,
    margin_px: float = 32.0,
    min_area_px2: float = 1.0,
    min_side_px: float = 0.5,
    max_abs_px: float = 1e6,
) -> CornerScreen:
    """Flag visible marker entries whose corners cannot come from a detector.

    Args:
        corners: (F, C, M, 4, 2) raw pixel corners (checked in their own dtype if float32 or float64: float32
            resolves 10⁻³ px at 5K image scale, far finer than these thresholds).
        visible: bool (F, C, M): entries that count as detected (e.g. :attr:`Detections.visible`,
            or "any coordinate finite" to catch partially finite entries as ``nonfinite``).
        width, height: (C,) image size of each camera (px).
        margin_px: how far outside the image a corner may lie (refined or resampled corners
            of a marker at the border can sit slightly outside).
        min_area_px2: smallest accepted quad area (px²).
        min_side_px: smallest accepted distance between two of the four corners (px).
        max_abs_px: coordinates beyond this are ``absurd`` whatever the image size.

    Returns:
        :class:`CornerScreen` (keep mask, reason codes, per-camera counts).

    Every entry is screened on its own, so a long session can be screened
    chunk by chunk along F.
    """
    sz = check_shape(corners, "F C M 4 2", "corners")
    check_shape(visible, "F C M", "visible", sz)
    check_shape(width, "C", "width", sz)
    check_shape(height, "C", "height", sz)
    vis = visible.to(torch.bool)
    C = sz["C"]
    # only the visible entries are screened (packed: on a real session well under half of the table)
    cam = torch.arange(C, device=corners.device)[None, :, None].expand(vis.shape)[vis]  # (N,) camera of each
    p = corners[vis]  # (N, 4, 2)
    p = p if p.dtype in (torch.float32, torch.float64) else p.to(torch.float64)
    W = width.to(device=p.device, dtype=p.dtype)[cam]
    H = height.to(device=p.device, dtype=p.dtype)[cam]

    code = _reason_codes(p, W, H, float(margin_px), float(min_area_px2), float(min_side_px), float(max_abs_px))
    reason = torch.zeros(vis.shape, dtype=torch.int8, device=p.device)
    reason[vis] = code
    keep = vis & (reason == 0)
    counts = torch.bincount(cam * len(REASONS) + code.long(), minlength=C * len(REASONS)).reshape(C, len(REASONS))
    return CornerScreen(keep=keep, reason=reason, counts=counts)


def screen_report(screen: CornerScreen, camera_names: Sequence[str]) -> dict[str, dict[str, int]]:
    """``{camera: {reason: count}}`` of the dropped entries (cameras with none dropped are left out)."""
    c = screen.counts.cpu().tolist()
    out = {}
    for name, row in zip(camera_names, c):
        d = {r: int(n) for r, n in zip(REASONS[1:], row[1:]) if n}
        if d:
            out[str(name)] = d
    return out
