"""Edge-line marker corners (tensorhand.video.corners) against rendered truth and on real video."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from tensorhand.errors import ShapeError
from tensorhand.video.corners import refine_corners_edges
from tensorhand.video.detect import DetectorSettings, detect_markers, make_detector

DATA = Path(__file__).resolve().parents[1] / "data" / "aruco_lib_testdata" / "single"
SIZE_MM = 9.0


def _rot(v) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(v, np.float64))[0]


@pytest.fixture(scope="module")
def rendered_markers():
    """Two 1280×720 images of 15 markers each (~24–30 px, tilts 0–60°, blur, noise, lens distortion)."""
    from tensorhand.synth.render import (DistortionMap, RenderCamera, background_texture, marker_corners_3d,
                                         marker_quad, marker_texture, project_truth, render_view)

    W, H, f = 1280, 720, 700.0
    cam = RenderCamera("c", [[f, 0, W / 2 - 0.5 + 2.7], [0, f, H / 2 - 0.5 - 1.9], [0, 0, 1]],
                       [-0.25, 0.06, 0, 0, 0], W, H)
    dm = DistortionMap.for_camera(cam)
    tex = [marker_texture(m) for m in range(15)]
    out = []
    for k in range(2):
        rng = np.random.default_rng(100 + k)
        Rs, ts, tilts = [], [], []
        for i in range(15):
            gx, gy = i % 5, i // 5
            px = np.array([W * (0.2 + 0.15 * gx), H * (0.25 + 0.25 * gy)]) + rng.uniform(-20, 20, 2)
            xn = cv2.undistortPoints(px.reshape(1, 1, 2), cam.K, cam.dist).reshape(2)
            z = f * SIZE_MM / rng.uniform(24, 30)
            tilt = 0.0 if i % 5 == 0 else rng.uniform(0, 60)
            phi = rng.uniform(0, 2 * np.pi)
            R = np.diag([1.0, -1, -1]) @ _rot([np.cos(phi) * np.radians(tilt), np.sin(phi) * np.radians(tilt), 0]) \
                @ _rot([0, 0, rng.uniform(-np.pi, np.pi)])
            Rs.append(R)
            ts.append(z * np.array([xn[0], xn[1], 1.0]))
            tilts.append(tilt)
        R, t = np.stack(Rs), np.stack(ts)
        img = render_view(cam, dm, background_texture(*dm.ideal_size, rng), tex, marker_quad(R, t, SIZE_MM, tex[0]),
                          rng, blur_sigma_px=rng.uniform(0.6, 1.0), noise_sigma=2.0)
        out.append((img, project_truth(marker_corners_3d(R, t, SIZE_MM), cam)))
    return out


def _errors(rendered_markers, settings: DetectorSettings):
    det = make_detector(settings)
    err, inward, n = [], [], 0
    for img, truth in rendered_markers:
        c = detect_markers(img, det, range(15), settings.downscale, settings.corner_refinement).astype(np.float64)
        ok = np.isfinite(c).all((1, 2))
        n += int(ok.sum())
        diag = truth.mean(1, keepdims=True) - truth
        diag /= np.linalg.norm(diag, axis=-1, keepdims=True)
        err.append(np.linalg.norm(c - truth, axis=-1)[ok].ravel())
        inward.append(np.einsum("kci,kci->kc", c - truth, diag)[ok].ravel())
    return np.concatenate(err), np.concatenate(inward), n


def test_edge_corners_unbiased_against_rendered_truth(rendered_markers):
    e_sub, b_sub, n_sub = _errors(rendered_markers, DetectorSettings(corner_refinement="subpix"))
    e_edge, b_edge, n_edge = _errors(rendered_markers, DetectorSettings())  # the default: edges
    print(f"subpix: n {n_sub} median {np.median(e_sub):.3f} bias {b_sub.mean():.3f}; "
          f"edges: n {n_edge} median {np.median(e_edge):.3f} bias {b_edge.mean():.3f}")
    assert DetectorSettings().corner_refinement == "edges"
    assert n_edge >= 24 and n_edge >= n_sub  # 30 rendered (OpenCV misses a few small tilted ones)
    assert abs(b_edge.mean()) < 0.1  # OpenCV's subpix sits inside the square
    assert b_sub.mean() > 0.3
    assert np.median(e_edge) < 0.5 * np.median(e_sub)
    assert np.percentile(e_edge, 90) < np.percentile(e_sub, 90)


def test_edge_corners_after_downscale(rendered_markers):
    e_full, _, n_full = _errors(rendered_markers, DetectorSettings())
    e_half, b_half, n_half = _errors(rendered_markers, DetectorSettings(downscale=1.5))
    print(f"full: n {n_full} median {np.median(e_full):.3f}; 1.5x down: n {n_half} median {np.median(e_half):.3f} "
          f"bias {b_half.mean():.3f}")
    assert n_half >= 0.75 * n_full  # detection at lower resolution misses some small markers
    assert np.median(e_half) < 1.3 * np.median(e_full) and abs(b_half.mean()) < 0.15


def test_degenerate_input_keeps_the_input_corners():
    rng = np.random.default_rng(0)
    flat = np.full((200, 300), 128, np.uint8)
    quads = np.array([[[50, 50], [90, 52], [88, 92], [48, 90]],  # no marker there
                      [[-30, 10], [10, 10], [10, 50], [-30, 50]],  # partly off the image
                      [[np.nan] * 2] * 4], np.float64)
    out, ok = refine_corners_edges(flat, quads, return_ok=True)
    assert not ok.any()
    np.testing.assert_array_equal(out[:2], quads[:2])
    assert np.isnan(out[2]).all()
    noisy = rng.normal(128, 40, (200, 300)).clip(0, 255).astype(np.uint8)
    out, ok = refine_corners_edges(noisy, quads[:1], return_ok=True)
    assert np.allclose(out[~ok], quads[:1][~ok]) and (np.abs(out - quads[:1]).max() <= 3.0)
    assert refine_corners_edges(flat, np.zeros((0, 4, 2))).shape == (0, 4, 2)
    with pytest.raises(ShapeError):
        refine_corners_edges(flat, np.zeros((3, 2)))


def _real_frames(step: int = 6):
    cap = cv2.VideoCapture(str(DATA / "video.avi"))
    i = 0
    while True:
        ok, fr = cap.read()
        if not ok:
            break
        if i % step == 0:
            yield cv2.cvtColor(fr, cv2.COLOR_BGR2GRAY)
        i += 1


def test_real_video_edges_close_to_opencv_and_pose_not_worse():
    """Real webcam video (6 coplanar markers of one sheet, 70–100 px): no truth, so consistency checks.

    The edge corners stay within a fraction of a pixel of OpenCV's sub-pixel corners; the
    IPPE square fit residual and the frame-to-frame stability of the distances between the
    marker centres (a rigid sheet; in marker sides, so a size error shows) are not worse.
    """
    fs = cv2.FileStorage(str(DATA / "intrinsics.yml"), cv2.FILE_STORAGE_READ)
    K, dist = fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat()
    obj = np.array([[-0.5, 0.5, 0], [0.5, 0.5, 0], [0.5, -0.5, 0], [-0.5, -0.5, 0]])
    methods = ("subpix", "edges")
    dets = {m: make_detector(DetectorSettings(dictionary="DICT_ARUCO_ORIGINAL", corner_refinement=m))
            for m in methods}
    diff, resid, pair = [], {m: [] for m in methods}, {m: [] for m in methods}
    for g in _real_frames():
        res = {m: detect_markers(g, d, range(1024), 1.0, m).astype(np.float64) for m, d in dets.items()}
        vis = np.isfinite(res["subpix"]).all((1, 2)) & np.isfinite(res["edges"]).all((1, 2))
        diff.append(np.linalg.norm(res["edges"][vis] - res["subpix"][vis], axis=-1).ravel())
        for m in methods:
            ts = []
            for k in np.flatnonzero(vis):
                _, _, tv, err = cv2.solvePnPGeneric(obj, res[m][k].reshape(4, 1, 2), K, dist,
                                                    flags=cv2.SOLVEPNP_IPPE_SQUARE)
                resid[m].append(float(np.ravel(err)[0]))
                ts.append(tv[0].ravel())
            if vis.sum() == 6:
                t = np.array(ts)
                pair[m].append(np.linalg.norm(t[:, None] - t[None], axis=-1)[np.triu_indices(6, 1)])
    diff = np.concatenate(diff)
    assert diff.size > 300 and np.median(diff) < 0.75 and np.percentile(diff, 90) < 2.0
    assert np.median(resid["edges"]) < np.median(resid["subpix"]) + 0.1
    cv = {m: (np.std(pair[m], 0) / np.mean(pair[m], 0)).mean() for m in methods}
    assert len(pair["edges"]) >= 10 and cv["edges"] < 1.15 * cv["subpix"]
