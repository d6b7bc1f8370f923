"""State and residuals of the bundle adjustment (SPEC §7).

The problem is a set of rigid **objects** seen by C cameras. Objects come in
**groups** of P (a group is what the inner solver handles jointly):

* board session: one object per frame (the board), P = 1, parts = the
  board's M markers;
* hand session: one object per (frame, marker), P = 1 — or, when plug-in
  residuals couple the markers of a frame (joint-limit prior), one group per
  frame with P = M objects;

and each **observation** is one marker (four corners) of one object in one
camera.

State (``theta`` optimised by the outer LM, ``xi`` by the inner solves):

* ``theta`` (n_theta,): ``[w (E, 3), dt (E, 3), u (S,)]`` for the E cameras
  whose extrinsics are free (never the reference camera) and the S cameras
  whose marker-size factor is free, all increments about the start:
  ``R_c = exp(w) R_c0``, ``t_c = exp(w) t_c0 + dt`` (reference→camera,
  ``p_cam = R_c X_ref + t_c``; rotation about the camera centre) and
  ``σ = σ0 · exp(u)``.
* ``xi`` (G, P, 6): per-object increments ``[w, dt]`` about the start,
  ``R_o = exp(w) R_o0``, ``t_o = t_o0 + dt`` (object→reference; the object
  frame's origin is its geometry's centroid).

Layout: observation arrays put the observation axis N last ("component
first", e.g. ``obs_uv`` (2, 4, N)) so that XLA on CPU vectorises along it;
residuals are (8, N) (u of corners 0–3, then v).

Convention: the rig stores camera→reference, ``P_ref = R_to_ref p_cam −
T_to_ref`` (SPEC Eq. 2), so ``R_c = R_to_refᵀ`` and ``t_c = R_to_refᵀ T_to_ref``.

Marker-size factor (SPEC §4.3). The per-camera factor ``σ_j = s_j / s0``
(``s_j`` = ``marker_size_mm`` of camera j in ``rig.json``, s0 the nominal
size) models what it compensates: the corners a detector finds sit inside
(or outside) the printed square, so camera j sees every marker as a square
of side ``σ_j ·`` (true side) **about the marker's true centre**. In the
reprojection each observed part's corners are therefore
``centre + a_j · (corner − centre)`` with ``a_j = σ_j · size_per_sigma``;
the centres (for the board, the marker spacing) keep their true geometry,
and the focal lengths are the intrinsics'. This is the engine's model too:
planar PnP with side ``σ_j s0`` gives the pose of the nominal-size solve
with its translation × σ_j. ``size_per_sigma`` is 1 for the board (its
markers' apparent side is ``σ_j`` × their true side) and ``s0 / s_true``
for a hand session whose true printed size is ``s_true``. The scale of the
scene is fixed by the marker spacing (board) or by the reference camera's
size factor (hand session: a common scale of all σ and of the scene leaves
every image unchanged), the frame by the fixed reference camera.

Residuals: for every observation the 4 corners' pixel errors (8 numbers),
scaled per corner by :func:`~tensorhand.ba.model.robust_scale` so the sum
of squares is ``2 Σ ρ(|e|)`` (Huber or Cauchy, scale in px), times a
per-observation weight (0 masks). Plug-in residuals (see
:mod:`tensorhand.ba.priors`) are appended per group.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import jax
import jax.numpy as jnp

from .model import distort_project_cf, mm, mm_cf, mv, mv_cf, robust_factor_sq, so3_exp, so3_exp_cf

__all__ = ["BAArrays", "BAConfig", "PriorTerm", "cameras", "object_poses", "obs_residuals", "part_corners",
           "prior_residuals", "full_residuals", "n_theta"]


@dataclass(frozen=True, eq=False)
class PriorTerm:
    """A plug-in residual: ``weight · fn(R, t, data)`` appended per group.

    Attributes:
        name: label used in reports.
        fn: ``fn(R (G, P, 3, 3), t (G, P, 3), data) -> (G, n)`` residuals as a
            function of the objects' reference-frame poses (object→reference
            rotation, translation in mm). Must be jax-traceable and smooth
            enough for Gauss–Newton (hinges are fine).
        weight: multiplies the residuals (their squares enter the cost as
            ``weight²``; residuals in px-equivalent units).
        data: a pytree of arrays passed to ``fn`` (static Python values must
            be closed over in ``fn``).
        objects: the object slots (0 … P−1) ``fn`` reads, or None for all. The
            solver couples only these in a dense block per group; the others keep
            independent 6×6 blocks (cheaper: the block solve is cubic in its size).
        reads: optional sparsity of ``fn``: for each of its n residuals per group (``len(reads) == n``),
            the object slots that residual reads. With it the solver takes the plug-in's Jacobian along
            6 combined directions per colour of a colouring of the slots in which no residual reads two
            slots of one colour, instead of 6 per coupled slot (:func:`tensorhand.ba.inner.prior_lin`).
            A slot missing from a residual's entry makes that derivative zero: list every slot it reads
            (a length other than n, or a slot outside ``objects``, is a ValueError).
            None: dense (always correct).
    """

    name: str
    fn: Callable[[jnp.ndarray, jnp.ndarray, Any], jnp.ndarray]
    weight: float = 1.0
    data: Any = None
    objects: tuple[int, ...] | None = None
    reads: tuple[tuple[int, ...], ...] | None = None


@jax.tree_util.register_dataclass
@dataclass
class BAArrays:
    """All arrays of one problem (a pytree; N observations, C cameras, G groups of P objects).

    Attributes:
        obs_group, obs_obj, obs_cam, obs_part: int (N,) group, object in group,
            camera and geometry part of each observation.
        obs_uv: (2, 4, N) observed distorted corner pixels (u/v, corner, observation).
        obs_w: (N,) weights (1 = use, 0 = masked).
        geometry: (3, 4, K) corner coordinates (xyz, corner, part) of each
            part in its object's frame (mm; centroid-centred).
        fx, fy, cx, cy: (C,) intrinsics (px). dist: (14, C) padded distortion.
        Rc0, tc0: (C, 3, 3), (C, 3) starting reference→camera transforms.
        sigma0: (C,) starting size factors s_j / s0. size_per_sigma: the observed
            marker side per unit σ relative to ``geometry`` (see the module doc).
        Ro0, to0: (G, P, 3, 3), (G, P, 3) starting object→reference poses.
        Ro0_obs, to0_obs: (3, 3, N), (3, N) the same gathered per observation.
        ext_free: int (E,) cameras with free extrinsics; size_free: int (S,).
        loss_scale: scalar robust-loss scale δ (px) (an array, so one
            compiled solver serves the plain and the robust stage).
        prior_data: tuple of the plug-ins' data pytrees.
    """

    obs_group: jnp.ndarray
    obs_obj: jnp.ndarray
    obs_cam: jnp.ndarray
    obs_part: jnp.ndarray
    obs_uv: jnp.ndarray
    obs_w: jnp.ndarray
    geometry: jnp.ndarray
    fx: jnp.ndarray
    fy: jnp.ndarray
    cx: jnp.ndarray
    cy: jnp.ndarray
    dist: jnp.ndarray
    Rc0: jnp.ndarray
    tc0: jnp.ndarray
    sigma0: jnp.ndarray
    size_per_sigma: jnp.ndarray
    Ro0: jnp.ndarray
    to0: jnp.ndarray
    Ro0_obs: jnp.ndarray
    to0_obs: jnp.ndarray
    ext_free: jnp.ndarray
    size_free: jnp.ndarray
    loss_scale: jnp.ndarray
    prior_data: tuple = ()


@dataclass(frozen=True)
class BAConfig:
    """Static settings (hashable; part of the compiled function's identity).

    Attributes:
        loss, loss_scale_px: robust loss (``"huber"``, ``"cauchy"``,
            ``"linear"``) and its scale δ (px). :func:`~tensorhand.ba.solver.solve`
            first solves with δ = ``warmup_scale_px`` (nearly plain least
            squares: Gauss–Newton converges fast from a poor start, where
            most errors would sit in the robust loss's linear part), then
            with δ = ``loss_scale_px`` from there.
        tilt: apply OpenCV's tilted-sensor terms.
        priors: plug-in residual terms (name, fn, weight; data lives in
            ``BAArrays.prior_data``).
        inner_max_iters: LM iterations of the per-group pose solves.
        inner_tol: step size (rad / mm, max-norm) below which a group is converged.
        inner_rtol: a group is converged when its next Gauss–Newton step
            would lower its cost by less than this fraction.
        outer_max_steps, outer_rtol, outer_atol: optimistix LM settings; the
            tolerances act per residual element (px) and per parameter.
    """

    loss: str = "huber"
    loss_scale_px: float = 2.0
    warmup_scale_px: float = 100.0
    tilt: bool = False
    priors: tuple[PriorTerm, ...] = field(default=())
    inner_max_iters: int = 30
    inner_tol: float = 1e-8
    inner_rtol: float = 1e-10
    outer_max_steps: int = 60
    outer_rtol: float = 1e-5
    outer_atol: float = 1e-5


def n_theta(a: BAArrays) -> int:
    """Length of the camera parameter vector."""
    return 6 * int(a.ext_free.shape[0]) + int(a.size_free.shape[0])


def cameras(theta: jnp.ndarray, a: BAArrays) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Camera state from ``theta``.

    Returns:
        R_c (C, 3, 3), t_c (C, 3) reference→camera; sigma (C,) size factors s_j / s0.
    """
    C, E = a.Rc0.shape[0], a.ext_free.shape[0]
    w = jnp.zeros((C, 3), theta.dtype).at[a.ext_free].set(theta[: 3 * E].reshape(E, 3))
    dt = jnp.zeros((C, 3), theta.dtype).at[a.ext_free].set(theta[3 * E: 6 * E].reshape(E, 3))
    u = jnp.zeros((C,), theta.dtype).at[a.size_free].set(theta[6 * E:])
    Rw = so3_exp(w)
    R_c = mm(Rw, a.Rc0)
    t_c = mv(Rw, a.tc0) + dt
    return R_c, t_c, a.sigma0 * jnp.exp(u)


def object_poses(xi: jnp.ndarray, Ro0: jnp.ndarray, to0: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(..., 6) increments on (..., 3, 3), (..., 3) start poses → object→reference R, t."""
    return mm(so3_exp(xi[..., :3]), Ro0), to0 + xi[..., 3:]


def gather_xi(xi: jnp.ndarray, a: BAArrays) -> jnp.ndarray:
    """(G, P, 6) object increments → (6, N) those of each observation's object."""
    G, P = xi.shape[:2]
    return xi.reshape(G * P, 6).T[:, a.obs_group * P + a.obs_obj]


def _project_obs(xi_obs: jnp.ndarray, cams: tuple, a: BAArrays, cfg: BAConfig) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(6, N) pose increments of each observation's object → predicted pixels u, v (4, N)."""
    R_c, t_c, sigma = cams
    c = a.obs_cam
    Rc = jnp.moveaxis(R_c, 0, -1)[..., c]                               # (3, 3, N) reference → camera
    tc = t_c.T[:, c]                                                    # (3, N)
    Ro = mm_cf(so3_exp_cf(xi_obs[:3]), a.Ro0_obs)                       # object → reference
    to = a.to0_obs + xi_obs[3:]
    R = mm_cf(Rc, Ro)                                                   # object → camera
    t = mv_cf(Rc, to) + tc
    Gp = part_corners(a.geometry[:, :, a.obs_part], sigma[c] * a.size_per_sigma)   # (3, 4, N)
    Y = [R[i, 0] * Gp[0] + R[i, 1] * Gp[1] + R[i, 2] * Gp[2] + t[i] for i in range(3)]  # 3 × (4, N)
    k = [a.dist[i, c] for i in range(a.dist.shape[0])]
    return distort_project_cf(Y[0], Y[1], Y[2], a.fx[c], a.fy[c], a.cx[c], a.cy[c], k, tilt=cfg.tilt)


def part_corners(X: jnp.ndarray, scale: jnp.ndarray) -> jnp.ndarray:
    """The corners a camera observes: each part scaled by ``scale`` about its own centre.

    Args:
        X: (3, 4, N) true corner coordinates of each observation's part (mm).
        scale: (N,) apparent / true side (``σ_c · size_per_sigma``).

    Returns:
        (3, 4, N) ``centre + scale · (X − centre)``, centre = mean of the 4 corners.
    """
    Xc = jnp.mean(X, axis=1, keepdims=True)
    return Xc + (X - Xc) * scale


def obs_residuals(theta: jnp.ndarray, xi: jnp.ndarray, a: BAArrays, cfg: BAConfig,
                  cams: tuple | None = None) -> jnp.ndarray:
    """Robust, weighted reprojection residuals (8, N) (px) of all observations."""
    cams = cameras(theta, a) if cams is None else cams
    return obs_residuals_at(gather_xi(xi, a), cams, a, cfg)


def obs_errors_at(xi_obs: jnp.ndarray, cams: tuple, a: BAArrays, cfg: BAConfig) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Plain errors (8, N) and the robust × weight factors (8, N) whose product is the residual."""
    u, v = _project_obs(xi_obs, cams, a, cfg)
    eu, ev = u - a.obs_uv[0], v - a.obs_uv[1]
    s = robust_factor_sq(eu * eu + ev * ev, cfg.loss, a.loss_scale) * a.obs_w
    return jnp.concatenate([eu, ev], axis=0), jnp.concatenate([s, s], axis=0)


def obs_residuals_at(xi_obs: jnp.ndarray, cams: tuple, a: BAArrays, cfg: BAConfig) -> jnp.ndarray:
    """As :func:`obs_residuals` from per-observation increments (6, N)."""
    e, s = obs_errors_at(xi_obs, cams, a, cfg)
    return e * s


def raw_errors(theta: jnp.ndarray, xi: jnp.ndarray, a: BAArrays, cfg: BAConfig) -> jnp.ndarray:
    """Plain (non-robust, unweighted) corner errors (N, 4, 2) px."""
    u, v = _project_obs(gather_xi(xi, a), cameras(theta, a), a, cfg)
    return jnp.stack([u - a.obs_uv[0], v - a.obs_uv[1]], axis=-1).transpose(1, 0, 2)


def prior_residuals(xi: jnp.ndarray, a: BAArrays, cfg: BAConfig) -> jnp.ndarray:
    """Plug-in residuals (G, n_prior) (zero columns when there are none)."""
    if not cfg.priors:
        return jnp.zeros((xi.shape[0], 0), xi.dtype)
    R, t = object_poses(xi, a.Ro0, a.to0)
    out = [p.weight * p.fn(R, t, d) for p, d in zip(cfg.priors, a.prior_data)]
    return jnp.concatenate([o.reshape(xi.shape[0], -1) for o in out], axis=1)


def full_residuals(theta: jnp.ndarray, xi: jnp.ndarray, a: BAArrays, cfg: BAConfig) -> jnp.ndarray:
    """All residuals as one vector: observations (N·8) then plug-ins (G·n_prior)."""
    return jnp.concatenate([obs_residuals(theta, xi, a, cfg).reshape(-1),
                            prior_residuals(xi, a, cfg).reshape(-1)])


