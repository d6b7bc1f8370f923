"""Levenberg–Marquardt bundle adjustment by variable projection (SPEC §7).

Why variable projection (and not a Schur-complement step)
---------------------------------------------------------
The unknowns split into a few camera parameters ``theta`` (6 per free
camera + 1 size factor each: 29 for five cameras) and very many per-object
poses ``xi`` (6 per board frame, or per marker per frame), and every
residual touches exactly one object. We eliminate the poses:

* **inner problem** — for the current cameras, every group of objects is
  solved independently: a vmapped, batched Levenberg–Marquardt on its 6
  (or 6P) pose parameters, the 6×6 normal blocks assembled with
  ``segment_sum`` over the observations and solved all at once; no
  Jacobian over poses is ever formed beyond the per-observation (8 × 6)
  blocks;
* **outer problem** — ``optimistix.LevenbergMarquardt`` on ``theta`` only,
  with residuals ``r(theta, xi*(theta))``. Its Jacobian (N·8 × 29, dense
  but narrow) is materialised by forward mode; the derivative of the inner
  optimum comes from the implicit function theorem in Gauss–Newton form
  (Kaufman's variable projection), ``dxi = −H_xi⁻¹ J_xiᵀ J_theta dtheta``,
  with the same block-diagonal ``H_xi`` — a ``jax.custom_jvp`` on the inner
  solve, so nothing is differentiated through its iterations. At the inner
  optimum (``J_xiᵀ r = 0``) this gives the exact gradient of the reduced
  cost.

Compared with a hand-written Schur-complement LM this keeps the solver
(damping, acceptance, termination, result codes) in optimistix, keeps the
fixed reference camera out of the optimised vector by construction, and
the reduced problem is smaller and better conditioned (poses are always at
their optimum, so LM steps on the cameras are not limited by pose
nonlinearity). The cost per outer step is O(N) — one inner solve plus 29
forward-mode tangents — hence linear in the number of frames.

With plug-in residuals that couple the objects of a group (the joint-limit
prior couples the markers of a frame), the inner blocks become dense
(6P × 6P) per group; that is exact but O(G (6P)³).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from .problem import (BAArrays, BAConfig, cameras, full_residuals, gather_xi, n_theta, obs_errors_at, obs_residuals,
                      obs_residuals_at, prior_residuals)

__all__ = ["BASolution", "solve", "solve_inner", "make_solver", "inner_solution"]


def _obs_lin(xi: jnp.ndarray, cams: tuple, a: BAArrays, cfg: BAConfig):
    """Residuals (8, N) and their Jacobian (6, 8, N) wrt each observation's own object."""
    xi_obs = gather_xi(xi, a)
    # IRLS form: the robust factors are held fixed in the Jacobian (J = s · de/dxi),
    # which converges much faster than differentiating the factor; the cost
    # checks use the true robust cost. Linearize once and push the 6 unit
    # tangents through separately (on CPU ~4x faster than vmapping the JVP).
    (e, s), f_lin = jax.linearize(lambda x: obs_errors_at(x, cams, a, cfg), xi_obs)
    r = e * s
    J = jnp.stack([f_lin(jnp.zeros_like(xi_obs).at[k].set(1.0))[0] * s for k in range(6)])
    return r, J


def _prior_lin(xi: jnp.ndarray, a: BAArrays, cfg: BAConfig):
    """Plug-in residuals (G, n) and their Jacobian (G, n, 6P) wrt the group's poses."""
    G, P = xi.shape[:2]

    def jv(v):
        return jax.jvp(lambda x: prior_residuals(x, a, cfg), (xi,),
                       (jnp.broadcast_to(v.reshape(P, 6), xi.shape),))

    rp, Jp = jax.vmap(jv, out_axes=(None, -1))(jnp.eye(6 * P, dtype=xi.dtype))
    return rp, Jp


def _assemble(J: jnp.ndarray, v: jnp.ndarray, a: BAArrays, G: int, P: int):
    """Σ over observations of Jᵀ J and Jᵀ v into per-object blocks (G·P, 6, 6), (G·P, 6)."""
    o = a.obs_group * P + a.obs_obj
    N = o.shape[0]
    Jr = [J[:, k] for k in range(J.shape[1])]                           # 8 × (6, N); unrolled sums (see model.mm_cf)
    JJ = sum(jk[:, None] * jk[None, :] for jk in Jr).reshape(36, N).T  # (N, 36)
    Jv = sum(jk * v[k] for k, jk in enumerate(Jr)).T                    # (N, 6)
    H = jax.ops.segment_sum(JJ, o, num_segments=G * P).reshape(G * P, 6, 6)
    g = jax.ops.segment_sum(Jv, o, num_segments=G * P)
    return H, g


def _group_system(xi, cams, a, cfg, v=None):
    """Normal equations per group.

    Returns ``(H, g, cost)`` with H (G, 6P, 6P) — block-diagonal (G·P, 6, 6)
    stored as (G, P, 6, 6) when there are no plug-ins — gradient (G, 6P)
    (``Jᵀ v`` when ``v`` (8, N) is given instead of the residuals) and cost (G,).
    """
    G, P = xi.shape[:2]
    r, J = _obs_lin(xi, cams, a, cfg)
    Ho, go = _assemble(J, r if v is None else v, a, G, P)
    cost = jax.ops.segment_sum(jnp.sum(r * r, axis=0), a.obs_group, num_segments=G)
    if not cfg.priors:
        return Ho.reshape(G, P, 6, 6), go.reshape(G, P * 6), cost
    rp, Jp = _prior_lin(xi, a, cfg)
    eyeP = jnp.eye(P, dtype=xi.dtype)
    H = jnp.einsum("gpij,pq->gpiqj", Ho.reshape(G, P, 6, 6), eyeP).reshape(G, 6 * P, 6 * P)
    H = H + jnp.einsum("gki,gkj->gij", Jp, Jp)
    g = go.reshape(G, 6 * P)
    if v is None:
        g = g + jnp.einsum("gki,gk->gi", Jp, rp)
        cost = cost + jnp.sum(rp * rp, axis=1)
    return H, g, cost


def _solve_blocks(H: jnp.ndarray, g: jnp.ndarray, lam: jnp.ndarray, dense: bool) -> jnp.ndarray:
    """Solve ``(H + λ (diag H + ε)) δ = g`` per group; H (G, P, 6, 6) or (G, n, n)."""
    G = g.shape[0]
    if dense:
        d = jnp.diagonal(H, axis1=-2, axis2=-1)
        eps = 1e-9 * jnp.max(d, axis=-1, keepdims=True) + 1e-12
        A = H + jnp.eye(H.shape[-1], dtype=H.dtype) * (lam[:, None, None] * (d + eps)[..., None, :] + eps[..., None])
        return jnp.linalg.solve(A, g[..., None])[..., 0]
    P = H.shape[1]
    d = jnp.diagonal(H, axis1=-2, axis2=-1)                          # (G, P, 6)
    eps = 1e-9 * jnp.max(d, axis=-1, keepdims=True) + 1e-12
    A = H + jnp.eye(6, dtype=H.dtype) * (lam[:, None, None, None] * (d + eps)[..., None, :] + eps[..., None])
    L = jnp.linalg.cholesky(A)
    b = g.reshape(G, P, 6, 1)
    y = jax.scipy.linalg.solve_triangular(L, b, lower=True)
    x = jax.scipy.linalg.solve_triangular(jnp.swapaxes(L, -1, -2), y, lower=False)
    return x.reshape(G, P * 6)


def _group_cost(xi, cams, a, cfg):
    G = xi.shape[0]
    r = obs_residuals_at(gather_xi(xi, a), cams, a, cfg)
    cost = jax.ops.segment_sum(jnp.sum(r * r, axis=0), a.obs_group, num_segments=G)
    if cfg.priors:
        cost = cost + jnp.sum(prior_residuals(xi, a, cfg) ** 2, axis=1)
    return cost


def solve_inner(theta: jnp.ndarray, xi0: jnp.ndarray, a: BAArrays, cfg: BAConfig):
    """Per-group LM on the object poses for fixed cameras.

    Args:
        theta: (n_theta,) camera parameters.
        xi0: (G, P, 6) starting increments.

    Returns:
        ``(xi, n_iters, converged (G,))``.
    """
    G, P = xi0.shape[:2]
    dense = bool(cfg.priors)
    cams = cameras(theta, a)
    cost0 = _group_cost(xi0, cams, a, cfg)

    def cond(s):
        it, _, _, _, done = s
        return (it < cfg.inner_max_iters) & ~jnp.all(done)

    def body(s):
        it, xi, lam, cost, done = s
        H, g, _ = _group_system(xi, cams, a, cfg)
        delta = -_solve_blocks(H, g, lam, dense).reshape(G, P, 6)
        delta = jnp.where(done[:, None, None], 0.0, delta)
        xi_new = xi + delta
        cost_new = _group_cost(xi_new, cams, a, cfg)
        acc = (cost_new <= cost) & jnp.isfinite(cost_new) & ~done
        step = jnp.max(jnp.abs(delta), axis=(1, 2))
        flat = jnp.abs(cost - cost_new) <= 1e-11 * cost
        done = done | (acc & (step < cfg.inner_tol)) | flat | (lam > 1e10) | (cost <= 1e-30)
        xi = jnp.where(acc[:, None, None], xi_new, xi)
        cost = jnp.where(acc, cost_new, cost)
        lam = jnp.where(acc, jnp.maximum(lam / 3.0, 1e-9), lam * 5.0)
        return it + 1, xi, lam, cost, done

    init = (jnp.asarray(0), xi0, jnp.full((G,), 1e-3, xi0.dtype), cost0, jnp.zeros((G,), bool))
    it, xi, lam, cost, done = jax.lax.while_loop(cond, body, init)
    return xi, it, done


def inner_solution(cfg: BAConfig):
    """``xi*(theta, xi0, a)`` with an implicit (Gauss–Newton) JVP in ``theta``.

    Tangents of ``xi0`` and of the arrays ``a`` are ignored (they are data).
    """

    @jax.custom_jvp
    def xi_star(theta, xi0, a):
        return solve_inner(theta, xi0, a, cfg)[0]

    @xi_star.defjvp
    def _jvp(primals, tangents):
        theta, xi0, a = primals
        dtheta = tangents[0]
        xi = xi_star(theta, xi0, a)
        G, P = xi.shape[:2]
        cams = cameras(theta, a)
        _, du = jax.jvp(lambda th: obs_residuals(th, xi, a, cfg), (theta,), (dtheta,))
        H, rhs, _ = _group_system(xi, cams, a, cfg, v=du)
        dxi = -_solve_blocks(H, rhs, jnp.zeros((G,), xi.dtype), bool(cfg.priors)).reshape(G, P, 6)
        return xi, dxi

    return xi_star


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


def make_solver(cfg: BAConfig):
    """The jittable solve ``run(theta0, xi0, a) -> (theta, xi, result, n_steps, cost0, cost, conv, xi_start)``."""
    xi_star = inner_solution(cfg)
    lm = optx.LevenbergMarquardt(rtol=cfg.outer_rtol, atol=cfg.outer_atol,
                                 linear_solver=lx.Normal(lx.Cholesky()))

    def fn(theta, args):
        xi0, a = args
        xi = xi_star(theta, xi0, a)
        return full_residuals(theta, xi, a, cfg), None

    def run(theta0, xi0, a):
        xi_a = solve_inner(theta0, xi0, a, cfg)[0]
        cost0 = 0.5 * jnp.sum(full_residuals(theta0, xi_a, a, cfg) ** 2)
        if theta0.shape[0] == 0:
            theta, result, steps = theta0, optx.RESULTS.successful, jnp.asarray(0)
        else:
            sol = optx.least_squares(fn, lm, theta0, args=(xi_a, a), has_aux=True,
                                     max_steps=cfg.outer_max_steps, throw=False)
            theta, result, steps = sol.value, sol.result, sol.stats["num_steps"]
        xi, _, conv = solve_inner(theta, xi_a, a, cfg)
        cost = 0.5 * jnp.sum(full_residuals(theta, xi, a, cfg) ** 2)
        return theta, xi, result, steps, cost0, cost, jnp.mean(conv.astype(theta.dtype)), xi_a

    return run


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
    theta0 = jnp.zeros((n_theta(a),)) if theta0 is None else jnp.asarray(theta0, jnp.float64)
    xi0 = jnp.zeros((G, P, 6)) if xi0 is None else jnp.asarray(xi0, jnp.float64)
    stages = [float(cfg.loss_scale_px)]
    if cfg.loss != "linear" and cfg.warmup_scale_px > cfg.loss_scale_px:
        stages.insert(0, float(cfg.warmup_scale_px))
    t0 = time.perf_counter()
    compiled = jax.jit(make_solver(cfg)).lower(theta0, xi0, dataclasses.replace(a, loss_scale=jnp.asarray(1.0))).compile()
    t1 = time.perf_counter()
    theta, xi = theta0, xi0
    steps_total, xi_start = 0, None
    from .problem import raw_errors

    run_stages = []
    for k, sc in enumerate(stages):
        if k > 0 and cfg.loss == "huber":
            # Huber equals least squares wherever every corner error is below δ: if that
            # holds at the warm-up optimum, it is the Huber optimum too (skip the stage).
            e = jax.jit(lambda t_, x_, a_: jnp.max(jnp.sum(raw_errors(t_, x_, a_, cfg) ** 2, -1)))(theta, xi, a)
            if float(e) < sc * sc:
                continue
        out = jax.block_until_ready(compiled(theta, xi, dataclasses.replace(a, loss_scale=jnp.asarray(sc))))
        theta, xi, result, steps, c0, cost, conv, xa = out
        steps_total += int(steps)
        xi_start = xa if xi_start is None else xi_start
        run_stages.append(sc)
    cost = float(jax.jit(lambda t_, x_, a_: 0.5 * jnp.sum(full_residuals(t_, x_, a_, cfg) ** 2))(
        theta, xi, dataclasses.replace(a, loss_scale=jnp.asarray(stages[-1]))))
    a_final = dataclasses.replace(a, loss_scale=jnp.asarray(stages[-1]))
    cost0 = float(jax.jit(lambda t_, x_, a_: 0.5 * jnp.sum(full_residuals(t_, x_, a_, cfg) ** 2))(
        theta0, xi_start, a_final))
    t2 = time.perf_counter()
    ok = bool(result == optx.RESULTS.successful)
    msg = "successful" if ok else _result_name(result)
    return BASolution(theta=np.asarray(theta), xi=np.asarray(xi), result=msg, success=ok,
                      n_steps=steps_total, cost0=float(cost0), cost=float(cost),
                      inner_converged=float(conv), compile_s=t1 - t0, solve_s=t2 - t1,
                      xi_start=np.asarray(xi_start), stages=run_stages)


def _result_name(result: Any) -> str:
    for name in ("max_steps_reached", "nonlinear_divergence", "singular", "breakdown", "stagnation",
                 "nonlinear_max_steps_reached", "linear_singular"):
        item = getattr(optx.RESULTS, name, None)
        if item is not None:
            try:
                if bool(result == item):
                    return name
            except Exception:  # pragma: no cover
                pass
    return "failed"
