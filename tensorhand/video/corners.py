"""Square-marker corners from fitted edge lines.

OpenCV's sub-pixel corner refiner (``cornerSubPix``, made for X-corners) places
the L-shaped corner of a blurred small marker inside the square, and on head-on
markers can wander several pixels along an edge (experiments/corner_bias.py).
The edges of the black border are better evidence: each of the four outer edges
is a long straight dark→light step. :func:`refine_corners_edges` reads intensity
profiles across the four edges of every marker at once (one ``cv2.remap``),
locates the edge in each profile at the peak of the outward gradient (parabolic
sub-sample interpolation; unbiased for a symmetric blur of an isolated step),
fits a weighted line per edge (outlier profiles dropped) and intersects
adjacent lines.

The profiles span from 0.75 cell inside the border (short of the code cells) to
the outer end of the printed white quiet zone (``quiet_cells``) plus 0.5 px (at
most ``reach_px`` either way), and
leave out the ends of each edge (``trim``), where the neighbouring edge and the
corner's blur contaminate them. The quiet zone is narrow (half a cell: 1–2 px
on a 15–26 px marker), and its own outer edge (white → darker surroundings)
pulls the blurred gradient peak inwards (about 0.12–0.15 px on 15–26 px
markers). A last pass therefore shifts each edge by a fit of a blurred
three-step model of its profiles (code cell → black border → quiet zone →
surroundings, known widths from the current corners; see
:func:`_model_shift`), which removes that pull (experiments/corner_bias.py).

Lens distortion bends long edges; each edge is fitted as one straight line in
raw (distorted) pixels, adequate for markers of up to a few dozen pixels (the
sagitta of a 60 px edge is far below the corner noise for action-camera
distortion).

Convention: pixel coordinates are OpenCV's (origin at the centre of the top-left
pixel, x right, y down); corners in ArUco order TL, TR, BR, BL (clockwise in the
image); the printed marker is black on a white quiet zone.

The shape checks here are inline, not :func:`tensorhand._checks.check_shape`:
detection worker processes must not import torch (see :mod:`.detect`).
"""

from __future__ import annotations

import warnings

import cv2
import numpy as np
from scipy.special import ndtr

from ..errors import ShapeError

__all__ = ["refine_corners_edges"]


def _sample_profiles(
    img: np.ndarray, c: np.ndarray, cells_across: int, quiet_cells: float, n_along: int, n_across: int,
    trim: float, reach: float,
) -> dict:
    """Intensity profiles across the 4 edges of K quads (one ``cv2.remap``).

    Returns a dict of: ``y`` (K, 4, A, N) values, ``d`` (K, 4, N) signed distances from the
    edge (px, outwards), ``step`` (K, 4) sample spacing, ``inside`` (K, 4, A) profile on the
    image, ``n``/``u`` (K, 4, 2) outward normal / direction, ``mid`` (K, 4, 2) edge midpoint,
    ``L`` (K, 4) edge length, ``fr`` (A,) fractions along the edge, ``cell``/``q`` (K, 4) cell
    and quiet-zone widths across the edge (px).
    """
    K = c.shape[0]
    H, W = img.shape
    p0, p1 = c, np.roll(c, -1, axis=1)
    v = p1 - p0
    L = np.linalg.norm(v, axis=-1)  # (K, 4)
    u = v / np.maximum(L, 1e-9)[..., None]
    n = np.stack([u[..., 1], -u[..., 0]], -1)
    mid = 0.5 * (p0 + p1)
    sgn = np.sign(np.einsum("kei,kei->ke", n, mid - c.mean(1, keepdims=True)))
    n = n * np.where(sgn == 0, 1.0, sgn)[..., None]
    # quad extent across each edge: distances of the two opposite corners from the edge line
    da = np.abs(np.einsum("kei,kei->ke", np.roll(c, -2, axis=1) - p0, n))
    db = np.abs(np.einsum("kei,kei->ke", np.roll(c, -3, axis=1) - p0, n))
    cell = 0.5 * (da + db) / cells_across  # (K, 4) px across the edge
    q = quiet_cells * cell
    # profile: from inside the black border (short of the code cells) to the outer end of the quiet zone
    d_in, d_out = np.minimum(0.75 * cell, reach), np.minimum(q + 0.5, reach)
    fr = trim + (1 - 2 * trim) * (np.arange(n_along) + 0.5) / n_along  # (A,) fractions along the edge
    t = np.linspace(0.0, 1.0, n_across)
    d = -d_in[..., None] + t * (d_in + d_out)[..., None]  # (K, 4, N) px along n
    pts = (p0[:, :, None, None, :] + fr[None, None, :, None, None] * v[:, :, None, None, :]
           + d[:, :, None, :, None] * n[:, :, None, None, :])  # (K, 4, A, N, 2)
    inside = ((pts[..., 0] >= 0) & (pts[..., 0] <= W - 1) & (pts[..., 1] >= 0) & (pts[..., 1] <= H - 1)).all(-1)
    mx = np.ascontiguousarray(pts[..., 0].reshape(K * 4, n_along * n_across), np.float32)
    my = np.ascontiguousarray(pts[..., 1].reshape(K * 4, n_along * n_across), np.float32)
    y = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return dict(y=y.reshape(K, 4, n_along, n_across).astype(np.float64), d=d, step=(d_in + d_out) / (n_across - 1),
                inside=inside, n=n, u=u, mid=mid, L=L, fr=fr, cell=cell, q=q)


def _fit_edges(
    img: np.ndarray, c: np.ndarray, cells_across: int, quiet_cells: float, n_along: int, n_across: int,
    trim: float, min_contrast: float, reach: float,
) -> tuple[np.ndarray, np.ndarray]:
    """One gradient-peak pass: edge lines of K quads.

    Returns:
        lines (K, 4, 3) as (n_x, n_y, h) with n·x = h (n unit, outwards) for edge e = corner e → e+1,
        and ok (K, 4) where the edge had enough good profiles.
    """
    pr = _sample_profiles(img, c, cells_across, quiet_cells, n_along, n_across, trim, reach)
    y, d, step, inside, n, u, mid, L, fr = (pr[k] for k in ("y", "d", "step", "inside", "n", "u", "mid", "L", "fr"))
    # edge = peak of the outward (dark → light) gradient, parabola through the peak and its neighbours
    g = 0.5 * (y[..., 2:] - y[..., :-2])  # (K, 4, A, N−2) at samples 1 … N−2
    i = np.argmax(g, axis=-1)
    interior = (i > 0) & (i < g.shape[-1] - 1)
    ic = np.clip(i, 1, g.shape[-1] - 2)
    gm, g0, gp = (np.take_along_axis(g, (ic + k)[..., None], -1)[..., 0] for k in (-1, 0, 1))
    den = gm - 2 * g0 + gp
    frac = np.where(den < 0, 0.5 * (gm - gp) / np.where(den < 0, den, -1.0), 0.0)
    off = d[:, :, None, 0] + (ic + 1 + np.clip(frac, -0.5, 0.5)) * step[:, :, None]  # (K, 4, A) px
    contrast = y.max(-1) - y.min(-1)
    good = interior & inside & (contrast >= min_contrast) & (g0 > 0)
    # robust line per edge: offset o(s) = a + b s along the edge (s centred), gradient-weighted, one outlier pass
    s_al = (fr - 0.5)[None, None, :] * L[..., None]  # (K, 4, A) px
    w = np.where(good, np.maximum(g0, 0.0), 0.0)
    a, b = _wls_line(s_al, off, w)
    res = np.abs(off - a[..., None] - b[..., None] * s_al)
    with warnings.catch_warnings():  # all-NaN rows (no good profile) are expected
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(np.where(good, res, np.nan), axis=-1)
    keep = good & (res <= np.maximum(0.2, 3.0 * np.nan_to_num(med, nan=0.0))[..., None])
    a, b = _wls_line(s_al, off, np.where(keep, w, 0.0))
    ok = keep.sum(-1) >= max(3, n_along // 3)
    # line: points p(s) = mid + s u + (a + b s) n  →  normal n − b u (normalised)
    nl = n - b[..., None] * u
    nl = nl / np.linalg.norm(nl, axis=-1, keepdims=True)
    h = np.einsum("kei,kei->ke", nl, mid + a[..., None] * n)
    return np.concatenate([nl, h[..., None]], -1), ok


_SHIFT = np.linspace(-0.5, 0.5, 17)  # px, model-pass search around the gradient-peak edge
_SIGMA = np.geomspace(0.45, 2.4, 7)  # px, blur of the edge profile


def _model_rss(y: np.ndarray, d: np.ndarray, q: np.ndarray, cell: np.ndarray, dd: np.ndarray, ss: np.ndarray,
               min_contrast: float) -> np.ndarray:
    """(E, G) residual sum of squares of the three-step model for candidate shifts dd and blurs ss (E, G).

    y (E, R, N) profiles, d (E, N) sample distances, q and cell (E,) widths; inf where the
    best amplitudes are unphysical (see :func:`_model_shift`).
    """
    R = y.shape[1]
    z = (d[:, None, :] - dd[..., None]) / ss[..., None]  # (E, G, N)
    inv = 1.0 / ss[..., None]
    f0, fq, fc = ndtr(z), ndtr(z - q[:, None, None] * inv), ndtr(z + cell[:, None, None] * inv)
    # shared terms b, a_w, a_q (basis 1, f0, fq) and one a_r per row (basis fc); least squares with the
    # a_r eliminated (Schur complement): a 3×3 system per candidate. A small ridge, as a transition
    # beyond the profile's reach (large markers) is a constant there.
    N = d.shape[-1]
    s0, sq, s00, s0q, sqq = f0.sum(-1), fq.sum(-1), (f0 * f0).sum(-1), (f0 * fq).sum(-1), (fq * fq).sum(-1)
    G3 = np.stack([np.stack([np.full_like(s0, N), s0, sq], -1), np.stack([s0, s00, s0q], -1),
                   np.stack([sq, s0q, sqq], -1)], -2)  # (E, G, 3, 3)
    cc = (fc * fc).sum(-1) * (1 + 1e-6) + 1e-12
    cross = np.stack([fc.sum(-1), (f0 * fc).sum(-1), (fq * fc).sum(-1)], -1)  # (E, G, 3)
    M3 = R * (G3 - cross[..., :, None] * cross[..., None, :] / cc[..., None, None])
    M3 += 1e-6 * np.einsum("...ii->...", M3)[..., None, None] / 3 * np.eye(3)
    ysum = y.sum(1)  # (E, N)
    b_rows = np.matmul(fc, y.transpose(0, 2, 1))  # (E, G, R)
    b_common = np.stack([np.broadcast_to(ysum.sum(-1)[:, None], s0.shape), np.matmul(f0, ysum[..., None])[..., 0],
                         np.matmul(fq, ysum[..., None])[..., 0]], -1)  # (E, G, 3)
    rhs3 = b_common - cross * (b_rows.sum(-1) / cc)[..., None]
    theta = np.linalg.solve(M3, rhs3[..., None])[..., 0]  # (E, G, 3)
    a_r = (b_rows - (cross * theta).sum(-1)[..., None]) / cc[..., None]  # (E, G, R)
    rss = (y * y).sum((1, 2))[:, None] - (theta * b_common).sum(-1) - (a_r * b_rows).sum(-1)
    aw = theta[..., 1]
    phys = (aw >= min_contrast) & (theta[..., 2] <= 0.25 * aw) & (a_r <= 0.25 * aw[..., None]).all(-1)
    return np.where(phys, rss, np.inf)


def _model_shift(
    img: np.ndarray, c: np.ndarray, cells_across: int, quiet_cells: float, n_along: int, n_across: int,
    trim: float, min_contrast: float, reach: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Outward shift of each edge of K quads from a blurred three-step model of its profiles.

    Model of row r of an edge (d = distance from the current edge, px, outwards; c, q the
    cell and quiet-zone widths across the edge)::

        I_r(d) = b + a_w Φ((d − δ)/σ) + a_q Φ((d − δ − q)/σ) + a_r Φ((d − δ + c)/σ)

    (black border → white quiet zone at δ, quiet zone → surroundings at δ + q, code cell →
    border at δ − c, one amplitude per row as the code cells vary along the edge). The
    amplitudes are linear (closed form for every candidate); σ comes from a coarse grid, δ
    from a fine grid at that σ and a parabola through the best δ and its neighbours.
    Physical signs are enforced: a_w ≥ ``min_contrast`` (dark inside), a_q and a_r not
    clearly positive (the quiet zone is the lightest part).

    Returns:
        delta (K, 4) px and ok (K, 4).
    """
    pr = _sample_profiles(img, c, cells_across, quiet_cells, n_along, n_across, trim, reach)
    y, d, q, cell = pr["y"], pr["d"], pr["q"], pr["cell"]
    K, _, R, N = y.shape
    E = K * 4
    y = y.reshape(E, R, N)
    d = d.reshape(E, N)
    q, cell = q.reshape(E), cell.reshape(E)
    e = np.arange(E)
    # stage 1: coarse shifts × all blurs; stage 2: fine shifts at each edge's best blur
    g1d, g1s = np.meshgrid(_SHIFT[::2], _SIGMA, indexing="ij")
    rss1 = _model_rss(y, d, q, cell, np.broadcast_to(g1d.ravel(), (E, g1d.size)),
                      np.broadcast_to(g1s.ravel(), (E, g1s.size)), min_contrast)
    sig = g1s.ravel()[np.argmin(rss1, axis=1)]  # (E,)
    rss = _model_rss(y, d, q, cell, np.broadcast_to(_SHIFT, (E, _SHIFT.size)),
                     np.broadcast_to(sig[:, None], (E, _SHIFT.size)), min_contrast)
    i0 = np.argmin(rss, axis=1)
    ic = np.clip(i0, 1, _SHIFT.size - 2)
    r_m, r_c, r_p = (rss[e, ic + k] for k in (-1, 0, 1))
    with np.errstate(invalid="ignore"):
        den = r_m - 2 * r_c + r_p
        ok_par = np.isfinite(den) & (den > 0)
        frac = np.where(ok_par, 0.5 * (r_m - r_p) / np.where(ok_par, den, 1.0), 0.0)
    delta = _SHIFT[ic] + np.clip(frac, -1, 1) * (_SHIFT[1] - _SHIFT[0])
    ok = np.isfinite(rss[e, i0]) & (i0 > 0) & (i0 < _SHIFT.size - 1) & pr["inside"].reshape(E, R).all(-1)
    return np.where(ok, delta, 0.0).reshape(K, 4), ok.reshape(K, 4)


def _wls_line(s: np.ndarray, o: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares o ≈ a + b s over the last axis; (a, b) with b = 0 where degenerate."""
    sw = w.sum(-1)
    ms = (w * s).sum(-1) / np.maximum(sw, 1e-12)
    mo = (w * o).sum(-1) / np.maximum(sw, 1e-12)
    sss = (w * (s - ms[..., None]) ** 2).sum(-1)
    sso = (w * (s - ms[..., None]) * (o - mo[..., None])).sum(-1)
    b = np.where(sss > 1e-9, sso / np.maximum(sss, 1e-12), 0.0)
    return mo - b * ms, b


def _intersect(lines: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Corners (k, 4, 2) of 4 lines (k, 4, 3) (corner e on lines e−1 and e) and (k,) well-posed."""
    prev, nxt = np.roll(lines, 1, axis=1), lines
    A = np.stack([prev[..., :2], nxt[..., :2]], -2)  # (k, 4, 2, 2)
    fine = np.abs(np.linalg.det(A)) > 1e-3
    rhs = np.stack([prev[..., 2], nxt[..., 2]], -1)
    new = np.linalg.solve(np.where(fine[..., None, None], A, np.eye(2)), rhs[..., None])[..., 0]
    return new, fine.all(1) & np.isfinite(new).all((1, 2))


def refine_corners_edges(
    gray: np.ndarray,
    corners_px: np.ndarray,
    *,
    cells_across: int = 6,
    quiet_cells: float = 0.5,
    n_along: int = 12,
    n_across: int = 16,
    trim: float = 0.18,
    iterations: int = 2,
    max_shift_px: float = 3.0,
    min_contrast: float = 8.0,
    model_pass: bool = True,
    reach_px: float = 4.0,
    return_ok: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Refine the corners of all K markers of one image from fitted edge lines.

    For each of the 4 outer edges of each marker's black border, ``n_along``
    intensity profiles of ``n_across`` samples are read across the edge
    (one ``cv2.remap`` for all markers and edges), avoiding the last ``trim`` of
    the edge at each corner; each profile gives a gradient-peak edge location
    (module docstring); a weighted line per edge through them
    (outlier profiles dropped) gives the edge, and adjacent edges intersect in
    the corners. ``iterations`` passes re-sample around the new lines; a last
    pass (``model_pass``) shifts each edge by a blurred three-step model fit of
    its profiles (quiet zone included).

    Why: OpenCV's sub-pixel corners of small blurred markers sit inside the square
    (0.4–0.9 px on 15–60 px markers); these corners are within ±0.1 px of unbiased
    and have a 2–4× smaller median error (experiments/results/corner_bias.md).

    Degenerate markers keep their input corners: an edge with too few good
    profiles (low contrast, edge outside the search range, samples off the image),
    a non-convex result, or a corner moved by more than ``max_shift_px``.

    Convention: OpenCV pixel coordinates (origin at the centre of the top-left
    pixel); corners TL, TR, BR, BL; straight edges in raw (distorted) pixels.

    Args:
        gray: (H, W) grey image (uint8 or float), full resolution.
        corners_px: (K, 4, 2) initial corners (e.g. OpenCV's), NaN rows pass through.
        cells_across: marker cells across the black border (4×4 dictionary: 6).
        quiet_cells: white margin around the printed border, in cells (at least this wide).
        n_along, n_across: profiles per edge, samples per profile.
        trim: fraction of each edge left out at each end.
        iterations: sampling passes.
        max_shift_px: largest accepted corner move (OpenCV's unrefined corners of blurred
            small markers are up to ~2.5 px off, experiments/corner_bias.py).
        min_contrast: smallest accepted white − black step (grey levels).
        model_pass: finish with a shift of each edge from a blurred-step model of its
            profiles that includes the quiet zone's outer edge (removes the gradient peak's
            inward pull on small markers).
        reach_px: profiles reach at most this far either side of the edge (keeps the
            sample spacing fine on large markers; covers the initial corners' error).
        return_ok: also return the (K,) bool mask of refined markers.

    Returns:
        float64 (K, 4, 2) corners (and the mask if ``return_ok``).
    """
    c0 = np.asarray(corners_px, np.float64)
    if c0.ndim != 3 or c0.shape[1:] != (4, 2):
        raise ShapeError(f"corners_px: expected shape (K, 4, 2), got {tuple(c0.shape)}")
    if np.ndim(gray) != 2:
        raise ShapeError(f"gray: expected shape (H, W), got {tuple(np.shape(gray))}")
    K = c0.shape[0]
    ok = np.isfinite(c0).all((1, 2))
    if K == 0 or not ok.any():
        return (c0.copy(), ok) if return_ok else c0.copy()
    img = np.asarray(gray, np.float32)
    idx = np.flatnonzero(ok)
    c = c0[idx]
    good = np.ones(len(idx), bool)
    for _ in range(max(int(iterations), 1)):
        lines, edge_ok = _fit_edges(img, c, cells_across, quiet_cells, n_along, n_across, trim, min_contrast,
                                    reach_px)
        new, fine = _intersect(lines)
        step_ok = edge_ok.all(1) & fine
        c = np.where(step_ok[:, None, None], new, c)
        good &= step_ok
    if model_pass:
        # an edge whose model fit is degenerate keeps its gradient-peak line (delta 0)
        delta, _ = _model_shift(img, c, cells_across, quiet_cells, n_along, n_across, trim, min_contrast, reach_px)
        pr_n = np.roll(c, -1, axis=1) - c
        u = pr_n / np.maximum(np.linalg.norm(pr_n, axis=-1, keepdims=True), 1e-9)
        n = np.stack([u[..., 1], -u[..., 0]], -1)
        mid = 0.5 * (c + np.roll(c, -1, axis=1))
        sgn = np.sign(np.einsum("kei,kei->ke", n, mid - c.mean(1, keepdims=True)))
        n = n * np.where(sgn == 0, 1.0, sgn)[..., None]
        lines = np.concatenate([n, (np.einsum("kei,kei->ke", n, mid) + delta)[..., None]], -1)
        new, fine = _intersect(lines)
        c = np.where(fine[:, None, None], new, c)
        good &= fine
    e1 = np.roll(c, -1, axis=1) - c
    e2 = np.roll(e1, -1, axis=1)
    cross = e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]
    convex = (cross > 0).all(1) | (cross < 0).all(1)
    moved = np.linalg.norm(c - c0[idx], axis=-1).max(1) <= max_shift_px
    good &= convex & moved
    out = c0.copy()
    out[idx] = np.where(good[:, None, None], c, c0[idx])
    ok[idx] = good
    return (out, ok) if return_ok else out
