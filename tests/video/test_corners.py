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


def test_sampler_matches_remap_of_the_float_image():
    """Both sampling paths (float32 crop + remap, uint8 gather) give cv2.remap's values on the whole float image."""
    from tensorhand.video.corners import _Sampler

    rng = np.random.default_rng(3)
    wide = rng.integers(0, 256, (120, 400), dtype=np.uint8)
    # a padded-row view, a contiguous image, a view with non-contiguous rows
    for img in (wide[:, :300], np.ascontiguousarray(wide[:, :300]), np.ascontiguousarray(wide[:, :300].T).T):
        ref_img = img.astype(np.float32)
        H, W = img.shape
        # points over the image and a few px beyond each border (replicated)
        x = rng.uniform(-3, W + 2, (8, 50))
        y = rng.uniform(-3, H + 2, (8, 50))
        ref = cv2.remap(ref_img, x.astype(np.float32), y.astype(np.float32), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
        crop = _Sampler(img)
        crop.crop_px_per_point = 1e9  # always the crop
        gather = _Sampler(img)
        gather.crop_px_per_point = 0  # always the gather
        np.testing.assert_allclose(crop(x, y), ref, atol=1e-3)
        np.testing.assert_allclose(gather(x, y), ref, atol=1e-3)
        assert crop.crop is not None and gather.crop is None
        # a small cluster of points: the crop covers it, and a later pass inside it reuses the crop
        cx, cy = rng.uniform(40, 60, (4, 20)), rng.uniform(30, 50, (4, 20))
        s = _Sampler(img)
        np.testing.assert_allclose(s(cx, cy), cv2.remap(ref_img, cx.astype(np.float32), cy.astype(np.float32),
                                                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE), atol=1e-3)
        first = s.crop
        assert first[4].size < img.size
        s(cx + 1.5, cy - 1.5)
        assert s.crop is first


def test_phi_table_matches_ndtr():
    from scipy.special import ndtr

    from tensorhand.video.corners import _PHI_SCALE, _PHI_ZMAX, _phi_table

    z = np.random.default_rng(4).uniform(-10, 10, (50, 200)).astype(np.float32)
    u = (z.astype(np.float64) + _PHI_ZMAX) * _PHI_SCALE
    phi = cv2.remap(_phi_table(), u.astype(np.float32), np.zeros_like(u, np.float32), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    assert np.abs(phi - ndtr(z.astype(np.float64))).max() < 1e-6


def _model_shift_full_search(sample, c, cells_across=6, quiet_cells=0.5, n_along=12, n_across=16, trim=0.18,
                             min_contrast=8.0, reach=4.0):
    """The model pass as a search over the whole (shift, blur) grid (the way 69be1a2 ran it)."""
    from tensorhand.video import corners as C

    pr = C._sample_profiles(sample, c, cells_across, quiet_cells, n_along, n_across, trim, reach)
    K, _, R, N = pr["y"].shape
    E = 4 * K
    y, d, q, cell = pr["y"].reshape(E, R, N), pr["d"].reshape(E, N), pr["q"].reshape(E), pr["cell"].reshape(E)
    ysum, yy = y.sum(1), (y * y).sum((1, 2))[:, None]
    gd, gs = np.meshgrid(C._SHIFT[::2], C._SIGMA, indexing="ij")
    rss1 = C._model_rss(y, ysum, yy, d, q, cell, np.broadcast_to(gd.ravel(), (E, gd.size)),
                        np.broadcast_to(gs.ravel(), (E, gs.size)), min_contrast)
    sig = gs.ravel()[np.argmin(rss1, axis=1)]
    rss = C._model_rss(y, ysum, yy, d, q, cell, np.broadcast_to(C._SHIFT, (E, C._SHIFT.size)),
                       np.broadcast_to(sig[:, None], (E, C._SHIFT.size)), min_contrast)
    e = np.arange(E)
    i0 = np.argmin(rss, axis=1)
    ic = np.clip(i0, 1, C._SHIFT.size - 2)
    r_m, r_c, r_p = (rss[e, ic + k] for k in (-1, 0, 1))
    with np.errstate(invalid="ignore"):
        den = r_m - 2 * r_c + r_p
        ok_par = np.isfinite(den) & (den > 0)
        frac = np.where(ok_par, 0.5 * (r_m - r_p) / np.where(ok_par, den, 1.0), 0.0)
    delta = C._SHIFT[ic] + np.clip(frac, -1, 1) * (C._SHIFT[1] - C._SHIFT[0])
    ok = np.isfinite(rss[e, i0]) & (i0 > 0) & (i0 < C._SHIFT.size - 1) & pr["inside"].reshape(E, R).all(-1)
    return np.where(ok, delta, 0.0).reshape(K, 4), ok.reshape(K, 4)


def test_model_pass_search_equals_the_full_grid_search(rendered_markers):
    """The model pass's partial search (blurs walked outwards, two fine shifts) finds the full grid's optimum."""
    from tensorhand.video import corners as C

    det = make_detector(DetectorSettings())
    n = 0
    for img, _ in rendered_markers:
        corners, ids, _ = det.detectMarkers(img)
        c0 = np.stack([np.asarray(x, np.float64).reshape(4, 2) for x in corners])
        sample = C._Sampler(img)
        c = c0
        for _ in range(2):  # the corners the model pass starts from in refine_corners_edges
            lines, _ = C._fit_edges(sample, c, 6, 0.5, 12, 16, 0.18, 8.0, 4.0)
            c = C._intersect(lines)[0]
        for cc in (c, c0):  # and from OpenCV's unrefined corners: a rougher start, more edges off the grid
            d_fast, ok_fast, *_ = C._model_shift(sample, cc, 6, 0.5, 12, 16, 0.18, 8.0, 4.0)
            d_full, ok_full = _model_shift_full_search(sample, cc)
            np.testing.assert_array_equal(ok_fast, ok_full)
            np.testing.assert_allclose(d_fast, d_full, atol=1e-6)
            n += int(ok_full.sum())
    assert n >= 100  # most of the 2 × 2 × 60 edges have a model fit


def test_many_markers_refine_as_each_alone(rendered_markers):
    """A batch of hundreds of quads (the model pass then splits its table lookups) gives each quad's own result."""
    img, _ = rendered_markers[0]
    corners, ids, _ = make_detector(DetectorSettings()).detectMarkers(img)
    c = np.stack([np.asarray(x, np.float64).reshape(4, 2) for x in corners])
    one, ok_one = refine_corners_edges(img, c, return_ok=True)
    many, ok_many = refine_corners_edges(img, np.tile(c, (25, 1, 1)), return_ok=True)  # 25 × ~14 quads
    assert ok_one.sum() >= 10
    np.testing.assert_array_equal(ok_many, np.tile(ok_one, 25))
    np.testing.assert_allclose(many, np.tile(one, (25, 1, 1)), atol=1e-9)


def test_several_images_refine_as_each_alone(rendered_markers):
    """Quads of two images in one call, interleaved, get bit for bit the corners each image's own call gives."""
    det = make_detector(DetectorSettings())
    sets = []
    for img, _ in rendered_markers:
        corners, _, _ = det.detectMarkers(img)
        sets.append(np.stack([np.asarray(x, np.float64).reshape(4, 2) for x in corners]))
    alone = [refine_corners_edges(img, c, return_ok=True) for (img, _), c in zip(rendered_markers, sets)]
    which = np.concatenate([np.full(len(c), j) for j, c in enumerate(sets)])
    order = np.random.default_rng(0).permutation(len(which))
    both, ok = refine_corners_edges([img for img, _ in rendered_markers], np.concatenate(sets)[order],
                                    image_index=which[order], return_ok=True)
    back = np.empty_like(both)
    back[order] = both
    ok_back = np.empty_like(ok)
    ok_back[order] = ok
    n0 = len(sets[0])
    np.testing.assert_array_equal(back[:n0], alone[0][0])
    np.testing.assert_array_equal(back[n0:], alone[1][0])
    np.testing.assert_array_equal(ok_back, np.concatenate([alone[0][1], alone[1][1]]))
    assert ok.sum() >= 20


def test_several_images_need_an_image_index_of_one_size():
    imgs = [np.zeros((40, 50), np.uint8), np.zeros((40, 50), np.uint8)]
    quads = np.tile(np.array([[10, 10], [30, 10], [30, 30], [10, 30]], np.float64), (3, 1, 1))
    with pytest.raises(ShapeError, match="image_index"):
        refine_corners_edges(imgs, quads)
    with pytest.raises(ShapeError, match="image_index"):
        refine_corners_edges(imgs, quads, image_index=np.array([0, 1]))
    with pytest.raises(ShapeError, match="image_index"):
        refine_corners_edges(imgs, quads, image_index=np.array([0, 1, 2]))
    with pytest.raises(ShapeError, match="same-size"):
        refine_corners_edges([imgs[0], np.zeros((41, 50), np.uint8)], quads, image_index=np.array([0, 1, 1]))
