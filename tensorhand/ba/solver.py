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
Their absolute tolerance is not normalised by the number of residuals:
at 8,000 frames the optimum is reached in 3 steps, but the test only
passes after 8 (3 of them rejected on cost differences at float64 noise,
~1e-15 relative), against 5 at 500 and 2,000 frames. Scaling ``y`` by
``1/sqrt(n)`` changes the path instead (optimistix damps with ``λ I`` in
absolute units: 12 steps at 2,000 frames), so it is not done.

Performance note: XLA on CPU fuses consumers into producers and drops
``optimization_barrier``; where one projection feeds ~100 Jacobian sums it
recomputed the projection in each. :func:`_materialised` routes such
intermediates through a conditional so they are written once.

With plug-in residuals that couple the objects of a group (the joint-limit
prior couples the markers of a frame), the inner blocks become dense
(6P × 6P) per group; that is exact but O(G (6P)³).
"""

from __future__ import annotations

import dataclasses
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from .model import MIN_DEPTH_MM, distort_project_cf, hat, mm, mv, robust_factor_sq
from .problem import BAArrays, BAConfig, cameras, full_residuals, n_theta, object_poses, prior_residuals

__all__ = ["BASolution", "ObsConst", "obs_constants", "solve", "solve_inner", "reduced_system", "make_solver"]


def _cross(p, q):
    return [p[1] * q[2] - p[2] * q[1], p[2] * q[0] - p[0] * q[2], p[0] * q[1] - p[1] * q[0]]


class ObsConst(NamedTuple):
    """Per-observation constants, gathered once per solve (component first, N last).

    Attributes:
        Xc: (3, 1, N) centre of the observed part (marker) in the object frame (mm).
        D: (3, 4, N) corner offsets from that centre × ``size_per_sigma`` (mm; × σ_c at
        use, see :func:`tensorhand.ba.problem.part_corners`). uv: (2, 4, N) observed pixels.
        w: (N,) weights. fx, fy, cx, cy: (N,) intrinsics (px). k: 14 × (N,) distortion coefficients.
        cam: (N,) camera; obj: (N,) object (``group · P + object``); objcam: ``obj · C + cam``.
    """

    Xc: jnp.ndarray
    D: jnp.ndarray
    uv: jnp.ndarray
    w: jnp.ndarray
    fx: jnp.ndarray
    fy: jnp.ndarray
    cx: jnp.ndarray
    cy: jnp.ndarray
    k: tuple
    cam: jnp.ndarray
    obj: jnp.ndarray
    objcam: jnp.ndarray


def obs_constants(a: BAArrays) -> ObsConst:
    """Gather the loop-invariant per-observation data of ``a`` (see :class:`ObsConst`)."""
    P = a.Ro0.shape[1]
    C = a.fx.shape[0]
    c = a.obs_cam
    obj = a.obs_group * P + a.obs_obj
    X = a.geometry[:, :, a.obs_part]
    Xc = jnp.mean(X, axis=1, keepdims=True)
    return ObsConst(Xc=Xc, D=(X - Xc) * a.size_per_sigma, uv=a.obs_uv, w=a.obs_w,
                    fx=a.fx[c], fy=a.fy[c], cx=a.cx[c], cy=a.cy[c],
                    k=tuple(a.dist[i, c] for i in range(a.dist.shape[0])), cam=c, obj=obj, objcam=obj * C + c)


def _cam_obs(theta: jnp.ndarray, a: BAArrays, ob: ObsConst):
    """Each observation's camera: R_c (3, 3, N), t_c (3, N) and size factor σ_c (N,)."""
    R_c, t_c, sigma = cameras(theta, a)
    return jnp.moveaxis(R_c, 0, -1)[..., ob.cam], t_c.T[:, ob.cam], sigma[ob.cam]


def _obj_obs(xi: jnp.ndarray, a: BAArrays, ob: ObsConst):
    """Each observation's object pose (object→reference): R (3, 3, N), t (3, N)."""
    R, t = object_poses(xi.reshape(-1, 6), a.Ro0.reshape(-1, 3, 3), a.to0.reshape(-1, 3))
    return jnp.moveaxis(R, 0, -1)[..., ob.obj], t.T[:, ob.obj]


def _project_lin(obj, camo, ob: ObsConst, cfg: BAConfig):
    """Per-corner pieces of :func:`_linearize` (all (4, N)): rows ``a_u``, ``a_v`` of
    d(pixel)/d(camera-frame point), errors, ``R_o X``, ``R_c P``, and ``R_o (σ D)`` (the corners'
    offsets from the marker centre, reference frame: d(corner)/d(log σ))."""
    Ro, to = obj
    Rc, tc, sig = camo
    fx, fy = ob.fx, ob.fy
    Ds = ob.D * sig
    X = ob.Xc + Ds
    Q = [Ro[i, 0] * X[0] + Ro[i, 1] * X[1] + Ro[i, 2] * X[2] for i in range(3)]     # R_o X (reference frame)
    Qd = [Ro[i, 0] * Ds[0] + Ro[i, 1] * Ds[1] + Ro[i, 2] * Ds[2] for i in range(3)]  # R_o σ D
    Pr = [Q[i] + to[i] for i in range(3)]
    Yr = [Rc[i, 0] * Pr[0] + Rc[i, 1] * Pr[1] + Rc[i, 2] * Pr[2] for i in range(3)]  # R_c P
    z = Yr[2] + tc[2]
    front = z > MIN_DEPTH_MM
    iz = 1.0 / jnp.where(front, z, MIN_DEPTH_MM)
    x, y = (Yr[0] + tc[0]) * iz, (Yr[1] + tc[1]) * iz

    def dist(x_, y_):
        return distort_project_cf(x_, y_, 1.0, 1.0, 1.0, 0.0, 0.0, ob.k, tilt=cfg.tilt)

    one, zero = jnp.ones_like(x), jnp.zeros_like(x)
    (xd, yd), (xdx, ydx) = jax.jvp(dist, (x, y), (one, zero))
    _, (xdy, ydy) = jax.jvp(dist, (x, y), (zero, one))
    u = fx * xd + ob.cx
    v = fy * yd + ob.cy
    eu, ev = u - ob.uv[0], v - ob.uv[1]
    au = [fx * xdx * iz, fx * xdy * iz]
    au.append(-(au[0] * x + au[1] * y) * front)
    av = [fy * ydx * iz, fy * ydy * iz]
    av.append(-(av[0] * x + av[1] * y) * front)
    return au, av, eu, ev, Q, Yr, Qd


def _materialised(f, token, *args):
    """``f(*args)`` with its outputs written to memory.

    XLA on CPU fuses consumers with their producers and, where one
    projection feeds ~100 Jacobian sums, recomputes it in every one
    (``optimization_barrier`` is removed early in its CPU pipeline). The
    outputs of a conditional are always materialised; ``token`` is a traced
    boolean that is true at run time.
    """
    shapes = jax.eval_shape(f, *args)
    return jax.lax.cond(token, f, lambda *_: jax.tree.map(lambda z: jnp.zeros(z.shape, z.dtype), shapes), *args)


def _linearize(obj, camo, ob: ObsConst, cfg: BAConfig, loss_scale, with_cam: bool):
    """Corner errors and their analytic Jacobians.

    Returns ``(e, s, ds, J)``: pixel errors e (8, N) (u of corners 0–3, then
    v), robust × weight factor ``s(n²)`` and its derivative ``ds/dn²`` (8, N)
    (per corner, repeated for u and v), and the Jacobian of ``e`` (k, 8, N)
    with k columns: 6 for the object's local pose perturbation
    (``R_o ← exp(φ) R_o``, ``t_o ← t_o + dt``, reference frame), then with
    ``with_cam`` 7 for the camera's (``R_c ← exp(φ_c) R_c``, ``t_c ← t_c + ε``,
    ``σ_c ← σ_c e^{du}``, which scales the observed marker about its centre).
    Only the distortion's 2 × 2 Jacobian comes from forward-mode AD (so every
    OpenCV term, tilt included, is covered); the
    rest is the chain rule written out.
    """
    token = loss_scale > -1.0
    au, av, eu, ev, Q, Yr, Qd = _materialised(lambda o, c, b: _project_lin(o, c, b, cfg), token, obj, camo, ob)

    def columns(au, av, eu, ev, Q, Yr, Qd, Rc, w):
        bu = [au[0] * Rc[0, j] + au[1] * Rc[1, j] + au[2] * Rc[2, j] for j in range(3)]   # a R_c
        bv = [av[0] * Rc[0, j] + av[1] * Rc[1, j] + av[2] * Rc[2, j] for j in range(3)]
        Ju = _cross(Q, bu) + bu
        Jv = _cross(Q, bv) + bv
        if with_cam:
            Ju = Ju + _cross(Yr, au) + au + [bu[0] * Qd[0] + bu[1] * Qd[1] + bu[2] * Qd[2]]
            Jv = Jv + _cross(Yr, av) + av + [bv[0] * Qd[0] + bv[1] * Qd[1] + bv[2] * Qd[2]]
        n2 = eu * eu + ev * ev
        s, ds = jax.jvp(lambda q: robust_factor_sq(q, cfg.loss, loss_scale), (n2,), (jnp.ones_like(n2),))
        s, ds = s * w, ds * w
        J = jnp.concatenate([jnp.stack(Ju), jnp.stack(Jv)], axis=1)                     # (k, 8, N)
        return jnp.concatenate([eu, ev]), jnp.concatenate([s, s]), jnp.concatenate([ds, ds]), J

    return _materialised(columns, token, au, av, eu, ev, Q, Yr, Qd, camo[0], ob.w)


def _pose_chart(xi: jnp.ndarray) -> jnp.ndarray:
    """(B, 6) increments → (B, 6, 6) d(local perturbation)/d(xi) = diag(J_l(w), I).

    ``exp(w + dw) ≈ exp(J_l(w) dw) exp(w)`` with the SO(3) left Jacobian
    ``J_l = I + (1 − cos θ)/θ² [w]× + (θ − sin θ)/θ³ [w]×²``.
    """
    w = xi[:, :3]
    th2 = jnp.sum(w * w, axis=-1)
    small = th2 < 1e-8
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    ca = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
    cb = jnp.where(small, 1.0 / 6.0 - th2 / 120.0, (th - jnp.sin(th)) / (th2s * th))
    W = hat(w)
    Jl = jnp.eye(3, dtype=xi.dtype) + ca[:, None, None] * W + cb[:, None, None] * mm(W, W)
    L = jnp.zeros((xi.shape[0], 6, 6), xi.dtype).at[:, :3, :3].set(Jl)
    return L.at[:, 3:, 3:].set(jnp.eye(3, dtype=xi.dtype))


def _mT(A):
    return jnp.swapaxes(A, -1, -2)


def _spd_solve(A: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Solve SPD systems A (B, n, n) x = b (B, n, k).

    For n ≤ 6 an unrolled Cholesky on (B,) component arrays (XLA on CPU runs
    batched LAPACK calls one small matrix at a time); larger n (dense groups
    with plug-ins) a batched Cholesky factorisation and two triangular solves.
    """
    n, k = A.shape[-1], b.shape[-1]
    if n > 6:
        return jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(A, lower=True), b)
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        d = A[:, j, j] - sum(L[j][m] * L[j][m] for m in range(j))
        L[j][j] = jnp.sqrt(jnp.maximum(d, 1e-300))
        inv = 1.0 / L[j][j]
        for i in range(j + 1, n):
            L[i][j] = (A[:, i, j] - sum(L[i][m] * L[j][m] for m in range(j))) * inv
    y = [None] * n
    for i in range(n):
        y[i] = (b[:, i, :] - sum(L[i][m][:, None] * y[m] for m in range(i))) / L[i][i][:, None]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(L[m][i][:, None] * x[m] for m in range(i + 1, n))) / L[i][i][:, None]
    return jnp.stack(x, axis=1)


def _damped(H: jnp.ndarray, lam: jnp.ndarray) -> jnp.ndarray:
    """``H + λ (diag H + ε) + ε`` on the diagonal, λ (B,)."""
    d = jnp.diagonal(H, axis1=-2, axis2=-1)
    eps = 1e-9 * jnp.max(d, axis=-1, keepdims=True) + 1e-12
    return H + jnp.eye(H.shape[-1], dtype=H.dtype) * (lam[:, None, None] * (d + eps)[..., None, :] + eps[..., None])


def coupled_slots(cfg: BAConfig, P: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Object slots of a group that the plug-ins couple, and the others (both sorted, static).

    The union of the terms' ``objects`` (all P when a term does not name its
    objects); no plug-ins: none are coupled.
    """
    if not cfg.priors:
        return (), tuple(range(P))
    used: set[int] = set()
    for p in cfg.priors:
        used |= set(range(P)) if p.objects is None else {int(o) for o in p.objects}
    cs = tuple(sorted(used))
    return cs, tuple(o for o in range(P) if o not in used)


class GroupSystem(NamedTuple):
    """Normal equations of the pose problem, per block.

    The objects a plug-in couples (slots ``cs`` of :func:`coupled_slots`) form one dense
    block per group; every other object is an independent 6×6 block (a marker that no
    plug-in reads costs as much as without plug-ins).

    Attributes:
        Hc, gc: (G, 6Pc, 6Pc), (G, 6Pc) dense blocks of the coupled objects (Pc = 0: empty).
        Hf, gf: (G·Pf, 6, 6), (G·Pf, 6) blocks of the free objects (group-major).
        cost: (G,) ``0.5 Σ r²`` per group, plug-ins included.
        Bc, Bf: (G, 6Pc, m), (G·Pf, 6, m) pose–camera cross terms (reduced system only; else None).
    """

    Hc: jnp.ndarray
    gc: jnp.ndarray
    Hf: jnp.ndarray
    gf: jnp.ndarray
    cost: jnp.ndarray
    Bc: jnp.ndarray | None = None
    Bf: jnp.ndarray | None = None


def _prior_lin(xi: jnp.ndarray, a: BAArrays, cfg: BAConfig, cs: tuple[int, ...]):
    """Plug-in residuals (G, n) and their Jacobian (G, n, 6Pc) wrt the coupled objects' increments."""
    P, Pc = xi.shape[1], len(cs)
    idx = jnp.asarray(cs)

    def jv(v):
        dx = jnp.zeros((P, 6), xi.dtype).at[idx].set(v.reshape(Pc, 6))
        return jax.jvp(lambda x: prior_residuals(x, a, cfg), (xi,), (jnp.broadcast_to(dx, xi.shape),))

    rp, Jp = jax.vmap(jv, out_axes=(None, -1))(jnp.eye(6 * Pc, dtype=xi.dtype))
    return rp, Jp


def _pin_unconstrained(H: jnp.ndarray) -> jnp.ndarray:
    """(B, n, n) normal matrices with 1 on every exactly-zero diagonal entry.

    A parameter no residual touches (a marker of a hand frame group not
    observed in that frame, whose joint-limit terms are masked) has a zero
    row and column and a zero gradient: pinning its diagonal keeps the
    undamped Schur-complement solve finite and its step zero (the pose stays
    at its start and does not feed the camera update).
    """
    d = jnp.diagonal(H, axis1=-2, axis2=-1)
    return H + jnp.eye(H.shape[-1], dtype=H.dtype) * (d == 0).astype(H.dtype)[..., None, :]


def _groups(xi: jnp.ndarray, a: BAArrays, cfg: BAConfig, H: jnp.ndarray, g: jnp.ndarray, cost: jnp.ndarray,
            B: jnp.ndarray | None = None) -> GroupSystem:
    """Per-object blocks in local coordinates → :class:`GroupSystem` in xi coordinates.

    H (GP, 6, 6), g (GP, 6), cost (GP,), B (GP, 6, m) in the objects' local coordinates.
    """
    G, P = xi.shape[:2]
    cs, fs = coupled_slots(cfg, P)
    Lo = _pose_chart(xi.reshape(-1, 6))
    LT = _mT(Lo)
    H = mm(mm(LT, H), Lo).reshape(G, P, 6, 6)
    g = mv(LT, g).reshape(G, P, 6)
    B = None if B is None else mm(LT, B).reshape(G, P, 6, -1)
    cost = cost.reshape(G, P).sum(axis=1)
    fi = jnp.asarray(fs, dtype=jnp.int32)
    Hf, gf = H[:, fi].reshape(-1, 6, 6), g[:, fi].reshape(-1, 6)
    Bf = None if B is None else B[:, fi].reshape(G * len(fs), 6, -1)
    Pc = len(cs)
    if Pc == 0:
        Hc, gc = jnp.zeros((G, 0, 0), xi.dtype), jnp.zeros((G, 0), xi.dtype)
        Bc = None if B is None else jnp.zeros((G, 0, B.shape[-1]), xi.dtype)
    else:
        ci = jnp.asarray(cs, dtype=jnp.int32)
        rp, Jp = _prior_lin(xi, a, cfg, cs)
        eye = jnp.eye(Pc, dtype=xi.dtype)
        Hc = jnp.einsum("gpij,pq->gpiqj", H[:, ci], eye).reshape(G, 6 * Pc, 6 * Pc)
        Hc = _pin_unconstrained(Hc + jnp.einsum("gki,gkj->gij", Jp, Jp))
        gc = g[:, ci].reshape(G, 6 * Pc) + jnp.einsum("gki,gk->gi", Jp, rp)
        cost = cost + 0.5 * jnp.sum(rp * rp, axis=1)
        Bc = None if B is None else B[:, ci].reshape(G, 6 * Pc, -1)
    return GroupSystem(Hc, gc, _pin_unconstrained(Hf), gf, cost, Bc, Bf)


def _merge_objects(dc: jnp.ndarray, df: jnp.ndarray, cfg: BAConfig, G: int, P: int) -> jnp.ndarray:
    """Coupled (G, 6Pc, …) and free (G·Pf, 6, …) rows → (G, P, 6, …) in slot order."""
    cs, fs = coupled_slots(cfg, P)
    tail = dc.shape[2:]
    both = jnp.concatenate([dc.reshape((G, len(cs), 6) + tail), df.reshape((G, len(fs), 6) + tail)], axis=1)
    order = np.argsort(np.asarray(cs + fs, dtype=np.int64))
    return both[:, jnp.asarray(order)]


def _solve_blocks(sys: GroupSystem, rhs_c: jnp.ndarray, rhs_f: jnp.ndarray, lam: jnp.ndarray | None = None):
    """Solve every block (damped by λ (G,) per group when given): ``H x = rhs`` with rhs (…, n, k)."""
    Hc, Hf = sys.Hc, sys.Hf
    xc, xf = rhs_c, rhs_f                                    # empty sets stay empty
    if Hc.shape[-1]:
        xc = _spd_solve(Hc if lam is None else _damped(Hc, lam), rhs_c)
    if Hf.shape[0]:
        xf = _spd_solve(Hf if lam is None else _damped(Hf, jnp.repeat(lam, Hf.shape[0] // Hc.shape[0])), rhs_f)
    return xc, xf


def _inner_system(xi: jnp.ndarray, camo: tuple, a: BAArrays, cfg: BAConfig, ob: ObsConst,
                  sorted_: bool) -> GroupSystem:
    """IRLS normal equations of the pose problem at fixed cameras.

    Weights ``w = ρ'(n)/n`` per corner (= ``s² + 2 n² s s'``) so the fixed
    point is the robust cost's stationary point. Returns
    a :class:`GroupSystem` (cost = ``0.5 Σ r²`` per group).
    """
    G, P = xi.shape[:2]
    e, s, ds, J = _linearize(_obj_obs(xi, a, ob), camo, ob, cfg, a.loss_scale, False)

    def sums(e, s, ds, J):
        w = s * s + 2.0 * (e[:4] ** 2 + e[4:] ** 2)[jnp.array([0, 1, 2, 3, 0, 1, 2, 3])] * s * ds
        Jw = J * w[None]
        H = sum(Jw[:, None, r] * J[None, :, r] for r in range(8)).reshape(36, -1)   # unrolled: one fused loop
        g = sum(Jw[:, r] * e[r] for r in range(8))
        c = 0.5 * sum(s[r] * s[r] * e[r] * e[r] for r in range(8))
        return jnp.concatenate([H, g, c[None]], axis=0)

    V = _materialised(sums, a.loss_scale > -1.0, e, s, ds, J)
    S = jax.ops.segment_sum(V.T, ob.obj, num_segments=G * P, indices_are_sorted=sorted_)
    return _groups(xi, a, cfg, S[:, :36].reshape(-1, 6, 6), S[:, 36:42], S[:, 42])


class _InnerState(NamedTuple):
    """Loop state of :func:`solve_inner` (G groups).

    Attributes:
        it: iterations done. xi: (G, P, 6) current increments. lam: (G,) LM damping.
        sys: the normal equations and cost at ``xi`` (:class:`GroupSystem`, no cross terms).
        delta: (G, P, 6) the next trial step (0 for finished groups). done: bool (G,).
    """

    it: jnp.ndarray
    xi: jnp.ndarray
    lam: jnp.ndarray
    sys: GroupSystem
    delta: jnp.ndarray
    done: jnp.ndarray


def solve_inner(theta: jnp.ndarray, xi0: jnp.ndarray, a: BAArrays, cfg: BAConfig,
                ob: ObsConst | None = None, sorted_: bool = False, lam0: float = 1e-3):
    """Per-group Levenberg–Marquardt (IRLS Gauss–Newton) on the object poses for fixed cameras.

    One linearisation per iteration: the trial point's system doubles as
    the next step's when it is accepted, and a group stops without trying a
    step whose predicted decrease is below ``cfg.inner_rtol`` of its cost.

    Args:
        theta: (n_theta,) camera parameters.
        xi0: (G, P, 6) starting increments.
        ob: :func:`obs_constants` of ``a`` (computed when not given).
        sorted_: observations sorted by object (see :func:`make_solver`).
        lam0: starting LM damping (relative to the diagonal); small for warm starts,
            where a damped step would slow the otherwise quadratic convergence.

    Returns:
        ``(xi, n_iters, converged (G,))``.
    """
    ob = obs_constants(a) if ob is None else ob
    G, P = xi0.shape[:2]
    camo = _cam_obs(theta, a, ob)

    def system(xi):
        return _inner_system(xi, camo, a, cfg, ob, sorted_)

    def step(sys: GroupSystem, lam, done):
        """Damped GN step, and whether the group is done before trying it: the step's
        predicted decrease is below ``inner_rtol`` of the cost, or the step below ``inner_tol``."""
        dc, df = _solve_blocks(sys, sys.gc[..., None], sys.gf[..., None], lam)
        dc, df = -dc[..., 0], -df[..., 0]
        pred_c = -jnp.sum(sys.gc * dc, -1) - 0.5 * jnp.einsum("bi,bij,bj->b", dc, sys.Hc, dc)
        pred_f = -jnp.sum(sys.gf * df, -1) - 0.5 * jnp.einsum("bi,bij,bj->b", df, sys.Hf, df)
        pred = pred_c + pred_f.reshape(G, -1).sum(1)
        delta = _merge_objects(dc, df, cfg, G, P)
        small = (pred <= cfg.inner_rtol * sys.cost + 1e-30) | (jnp.max(jnp.abs(delta), axis=(1, 2)) < cfg.inner_tol)
        done = done | small | (lam > 1e10) | (sys.cost <= 1e-30)
        return jnp.where(done[:, None, None], 0.0, delta), done

    def keep(acc, new: GroupSystem, old: GroupSystem) -> GroupSystem:
        """Per group: the trial system where accepted, else the old one."""
        def pick(n, o):
            flag = acc if n.shape[0] == G else jnp.repeat(acc, n.shape[0] // G)
            return jnp.where(flag.reshape((-1,) + (1,) * (n.ndim - 1)), n, o)
        return GroupSystem(*(pick(n, o) for n, o in zip(new[:5], old[:5])))

    def cond(s: _InnerState):
        return (s.it < cfg.inner_max_iters) & ~jnp.all(s.done)

    def body(s: _InnerState) -> _InnerState:
        xi_new = s.xi + s.delta
        sys_n = system(xi_new)
        acc = (sys_n.cost <= s.sys.cost) & jnp.isfinite(sys_n.cost) & ~s.done
        xi = jnp.where(acc[:, None, None], xi_new, s.xi)
        sys = keep(acc, sys_n, s.sys)
        lam = jnp.where(acc, jnp.maximum(s.lam / 3.0, 1e-9), s.lam * 5.0)
        delta, done = step(sys, lam, s.done)
        return _InnerState(s.it + 1, xi, lam, sys, delta, done)

    sys0 = system(xi0)
    lam = jnp.full((G,), lam0, xi0.dtype)
    d0, done0 = step(sys0, lam, jnp.zeros((G,), bool))
    out = jax.lax.while_loop(cond, body, _InnerState(jnp.asarray(0), xi0, lam, sys0, d0, done0))
    return out.xi, out.it, out.done


def _camera_chart(theta: jnp.ndarray, a: BAArrays) -> jnp.ndarray:
    """(C·7, n_theta): d(camera local perturbation (φ_c, ε_c, du_c))/dθ at ``theta``."""
    R0, _, _ = cameras(theta, a)

    def local(th):
        R, t, sig = cameras(th, a)
        M = mm(R, _mT(R0))
        phi = 0.5 * jnp.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], -1)
        return jnp.concatenate([phi, t, jnp.log(sig)[:, None]], axis=1)          # (C, 7)

    J = jax.jacfwd(local)(theta)                                                 # (C, 7, n_theta)
    return J.reshape(-1, theta.shape[0])


def reduced_system(theta: jnp.ndarray, xi: jnp.ndarray, a: BAArrays, cfg: BAConfig, ob: ObsConst,
                   sorted_: bool = False, sensitivity: bool = False):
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
    e, s, ds, J = _linearize(_obj_obs(xi, a, ob), _cam_obs(theta, a, ob), ob, cfg, a.loss_scale, True)

    def sums(e, s, ds, J):
        eu, ev, su, dsu = e[:4], e[4:], s[:4], ds[:4]
        Wuu, Wuv, Wvv = su + 2.0 * dsu * eu * eu, 2.0 * dsu * eu * ev, su + 2.0 * dsu * ev * ev
        Jr = jnp.concatenate([Wuu * J[:, :4] + Wuv * J[:, 4:], Wuv * J[:, :4] + Wvv * J[:, 4:]], axis=1)  # of r = s e
        return Jr, s * e

    Jr, r = _materialised(sums, a.loss_scale > -1.0, e, s, ds, J)

    def blocks(Jr, r):
        Jp, Jc = Jr[:6], Jr[6:]
        Vo = jnp.concatenate([sum(Jp[:, None, k] * Jp[None, :, k] for k in range(8)).reshape(36, -1),
                              sum(Jp[:, k] * r[k] for k in range(8)), 0.5 * sum(r[k] * r[k] for k in range(8))[None]])
        Vb = sum(Jp[:, None, k] * Jc[None, :, k] for k in range(8)).reshape(42, -1)
        Vc = jnp.concatenate([sum(Jc[:, None, k] * Jc[None, :, k] for k in range(8)).reshape(49, -1),
                              sum(Jc[:, k] * r[k] for k in range(8))])
        return Vo, Vb, Vc

    Vo, Vb, Vc = _materialised(blocks, a.loss_scale > -1.0, Jr, r)
    So = jax.ops.segment_sum(Vo.T, ob.obj, num_segments=G * P, indices_are_sorted=sorted_)
    Sb = jax.ops.segment_sum(Vb.T, ob.objcam, num_segments=G * P * C, indices_are_sorted=sorted_)
    Sc = jax.ops.segment_sum(Vc.T, ob.cam, num_segments=C)
    Hx = So[:, :36].reshape(-1, 6, 6)
    Bx = jnp.swapaxes(Sb.reshape(G * P, C, 6, 7), 1, 2).reshape(G * P, 6, C * 7)
    sys = _groups(xi, a, cfg, Hx, So[:, 36:42], So[:, 42], Bx)
    U = Sc[:, :49].reshape(C, 7, 7)
    Ublk = jnp.einsum("cij,cd->cidj", U, jnp.eye(C, dtype=U.dtype)).reshape(C * 7, C * 7)
    gc = Sc[:, 49:56].reshape(-1)
    xc, xf = _solve_blocks(sys, jnp.concatenate([sys.Bc, sys.gc[..., None]], axis=-1),
                           jnp.concatenate([sys.Bf, sys.gf[..., None]], axis=-1))
    S_loc = Ublk - jnp.einsum("gik,gil->kl", sys.Bc, xc[..., :-1]) - jnp.einsum("gik,gil->kl", sys.Bf, xf[..., :-1])
    g_loc = gc - jnp.einsum("gik,gi->k", sys.Bc, xc[..., -1]) - jnp.einsum("gik,gi->k", sys.Bf, xf[..., -1])
    L = _camera_chart(theta, a)
    S = L.T @ S_loc @ L
    out = (0.5 * (S + S.T), L.T @ g_loc, jnp.sum(sys.cost))
    if sensitivity:
        M = _merge_objects(xc[..., :-1], xf[..., :-1], cfg, G, P)          # (G, P, 6, 7C)
        out = out + (-(M @ L),)
    return out


def _sqrt_form(S: jnp.ndarray, grad: jnp.ndarray, cost: jnp.ndarray):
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


def make_solver(cfg: BAConfig, obs_sorted: bool = False):
    """The jittable solve ``run(theta0, xi0, a) -> (theta, xi, result, n_steps, cost0, cost, conv, xi_start)``.

    Args:
        cfg: static settings.
        obs_sorted: the observations are sorted by object (``obs_group · P +
            obs_obj``) and, within an object, by camera (faster segment sums).
    """
    lm = optx.LevenbergMarquardt(rtol=cfg.outer_rtol, atol=cfg.outer_atol,
                                 linear_solver=lx.Normal(lx.Cholesky()))

    @jax.custom_jvp
    def reduced(theta, start, a, ob):
        return _reduced_primal(theta, start, a, ob)[0]

    def _reduced_primal(theta, start, a, ob):
        # inner start: the poses at theta_a moved by their first-order sensitivity
        theta_a, xi_a, D = start
        xi0 = xi_a + D @ (theta - theta_a)
        xi = solve_inner(theta, xi0, a, cfg, ob, obs_sorted, lam0=1e-6)[0]
        S, grad, cost = reduced_system(theta, xi, a, cfg, ob, obs_sorted)
        return _sqrt_form(S, grad, cost)

    @reduced.defjvp
    def _reduced_jvp(primals, tangents):
        # Gauss–Newton Jacobian of the square-root form (see the module docstring);
        # tangents of start / a / ob are data and ignored.
        y, L = _reduced_primal(*primals)
        dtheta = tangents[0]
        return y, jnp.concatenate([L.T @ dtheta, jnp.zeros((1,), y.dtype)])

    def fn(theta, args):
        start, a, ob = args
        return reduced(theta, start, a, ob), None

    def run(theta0, xi0, a):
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


def _compiled(name: str, cfg: BAConfig, obs_sorted: bool, make, *args):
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
    theta0 = jnp.zeros((n_theta(a),)) if theta0 is None else jnp.asarray(theta0, jnp.float64)
    xi0 = jnp.zeros((G, P, 6)) if xi0 is None else jnp.asarray(xi0, jnp.float64)
    stages = [float(cfg.loss_scale_px)]
    if cfg.loss != "linear" and cfg.warmup_scale_px > cfg.loss_scale_px:
        stages.insert(0, float(cfg.warmup_scale_px))
    from .problem import raw_errors

    def final_cost(t_, x_, a_):
        return 0.5 * jnp.sum(full_residuals(t_, x_, a_, cfg) ** 2)

    def max_err2(t_, x_, a_):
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
