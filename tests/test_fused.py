"""The multi-view fused segment method against the simulator's truth (issue 9, item 3)."""

import dataclasses
import warnings

import numpy as np
import pytest
import torch

import tensorhand.fused as FU
from tensorhand.engine import EngineOptions, fused_poses, run_engine, segment_offsets
from tensorhand.testing.evaluate import angle_errors, oracle_angles, oracle_choice, truth_angles
from tensorhand.testing.evaluate_video import true_segment_frames
from tensorhand.truth_angles import orient_mat_angles
from tensorhand.io import Detections
from tensorhand.synth import SimConfig, simulate_session


def _rot_err_deg(A, B):
    tr = (torch.as_tensor(A, dtype=torch.float64) * torch.as_tensor(B, dtype=torch.float64)).sum((-1, -2))
    return torch.rad2deg(torch.arccos(((tr - 1) / 2).clamp(-1, 1)))


@pytest.fixture(scope="module")
def session():
    sim = simulate_session(SimConfig(n_frames=60, seed=3))  # 5 cameras, clean Gaussian corner noise 0.3 px
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_engine(sim.detections, sim.rig, sim.layout, EngineOptions(zero="absolute"))  # no zero: exact truth
    idx = sim.layout.indices(res.session.marker_ids)
    return sim, res, idx


def _truth_offsets(sim, idx):
    Rm, pm = torch.as_tensor(sim.truth["R_marker"]), torch.as_tensor(sim.truth["p_marker"])
    sp, sd = torch.as_tensor(idx.seg_prox), torch.as_tensor(idx.seg_dist)
    Rp = Rm[0, sp]
    return Rp.transpose(-1, -2) @ Rm[0, sd], (Rp.transpose(-1, -2) @ (pm[0, sd] - pm[0, sp])[..., None])[..., 0]


def test_marker_offsets_from_the_session_match_the_mounting_truth(session):
    sim, res, idx = session
    R_off, t_off, n = segment_offsets(res.session, idx)
    Rt, tt = _truth_offsets(sim, idx)
    err = _rot_err_deg(R_off, Rt)
    assert (n >= 10).all()
    assert float(err.max()) < 0.3
    assert float((t_off - tt).norm(dim=-1).max()) < 0.6
    # the mounting errors (2 deg RMS per marker) are real: the nominal placement (identity) would fail
    assert float(_rot_err_deg(torch.eye(3).expand_as(Rt), Rt).median()) > 1.0


def test_fused_poses_recover_the_true_segment_poses(session):
    sim, res, idx = session
    st = res.session
    fp = fused_poses(st, idx, segment_offsets(st, idx)[:2], 0, st.choice.shape[0])
    sp = torch.as_tensor(idx.seg_prox)
    R_true = torch.as_tensor(sim.truth["R_marker"])[:, sp]  # segment frame = proximal marker frame
    p_true = torch.as_tensor(sim.truth["p_marker"])[:, sp]
    fitted = torch.isfinite(fp.rms_px)
    assert fitted.float().mean() > 0.6
    err = _rot_err_deg(fp.R, R_true)[fitted]
    assert float(err.median()) < 0.4 and float(err.quantile(0.99)) < 2.0
    assert float((fp.t - p_true).norm(dim=-1)[fitted].median()) < 0.3
    assert float(fp.rms_px[fitted].median()) < 0.5  # the corner noise is 0.3 px
    assert fp.ok[fitted].float().mean() > 0.8
    # seen by one camera only: both markers (8 corners) beat the best single-marker IPPE rotation of that camera
    one = fitted & (fp.n_cameras == 1)
    assert one.sum() > 5
    R_sel = st.packed.dense().R[:, :, :, 0][:, :, sp]  # u = 0 of the proximal markers (f, C, S, 3, 3)
    e_ippe = _rot_err_deg(R_sel, R_true[:, None]).nan_to_num(1e9).min(1).values  # best camera, best-error solution
    assert float(_rot_err_deg(fp.R, R_true)[one].median()) < float(e_ippe[one].median())


def test_fused_beats_the_oracle_selection_orient_mat(session):
    """The issue's acceptance criterion on clean simulated corners: fused beats the per-camera floor."""
    sim, res, idx = session
    truth = truth_angles(sim.truth, "orient_mat", "mean")  # orient_mat: the proximal markers' rotations
    oracle = oracle_choice(res.session, sim.truth["R_marker_cam"])
    oang = oracle_angles(res, oracle, EngineOptions(methods=("orient_mat",), zero="absolute"))[0]
    # fused: its own segment frames (EngineOptions.segment_frame) on the true marker poses
    R = true_segment_frames(sim.truth["R_marker"], idx.seg_prox, idx.seg_dist,
                            res.selection_report["fused_segment_frame"])
    jp, jd = idx.seg_prox[idx.joint_prox], idx.seg_prox[idx.joint_dist]
    truth_f = orient_mat_angles(R[:, jp], R[:, jd], float(sim.layout.handedness_sign))
    e_fused = angle_errors(res.angle_tensors["fused"].numpy(), truth_f, None)  # absolute angles vs absolute truth
    e_oracle = angle_errors(oang["orient_mat"].numpy(), truth, None)
    rf = np.sqrt(np.nanmean(e_fused ** 2, axis=(0, 1)))
    ro = np.sqrt(np.nanmean(e_oracle ** 2, axis=(0, 1)))
    assert (rf < ro).all(), (rf, ro)
    assert rf[0] < 0.6 * ro[0]
    # coverage: fused measures a joint wherever orient_mat does (orient_mat needs both in one camera)
    fin = {m: np.isfinite(res.angle_tensors[m].numpy()) for m in ("fused", "orient_mat")}
    assert (fin["fused"] >= fin["orient_mat"]).all()


def test_fused_rows_in_the_angles_table(session):
    sim, res, idx = session
    df = res.angles
    f = df[df.method == "fused"]
    assert len(f) == len(df[df.method == "orient_mat"])  # all three DOFs, like orient_mat
    assert set(f.variant) == {"gn"}
    assert (f.n_cameras[f.angle_deg.notna()] >= 1).all() and (f.n_cameras[f.angle_deg.isna()] == 0).all()
    assert (f.n_cameras <= 5).all()
    assert "fused" in res.selection_report["zero_frames"]


def test_nan_where_a_segment_is_unseen(session):
    sim, _, idx = session
    det = sim.detections
    corners = det.corners.copy()
    s = 5  # hide both markers of one segment in every camera for frames 10..19
    slot = {int(m): i for i, m in enumerate(det.marker_ids)}
    mk = [slot[sim.layout.marker_ids[idx.seg_prox[s]]], slot[sim.layout.marker_ids[idx.seg_dist[s]]]]
    for m in mk:
        corners[10:20, :, m] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_engine(Detections(corners, det.marker_ids, det.camera_names, det.fps), sim.rig, sim.layout,
                         EngineOptions(methods=("fused",), zero="absolute"))
    fp = fused_poses(res.session, idx, segment_offsets(res.session, idx)[:2], 0, 60)
    assert torch.isnan(fp.R[10:20, s]).all() and (fp.n_cameras[10:20, s] == 0).all()
    joints = [j for j in range(len(idx.joint_prox)) if s in (idx.joint_prox[j], idx.joint_dist[j])]
    assert joints
    a = res.angle_tensors["fused"]
    assert torch.isnan(a[10:20, joints]).all()
    assert (res.n_cameras["fused"][10:20, joints] == 0).all()
    assert torch.isfinite(a[:10, joints, 0]).any()


def test_cameras_without_extrinsics_do_not_contribute(session):
    sim, _, idx = session
    rig = sim.rig
    cams = dict(rig.cameras)
    name = next(n for n in cams if n != rig.reference_camera)
    cams[name] = dataclasses.replace(cams[name], R_to_ref=None, T_to_ref=None)
    rig2 = dataclasses.replace(rig, cameras=cams)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_engine(sim.detections, rig2, sim.layout, EngineOptions(methods=("fused",)))
    st = res.session
    fp = fused_poses(st, idx, segment_offsets(st, idx)[:2], 0, 60)
    assert int(fp.n_cameras.max()) <= 4
    sp = torch.as_tensor(idx.seg_prox)
    fitted = torch.isfinite(fp.rms_px)
    assert float(_rot_err_deg(fp.R, torch.as_tensor(sim.truth["R_marker"])[:, sp])[fitted].median()) < 0.5


def _toy_problem(device, dtype, G=6, noise_px=0.3):
    """Two cameras, one segment, three frames; observations simulated from known poses (+ noise)."""
    gen = torch.Generator().manual_seed(0)
    C, S, P = 2, 1, 3
    ang = torch.tensor([0.0, 0.5])
    R_cam = torch.stack([torch.tensor([[torch.cos(a), 0.0, torch.sin(a)], [0.0, 1.0, 0.0],
                                       [-torch.sin(a), 0.0, torch.cos(a)]]) for a in ang]).double()
    T_cam = torch.tensor([[0.0, 0.0, 0.0], [-100.0, 0.0, 20.0]], dtype=torch.float64)
    R_off = FU.project_to_so3(torch.eye(3, dtype=torch.float64) + 0.05 * torch.randn(3, 3, generator=gen,
                                                                                       dtype=torch.float64))[None]
    t_off = torch.tensor([[15.0, 0.5, -1.0]], dtype=torch.float64)
    X = FU.segment_points(R_off, t_off, 9.0, torch.ones(C, dtype=torch.float64))  # (C, S, 8, 3)
    R_true = FU.project_to_so3(torch.eye(3, dtype=torch.float64) + 0.3 * torch.randn(P, 3, 3, generator=gen,
                                                                                      dtype=torch.float64))
    R_true = R_true @ torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))  # z toward the cameras
    t_true = torch.tensor([[5.0, -3.0, 250.0]], dtype=torch.float64) + torch.randn(P, 3, generator=gen,
                                                                                    dtype=torch.float64)
    problem = torch.tensor([0, 0, 0, 1, 1, 2])[:G]
    camera = torch.tensor([0, 1, 0, 0, 0, 1])[:G]
    marker = torch.tensor([0, 0, 1, 0, 1, 1])[:G]
    Xw = torch.einsum("gab,gkb->gka", R_true[problem], X[camera, 0].reshape(-1, 2, 4, 3)[torch.arange(G), marker])
    Xw = Xw + t_true[problem, None]
    Y = torch.einsum("gba,gkb->gka", R_cam[camera], Xw + T_cam[camera, None])
    xy = Y[..., :2] / Y[..., 2:] + noise_px / 1800 * torch.randn(G, 4, 2, generator=gen, dtype=torch.float64)
    focal = torch.full((C, 2), 1800.0, dtype=torch.float64)
    kw = dict(device=device)
    return dict(xy=xy.to(dtype=dtype, **kw), problem=problem.to(**kw), camera=camera.to(**kw),
                marker=marker.to(**kw), X=X.to(**kw), R_cam=R_cam.to(**kw), T_cam=T_cam.to(**kw),
                focal=focal.to(**kw)), R_true.to(**kw), t_true.to(**kw)


def test_problems_renumbered_with_their_segments_give_the_same_fit():
    """The engine fits only the problems with observations, renumbered (segment given apart): same poses; and
    FusedPoses.scatter puts them back, the others not fitted."""
    args, R_true, t_true = _toy_problem(torch.device("cpu"), torch.float64)
    R0, t0 = R_true, t_true + 1.0
    ref = FU.fuse_segment_poses(**args, R0=R0, t0=t0)
    # five problems, three of them observed (0 → 4, 1 → 0, 2 → 2), numbered with S = 1 so problem % S says nothing
    order = torch.tensor([4, 0, 2])
    args2 = dict(args, problem=order[args["problem"]], segment=torch.zeros_like(args["problem"]))
    R5 = torch.full((5, 3, 3), float("nan"), dtype=torch.float64)
    t5 = torch.full((5, 3), float("nan"), dtype=torch.float64)
    R5[order], t5[order] = R0, t0
    fp = FU.fuse_segment_poses(**args2, R0=R5, t0=t5)
    torch.testing.assert_close(fp.R[order], ref.R)
    torch.testing.assert_close(fp.rot_std_deg[order], ref.rot_std_deg)
    assert torch.equal(fp.ok[order], ref.ok) and not fp.ok[[1, 3]].any()
    has = torch.tensor([True, False, True, False, True])
    back = FU.FusedPoses.scatter(ref, has)
    torch.testing.assert_close(back.R[has], ref.R)
    assert torch.isnan(back.R[~has]).all() and (back.n_cameras[~has] == 0).all() and not back.ok[~has].any()


def test_fuse_segment_poses_on_a_toy_problem(device, dtype):
    args, R_true, t_true = _toy_problem(device, dtype, noise_px=0.0)  # exact corners: exact recovery
    # start 5 deg and 3 mm off
    d = torch.tensor([0.05, -0.06, 0.04], dtype=torch.float64, device=device)
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix
    R0 = axis_angle_to_rotation_matrix(d.expand(3, 3)) @ R_true
    fp = FU.fuse_segment_poses(**args, R0=R0, t0=t_true + 3.0, iters=6)
    assert fp.R.dtype == torch.float64 and fp.R.device.type == device.type
    assert fp.ok.all()
    assert float(_rot_err_deg(fp.R, R_true).max()) < 0.01
    assert float((fp.t - t_true).norm(dim=-1).max()) < 0.01
    assert fp.n_cameras.tolist() == [2, 1, 1]
    # with 0.3 px noise: within a few of the fit's own rotation uncertainty
    args_n, _, _ = _toy_problem(device, dtype)
    fpn = FU.fuse_segment_poses(**args_n, R0=R0, t0=t_true + 3.0, iters=6)
    assert (_rot_err_deg(fpn.R, R_true) < 5 * fpn.rot_std_deg).all()
    # a problem without observations is NaN
    args2, _, _ = _toy_problem(device, dtype, G=5)
    fp2 = FU.fuse_segment_poses(**args2, R0=R0, t0=t_true + 3.0)
    assert torch.isnan(fp2.R[2]).all() and fp2.n_cameras[2] == 0 and not fp2.ok[2]


def test_normal_equations_match_autograd():
    """The analytic Jacobian of _evaluate (H = JᵀWJ, g = JᵀWr) against autograd of the residuals."""
    args, R_true, t_true = _toy_problem(torch.device("cpu"), torch.float64)
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix
    R = axis_angle_to_rotation_matrix(torch.tensor([[0.02, 0.01, -0.03]] * 3, dtype=torch.float64)) @ R_true
    t = t_true + torch.tensor([0.5, -0.2, 1.0], dtype=torch.float64)
    G = args["xy"].shape[0]
    Xg = args["X"].reshape(2, 1, 2, 4, 3)[args["camera"], 0, args["marker"]]  # (G, 4, 3)
    Rc, Tc, f = args["R_cam"][args["camera"]], args["T_cam"][args["camera"]], args["focal"][args["camera"]]
    cam = torch.cat([Rc.transpose(-1, -2).reshape(G, 9), Tc, f], 1).T  # (14, G)
    m = torch.ones(4, G, dtype=torch.float64)  # corner-major layout (…, 4, G)
    cost, e, mm, H, g = FU._evaluate(R.reshape(-1, 9), t, Xg.permute(2, 1, 0), args["xy"].permute(2, 1, 0), m, cam,
                                     args["problem"], 3, 1e9)  # huge Huber threshold: plain least squares

    def residuals(delta):  # (3, 6) increments → all residuals (px)
        Rn = axis_angle_to_rotation_matrix(delta[:, :3]) @ R
        tn = t + delta[:, 3:]
        Xw = torch.einsum("gab,gkb->gka", Rn[args["problem"]], Xg) + tn[args["problem"], None]
        Y = torch.einsum("gba,gkb->gka", Rc, Xw + Tc[:, None])
        return ((Y[..., :2] / Y[..., 2:] - args["xy"]) * f[:, None]).reshape(-1)

    delta0 = torch.zeros(3, 6, dtype=torch.float64)
    J = torch.autograd.functional.jacobian(residuals, delta0).reshape(-1, 18)
    r = residuals(delta0)
    torch.testing.assert_close(H, torch.stack([(J[:, 6 * p:6 * p + 6].T @ J[:, 6 * p:6 * p + 6]) for p in range(3)]),
                               rtol=1e-8, atol=1e-6)
    torch.testing.assert_close(g, torch.stack([J[:, 6 * p:6 * p + 6].T @ r for p in range(3)]), rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(cost, torch.zeros(3, dtype=torch.float64).index_add_(
        0, args["problem"].repeat_interleave(8), 0.5 * r ** 2), rtol=1e-10, atol=1e-12)


def test_marker_offsets_reject_wrongly_selected_samples():
    """20 % of the samples from a wrong solution (25 deg off): the robust estimate stays at the truth."""
    gen = torch.Generator().manual_seed(1)
    N, S = 400, 2

    def rand_rot(n, scale):
        return FU.project_to_so3(torch.eye(3, dtype=torch.float64) + scale * torch.randn(n, 3, 3, generator=gen,
                                                                                          dtype=torch.float64))

    R_off = rand_rot(S, 0.05)
    t_off = torch.tensor([[15.0, 0.4, -0.3], [11.0, -0.5, 0.2]], dtype=torch.float64)
    Rp = rand_rot(N * S, 0.4).reshape(N, S, 3, 3)
    tp = torch.tensor([0.0, 0.0, 250.0], dtype=torch.float64) + 10 * torch.randn(N, S, 3, generator=gen,
                                                                                 dtype=torch.float64)
    Rd = Rp @ R_off @ rand_rot(N * S, 0.01).reshape(N, S, 3, 3)  # ~1 deg noise
    td = tp + (Rp @ t_off[..., None])[..., 0] + 0.2 * torch.randn(N, S, 3, generator=gen, dtype=torch.float64)
    bad = torch.rand(N, S, generator=gen) < 0.2
    c, s_ = np.cos(np.deg2rad(25.0)), np.sin(np.deg2rad(25.0))
    tilt = torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s_], [0.0, s_, c]], dtype=torch.float64)  # the other solution
    Rd = torch.where(bad[..., None, None], Rd @ tilt, Rd)
    td = torch.where(bad[..., None], td + 5.0, td)
    ok = torch.ones(N, S, dtype=torch.bool)
    R_est, t_est, n = FU.marker_offsets(Rp, tp, Rd, td, ok)
    assert float(_rot_err_deg(R_est, R_off).max()) < 0.3
    assert float((t_est - t_off).norm(dim=-1).max()) < 0.1
    assert ((n < 0.85 * N) & (n > 0.7 * N)).all()  # the wrong ones are left out
    # a plain (non-robust) mean would not be
    plain = FU.project_to_so3((Rp.transpose(-1, -2) @ Rd).mean(0))
    assert float(_rot_err_deg(plain, R_off).min()) > 2.0
