"""Square-marker corners from fitted edge lines.

OpenCV's sub-pixel corner refiner (``cornerSubPix``, made for X-corners) places
the L-shaped corner of a blurred small marker inside the square, and on head-on
markers can wander several pixels along an edge (experiments/corner_bias.py).
The edges of the black border are better evidence: each of the four outer edges
is a long straight dark→light step. :func:`refine_corners_edges` reads intensity
profiles across the four edges of every marker at once (one bilinear sampling
pass, :class:`_Sampler`), locates the edge in each profile at the peak of the outward gradient (parabolic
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

Cost: the work is batched over all markers and edges (no loop over them); the
frame is never converted to float as a whole (only the part holding the
markers, or the samples gathered from the uint8 image); the model pass takes
its step functions from a table, solves its 3×3 systems in closed form and
searches the (shift, blur) grid partially (4 of the 7 blurs, more only while
the best is at the edge of those tried; two fine shifts): the full grid search's
optimum on all but about 1 in 5000 edges of rendered markers and hand video,
where the best fit per blur is not unimodal in the blur
(tests/video/test_corners.py, experiments/bench_corners.py).

Lens distortion bends long edges; each edge is fitted as one straight line in
raw (distorted) pixels, adequate for markers of up to a few dozen pixels (the
sagitta of a 60 px edge is far below the corner noise for action-camera
distortion).

Why one module: the sampler, the gradient-peak line fit and the blurred-step model
pass share one private layout of the profiles (K markers × 4 edges × A rows × N
samples, their geometry from :func:`_sample_profiles`) and are tuned together against
the same renders (experiments/corner_bias.py, experiments/bench_corners.py); split
apart, that layout would become an interface none of them needs.

Convention: pixel coordinates are OpenCV's (origin at the centre of the top-left
pixel, x right, y down); corners in ArUco order TL, TR, BR, BL (clockwise in the
image); the printed marker is black on a white quiet zone.

The shape checks here are inline, not :func:`tensorhand._checks.check_shape`:
detection worker processes must not import torch (see :mod:`.detect`).
"""

from __future__ import annotations

import functools
from typing import Sequence

import cv2
import numpy as np
from scipy.special import ndtr

from ..errors import ShapeError

__all__ = ["refine_corners_edges"]


class _Sampler:
    """Bilinear samples of one grey image at float positions, border replicated.

    The values are ``cv2.remap``'s (``INTER_LINEAR``, ``BORDER_REPLICATE``) on the image
    as float, without converting the whole frame (about 1 ms at 2560×1440, 5 ms at 5K):
    where a pass's sample points lie in a small part of the frame, that part (plus
    ``margin`` px for the later passes, whose points move little) is converted once and
    remapped; where they spread over the frame (markers all over a large frame), the
    four neighbours of each point are gathered from the image itself and interpolated
    as OpenCV does (:meth:`_gather`). Either way the samples are those of 69be1a2's
    ``cv2.remap`` of the whole float32 frame at float32 positions, bit for bit where
    OpenCV's remap uses fused multiply-adds (x86-64 with AVX2, as measured here).
    """

    margin = 8
    crop_px_per_point = 64  # crop when its area is at most this many px per sample point

    def __init__(self, gray: np.ndarray):
        self.gray = gray
        self.shape = gray.shape
        self.crop: tuple[int, int, int, int, np.ndarray] | None = None  # x0, y0, x1, y1 (inclusive), float32

    def __call__(self, x: np.ndarray, y: np.ndarray, which: np.ndarray | None = None) -> np.ndarray:
        """Samples (float64, the shape of ``x``) at pixel positions ``x``, ``y`` (float64, (P, Q)); ``which``
        (the image of each quad, :class:`_Images`) is ignored: there is one image."""
        g = self.gray
        H, W = g.shape
        # positions as float32, as a cv2.remap map
        x, y = x.astype(np.float32), y.astype(np.float32)
        bounds = (x.min(), x.max(), y.min(), y.max())
        if not np.isfinite(bounds).all():  # degenerate quads: their profiles are off the image anyway
            x, y = np.nan_to_num(x, nan=-1.0), np.nan_to_num(y, nan=-1.0)
            x, y = np.clip(x, -1.0, W), np.clip(y, -1.0, H)
            bounds = (x.min(), x.max(), y.min(), y.max())
        xlo, xhi = min(max(int(np.floor(bounds[0])), 0), W - 1), min(max(int(np.floor(bounds[1])) + 1, 0), W - 1)
        ylo, yhi = min(max(int(np.floor(bounds[2])), 0), H - 1), min(max(int(np.floor(bounds[3])) + 1, 0), H - 1)
        cr = self.crop
        if cr is None or not (cr[0] <= xlo and cr[1] <= ylo and xhi <= cr[2] and yhi <= cr[3]):
            m = self.margin
            x0, y0, x1, y1 = max(xlo - m, 0), max(ylo - m, 0), min(xhi + m, W - 1), min(yhi + m, H - 1)
            if (x1 - x0 + 1) * (y1 - y0 + 1) > self.crop_px_per_point * x.size and H > 1 and W > 1:
                return self._gather(x, y)
            cr = self.crop = (x0, y0, x1, y1, np.asarray(g[y0:y1 + 1, x0:x1 + 1], np.float32))
        # a crop edge is either the image's edge or beyond every point: replicating it is the image's value
        # (shifting a float32 position by the integer crop origin is exact)
        v = cv2.remap(cr[4], x - np.float32(cr[0]), y - np.float32(cr[1]), cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_REPLICATE)
        return v.astype(np.float64)

    def _gather(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """``cv2.remap``'s value at float32 positions, computed the way OpenCV computes it.

        The taps are clamped to the image (``BORDER_REPLICATE``) and the value is
        p + (q − p)·fy with p = a + (b − a)·fx, q = c + (d − c)·fx, each a fused multiply-add
        in float32 (emulated exactly in float64: the products are exact there); the same
        values as remapping the float image, so the corners do not depend on the path.
        """
        g = self.gray
        H, W = g.shape
        xf, yf = np.floor(x), np.floor(y)
        fx, fy = (x - xf).astype(np.float64), (y - yf).astype(np.float64)  # exact
        x0, y0 = xf.astype(np.intp), yf.astype(np.intp)
        xa, xb = np.clip(x0, 0, W - 1), np.clip(x0 + 1, 0, W - 1)
        ya, yb = np.clip(y0, 0, H - 1), np.clip(y0 + 1, 0, H - 1)
        s0, s1 = g.strides
        if s1 == g.itemsize and s0 >= W * s1 and s0 % s1 == 0:  # rows contiguous (a padded frame buffer too)
            row = s0 // s1
            flat = np.lib.stride_tricks.as_strided(g, shape=((H - 1) * row + W,), strides=(s1,), writeable=False)
            ra, rb = ya * row, yb * row
            a, b, c, d = flat[ra + xa], flat[ra + xb], flat[rb + xa], flat[rb + xb]
        else:
            a, b, c, d = g[ya, xa], g[ya, xb], g[yb, xa], g[yb, xb]
        a, b, c, d = (v.astype(np.float32) for v in (a, b, c, d))
        p = ((b - a).astype(np.float64) * fx + a).astype(np.float32)
        q = ((d - c).astype(np.float64) * fx + c).astype(np.float32)
        return ((q - p).astype(np.float64) * fy + p).astype(np.float32).astype(np.float64)


class _Images:
    """Bilinear samples of several grey images of one size (frames of one video), each quad from its own.

    One :class:`_Sampler` per image; a pass's rows (4 edges per quad) are split by image and
    each part sampled as :class:`_Sampler` samples it alone, so a quad's samples, and hence its
    corners, do not depend on which other quads or frames share the call.
    """

    def __init__(self, grays: "list[np.ndarray]"):
        self.samplers = [_Sampler(g) for g in grays]
        self.shape = grays[0].shape

    def __call__(self, x: np.ndarray, y: np.ndarray, which: np.ndarray | None = None) -> np.ndarray:
        """Samples at ``x``, ``y`` (float64, (4 K, Q): 4 edge rows per quad) of quad k's image ``which[k]`` (K,)."""
        if which is None or len(self.samplers) == 1:
            return self.samplers[0](x, y)
        rows = np.repeat(np.asarray(which, np.intp), 4)
        out = np.empty(x.shape, np.float64)
        for u in np.unique(rows):  # a handful of frames per call
            sel = rows == u
            out[sel] = self.samplers[u](x[sel], y[sel])
        return out


@functools.lru_cache(maxsize=8)
def _profile_grid(n_along: int, n_across: int, trim: float) -> tuple[np.ndarray, np.ndarray]:
    """(A,) fractions along an edge where profiles are read, (N,) fractions along a profile (read-only)."""
    fr = trim + (1 - 2 * trim) * (np.arange(n_along) + 0.5) / n_along
    t = np.arange(n_across) / (n_across - 1)
    fr.flags.writeable = t.flags.writeable = False
    return fr, t


_NEXT, _OPP2, _OPP3, _PREV = [1, 2, 3, 0], [2, 3, 0, 1], [3, 0, 1, 2], [3, 0, 1, 2]  # corner e+1, e+2, e+3, e−1


def _sample_profiles(
    sample: "_Sampler | _Images", c: np.ndarray, cells_across: int, quiet_cells: float, n_along: int, n_across: int,
    trim: float, reach: float, which: np.ndarray | None = None,
) -> dict:
    """Intensity profiles across the 4 edges of K quads (one bilinear sampling pass).

    Returns a dict of: ``y`` (K, 4, A, N) values, ``d`` (K, 4, N) signed distances from the
    edge (px, outwards), ``step`` (K, 4) sample spacing, ``inside`` (K, 4, A) profile on the
    image, ``n``/``u`` (K, 4, 2) outward normal / direction, ``mid`` (K, 4, 2) edge midpoint,
    ``L`` (K, 4) edge length, ``fr`` (A,) fractions along the edge, ``cell``/``q`` (K, 4) cell
    and quiet-zone widths across the edge (px). ``which`` (K,): each quad's image in an :class:`_Images`.
    """
    K = c.shape[0]
    H, W = sample.shape
    p1 = c[:, _NEXT]
    v = p1 - c
    vx, vy = v[..., 0], v[..., 1]
    L = np.sqrt(vx * vx + vy * vy)  # (K, 4)
    inv = 1.0 / np.maximum(L, 1e-9)
    ux, uy = vx * inv, vy * inv
    mid = 0.5 * (c + p1)
    rel = mid - c.mean(1, keepdims=True)
    sgn = np.where(uy * rel[..., 0] - ux * rel[..., 1] < 0, -1.0, 1.0)  # outward normal (u_y, −u_x) or its opposite
    nx, ny = uy * sgn, -ux * sgn
    # quad extent across each edge: distances of the two opposite corners from the edge line
    o2, o3 = c[:, _OPP2] - c, c[:, _OPP3] - c
    cell = 0.5 * (np.abs(o2[..., 0] * nx + o2[..., 1] * ny) + np.abs(o3[..., 0] * nx + o3[..., 1] * ny)) / cells_across
    q = quiet_cells * cell
    # profile: from inside the black border (short of the code cells) to the outer end of the quiet zone
    d_in, d_out = np.minimum(0.75 * cell, reach), np.minimum(q + 0.5, reach)
    fr, t = _profile_grid(n_along, n_across, trim)
    d = -d_in[..., None] + t * (d_in + d_out)[..., None]  # (K, 4, N) px along n
    bx, by = c[..., 0, None] + fr * vx[..., None], c[..., 1, None] + fr * vy[..., None]  # (K, 4, A) on the edge
    dx, dy = d * nx[..., None], d * ny[..., None]  # (K, 4, N)
    # a profile is on the image when both of its ends are (the samples lie on a segment)
    ex, ey = dx[..., ::n_across - 1], dy[..., ::n_across - 1]  # (K, 4, 2) offsets of the ends
    inside = ((bx + ex.min(-1, keepdims=True) >= 0) & (bx + ex.max(-1, keepdims=True) <= W - 1)
              & (by + ey.min(-1, keepdims=True) >= 0) & (by + ey.max(-1, keepdims=True) <= H - 1))  # (K, 4, A)
    px = (bx[..., None] + dx[:, :, None, :]).reshape(K * 4, n_along * n_across)
    py = (by[..., None] + dy[:, :, None, :]).reshape(K * 4, n_along * n_across)
    y = sample(px, py, which)
    n, u = np.stack([nx, ny], -1), np.stack([ux, uy], -1)
    return dict(y=y.reshape(K, 4, n_along, n_across), d=d, step=(d_in + d_out) / (n_across - 1),
                inside=inside, n=n, u=u, mid=mid, L=L, fr=fr, cell=cell, q=q)


def _fit_edges(
    sample: "_Sampler | _Images", c: np.ndarray, cells_across: int, quiet_cells: float, n_along: int,
    n_across: int, trim: float, min_contrast: float, reach: float, which: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One gradient-peak pass: edge lines of K quads.

    Returns:
        lines (K, 4, 3) as (n_x, n_y, h) with n·x = h (n unit, outwards) for edge e = corner e → e+1,
        and ok (K, 4) where the edge had enough good profiles.
    """
    pr = _sample_profiles(sample, c, cells_across, quiet_cells, n_along, n_across, trim, reach, which)
    y, d, step, inside, n, u, mid, L, fr = (pr[k] for k in ("y", "d", "step", "inside", "n", "u", "mid", "L", "fr"))
    # edge = peak of the outward (dark → light) gradient, parabola through the peak and its neighbours
    g = 0.5 * (y[..., 2:] - y[..., :-2])  # (K, 4, A, N−2) at samples 1 … N−2
    i = np.argmax(g, axis=-1)
    interior = (i > 0) & (i < g.shape[-1] - 1)
    ic = np.clip(i, 1, g.shape[-1] - 2)
    flat = (np.arange(ic.size) * g.shape[-1]).reshape(ic.shape) + ic
    gm, g0, gp = (g.reshape(-1).take(flat + k) for k in (-1, 0, 1))
    den = gm - 2 * g0 + gp
    frac = np.where(den < 0, 0.5 * (gm - gp) / np.where(den < 0, den, -1.0), 0.0)
    off = d[:, :, None, 0] + (ic + 1 + np.clip(frac, -0.5, 0.5)) * step[:, :, None]  # (K, 4, A) px
    yt = np.ascontiguousarray(y.reshape(-1, n_across).T)  # (N, K·4·A): fast reductions over the samples
    contrast = (yt.max(0) - yt.min(0)).reshape(ic.shape)
    good = interior & inside & (contrast >= min_contrast) & (g0 > 0)
    # robust line per edge: offset o(s) = a + b s along the edge (s centred), gradient-weighted, one outlier pass
    s_al = (fr - 0.5)[None, None, :] * L[..., None]  # (K, 4, A) px
    w = np.where(good, np.maximum(g0, 0.0), 0.0)
    a, b = _wls_line(s_al, off, w)
    res = np.abs(off - a[..., None] - b[..., None] * s_al)
    med = _masked_median(res, good)
    keep = good & (res <= np.maximum(0.2, 3.0 * med)[..., None])
    a, b = _wls_line(s_al, off, np.where(keep, w, 0.0))
    ok = keep.sum(-1) >= max(3, n_along // 3)
    # line: points p(s) = mid + s u + (a + b s) n  →  normal n − b u (normalised)
    nl = n - b[..., None] * u
    nl = nl / np.linalg.norm(nl, axis=-1, keepdims=True)
    h = np.einsum("kei,kei->ke", nl, mid + a[..., None] * n)
    return np.concatenate([nl, h[..., None]], -1), ok


def _masked_median(x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Median over the last axis of the entries where ``mask``; 0 where there are none."""
    A = x.shape[-1]
    srt = np.sort(np.where(mask, x, np.inf), axis=-1).reshape(-1)
    m = mask.sum(-1)
    row = np.arange(m.size).reshape(m.shape) * A
    lo, hi = srt.take(row + np.maximum((m - 1) // 2, 0)), srt.take(row + np.minimum(m // 2, A - 1))
    return np.where(m > 0, 0.5 * (lo + hi), 0.0)


_SHIFT = np.linspace(-0.5, 0.5, 17)  # px, model-pass search around the gradient-peak edge
_SIGMA = np.geomspace(0.45, 2.4, 7)  # px, blur of the edge profile
_BLUR_START = (1, 4)  # first and last index into _SIGMA of the blurs the model pass tries first (see _model_shift)
_PHI_SCALE, _PHI_ZMAX = 1024.0, 8.0  # Φ table: samples per unit z, range ±zmax (Φ(±8) is 0 / 1 to 1e-15)
_PHI_TABLE: list[np.ndarray] = []
_REMAP_MAX = 32000  # cv2.remap needs its images (maps included) narrower and lower than 32767


def _phi_table() -> np.ndarray:
    """(2, T) float32 Φ(z) at z = −zmax … zmax (two equal rows, for ``cv2.remap``'s bilinear lookup)."""
    if not _PHI_TABLE:
        z = np.arange(-_PHI_ZMAX * _PHI_SCALE, _PHI_ZMAX * _PHI_SCALE + 1) / _PHI_SCALE
        _PHI_TABLE.append(np.repeat(ndtr(z)[None].astype(np.float32), 2, 0))
    return _PHI_TABLE[0]


def _model_rss(y: np.ndarray, ysum: np.ndarray, yy: np.ndarray, d: np.ndarray, q: np.ndarray, cell: np.ndarray,
               dd: np.ndarray, ss: np.ndarray, min_contrast: float) -> np.ndarray:
    """(E, G) residual sum of squares of the three-step model for candidate shifts dd and blurs ss (E, G).

    y (E, R, N) profiles, ysum (E, N) their sum over the rows, yy (E, 1) their sum of squares,
    d (E, N) sample distances, q and cell (E,) widths; inf where the best amplitudes are
    unphysical (see :func:`_model_shift`).

    The three step functions Φ((d − δ + o)/σ), o ∈ {0, −q, c}, come from a table (one
    ``cv2.remap`` lookup with linear interpolation, |error| < 3e-7, ~6× faster than ``ndtr``),
    laid out (N, 3, E, G) so the sums over the samples run over the leading axis.
    """
    E, R, N = y.shape
    G = dd.shape[1]
    s = _PHI_SCALE / ss  # (E, G) table samples per px
    U = np.empty((N, 3, E, G), np.float32)  # table positions (z + zmax) × scale
    np.multiply(d.T[:, :, None].astype(np.float32) - (dd - _PHI_ZMAX * ss).astype(np.float32), s.astype(np.float32),
                out=U[:, 0])
    np.subtract(U[:, 0], (q[:, None] * s).astype(np.float32), out=U[:, 1])
    np.add(U[:, 0], (cell[:, None] * s).astype(np.float32), out=U[:, 2])
    Um = U.reshape(N * 3, E * G)  # few long rows: remap's cost is partly per row
    P = np.empty((N * 3, E * G), np.float64)
    zeros = np.zeros((N * 3, min(E * G, _REMAP_MAX)), np.float32)
    for j in range(0, E * G, _REMAP_MAX):  # remap wants images narrower than 2^15: one pass up to ~220 markers
        m = Um[:, j:j + _REMAP_MAX]
        P[:, j:j + _REMAP_MAX] = cv2.remap(_phi_table(), m, zeros[:, :m.shape[1]], cv2.INTER_LINEAR,
                                           borderMode=cv2.BORDER_REPLICATE)
    P = P.reshape(N, 3, E, G)
    f0, fq, fc = P[:, 0], P[:, 1], P[:, 2]  # (N, E, G)
    # shared terms b, a_w, a_q (basis 1, f0, fq) and one a_r per row (basis fc); least squares with the
    # a_r eliminated (Schur complement): a 3×3 system per candidate, solved in closed form. A small ridge,
    # as a transition beyond the profile's reach (large markers) is a constant there.
    s0, sq, sc = P.sum(0)  # (E, G)
    b0, bq, bsum = np.matmul(P.transpose(1, 2, 3, 0), ysum[None, :, :, None])[..., 0]  # f · Σ_r y_r, f = f0, fq, fc
    s00, s0q, sqq = (np.einsum("neg,neg->eg", a, b) for a, b in ((f0, f0), (f0, fq), (fq, fq)))
    s0c, sqc, scc = (np.einsum("neg,neg->eg", a, fc) for a in (f0, fq, fc))
    ic = 1.0 / (scc * (1 + 1e-6) + 1e-12)  # 1 / ‖fc‖²
    y_all = ysum.sum(-1)[:, None]  # (E, 1)
    b_rows = np.ascontiguousarray(np.matmul(y, fc.transpose(1, 0, 2)).transpose(1, 0, 2))  # (R, E, G): fc · y_r
    bsq, bmax = (b_rows * b_rows).sum(0), b_rows.max(0)
    # M3 = R (G3 − x xᵀ / ‖fc‖²) + ridge, G3 the Gram matrix of (1, f0, fq), x = (Σfc, f0·fc, fq·fc)
    m11, m12, m13 = R * (N - sc * sc * ic), R * (s0 - sc * s0c * ic), R * (sq - sc * sqc * ic)
    m22, m23, m33 = R * (s00 - s0c * s0c * ic), R * (s0q - s0c * sqc * ic), R * (sqq - sqc * sqc * ic)
    ridge = 1e-6 * (m11 + m22 + m33) / 3
    m11, m22, m33 = m11 + ridge, m22 + ridge, m33 + ridge
    t = bsum * ic
    r1, r2, r3 = y_all - sc * t, b0 - s0c * t, bq - sqc * t
    c11, c12, c13 = m22 * m33 - m23 * m23, m13 * m23 - m12 * m33, m12 * m23 - m13 * m22  # cofactors
    c22, c23, c33 = m11 * m33 - m13 * m13, m12 * m13 - m11 * m23, m11 * m22 - m12 * m12
    with np.errstate(divide="ignore", invalid="ignore"):
        idet = 1.0 / (m11 * c11 + m12 * c12 + m13 * c13)
        th_b = (c11 * r1 + c12 * r2 + c13 * r3) * idet
        a_w = (c12 * r1 + c22 * r2 + c23 * r3) * idet
        a_q = (c13 * r1 + c23 * r2 + c33 * r3) * idet
        xt = sc * th_b + s0c * a_w + sqc * a_q  # x · θ; a_r = (b_r − x·θ) / ‖fc‖²
        rss = yy - (th_b * y_all + a_w * b0 + a_q * bq) - (bsq - xt * bsum) * ic
        phys = (a_w >= min_contrast) & (a_q <= 0.25 * a_w) & ((bmax - xt) * ic <= 0.25 * a_w)
    return np.where(phys, rss, np.inf)


def _model_shift(
    sample: "_Sampler | _Images", c: np.ndarray, cells_across: int, quiet_cells: float, n_along: int,
    n_across: int, trim: float, min_contrast: float, reach: float, which: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Outward shift of each edge of K quads from a blurred three-step model of its profiles.

    Model of row r of an edge (d = distance from the current edge, px, outwards; c, q the
    cell and quiet-zone widths across the edge)::

        I_r(d) = b + a_w Φ((d − δ)/σ) + a_q Φ((d − δ − q)/σ) + a_r Φ((d − δ + c)/σ)

    (black border → white quiet zone at δ, quiet zone → surroundings at δ + q, code cell →
    border at δ − c, one amplitude per row as the code cells vary along the edge). The
    amplitudes are linear (closed form for every candidate); σ comes from a coarse grid
    (coarse δ × σ, more σ tried outwards while the best is at the edge of those tried), δ
    from the fine grid at that σ (the fine δ next to the best coarse one) and a parabola
    through the best δ and its neighbours.
    Physical signs are enforced: a_w ≥ ``min_contrast`` (dark inside), a_q and a_r not
    clearly positive (the quiet zone is the lightest part).

    Returns:
        delta (K, 4) px, ok (K, 4), and the edges' outward normals and midpoints (K, 4, 2).
    """
    pr = _sample_profiles(sample, c, cells_across, quiet_cells, n_along, n_across, trim, reach, which)
    y, d, q, cell = pr["y"], pr["d"], pr["q"], pr["cell"]
    K, _, R, N = y.shape
    E = K * 4
    y = y.reshape(E, R, N)
    d = d.reshape(E, N)
    q, cell = q.reshape(E), cell.reshape(E)
    ysum, yy = y.sum(1), (y * y).sum((1, 2))[:, None]
    e = np.arange(E)
    # stage 1: the coarse shifts (every other fine one) × the blurs _BLUR_START, then walking outwards: two
    # blurs are added beyond the best one while that is at the edge of the blurs tried (or while all tried are
    # unphysical). That is the best over all blurs where the best coarse fit per blur is unimodal in the blur;
    # it is not always (the physical-sign limits and the coarse shifts make bumps): starting from blurs 2–4,
    # 4 of 7692 edges of rendered markers and hand video took another optimum than the full search, from 1–4
    # one (for 9 % more model-pass time), from 0–6 (the full search) none.
    shifts1, n1, ns = _SHIFT[::2], _SHIFT[::2].size, _SIGMA.size
    rss1 = np.full((E, ns, n1), np.inf)  # (E, blur, coarse shift)
    lo, hi = np.full(E, _BLUR_START[0]), np.full(E, _BLUR_START[1])
    w = np.arange(lo[0], hi[0] + 1)
    rss1[:, w] = _model_rss(y, ysum, yy, d, q, cell, np.broadcast_to(np.tile(shifts1, w.size), (E, w.size * n1)),
                            np.broadcast_to(np.repeat(_SIGMA[w], n1), (E, w.size * n1)),
                            min_contrast).reshape(E, w.size, n1)
    while True:
        best = rss1.min(-1)  # (E, blur); inf where not tried or unphysical
        j = np.argmin(best, axis=1)
        none = ~np.isfinite(best[e, j])
        j = np.where(none, lo, j)
        up = np.where(none, hi < ns - 1, (j == hi) & (hi < ns - 1))
        down = ~up & (j == lo) & (lo > 0)
        sel = np.flatnonzero(up | down)
        if sel.size == 0:
            break
        # the next two blurs that way (one call fewer when the best blur is further out)
        k1 = np.where(up[sel], hi[sel] + 1, lo[sel] - 1)
        kk = np.stack([k1, np.clip(np.where(up[sel], k1 + 1, k1 - 1), 0, ns - 1)], 1)  # (S, 2)
        rss1[sel[:, None], kk] = _model_rss(
            y[sel], ysum[sel], yy[sel], d[sel], q[sel], cell[sel],
            np.broadcast_to(np.tile(shifts1, 2), (sel.size, 2 * n1)), np.repeat(_SIGMA[kk], n1, axis=1),
            min_contrast).reshape(sel.size, 2, n1)
        hi[sel], lo[sel] = np.maximum(hi[sel], kk.max(1)), np.minimum(lo[sel], kk.min(1))
    # all blurs unphysical: the first, as an argmin over all of them gives
    j = np.where(np.isfinite(rss1[e, j]).any(-1), j, 0)
    sig = _SIGMA[j]
    # stage 2: at each edge's best blur, the two fine shifts next to the best coarse one (the best fine
    # shift is one of those three unless a fine one elsewhere beats every coarse one), so that the parabola
    # below has all three points
    rss = np.full((E, _SHIFT.size), np.inf)
    rss[:, ::2] = rss1[e, j]
    nb = np.clip(2 * np.argmin(rss1[e, j], axis=1)[:, None] + [-1, 1], 0, _SHIFT.size - 1)  # (E, 2)
    rss[e[:, None], nb] = _model_rss(y, ysum, yy, d, q, cell, _SHIFT[nb], np.broadcast_to(sig[:, None], nb.shape),
                                     min_contrast)
    i0 = np.argmin(rss, axis=1)
    ic = np.clip(i0, 1, _SHIFT.size - 2)
    r_m, r_c, r_p = (rss[e, ic + k] for k in (-1, 0, 1))
    with np.errstate(invalid="ignore"):
        den = r_m - 2 * r_c + r_p
        ok_par = np.isfinite(den) & (den > 0)
        frac = np.where(ok_par, 0.5 * (r_m - r_p) / np.where(ok_par, den, 1.0), 0.0)
    delta = _SHIFT[ic] + np.clip(frac, -1, 1) * (_SHIFT[1] - _SHIFT[0])
    ok = np.isfinite(rss[e, i0]) & (i0 > 0) & (i0 < _SHIFT.size - 1) & pr["inside"].reshape(E, R).all(-1)
    return np.where(ok, delta, 0.0).reshape(K, 4), ok.reshape(K, 4), pr["n"], pr["mid"]


def _wls_line(s: np.ndarray, o: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares o ≈ a + b s over the last axis; (a, b) with b = 0 where degenerate."""
    ws = w * s
    sw, sws = w.sum(-1), ws.sum(-1)
    swo, swss, swso = (np.einsum("...a,...a->...", p, r) for p, r in ((w, o), (ws, s), (ws, o)))
    isw = 1.0 / np.maximum(sw, 1e-12)
    ms, mo = sws * isw, swo * isw
    sss, sso = swss - sws * ms, swso - ms * swo  # centred moments
    b = np.where(sss > 1e-9, sso / np.maximum(sss, 1e-12), 0.0)
    return mo - b * ms, b


def _intersect(lines: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Corners (k, 4, 2) of 4 lines (k, 4, 3) (corner e on lines e−1 and e) and (k,) well-posed."""
    a1, b1, h1 = np.moveaxis(lines[:, _PREV], -1, 0)
    a2, b2, h2 = np.moveaxis(lines, -1, 0)
    det = a1 * b2 - b1 * a2
    fine = np.abs(det) > 1e-3
    idet = 1.0 / np.where(fine, det, 1.0)
    new = np.stack([np.where(fine, (h1 * b2 - b1 * h2) * idet, h1), np.where(fine, (a1 * h2 - h1 * a2) * idet, h2)],
                   -1)
    return new, fine.all(1) & np.isfinite(new).all((1, 2))


def refine_corners_edges(
    gray: "np.ndarray | Sequence[np.ndarray]",
    corners_px: np.ndarray,
    *,
    image_index: np.ndarray | None = None,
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
    (one bilinear sampling pass for all markers and edges), avoiding the last ``trim`` of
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

    Several images in one call (``gray`` a sequence of same-size images, ``image_index`` the
    image of each quad): the per-call cost is mostly numpy's per-operation overhead, so the
    detection refines the markers of several frames at once (:class:`~tensorhand.video.tracking.MarkerTracker`).
    A quad's corners do not depend on the other quads or images of the call
    (tests/video/test_corners.py).

    Args:
        gray: (H, W) grey image (uint8 or float), full resolution; or a sequence of such
            images, all of one size.
        corners_px: (K, 4, 2) initial corners (e.g. OpenCV's), NaN rows pass through.
        image_index: (K,) int, which image of ``gray`` each quad is on (required with a sequence).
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
    K = c0.shape[0]
    many = not isinstance(gray, np.ndarray)
    grays = [np.asarray(g) for g in gray] if many else [gray]
    if not grays or any(np.ndim(g) != 2 or g.shape != grays[0].shape for g in grays):
        raise ShapeError(f"gray: expected an (H, W) image or a sequence of same-size ones, got shapes "
                         f"{[tuple(np.shape(g)) for g in grays]}")
    if many:
        if image_index is None:
            raise ShapeError("image_index: required when gray is a sequence of images")
        which_all = np.asarray(image_index, np.intp)
        if which_all.shape != (K,) or (K and (which_all.min() < 0 or which_all.max() >= len(grays))):
            raise ShapeError(f"image_index: expected ({K},) indices into {len(grays)} images, got "
                             f"shape {which_all.shape}")
    ok = np.isfinite(c0).all((1, 2))
    if K == 0 or not ok.any():
        return (c0.copy(), ok) if return_ok else c0.copy()
    sample = _Images(grays) if many else _Sampler(grays[0])
    idx = np.flatnonzero(ok)
    which = which_all[idx] if many else None
    c = c0[idx]
    good = np.ones(len(idx), bool)
    # a marker that failed a pass keeps its input corners, so later passes leave it out
    for _ in range(max(int(iterations), 1)):
        live = np.flatnonzero(good)
        if live.size == 0:
            break
        lines, edge_ok = _fit_edges(sample, c[live], cells_across, quiet_cells, n_along, n_across, trim, min_contrast,
                                    reach_px, None if which is None else which[live])
        new, fine = _intersect(lines)
        step_ok = edge_ok.all(1) & fine
        c[live[step_ok]] = new[step_ok]
        good[live] = step_ok
    live = np.flatnonzero(good)
    if model_pass and live.size:
        # an edge whose model fit is degenerate keeps its gradient-peak line (delta 0)
        delta, _, n, mid = _model_shift(sample, c[live], cells_across, quiet_cells, n_along, n_across, trim,
                                        min_contrast, reach_px, None if which is None else which[live])
        lines = np.concatenate([n, ((n * mid).sum(-1) + delta)[..., None]], -1)
        new, fine = _intersect(lines)
        c[live[fine]] = new[fine]
        good[live] = fine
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
