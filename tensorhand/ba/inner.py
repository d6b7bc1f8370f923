"""Inner problem of the variable projection: the object poses for fixed cameras (SPEC §7).

A batched Levenberg–Marquardt (IRLS Gauss–Newton) over all groups at once:
normal blocks per object from :func:`tensorhand.ba.linearize.linearize`,
grouped into a :class:`GroupSystem` (a dense block of the objects the
plug-ins couple, 6 × 6 blocks for the others), solved by an unrolled or a
batched Cholesky. See :mod:`tensorhand.ba.solver` for the outer problem.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .linearize import ObsConst, cam_obs, linearize, materialised, mT, obj_obs, obs_constants, pose_chart
from .model import hat, mm, mv
from .problem import BAArrays, BAConfig, object_poses

__all__ = ["GroupSystem", "coupled_slots", "plug_in_colours", "prior_lin", "group_system", "inner_system",
           "solve_inner", "solve_blocks", "merge_objects", "spd_solve"]


def spd_solve(A: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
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


def damped(H: jnp.ndarray, lam: jnp.ndarray) -> jnp.ndarray:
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


def plug_in_colours(cfg: BAConfig, cs: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray] | None:
    """Static sparsity of the plug-ins' Jacobian wrt the coupled slots, or None (dense).

    Returns ``(reads, colour)``: bool (n, Pc) which coupled slots each residual reads, and int (Pc,)
    a greedy colouring of the slots in which no residual reads two slots of one colour (the
    joint-limit prior reads pairs along the hand's segment tree: 2 colours for 20 slots). None when
    a term does not declare ``PriorTerm.reads``.
    """
    if not cfg.priors or any(p.reads is None for p in cfg.priors):
        return None
    pos = {o: i for i, o in enumerate(cs)}
    for p in cfg.priors:
        bad = sorted({int(o) for r in p.reads for o in r} - set(p.objects if p.objects is not None else pos))
        if bad:
            raise ValueError(f"plug-in {p.name!r}: reads names object slots {bad} outside its objects")
    rows = [r for p in cfg.priors for r in p.reads]
    reads = np.zeros((len(rows), len(cs)), bool)
    for n, r in enumerate(rows):
        reads[n, [pos[o] for o in r]] = True
    conflict = (reads.T.astype(np.int64) @ reads.astype(np.int64)) > 0          # (Pc, Pc) read together
    colour = np.full(len(cs), -1, np.int64)
    for i in range(len(cs)):
        used = set(colour[conflict[i] & (colour >= 0)].tolist())
        colour[i] = min(c for c in range(len(cs) + 1) if c not in used)
    return reads, colour


def prior_lin(xi: jnp.ndarray, a: BAArrays, cfg: BAConfig, cs: tuple[int, ...]) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Plug-in residuals (G, n) and their Jacobian (G, n, 6Pc) wrt the coupled objects' increments.

    Forward mode, differentiated at the current poses in their local chart
    (``R ← exp(φ) R``, ``t ← t + dt``: the tangent of R is ``[φ]× R``) and mapped to
    ``xi`` by the pose chart (:func:`~tensorhand.ba.linearize.pose_chart`), so that the
    exponential map of every object is evaluated once, not once per direction. The
    directions: one per coupled parameter (6Pc), or, where every term declares which
    slots each residual reads (``PriorTerm.reads``), 6 per colour of
    :func:`plug_in_colours` — each direction moves all slots of one colour at once, and
    a residual's derivative along it is its derivative wrt the one slot of that colour
    it reads (exact, not an approximation). The plug-ins' Jacobian is the costliest
    piece of an inner iteration with the joint-limit prior: 120 directions → 12.
    """
    G, P, Pc = xi.shape[0], xi.shape[1], len(cs)
    idx = jnp.asarray(cs)
    R, t = object_poses(xi, a.Ro0, a.to0)

    def residuals(R: jnp.ndarray, t: jnp.ndarray) -> jnp.ndarray:
        out = [(p.weight * p.fn(R, t, d)).reshape(G, -1) for p, d in zip(cfg.priors, a.prior_data)]
        for p, o in zip(cfg.priors, out):   # static shapes: checked while tracing
            if p.reads is not None and len(p.reads) != o.shape[1]:
                raise ValueError(f"plug-in {p.name!r}: reads has {len(p.reads)} entries for {o.shape[1]} "
                                 "residuals per group (one entry per residual)")
        return jnp.concatenate(out, axis=1)

    Rc = R[:, idx]

    def jv(v: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        v = v.reshape(Pc, 6)
        dR = jnp.zeros_like(R).at[:, idx].set(mm(jnp.broadcast_to(hat(v[:, :3]), Rc.shape), Rc))
        dt = jnp.zeros_like(t).at[:, idx].set(jnp.broadcast_to(v[:, 3:], (G, Pc, 3)))
        return jax.jvp(residuals, (R, t), (dR, dt))

    sparsity = plug_in_colours(cfg, cs)
    if sparsity is None:
        rp, J_loc = jax.vmap(jv, out_axes=(None, -1))(jnp.eye(6 * Pc, dtype=xi.dtype))    # (G, n), (G, n, 6Pc)
        J_loc = J_loc.reshape(G, -1, Pc, 6)
    else:
        reads, colour = sparsity
        k = int(colour.max()) + 1
        # direction (c, j): component j of every slot of colour c
        V = np.einsum("pc,jl->cjpl", np.eye(k)[colour], np.eye(6)).reshape(6 * k, 6 * Pc)
        rp, J_col = jax.vmap(jv, out_axes=(None, -1))(jnp.asarray(V, xi.dtype))          # (G, n, 6k)
        J_loc = J_col.reshape(G, -1, k, 6)[:, :, jnp.asarray(colour)] * jnp.asarray(reads, xi.dtype)[None, :, :, None]
    chart = pose_chart(xi[:, idx].reshape(-1, 6)).reshape(G, Pc, 6, 6)
    Jp = jnp.einsum("gnpk,gpkj->gnpj", J_loc, chart).reshape(G, -1, 6 * Pc)
    return rp, Jp


def pin_unconstrained(H: jnp.ndarray) -> jnp.ndarray:
    """(B, n, n) normal matrices with 1 on every exactly-zero diagonal entry.

    A parameter no residual touches (a marker of a hand frame group not
    observed in that frame, whose joint-limit terms are masked) has a zero
    row and column and a zero gradient: pinning its diagonal keeps the
    undamped Schur-complement solve finite and its step zero (the pose stays
    at its start and does not feed the camera update).
    """
    d = jnp.diagonal(H, axis1=-2, axis2=-1)
    return H + jnp.eye(H.shape[-1], dtype=H.dtype) * (d == 0).astype(H.dtype)[..., None, :]


def group_system(xi: jnp.ndarray, a: BAArrays, cfg: BAConfig, H: jnp.ndarray, g: jnp.ndarray, cost: jnp.ndarray,
            B: jnp.ndarray | None = None) -> GroupSystem:
    """Per-object blocks in local coordinates → :class:`GroupSystem` in xi coordinates.

    H (GP, 6, 6), g (GP, 6), cost (GP,), B (GP, 6, m) in the objects' local coordinates.
    """
    G, P = xi.shape[:2]
    cs, fs = coupled_slots(cfg, P)
    Lo = pose_chart(xi.reshape(-1, 6))
    LT = mT(Lo)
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
        rp, Jp = prior_lin(xi, a, cfg, cs)
        eye = jnp.eye(Pc, dtype=xi.dtype)
        Hc = jnp.einsum("gpij,pq->gpiqj", H[:, ci], eye).reshape(G, 6 * Pc, 6 * Pc)
        Hc = pin_unconstrained(Hc + jnp.einsum("gki,gkj->gij", Jp, Jp))
        gc = g[:, ci].reshape(G, 6 * Pc) + jnp.einsum("gki,gk->gi", Jp, rp)
        cost = cost + 0.5 * jnp.sum(rp * rp, axis=1)
        Bc = None if B is None else B[:, ci].reshape(G, 6 * Pc, -1)
    return GroupSystem(Hc, gc, pin_unconstrained(Hf), gf, cost, Bc, Bf)


def merge_objects(dc: jnp.ndarray, df: jnp.ndarray, cfg: BAConfig, G: int, P: int) -> jnp.ndarray:
    """Coupled (G, 6Pc, …) and free (G·Pf, 6, …) rows → (G, P, 6, …) in slot order."""
    cs, fs = coupled_slots(cfg, P)
    tail = dc.shape[2:]
    both = jnp.concatenate([dc.reshape((G, len(cs), 6) + tail), df.reshape((G, len(fs), 6) + tail)], axis=1)
    order = np.argsort(np.asarray(cs + fs, dtype=np.int64))
    return both[:, jnp.asarray(order)]


def solve_blocks(sys: GroupSystem, rhs_c: jnp.ndarray, rhs_f: jnp.ndarray, lam: jnp.ndarray | None = None
                 ) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Solve every block (damped by λ (G,) per group when given): ``H x = rhs`` with rhs (…, n, k)."""
    Hc, Hf = sys.Hc, sys.Hf
    xc, xf = rhs_c, rhs_f                                    # empty sets stay empty
    if Hc.shape[-1]:
        xc = spd_solve(Hc if lam is None else damped(Hc, lam), rhs_c)
    if Hf.shape[0]:
        xf = spd_solve(Hf if lam is None else damped(Hf, jnp.repeat(lam, Hf.shape[0] // Hc.shape[0])), rhs_f)
    return xc, xf


def inner_system(xi: jnp.ndarray, camo: tuple, a: BAArrays, cfg: BAConfig, ob: ObsConst,
                  sorted_: bool) -> GroupSystem:
    """IRLS normal equations of the pose problem at fixed cameras.

    Weights ``w = ρ'(n)/n`` per corner (= ``s² + 2 n² s s'``) so the fixed
    point is the robust cost's stationary point. Returns
    a :class:`GroupSystem` (cost = ``0.5 Σ r²`` per group).
    """
    G, P = xi.shape[:2]
    e, s, ds, J = linearize(obj_obs(xi, a, ob), camo, ob, cfg, a.loss_scale, False)

    def sums(e: jnp.ndarray, s: jnp.ndarray, ds: jnp.ndarray, J: jnp.ndarray) -> tuple[jnp.ndarray, ...]:
        w = s * s + 2.0 * (e[:4] ** 2 + e[4:] ** 2)[jnp.array([0, 1, 2, 3, 0, 1, 2, 3])] * s * ds
        Jw = J * w[None]
        H = sum(Jw[:, None, r] * J[None, :, r] for r in range(8)).reshape(36, -1)   # unrolled: one fused loop
        g = sum(Jw[:, r] * e[r] for r in range(8))
        c = 0.5 * sum(s[r] * s[r] * e[r] * e[r] for r in range(8))
        return jnp.concatenate([H, g, c[None]], axis=0)

    V = materialised(sums, a.loss_scale > -1.0, e, s, ds, J)
    S = jax.ops.segment_sum(V.T, ob.obj, num_segments=G * P, indices_are_sorted=sorted_)
    return group_system(xi, a, cfg, S[:, :36].reshape(-1, 6, 6), S[:, 36:42], S[:, 42])


class _InnerState(NamedTuple):
    """Loop state of :func:`solve_inner` (G groups).

    Attributes:
        it: loop passes done (pass 0 linearises at the start: ``it − 1`` LM iterations).
        xi: (G, P, 6) current increments. lam: (G,) LM damping.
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
                ob: ObsConst | None = None, sorted_: bool = False, lam0: float = 1e-3
                ) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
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
    camo = cam_obs(theta, a, ob)

    def system(xi: jnp.ndarray) -> GroupSystem:
        return inner_system(xi, camo, a, cfg, ob, sorted_)

    def step(sys: GroupSystem, lam: jnp.ndarray, done: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        """Damped GN step, and whether the group is done before trying it: the step's
        predicted decrease is below ``inner_rtol`` of the cost, or the step below ``inner_tol``."""
        dc, df = solve_blocks(sys, sys.gc[..., None], sys.gf[..., None], lam)
        dc, df = -dc[..., 0], -df[..., 0]
        pred_c = -jnp.sum(sys.gc * dc, -1) - 0.5 * jnp.einsum("bi,bij,bj->b", dc, sys.Hc, dc)
        pred_f = -jnp.sum(sys.gf * df, -1) - 0.5 * jnp.einsum("bi,bij,bj->b", df, sys.Hf, df)
        pred = pred_c + pred_f.reshape(G, -1).sum(1)
        delta = merge_objects(dc, df, cfg, G, P)
        small = (pred <= cfg.inner_rtol * sys.cost + 1e-30) | (jnp.max(jnp.abs(delta), axis=(1, 2)) < cfg.inner_tol)
        done = done | small | (lam > 1e10) | (sys.cost <= 1e-30)
        return jnp.where(done[:, None, None], 0.0, delta), done

    def keep(acc: jnp.ndarray, new: GroupSystem, old: GroupSystem) -> GroupSystem:
        """Per group: the trial system where accepted, else the old one."""
        def pick(n: jnp.ndarray, o: jnp.ndarray) -> jnp.ndarray:
            flag = acc if n.shape[0] == G else jnp.repeat(acc, n.shape[0] // G)
            return jnp.where(flag.reshape((-1,) + (1,) * (n.ndim - 1)), n, o)
        return GroupSystem(*(pick(n, o) for n, o in zip(new[:5], old[:5])))

    def cond(s: _InnerState) -> jnp.ndarray:
        return (s.it <= cfg.inner_max_iters) & ~jnp.all(s.done)

    def body(s: _InnerState) -> _InnerState:
        # iteration 0 linearises at the start (delta = 0) and takes that system whatever its cost:
        # the loop holds the only copy of the linearisation (half the compiled program of a solve)
        first = s.it == 0
        xi_new = s.xi + s.delta
        sys_n = system(xi_new)
        acc = ((sys_n.cost <= s.sys.cost) & jnp.isfinite(sys_n.cost) & ~s.done) | first
        xi = jnp.where(acc[:, None, None], xi_new, s.xi)
        sys = keep(acc, sys_n, s.sys)
        lam = jnp.where(first, s.lam, jnp.where(acc, jnp.maximum(s.lam / 3.0, 1e-9), s.lam * 5.0))
        delta, done = step(sys, lam, s.done)
        return _InnerState(s.it + 1, xi, lam, sys, delta, done)

    Pc = len(coupled_slots(cfg, P)[0])
    z = lambda *shape: jnp.zeros(shape, xi0.dtype)                     # noqa: E731  (replaced at iteration 0)
    sys0 = GroupSystem(z(G, 6 * Pc, 6 * Pc), z(G, 6 * Pc), z(G * (P - Pc), 6, 6), z(G * (P - Pc), 6), z(G))
    lam = jnp.full((G,), lam0, xi0.dtype)
    zeros = jnp.zeros_like(xi0)
    out = jax.lax.while_loop(cond, body, _InnerState(jnp.asarray(0), xi0, lam, sys0, zeros,
                                                     jnp.zeros((G,), bool)))
    return out.xi, out.it - 1, out.done
