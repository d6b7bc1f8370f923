"""Per-observation linearisation of the reprojection residuals (SPEC §7), component-first (N last).

:func:`linearize` gives each observation's corner errors, robust factors and
analytic Jacobians wrt its object's and its camera's local perturbations;
the inner pose solver (:mod:`tensorhand.ba.inner`) and the reduced camera
system (:mod:`tensorhand.ba.solver`) both sum them per block.

Convention: object poses object→reference, cameras reference→camera (see
:mod:`tensorhand.ba.problem`), pixels OpenCV's, mm.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp

from .model import MIN_DEPTH_MM, distort_project_cf, hat, mm, robust_factor_sq
from .problem import BAArrays, BAConfig, cameras, object_poses

__all__ = ["ObsConst", "obs_constants", "cam_obs", "obj_obs", "linearize", "materialised", "pose_chart", "mT"]


def cross3(p: Sequence[jnp.ndarray], q: Sequence[jnp.ndarray]) -> list[jnp.ndarray]:
    """Cross product of two 3-vectors given as three component arrays each."""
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


def cam_obs(theta: jnp.ndarray, a: BAArrays, ob: ObsConst) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Each observation's camera: R_c (3, 3, N), t_c (3, N) and size factor σ_c (N,)."""
    R_c, t_c, sigma = cameras(theta, a)
    return jnp.moveaxis(R_c, 0, -1)[..., ob.cam], t_c.T[:, ob.cam], sigma[ob.cam]


def obj_obs(xi: jnp.ndarray, a: BAArrays, ob: ObsConst) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Each observation's object pose (object→reference): R (3, 3, N), t (3, N)."""
    R, t = object_poses(xi.reshape(-1, 6), a.Ro0.reshape(-1, 3, 3), a.to0.reshape(-1, 3))
    return jnp.moveaxis(R, 0, -1)[..., ob.obj], t.T[:, ob.obj]


def project_lin(obj: tuple[jnp.ndarray, jnp.ndarray], camo: tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray],
                ob: ObsConst, cfg: BAConfig) -> tuple[jnp.ndarray, ...]:
    """Per-corner pieces of :func:`linearize` (all (4, N)): rows ``a_u``, ``a_v`` of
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

    def dist(x_: jnp.ndarray, y_: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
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


def materialised(f: Callable[..., Any], token: jnp.ndarray, *args: Any) -> Any:
    """``f(*args)`` with its outputs written to memory.

    XLA on CPU fuses consumers with their producers and, where one
    projection feeds ~100 Jacobian sums, recomputes it in every one
    (``optimization_barrier`` is removed early in its CPU pipeline). The
    outputs of a conditional are always materialised; ``token`` is a traced
    boolean that is true at run time.
    """
    shapes = jax.eval_shape(f, *args)
    return jax.lax.cond(token, f, lambda *_: jax.tree.map(lambda z: jnp.zeros(z.shape, z.dtype), shapes), *args)


def linearize(obj: tuple[jnp.ndarray, jnp.ndarray], camo: tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray], ob: ObsConst,
              cfg: BAConfig, loss_scale: jnp.ndarray, with_cam: bool
              ) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray, jnp.ndarray]:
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
    au, av, eu, ev, Q, Yr, Qd = materialised(lambda o, c, b: project_lin(o, c, b, cfg), token, obj, camo, ob)

    def columns(au: jnp.ndarray, av: jnp.ndarray, eu: jnp.ndarray, ev: jnp.ndarray, Q: Sequence[jnp.ndarray], Yr: Sequence[jnp.ndarray],
                Qd: Sequence[jnp.ndarray], Rc: jnp.ndarray, w: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray, jnp.ndarray]:
        bu = [au[0] * Rc[0, j] + au[1] * Rc[1, j] + au[2] * Rc[2, j] for j in range(3)]   # a R_c
        bv = [av[0] * Rc[0, j] + av[1] * Rc[1, j] + av[2] * Rc[2, j] for j in range(3)]
        Ju = cross3(Q, bu) + bu
        Jv = cross3(Q, bv) + bv
        if with_cam:
            Ju = Ju + cross3(Yr, au) + au + [bu[0] * Qd[0] + bu[1] * Qd[1] + bu[2] * Qd[2]]
            Jv = Jv + cross3(Yr, av) + av + [bv[0] * Qd[0] + bv[1] * Qd[1] + bv[2] * Qd[2]]
        n2 = eu * eu + ev * ev
        s, ds = jax.jvp(lambda q: robust_factor_sq(q, cfg.loss, loss_scale), (n2,), (jnp.ones_like(n2),))
        s, ds = s * w, ds * w
        J = jnp.concatenate([jnp.stack(Ju), jnp.stack(Jv)], axis=1)                     # (k, 8, N)
        return jnp.concatenate([eu, ev]), jnp.concatenate([s, s]), jnp.concatenate([ds, ds]), J

    return materialised(columns, token, au, av, eu, ev, Q, Yr, Qd, camo[0], ob.w)


def pose_chart(xi: jnp.ndarray) -> jnp.ndarray:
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


def mT(A: jnp.ndarray) -> jnp.ndarray:
    """Swap the last two axes (batched transpose)."""
    return jnp.swapaxes(A, -1, -2)
