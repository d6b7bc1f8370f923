"""Renderer: geometry of the rendered markers against their projection (truth not from the detector)."""

import cv2
import numpy as np
import pytest

from tensorhand.video.detect import DetectorSettings, detect_markers, make_detector
from tensorhand.synth.render import (DistortionMap, RenderCamera, background_texture, board_quad, board_texture,
                                     marker_corners_3d, marker_quad, marker_texture, project_truth, render_view)
from tensorhand.board import BoardSpec

CAM = RenderCamera("c", [[800, 0, 479.5], [0, 800, 269.5], [0, 0, 1]], [-0.25, 0.08, 0, 0, 0], 960, 540)


def _rot(rv):
    return cv2.Rodrigues(np.asarray(rv, float))[0]


def test_distortion_map_inverts_projection():
    dm = DistortionMap.for_camera(CAM)
    rng = np.random.default_rng(0)
    px = rng.uniform([0, 0], [959, 539], (200, 2)).astype(int)
    src = np.stack([dm.map_x[px[:, 1], px[:, 0]], dm.map_y[px[:, 1], px[:, 0]]], -1).astype(np.float64)
    # ideal-canvas pixel -> ray -> distorted projection must land on the output pixel
    Ki = dm.K_ideal
    rays = np.concatenate([(src - Ki[:2, 2]) / [Ki[0, 0], Ki[1, 1]], np.ones((len(src), 1))], 1)
    back = project_truth(rays, CAM)
    assert np.abs(back - px).max() < 2e-3


def test_rendered_markers_detected_where_projected():
    dm = DistortionMap.for_camera(CAM)
    rng = np.random.default_rng(1)
    bg = background_texture(*dm.ideal_size, rng)
    flip = np.diag([1.0, -1.0, -1.0])  # marker z toward the camera
    R = np.stack([_rot(rng.uniform(-0.5, 0.5, 3)) @ flip for _ in range(6)])
    t = np.stack([[x, y, 260.0] for x in (-120, 0, 120) for y in (-50, 50)])
    tex = [marker_texture(i) for i in range(6)]
    img = render_view(CAM, dm, bg, tex, marker_quad(R, t, 20.0, tex[0]), rng)
    truth = project_truth(marker_corners_3d(R, t, 20.0), CAM)
    ds = DetectorSettings()  # the default refinement, applied as the pipeline applies it
    c = detect_markers(img, make_detector(ds), range(6), corner_refinement=ds.corner_refinement)
    ok = np.isfinite(c).all((1, 2))
    assert ok.sum() == 6
    err = np.linalg.norm(c - truth, axis=-1)
    assert np.median(err) < 0.4 and err.max() < 1.0


def test_backfacing_marker_not_drawn():
    dm = DistortionMap.for_camera(CAM)
    rng = np.random.default_rng(2)
    bg = np.full((dm.ideal_size[1], dm.ideal_size[0]), 0.5, np.float32)
    tex = [marker_texture(0)]
    img = render_view(CAM, dm, bg, tex, marker_quad(np.eye(3)[None], np.array([[0, 0, 250.0]]), 20, tex[0]), rng,
                      noise_sigma=0)
    assert img.std() < 1.0  # z away from the camera: the back of the marker, nothing drawn


def test_rendered_board_detected():
    dm = DistortionMap.for_camera(CAM)
    rng = np.random.default_rng(3)
    bg = background_texture(*dm.ideal_size, rng)
    b = BoardSpec()
    bt = board_texture(b)
    Rb, tb = _rot([0.4, 0.3, 0.1]), np.array([-50.0, -60.0, 300.0])
    img = render_view(CAM, dm, bg, [bt], board_quad(Rb[None], tb[None], bt, b), rng)
    ds = DetectorSettings()
    c = detect_markers(img, make_detector(ds), b.marker_ids, corner_refinement=ds.corner_refinement)
    truth = project_truth(np.einsum("ij,mkj->mki", Rb, b.marker_corners()) + tb, CAM)
    ok = np.isfinite(c).all((1, 2))
    assert ok.sum() == len(b.marker_ids)
    # board markers sit close to the chessboard squares: the sub-pixel refinement is pulled ~0.5 px inward
    assert np.median(np.linalg.norm(c - truth, axis=-1)) < 0.8


def test_downscaled_detection_refined_at_full_resolution():
    dm = DistortionMap.for_camera(CAM)
    rng = np.random.default_rng(4)
    bg = background_texture(*dm.ideal_size, rng)
    flip = np.diag([1.0, -1.0, -1.0])
    R = np.stack([_rot(rng.uniform(-0.4, 0.4, 3)) @ flip for _ in range(6)])
    t = np.stack([[x, y, 240.0] for x in (-110, 0, 110) for y in (-45, 45)])
    tex = [marker_texture(i) for i in range(6)]
    img = render_view(CAM, dm, bg, tex, marker_quad(R, t, 20.0, tex[0]), rng)
    truth = project_truth(marker_corners_3d(R, t, 20.0), CAM)
    ds = DetectorSettings()
    full = detect_markers(img, make_detector(ds), range(6), corner_refinement=ds.corner_refinement)
    half = detect_markers(img, make_detector(ds), range(6), downscale=2.0, corner_refinement=ds.corner_refinement)
    assert np.isfinite(half).all()
    e_full = np.linalg.norm(full - truth, axis=-1)
    e_half = np.linalg.norm(half - truth, axis=-1)
    assert np.median(e_half) < 0.5 and np.median(e_half) < np.median(e_full) + 0.15


def test_fractional_offsets_truth_and_audio(tmp_path):
    """Sub-frame camera starts: truth_render.json holds fractional offsets that the audio confirms,
    truth.npz is the scene at the reference camera's frame times, cam_* at each camera's own."""
    import json

    from tensorhand.synth.rendered import RenderConfig, render_session, small_sim_config
    from tensorhand.video.sync import audio_offsets

    cfg = small_sim_config(n_cameras=2, image_size=(320, 180), focal_px=333.0, seed=4)
    rc = RenderConfig(n_frames=66, board_frames=2, checker_cameras=[], fractional_offsets=True, motion_start_s=None,
                      paper_margin_mm=1.5, skin_level=0.6, blur_sigma_px=0.0, noise_sigma=0.0, seed=4)
    info = render_session(tmp_path, cfg, rc)
    tr = json.loads((tmp_path / "truth_render.json").read_text())
    a = np.asarray(tr["start_frames"]["hand"])
    assert np.all(a % 1 != 0)  # fractional starts
    off = info["offsets"]["hand"]
    assert off["cam1"] == pytest.approx(a[1] - a[1]) and off["cam0"] == pytest.approx(a[1] - a[0])
    r = audio_offsets({n: tmp_path / f"videos/{n}_hand.mp4" for n in ("cam0", "cam1")}, "cam1", cfg.fps)
    assert r.offsets_exact["cam0"] == pytest.approx(off["cam0"], abs=0.02)
    t = np.load(tmp_path / "truth.npz")
    assert t["cam_R_marker_cam"].shape[:2] == (66, 2)
    np.testing.assert_allclose(t["cam_R_marker_cam"][:, 1], t["R_marker_cam"][:, 1], atol=1e-6)  # cam1 = reference
    np.testing.assert_allclose(t["scene_time_s"], (a[1] + np.arange(66)) / cfg.fps)
    # the hand rests until 0.5 s after the latest possible start: session frame 0 is the resting pose
    assert float(t["motion_start_s"]) > t["scene_time_s"][0]
    np.testing.assert_allclose(t["joint_angles_kinematic"][0], 0.0, atol=1e-12)


def test_realistic_preset():
    from tensorhand.synth.rendered import realistic_render_config, realistic_sim_config

    cfg, rc = realistic_sim_config(seed=3), realistic_render_config(n_frames=10)
    assert cfg.n_cameras == 5 and cfg.image_size == (2560, 1440) and cfg.marker_size_mm == 9.0
    assert rc.fractional_offsets and rc.calibrate_from_video == "all" and rc.n_frames == 10
    assert 24 <= cfg.focal_px * cfg.marker_size_mm / cfg.camera_distance_mm <= 34  # head-on marker side (px)


def test_render_session_cli_realistic_preset(tmp_path):
    """``--preset realistic`` (shrunk to 2 cameras, 320×180, 3 frames): every camera calibrates from its
    checkerboard video, offsets are fractional, the options override the preset."""
    import json

    from tensorhand.cli import main
    from tensorhand.video.session import load_session

    out = tmp_path / "s"
    assert main(["render-session", str(out), "--preset", "realistic", "--cameras", "2", "--frames", "3",
                 "--board-frames", "2", "--checker-frames", "3", "--size", "320x180", "--seed", "1"]) == 0
    s = load_session(out / "session.yaml")
    assert s.camera_names == ["cam0", "cam1"]
    assert all(c.checkerboard_video is not None and c.checkerboard_video.exists() for c in s.cameras.values())
    tr = json.loads((out / "truth_render.json").read_text())
    assert tr["fractional_offsets"] and tr["sim_config"]["image_size"] == [320, 180]
    assert tr["sim_config"]["focal_px"] == pytest.approx(900.0 * 320 / 2560)
    assert any(v % 1 != 0 for v in tr["start_frames"]["hand"])
