"""Rendered test sessions: real video files of a simulated hand, board and checkerboard.

:func:`render_session` takes the true marker poses of :mod:`tensorhand.synth`
(hand session and board session of the same rig), renders every camera's
frames with :mod:`tensorhand.synth.render` (perspective, lens distortion,
blur, noise), writes H.264 MP4s with an AAC audio track holding claps plus
noise at a known per-camera start offset, a checkerboard video per camera
(for intrinsics), true intrinsics as OpenCV YAML, a ``session.yaml`` and the
ground truth.

Presets: :func:`small_sim_config` + ``RenderConfig()`` (fast test sessions,
integer offsets) and :func:`realistic_sim_config` + :func:`realistic_render_config`
(the issue-9 validation sessions: 5 cameras, 2560×1440, the paper's wide lens,
~26 px markers printed on paper on skin, blur, noise, fractional offsets, every
camera calibrated from its checkerboard video); ``tensorhand render-session OUT
--preset realistic``.

Convention: every camera records the *scene* from its own start time
``a_j + φ_j`` (frames; ``a_j`` an integer, ``φ_j ∈ [0, 1)`` its fractional part
when ``RenderConfig.fractional_offsets``, else 0); camera frame i is the scene
at time ``(a_j + φ_j + i) / fps`` and its audio starts at the same instant.
Session frame k is the reference camera's frame k, so the true offset (SPEC
§4.1: session frame k is camera frame ``k + offset_j``) is
``offset_j = (a_ref + φ_ref) − (a_j + φ_j)``, fractional in general. Truth
arrays (``truth.npz``) are indexed by session frame (the reference camera's
frame times); ``cam_R_marker_cam`` / ``cam_t_marker_cam`` / ``cam_visible``
(n, C, M, …) hold each camera's view at *its own* frame times (camera j's frame
i in row i), for judging the detected corners.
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
from ..video.intrinsics import Intrinsics, save_intrinsics
from .render import (QUIET_CELLS, DistortionMap, RenderCamera, background_texture, board_quad, board_texture,
                     checkerboard_poses, checkerboard_texture, clap_audio, marker_quad, marker_texture, render_view,
                     skin_texture, write_video)

__all__ = ["RenderConfig", "render_session", "small_sim_config", "realistic_sim_config", "realistic_render_config",
           "PRESETS"]


@dataclass
class RenderConfig:
    """How to render a session (the scene geometry comes from a ``SimConfig``).

    Attributes:
        n_frames: session length (frames) of the hand video; the board video has ``board_frames``.
        max_start_frames: each camera starts recording at a random scene frame in
            [0, max_start_frames] (gives the audio offsets to recover).
        sample_rate: audio rate (Hz).
        clap_s: scene time(s) of the claps (s).
        blur_sigma_px, noise_sigma: image degradation (Gaussian blur σ in px, sensor noise σ in grey levels).
        checker_cameras: cameras (names) that get a checkerboard video; ``None`` = all.
        checker_frames, checker_inner, checker_square_mm: the checkerboard video.
        calibrate_from_video: cameras whose session entry uses ``checkerboard_video``
            instead of the true-intrinsics YAML; ``"all"`` = every camera with a checkerboard video.
        audio_codec: ``aac`` or ``pcm_s16le``.
        seed: random seed of offsets, noise, backgrounds.
        fractional_offsets: each camera starts recording at a random fraction of a frame
            after its integer start frame (true offsets with fractional parts).
        motion_start_s: scene time (s) at which the hand starts to move (it is at rest
            before, then eases in over ``SimConfig.ease_s``); 0 = moves from the start of the
            scene; ``None`` = 0.5 s after the latest possible camera start (every camera
            records the hand at rest first).
        paper_margin_mm: white paper around each printed marker (mm); ``None`` = the
            renderer's ``QUIET_CELLS`` cells.
        skin_level: grey level (0 black … 1 paper white) of a skin patch drawn under each
            marker, ``None`` = no patch (markers on the background).
        skin_scale: side of the skin patch in marker sides.
        background_level: mean grey level of the background.
        crf: libx264 quality of the videos (lower = closer to the rendered frames, bigger files).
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
    calibrate_from_video: Sequence[str] | str = ()
    audio_codec: str = "aac"
    seed: int = 0
    fractional_offsets: bool = False
    motion_start_s: float | None = 0.0
    paper_margin_mm: float | None = None
    skin_level: float | None = None
    skin_scale: float = 2.0
    background_level: float = 0.45
    crf: int = 12


def small_sim_config(**changes: Any):
    """A ``SimConfig`` for small, fast rendered sessions (3 cameras, 960×540, 8 mm markers of ~32 px)."""
    from . import SimConfig

    d = dict(n_cameras=3, image_size=(960, 540), focal_px=1000.0, camera_distance_mm=250.0, camera_span_deg=40.0,
             k1=-0.15, k2=0.04, pixel_noise_px=0.0, dropout_prob=0.0, marker_size_mm=8.0, global_motion_mm=8.0,
             global_motion_deg=6.0, ease_s=0.3, min_marker_px=14.0, fov_margin_px=4.0, motion_scale=0.6)
    d.update(changes)
    return SimConfig(**d)


def realistic_sim_config(**changes: Any):
    """A ``SimConfig`` like the issue's real sessions: 5 cameras, 2560×1440, the paper's wide lens.

    9 mm markers at 250 mm with f = 900 px (the paper's 5120-px lens and field of view at half
    the resolution: k1 = −0.30, k2 = 0.10) give markers of ~26–32 px; the cameras'
    ±70° semicircle over the back of the hand gives head-on and oblique views.
    """
    from . import SimConfig

    d = dict(n_cameras=5, image_size=(2560, 1440), focal_px=900.0, camera_distance_mm=250.0, camera_span_deg=70.0,
             k1=-0.30, k2=0.10, pixel_noise_px=0.0, dropout_prob=0.0, marker_size_mm=9.0, min_marker_px=12.0,
             fov_margin_px=16.0, ease_s=1.0, motion_scale=1.0)
    d.update(changes)
    return SimConfig(**d)


def realistic_render_config(**changes: Any) -> RenderConfig:
    """A ``RenderConfig`` for :func:`realistic_sim_config`: 300 hand, 200 board, 60 checkerboard frames.

    Blur σ 0.8 px, sensor noise σ 3 grey levels, sub-frame (fractional) start offsets, markers
    printed with 1.5 mm of white paper on skin (grey 0.62) over a darker background, 0.5 s of
    rest after the last camera starts, every camera calibrated from its checkerboard video.
    """
    d = dict(n_frames=300, board_frames=200, checker_frames=60, max_start_frames=20, clap_s=(1.0, 2.2),
             blur_sigma_px=0.8, noise_sigma=3.0, fractional_offsets=True, paper_margin_mm=1.5, skin_level=0.62,
             skin_scale=2.0, background_level=0.4, calibrate_from_video="all", crf=18,
             motion_start_s=None)
    d.update(changes)
    return RenderConfig(**d)


#: name → (SimConfig factory, RenderConfig factory) for ``tensorhand render-session --preset``.
PRESETS = {"small": (small_sim_config, RenderConfig), "realistic": (realistic_sim_config, realistic_render_config)}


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

    from . import simulate_board_session, simulate_session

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

    a_hand, a_board = starts().astype(np.float64), starts().astype(np.float64)
    if rc.fractional_offsets:
        a_hand += rng.uniform(0.0, 1.0, C)
        a_board += rng.uniform(0.0, 1.0, C)
    t0 = (rc.max_start_frames + 1) / fps + 0.5 if rc.motion_start_s is None else float(rc.motion_start_s)
    n_h, n_b = rc.n_frames, rc.board_frames
    # scene times of every camera's frames, camera-major: row j*n + i = camera j's frame i
    tt_h = ((a_hand[:, None] + np.arange(n_h)[None]) / fps).reshape(-1)
    tt_b = ((a_board[:, None] + np.arange(n_b)[None]) / fps).reshape(-1)
    hand = simulate_session(cfg, time_s=tt_h - t0)
    bsess = simulate_board_session(cfg, board=board, time_s=tt_b)
    K, dist = hand.truth["K_true"], hand.truth["dist_true"]
    W, H = cfg.image_size
    cams = [RenderCamera(n, K[j], dist[j], W, H) for j, n in enumerate(names)]
    dmaps = [DistortionMap.for_camera(c) for c in cams]
    bgs = [background_texture(*dm.ideal_size, np.random.default_rng([rc.seed, 20 + j]), level=rc.background_level)
           for j, dm in enumerate(dmaps)]
    marker_ids = hand.truth["marker_ids"]
    M = len(marker_ids)
    quiet = QUIET_CELLS if rc.paper_margin_mm is None else rc.paper_margin_mm / (cfg.marker_size_mm / 6.0)
    mtex = [marker_texture(int(m), "DICT_4X4_50", quiet_cells=quiet) for m in marker_ids]
    r_skin = np.random.default_rng([rc.seed, 21])
    stex = [skin_texture(rc.skin_level, rc.skin_scale, r_skin) for _ in range(M)] if rc.skin_level is not None else []
    btex = board_texture(board)

    def _off(a: np.ndarray, j: int):
        v = float(a[ref] - a[j])
        return v if rc.fractional_offsets else int(round(v))

    offsets = {"hand": {n: _off(a_hand, j) for j, n in enumerate(names)},
               "board": {n: _off(a_board, j) for j, n in enumerate(names)}}
    sr = rc.sample_rate

    def scene_audio(t_end: float, seed: int) -> np.ndarray:
        r = np.random.default_rng([rc.seed, seed])
        n = int((t_end + 1.0) * sr)
        return clap_audio(n, sr, [int(t * sr) for t in rc.clap_s], r, noise_level=0.01)

    audio_h, audio_b = scene_audio(float(tt_h.max()), 30), scene_audio(float(tt_b.max()), 31)

    def cam_audio(scene: np.ndarray, a: float, n_frames: int, j: int, seed: int) -> np.ndarray:
        r = np.random.default_rng([rc.seed, seed, j])
        s0 = int(round(a / fps * sr))
        n = int(round(n_frames / fps * sr))
        gain = r.uniform(0.4, 1.0)
        return np.clip(gain * scene[s0:s0 + n] + r.normal(0, 0.01, n).astype(np.float32), -1, 1)

    total = C * (n_h + n_b)
    bar = tqdm(total=total, desc="render", unit="frame", disable=not progress)
    R_mc, t_mc = hand.truth["R_marker_cam"], hand.truth["t_marker_cam"]
    textures = stex + mtex
    layer = np.r_[np.zeros(len(stex)), np.ones(M)]
    for j, cam in enumerate(cams):
        r_img = np.random.default_rng([rc.seed, 40, j])

        def hand_frames():
            for i in range(n_h):
                s = j * n_h + i
                quads = marker_quad(R_mc[s, j], t_mc[s, j], cfg.marker_size_mm, mtex[0])
                if stex:
                    # the skin patch lies 0.3 mm below the paper (its marker's −z)
                    under = t_mc[s, j] - 0.3 * R_mc[s, j][:, :, 2]
                    quads = np.concatenate([marker_quad(R_mc[s, j], under, cfg.marker_size_mm, stex[0]), quads])
                yield render_view(cam, dmaps[j], bgs[j], textures, quads, r_img, rc.blur_sigma_px, rc.noise_sigma,
                                  layer=layer)
                bar.update(1)

        write_video(out / "videos" / f"{cam.name}_hand.mp4", hand_frames(), fps, W, H,
                    cam_audio(audio_h, a_hand[j], n_h, j, 50), sr, rc.audio_codec, crf=rc.crf)
        Rc, tc = _cam_pose_in_ref(bsess.truth, j)
        Rb = np.einsum("ij,fjk->fik", Rc, bsess.truth["R"])
        tb = bsess.truth["t"] @ Rc.T + tc

        def board_frames():
            for i in range(n_b):
                s = j * n_b + i
                quads = board_quad(Rb[s], tb[s], btex, board)
                yield render_view(cam, dmaps[j], bgs[j], [btex], quads, r_img, rc.blur_sigma_px, rc.noise_sigma)
                bar.update(1)

        write_video(out / "videos" / f"{cam.name}_board.mp4", board_frames(), fps, W, H,
                    cam_audio(audio_b, a_board[j], n_b, j, 51), sr, rc.audio_codec, crf=rc.crf)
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
        write_video(out / "videos" / f"{cam.name}_checker.mp4", frames, fps, W, H, None, crf=rc.crf)

    # truth, indexed by session frame (= the reference camera's frame times: rows ref*n … ref*n + n − 1)
    sl = slice(ref * n_h, (ref + 1) * n_h)
    S_all = C * n_h
    per_cam = ("R_marker_cam", "t_marker_cam", "visible")
    truth = {k: (v[sl] if isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == S_all else v)
             for k, v in hand.truth.items()}
    own = np.arange(n_h)[:, None] + (np.arange(C) * n_h)[None, :]  # (n, C) row of camera j's frame i
    cj = np.arange(C)[None, :]
    for k in per_cam:
        truth["cam_" + k] = hand.truth[k][own, cj]
    truth["time_s"] = np.arange(n_h) / fps
    truth["scene_time_s"] = tt_h[sl]
    truth["motion_start_s"] = np.float64(t0)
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
    cal_video = checker if rc.calibrate_from_video == "all" else list(rc.calibrate_from_video)
    for n in names:
        e = {"hand_video": f"videos/{n}_hand.mp4", "board_video": f"videos/{n}_board.mp4"}
        if n in cal_video:
            if n not in checker:
                raise InputError(f"render_session: camera {n!r} calibrates from video but has no checkerboard video")
            e["checkerboard_video"] = f"videos/{n}_checker.mp4"
        else:
            e["intrinsics"] = f"calib/{n}.yaml"
        sess["cameras"][n] = e
    write_text_atomic(out / "session.yaml", "# rendered by tensorhand.synth.rendered.render_session\n"
                      + yaml.safe_dump(sess, sort_keys=False))
    info = {"offsets": offsets, "start_frames": {"hand": a_hand.tolist(), "board": a_board.tolist()},
            "fractional_offsets": bool(rc.fractional_offsets), "motion_start_s": t0,
            "render_config": {k: (list(v) if isinstance(v, (tuple, list)) else v) for k, v in vars(rc).items()},
            "K": K.tolist(), "dist": dist.tolist(), "camera_names": names, "sim_config": cfg.to_dict(),
            "checker_cameras": checker}
    write_text_atomic(out / "truth_render.json", json.dumps(info, indent=1))
    return {"session_yaml": out / "session.yaml", "offsets": offsets, "K": K, "dist": dist, "camera_names": names,
            "truth": truth, "layout": hand.layout}
