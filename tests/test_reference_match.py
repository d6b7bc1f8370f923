"""The batched engine must match the plain reference loop (tensorhand.testing.reference).

Small sessions from a self-contained fixture (random marker poses moving
smoothly in front of C cameras on an arc, projected with distortion by
``cv2.projectPoints``, 0.3 px noise, markers invisible when facing away or
randomly dropped): identical choices (up to numerical ties), angles within
1e-6 deg where both are finite, identical NaN patterns and n_cameras.
"""

from __future__ import annotations

import functools
import warnings

import cv2
import numpy as np
import pytest
import torch

from tensorhand.engine import EngineOptions, run_engine
from tensorhand.geometry.camera import undistort_to_normalized
from tensorhand.io.detections import Detections
from tensorhand.io.rig import CameraModel, Rig
from tensorhand.layout import load_layout
from tensorhand.testing.reference import reference_angles
from tensorhand.io.overrides import Override

ANGLE_TOL_DEG = 1e-6
TIE_RAD = 1e-9  # decision margins below this are numerical ties


# --------------------------------------------------------------------------- fixture


def _rotvec(v: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(v, dtype=np.float64).reshape(3, 1))[0]


def make_session(
    n_frames: int = 60,
    n_cameras: int = 3,
    handedness: str = "right",
    seed: int = 0,
    unregistered: tuple[int, ...] = (),
    noise_px: float = 0.3,
    dropout: float = 0.03,
    max_view_deg: float = 55.0,
    tilt_deg: float = 80.0,
    drop_ids: tuple[int, ...] = (),
):
    """(Detections, Rig, layout) of random markers seen by ``n_cameras`` cameras.

    World frame: y down, cameras on an arc of radius 250 mm at z < 0 looking at
    the origin; markers in a 80×60×20 mm box, normals toward the cameras, each
    tilting smoothly (up to ``tilt_deg``) about its own random axis. Camera
    ``n_cameras // 2`` is the reference. Cameras in ``unregistered`` get no
    extrinsics. Detections hold the layout's IDs (less ``drop_ids``) in
    shuffled order plus one ID the layout does not use. About 40 % of the
    visible entries are seen by one registered camera only (Algorithm 2).
    """
    rng = np.random.default_rng(seed)
    layout = load_layout(f"{handedness}_hand")
    F, C = n_frames, n_cameras
    ids = np.array(layout.marker_ids + [47])
    M = len(ids)
    # cameras
    az = np.deg2rad(np.linspace(-55, 55, C)) if C > 1 else np.zeros(1)
    centres = 250.0 * np.stack([np.sin(az), -0.25 * np.ones(C), -np.cos(az)], -1)
    R_wc = []
    for c in centres:
        z = -c / np.linalg.norm(c)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        R_wc.append(np.stack([x, np.cross(z, x), z], -1))
    R_wc = np.array(R_wc)
    ref = C // 2
    dists = [np.array([-0.30, 0.10, 1e-3, -1e-3, 0.0]), np.array([-0.28, 0.09, 0.0, 0.0]),
             np.array([-0.31, 0.11, -5e-4, 8e-4, -0.01, 0.01, 0.002, -0.003])]
    cams, Ks = {}, []
    for j in range(C):
        K = np.array([[1800.0 + rng.normal(0, 20), 0, 2560 + rng.normal(0, 8)],
                      [0, 1800.0 + rng.normal(0, 20), 1440 + rng.normal(0, 8)], [0, 0, 1]])
        Ks.append(K)
        R_to = R_wc[ref].T @ R_wc[j]
        T_to = -R_wc[ref].T @ (centres[j] - centres[ref])
        has = j == ref or j not in unregistered
        cams[f"cam{j}"] = CameraModel(f"cam{j}", K, dists[j % 3].copy(), 5120, 2880,
                                      R_to if has else None, T_to if has else None,
                                      marker_size_mm=9.0 * (1.0 + 0.01 * (j - ref)))
    rig = Rig(f"cam{ref}", 9.0, cams)
    # markers: positions and smoothly tilting orientations
    t = np.arange(F) / 30.0
    p0 = rng.uniform([-40, -30, -10], [40, 30, 10], (M, 3))
    p = p0[None] + 5.0 * np.sin(2 * np.pi * 0.3 * t[:, None, None] + rng.uniform(0, 6.3, (1, M, 3)))
    base = np.array([_rotvec([np.pi, 0, 0]) @ _rotvec([0, 0, a]) for a in rng.uniform(0, 2 * np.pi, M)])  # z -> -z
    axes = rng.normal(size=(M, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    amp = np.deg2rad(rng.uniform(0.3, 1.0, M) * tilt_deg)
    freq, phase = rng.uniform(0.2, 0.8, M), rng.uniform(0, 2 * np.pi, M)
    R_wm = np.empty((F, M, 3, 3))
    for f in range(F):
        for m in range(M):
            R_wm[f, m] = _rotvec(axes[m] * amp[m] * np.sin(2 * np.pi * freq[m] * t[f] + phase[m])) @ base[m]
    h = 4.5
    obj = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
    P_w = np.einsum("fmij,kj->fmki", R_wm, obj) + p[:, :, None]  # (F, M, 4, 3)
    corners = np.full((F, C, M, 4, 2), np.nan, dtype=np.float32)
    for j in range(C):
        pc = (P_w - centres[j]) @ R_wc[j]  # (F, M, 4, 3) camera coordinates
        px, _ = cv2.projectPoints(pc.reshape(-1, 3), np.zeros(3), np.zeros(3), Ks[j], cams[f"cam{j}"].dist)
        px = px.reshape(F, M, 4, 2) + rng.normal(0, noise_px, (F, M, 4, 2))
        to_cam = centres[j][None, None] - p
        to_cam /= np.linalg.norm(to_cam, axis=-1, keepdims=True)
        cos_view = np.einsum("fmi,fmi->fm", R_wm[..., :, 2], to_cam)
        vis = (cos_view > np.cos(np.deg2rad(max_view_deg))) & (rng.random((F, M)) > dropout)
        inside = ((px > 16) & (px < np.array([5120 - 16, 2880 - 16]))).all(-1).all(-1)
        vis &= inside
        corners[:, j][vis] = px[vis].astype(np.float32)
    perm = rng.permutation(M)
    perm = perm[~np.isin(ids[perm], drop_ids)]
    det = Detections(corners[:, :, perm], ids[perm], list(cams), 30.0)
    return det, rig, layout


# --------------------------------------------------------------------------- helpers


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Small tensors: one torch thread is faster, and far faster on a loaded 2-core machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@functools.lru_cache(maxsize=None)
def session(**kw):
    return make_session(**kw)


def run_both(det, rig, layout, **kw):
    kw.setdefault("methods", ("pos", "orient_x", "orient_mat"))  # the methods the reference implements (not fused)
    kw.setdefault("fused_selection", False)  # the reference implements the paper's selection (Algorithms 1, 2)
    opts = EngineOptions(**kw)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_engine(det, rig, layout, opts)
    ref = reference_angles(det, rig, layout, methods=opts.methods, variants=dict(opts.variants), delta=opts.delta,
                           overrides=opts.overrides, zero=opts.zero, undistort_iters=opts.undistort_iters)
    return res, ref


def tie_mask(ref) -> np.ndarray:
    """Entries whose choice is numerically ambiguous: near-equal reprojection errors or decision margin."""
    e = ref["poses"]["reproj_err"]
    tied_err = np.abs(e[..., 0] - e[..., 1]) <= 1e-9 * np.maximum(e[..., 1], 1e-12)
    tied_dec = ref["margin"] < TIE_RAD
    return ref["poses"]["visible"] & (tied_err | tied_dec)


def assert_choices_match(res, ref):
    eng = res.session.choice.cpu().numpy()
    ties = tie_mask(ref)
    bad = (eng != ref["choice"]) & ~ties
    assert not bad.any(), f"{bad.sum()} choice mismatches (first at (f, c, m) = {np.argwhere(bad)[0]}), {ties.sum()} ties"
    return ties


def assert_angles_match(res, ref, methods, skip_frames=None):
    for m in methods:
        a = res.angle_tensors[m].cpu().numpy()
        b = ref["angles"][m]
        if skip_frames is not None and skip_frames.any():
            a, b = a[~skip_frames], b[~skip_frames]
        nan_a, nan_b = np.isnan(a), np.isnan(b)
        assert (nan_a == nan_b).all(), (
            f"{m}: NaN patterns differ at {(nan_a != nan_b).sum()} entries, first (f, j, dof) = "
            f"{np.argwhere(nan_a != nan_b)[0]} (engine {a[tuple(np.argwhere(nan_a != nan_b)[0])]})")
        both = ~nan_a & ~nan_b
        assert both.any()
        err = np.abs(a[both] - b[both]).max()
        assert err < ANGLE_TOL_DEG, f"{m}: max |engine - reference| = {err:.3g} deg"
        n_a = res.n_cameras[m].cpu().numpy()
        n_b = ref["n_cameras"][m]
        if skip_frames is not None and skip_frames.any():
            n_a, n_b = n_a[~skip_frames], n_b[~skip_frames]
        assert (n_a == n_b).all(), f"{m}: n_cameras differ at {(n_a != n_b).sum()} (frame, joint) entries"


def tie_frames(ties: np.ndarray) -> np.ndarray:
    """Frames touched by a tie, widened by Algorithm 2's reach (a tie can flip its neighbours)."""
    f = ties.any((1, 2))
    return np.convolve(f, np.ones(31), mode="same") > 0 if f.any() else f


# --------------------------------------------------------------------------- tests


def test_undistortion_iterations_coincide():
    """kornia's fixed-point undistortion = cv2.undistortPoints with criteria COUNT only, iteration for iteration."""
    from kornia.geometry.calibration import undistort_points

    rng = np.random.default_rng(3)
    K = np.array([[1800.0, 0, 2560], [0, 1790, 1440], [0, 0, 1]])
    px = rng.uniform([0, 0], [5120, 2880], (500, 2))
    for dist in (np.array([-0.3, 0.1, 1e-3, -2e-3, 0.0]), np.array([-0.3, 0.1, 1e-3, -2e-3, 0.01, 0.02, 1e-3, 3e-3])):
        for iters in (1, 5, 20):
            a = cv2.undistortPoints(px.reshape(-1, 1, 2), K, dist, P=K,
                                    criteria=(cv2.TERM_CRITERIA_COUNT, iters, 0)).reshape(-1, 2)
            Kt = torch.tensor(K)[None]
            b = undistort_points(torch.tensor(px)[None], Kt, torch.tensor(dist)[None], new_K=Kt, num_iters=iters)
            assert np.abs(a - b[0].numpy()).max() < 1e-9, (dist, iters)


def test_engine_undistortion_is_exact_over_the_frame():
    """The engine's undistortion (5-coefficient model) inverts cv2.projectPoints over a whole 5K frame.

    Every pixel below has a preimage (the radial map r(1 + k1 r² + k2 r⁴) is
    monotonic for k1 = −0.3, k2 = 0.1: 1 − 0.9 r² + 0.5 r⁴ > 0), so none may
    come back NaN, and each must reproduce its pixel — as the reference's
    exact undistortion does.
    """
    rng = np.random.default_rng(4)
    K = np.array([[1800.0, 0, 2560], [0, 1790, 1440], [0, 0, 1]])
    dist = np.array([-0.3, 0.1, 1e-3, -2e-3, 0.0])
    px = rng.uniform([0, 0], [5120, 2880], (4000, 2))
    xy = undistort_to_normalized(torch.tensor(px)[None], torch.tensor(K)[None], torch.tensor(dist)[None])[0].numpy()
    assert np.isfinite(xy).all(), f"{(~np.isfinite(xy).all(-1)).sum()} of {len(px)} pixels came back NaN"
    back = cv2.projectPoints(np.c_[xy, np.ones(len(xy))], np.zeros(3), np.zeros(3), K, dist)[0].reshape(-1, 2)
    assert np.abs(back - px).max() < 1e-6


def test_poses_match():
    det, rig, layout = session(n_frames=8, n_cameras=3, seed=5, max_view_deg=70.0)
    res, ref = run_both(det, rig, layout, methods=("orient_mat",))
    P, Q = res.session.poses, ref["poses"]
    assert (P.visible.numpy() == Q["visible"]).all()
    vis = Q["visible"]
    assert np.abs(P.reproj_err.numpy()[vis] - Q["reproj_err"][vis]).max() < 1e-6
    sep = np.abs(Q["reproj_err"][..., 0] - Q["reproj_err"][..., 1]) > 1e-6
    ok = vis & sep
    assert np.abs(P.R.numpy()[ok] - Q["R"][ok]).max() < 1e-6
    assert np.abs(P.t.numpy()[ok] - Q["t"][ok]).max() < 1e-4  # mm


@pytest.mark.parametrize(
    "n_cameras,handedness,unregistered,seed,zero",
    [(3, "right", (), 0, "first"), (5, "left", (), 1, "absolute"), (4, "right", (3,), 2, "rest"),
     (5, "left", (0,), 3, "rest")],
    ids=["C3-right", "C5-left-absolute", "C4-right-unregistered-rest", "C5-left-unregistered-rest"],
)
def test_engine_matches_reference(n_cameras, handedness, unregistered, seed, zero):
    """Default variants: choices, angles, NaN patterns, n_cameras."""
    det, rig, layout = session(n_frames=32, n_cameras=n_cameras, handedness=handedness, seed=seed,
                               unregistered=unregistered)
    res, ref = run_both(det, rig, layout, zero=zero)
    ties = assert_choices_match(res, ref)
    st = ref["stage"][ref["poses"]["visible"]]
    assert (st == 1).any() and (st == 2).any(), "fixture must exercise Algorithms 1 and 2"
    assert_angles_match(res, ref, ("pos", "orient_x", "orient_mat"), tie_frames(ties))


def test_zero_reference_first_measured_frame():
    """Default zero reference (first measured frame of each series), a layout marker missing from the detections."""
    det, rig, layout = session(n_frames=32, n_cameras=4, handedness="right", seed=7, drop_ids=(32,))  # PP5 proximal
    res, ref = run_both(det, rig, layout, methods=("orient_mat",), zero="first")
    ties = assert_choices_match(res, ref)
    assert_angles_match(res, ref, ("orient_mat",), tie_frames(ties))
    a = res.angle_tensors["orient_mat"].numpy()
    first = np.isfinite(a).argmax(0)
    assert np.allclose(np.take_along_axis(a, first[None], 0)[np.isfinite(a).any(0)[None]], 0.0)
    assert np.isnan(a[:, [j for j, jt in enumerate(layout.joints) if jt.proximal == "PP5" or jt.distal == "PP5"]]).all()


@pytest.mark.parametrize("variants", [
    {"pos": "projected", "orient_x": "projected", "orient_mat": "rotavg"},
], ids=["projected-rotavg"])
def test_variants_match(variants):
    det, rig, layout = session(n_frames=32, n_cameras=4, handedness="left", seed=4, unregistered=(0,))
    res, ref = run_both(det, rig, layout, variants=variants)
    ties = assert_choices_match(res, ref)
    assert_angles_match(res, ref, ("pos", "orient_x", "orient_mat"), tie_frames(ties))


@functools.lru_cache(maxsize=None)
def _median_run():
    det, rig, layout = session(n_frames=32, n_cameras=4, handedness="right", seed=2, unregistered=(3,))
    return run_both(det, rig, layout, methods=("orient_mat",), zero="absolute", variants={"orient_mat": "median"})


def test_median_variant_odd_camera_counts():
    """With an odd number of cameras the median is unique: engine and reference agree."""
    res, ref = _median_run()
    n = ref["n_cameras"]["orient_mat"]
    odd = (n % 2 == 1)
    a, b = res.angle_tensors["orient_mat"].numpy()[odd], ref["angles"]["orient_mat"][odd]
    assert odd.sum() > 50
    assert (np.isnan(a) == np.isnan(b)).all()
    assert np.nanmax(np.abs(a - b)) < ANGLE_TOL_DEG


def test_median_variant_even_camera_counts():
    """Even counts: the median is the mean of the two middle values (not torch.nanmedian's lower one)."""
    res, ref = _median_run()
    n = ref["n_cameras"]["orient_mat"]
    even = (n % 2 == 0) & (n > 0)
    a, b = res.angle_tensors["orient_mat"].numpy()[even], ref["angles"]["orient_mat"][even]
    assert even.sum() > 50
    assert np.nanmax(np.abs(a - b)) < ANGLE_TOL_DEG


def test_overrides_match():
    """Manual overrides (on undecided entries and over an automatic choice), then Algorithm 2 again."""
    det, rig, layout = session(n_frames=40, n_cameras=3, handedness="right", seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        st0 = run_engine(det, rig, layout, EngineOptions(methods=("orient_mat",))).session
    stage0, choice0 = st0.decided_by.numpy(), st0.choice.numpy()
    ids = list(layout.marker_ids)
    und = np.argwhere((stage0 == 0) & st0.poses.visible.numpy())
    a1 = np.argwhere(stage0 == 1)
    assert len(und) and len(a1), "fixture must leave some entries undecided"
    rows = []
    f, c, m = und[0]
    rows.append(Override(det.camera_names[c], ids[m], max(0, f - 3), f + 3, 1))
    f, c, m = a1[len(a1) // 2]
    rows.append(Override(det.camera_names[c], ids[m], f, min(f + 5, 39), 1 - int(choice0[f, c, m])))
    res, ref = run_both(det, rig, layout, overrides=tuple(rows), zero="absolute")
    assert (ref["stage"] == 3).sum() >= 2
    assert (ref["choice"] != choice0).any()
    ties = assert_choices_match(res, ref)
    assert (res.session.decided_by.numpy() == ref["stage"]).all()
    assert_angles_match(res, ref, ("pos", "orient_x", "orient_mat"), tie_frames(ties))


# --------------------------------------------------------------------------- regressions (engine bugs these tests found)


def test_vector_angle_nan_when_hand_frame_unmeasured_minimal():
    """Minimal form: Eq. 3 with an unmeasured reference axis is not measurable (NaN), not 0."""
    from tensorhand.angles import signed_vector_angle

    v = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)
    w = torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64)
    nan = torch.full((1, 3), float("nan"), dtype=torch.float64)
    out = signed_vector_angle(v, w, nan)
    assert torch.isnan(out).all(), f"got {out.tolist()}"


def test_vector_angle_nan_when_hand_frame_unmeasured():
    """End to end: MC4's markers (22, 23) are never detected → every vector-method angle is NaN."""
    det, rig, layout = session(n_frames=10, n_cameras=3, handedness="right", seed=9, drop_ids=(22, 23))
    res, ref = run_both(det, rig, layout, methods=("pos", "orient_x"), zero="absolute")
    assert np.isnan(ref["angles"]["pos"]).all() and (ref["n_cameras"]["pos"] == 0).all()
    for m in ("pos", "orient_x"):
        a = res.angle_tensors[m].numpy()
        assert np.isnan(a).all(), f"{m}: {np.isfinite(a).sum()} finite angles (values {np.unique(a[np.isfinite(a)])})"


def test_engine_matches_reference_on_simulated_hand():
    """Realistic input: the ground-truth simulator's 5-camera hand session (strong distortion, 5K frames)."""
    synth = pytest.importorskip("tensorhand.synth")
    sim = synth.simulate_session(synth.SimConfig(n_frames=30, n_cameras=5, seed=11))
    res, ref = run_both(sim.detections, sim.rig, sim.layout)
    ties = assert_choices_match(res, ref)
    assert_angles_match(res, ref, ("pos", "orient_x", "orient_mat"), tie_frames(ties))
