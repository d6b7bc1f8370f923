"""Simulated hand and board sessions with ground truth, and writing them to disk.

World frame = the reference camera's (RCS), OpenCV convention, mm. Poses
are generated in the hand-model frame H (:mod:`tensorhand.synth.hand`), the
cameras are placed in H (:mod:`tensorhand.synth.cameras`), and everything
the session returns is expressed in the RCS.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from scipy.spatial.transform import Rotation

from ..board import R_BOARD_MARKER, BoardSpec
from ..errors import InputError
from ..io import Detections, Rig, save_detections, save_rig
from ..io._atomic import atomic_path, write_text_atomic
from ..layout import HandLayout, load_layout
from .cameras import SimCameras, make_cameras, observe
from .config import SimConfig
from .hand import HandModel, mirror_left, mm, mv, smooth_trajectories
from ..truth_angles import truth_angle_arrays, truth_angles_table

__all__ = ["SimSession", "SimBoardSession", "simulate_session", "simulate_board_session", "write_session",
           "coverage_stats", "marker_corners_local"]


def marker_corners_local(size_mm: float) -> np.ndarray:
    """(4, 3) corners in the marker frame, ArUco order TL, TR, BR, BL (SPEC §2)."""
    h = size_mm / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def coverage_stats(visible: np.ndarray) -> dict[str, float]:
    """Coverage of a visibility mask (F, C, M).

    Returns:
        ``entries_visible``: fraction of (frame, camera, marker) entries seen;
        ``mean_cameras_per_seen_marker``: mean camera count over the (frame,
        marker) pairs seen by ≥ 1 camera; ``frac_seen_by_0`` / ``_1`` /
        ``_2plus``: fractions of (frame, marker) pairs seen by 0, exactly 1,
        ≥ 2 cameras; ``per_camera``: fraction of entries seen, per camera.
    """
    n = visible.sum(axis=1)
    seen = n > 0
    return {
        "entries_visible": float(visible.mean()),
        "mean_cameras_per_seen_marker": float(n[seen].mean()) if seen.any() else 0.0,
        "frac_seen_by_0": float((n == 0).mean()),
        "frac_seen_by_1": float((n == 1).mean()),
        "frac_seen_by_2plus": float((n >= 2).mean()),
        "per_camera": [float(v) for v in visible.mean(axis=(0, 2))],
    }


@dataclass
class SimSession:
    """A simulated hand session.

    Attributes:
        detections: what the engine reads (noisy distorted corners, NaN = unseen).
        rig: the rig the engine gets: intrinsics (with focal error if
            ``intrinsics_error_rel`` > 0), nominal marker size, TRUE extrinsics.
        rig_true: true intrinsics and extrinsics.
        layout: the hand layout (marker IDs, segments, joints).
        truth: ground-truth arrays (see :func:`simulate_session`).
        config: the configuration that made it.
    """

    detections: Detections
    rig: Rig
    rig_true: Rig
    layout: HandLayout
    truth: dict[str, np.ndarray]
    config: SimConfig

    def coverage(self) -> dict[str, float]:
        return coverage_stats(self.truth["visible"])

    def truth_angles(self):
        """The truth angles as a long pandas table (see :func:`tensorhand.truth_angles.truth_angles_table`)."""
        return truth_angles_table(self.truth, self.layout)


@dataclass
class SimBoardSession:
    """A simulated ChArUco board video seen by the same rig.

    Attributes:
        detections: board marker corners (marker_ids = the board's IDs).
        rig, rig_true: as in :class:`SimSession` (same cameras).
        board: the board.
        truth: ``R`` (F, 3, 3), ``t`` (F, 3) board → RCS (mm); ``R_marker``,
            ``p_marker``, ``visible``, ``R_marker_cam``, ``t_marker_cam`` as for the hand.
        config: the configuration.
    """

    detections: Detections
    rig: Rig
    rig_true: Rig
    board: BoardSpec
    truth: dict[str, np.ndarray]
    config: SimConfig

    def coverage(self) -> dict[str, float]:
        return coverage_stats(self.truth["visible"])


def _rigs(cams: SimCameras, cfg: SimConfig) -> tuple[Rig, Rig]:
    rig = cams.rig(cfg.marker_size_mm, engine=True, source="tensorhand.synth (engine rig, true extrinsics)")
    rig_true = cams.rig(cfg.marker_size_mm, engine=False, source="tensorhand.synth (true)")
    return rig, rig_true


def _camera_truth(cams: SimCameras) -> dict[str, np.ndarray]:
    return {
        "R_to_ref": cams.R_to_ref, "T_to_ref": cams.T_to_ref, "K_true": cams.K, "dist_true": cams.dist,
        "K_engine": cams.K_engine,
        "size_factor_ideal": cams.K[:, 0, 0] / cams.K_engine[:, 0, 0],
        "camera_names": np.asarray(cams.names), "reference": np.int64(cams.reference),
    }


def _frame_times(cfg: SimConfig, time_s: np.ndarray | None, n_frames: int) -> np.ndarray:
    """(F,) float64 scene times (s): ``time_s`` if given, else ``arange(n_frames) / fps``."""
    if time_s is None:
        return np.arange(n_frames) / cfg.fps
    t = np.asarray(time_s, dtype=np.float64).reshape(-1)
    if t.size < 1 or not np.isfinite(t).all():
        raise InputError(f"simulate: time_s must be a non-empty (F,) array of finite times, got shape {t.shape}")
    return t


def _random_rotations(rng: np.random.Generator, n: int, rms_deg: float) -> np.ndarray:
    """(n, 3, 3) small random rotations with RMS angle ``rms_deg``."""
    rv = rng.normal(0.0, np.deg2rad(rms_deg) / np.sqrt(3.0), (n, 3))
    return Rotation.from_rotvec(rv).as_matrix()


def simulate_session(
    cfg: SimConfig | None = None,
    joint_angles_deg: Mapping[str, np.ndarray] | None = None,
    progress: bool = False,
    time_s: np.ndarray | None = None,
) -> SimSession:
    """Simulate a hand session with ground truth.

    Args:
        cfg: configuration (default :class:`SimConfig()`).
        joint_angles_deg: optional fixed trajectories instead of the random
            ones: layout joint name → (F, 3) or (3,) (flexion, radial
            deviation, self-rotation) in degrees, reported convention; joints
            not named stay at 0. Global motion still follows ``cfg``.
        progress: show a progress bar over cameras.
        time_s: optional (F,) scene times (s) of the frames, any order or spacing (e.g.
            fractional frame times of a camera that starts recording between frames);
            default ``arange(n_frames) / fps``. The trajectories are smooth functions of
            time, so every frame is the scene at exactly that time; the hand is at rest
            for t ≤ 0 and eases in over ``ease_s``. ``n_frames`` is ignored when given.

    Returns:
        :class:`SimSession`. ``truth`` holds (RCS, mm, degrees):
        ``R_marker`` (F, M, 3, 3) marker → RCS and ``p_marker`` (F, M, 3)
        centres (true, with mounting errors); ``R_marker_cam`` float32
        (F, C, M, 3, 3) marker → camera and ``t_marker_cam`` float32 (F, C, M, 3);
        ``visible`` (F, C, M); ``R_segment`` / ``p_segment`` (F, S, …) bone
        frames of the layout's segments; ``joint_angles_kinematic`` (F, J, 3)
        commanded (β, γ, α) in the reported sign convention; the truth angles
        ``angles_orient_mat`` (F, J, 3), ``angles_pos_paper``,
        ``angles_pos_projected``, ``angles_orient_x_paper``,
        ``angles_orient_x_projected`` (F, J, 2) (absolute, from the true
        marker poses); camera truth ``R_to_ref``, ``T_to_ref``, ``K_true``,
        ``dist_true``, ``K_engine``, ``size_factor_ideal`` (the s_j/s0 that
        undoes the engine rig's focal error); ``mounting_R`` (M, 3, 3),
        ``mounting_t`` (M, 3) (marker in its bone frame beyond the nominal
        placement); ``marker_ids``, ``camera_names``, ``joint_names``,
        ``segment_names``, ``time_s``.
    """
    cfg = cfg or SimConfig()
    layout = load_layout(cfg.layout_name)
    if layout.handedness != cfg.handedness:
        raise InputError(f"layout {layout.name!r} is a {layout.handedness} hand but SimConfig.handedness is "
                         f"{cfg.handedness!r}")
    model = HandModel(layout)
    t_s = _frame_times(cfg, time_s, cfg.n_frames)
    F = t_s.shape[0]
    marker_ids = np.asarray(layout.marker_ids, dtype=np.int64)
    M = marker_ids.size

    # random draws, one stream per purpose so that they do not shift each other
    rng_mount = np.random.default_rng([cfg.seed, 1])
    rng_traj = np.random.default_rng([cfg.seed, 3])
    rng_drop = np.random.default_rng([cfg.seed, 4])
    rng_noise = np.random.default_rng([cfg.seed, 9])
    mount_R = _random_rotations(rng_mount, M, cfg.mounting_rot_deg)
    mount_t = rng_mount.normal(0.0, cfg.mounting_pos_mm, (M, 3))

    if joint_angles_deg is None:
        link_angles = model.default_trajectories(t_s, rng_traj, cfg.ease_s, cfg.motion_scale)
    else:
        link_angles = model.link_angles_from_joints(dict(joint_angles_deg), F)
    rng_glob = np.random.default_rng([cfg.seed, 8])
    a_deg = cfg.global_motion_deg / np.sqrt(2.0)
    a_mm = cfg.global_motion_mm * np.array([1.0, 1.0, 0.6])
    rotvec = np.deg2rad(smooth_trajectories(t_s, -np.full(3, a_deg), np.full(3, a_deg), rng_glob, cfg.ease_s,
                                            (0.04, 0.15)))
    shift = smooth_trajectories(t_s, -a_mm, a_mm, rng_glob, cfg.ease_s, (0.04, 0.15))
    R_root = Rotation.from_rotvec(rotvec).as_matrix()
    wrist = np.asarray(model.links[model.index["FA"]].a, float)
    p_root = mv(R_root, wrist) + shift

    R_bone, p_bone = model.forward(link_angles, R_root, p_root)  # (F, L, 3, 3), (F, L, 3) in H
    Rb = R_bone[:, model.marker_bone]  # (F, M, 3, 3)
    R_H = mm(Rb, mount_R)
    p_H = p_bone[:, model.marker_bone] + mv(Rb, model.marker_local + mount_t)
    seg_idx = np.array([model.index[s] for s in layout.segments])
    R_seg, p_seg = R_bone[:, seg_idx], p_bone[:, seg_idx]
    del R_bone, p_bone, Rb
    if cfg.handedness == "left":
        R_H, p_H = mirror_left(R_H, p_H)
        R_seg, p_seg = mirror_left(R_seg, p_seg)

    cams = make_cameras(cfg)
    obs = observe(cams, cfg, R_H, p_H, cfg.marker_size_mm, rng_drop, rng_noise, progress=progress)
    R_marker, p_marker = cams.to_ref(R_H, p_H)
    del R_H, p_H
    R_seg, p_seg = cams.to_ref(R_seg, p_seg)

    truth: dict[str, Any] = {
        "R_marker": R_marker, "p_marker": p_marker,
        "R_marker_cam": obs["R_marker_cam"], "t_marker_cam": obs["t_marker_cam"], "visible": obs["visible"],
        "R_segment": R_seg, "p_segment": p_seg,
        "joint_angles_kinematic": model.layout_joint_angles(link_angles),
        "mounting_R": mount_R, "mounting_t": mount_t,
        "marker_ids": marker_ids,
        "joint_names": np.asarray([j.name for j in layout.joints]),
        "segment_names": np.asarray(list(layout.segments)),
        "time_s": t_s,
        "handedness_sign": np.float64(layout.handedness_sign),
    }
    truth.update(_camera_truth(cams))
    truth.update(truth_angle_arrays(R_marker, p_marker, layout, marker_ids))
    det = Detections(obs["corners"], marker_ids, cams.names, cfg.fps)
    rig, rig_true = _rigs(cams, cfg)
    return SimSession(det, rig, rig_true, layout, truth, cfg)


def simulate_board_session(
    cfg: SimConfig | None = None,
    board: BoardSpec | None = None,
    n_frames: int | None = None,
    max_tilt_deg: float = 40.0,
    max_spin_deg: float = 30.0,
    progress: bool = False,
    time_s: np.ndarray | None = None,
) -> SimBoardSession:
    """Simulate a ChArUco board video seen by the rig of ``cfg``.

    The board (printed face toward the cameras' mean direction) moves
    smoothly through the hand's tracking volume (±50 mm × ±40 mm × ±30 mm) and
    tilts about its two in-plane axes (each ±``max_tilt_deg``, up to ~55°
    combined) and spins about its normal (±``max_spin_deg``). Cameras,
    visibility rules and noise are those of :func:`simulate_session` for the
    same ``cfg`` (same seed → same rig).

    Args:
        cfg: configuration (``n_frames`` is the hand session's; see ``n_frames``).
        board: the board (default :class:`BoardSpec()`, 9 mm markers).
        n_frames: board video length (default ``cfg.n_frames``).
        time_s: optional (F,) scene times (s) of the frames (as in :func:`simulate_session`;
            overrides ``n_frames``).
    """
    cfg = cfg or SimConfig()
    board = board or BoardSpec()
    F = int(n_frames or cfg.n_frames)
    if F < 1:
        raise InputError(f"simulate_board_session: n_frames must be >= 1, got {F}")
    t_s = _frame_times(cfg, time_s, F)
    F = t_s.shape[0]
    rng = np.random.default_rng([cfg.seed, 6])
    rng_drop = np.random.default_rng([cfg.seed, 7])
    rng_noise = np.random.default_rng([cfg.seed, 10])
    cams = make_cameras(cfg)

    tau = np.deg2rad(cfg.camera_tilt_deg)
    n = np.array([np.sin(tau), 0.0, np.cos(tau)])  # toward the cameras
    zb = -n  # board z points into the board, away from the cameras
    xb = np.array([1.0, 0.0, 0.0]) - n[0] * n
    xb /= np.linalg.norm(xb)
    yb = np.cross(zb, xb)
    R0 = np.stack([xb, yb, zb], axis=-1)
    ang = np.deg2rad(smooth_trajectories(t_s, -np.array([max_tilt_deg, max_tilt_deg, max_spin_deg]),
                                         np.array([max_tilt_deg, max_tilt_deg, max_spin_deg]), rng, 0.0,
                                         (0.05, 0.25)))
    R_t = (Rotation.from_rotvec(ang[:, 2, None] * n) * Rotation.from_rotvec(ang[:, 1, None] * yb)
           * Rotation.from_rotvec(ang[:, 0, None] * xb)).as_matrix()
    R_b = mm(R_t, R0)  # (F, 3, 3) board → H
    lim = np.array([50.0, 40.0, 30.0])
    target = smooth_trajectories(t_s, -lim, lim, rng, 0.0, (0.03, 0.15))
    centre_b = np.array([board.squares_x * board.square_mm / 2, board.squares_y * board.square_mm / 2, 0.0])
    p_b = target - mv(R_b, centre_b)

    corners_b = board.marker_corners()  # (M, 4, 3) board frame
    centres_b = corners_b.mean(axis=1)
    # (the board's corners are the SPEC §2 corners of its marker frames: tested in tests/synth)
    p_H = mv(R_b[:, None], centres_b) + p_b[:, None, :]
    M = corners_b.shape[0]
    R_H = np.broadcast_to(mm(R_b, R_BOARD_MARKER)[:, None], (F, M, 3, 3)).copy()
    obs = observe(cams, cfg, R_H, p_H, board.marker_mm, rng_drop, rng_noise, progress=progress)
    R_ref, t_ref = cams.to_ref(R_b, p_b)
    R_marker, p_marker = cams.to_ref(R_H, p_H)
    truth: dict[str, Any] = {
        "R": R_ref, "t": t_ref, "R_marker": R_marker, "p_marker": p_marker,
        "R_marker_cam": obs["R_marker_cam"], "t_marker_cam": obs["t_marker_cam"], "visible": obs["visible"],
        "marker_ids": board.marker_ids, "time_s": t_s,
    }
    truth.update(_camera_truth(cams))
    det = Detections(obs["corners"], board.marker_ids, cams.names, cfg.fps)
    rig, rig_true = _rigs(cams, cfg)
    return SimBoardSession(det, rig, rig_true, board, truth, cfg)


def _save_npz(path: Path, arrays: Mapping[str, Any]) -> None:
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez_compressed(tmp, **{k: np.asarray(v) for k, v in arrays.items()})


def write_session(out_dir: str | os.PathLike, session: SimSession,
                  board_session: SimBoardSession | None = None) -> dict[str, Path]:
    """Write a simulated session (each file atomically).

    Files in ``out_dir``:
        ``detections.npz`` (the engine's input), ``rig.json`` (the engine's
        rig, with true extrinsics), ``rig_intrinsics.json`` (the same without
        extrinsics and per-camera sizes: what a user has before
        intercalibration), ``rig_true.json``, ``truth.npz`` (all truth
        arrays), ``truth_angles.parquet`` (frame, joint, dof, method, variant,
        angle_deg), ``sim_config.json``; with a board session also
        ``board_detections.npz``, ``board.json`` (BoardSpec fields) and
        ``board_truth.npz``.

    Returns:
        name → path of every file written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}

    def p(name: str) -> Path:
        paths[name] = out / name
        return out / name

    save_detections(p("detections.npz"), session.detections)
    save_rig(p("rig.json"), session.rig)
    intr = Rig(session.rig.reference_camera, session.rig.marker_size_mm,
               {n: type(c)(c.name, c.K, c.dist, c.width, c.height) for n, c in session.rig.cameras.items()},
               {"source": "tensorhand.synth (intrinsics only)"})
    save_rig(p("rig_intrinsics.json"), intr)
    save_rig(p("rig_true.json"), session.rig_true)
    _save_npz(p("truth.npz"), session.truth)
    table = session.truth_angles()
    with atomic_path(p("truth_angles.parquet"), suffix=".parquet") as tmp:
        table.to_parquet(tmp, index=False)
    write_text_atomic(p("sim_config.json"), json.dumps(session.config.to_dict(), indent=2) + "\n")
    if board_session is not None:
        save_detections(p("board_detections.npz"), board_session.detections)
        bd = {k: getattr(board_session.board, k) for k in board_session.board.__dataclass_fields__}
        write_text_atomic(p("board.json"), json.dumps(bd, indent=2) + "\n")
        _save_npz(p("board_truth.npz"), board_session.truth)
    return paths
