"""Rendered test sessions: real video files of a simulated hand, board and checkerboard.

:func:`render_session` takes the true marker poses of :mod:`tensorhand.synth`
(hand session and board session of the same rig), renders every camera's
frames with :mod:`tensorhand.video.render` (perspective, lens distortion,
blur, noise), writes H.264 MP4s with an AAC audio track holding claps plus
noise at a known per-camera start offset, a checkerboard video per camera
(for intrinsics), true intrinsics as OpenCV YAML, a ``session.yaml`` and the
ground truth.

Convention: every camera records the *scene* from its own start frame
``a_j``; camera frame i is scene frame ``a_j + i``. Session frame k is the
reference camera's frame k, so the true offset (SPEC §4.1) is
``offset_j = a_ref − a_j``. Truth arrays (``truth.npz``) are indexed by
session frame.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import yaml

from ..board import BoardSpec
from ..errors import InputError
from ..io._atomic import atomic_path, write_text_atomic
from .intrinsics import Intrinsics, save_intrinsics
from .render import (DistortionMap, RenderCamera, background_texture, board_quad, board_texture, checkerboard_poses,
                     checkerboard_texture, clap_audio, marker_quad, marker_texture, render_view, write_video)

__all__ = ["RenderConfig", "render_session", "small_sim_config"]


@dataclass
class RenderConfig:
    """How to render a session (the scene geometry comes from a ``SimConfig``).

    Attributes:
        n_frames: session length (frames) of the hand video; the board video has ``board_frames``.
        max_start_frames: each camera starts recording at a random scene frame in
            [0, max_start_frames] (gives the audio offsets to recover).
        sample_rate: audio rate (Hz).
        clap_s: scene time(s) of the claps (s).
        blur_sigma_px, noise_sigma: image degradation.
        checker_cameras: cameras (names) that get a checkerboard video; ``None`` = all.
        checker_frames, checker_inner, checker_square_mm: the checkerboard video.
        calibrate_from_video: cameras whose session entry uses ``checkerboard_video``
            instead of the true-intrinsics YAML.
        audio_codec: ``aac`` or ``pcm_s16le``.
        seed: random seed of offsets, noise, backgrounds.
    """

    n_frames: int = 75
    board_frames: int = 60
    max_start_frames: int = 12
    sample_rate: int = 48000
    clap_s: Sequence[float] = (0.6, 1.5)
    blur_sigma_px: float = 0.6
    noise_sigma: float = 2.0
    checker_cameras: Sequence[str] | None = None
    checker_frames: int = 30
    checker_inner: tuple[int, int] = (9, 6)
    checker_square_mm: float = 20.0
    calibrate_from_video: Sequence[str] = ()
    audio_codec: str = "aac"
    seed: int = 0


def small_sim_config(**changes: Any):
    """A ``SimConfig`` for small, fast rendered sessions (3 cameras, 960×540, 8 mm markers of ~32 px)."""
    from ..synth import SimConfig

    d = dict(n_cameras=3, image_size=(960, 540), focal_px=1000.0, camera_distance_mm=250.0, camera_span_deg=40.0,
             k1=-0.15, k2=0.04, pixel_noise_px=0.0, dropout_prob=0.0, marker_size_mm=8.0, global_motion_mm=8.0,
             global_motion_deg=6.0, ease_s=0.3, min_marker_px=14.0, fov_margin_px=4.0, motion_scale=0.6)
    d.update(changes)
    return SimConfig(**d)


def _cam_pose_in_ref(truth: dict, j: int) -> tuple[np.ndarray, np.ndarray]:
    """(R_cam_ref (3,3), t (3,)): RCS → camera j, from P_ref = R_to_ref p_cam − T_to_ref."""
    R = truth["R_to_ref"][j]
    T = truth["T_to_ref"][j]
    return R.T, R.T @ T


def render_session(
    out_dir: str | os.PathLike,
    sim_config=None,
    render: RenderConfig | None = None,
    board: BoardSpec | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Render a complete session to ``out_dir``.

    Files: ``videos/<cam>_hand.mp4``, ``videos/<cam>_board.mp4``,
    ``videos/<cam>_checker.mp4``, ``calib/<cam>.yaml`` (true intrinsics),
    ``session.yaml``, ``truth.npz`` (synth hand truth, session frames),
    ``truth_render.json`` (true offsets, intrinsics, render settings).

    Returns:
        dict with ``session_yaml`` (path), ``offsets`` ({hand: {cam: k}, board: {...}}),
        ``K`` (C, 3, 3) and ``dist`` true intrinsics, ``camera_names``, ``truth`` (dict of arrays).
    """
    from tqdm.auto import tqdm

    from ..synth import simulate_board_session, simulate_session

    rc = render or RenderConfig()
    cfg = sim_config or small_sim_config()
    board = board or BoardSpec(marker_mm=cfg.marker_size_mm, square_mm=round(cfg.marker_size_mm * 4 / 3, 3))
    out = Path(out_dir)
    (out / "videos").mkdir(parents=True, exist_ok=True)
    (out / "calib").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([rc.seed, 11])
    C = cfg.n_cameras
    names = cfg.camera_names
    ref = cfg.reference_index
    fps = cfg.fps

    def starts() -> np.ndarray:
        a = rng.integers(0, rc.max_start_frames + 1, C)
        return a

    a_hand, a_board = starts(), starts()
    S_hand = rc.n_frames + rc.max_start_frames + 1
    S_board = rc.board_frames + rc.max_start_frames + 1
    hand = simulate_session(cfg.replace(n_frames=S_hand))
    bsess = simulate_board_session(cfg.replace(n_frames=S_hand), board=board, n_frames=S_board)
    K, dist = hand.truth["K_true"], hand.truth["dist_true"]
    W, H = cfg.image_size
    cams = [RenderCamera(n, K[j], dist[j], W, H) for j, n in enumerate(names)]
    dmaps = [DistortionMap.for_camera(c) for c in cams]
    bgs = [background_texture(*dm.ideal_size, np.random.default_rng([rc.seed, 20 + j])) for j, dm in enumerate(dmaps)]
    marker_ids = hand.truth["marker_ids"]
    mtex = [marker_texture(int(m), "DICT_4X4_50") for m in marker_ids]
    btex = board_texture(board)
    offsets = {"hand": {n: int(a_hand[ref] - a_hand[j]) for j, n in enumerate(names)},
               "board": {n: int(a_board[ref] - a_board[j]) for j, n in enumerate(names)}}
    sr = rc.sample_rate

    def scene_audio(S: int, seed: int) -> np.ndarray:
        r = np.random.default_rng([rc.seed, seed])
        n = int((S / fps + 1.0) * sr)
        return clap_audio(n, sr, [int(t * sr) for t in rc.clap_s], r, noise_level=0.01)

    audio_h, audio_b = scene_audio(S_hand, 30), scene_audio(S_board, 31)

    def cam_audio(scene: np.ndarray, a: int, n_frames: int, j: int, seed: int) -> np.ndarray:
        r = np.random.default_rng([rc.seed, seed, j])
        s0 = int(round(a / fps * sr))
        n = int(round(n_frames / fps * sr))
        gain = r.uniform(0.4, 1.0)
        return np.clip(gain * scene[s0:s0 + n] + r.normal(0, 0.01, n).astype(np.float32), -1, 1)

    total = C * (rc.n_frames + rc.board_frames)
    bar = tqdm(total=total, desc="render", unit="frame", disable=not progress)
    R_mc, t_mc = hand.truth["R_marker_cam"], hand.truth["t_marker_cam"]
    for j, cam in enumerate(cams):
        r_img = np.random.default_rng([rc.seed, 40, j])

        def hand_frames():
            for i in range(rc.n_frames):
                s = a_hand[j] + i
                quads = marker_quad(R_mc[s, j], t_mc[s, j], cfg.marker_size_mm, mtex[0])
                yield render_view(cam, dmaps[j], bgs[j], mtex, quads, r_img, rc.blur_sigma_px, rc.noise_sigma)
                bar.update(1)

        write_video(out / "videos" / f"{cam.name}_hand.mp4", hand_frames(), fps, W, H,
                    cam_audio(audio_h, a_hand[j], rc.n_frames, j, 50), sr, rc.audio_codec)
        Rc, tc = _cam_pose_in_ref(bsess.truth, j)
        Rb = np.einsum("ij,fjk->fik", Rc, bsess.truth["R"])
        tb = bsess.truth["t"] @ Rc.T + tc

        def board_frames():
            for i in range(rc.board_frames):
                s = a_board[j] + i
                quads = board_quad(Rb[s], tb[s], btex, board)
                yield render_view(cam, dmaps[j], bgs[j], [btex], quads, r_img, rc.blur_sigma_px, rc.noise_sigma)
                bar.update(1)

        write_video(out / "videos" / f"{cam.name}_board.mp4", board_frames(), fps, W, H,
                    cam_audio(audio_b, a_board[j], rc.board_frames, j, 51), sr, rc.audio_codec)
        save_intrinsics(out / "calib" / f"{cam.name}.yaml", Intrinsics(K[j], dist[j], W, H, 0.0, 0))
    bar.close()
    checker = list(names if rc.checker_cameras is None else rc.checker_cameras)
    ctex = checkerboard_texture(rc.checker_inner, rc.checker_square_mm)
    for j, cam in enumerate(cams):
        if cam.name not in checker:
            continue
        r = np.random.default_rng([rc.seed, 60, j])
        Rs, ts = checkerboard_poses(cam, rc.checker_inner, rc.checker_square_mm, rc.checker_frames, r)
        nx, ny = rc.checker_inner
        mx = (ctex.extent_mm[0] - (nx + 1) * rc.checker_square_mm) / 2
        q = np.array([[-mx, -mx, 0], [ctex.extent_mm[0] - mx, -mx, 0], [ctex.extent_mm[0] - mx,
                                                                          ctex.extent_mm[1] - mx, 0],
                      [-mx, ctex.extent_mm[1] - mx, 0]])
        quads = np.einsum("nij,kj->nki", Rs, q) + ts[:, None]
        frames = (render_view(cam, dmaps[j], bgs[j], [ctex], quads[i:i + 1], r, rc.blur_sigma_px, rc.noise_sigma,
                              shading=False) for i in range(len(Rs)))
        write_video(out / "videos" / f"{cam.name}_checker.mp4", frames, fps, W, H, None)

    # truth, indexed by session frame (= reference camera frame)
    sl = slice(int(a_hand[ref]), int(a_hand[ref]) + rc.n_frames)
    keys_f = [k for k, v in hand.truth.items() if isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == S_hand
              and k not in ("R_marker_cam", "t_marker_cam", "visible")]
    truth = {k: (hand.truth[k][sl] if k in keys_f else hand.truth[k]) for k in hand.truth}
    truth["R_marker_cam"] = hand.truth["R_marker_cam"][sl]
    truth["t_marker_cam"] = hand.truth["t_marker_cam"][sl]
    truth["visible"] = hand.truth["visible"][sl]
    truth["time_s"] = np.arange(rc.n_frames) / fps
    with atomic_path(out / "truth.npz", suffix=".npz") as tmp:
        np.savez_compressed(tmp, **{k: np.asarray(v) for k, v in truth.items()})
    sess = {
        "fps": float(fps),
        "reference_camera": names[ref],
        "layout": hand.layout.name,
        "dictionary": "DICT_4X4_50",
        "marker_size_mm": float(cfg.marker_size_mm),
        "board": {"squares_x": board.squares_x, "squares_y": board.squares_y, "square_mm": board.square_mm,
                  "marker_mm": board.marker_mm, "dictionary": board.dictionary, "legacy": board.legacy,
                  "spacing_mm": board.true_spacing_mm},
        "sync": "audio",
        "checkerboard": {"inner": list(rc.checker_inner), "square_mm": float(rc.checker_square_mm)},
        "cameras": {},
    }
    for n in names:
        e = {"hand_video": f"videos/{n}_hand.mp4", "board_video": f"videos/{n}_board.mp4"}
        if n in rc.calibrate_from_video:
            if n not in checker:
                raise InputError(f"render_session: camera {n!r} calibrates from video but has no checkerboard video")
            e["checkerboard_video"] = f"videos/{n}_checker.mp4"
        else:
            e["intrinsics"] = f"calib/{n}.yaml"
        sess["cameras"][n] = e
    write_text_atomic(out / "session.yaml", "# rendered by tensorhand.video.rendered.render_session\n"
                      + yaml.safe_dump(sess, sort_keys=False))
    info = {"offsets": offsets, "start_frames": {"hand": a_hand.tolist(), "board": a_board.tolist()},
            "K": K.tolist(), "dist": dist.tolist(), "camera_names": names, "sim_config": cfg.to_dict(),
            "checker_cameras": checker}
    write_text_atomic(out / "truth_render.json", json.dumps(info, indent=1))
    return {"session_yaml": out / "session.yaml", "offsets": offsets, "K": K, "dist": dist, "camera_names": names,
            "truth": truth, "layout": hand.layout}
