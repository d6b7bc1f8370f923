"""Intrinsics coverage, held-out choice of the distortion terms, bootstrap uncertainty (issue 15, item 1).

Truth is the renderer's camera (K, distortion): a rendered checkerboard video whose views stay in the image
centre, and simulated corners (``cv2.projectPoints`` of the true camera + 0.1 px noise) that cover the image.
"""

import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from tensorhand.cli import main
from tensorhand.problems import Problem
from tensorhand.synth.render import (DistortionMap, RenderCamera, background_texture, checkerboard_poses,
                                     checkerboard_texture, project_truth, render_view, write_video)
from tensorhand.video.intrinsics import (DISTORTION_MODELS, CalibrationCoverage, Intrinsics, calibrate_from_video,
                                         calibrate_views,
                                         calibration_coverage, choose_distortion_model, coverage_counts,
                                         coverage_warning, intrinsics_coverage_warnings, intrinsics_summary,
                                         intrinsics_table, load_intrinsics, model_error_px, save_coverage_png,
                                         save_intrinsics)

W, H = 960, 540
K_TRUE = np.array([[1000.0, 0, W / 2 - 0.5], [0, 1000.0, H / 2 - 0.5], [0, 0, 1]])
D_TRUE = np.array([-0.15, 0.04, 0, 0, 0])
INNER, SQ = (9, 6), 20.0
CORNERS_PX = np.array([[0, 0], [W - 1, 0], [W - 1, H - 1], [0, H - 1]], np.float64)
DATA = Path(__file__).resolve().parents[1] / "data"


def _obj():
    return np.array([[(i + 1) * SQ, (j + 1) * SQ, 0] for j in range(INNER[1]) for i in range(INNER[0])], float)


def _poses(n, fill, seed, central):
    """Board poses whose corners all lie in the image (central: in its middle half, x and y)."""
    cam = RenderCamera("cam", K_TRUE, D_TRUE, W, H)
    Rs, ts = checkerboard_poses(cam, INNER, SQ, 400 if central else n, np.random.default_rng(seed), fill=fill)
    keep = []
    for R, t in zip(Rs, ts):
        p = project_truth(_obj() @ R.T + t, cam)
        if not central or ((p[:, 0] > 0.25 * W) & (p[:, 0] < 0.75 * W) & (p[:, 1] > 0.25 * H)
                           & (p[:, 1] < 0.75 * H)).all():
            keep.append((R, t, p))
        if len(keep) == n:
            break
    assert len(keep) == n
    return cam, keep


@pytest.fixture(scope="module")
def central_video(tmp_path_factory):
    """A rendered checkerboard video (24 frames) whose views stay in the middle half of the image."""
    cam, poses = _poses(24, (0.2, 0.3), 1, central=True)
    dm = DistortionMap.for_camera(cam)
    bg = background_texture(*dm.ideal_size, np.random.default_rng(2))
    tex = checkerboard_texture(INNER, SQ)
    mx = (tex.extent_mm[0] - (INNER[0] + 1) * SQ) / 2
    ex, ey = tex.extent_mm
    q = np.array([[-mx, -mx, 0], [ex - mx, -mx, 0], [ex - mx, ey - mx, 0], [-mx, ey - mx, 0]])
    rng = np.random.default_rng(3)
    frames = (render_view(cam, dm, bg, [tex], (q @ R.T + t)[None], rng, 0.6, 2.0, shading=False)
              for R, t, _ in poses)
    path = tmp_path_factory.mktemp("central") / "cam0_checker.mp4"
    write_video(path, frames, 30.0, W, H, None)
    return path


@pytest.fixture(scope="module")
def central(central_video):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        intr = calibrate_from_video(central_video, INNER, SQ, camera="cam0")
    return intr, [str(w.message) for w in caught]


@pytest.fixture(scope="module")
def covered():
    """Simulated corners (true camera, 0.1 px noise) of 30 views spread over the image."""
    _, poses = _poses(30, (0.35, 0.7), 4, central=False)
    rng = np.random.default_rng(5)
    pts = [(p + rng.normal(0, 0.1, p.shape)).astype(np.float32) for _, _, p in poses]
    return pts, calibration_coverage(pts, INNER, SQ, (W, H))


def test_central_views_fit_within_2px_at_the_corners_or_warn(central):
    intr, msgs = central
    err = model_error_px(CORNERS_PX, K_TRUE, D_TRUE, intr.K, intr.dist)
    cov = intr.coverage
    assert cov is not None and cov.fraction < 0.5
    warned = [m for m in msgs if "uncertain where it did not reach" in m]
    assert err.max() < 2.0 or warned, (err, msgs)
    # the warning follows the bootstrap: it fires here (the corners are 4 regions from any board corner)
    assert warned and "corner" in warned[0] and "uncovered: x 0–960, y 0–68 px" in warned[0]
    assert warned[0].startswith("camera 'cam0' (")  # a run attributes the warning to the camera
    assert (cov.spread_px[:4] > 1.0).all()  # inf (the fit folds back) counts as above


def test_heldout_choice_beats_always_fitting_k3_at_the_corners(central_video, central):
    intr, _ = central
    cov = intr.coverage
    assert set(cov.heldout_rms) == set(DISTORTION_MODELS)
    assert cov.distortion_model == choose_distortion_model(cov.heldout_rms)
    # the old default (five terms, k3 free) on the same views extrapolates worse than the chosen terms
    from tensorhand.video.intrinsics import find_chessboard
    from tensorhand.video.media import iter_gray_frames

    pts = [c for _, img in iter_gray_frames(central_video) if (c := find_chessboard(img, INNER)) is not None]
    five = calibrate_views(pts, INNER, SQ, (W, H), DISTORTION_MODELS["k1k2p1p2k3"])
    e_chosen = model_error_px(CORNERS_PX, K_TRUE, D_TRUE, intr.K, intr.dist).max()
    e_five = model_error_px(CORNERS_PX, K_TRUE, D_TRUE, five.K, five.dist).max()
    assert "k3" not in cov.distortion_model and e_chosen < e_five


def test_well_covered_views_do_not_warn(covered):
    pts, (intr, cov) = covered
    assert coverage_warning(cov) is None
    assert model_error_px(CORNERS_PX, K_TRUE, D_TRUE, intr.K, intr.dist).max() < 2.0
    assert cov.fraction > 0.8 and (cov.spread_px[:4] < 1.0).all()
    # hand markers inside the covered regions: no warning
    hand = np.concatenate(pts[:10]).astype(np.float64)
    assert intrinsics_coverage_warnings(cov, hand, "cam1") == []


def test_uncovered_regions_pinned_by_their_neighbours_do_not_warn():
    """An empty region whose bootstrap spread is small (the neighbouring views constrain the model there)
    is not flagged; the same region with a large or unknown spread is."""
    counts = np.full((4, 4), 50)
    counts[0, 3] = 0  # the top-right region saw no checkerboard corner
    hand = np.array([[0.9 * W, 0.1 * H]] * 20 + [[0.5 * W, 0.5 * H]] * 20)
    for spread, warns in ((0.1, False), (3.0, True), (np.nan, True)):
        grid = np.full((4, 4), 0.05)
        grid[0, 3] = spread
        cov = CalibrationCoverage(counts=counts, width=W, height=H, distortion_model="k1k2", spread_grid_px=grid)
        assert bool(intrinsics_coverage_warnings(cov, hand, "cam2")) is warns, spread


def test_hand_markers_outside_the_board_are_named(central):
    intr, _ = central
    rng = np.random.default_rng(0)
    inside = rng.uniform([0.4 * W, 0.4 * H], [0.6 * W, 0.6 * H], (200, 2))
    edge = rng.uniform([0.9 * W, 0], [W - 1, 0.1 * H], (40, 2))          # top-right corner
    assert intrinsics_coverage_warnings(intr, inside, "cam0") == []
    probs = intrinsics_coverage_warnings(intr, np.concatenate([inside, edge, np.full((3, 2), np.nan)]), "cam0")
    assert len(probs) == 1 and isinstance(probs[0], Problem)
    p = probs[0]
    assert p.camera == "cam0" and p.stage == "intrinsics" and not p.fatal
    assert "camera 'cam0'" in p.message and "40 of 240 hand-marker corners" in p.message
    assert "x 840–960, y 0–68 px" in p.message and "model uncertainty" in p.message
    # no coverage known (intrinsics from a file of another tool): nothing to say
    assert intrinsics_coverage_warnings(None, edge, "cam0") == []


def test_coverage_counts_convention():
    pts = np.array([[0, 0], [W - 1, H - 1], [W - 1, H - 1], [130, 5], [np.nan, 3]])
    c = coverage_counts(pts, (W, H), (8, 8))
    assert c.shape == (8, 8) and c.sum() == 4 and c[0, 0] == 1 and c[7, 7] == 2 and c[0, 1] == 1


def test_choose_distortion_model():
    assert choose_distortion_model({"k1k2": 0.20, "k1k2k3": 0.199, "k1k2p1p2": 0.2, "k1k2p1p2k3": 0.198}) == "k1k2"
    assert choose_distortion_model({"k1k2": 0.30, "k1k2k3": 0.20, "k1k2p1p2": 0.199, "k1k2p1p2k3": 0.15}) \
        == "k1k2p1p2k3"
    assert choose_distortion_model({m: float("nan") for m in DISTORTION_MODELS}) == "k1k2p1p2k3"


def test_yaml_keeps_the_coverage_and_old_files_still_load(tmp_path, covered):
    _, (intr, cov) = covered
    save_intrinsics(tmp_path / "c.yaml", intr, SQ)
    j = load_intrinsics(tmp_path / "c.yaml")
    np.testing.assert_array_equal(j.coverage.counts, cov.counts)
    np.testing.assert_allclose(j.coverage.spread_px, cov.spread_px)
    np.testing.assert_allclose(j.coverage.spread_grid_px, cov.spread_grid_px)
    assert j.coverage.distortion_model == cov.distortion_model and j.coverage.heldout_rms == cov.heldout_rms
    assert intrinsics_summary(j) == intrinsics_summary(intr)
    # the standard keys are what OpenCV reads
    fs = cv2.FileStorage(str(tmp_path / "c.yaml"), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(fs.getNode("camera_matrix").mat(), intr.K)
    fs.release()
    old = Intrinsics(K_TRUE, D_TRUE, W, H, 0.1, 5)
    save_intrinsics(tmp_path / "old.yaml", old)
    o = load_intrinsics(tmp_path / "old.yaml")
    assert o.coverage is None and intrinsics_summary(o)["coverage_fraction"] is None
    t = intrinsics_table({"cam0": j, "cam1": o})
    assert t["cam0"]["coverage_fraction"] == cov.fraction and t["cam1"]["rms_px"] == pytest.approx(0.1)
    png = save_coverage_png(tmp_path / "c_coverage.png", cov, "cam0")
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_cli_reports_model_coverage_and_writes_the_heat_map(tmp_path, capsys):
    left = sorted((DATA / "opencv_samples_stereo_chessboard").glob("left*.jpg"))
    out = tmp_path / "left.yaml"
    assert main(["calibrate-intrinsics", *map(str, left), "--inner", "9x6", "--bootstrap", "5", "--out",
                 str(out)]) == 0
    text = capsys.readouterr().out
    assert "chosen on held-out views" in text and "coverage" in text and "bootstrap spread" in text
    assert (tmp_path / "left_coverage.png").exists() and load_intrinsics(out).coverage.n_resamples == 5
    assert main(["calibrate-intrinsics", str(left[0]), "--inner", "9x6", "--distortion", "k4", "--out",
                 str(out)]) == 2
