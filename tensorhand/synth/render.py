"""Render synthetic camera images and videos of ArUco markers and boards.

The renderer draws planar textured quads (ArUco markers, a ChArUco board, a
checkerboard) into an ideal pinhole image by warping each texture with its
homography, then applies lens distortion with ``cv2.remap`` through a per-camera
map computed once (for every distorted output pixel, its undistorted source
pixel, from ``cv2.undistortPoints`` iterated to convergence), then blur and noise. Poses come in as
plain arrays, so they can come from :mod:`tensorhand.synth` or anywhere else.

Convention: poses are object→camera, ``p_cam = R @ p_obj + t`` in mm, OpenCV
camera frame (x right, y down, z forward). A marker's frame is SPEC §2
(origin at the centre, x right, y up, z out of the printed face; corners TL,
TR, BR, BL at (−s/2, s/2), (s/2, s/2), (s/2, −s/2), (−s/2, −s/2)). A board's
frame is OpenCV's (origin top-left, x right, y down, z into the board). Pixel
coordinates are OpenCV's (origin at the centre of the top-left pixel).
Truth corners of a rendered marker are ``cv2.projectPoints`` of its 3-D corners
with the same K and distortion: exactly the forward model the remap inverts.
The files a rendered session is written to (a clap soundtrack, H.264 MP4s) are
:mod:`tensorhand.synth.media_files` (:func:`write_video`, :func:`clap_audio`, re-exported here).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from ..board import BoardSpec, aruco_dictionary
from ..errors import InputError
from .media_files import clap_audio, write_video

__all__ = [
    "RenderCamera", "DistortionMap", "Texture", "marker_texture", "board_texture", "checkerboard_texture",
    "skin_texture",
    "marker_quad", "board_quad", "render_view", "marker_corners_3d", "project_truth", "write_video",
    "clap_audio", "checkerboard_poses", "board_poses_for_camera",
]

#: Quiet zone (white margin) around a printed marker, in marker cells (a 4×4
#: marker has 6 cells across including its black border).
QUIET_CELLS = 0.5


@dataclass
class RenderCamera:
    """A camera to render: OpenCV K, distortion, image size (px)."""

    name: str
    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)


@dataclass
class DistortionMap:
    """Where each distorted output pixel comes from in the ideal (undistorted) canvas.

    Attributes:
        map_x, map_y: float32 (H, W) source coordinates in the ideal canvas.
        K_ideal: (3, 3) pinhole matrix of the ideal canvas (K with the principal
            point moved by the margin).
        ideal_size: (width, height) of the ideal canvas (px).
    """

    map_x: np.ndarray
    map_y: np.ndarray
    K_ideal: np.ndarray
    ideal_size: tuple[int, int]

    @classmethod
    def for_camera(cls, cam: RenderCamera, max_margin: float = 0.5) -> "DistortionMap":
        """Compute the map once per camera (``cv2.undistortPoints`` on the pixel grid)."""
        W, H = cam.width, cam.height
        xs, ys = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        pts = np.stack([xs.ravel(), ys.ravel()], -1).reshape(-1, 1, 2)
        if np.any(cam.dist != 0):
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-9)
            und = cv2.undistortPoints(pts, cam.K, cam.dist, R=None, P=cam.K, criteria=crit).reshape(H, W, 2)
        else:
            und = pts.reshape(H, W, 2)
        mx = float(np.clip(-und[..., 0].min() + 2, 0, max_margin * W))
        my = float(np.clip(-und[..., 1].min() + 2, 0, max_margin * H))
        ex = float(np.clip(und[..., 0].max() - (W - 1) + 2, 0, max_margin * W))
        ey = float(np.clip(und[..., 1].max() - (H - 1) + 2, 0, max_margin * H))
        mx, my = np.ceil(mx), np.ceil(my)
        K_ideal = cam.K.copy()
        K_ideal[0, 2] += mx
        K_ideal[1, 2] += my
        size = (int(W + mx + np.ceil(ex)), int(H + my + np.ceil(ey)))
        return cls((und[..., 0] + mx).astype(np.float32), (und[..., 1] + my).astype(np.float32), K_ideal, size)


@dataclass
class Texture:
    """A texture pyramid of one planar object (grey levels in [0, 1]).

    Attributes:
        levels: images, finest last, each with the same physical extent.
        extent_mm: (width, height) of the texture's outer quad in its object's units (mm).
    """

    levels: list[np.ndarray]
    extent_mm: tuple[float, float]

    def pick(self, side_px: float) -> np.ndarray:
        """The coarsest level at least as fine as ``side_px`` pixels across (avoids aliasing)."""
        for lvl in self.levels:
            if max(lvl.shape) >= side_px:
                return lvl
        return self.levels[-1]


def marker_texture(marker_id: int, dictionary: str = "DICT_4X4_50", quiet_cells: float = QUIET_CELLS) -> Texture:
    """An ArUco marker with a white quiet zone of ``quiet_cells`` cells; extent in marker sides."""
    d = aruco_dictionary(dictionary)
    bits = d.markerSize + 2
    levels = []
    for cell in (2, 4, 8, 16, 32):
        m = cv2.aruco.generateImageMarker(d, int(marker_id), bits * cell, borderBits=1)
        q = int(round(quiet_cells * cell))
        m = cv2.copyMakeBorder(m, q, q, q, q, cv2.BORDER_CONSTANT, value=255)
        levels.append(m.astype(np.float32) / 255.0)
    k = (bits + 2 * quiet_cells) / bits
    return Texture(levels, (k, k))  # in units of the marker side


def skin_texture(level: float, scale: float, rng: np.random.Generator, mottle: float = 0.04,
                 size_px: int = 64) -> Texture:
    """A patch of skin under a printed marker: grey ``level`` (darker than paper) with mild mottling.

    The patch is square, ``scale`` marker sides across (``marker_quad`` with this texture gives its quad),
    centred on the marker; drawn below the markers (``render_view(..., layer=...)``).
    """
    img = np.full((size_px, size_px), level, np.float32)
    small = rng.standard_normal((8, 8)).astype(np.float32)
    img += mottle * cv2.resize(small, (size_px, size_px), interpolation=cv2.INTER_CUBIC)
    img = np.clip(img, 0.0, 1.0)
    levels = [cv2.resize(img, (s, s), interpolation=cv2.INTER_AREA) for s in (8, 16, 32)] + [img]
    return Texture(levels, (float(scale), float(scale)))


def board_texture(board: BoardSpec, margin_squares: float = 0.5) -> Texture:
    """A ChArUco board image (``BoardSpec.cv_board().generateImage``) with a white margin; extent in mm."""
    cb = board.cv_board()
    W_mm, H_mm = board.squares_x * board.square_mm, board.squares_y * board.square_mm
    mg = margin_squares * board.square_mm
    levels = []
    for ppmm in (1, 2, 4, 8, 16):
        w, h = int(round(W_mm * ppmm)), int(round(H_mm * ppmm))
        img = cb.generateImage((w, h), marginSize=0, borderBits=1)
        m = int(round(mg * ppmm))
        img = cv2.copyMakeBorder(img, m, m, m, m, cv2.BORDER_CONSTANT, value=255)
        levels.append(img.astype(np.float32) / 255.0)
    return Texture(levels, (W_mm + 2 * mg, H_mm + 2 * mg))


def checkerboard_texture(inner: tuple[int, int], square_mm: float, margin_squares: float = 1.0) -> Texture:
    """A plain chessboard with ``inner = (cols, rows)`` inner corners; extent in mm."""
    nx, ny = inner[0] + 1, inner[1] + 1
    levels = []
    for px in (2, 4, 8, 16, 32):
        pat = (np.indices((ny, nx)).sum(0) % 2 == 0).astype(np.float32)
        img = np.kron(pat, np.ones((px, px), np.float32))
        m = int(round(margin_squares * px))
        img = cv2.copyMakeBorder(1.0 - img, m, m, m, m, cv2.BORDER_CONSTANT, value=1.0)
        levels.append(img)
    mg = margin_squares * square_mm
    return Texture(levels, (nx * square_mm + 2 * mg, ny * square_mm + 2 * mg))


def marker_corners_3d(R: np.ndarray, t: np.ndarray, size_mm: float | np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Camera-frame corners of square markers (TL, TR, BR, BL of SPEC §2).

    Args:
        R: (N, 3, 3) marker→camera rotations.
        t: (N, 3) marker centres in the camera (mm).
        size_mm: marker side (scalar or (N,)).
        scale: multiply the square by this (``> 1`` gives the quiet-zone quad).

    Returns:
        (N, 4, 3) corners in camera coordinates (mm).
    """
    R = np.asarray(R, np.float64).reshape(-1, 3, 3)
    t = np.asarray(t, np.float64).reshape(-1, 3)
    h = 0.5 * np.asarray(size_mm, np.float64).reshape(-1, 1, 1) * scale
    sq = np.array([[-1, 1, 0], [1, 1, 0], [1, -1, 0], [-1, -1, 0]], np.float64)
    return np.einsum("nij,nkj->nki", R, sq[None] * h) + t[:, None, :]


def marker_quad(R: np.ndarray, t: np.ndarray, size_mm: float, tex: Texture) -> np.ndarray:
    """(N, 4, 3) camera-frame outer quad of marker textures (quiet zone included)."""
    return marker_corners_3d(R, t, size_mm, scale=tex.extent_mm[0])


def board_quad(R: np.ndarray, t: np.ndarray, tex: Texture, board: BoardSpec) -> np.ndarray:
    """(N, 4, 3) camera-frame outer quad of a board texture, board frame = OpenCV's."""
    R = np.asarray(R, np.float64).reshape(-1, 3, 3)
    t = np.asarray(t, np.float64).reshape(-1, 3)
    W_mm, H_mm = board.squares_x * board.square_mm, board.squares_y * board.square_mm
    mx, my = (tex.extent_mm[0] - W_mm) / 2, (tex.extent_mm[1] - H_mm) / 2
    q = np.array([[-mx, -my, 0], [W_mm + mx, -my, 0], [W_mm + mx, H_mm + my, 0], [-mx, H_mm + my, 0]])
    return np.einsum("nij,kj->nki", R, q) + t[:, None, :]


def project_truth(points_cam: np.ndarray, cam: RenderCamera) -> np.ndarray:
    """(..., 3) camera-frame points → (..., 2) distorted pixels (``cv2.projectPoints``)."""
    p = np.asarray(points_cam, np.float64)
    flat = p.reshape(-1, 3)
    if flat.shape[0] == 0:
        return np.zeros(p.shape[:-1] + (2,))
    px, _ = cv2.projectPoints(flat, np.zeros(3), np.zeros(3), cam.K, cam.dist)
    return px.reshape(p.shape[:-1] + (2,))


def background_texture(width: int, height: int, rng: np.random.Generator, level: float = 0.45) -> np.ndarray:
    """Smooth random grey background (float32 (H, W) in [0, 1])."""
    out = np.full((height, width), level, np.float32)
    for scale, amp in ((64, 0.15), (16, 0.06), (4, 0.03)):
        small = rng.standard_normal((max(2, height // scale), max(2, width // scale))).astype(np.float32)
        out += amp * cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
    return np.clip(out, 0.05, 0.95)


def render_view(
    cam: RenderCamera,
    dmap: DistortionMap,
    background: np.ndarray,
    textures: Sequence[Texture],
    quads: np.ndarray,
    rng: np.random.Generator,
    blur_sigma_px: float = 0.6,
    noise_sigma: float = 2.0,
    black: float = 25.0,
    white: float = 225.0,
    shading: bool = True,
    supersample: int = 4,
    supersample_budget: float = 2.0e6,
    layer: np.ndarray | None = None,
) -> np.ndarray:
    """Render one camera image of planar textured quads.

    Args:
        cam: the camera (K, dist, size).
        dmap: its :class:`DistortionMap`.
        background: float32 (H_ideal, W_ideal) ideal-canvas background in [0, 1].
        textures: N textures, one per quad.
        quads: (N, 4, 3) camera-frame outer corners of each texture (TL, TR, BR, BL of
            the texture image), mm. Quads facing away or behind the camera are skipped;
            the rest are drawn far to near (painter's algorithm).
        rng: noise source.
        blur_sigma_px: Gaussian blur (optics, px) applied after distortion.
        noise_sigma: additive Gaussian noise (grey levels).
        black, white: grey levels of texture 0 and 1.
        shading: darken quads seen obliquely (Lambert-like).
        supersample: each quad is warped at up to this many samples per pixel (per axis) and
            box-filtered (anti-aliasing: edges sit where the geometry puts them).
        supersample_budget: large quads use fewer samples (at least 2 per axis) so that a
            quad costs at most about this many samples.
        layer: optional (N,) int drawing layer of each quad: lower layers are drawn first
            (e.g. skin patches at 0 below their markers at 1), far to near within a layer.

    Returns:
        uint8 (H, W) distorted image.
    """
    canvas = background.copy()
    quads = np.asarray(quads, np.float64).reshape(-1, 4, 3)
    if quads.shape[0]:
        n = np.cross(quads[:, 1] - quads[:, 0], quads[:, 3] - quads[:, 0])  # into the texture's back for TL,TR,BL
        centre = quads.mean(1)
        # Texture corners TL, TR, BL in image-like order: (TR-TL) x (BL-TL) points *away* from the viewer
        # when the printed face is seen, so a visible face has n · centre > 0.
        facing = np.einsum("ni,ni->n", n, centre) > 0
        front = (quads[..., 2] > 1.0).all(1)
        ok = np.flatnonzero(facing & front)
        lay = np.zeros(len(quads)) if layer is None else np.asarray(layer, np.float64).reshape(-1)
        ok = ok[np.lexsort((-centre[ok, 2], lay[ok]))]
        Ki = dmap.K_ideal
        Wi, Hi = dmap.ideal_size
        for i in ok:
            q = quads[i]
            p = (Ki @ (q / q[:, 2:3]).T).T[:, :2]
            x0, y0 = np.floor(p.min(0)).astype(int) - 1
            x1, y1 = np.ceil(p.max(0)).astype(int) + 2
            x0c, y0c, x1c, y1c = max(x0, 0), max(y0, 0), min(x1, Wi), min(y1, Hi)
            if x1c <= x0c or y1c <= y0c:
                continue
            side = float(np.max(np.linalg.norm(p - np.roll(p, 1, 0), axis=1)))
            d1, d2 = p[2] - p[0], p[3] - p[1]
            area = max(1.0, 0.5 * abs(float(d1[0] * d2[1] - d1[1] * d2[0])))
            S = int(np.clip(np.sqrt(supersample_budget / area), 2, supersample)) if supersample > 1 else 1
            img = textures[i].pick(S * side)
            h, w = img.shape
            src = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]], np.float32)
            # supersampled patch: x_S = S x + (S − 1)/2 maps 1× pixel centres to S× pixel centres
            dst = S * (p - [x0c, y0c]) + (S - 1) / 2.0
            Hm = cv2.getPerspectiveTransform(src, dst.astype(np.float32))
            if not np.isfinite(Hm).all():  # a quad seen (nearly) edge-on projects to a line: nothing to draw
                continue
            size = (x1c - x0c, y1c - y0c)
            sizeS = (S * size[0], S * size[1])
            tex = cv2.warpPerspective(img, Hm, sizeS, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            # coverage: the quad filled at S× with 8 bits of sub-sample precision, box-filtered
            mask = np.zeros((sizeS[1], sizeS[0]), np.uint8)
            cv2.fillConvexPoly(mask, np.round((dst + 0.5) * 256 - 0.5 * 256).astype(np.int32), 255,
                               lineType=cv2.LINE_8, shift=8)
            if S > 1:  # box filter = exact pixel-area coverage
                alpha = cv2.resize(mask, size, interpolation=cv2.INTER_AREA).astype(np.float32) * (1 / 255.0)
                tex = cv2.resize(tex * mask.astype(np.float32), size, interpolation=cv2.INTER_AREA) * (1 / 255.0)
                tex = tex / np.maximum(alpha, 1e-6)
            else:
                alpha = mask.astype(np.float32) * (1 / 255.0)
            if shading:
                cosang = float(np.dot(n[i], centre[i]) / (np.linalg.norm(n[i]) * np.linalg.norm(centre[i]) + 1e-12))
                tex = tex * (0.55 + 0.45 * cosang)
            roi = canvas[y0c:y1c, x0c:x1c]
            bad = ~np.isfinite(tex)
            if bad.any():  # degenerate warps leave no colour: those pixels keep the canvas
                tex[bad], alpha = 0.0, np.where(bad, 0.0, alpha).astype(np.float32)
            roi += alpha * (tex - roi)
    img = cv2.remap(canvas, dmap.map_x, dmap.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    img = black + (white - black) * img
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px)
    if noise_sigma > 0:
        noise = np.empty(img.shape, np.float32)
        cv2.setRNGSeed(int(rng.integers(0, 2**31 - 1)))
        cv2.randn(noise, 0.0, float(noise_sigma))
        img += noise
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------- pose generators


def _rot(rx: float, ry: float, rz: float) -> np.ndarray:
    return cv2.Rodrigues(np.array([rx, ry, rz], np.float64))[0]


def checkerboard_poses(
    cam: RenderCamera, inner: tuple[int, int], square_mm: float, n: int, rng: np.random.Generator,
    max_tilt_deg: float = 45.0, fill: tuple[float, float] = (0.35, 0.7), max_tries: int = 10000,
) -> tuple[np.ndarray, np.ndarray]:
    """Random checkerboard poses whose inner corners all lie inside the image (board frame = OpenCV's).

    Returns:
        R (n, 3, 3), t (n, 3) board→camera (mm).
    """
    nx, ny = inner
    W_mm, H_mm = (nx + 1) * square_mm, (ny + 1) * square_mm
    obj = np.array([[(i + 1) * square_mm, (j + 1) * square_mm, 0] for j in range(ny) for i in range(nx)], float)
    f = cam.K[0, 0]
    Rs, ts = [], []
    for _ in range(max_tries):
        if len(Rs) == n:
            break
        frac = rng.uniform(*fill)
        z = f * W_mm / (frac * cam.width)
        tilt = np.deg2rad(max_tilt_deg)
        R = _rot(rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt), rng.uniform(-0.5, 0.5))
        centre_px = rng.uniform([0.25 * cam.width, 0.25 * cam.height], [0.75 * cam.width, 0.75 * cam.height])
        c_cam = np.array([(centre_px[0] - cam.K[0, 2]) / f * z, (centre_px[1] - cam.K[1, 2]) / cam.K[1, 1] * z, z])
        t = c_cam - R @ np.array([W_mm / 2, H_mm / 2, 0])
        pc = obj @ R.T + t
        if (pc[:, 2] < 10).any():
            continue
        px = project_truth(pc, cam)
        m = 0.03 * min(cam.width, cam.height)
        if (px[:, 0] > m).all() and (px[:, 0] < cam.width - m).all() and (px[:, 1] > m).all() \
                and (px[:, 1] < cam.height - m).all():
            Rs.append(R)
            ts.append(t)
    if len(Rs) < n:
        raise InputError(f"checkerboard_poses: found only {len(Rs)} of {n} poses fully inside camera {cam.name}")
    return np.stack(Rs), np.stack(ts)


def board_poses_for_camera(
    R_cam_world: np.ndarray, t_cam_world: np.ndarray, R_board_world: np.ndarray, t_board_world: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Compose world poses: board→camera from board→world (F,3,3),(F,3) and camera's world→camera (3,3),(3,)."""
    R = np.einsum("ij,fjk->fik", R_cam_world, R_board_world)
    t = np.einsum("ij,fj->fi", R_cam_world, t_board_world) + t_cam_world
    return R, t
