"""Levenberg–Marquardt bundle adjustment by variable projection (SPEC §7).

Why variable projection (and not a Schur-complement step on the joint problem)
------------------------------------------------------------------------------
The unknowns split into a few camera parameters ``theta`` (6 per free
camera + 1 size factor each: 29 for five cameras) and very many per-object
poses ``xi`` (6 per board frame, or per marker per frame), and every
residual touches exactly one object. We eliminate the poses:

* **inner problem** — for the current cameras every group of objects is
  solved independently: a batched Levenberg–Marquardt (IRLS Gauss–Newton)
  on its 6 (or 6P) pose parameters, the 6×6 normal blocks assembled with
  ``segment_sum`` from per-observation (8 × 6) Jacobians and solved all at
  once (an unrolled batched Cholesky);
* **outer problem** — ``optimistix.LevenbergMarquardt`` on ``theta`` only,
  for the reduced cost ``½|r(theta, xi*(theta))|²``. Its Gauss–Newton
  model uses Kaufman's variable-projection Jacobian
  ``J_red = J_c − J_x H⁻¹ J_xᵀ J_c``, never formed: its normal matrix is
  the Schur complement ``J_cᵀ J_c − Bᵀ H⁻¹ B`` (``B = J_xᵀ J_c``) and its
  gradient ``J_cᵀ r − Bᵀ H⁻¹ J_xᵀ r``, both assembled from the analytic
  per-observation (8 × 13) Jacobians (own camera + own object) with
  segment sums (:func:`reduced_system`). optimistix receives them in
  square-root information form (:func:`_sqrt_form`): the function it
  minimises returns ``y = [L⁻¹ g; sqrt(2 cost − |L⁻¹ g|²)]`` (``S = L Lᵀ``)
  with the Jacobian ``[Lᵀ; 0]`` supplied by a ``jax.custom_jvp``, so that
  ``½|y|²`` is the true reduced cost at every point and ``½|y + J δ|²`` is
  exactly the Gauss–Newton model ``½|r + J_red δ|²``: the LM iterates,
  damping, step acceptance and result codes are optimistix's, but each
  Jacobian costs one pass over the observations instead of 29 forward
  tangents through the whole pipeline (and a dense N·8 × 29 matrix).

Compared with a hand-written Schur-complement LM on the joint problem this
keeps the solver (damping, acceptance, termination, result codes) in
optimistix, keeps the fixed reference camera out of the optimised vector by
construction, and every outer step sees poses at their optimum (steps on
the cameras are not limited by pose nonlinearity). The two share the
linear algebra: the reduced normal matrix *is* the Schur complement. The
cost per outer step is O(N) — a few inner Gauss–Newton passes plus one
13-column linearisation — hence linear in the number of frames.

Inner warm start: every outer evaluation starts the pose solves from the
poses at the starting cameras moved by their first-order sensitivity
``dxi*/dtheta = −H⁻¹ B`` (computed once), with little damping, and a group
stops as soon as its next Gauss–Newton step would lower its cost by less
than ``inner_rtol`` — typically 2–3 linearisations per outer evaluation.

Termination: optimistix's Cauchy test acts on ``theta`` (rad, mm, log size;
``outer_rtol``/``outer_atol``) and on ``y``: its last entry is
``sqrt(2 cost)``, so the ``y`` test includes a relative cost-change test,
and its first entries (the gradient in whitened coordinates) go to zero.
Their absolute tolerance is not normalised by the number of residuals, so
long sessions take a few more (rejected) steps at float64 noise; scaling
``y`` by ``1/sqrt(n)`` changes the path instead (optimistix damps with
``λ I`` in absolute units), so it is not done (step counts:
docs/DESIGN.md, "Bundle adjustment").

Performance note: XLA on CPU fuses consumers into producers and drops
``optimization_barrier``; where one projection feeds ~100 Jacobian sums it
recomputed the projection in each. :func:`~tensorhand.ba.linearize.materialised` routes such
intermediates through a conditional so they are written once.

With plug-in residuals that couple the objects of a group (the joint-limit
prior couples the markers of a frame), the objects they read
(``PriorTerm.objects``, e.g. the 20 proximal markers of the 40) form one
dense (6Pc × 6Pc) block per group and the others keep their 6 × 6 blocks
(:class:`~tensorhand.ba.inner.GroupSystem`); exact, O(G (6Pc)³). A parameter no residual touches
(a marker unseen in that frame) is pinned (:func:`~tensorhand.ba.inner.pin_unconstrained`).
Where a plug-in stays active at the optimum (a residual that is not zero
there), the inner Gauss–Newton converges only linearly and often runs to
``inner_max_iters``.
"""

from __future__ import annotations

import dataclasses
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from .._checks import check_shape
from .inner import group_system, merge_objects, solve_blocks, solve_inner
from .linearize import ObsConst, cam_obs, linearize, materialised, mT, obj_obs, obs_constants
from .model import mm
from .problem import BAArrays, BAConfig, cameras, full_residuals, n_theta

__all__ = ["BASolution", "ObsConst", "obs_constants", "solve", "solve_inner", "reduced_system", "make_solver"]


def _camera_chart(theta: jnp.ndarray, a: BAArrays) -> jnp.ndarray:
    """(C·7, n_theta): d(camera local perturbation (φ_c, ε_c, du_c))/dθ at ``theta``."""
    R0, _, _ = cameras(theta, a)

    def local(th: jnp.ndarray) -> jnp.ndarray:
        R, t, sig = cameras(th, a)
        M = mm(R, mT(R0))
        phi = 0.5 * jnp.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], -1)
        return jnp.concatenate([phi, t, jnp.log(sig)[:, None]], axis=1)          # (C, 7)

    J = jax.jacfwd(local)(theta)                                                 # (C, 7, n_theta)
    return J.reshape(-1, theta.shape[0])


def reduced_system(theta: jnp.ndarray, xi: jnp.ndarray, a: BAArrays, cfg: BAConfig, ob: ObsConst,
                   sorted_: bool = False, sensitivity: bool = False) -> tuple[jnp.ndarray, ...]:
    """Gauss–Newton normal equations of the variable-projection problem at (theta, xi = xi*(theta)).

    With ``J_c``, ``J_x`` the Jacobians of all residuals wrt cameras and poses,
    the reduced Jacobian is ``J_red = J_c − J_x H⁻¹ B`` (``H = J_xᵀ J_x``
    block-diagonal per group, ``B = J_xᵀ J_c``), so

        ``J_redᵀ J_red = J_cᵀ J_c − Bᵀ H⁻¹ B``  (the Schur complement),
        ``J_redᵀ r = J_cᵀ r − Bᵀ H⁻¹ J_xᵀ r``,

    assembled from per-observation (8 × 13) blocks with segment sums; no
    Jacobian over all residuals is ever formed. The residual Jacobian is the
    exact one of ``r = s(|e|²) e`` (robust factor differentiated).

    Returns:
        ``S`` (n_theta, n_theta), ``grad`` (n_theta,), ``cost`` = 0.5 Σ r² (plug-ins included);
        with ``sensitivity`` also ``dxi*/dtheta`` (G, P, 6, n_theta) (implicit
        function theorem, Gauss–Newton form ``−H⁻¹ B``).
    """
    G, P = xi.shape[:2]
    C = a.fx.shape[0]
    e, s, ds, J = linearize(obj_obs(xi, a, ob), cam_obs(theta, a, ob), ob, cfg, a.loss_scale, True)

    def sums(e: jnp.ndarray, s: jnp.ndarray, ds: jnp.ndarray, J: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        eu, ev, su, dsu = e[:4], e[4:], s[:4], ds[:4]
        Wuu, Wuv, Wvv = su + 2.0 * dsu * eu * eu, 2.0 * dsu * eu * ev, su + 2.0 * dsu * ev * ev
        Jr = jnp.concatenate([Wuu * J[:, :4] + Wuv * J[:, 4:], Wuv * J[:, :4] + Wvv * J[:, 4:]], axis=1)  # of r = s e
        return Jr, s * e

    Jr, r = materialised(sums, a.loss_scale > -1.0, e, s, ds, J)

    def blocks(Jr: jnp.ndarray, r: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
        Jp, Jc = Jr[:6], Jr[6:]
        Vo = jnp.concatenate([sum(Jp[:, None, k] * Jp[None, :, k] for k in range(8)).reshape(36, -1),
                              sum(Jp[:, k] * r[k] for k in range(8)), 0.5 * sum(r[k] * r[k] for k in range(8))[None]])
        Vb = sum(Jp[:, None, k] * Jc[None, :, k] for k in range(8)).reshape(42, -1)
        Vc = jnp.concatenate([sum(Jc[:, None, k] * Jc[None, :, k] for k in range(8)).reshape(49, -1),
                              sum(Jc[:, k] * r[k] for k in range(8))])
        return Vo, Vb, Vc

    Vo, Vb, Vc = materialised(blocks, a.loss_scale > -1.0, Jr, r)
    So = jax.ops.segment_sum(Vo.T, ob.obj, num_segments=G * P, indices_are_sorted=sorted_)
    Sb = jax.ops.segment_sum(Vb.T, ob.objcam, num_segments=G * P * C, indices_are_sorted=sorted_)
    Sc = jax.ops.segment_sum(Vc.T, ob.cam, num_segments=C)
    Hx = So[:, :36].reshape(-1, 6, 6)
    Bx = jnp.swapaxes(Sb.reshape(G * P, C, 6, 7), 1, 2).reshape(G * P, 6, C * 7)
    sys = group_system(xi, a, cfg, Hx, So[:, 36:42], So[:, 42], Bx)
    U = Sc[:, :49].reshape(C, 7, 7)
    Ublk = jnp.einsum("cij,cd->cidj", U, jnp.eye(C, dtype=U.dtype)).reshape(C * 7, C * 7)
    gc = Sc[:, 49:56].reshape(-1)
    xc, xf = solve_blocks(sys, jnp.concatenate([sys.Bc, sys.gc[..., None]], axis=-1),
                           jnp.concatenate([sys.Bf, sys.gf[..., None]], axis=-1))
    S_loc = Ublk - jnp.einsum("gik,gil->kl", sys.Bc, xc[..., :-1]) - jnp.einsum("gik,gil->kl", sys.Bf, xf[..., :-1])
    g_loc = gc - jnp.einsum("gik,gi->k", sys.Bc, xc[..., -1]) - jnp.einsum("gik,gi->k", sys.Bf, xf[..., -1])
    L = _camera_chart(theta, a)
    S = L.T @ S_loc @ L
    out = (0.5 * (S + S.T), L.T @ g_loc, jnp.sum(sys.cost))
    if sensitivity:
        M = merge_objects(xc[..., :-1], xf[..., :-1], cfg, G, P)          # (G, P, 6, 7C)
        out = out + (-(M @ L),)
    return out


def _sqrt_form(S: jnp.ndarray, grad: jnp.ndarray, cost: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Square-root information form: ``y = [Lᵀ-coordinates of the gradient; ρ]`` and ``L`` (S = L Lᵀ).

    ``J_v = [Lᵀ; 0]`` and ``y = [L⁻¹ grad; sqrt(2 cost − |L⁻¹ grad|²)]``
    satisfy ``J_vᵀ J_v = S``, ``J_vᵀ y = grad`` and ``½|y|² = cost``: the
    Gauss–Newton model ``½|y + J_v δ|²`` equals ``½|r + J_red δ|²`` for all δ.
    """
    d = jnp.diagonal(S)
    Sj = S + jnp.eye(S.shape[0], dtype=S.dtype) * (1e-12 * jnp.max(d) + 1e-300)
    L = jnp.linalg.cholesky(Sj)
    rt = jax.scipy.linalg.solve_triangular(L, grad, lower=True)
    rho = jnp.sqrt(jnp.maximum(2.0 * cost - jnp.sum(rt * rt), 0.0))
    return jnp.concatenate([rt, rho[None]]), L


@dataclass
class BASolution:
    """Result of :func:`solve`.

    Attributes:
        theta: (n_theta,) camera parameters at the optimum.
        xi: (G, P, 6) object increments at the optimum.
        result: optimistix result message (``"successful"`` when converged).
        success: the outer LM converged (or there was nothing to optimise).
        n_steps: outer LM steps.
        cost0, cost: ``0.5 Σ r²`` at the start (poses solved for the starting
            cameras) and at the end.
        inner_converged: fraction of groups whose final inner solve converged.
        compile_s, solve_s: wall time of compilation and of the solve.
        xi_start: (G, P, 6) poses solved for the starting cameras.
        stages: the robust-loss scales (px) of the stages run.
    """

    theta: np.ndarray
    xi: np.ndarray
    result: str
    success: bool
    n_steps: int
    cost0: float
    cost: float
    inner_converged: float
    compile_s: float
    solve_s: float
    xi_start: np.ndarray | None = None
    stages: list | None = None


def make_solver(cfg: BAConfig, obs_sorted: bool = False) -> Callable[..., tuple]:
    """The jittable solve ``run(theta0, xi0, a) -> (theta, xi, result, n_steps, cost0, cost, conv, xi_start)``.

    Args:
        cfg: static settings.
        obs_sorted: the observations are sorted by object (``obs_group · P +
            obs_obj``) and, within an object, by camera (faster segment sums).
    """
    lm = optx.LevenbergMarquardt(rtol=cfg.outer_rtol, atol=cfg.outer_atol,
                                 linear_solver=lx.Normal(lx.Cholesky()))

    @jax.custom_jvp
    def reduced(theta: jnp.ndarray, start: tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray], a: BAArrays,
                ob: ObsConst) -> jnp.ndarray:
        return _reduced_primal(theta, start, a, ob)[0]

    def _reduced_primal(theta: jnp.ndarray, start: tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray], a: BAArrays,
                        ob: ObsConst) -> tuple[jnp.ndarray, jnp.ndarray]:
        # inner start: the poses at theta_a moved by their first-order sensitivity
        theta_a, xi_a, D = start
        xi0 = xi_a + D @ (theta - theta_a)
        xi = solve_inner(theta, xi0, a, cfg, ob, obs_sorted, lam0=1e-6)[0]
        S, grad, cost = reduced_system(theta, xi, a, cfg, ob, obs_sorted)
        return _sqrt_form(S, grad, cost)

    @reduced.defjvp
    def _reduced_jvp(primals: tuple, tangents: tuple) -> tuple[jnp.ndarray, jnp.ndarray]:
        # Gauss–Newton Jacobian of the square-root form (see the module docstring);
        # tangents of start / a / ob are data and ignored.
        y, L = _reduced_primal(*primals)
        dtheta = tangents[0]
        return y, jnp.concatenate([L.T @ dtheta, jnp.zeros((1,), y.dtype)])

    def fn(theta: jnp.ndarray, args: tuple) -> tuple[jnp.ndarray, None]:
        start, a, ob = args
        return reduced(theta, start, a, ob), None

    def run(theta0: jnp.ndarray, xi0: jnp.ndarray, a: BAArrays) -> tuple:
        ob = obs_constants(a)
        xi_a = xi_s = solve_inner(theta0, xi0, a, cfg, ob, obs_sorted)[0]
        cost0 = 0.5 * jnp.sum(full_residuals(theta0, xi_a, a, cfg) ** 2)
        if theta0.shape[0] == 0:
            theta, result, steps = theta0, optx.RESULTS.successful, jnp.asarray(0)
        else:
            D = reduced_system(theta0, xi_a, a, cfg, ob, obs_sorted, sensitivity=True)[3]
            sol = optx.least_squares(fn, lm, theta0, args=((theta0, xi_a, D), a, ob), has_aux=True,
                                     max_steps=cfg.outer_max_steps, throw=False)
            theta, result, steps = sol.value, sol.result, sol.stats["num_steps"]
            xi_a = xi_a + D @ (theta - theta0)
        xi, _, conv = solve_inner(theta, xi_a, a, cfg, ob, obs_sorted, lam0=1e-6 if theta0.shape[0] else 1e-3)
        cost = 0.5 * jnp.sum(full_residuals(theta, xi, a, cfg) ** 2)
        return theta, xi, result, steps, cost0, cost, jnp.mean(conv.astype(theta.dtype)), xi_s

    return run


#: Compiled executables of this process, keyed by function, settings and argument shapes: a
#: second problem of the same shapes (a rerun, a rejected refinement retried, tests) skips
#: XLA's compilation, which dominates the wall time of a board refinement (tens of seconds).
_COMPILED: "OrderedDict[tuple, Any]" = OrderedDict()
_COMPILED_MAX = 8


def _compiled(name: str, cfg: BAConfig, obs_sorted: bool, make: Callable[[], Callable], *args: Any) -> Callable:
    """``jax.jit(make()).lower(*args).compile()``, reused for equal (name, cfg, shapes)."""
    leaves, tree = jax.tree.flatten(args)
    key = (name, cfg, obs_sorted, tree, tuple((tuple(x.shape), str(x.dtype)) for x in leaves))
    if key in _COMPILED:
        _COMPILED.move_to_end(key)
        return _COMPILED[key]
    fn = jax.jit(make()).lower(*args).compile()
    _COMPILED[key] = fn
    while len(_COMPILED) > _COMPILED_MAX:
        _COMPILED.popitem(last=False)
    return fn


def _obs_sorted(a: BAArrays) -> bool:
    P = int(a.Ro0.shape[1])
    C = int(a.fx.shape[0])
    key = (np.asarray(a.obs_group) * P + np.asarray(a.obs_obj)) * C + np.asarray(a.obs_cam)
    return bool(np.all(np.diff(key) >= 0))


def solve(a: BAArrays, cfg: BAConfig, theta0: np.ndarray | None = None,
          xi0: np.ndarray | None = None) -> BASolution:
    """Compile and run the bundle adjustment on one problem.

    Args:
        a: the problem's arrays (see :class:`~tensorhand.ba.problem.BAArrays`).
        cfg: static settings.
        theta0: (n_theta,) start (default zeros = the starting rig).
        xi0: (G, P, 6) start (default zeros = the starting poses).
    """
    G, P = a.Ro0.shape[:2]
    if theta0 is not None:
        check_shape(theta0, str(n_theta(a)), "theta0")
    if xi0 is not None:
        check_shape(xi0, f"{G} {P} 6", "xi0")
    theta0 = jnp.zeros((n_theta(a),)) if theta0 is None else jnp.asarray(theta0, jnp.float64)
    xi0 = jnp.zeros((G, P, 6)) if xi0 is None else jnp.asarray(xi0, jnp.float64)
    stages = [float(cfg.loss_scale_px)]
    if cfg.loss != "linear" and cfg.warmup_scale_px > cfg.loss_scale_px:
        stages.insert(0, float(cfg.warmup_scale_px))
    from .problem import raw_errors

    def final_cost(t_: jnp.ndarray, x_: jnp.ndarray, a_: BAArrays) -> jnp.ndarray:
        return 0.5 * jnp.sum(full_residuals(t_, x_, a_, cfg) ** 2)

    def max_err2(t_: jnp.ndarray, x_: jnp.ndarray, a_: BAArrays) -> jnp.ndarray:
        return jnp.max(jnp.sum(raw_errors(t_, x_, a_, cfg) ** 2, -1))

    t0 = time.perf_counter()
    a1 = dataclasses.replace(a, loss_scale=jnp.asarray(1.0))
    srt = _obs_sorted(a)
    compiled = _compiled("solver", cfg, srt, lambda: make_solver(cfg, srt), theta0, xi0, a1)
    cost_fn = _compiled("cost", cfg, srt, lambda: final_cost, theta0, xi0, a1)
    err_fn = _compiled("max_err2", cfg, srt, lambda: max_err2, theta0, xi0, a1) if len(stages) > 1 else None
    t1 = time.perf_counter()
    theta, xi = theta0, xi0
    steps_total, xi_start = 0, None

    run_stages = []
    for k, sc in enumerate(stages):
        if k > 0 and cfg.loss == "huber":
            # Huber equals least squares wherever every corner error is below δ: if that
            # holds at the warm-up optimum, it is the Huber optimum too (skip the stage).
            if float(err_fn(theta, xi, a1)) < sc * sc:
                continue
        out = jax.block_until_ready(compiled(theta, xi, dataclasses.replace(a, loss_scale=jnp.asarray(sc))))
        theta, xi, result, steps, c0, cost, conv, xa = out
        steps_total += int(steps)
        xi_start = xa if xi_start is None else xi_start
        run_stages.append(sc)
    a_final = dataclasses.replace(a, loss_scale=jnp.asarray(stages[-1]))
    cost = float(cost_fn(theta, xi, a_final))
    cost0 = float(cost_fn(theta0, xi_start, a_final))
    t2 = time.perf_counter()
    ok = bool(result == optx.RESULTS.successful)
    msg = "successful" if ok else _result_message(result)
    return BASolution(theta=np.asarray(theta), xi=np.asarray(xi), result=msg, success=ok,
                      n_steps=steps_total, cost0=float(cost0), cost=float(cost),
                      inner_converged=float(conv), compile_s=t1 - t0, solve_s=t2 - t1,
                      xi_start=np.asarray(xi_start), stages=run_stages)


def _result_message(result: optx.RESULTS) -> str:
    """optimistix's own message for a (non-successful) result code."""
    return optx.RESULTS[result] or "failed"
