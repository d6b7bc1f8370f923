"""Planar pose of square markers: both IPPE solutions, batched (SPEC §4.2).

IPPE (Collins & Bartoli, "Infinitesimal Plane-based Pose Estimation", IJCV
2014) gives, for a planar target seen by a calibrated camera, the two
rotations that explain the homography's first-order behaviour at the target
centre; OpenCV's ``SOLVEPNP_IPPE_SQUARE`` is the square-marker case. This
module computes the same two solutions for every (frame, camera, marker)
entry at once, in closed form (no iteration, no per-entry Python), in float64.

Steps for each marker, from its four undistorted normalised corners:

1. homography H from the canonical square to the image (exact through the
   four corners; the square-to-quad projective map in closed form);
2. Jacobian J of H at the square centre and the centre's image v;
3. ``Rv``, the smallest rotation taking the optical axis to the ray through
   v; ``A = B⁻¹ J`` with ``B = [I | −v] Rv[:, :2]`` is a scaled 2×2 block of
   a rotation; its two completions to SO(3) are the two solutions;
4. the translation of each rotation by linear least squares over the four
   corners (closed form of the 3×3 normal equations).

Convention: marker frame and corner order of SPEC §2 — corners top-left,
top-right, bottom-right, bottom-left at (−s/2, s/2, 0), (s/2, s/2, 0),
(s/2, −s/2, 0), (−s/2, −s/2, 0); ``R`` maps marker to camera coordinates (its
columns are the marker axes in the camera frame), ``t`` is the marker centre
in the camera frame in mm. Solution order: ``u = 0`` has the lower
reprojection error (RMS over the 8 coordinates, in pixels of the undistorted
image — IPPE's own criterion, scaled by the focal length), ``u = 1`` the
other.

Why one module: the closed-form kernel (steps 1–4 above) and its batched drivers (cache-sized blocks of the
visible entries, the packed result :class:`PackedPoses`) are one computation, read in the order it runs; the
kernel alone is over half of it.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch

from ._checks import check_shape
from ._compile import CompiledOrEager
from .geometry.camera import UNDISTORT_ITERS, distort_normalized, undistort_components, undistort_to_normalized
from .geometry.square import SQUARE_CORNER_SIGNS, square_homography_components, square_object_points

__all__ = [
    "PoseSolutions",
    "PackedPoses",
    "ippe_square",
    "reprojection_rmse",
    "solve_marker_poses",
    "solve_visible_poses",
    "corners_visible",
]


@dataclass
class PoseSolutions:
    """Both planar-pose solutions of every entry.

    Attributes:
        R: (..., 2, 3, 3) marker→camera rotations, u = 0 best reprojection.
        t: (..., 2, 3) marker centres in camera coordinates (mm, at the size
            the poses were solved for).
        reproj_err: (..., 2) RMS reprojection error (px): over the 8 corner
            coordinates, between each solution's projection and the
            undistorted corners, in pixels of the undistorted image
            (normalised error × focal length; the distortion-free analogue
            of what ``cv2.solvePnPGeneric`` reports).
        visible: bool (...) entries with four finite corners; NaN elsewhere.
    """

    R: torch.Tensor
    t: torch.Tensor
    reproj_err: torch.Tensor
    visible: torch.Tensor

    def to(self, *args, **kwargs) -> "PoseSolutions":
        return PoseSolutions(self.R.to(*args, **kwargs), self.t.to(*args, **kwargs),
                             self.reproj_err.to(*args, **kwargs), self.visible.to(kwargs.get("device", self.visible.device)))


def corners_visible(corners_px: torch.Tensor) -> torch.Tensor:
    """Entries whose four corners are all finite.

    Args:
        corners_px: (..., 4, 2) pixel corners, NaN where not detected.

    Returns:
        bool (...). (Computed as "the sum of 0 × each coordinate is not NaN" — exact: 0 × x is 0 for finite
        x and NaN for ±inf and NaN — which is faster than ``isfinite(...).all(...)`` over the two small
        trailing axes; in blocks of 2¹⁸ entries, so that the temporaries stay cache-sized. Figures:
        docs/DESIGN.md, "Poses".)
    """
    check_shape(corners_px, "* 4 2", "corners_px")
    lead = corners_px.shape[:-2]
    x = corners_px.reshape(-1, 8)
    out = torch.empty(x.shape[0], dtype=torch.bool, device=x.device)
    step = 1 << 18
    for b0 in range(0, x.shape[0], step):  # blocks of entries (bounded temporaries), not a loop over frames
        out[b0 : b0 + step] = ~torch.isnan((x[b0 : b0 + step] * 0).sum(-1))
    return out.reshape(lead)


def _ippe_components(x: torch.Tensor, y: torch.Tensor, marker_size_mm: float):
    """IPPE-square on planar layout: x, y are the 4 corners' (n,) normalised coordinates (a (4, n) tensor or a
    sequence of four (n,) tensors — separate tensors let ``torch.compile`` fuse the whole kernel into one loop).

    Returns the two solutions as ``R = Rc ± Rs`` (each (3, 3, n) stacks of
    components) and their translations (2, 3, n), plus the per-entry moments
    needed for the reprojection error. Flat, contiguous (n,) arithmetic only.
    """
    hs = marker_size_mm / 2.0
    x0, x1, x2, x3 = x
    y0, y1, y2, y3 = y
    # homography canonical square -> image, on components
    h00, h01, h02, h10, h11, h12, h20, h21, _ = square_homography_components(x, y, hs)
    v0, v1 = h02, h12
    j00, j01 = h00 - h20 * v0, h01 - h21 * v0
    j10, j11 = h10 - h20 * v1, h11 - h21 * v1
    # Rv: the smallest rotation taking e3 to n = (v, 1)/|(v, 1)|; no singularity (nz > 0)
    sn = torch.rsqrt(v0 * v0 + v1 * v1 + 1.0)
    nx, ny, nz = v0 * sn, v1 * sn, sn
    q = 1.0 / (1.0 + nz)
    rv00, rv01, rv02 = 1.0 - nx * nx * q, -nx * ny * q, nx
    rv10, rv11, rv12 = rv01, 1.0 - ny * ny * q, ny
    rv20, rv21, rv22 = -nx, -ny, nz
    # B = [I | -v] Rv[:, :2];  A = B^-1 J
    b00, b01 = rv00 - v0 * rv20, rv01 - v0 * rv21
    b10, b11 = rv10 - v1 * rv20, rv11 - v1 * rv21
    bdet = b00 * b11 - b01 * b10
    a00 = (b11 * j00 - b01 * j10) / bdet
    a01 = (b11 * j01 - b01 * j11) / bdet
    a10 = (b00 * j10 - b10 * j00) / bdet
    a11 = (b00 * j11 - b10 * j01) / bdet
    # A / (largest singular value) is the top-left 2x2 block of a rotation
    fro = a00 * a00 + a01 * a01 + a10 * a10 + a11 * a11
    adet = a00 * a11 - a01 * a10
    inv_g = torch.rsqrt(0.5 * (fro + torch.sqrt(torch.clamp(fro * fro - 4.0 * adet * adet, min=0.0))))
    r00, r01, r10, r11 = a00 * inv_g, a01 * inv_g, a10 * inv_g, a11 * inv_g
    bb0 = torch.sqrt(torch.clamp(1.0 - r00 * r00 - r10 * r10, min=0.0))
    bb1 = torch.sqrt(torch.clamp(1.0 - r01 * r01 - r11 * r11, min=0.0))
    bb1 = torch.where(r00 * r01 + r10 * r11 > 0, -bb1, bb1)
    # completions R'(s) = [[r00, r01, s*c0], [r10, r11, s*c1], [s*bb0, s*bb1, c2]], s = +-1, and R = Rv R'
    c0 = r10 * bb1 - bb0 * r11
    c1 = bb0 * r01 - r00 * bb1
    c2 = r00 * r11 - r10 * r01
    rv = ((rv00, rv01, rv02), (rv10, rv11, rv12), (rv20, rv21, rv22))
    Rc = [[rv[i][0] * r00 + rv[i][1] * r10, rv[i][0] * r01 + rv[i][1] * r11, rv[i][2] * c2] for i in range(3)]
    Rs = [[rv[i][2] * bb0, rv[i][2] * bb1, rv[i][0] * c0 + rv[i][1] * c1] for i in range(3)]
    # translation: closed-form linear least squares over the corners, for both solutions
    ox = tuple(sx * hs for sx, _ in SQUARE_CORNER_SIGNS)
    oy = tuple(sy * hs for _, sy in SQUARE_CORNER_SIGNS)
    q2 = [x[i] * x[i] + y[i] * y[i] for i in range(4)]
    sux = sum(ox[i] * x[i] for i in range(4)); suy = sum(oy[i] * x[i] for i in range(4))
    svx = sum(ox[i] * y[i] for i in range(4)); svy = sum(oy[i] * y[i] for i in range(4))
    sqx = sum(ox[i] * q2[i] for i in range(4)); sqy = sum(oy[i] * q2[i] for i in range(4))
    su, sv = x0 + x1 + x2 + x3, y0 + y1 + y2 + y3
    spread = q2[0] + q2[1] + q2[2] + q2[3] - (su * su + sv * sv) / 4.0
    Rsol, tsol = [], []
    for sgn in (1.0, -1.0):
        R = [[Rc[i][j] + sgn * Rs[i][j] for j in range(3)] for i in range(3)]
        bx = R[2][0] * sux + R[2][1] * suy
        by = R[2][0] * svx + R[2][1] * svy
        bz = -(R[2][0] * sqx + R[2][1] * sqy) + R[0][0] * sux + R[0][1] * suy + R[1][0] * svx + R[1][1] * svy
        tz = (bz + (su * bx + sv * by) / 4.0) / spread
        Rsol.append(R)
        tsol.append(((bx + su * tz) / 4.0, (by + sv * tz) / 4.0, tz))
    return Rsol, tsol


def _reproj_components(R, t, x, y, fx, fy, marker_size_mm: float) -> torch.Tensor:
    """RMS error (px, undistorted image) of one solution: projections vs the 4 corners' (n,) normalised coords."""
    hs = marker_size_mm / 2.0
    e2 = 0.0
    for k, (sx, sy) in enumerate(SQUARE_CORNER_SIGNS):
        ox, oy = sx * hs, sy * hs
        px = R[0][0] * ox + R[0][1] * oy + t[0]
        py = R[1][0] * ox + R[1][1] * oy + t[1]
        pz = R[2][0] * ox + R[2][1] * oy + t[2]
        e2 = e2 + ((px / pz - x[k]) * fx) ** 2 + ((py / pz - y[k]) * fy) ** 2
    return torch.sqrt(e2 / 8.0)


def _stack_solutions(Rsol, tsol) -> tuple[torch.Tensor, torch.Tensor]:
    R = torch.stack([Rsol[u][i][j] for u in range(2) for i in range(3) for j in range(3)], -1)
    t = torch.stack([tsol[u][i] for u in range(2) for i in range(3)], -1)
    return R.reshape(-1, 2, 3, 3), t.reshape(-1, 2, 3)


def ippe_square(xy: torch.Tensor, marker_size_mm: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Both IPPE solutions for square markers, unsorted.

    Args:
        xy: (N, 4, 2) undistorted normalised corners, SPEC §2 order.
        marker_size_mm: side of the marker (sets the translation's scale).

    Returns:
        R: (N, 2, 3, 3) marker→camera rotations (the two completions of the
        homography's Jacobian; the solution order is not by error here).
        t: (N, 2, 3) translations (mm).

    Entries with non-finite corners give NaN. Differentiable (float64
    gradcheck) away from the fronto-parallel point where both solutions meet.
    """
    check_shape(xy, "N 4 2", "xy")
    p = xy.permute(2, 1, 0)  # (2, 4, N)
    Rsol, tsol = _ippe_components(p[0].unbind(0), p[1].unbind(0), marker_size_mm)
    return _stack_solutions(Rsol, tsol)


def reprojection_rmse(
    R: torch.Tensor, t: torch.Tensor, corners_px: torch.Tensor, K: torch.Tensor, dist: torch.Tensor, marker_size_mm: float
) -> torch.Tensor:
    """RMS reprojection error (px) of poses, distortion included.

    Args:
        R: (N, U, 3, 3), t: (N, U, 3) poses (U solutions per entry).
        corners_px: (N, 4, 2) detected (distorted) corners.
        K: (N, 3, 3), dist: (N, D) camera of each entry.
        marker_size_mm: marker side.

    Returns:
        (N, U): ``sqrt(sum of squared coordinate errors / 8)`` — the figure
        ``cv2.solvePnPGeneric`` returns.
    """
    s = check_shape(R, "N U 3 3", "R")
    check_shape(t, "N U 3", "t", s)
    check_shape(corners_px, "N 4 2", "corners_px", s)
    N, U = s["N"], s["U"]
    obj = square_object_points(marker_size_mm, R.dtype, R.device)
    Pc = torch.einsum("nuab,kb->nuka", R, obj) + t[:, :, None, :]  # (N, U, 4, 3)
    xy = (Pc[..., :2] / Pc[..., 2:3]).reshape(N, U * 4, 2)
    px = distort_normalized(xy, K, dist).reshape(N, U, 4, 2)
    d2 = ((px - corners_px[:, None]) ** 2).sum((-1, -2))
    return torch.sqrt(d2 / 8.0)


def _sorted_solutions(x, y, fx, fy, marker_size_mm: float) -> torch.Tensor:
    """Both solutions of n entries from the 4 corners' (n,) undistorted normalised coordinates x, y, sorted by
    error: (n, 34) rows ``[R_0 (9, row-major), R_1 (9), t_0 (3), t_1 (3), err_0, err_1, x_0, y_0, …, x_3, y_3]``
    (the undistorted corners are kept: the fused method reprojects them without undistorting again)."""
    Rsol, tsol = _ippe_components(x, y, marker_size_mm)
    e0 = _reproj_components(Rsol[0], tsol[0], x, y, fx, fy, marker_size_mm)
    e1 = _reproj_components(Rsol[1], tsol[1], x, y, fx, fy, marker_size_mm)
    swap = e1 < e0  # elementwise selects only: the whole chain stays one loop under torch.compile
    out = [torch.where(swap, Rsol[1 - u][i][j], Rsol[u][i][j]) for u in range(2) for i in range(3) for j in range(3)]
    out += [torch.where(swap, tsol[1 - u][i], tsol[u][i]) for u in range(2) for i in range(3)]
    out += [torch.where(swap, e1, e0), torch.where(swap, e0, e1)]
    out += [c for k in range(4) for c in (x[k], y[k])]
    return torch.stack(out, -1)


def _solve_block(px: torch.Tensor, cp: torch.Tensor, marker_size_mm: float) -> torch.Tensor:
    """Poses of n entries of 5-coefficient cameras, sorted by error (the compiled pose kernel).

    Args:
        px: (8, n) float64 pixel corners, rows x₀, y₀, …, x₃, y₃ (SPEC §2 order).
        cp: (9, n) float64 each entry's camera: fx, fy, cx, cy, k1, k2, p1, p2, k3.

    Returns:
        (n, 34) as :func:`_sorted_solutions`.

    Only contiguous (n,) rows in, only elementwise arithmetic: under ``torch.compile`` (with a large
    ``max_fusion_size``) this is one loop with every intermediate in registers, unlike (n, 4, 2) corners with
    the camera parameters gathered inside the kernel (indirect loads), which inductor's default
    ``max_fusion_size`` of 64 also splits into many loops with their intermediates in memory (the measured
    difference: docs/DESIGN.md, "Poses").
    """
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = cp.unbind(0)
    und = [undistort_components((px[2 * k] - cx) / fx, (px[2 * k + 1] - cy) / fy, k1, k2, p1, p2, k3)
           for k in range(4)]
    return _sorted_solutions([u[0] for u in und], [u[1] for u in und], fx, fy, marker_size_mm)


def _solve_block_general(c: torch.Tensor, cam: torch.Tensor, K: torch.Tensor, dist: torch.Tensor,
                         marker_size_mm: float, num_iters: int) -> torch.Tensor:
    """Poses of n entries (n, 4, 2) px seen by cameras ``cam`` (n,) of any OpenCV distortion model (fixed-point
    undistortion), sorted by error: (n, 34) as :func:`_sorted_solutions`."""
    xy = undistort_to_normalized(c, K[cam], dist[cam], num_iters=num_iters)
    return _sorted_solutions(xy[..., 0].unbind(1), xy[..., 1].unbind(1), K[cam, 0, 0], K[cam, 1, 1],
                             marker_size_mm)


# static block shape; one fused loop needs more nodes than inductor's default max_fusion_size (64) allows
_POSE_KERNEL = CompiledOrEager(_solve_block, "the pose kernel", dynamic=False, options={"max_fusion_size": 4096})
_POSE_KERNEL_GENERAL = CompiledOrEager(_solve_block_general, "the pose kernel", dynamic=False)


@dataclass
class PackedPoses:
    """Both planar-pose solutions of the *visible* entries only, in linear order.

    A session's dense (F, C, M, 2, …) float64 tables are more than half NaN
    (entries not seen) and cost more to allocate and scatter into than the
    poses cost to solve; the engine keeps this form and gathers from it.

    Attributes:
        index: int64 (n,) ascending linear indices ``(f·C + c)·M + m`` of the
            visible entries.
        R: (n, 2, 3, 3) marker→camera rotations, u = 0 best reprojection.
        t: (n, 2, 3) marker centres in camera coordinates (mm).
        reproj_err: (n, 2) RMS reprojection error (px), as :class:`PoseSolutions`.
        visible: bool (F, C, M), ``visible.reshape(-1).nonzero() == index``.
        xy: (n, 4, 2) float32 undistorted normalised corners (SPEC §2 order) the
            poses were solved from, or None: kept so that the fused method
            reprojects them without undistorting again (float32: 1e-4 px at
            f = 2,000 px, far below corner noise; 32 B per entry).

    From :func:`solve_visible_poses`, R, t and reproj_err are views of one
    (n, 26) float64 buffer (one row per entry).
    """

    index: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    reproj_err: torch.Tensor
    visible: torch.Tensor
    xy: torch.Tensor | None = None

    def slots(self, f0: int = 0, f1: int | None = None) -> torch.Tensor:
        """int64 (f1 − f0, C, M): the entries' rows in the packed tensors for frames f0…f1−1, −1 where not visible.

        (Per chunk of frames this stays cache-sized, unlike one whole-session table: docs/DESIGN.md, "Poses".)
        """
        F, C, M = self.visible.shape
        f1 = F if f1 is None else f1
        v = self.visible[f0:f1].reshape(-1)
        first = torch.searchsorted(self.index, torch.tensor([f0 * C * M], device=self.index.device))  # rows before
        return torch.where(v, v.cumsum(0) - 1 + first, -1).reshape(-1, C, M)

    def dense(self) -> PoseSolutions:
        """The dense :class:`PoseSolutions` (F, C, M, 2, …), NaN where not visible."""
        F, C, M = self.visible.shape
        out = []
        for x in (self.R, self.t, self.reproj_err):
            d = torch.full((F * C * M,) + tuple(x.shape[1:]), float("nan"), dtype=x.dtype, device=x.device)
            d.index_copy_(0, self.index, x)
            out.append(d.reshape((F, C, M) + tuple(x.shape[1:])))
        return PoseSolutions(out[0], out[1], out[2], self.visible)


def solve_visible_poses(
    corners_px: torch.Tensor,
    K: torch.Tensor,
    dist: torch.Tensor,
    marker_size_mm: float,
    num_iters: int = UNDISTORT_ITERS,
    block: int | None = None,
    compile: bool = False,
    visible: torch.Tensor | None = None,
    progress: bool = False,
) -> PackedPoses:
    """Both planar-pose solutions of every visible (frame, camera, marker) entry, packed.

    Args and conventions as :func:`solve_marker_poses`; ``progress`` shows a
    tqdm bar over the blocks.

    Returns:
        :class:`PackedPoses` (float64), u = 0 the lower reprojection error.
    """
    s = check_shape(corners_px, "F C M 4 2", "corners_px")
    check_shape(K, "C 3 3", "K", s)
    check_shape(dist, "C D", "dist", s)
    C, M = s["C"], s["M"]
    dev = corners_px.device
    dt = torch.float64
    K = K.to(device=dev, dtype=dt)
    dist = dist.to(device=dev, dtype=dt)
    visible = corners_visible(corners_px) if visible is None else visible
    flat = visible.reshape(-1).nonzero()[:, 0]  # linear indices of the visible entries
    n = flat.numel()
    data = torch.empty((n, 26), dtype=dt, device=dev)  # one row per entry: R_0, R_1, t_0, t_1, err_0, err_1
    xy = torch.empty((n, 8), dtype=torch.float32, device=dev)  # undistorted normalised corners
    block = block or (8192 if dev.type == "cpu" else 1 << 21)
    general = dist.shape[1] > 5 and bool((dist[:, 5:] != 0).any())  # rational / thin-prism / tilted models
    if not general:
        d5 = torch.nn.functional.pad(dist, (0, max(0, 5 - dist.shape[1])))[:, :5]
        cams_p = torch.cat([K[:, 0, 0, None], K[:, 1, 1, None], K[:, 0, 2, None], K[:, 1, 2, None], d5], 1).T  # (9, C)
    starts = range(0, n, block)
    if progress:
        from tqdm.auto import tqdm
        starts = tqdm(starts, desc="poses", unit="block")
    corners = corners_px.reshape(-1, 8)
    # eager CPU blocks: hundreds of small ops per block, too small to gain from threads; with several torch threads
    # on a busy machine each op's OpenMP barrier can stall for milliseconds (measured: 7x slower on 2 loaded cores)
    with _one_thread(dev.type == "cpu" and not compile):
        for b0 in starts:  # cache-sized blocks of entries: the elementwise chain stays in cache
            idx = flat[b0 : b0 + block]
            m = idx.shape[0]
            if compile and m < block:  # one static shape for the compiled kernel: pad with copies of an entry
                idx = torch.cat([idx, idx[:1].expand(block - m)])
            cam = (idx // M) % C
            if general:
                out = (_POSE_KERNEL_GENERAL if compile else _solve_block_general)(
                    corners.index_select(0, idx).to(dt).view(-1, 4, 2), cam, K, dist, marker_size_mm, num_iters)
            else:  # the block's corners and camera parameters as contiguous float64 rows
                px = corners.index_select(0, idx).T.to(dt, memory_format=torch.contiguous_format)
                out = (_POSE_KERNEL if compile else _solve_block)(px, cams_p[:, cam], marker_size_mm)
            data[b0 : b0 + m] = out[:m, :26]
            xy[b0 : b0 + m] = out[:m, 26:]
    return PackedPoses(flat, data[:, :18].view(n, 2, 3, 3), data[:, 18:24].view(n, 2, 3), data[:, 24:], visible,
                       xy.view(n, 4, 2))


def solve_marker_poses(
    corners_px: torch.Tensor,
    K: torch.Tensor,
    dist: torch.Tensor,
    marker_size_mm: float,
    num_iters: int = UNDISTORT_ITERS,
    block: int | None = None,
    compile: bool = False,
    visible: torch.Tensor | None = None,
) -> PoseSolutions:
    """Both planar-pose solutions of every (frame, camera, marker) entry.

    Args:
        corners_px: (F, C, M, 4, 2) raw distorted pixel corners, NaN where not
            detected.
        K: (C, 3, 3) camera matrices.
        dist: (C, D) OpenCV distortion coefficients.
        marker_size_mm: nominal marker side s0 (translations scale with it).
        num_iters: fixed-point iterations for distortion models with more
            than 5 coefficients (5-coefficient models use Newton steps).
        block: entries per block. The arithmetic runs block by block so that
            its temporaries stay cache-sized (on the CPU, one pass over
            millions of entries is several times slower, dominated by
            allocating and faulting in fresh memory for every operation).
            Default: 8192 on the CPU (each operation then stays below torch's
            parallel grain size and in cache), 2**21 on accelerators.
        compile: run the per-block arithmetic through ``torch.compile``
            (fused kernels; faster on the CPU after a one-off compilation,
            cached on disk by torch: docs/DESIGN.md, "Poses"). Falls back to
            eager with a warning if compilation is not possible.
        visible: optional bool (F, C, M) = :func:`corners_visible` of the
            corners, when the caller has it already.

    Returns:
        PoseSolutions with R (F, C, M, 2, 3, 3), t (F, C, M, 2, 3),
        reproj_err (F, C, M, 2), visible (F, C, M); float64; sorted so that
        u = 0 has the lower reprojection error; NaN where not visible.
        (:func:`solve_visible_poses` gives the same without the NaN entries.)

    Examples:
        A 10 mm marker 200 mm in front of a distortion-free camera, facing it:

        >>> import torch
        >>> K = torch.tensor([[[1000.0, 0, 640], [0, 1000.0, 360], [0, 0, 1]]], dtype=torch.float64)
        >>> dist = torch.zeros(1, 5, dtype=torch.float64)
        >>> px = torch.tensor([[615.0, 385], [665, 385], [665, 335], [615, 335]], dtype=torch.float64)
        >>> sol = solve_marker_poses(px.reshape(1, 1, 1, 4, 2), K, dist, marker_size_mm=10.0)
        >>> [round(v, 6) + 0.0 for v in sol.t[0, 0, 0, 0].tolist()], bool(sol.visible.all())
        ([0.0, 0.0, 200.0], True)
        >>> bool(torch.allclose(sol.R[0, 0, 0, 0], torch.eye(3, dtype=torch.float64), atol=1e-9))
        True
    """
    return solve_visible_poses(corners_px, K, dist, marker_size_mm, num_iters, block, compile, visible).dense()


@contextlib.contextmanager
def _one_thread(enabled: bool):
    """Run the block with one torch CPU thread (restored afterwards)."""
    n = torch.get_num_threads()
    if not enabled or n == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)
