"""The joint-limit prior moves a deliberately out-of-range joint angle back inside its range."""

import sys
from pathlib import Path

import cv2
import numpy as np

import tensorhand.ba as ba
import jax.numpy as jnp

from tensorhand.io.detections import Detections
from tensorhand.io.rig import CameraModel, Rig
from tensorhand.layout import layout_from_dict

sys.path.insert(0, str(Path(__file__).parent))
from _fixture import rig_geometry  # noqa: E402

LAYOUT = {
    "name": "two_segments", "handedness": "right",
    "hand_frame": {"x_segment": "A", "plane_segment": "B"},
    "segments": {"A": {"ray": "index", "proximal": 0, "distal": 1}, "B": {"ray": "index", "proximal": 2, "distal": 3}},
    "joints": [{"name": "index_PIPJ", "proximal": "A", "distal": "B", "dofs": ["flex_ext"],
                "limits_deg": {"flex_ext": [-10, 10]}}],
}


def _session(flex_deg=30.0, n_cams=2, noise=0.3, seed=0):
    Rc, tc, target, ref = rig_geometry(n_cams, span_deg=25.0)
    K = np.array([[1800.0, 0, 2560.0], [0, 1800.0, 1440.0], [0, 0, 1]])
    dist = np.array([-0.30, 0.10, 0.0, 0.0, 0.0])
    face = np.diag([1.0, -1.0, -1.0])                    # marker z toward the reference camera
    c, s = np.cos(np.radians(flex_deg)), np.sin(np.radians(flex_deg))
    Ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    R = [face, face, face @ Ry, face @ Ry]
    p = [target + np.array(v) for v in ([-30.0, 0, 0], [-12.0, 0, 0], [10.0, 0, 0], [25.0, 0, 0])]
    h = 4.5
    sq = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]])
    rng = np.random.default_rng(seed)
    corners = np.full((1, n_cams, 4, 4, 2), np.nan)
    for j in range(n_cams):
        for m in range(4):
            X = sq @ R[m].T + p[m]
            uv, _ = cv2.projectPoints(X, cv2.Rodrigues(Rc[j])[0], tc[j], K, dist)
            corners[0, j, m] = uv.reshape(4, 2) + rng.normal(scale=noise, size=(4, 2))
    names = [f"cam{j}" for j in range(n_cams)]
    cams = {n: CameraModel(n, K, dist, 5120, 2880, Rc[j].T, Rc[j].T @ tc[j], 9.0) for j, n in enumerate(names)}
    return Detections(corners.astype(np.float32), np.arange(4), names, 30.0), Rig(names[ref], 9.0, cams)


def _flexion(res):
    R = res.R_obj[0]                                       # (P = 4 markers, 3, 3)
    return float(np.asarray(ba.orient_mat_angles(jnp.asarray(R[0]), jnp.asarray(R[2])))[0])


def test_joint_limit_prior_pulls_angle_into_range():
    layout = layout_from_dict(LAYOUT)
    det, rig = _session(flex_deg=30.0)
    # the data say 30° (truth of the fixture), 20° beyond the layout's [-10, 10]
    pri = ba.refine_hand_session(det, rig, layout, refine_cameras=False, joint_limits=True,
                                 joint_limit_weight=20.0, joint_limit_scale_deg=0.5)
    beta = _flexion(pri)
    assert -10.0 - 0.5 <= beta <= 10.0 + 0.5, beta
    # the stiff hinge makes Gauss–Newton converge linearly here (scipy's trf needs ~500
    # evaluations on this 24-parameter problem), so only ask for a decrease of the cost
    assert pri.solution.cost < pri.solution.cost0
    assert 0.0 <= pri.report["solver"]["inner_converged"] <= 1.0


def test_plug_in_jacobian_in_the_local_chart_equals_forward_mode_in_xi():
    """``prior_lin`` differentiates the plug-ins at the current poses and maps through the pose chart;
    it must equal forward-mode AD of the plug-in residuals in the increments ``xi`` themselves."""
    import jax

    from tensorhand.ba.hand import hand_problem
    from tensorhand.ba.inner import coupled_slots, prior_lin
    from tensorhand.ba.problem import prior_residuals

    det, rig = _session(flex_deg=30.0)
    a, cfg, _ = hand_problem(det, rig, layout_from_dict(LAYOUT), joint_limits=True, joint_limit_scale_deg=0.5)
    G, P = a.Ro0.shape[:2]
    cs, _ = coupled_slots(cfg, P)
    assert len(cs) == 2                                    # the joint's two proximal markers
    # away from zero, so that the chart (the SO(3) left Jacobian) is not the identity
    xi = jnp.asarray(np.random.default_rng(2).normal(scale=0.3, size=(G, P, 6)))
    rp, Jp = prior_lin(xi, a, cfg, cs)
    J_ref = jax.jacfwd(lambda x: prior_residuals(x, a, cfg))(xi)          # (G, n, G, P, 6)
    J_ref = jnp.stack([J_ref[g, :, g][:, jnp.asarray(cs)].reshape(J_ref.shape[1], -1) for g in range(G)])
    assert float(jnp.max(jnp.abs(rp - prior_residuals(xi, a, cfg)))) == 0.0
    assert float(jnp.max(jnp.abs(J_ref))) > 1.0            # the limit is active: the test can fail
    np.testing.assert_allclose(np.asarray(Jp), np.asarray(J_ref), rtol=1e-9, atol=1e-9)


def test_joint_limit_jacobian_by_colours_equals_the_dense_one():
    """The joint-limit prior declares which two markers each residual reads; the solver then takes its
    Jacobian along 6 directions per colour (2 colours on the hand's segment tree) instead of 6 per coupled
    marker. Pinned against the dense directions (themselves pinned against forward mode in ``xi`` above), on
    the 40-marker hand."""
    import dataclasses

    from tensorhand.ba.hand import hand_problem
    from tensorhand.ba.inner import coupled_slots, plug_in_colours, prior_lin
    from tensorhand.synth import SimConfig, simulate_session

    sim = simulate_session(SimConfig(n_frames=3, n_cameras=3, seed=5, ease_s=0.0))
    a, cfg, _ = hand_problem(sim.detections, sim.rig, sim.layout, joint_limits=True, joint_limit_scale_deg=0.5)
    G, P = a.Ro0.shape[:2]
    cs, _ = coupled_slots(cfg, P)
    reads, colour = plug_in_colours(cfg, cs)
    assert len(cs) == 20 and colour.max() + 1 == 2
    assert not (reads[:, colour == 0].sum(1) > 1).any() and not (reads[:, colour == 1].sum(1) > 1).any()
    dense = dataclasses.replace(cfg, priors=tuple(dataclasses.replace(p, reads=None) for p in cfg.priors))
    assert plug_in_colours(dense, cs) is None
    # large increments: many angles beyond their limits, so that most of the Jacobian is not zero
    xi = jnp.asarray(np.random.default_rng(4).normal(scale=1.5, size=(G, P, 6)))
    rp, J = prior_lin(xi, a, cfg, cs)
    rp_d, J_d = prior_lin(xi, a, dense, cs)
    assert float(jnp.max(jnp.abs(rp - rp_d))) == 0.0
    nz = np.abs(np.asarray(J_d)) > 1e-9
    assert nz.sum() > 200                                   # 276 here: the test can fail
    slots_moved = nz.reshape(G, -1, len(cs), 6).any(axis=(0, 1, 3))
    assert slots_moved[colour == 0].sum() >= 3 and slots_moved[colour == 1].sum() >= 3
    np.testing.assert_allclose(np.asarray(J), np.asarray(J_d), rtol=1e-12, atol=1e-12)


def test_a_misdeclared_reads_is_an_error_naming_the_plug_in():
    """A ``reads`` that does not match the residuals would silently zero derivatives: it is refused instead."""
    import dataclasses

    import pytest

    from tensorhand.ba.hand import hand_problem
    from tensorhand.ba.inner import coupled_slots, prior_lin
    from tensorhand.synth import SimConfig, simulate_session

    sim = simulate_session(SimConfig(n_frames=2, n_cameras=3, seed=5, ease_s=0.0))
    a, cfg, _ = hand_problem(sim.detections, sim.rig, sim.layout, joint_limits=True)
    G, P = a.Ro0.shape[:2]
    cs, _ = coupled_slots(cfg, P)
    xi = jnp.zeros((G, P, 6))
    (term,) = cfg.priors
    short = dataclasses.replace(cfg, priors=(dataclasses.replace(term, reads=term.reads[:-1]),))
    with pytest.raises(ValueError, match=r"plug-in 'joint_limits': reads has \d+ entries for \d+ residuals"):
        prior_lin(xi, a, short, cs)
    outside = max(set(range(P)) - set(term.objects))
    stray = dataclasses.replace(cfg, priors=(dataclasses.replace(term, reads=((outside,),) + term.reads[1:]),))
    with pytest.raises(ValueError, match=rf"plug-in 'joint_limits': reads names object slots \[{outside}\]"):
        prior_lin(xi, a, stray, cs)
