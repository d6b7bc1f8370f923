"""Simulated camera rig, projection with distortion, and visibility rules.

Convention: cameras are OpenCV cameras (x right, y down, z forward). Their
poses are built in the hand-model frame H (see :mod:`tensorhand.synth.hand`);
``R_H_cam`` (C, 3, 3) maps camera coordinates into H and ``c_H`` (C, 3) is the
camera centre in H, so ``p_cam = R_H_camᵀ (P_H − c_H)``. The session's world
frame is the reference camera's (RCS); extrinsics follow SPEC Eq. 2,
``P_ref = R_to_ref @ p_cam − T_to_ref``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..io.rig import CameraModel, Rig
from .config import SimConfig
from .hand import mm, mv

__all__ = ["SimCameras", "make_cameras", "project_points", "observe", "max_valid_radius"]


@dataclass
class SimCameras:
    """The simulated rig.

    Attributes:
        names: C camera names.
        K: (C, 3, 3) true camera matrices; dist: (C, 5) true distortion (k1, k2, p1, p2, k3).
        K_engine: (C, 3, 3) camera matrices handed to the engine (focal error
            ``intrinsics_error_rel``; equal to ``K`` by default).
        R_H_cam: (C, 3, 3) camera → H; c_H: (C, 3) camera centres in H (mm).
        width, height: image size (px).
        reference: index of the reference camera.
    """

    names: list[str]
    K: np.ndarray
    dist: np.ndarray
    K_engine: np.ndarray
    R_H_cam: np.ndarray
    c_H: np.ndarray
    width: int
    height: int
    reference: int

    @property
    def R_ref_H(self) -> np.ndarray:
        """(3, 3) H → RCS rotation."""
        return self.R_H_cam[self.reference].T

    def to_ref(self, R_H: np.ndarray | None = None, p_H: np.ndarray | None = None):
        """Express H rotations (…, 3, 3) / positions (…, 3) in the RCS."""
        Rr = self.R_ref_H
        out = []
        if R_H is not None:
            out.append(mm(Rr, R_H))
        if p_H is not None:
            out.append(mv(Rr, p_H - self.c_H[self.reference]))
        return out[0] if len(out) == 1 else tuple(out)

    @property
    def R_to_ref(self) -> np.ndarray:
        """(C, 3, 3) camera → RCS rotations (SPEC Eq. 2)."""
        R = np.einsum("ij,cjk->cik", self.R_ref_H, self.R_H_cam)
        R[self.reference] = np.eye(3)
        return R

    @property
    def T_to_ref(self) -> np.ndarray:
        """(C, 3) translations (mm): ``P_ref = R_to_ref @ p_cam − T_to_ref``."""
        T = -(self.c_H - self.c_H[self.reference]) @ self.R_ref_H.T
        T[self.reference] = 0.0
        return T

    def rig(self, marker_size_mm: float, engine: bool = True, extrinsics: bool = True, source: str = "") -> Rig:
        """The rig as :class:`tensorhand.io.Rig` (engine intrinsics or true ones)."""
        K = self.K_engine if engine else self.K
        R, T = self.R_to_ref, self.T_to_ref
        cams = {}
        for j, n in enumerate(self.names):
            cams[n] = CameraModel(n, K[j].copy(), self.dist[j].copy(), self.width, self.height,
                                  R[j].copy() if extrinsics else None, T[j].copy() if extrinsics else None)
        extra = {"source": source} if source else {}
        return Rig(self.names[self.reference], float(marker_size_mm), cams, extra)


def make_cameras(cfg: SimConfig) -> SimCameras:
    """Cameras on a tilted semicircle around the hand centre (the origin of H), aimed at it.

    Camera j sits at azimuth φ_j ∈ [−span, span] (positive = radial side of a
    right hand) in the plane spanned by H's y axis and the dorsal normal tilted
    by ``camera_tilt_deg`` toward distal, at ``camera_distance_mm``; small
    random jitter (angle, distance, aim point) makes the rig irregular like a
    real one. Image x points roughly distally. Deterministic in ``cfg.seed``.
    """
    rng = np.random.default_rng([cfg.seed, 2])
    C = cfg.n_cameras
    phi = np.deg2rad(np.linspace(-cfg.camera_span_deg, cfg.camera_span_deg, C) if C > 1 else np.zeros(1))
    phi = phi + np.deg2rad(rng.normal(0, 2.0, C))
    tau = np.deg2rad(cfg.camera_tilt_deg + rng.normal(0, 2.0, C))
    dist_mm = cfg.camera_distance_mm + rng.normal(0, 8.0, C)
    n = np.stack([np.sin(tau), np.zeros(C), np.cos(tau)], -1)
    y = np.array([0.0, 1.0, 0.0])
    c = dist_mm[:, None] * (np.sin(phi)[:, None] * y + np.cos(phi)[:, None] * n)
    aim = rng.normal(0, 8.0, (C, 3))
    z = aim - c
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    xd = np.array([1.0, 0.0, 0.0])
    x = xd - (z @ xd)[:, None] * z
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    yc = np.cross(z, x)
    R = np.stack([x, yc, z], axis=-1)
    # small random roll about the optical axis
    roll = np.deg2rad(rng.normal(0, 3.0, C))
    cr, sr = np.cos(roll), np.sin(roll)
    Rz = np.zeros((C, 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = cr, -sr, sr, cr, 1.0
    R = R @ Rz

    W, H = cfg.image_size
    v = cfg.intrinsics_variation_rel
    f = cfg.focal_px * (1 + rng.normal(0, v, C))
    fy = f * (1 + rng.normal(0, 0.1 * v, C))
    cx = (W - 1) / 2 + rng.normal(0, cfg.principal_jitter_px, C)
    cy = (H - 1) / 2 + rng.normal(0, cfg.principal_jitter_px, C)
    K = np.zeros((C, 3, 3))
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = f, fy, cx, cy, 1.0
    d = np.tile(np.array(cfg.dist, dtype=np.float64), (C, 1))
    d[:, 0] *= 1 + rng.normal(0, 0.03, C)
    d[:, 1] *= 1 + rng.normal(0, 0.03, C)
    d[:, 2:4] += rng.normal(0, 1e-4, (C, 2))
    Ke = K.copy()
    if cfg.intrinsics_error_rel > 0:
        e = np.random.default_rng([cfg.seed, 5]).normal(0, cfg.intrinsics_error_rel, C)
        Ke[:, 0, 0] *= 1 + e
        Ke[:, 1, 1] *= 1 + e
    return SimCameras(cfg.camera_names, K, d, Ke, R, c, int(W), int(H), cfg.reference_index)


def max_valid_radius(dist: np.ndarray, r_max: float = 4.0) -> float:
    """Largest normalised radius up to which the radial distortion is monotonic (≤ ``r_max``).

    Beyond it the polynomial folds back and far-off points would land inside
    the image; real lenses do not do that, so such points count as unseen.
    """
    k1, k2, k3 = dist[0], dist[1], dist[4] if len(dist) > 4 else 0.0
    r = np.linspace(0, r_max, 4001)[1:]
    deriv = 1 + 3 * k1 * r**2 + 5 * k2 * r**4 + 7 * k3 * r**6
    bad = np.nonzero(deriv <= 0)[0]
    return float(r[bad[0] - 1] if bad.size else r_max)


def project_points(p_cam: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Project camera-frame points with the OpenCV 5-coefficient model.

    The same formula as ``cv2.projectPoints`` (tested against it), written in
    NumPy because cv2's version is many times slower on millions of points.

    Args:
        p_cam: (N, 3) points in camera coordinates (mm), z > 0.
        K: (3, 3); dist: (5,) (k1, k2, p1, p2, k3).

    Returns:
        (N, 2) distorted pixel coordinates (float64).
    """
    k1, k2, p1, p2, k3 = (float(v) for v in dist[:5])
    iz = 1.0 / p_cam[:, 2]
    x = p_cam[:, 0] * iz
    y = p_cam[:, 1] * iz
    x2, y2, xy = x * x, y * y, x * y
    r2 = x2 + y2
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * xy + p2 * (r2 + 2 * x2)
    yd = y * radial + p1 * (r2 + 2 * y2) + 2 * p2 * xy
    out = np.empty((p_cam.shape[0], 2))
    out[:, 0] = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
    out[:, 1] = K[1, 1] * yd + K[1, 2]
    return out


def observe(
    cams: SimCameras,
    cfg: SimConfig,
    R_H: np.ndarray,
    p_H: np.ndarray,
    marker_size_mm: float | np.ndarray,
    rng_dropout: np.random.Generator,
    rng_noise: np.random.Generator,
    progress: bool = False,
) -> dict[str, np.ndarray]:
    """What every camera sees of a set of markers.

    Visibility: angle between the marker normal (z) and the direction to the
    camera < ``max_view_angle_deg``; all four corners in front of the camera,
    within the valid lens radius and ``fov_margin_px`` inside the image;
    marker size (sqrt of its image area) ≥ ``min_marker_px``; then random
    dropout (``dropout_prob``). Visible corners get Gaussian noise
    (``pixel_noise_px``); the others are NaN. Only entries passing the
    viewing-angle test are projected (saves half the work).

    Args:
        R_H: (F, M, 3, 3) marker → H; p_H: (F, M, 3) marker centres in H (mm).
        marker_size_mm: marker side (scalar or (M,)); the corners are
            (∓s/2, ±s/2, 0) in the marker frame, ArUco order TL, TR, BR, BL (SPEC §2).
        rng_dropout, rng_noise: generators of the dropouts and of the corner noise
            (separate, so that changing the noise level keeps the same visibility).

    Returns:
        dict with ``corners`` float32 (F, C, M, 4, 2) noisy distorted px (NaN
        where not visible); ``visible`` bool (F, C, M); ``R_marker_cam``
        float32 (F, C, M, 3, 3) marker → camera; ``t_marker_cam`` float32
        (F, C, M, 3) marker centre in the camera (mm).
    """
    F, M = p_H.shape[:2]
    C = len(cams.names)
    half = np.broadcast_to(np.asarray(marker_size_mm, dtype=np.float64) / 2.0, (M,))
    corners = np.full((F, C, M, 4, 2), np.nan, dtype=np.float32)
    visible = np.zeros((F, C, M), dtype=bool)
    R_mc = np.empty((F, C, M, 3, 3), dtype=np.float32)
    t_mc = np.empty((F, C, M, 3), dtype=np.float32)
    starts = range(0, F, OBSERVE_CHUNK_FRAMES)
    if progress:
        from tqdm import tqdm
        starts = tqdm(starts, desc="simulate: projecting", unit="chunk")
    for f0 in starts:
        f1 = min(F, f0 + OBSERVE_CHUNK_FRAMES)
        for j in range(C):
            vis_idx, uv, R, t = _observe_chunk(cams, j, cfg, R_H[f0:f1], p_H[f0:f1], half, rng_dropout, rng_noise)
            fi, mi = np.divmod(vis_idx, M)
            corners[f0 + fi, j, mi] = uv
            visible[f0 + fi, j, mi] = True
            R_mc[f0:f1, j], t_mc[f0:f1, j] = R, t
    return {"corners": corners, "visible": visible, "R_marker_cam": R_mc, "t_marker_cam": t_mc}


#: Frames per block in :func:`observe` (cache-sized work; fixed so that results do not depend on it).
OBSERVE_CHUNK_FRAMES = 2048


def _observe_chunk(cams: SimCameras, j: int, cfg: SimConfig, R_H: np.ndarray, p_H: np.ndarray, half: np.ndarray,
                   rng_dropout: np.random.Generator, rng_noise: np.random.Generator):
    """One camera, a block of f frames.

    Returns:
        (flat indices into (f·M) of the visible entries, their noisy corners (K, 4, 2) float32,
        R_cam (f, M, 3, 3) and t_cam (f, M, 3) marker → camera, float64).
    """
    F, M = p_H.shape[:2]
    W, Hh = cams.width, cams.height
    m = cfg.fov_margin_px
    Rj, cj = cams.R_H_cam[j], cams.c_H[j]
    # truth: marker -> camera (columns of R_cam are the marker axes in camera coordinates)
    R_cam = mm(Rj.T, R_H).reshape(F * M, 3, 3)
    t_cam = mv(Rj.T, p_H - cj).reshape(F * M, 3)
    # viewing angle between the marker normal (z) and the direction to the camera (-t_cam)
    cosang = -np.einsum("ni,ni->n", R_cam[:, :, 2], t_cam) / np.sqrt(np.einsum("ni,ni->n", t_cam, t_cam))
    idx = np.flatnonzero(cosang > np.cos(np.deg2rad(cfg.max_view_angle_deg)))
    # corners of the candidates in camera coordinates: centre ± h·x ± h·y (SPEC §2 order TL, TR, BR, BL)
    Rk = R_cam[idx]
    hk = half[idx % M, None]
    tk = t_cam[idx]
    hx, hy = hk * Rk[:, :, 0], hk * Rk[:, :, 1]
    a, b = tk + hx, tk - hx
    pc = np.empty((idx.size, 4, 3))
    np.add(b, hy, out=pc[:, 0])
    np.add(a, hy, out=pc[:, 1])
    np.subtract(a, hy, out=pc[:, 2])
    np.subtract(b, hy, out=pc[:, 3])
    pc = pc.reshape(-1, 3)
    front = pc[:, 2] > 1.0
    pc[~front, 2] = 1.0
    ok_pt = front & (np.hypot(pc[:, 0], pc[:, 1]) < max_valid_radius(cams.dist[j]) * pc[:, 2])
    uv = project_points(pc, cams.K[j], cams.dist[j])
    ok_pt &= (uv[:, 0] >= m) & (uv[:, 0] <= W - 1 - m) & (uv[:, 1] >= m) & (uv[:, 1] <= Hh - 1 - m)
    uv = uv.reshape(-1, 4, 2)
    ok = ok_pt.reshape(-1, 4).all(-1)
    # area of the quadrilateral from its diagonals
    d1, d2 = uv[:, 2] - uv[:, 0], uv[:, 3] - uv[:, 1]
    ok &= 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) >= cfg.min_marker_px ** 2
    if cfg.dropout_prob > 0:
        ok &= rng_dropout.random(ok.shape[0], dtype=np.float32) >= cfg.dropout_prob
    noisy = uv[ok].astype(np.float32)
    if cfg.pixel_noise_px > 0:
        noisy += np.float32(cfg.pixel_noise_px) * rng_noise.standard_normal(noisy.shape, dtype=np.float32)
    return idx[ok], noisy, R_cam.reshape(F, M, 3, 3), t_cam.reshape(F, M, 3)
