"""The square marker: its corners in its own frame and the homography of the square onto an image quad.

One copy of each, for the pose stage (:mod:`tensorhand.pose`, batched and inside its compiled kernel),
the bundle adjustment (:mod:`tensorhand.ba`) and the rig checks. The simulator and renderer
(:mod:`tensorhand.synth`) and the reference loop (:mod:`tensorhand.testing.reference`) keep their own
copies on purpose: they are the independent side the engine is checked against.

Convention (SPEC §2): marker frame with origin at the centre, x right, y up, z out of the printed face;
corners top-left, top-right, bottom-right, bottom-left at (−s/2, s/2, 0), (s/2, s/2, 0), (s/2, −s/2, 0),
(−s/2, −s/2, 0), mm.
"""

from __future__ import annotations

from typing import Sequence

import torch

from .._checks import check_shape

__all__ = ["SQUARE_CORNER_SIGNS", "square_object_points", "square_homography_components", "square_homography"]

#: (sign of x, sign of y) of the corners TL, TR, BR, BL: corner k is ``(sx·s/2, sy·s/2, 0)``.
SQUARE_CORNER_SIGNS: tuple[tuple[float, float], ...] = ((-1.0, 1.0), (1.0, 1.0), (1.0, -1.0), (-1.0, -1.0))


def square_object_points(marker_size_mm: float, dtype: torch.dtype = torch.float64,
                         device: torch.device | str | None = None) -> torch.Tensor:
    """(4, 3) marker corners in the marker frame (SPEC §2 order), mm.

    Examples:
        >>> square_object_points(10.0).tolist()
        [[-5.0, 5.0, 0.0], [5.0, 5.0, 0.0], [5.0, -5.0, 0.0], [-5.0, -5.0, 0.0]]
    """
    h = marker_size_mm / 2.0
    return torch.tensor([[sx * h, sy * h, 0.0] for sx, sy in SQUARE_CORNER_SIGNS], dtype=dtype, device=device)


def square_homography_components(x: Sequence[torch.Tensor], y: Sequence[torch.Tensor], half_size: float = 1.0
                                 ) -> tuple[torch.Tensor, ...]:
    """The square-to-quad homography on components: the entries of H with ``H[2, 2] = 1``.

    Separate (n,) tensors rather than an (n, 3, 3) stack, so that ``torch.compile`` fuses the pose
    kernel that calls it into one loop.

    Args:
        x, y: four (n,) tensors each (a (4, n) tensor unpacks too): the image points of the corners
            TL, TR, BR, BL (normalised coordinates).
        half_size: half the side of the square (its corners at ±half_size).

    Returns:
        ``(h00, h01, h02, h10, h11, h12, h20, h21, w)``, each (n,): ``H[i, j] = h_ij`` mapping (x, y, 1)
        of the square's plane to homogeneous image points (the projective square-to-quad map of
        Heckbert 1989, composed with the affine map square → unit square), and ``w`` the
        un-normalised ``H[2, 2]`` the entries were divided by.
    """
    x0, x1, x2, x3 = x
    y0, y1, y2, y3 = y
    dx1, dx2, dx3 = x1 - x2, x3 - x2, x0 - x1 + x2 - x3
    dy1, dy2, dy3 = y1 - y2, y3 - y2, y0 - y1 + y2 - y3
    den = dx1 * dy2 - dx2 * dy1
    g = (dx3 * dy2 - dx2 * dy3) / den
    h = (dx1 * dy3 - dx3 * dy1) / den
    # unit square (s, t): p0 = (0,0), p1 = (1,0), p2 = (1,1), p3 = (0,1)
    a, b = x1 - x0 + g * x1, x3 - x0 + h * x3
    d, e = y1 - y0 + g * y1, y3 - y0 + h * y3
    # model (x, y) -> (s, t) = ((x + hs) / 2hs, (hs - y) / 2hs)
    k = 0.5 / half_size
    w = 0.5 * (g + h) + 1.0  # H[2, 2] before normalisation
    return (a * k / w, -b * k / w, (0.5 * (a + b) + x0) / w,
            d * k / w, -e * k / w, (0.5 * (d + e) + y0) / w,
            g * k / w, -h * k / w, w)


def square_homography(xy: torch.Tensor, half_size: float = 1.0) -> torch.Tensor:
    """Homography from the canonical square to four image points.

    Args:
        xy: (N, 4, 2) image points (normalised coordinates), SPEC §2 order.
        half_size: half the side of the square (its corners at ±half_size).

    Returns:
        (N, 3, 3) H with ``H[2, 2] = 1`` mapping (x, y, 1) of the square's plane to homogeneous image
        points (see :func:`square_homography_components`).

    Examples:
        >>> import torch
        >>> quad = torch.tensor([[[-1.0, 1.0], [1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]]], dtype=torch.float64)
        >>> (square_homography(2.0 * quad, half_size=1.0)[0] + 0.0).tolist()  # + 0.0: no -0.0
        [[2.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 1.0]]
    """
    check_shape(xy, "N 4 2", "xy")
    h00, h01, h02, h10, h11, h12, h20, h21, w = square_homography_components(
        xy[..., 0].unbind(-1), xy[..., 1].unbind(-1), half_size)
    return torch.stack([torch.stack([h00, h01, h02], -1), torch.stack([h10, h11, h12], -1),
                        torch.stack([h20, h21, w / w], -1)], -2)
