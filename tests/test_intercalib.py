import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from tensorhand.geometry.rotations import kabsch
from tensorhand.intercalib import intercalibrate, marker_size_factors, pairwise_kabsch, to_reference
from tensorhand.rig_tensors import rig_tensors


def _rt(seed):
    R = torch.tensor(Rotation.random(random_state=seed).as_matrix())
    T = torch.tensor(np.random.default_rng(seed).normal(0, 100, 3))
    return R, T


def test_kabsch_recovers_a_known_transform_with_weights(dtype):
    R, T = _rt(0)
    p = torch.randn(2, 50, 3, dtype=torch.float64) * 40
    q = torch.einsum("ij,bnj->bni", R, p) - T
    q[:, :5] += 1000.0  # outliers with zero weight
    w = torch.ones(2, 50, dtype=torch.float64)
    w[:, :5] = 0
    Rk, Tk, ok = kabsch(p.to(dtype), q.to(dtype), w.to(dtype))
    tol = 1e-10 if dtype == torch.float64 else 1e-3
    assert ok.all()
    torch.testing.assert_close(Rk, R.to(dtype).expand(2, 3, 3), atol=tol, rtol=0)
    torch.testing.assert_close(Tk, T.to(dtype).expand(2, 3), atol=tol * 1000, rtol=0)


def test_kabsch_never_returns_a_reflection():
    p = torch.randn(1, 30, 3, dtype=torch.float64)
    q = p * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)  # a mirror image
    Rk, _, ok = kabsch(p, q)
    assert ok.all() and torch.linalg.det(Rk).item() == pytest.approx(1.0)


def test_kabsch_degenerate_gives_nan_and_not_ok():
    p = torch.zeros(2, 10, 3, dtype=torch.float64)
    p[0, :, 0] = torch.arange(10.0)  # collinear
    w = torch.ones(2, 10, dtype=torch.float64)
    w[1, 2:] = 0  # only two points
    p[1, :2] = torch.randn(2, 3, dtype=torch.float64)
    R, T, ok = kabsch(p, p + 1.0, w)
    assert not ok.any() and torch.isnan(R).all() and torch.isnan(T).all()


def test_kabsch_gradcheck():
    R, T = _rt(1)
    p = torch.randn(1, 12, 3, dtype=torch.float64) * 10
    q = (torch.einsum("ij,bnj->bni", R, p) - T + 0.1 * torch.randn(1, 12, 3, dtype=torch.float64)).requires_grad_()
    torch.autograd.gradcheck(lambda x: kabsch(p, x)[0], (q,))


def _observations(F=40, C=4, M=12, seed=0):
    """A rigid point set moving in front of C cameras with known extrinsics."""
    rng = np.random.default_rng(seed)
    Rs, Ts = zip(*[_rt(seed + 10 + j) for j in range(C)])
    Rs, Ts = torch.stack(Rs), torch.stack(Ts)
    Rs[0], Ts[0] = torch.eye(3, dtype=torch.float64), 0
    obj = torch.tensor(rng.normal(0, 30, (M, 3)))
    pos_ref = torch.stack([obj @ torch.tensor(Rotation.random(random_state=seed + 100 + f).as_matrix()).T
                           + torch.tensor(rng.normal(0, 50, 3)) for f in range(F)])  # (F, M, 3)
    # p_cam = R^T (P_ref + T)
    p = torch.einsum("cji,fcmj->fcmi", Rs, pos_ref[:, None].expand(F, C, M, 3) + Ts[None, :, None])
    return p, Rs, Ts


def test_intercalibrate_direct_and_chained():
    p, Rs, Ts = _observations()
    vis = torch.ones(p.shape[:3], dtype=torch.bool)
    # camera 3 never shares a view with the reference 0: frames where 3 sees something, 0 sees nothing
    vis[:20, 3] = False
    vis[20:, 0] = False
    vis[20:, 1] = False  # ... and camera 2 links them
    p = torch.where(vis[..., None], p, torch.nan)
    ic = intercalibrate(p, vis, reference=0, min_shared=10)
    assert ic.ok.all()
    assert ic.path[3] == [3, 2, 0] and ic.path[1] == [1, 0]
    torch.testing.assert_close(ic.R, Rs, atol=1e-9, rtol=0)
    torch.testing.assert_close(ic.T, Ts, atol=1e-7, rtol=0)
    back = to_reference(torch.nan_to_num(p), ic.R, ic.T)
    assert (back[:20, 1] - back[:20, 0]).abs().max() < 1e-7


def test_unreachable_camera_is_not_ok():
    p, _, _ = _observations(C=3)
    vis = torch.ones(p.shape[:3], dtype=torch.bool)
    vis[:, 2] = False
    ic = intercalibrate(torch.where(vis[..., None], p, torch.nan), vis, reference=0)
    assert ic.ok.tolist() == [True, True, False] and ic.path[2] == [] and torch.isnan(ic.R[2]).all()


def test_pairwise_counts():
    p, _, _ = _observations(F=5, C=3, M=4)
    vis = torch.ones(p.shape[:3], dtype=torch.bool)
    vis[0, 1] = False
    _, _, _, n = pairwise_kabsch(torch.where(vis[..., None], p, torch.nan), vis)
    assert n[0, 1] == 16 and n[0, 2] == 20 and n[1, 1] == 16


def test_marker_size_factor_closed_form():
    # camera 1 sees the board at a wrong scale (as if its focal length were 4 % off)
    F, M = 6, 3
    t = torch.zeros(F, 2, M, 3, dtype=torch.float64)
    t[..., 0] = torch.arange(M, dtype=torch.float64) * 24.0
    t[..., 2] = 250.0
    t[:, 1] *= 1.04
    vis = torch.ones(F, 2, M, dtype=torch.bool)
    vis[0, 0, 1] = False
    f, n = marker_size_factors(t, vis, torch.tensor([[0, 1], [1, 2]]), 24.0)
    torch.testing.assert_close(f, torch.tensor([1.0, 1 / 1.04], dtype=torch.float64))
    assert n.tolist() == [10, 12]


def test_board_registration_residuals_measure_the_extrinsics():
    """Whole-board registration: ~0 for the true rig (noise-free corners), the perturbation for a perturbed one."""
    import sys
    from pathlib import Path

    import cv2
    from tensorhand.pipeline.calibration import board_registration_residuals
    from tensorhand.io.rig import CameraModel, Rig

    sys.path.insert(0, str(Path(__file__).parent / "ba"))
    from _fixture import make_board_session

    det, rig, board, _ = make_board_session(n_frames=10, n_cams=3, noise_px=0.0, seed=2)
    res = board_registration_residuals(det, rig, board)
    ref = det.camera_names.index(rig.reference_camera)
    for j, r in enumerate(res):
        if j != ref:
            assert r["n"] >= 4 and r["mean_mm"] < 0.01 and r["mean_deg"] < 0.01, r
    n = det.camera_names[0]
    c = rig.cameras[n]
    bad = dict(rig.cameras)
    bad[n] = CameraModel(n, c.K, c.dist, c.width, c.height, cv2.Rodrigues(np.array([0.0, 0.0, np.radians(0.5)]))[0]
                         @ c.R_to_ref, c.T_to_ref + np.array([2.0, 0.0, 0.0]), c.marker_size_mm)
    res_bad = board_registration_residuals(det, Rig(rig.reference_camera, rig.marker_size_mm, bad), board)
    assert abs(res_bad[0]["mean_deg"] - 0.5) < 0.01 and res_bad[0]["mean_mm"] > 1.0


# ---- input checks at calibrate_rig_from_board's boundary (issue 10)


@pytest.fixture(scope="module")
def sim_pair():
    from tensorhand.synth import SimConfig, simulate_board_session, simulate_session

    cfg = SimConfig(n_frames=60, n_cameras=3, seed=1)  # every camera sees the board
    return simulate_session(cfg), simulate_board_session(cfg, n_frames=60)


def test_hand_detections_fed_as_a_board_are_refused(sim_pair):
    """The hand's marker IDs 0..39 are the default board's: only the geometry tells them apart."""
    from tensorhand.errors import InputError
    from tensorhand.pipeline.calibration import BOARD_MAX_DISTANCE_SPREAD, calibrate_rig_from_board

    hand, board = sim_pair
    assert set(hand.detections.marker_ids.tolist()) <= set(board.board.marker_ids.tolist())
    with pytest.raises(InputError, match=r"hand\.npz.*do not fit the board's geometry.*marker IDs 0\.\.39"):
        calibrate_rig_from_board(hand.detections, board.rig, board.board, source="hand.npz")
    # the board itself passes, its adjacent-marker distances within a few per cent
    new, rep = calibrate_rig_from_board(board.detections, board.rig, board.board)
    assert all(c["registered"] for c in rep["cameras"].values())
    assert rep["distance_spread"] < 0.05 and rep["distance_pair_observations"] > 100
    for n, c in rep["cameras"].items():  # sizes vs the simulator's truth (no size error simulated: the nominal)
        assert c["marker_size_mm"] == pytest.approx(board.rig.marker_size_mm, rel=0.03)
    assert BOARD_MAX_DISTANCE_SPREAD < 0.2


def test_board_distance_spread_separates_board_from_hand(sim_pair):
    from tensorhand.intercalib import board_distance_spread, select_board_solutions
    from tensorhand.pose import solve_marker_poses

    hand, board = sim_pair
    b = board.board
    pairs = torch.as_tensor(b.adjacent_pairs())
    out = []
    for det in (board.detections, hand.detections):
        rt = rig_tensors(board.rig, det.camera_names)
        ids = [int(m) for m in b.marker_ids]
        cols = [list(det.marker_ids).index(m) if m in det.marker_ids else None for m in ids]
        corners = np.full(det.corners.shape[:2] + (len(ids), 4, 2), np.nan)
        for k, c in enumerate(cols):
            if c is not None:
                corners[:, :, k] = det.corners[:, :, c]
        sol = solve_marker_poses(torch.as_tensor(corners), rt.K, rt.dist, b.marker_mm)
        u = select_board_solutions(sol.R, sol.visible)
        t = torch.take_along_dim(sol.t, u[..., None, None], dim=3)[..., 0, :]
        ratio, spread, n = board_distance_spread(t, sol.visible, pairs, b.true_spacing_mm)
        out.append((float(spread), n))
    (sb, nb), (sh, nh) = out
    assert nb > 100 and nh > 100
    assert sb < 0.05 < 0.2 < sh


def test_board_id_mismatch_names_both_id_ranges(sim_pair):
    from tensorhand.errors import InputError
    from tensorhand.pipeline.calibration import calibrate_rig_from_board
    from tensorhand.io.detections import Detections

    _, board = sim_pair
    d = board.detections
    other = Detections(corners=d.corners, marker_ids=d.marker_ids + 100, camera_names=d.camera_names, fps=d.fps)
    with pytest.raises(InputError, match=r"b\.npz.*marker IDs 100\.\.139.*board's IDs 0\.\.39"):
        calibrate_rig_from_board(other, board.rig, board.board, source="b.npz")


def test_board_never_seen_hints_at_the_dictionary(sim_pair):
    import warnings

    from tensorhand.errors import InputError
    from tensorhand.pipeline.calibration import calibrate_rig_from_board
    from tensorhand.io.detections import Detections

    _, board = sim_pair
    d = board.detections
    c = d.corners.copy()
    c[:, 2] = np.nan  # cam2 sees nothing (e.g. its video shows another board)
    part = Detections(corners=c, marker_ids=d.marker_ids, camera_names=d.camera_names, fps=d.fps)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        _, rep = calibrate_rig_from_board(part, board.rig, board.board, videos={"cam2": "v/cam2_board.mp4"})
    assert not [x for x in w if "never saw" in str(x.message)]  # returned as data, not warned
    found = [p for p in rep["problems"] if "never saw" in p["message"]]
    assert [p["camera"] for p in found] == ["cam2"] and rep["warnings"] == [p["message"] for p in rep["problems"]]
    msg = [p["message"] for p in found]
    assert len(msg) == 1 and "v/cam2_board.mp4" in msg[0] and "dictionary (DICT_4X4_50)" in msg[0]
    assert "legacy" in msg[0] and not rep["cameras"]["cam2"]["registered"]
    none = Detections(corners=np.full_like(c, np.nan), marker_ids=d.marker_ids, camera_names=d.camera_names,
                      fps=d.fps)
    with pytest.raises(InputError, match=r"no camera saw the board.*dictionary"):
        calibrate_rig_from_board(none, board.rig, board.board)
