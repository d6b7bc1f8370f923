"""A tiny, self-contained board session for the BA tests (cv2.projectPoints; not the simulator)."""

from __future__ import annotations

import cv2
import numpy as np

from tensorhand.board import BoardSpec
from tensorhand.io.detections import Detections
from tensorhand.io.rig import CameraModel, Rig


def look_at(cam_pos: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World→camera rotation of a camera at cam_pos looking at target (y roughly down)."""
    z = target - cam_pos
    z /= np.linalg.norm(z)
    x = np.cross(np.array([0.0, -1.0, 0.0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def rig_geometry(n_cams: int, radius: float = 250.0, span_deg: float = 60.0):
    """World = reference camera frame of camera n_cams // 2. Returns R_wc, t_wc (world→camera)."""
    ang = np.deg2rad(np.linspace(-span_deg, span_deg, n_cams))
    centre = np.zeros(3)
    Rs, ts = [], []
    for a in ang:
        pos = np.array([radius * np.sin(a), 0.0, -radius * np.cos(a)])
        R = look_at(pos, centre)
        Rs.append(R)
        ts.append(-R @ pos)
    ref = n_cams // 2
    # re-express in the reference camera's frame: X_ref = R_ref X_w + t_ref
    Rr, tr = Rs[ref], ts[ref]
    Rc = [R @ Rr.T for R in Rs]
    tc = [t - R @ Rr.T @ tr for R, t in zip(Rs, ts)]
    target_ref = tr  # world origin in the reference frame
    return np.array(Rc), np.array(tc), target_ref, ref


def make_board_session(n_frames: int = 12, n_cams: int = 3, noise_px: float = 0.0, seed: int = 0,
                       board: BoardSpec | None = None, max_view_deg: float = 70.0):
    board = board or BoardSpec()
    rng = np.random.default_rng(seed)
    Rc, tc, target, ref = rig_geometry(n_cams)
    G = board.marker_corners()                          # (M, 4, 3) board frame
    centre = G.reshape(-1, 3).mean(0)
    K = np.array([[1800.0, 0, 2560.0], [0, 1800.0, 1440.0], [0, 0, 1]])
    dist = np.array([-0.30, 0.10, 0.0, 0.0, 0.0])
    W, H = 5120, 2880
    M = G.shape[0]
    corners = np.full((n_frames, n_cams, M, 4, 2), np.nan)
    poses = []
    for f in range(n_frames):
        # board faces the reference camera (board z points away from it), tilted randomly
        tilt = rng.normal(scale=np.deg2rad(25.0), size=3)
        Rb = cv2.Rodrigues(tilt)[0]
        pos = target + rng.normal(scale=[15.0, 15.0, 15.0])
        tb = pos - Rb @ centre
        poses.append((Rb, tb))
        X = G.reshape(-1, 3) @ Rb.T + tb            # reference frame
        n_face = -Rb[:, 2]
        for j in range(n_cams):
            cam_pos = -Rc[j].T @ tc[j]
            rvec = cv2.Rodrigues(Rc[j])[0]
            uv, _ = cv2.projectPoints(X, rvec, tc[j], K, dist)
            uv = uv.reshape(M, 4, 2)
            ctr = X.reshape(M, 4, 3).mean(1)
            to_cam = cam_pos - ctr
            cosang = (to_cam @ n_face) / np.linalg.norm(to_cam, axis=1)
            ok = cosang > np.cos(np.deg2rad(max_view_deg))
            ok &= (uv[..., 0] > 10).all(1) & (uv[..., 0] < W - 10).all(1)
            ok &= (uv[..., 1] > 10).all(1) & (uv[..., 1] < H - 10).all(1)
            uv = uv + rng.normal(scale=noise_px, size=uv.shape) if noise_px > 0 else uv
            corners[f, j, ok] = uv[ok]
    names = [f"cam{j}" for j in range(n_cams)]
    cams = {}
    for j, n in enumerate(names):
        R_to_ref = Rc[j].T
        T_to_ref = Rc[j].T @ tc[j]
        cams[n] = CameraModel(n, K.copy(), dist.copy(), W, H, R_to_ref, T_to_ref, board.marker_mm)
    rig = Rig(names[ref], board.marker_mm, cams)
    det = Detections(corners.astype(np.float32), board.marker_ids, names, 30.0)
    return det, rig, board, poses


def perturb_rig(rig: Rig, rot_deg: float = 1.0, trans_mm: float = 3.0, size_rel: float = 0.05, seed: int = 1) -> Rig:
    rng = np.random.default_rng(seed)
    cams = {}
    for n, c in rig.cameras.items():
        if n == rig.reference_camera:
            R, T = c.R_to_ref, c.T_to_ref
        else:
            R = cv2.Rodrigues(rng.normal(scale=np.deg2rad(rot_deg) / np.sqrt(3), size=3))[0] @ c.R_to_ref
            T = c.T_to_ref + rng.normal(scale=trans_mm / np.sqrt(3), size=3)
        s = rig.marker_size_mm * (1 + size_rel * rng.choice([-1.0, 1.0]))
        cams[n] = CameraModel(n, c.K, c.dist, c.width, c.height, R, T, s)
    return Rig(rig.reference_camera, rig.marker_size_mm, cams)
