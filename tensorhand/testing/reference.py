"""Reference loop: the engine's pipeline (SPEC §4.2, §4.5, §4.6) written plainly.

A deliberately simple, per-(frame, camera, marker) NumPy / OpenCV
implementation of what :func:`tensorhand.engine.run_engine` computes, written
from SPEC.md and the engine's documented semantics, **not** from its code.
It imports nothing of :mod:`tensorhand.pose`, ``selection``, ``angles``,
``intercalib``, ``geometry`` or ``engine`` — its YZX decomposition, nearest
rotation and marker corners are deliberately its own copies — so the batched
engine can be checked against it (``tests/test_reference_match.py``) and timed
against it (``experiments/bench_engine.py``). Explicit Python loops are the
point here: it is slow (the README's Speed section has the figures) and not
meant for real sessions.
Why one module: the whole independent pipeline (poses, selection, angles) reads top to bottom
in one place, and splitting it into modules would invite sharing them with the
engine, which would end its independence.

Pipeline, per visible (frame, camera, marker) entry (four finite corners):

1. ``cv2.undistortPoints`` with ``P = K`` and criteria ``COUNT`` only
   (``undistort_iters`` fixed-point iterations — kornia's scheme, and the two
   coincide to ~1e-12 px); for lens models of at most five coefficients
   (k1, k2, p1, p2, k3) the result is then made exact where it does not yet
   reproduce the observed pixel through ``cv2.projectPoints`` (near the
   image corners 20 fixed-point steps do not converge; the engine solves
   those models by Newton's method). Then
   ``cv2.solvePnPGeneric(obj, undistorted_px, K, None, SOLVEPNP_IPPE_SQUARE)``
   at the rig's nominal marker size s0 (solutions near a half-turn are
   re-solved with relabeled corners: OpenCV's Rodrigues conversion snaps them
   to exactly π, see :func:`_ippe_square_cv`); the two solutions sorted so
   that u = 0 has the lower RMS reprojection error
   ``sqrt(Σ squared coordinate errors / 8)`` — by default in pixels of the
   undistorted image (``cv2.projectPoints`` without distortion vs the
   undistorted corners; optionally in distorted pixels vs the raw corners);
   a tie keeps OpenCV's order.
2. Algorithm 1 (across cameras): for a marker seen by n ≥ 2 *registered*
   cameras (with extrinsics; the reference camera always is), camera j₀ takes
   the u of the pair (u, other camera's v) with the smallest angle
   ``arccos(OZ_j₀,u · OZ_j,v)`` between normals in the reference frame
   (the first minimum in the order u, j, v wins, so exact ties go to u = 0).
3. Algorithm 2 (along time, Jacobi sweeps): in each sweep every undecided
   visible entry with at least one decided entry of the same marker in the
   same camera within ±δ frames *at the start of the sweep* takes the u with
   the smaller sum of ``arccos`` angles between its candidate normal and the
   decided normals (camera frame; exact ties go to u = 0); repeat until a
   sweep decides nothing.
4. Manual overrides (camera, marker ID, first_frame, last_frame, u): set on
   the visible entries of the range after step 3, then step 3 runs again.
5. Angles (degrees), relative to the first frame in which each (joint, DOF)
   series is finite by default:

   - ``pos``: marker position = mean over visible registered cameras of
     ``R_j (s_j/s0 · t) − T_j`` (t of the selected solution, u = 0 where
     undecided); segment vector = distal − proximal position.
   - ``orient_x``: marker x-axis = mean over registered cameras where the
     entry is decided of ``R_j · R[:, 0]``, renormalised; segment vector =
     x-axis of the segment's proximal marker.
   - both vector methods: CS_hand x = unit(V_MC3), z = h · unit(V_MC4 × V_MC3),
     y = z × x (h = +1 right, −1 left hand); Eq. 3 with V_ref = y for
     flex_ext and V_ref = z for rad_uln (times h); ``projected`` projects
     both vectors onto the plane normal to V_ref first; self_rot NaN.
     n_cameras = fewest cameras behind any marker the angle uses (the joint's
     two segments and the two hand-frame segments).
   - ``orient_mat``: per camera where both proximal markers of the joint's
     segments are decided, ``J = R_prxᵀ R_dis``, β = atan2(−J₂₀, J₀₀),
     γ = asin(J₁₀), α = atan2(−J₁₂, J₁₁); combined over those cameras by the
     mean (``mean``), per-DOF median (``median``) or by decomposing the
     SO(3) projection of the mean matrix (``rotavg``); rad_uln and self_rot
     times h. n_cameras = number of those cameras (all cameras, registered
     or not).

Convention: marker axes and corner order of SPEC §2; ``choice`` int8
(F, C, M) with M in the order of ``layout.marker_ids`` (layout markers
missing from the detections are all-NaN / −1); angle tensors (F, J, 3) with
the DOF axis ``(flex_ext, rad_uln, self_rot)`` and J in the layout's joint
order.
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Sequence

import cv2
import numpy as np

from ..io.detections import Detections
from ..io.rig import Rig
from ..layout import HandLayout

__all__ = ["reference_poses", "reference_select", "reference_angles", "REFERENCE_METHODS"]

REFERENCE_METHODS = ("pos", "orient_x", "orient_mat")
_DEFAULT_VARIANTS = {"pos": "paper", "orient_x": "paper", "orient_mat": "weighted"}


# --------------------------------------------------------------------------- small helpers


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.sqrt(v @ v)


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    """arccos of the clipped dot product of two unit vectors (rad)."""
    return math.acos(max(-1.0, min(1.0, float(a @ b))))


def _camera_arrays(rig: Rig, camera_names: Sequence[str]) -> dict[str, Any]:
    """Per camera: K, dist, R_to_ref, T_to_ref, registered, size factor (plain NumPy)."""
    out: dict[str, list] = {"K": [], "dist": [], "R": [], "T": [], "registered": [], "size_factor": []}
    for name in camera_names:
        cam = rig.cameras[name]
        is_ref = name == rig.reference_camera
        out["K"].append(np.asarray(cam.K, dtype=np.float64))
        out["dist"].append(np.asarray(cam.dist, dtype=np.float64))
        if is_ref:  # the reference camera defines the RCS
            out["R"].append(np.eye(3))
            out["T"].append(np.zeros(3))
        elif cam.has_extrinsics:
            out["R"].append(np.asarray(cam.R_to_ref, dtype=np.float64))
            out["T"].append(np.asarray(cam.T_to_ref, dtype=np.float64))
        else:
            out["R"].append(None)
            out["T"].append(None)
        out["registered"].append(bool(is_ref or cam.has_extrinsics))
        s_j = cam.marker_size_mm if cam.marker_size_mm is not None else rig.marker_size_mm
        out["size_factor"].append(float(s_j) / float(rig.marker_size_mm))
    return out


# --------------------------------------------------------------------------- 1. poses


# Relabelings of the square's corners: giving IPPE_SQUARE the image points in the order ``perm``
# returns R·G instead of R (G is a half-turn about a marker axis; the corner set, hence t, is unchanged).
_RELABELINGS = (
    (np.diag([1.0, -1.0, -1.0]), [3, 2, 1, 0]),  # half-turn about x: (x, y) -> (x, -y)
    (np.diag([-1.0, 1.0, -1.0]), [1, 0, 3, 2]),  # half-turn about y: (x, y) -> (-x, y)
    (np.diag([-1.0, -1.0, 1.0]), [2, 3, 0, 1]),  # half-turn about z: (x, y) -> (-x, -y)
)


def _ippe_square_cv(obj: np.ndarray, und_px: np.ndarray, K: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Both IPPE-square solutions (R, t) from undistorted pixels, with ``cv2.solvePnPGeneric``.

    ``solvePnPGeneric`` returns Rodrigues vectors, and OpenCV's matrix → vector
    conversion snaps rotations within ~1e-5 rad of a half-turn to exactly π —
    and a marker facing the camera *is* near a half-turn (z → −z). For such a
    solution the corners are passed relabeled so that OpenCV solves for R·G,
    well away from π, and G is undone (exact: IPPE is equivariant under these
    relabelings).
    """
    def solve(pts: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, pts, K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        return [(cv2.Rodrigues(rv)[0], tv.reshape(3)) for rv, tv in zip(rvecs[:n], tvecs[:n])]

    out = []
    for R, t in solve(und_px):
        if np.trace(R) > -0.9:  # rotation angle below ~162 deg: the Rodrigues round trip is exact enough
            out.append((R, t))
            continue
        G, perm = max(_RELABELINGS, key=lambda g: np.trace(R @ g[0]))
        cands = [(Rg @ G, tg) for Rg, tg in solve(und_px[perm])]
        out.append(min(cands, key=lambda s: np.abs(s[0] - R).sum()))
    return out


def _undistort_exact(px: np.ndarray, K: np.ndarray, Kinv: np.ndarray, dist: np.ndarray,
                     start: np.ndarray) -> np.ndarray:
    """Undistorted pixels whose ``cv2.projectPoints`` image is ``px`` (to ~1e-12 px), for one marker's corners.

    Points already reproduced to 1e-9 px by ``start`` (the converged
    fixed-point result) are kept; the others (near the image corners the
    fixed-point iteration does not converge) are solved with
    ``scipy.optimize.root`` on the forward model, from the distorted point.
    """
    zero = np.zeros(3)

    def forward(xy: np.ndarray) -> np.ndarray:  # normalised (n, 2) -> distorted pixels (n, 2)
        pts = np.ones((len(xy), 3))
        pts[:, :2] = xy
        return cv2.projectPoints(pts, zero, zero, K, dist)[0].reshape(-1, 2)

    fwd = forward(start @ Kinv[:2, :2].T + Kinv[:2, 2])
    bad = ~(np.abs(fwd - px).max(-1) < 1e-9)
    if not bad.any():
        return start
    from scipy.optimize import root

    out = start.copy()
    for k in np.flatnonzero(bad):
        x0 = Kinv[:2, :2] @ px[k] + Kinv[:2, 2]
        sol = root(lambda v: forward(v[None])[0] - px[k], x0, method="hybr", options={"xtol": 1e-15})
        ok = sol.success and np.abs(forward(sol.x[None])[0] - px[k]).max() < 1e-6
        out[k] = K[:2, :2] @ sol.x + K[:2, 2] if ok else np.nan
    return out


def reference_poses(
    corners_px: np.ndarray,
    K: Sequence[np.ndarray],
    dist: Sequence[np.ndarray],
    marker_size_mm: float,
    undistort_iters: int = 20,
    undistort: str = "auto",
    reproj_space: str = "undistorted",
) -> dict[str, np.ndarray]:
    """Both IPPE solutions of every visible entry, one OpenCV call at a time.

    Args:
        corners_px: (F, C, M, 4, 2) raw distorted pixel corners, NaN = not detected.
        K: C camera matrices (3, 3); dist: C OpenCV distortion vectors.
        marker_size_mm: nominal marker side s0.
        undistort_iters: fixed-point iterations of ``cv2.undistortPoints``
            (criteria ``COUNT`` only).
        undistort: ``"fixed"`` — exactly ``undistort_iters`` fixed-point
            iterations (kornia's scheme; they coincide with OpenCV's);
            ``"exact"`` — then, where the result does not reproduce the
            observed pixel through ``cv2.projectPoints``, solve the forward
            model for it (``scipy.optimize.root``); ``"auto"`` — ``"exact"``
            for models whose coefficients beyond (k1, k2, p1, p2, k3) are all
            zero, ``"fixed"`` otherwise (the engine's documented rule).
        reproj_space: where the RMS reprojection error that orders the two
            solutions is measured: ``"undistorted"`` — projections without
            distortion vs the undistorted corners, in pixels (what
            ``solvePnPGeneric`` reports for undistorted input);
            ``"distorted"`` — ``cv2.projectPoints`` with the distortion vs
            the raw corners.

    Returns:
        dict with ``R`` (F, C, M, 2, 3, 3) marker→camera, ``t`` (F, C, M, 2, 3)
        mm, ``reproj_err`` (F, C, M, 2) px (u = 0 the lower), ``visible``
        bool (F, C, M); float64, NaN where not visible.
    """
    if undistort not in ("fixed", "exact", "auto"):
        raise ValueError(f"undistort must be 'fixed', 'exact' or 'auto', got {undistort!r}")
    if reproj_space not in ("undistorted", "distorted"):
        raise ValueError(f"reproj_space must be 'undistorted' or 'distorted', got {reproj_space!r}")
    F, C, M = corners_px.shape[:3]
    R = np.full((F, C, M, 2, 3, 3), np.nan)
    t = np.full((F, C, M, 2, 3), np.nan)
    err = np.full((F, C, M, 2), np.nan)
    visible = np.zeros((F, C, M), dtype=bool)
    h = marker_size_mm / 2.0
    obj = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
    crit = (cv2.TERM_CRITERIA_COUNT, int(undistort_iters), 0.0)
    crit_exact = (cv2.TERM_CRITERIA_COUNT, max(int(undistort_iters), 100), 0.0)
    zero = np.zeros(3)
    for c in range(C):
        Kc, dc = K[c], dist[c]
        Kc_inv = np.linalg.inv(Kc)
        exact = undistort == "exact" or (undistort == "auto" and not np.any(np.asarray(dc)[5:] != 0))
        for f in range(F):
            for m in range(M):
                px = corners_px[f, c, m].astype(np.float64)
                if not np.isfinite(px).all():
                    continue
                visible[f, c, m] = True
                if exact:  # fixed-point to convergence (cheap, in C), then solved exactly where it did not converge
                    und = cv2.undistortPoints(px.reshape(4, 1, 2), Kc, dc, P=Kc, criteria=crit_exact).reshape(4, 2)
                    und = _undistort_exact(px, Kc, Kc_inv, dc, und)
                else:
                    und = cv2.undistortPoints(px.reshape(4, 1, 2), Kc, dc, P=Kc, criteria=crit).reshape(4, 2)
                if not np.isfinite(und).all():
                    continue  # outside the invertible field of the lens model: NaN poses
                sols = []
                for Ru, tu in _ippe_square_cv(obj, und, Kc):
                    P_cam = obj @ Ru.T + tu  # project camera-frame corners: no Rodrigues vector involved
                    if reproj_space == "undistorted":
                        proj = cv2.projectPoints(P_cam, zero, zero, Kc, None)[0].reshape(4, 2)
                        e = float(np.sqrt(((proj - und) ** 2).sum() / 8.0))
                    else:
                        proj = cv2.projectPoints(P_cam, zero, zero, Kc, dc)[0].reshape(4, 2)
                        e = float(np.sqrt(((proj - px) ** 2).sum() / 8.0))
                    sols.append((e, Ru, tu))
                if len(sols) == 1:  # OpenCV returns one solution only in degenerate cases
                    sols.append(sols[0])
                if sols[1][0] < sols[0][0]:
                    sols = [sols[1], sols[0]]
                for u in range(2):
                    err[f, c, m, u], R[f, c, m, u], t[f, c, m, u] = sols[u]
    return {"R": R, "t": t, "reproj_err": err, "visible": visible}


# --------------------------------------------------------------------------- 2. selection


def _algorithm1(normals_ref: np.ndarray, visible: np.ndarray, registered: Sequence[bool]) -> tuple[np.ndarray, np.ndarray]:
    """Algorithm 1 with loops; returns (choice, margin rad: |best angle u=0 − best angle u=1|)."""
    F, C, M = visible.shape
    choice = np.full((F, C, M), -1, dtype=np.int8)
    margin = np.full((F, C, M), np.nan)
    for f in range(F):
        for m in range(M):
            cams = [c for c in range(C) if registered[c] and visible[f, c, m]]
            if len(cams) < 2:
                continue
            for a in cams:
                best_angle, best_u = np.inf, 0
                best_per_u = [np.inf, np.inf]
                for u in range(2):
                    for b in cams:
                        if b == a:
                            continue
                        for v in range(2):
                            ang = _angle(normals_ref[f, a, m, u], normals_ref[f, b, m, v])
                            best_per_u[u] = min(best_per_u[u], ang)
                            if ang < best_angle:
                                best_angle, best_u = ang, u
                choice[f, a, m] = best_u
                margin[f, a, m] = abs(best_per_u[0] - best_per_u[1])
    return choice, margin


def _algorithm2(
    normals_cam: np.ndarray, visible: np.ndarray, choice: np.ndarray, delta: int, margin: np.ndarray
) -> tuple[np.ndarray, int]:
    """Algorithm 2 with loops, Jacobi sweeps to a fixed point; fills ``margin`` (rad) of what it decides."""
    F, C, M = visible.shape
    choice = choice.copy()
    sweeps = 0
    while True:
        decided = choice >= 0  # the state at the start of the sweep
        updates = []
        for c in range(C):
            for m in range(M):
                for f in range(F):
                    if not visible[f, c, m] or decided[f, c, m]:
                        continue
                    lo, hi = max(0, f - delta), min(F, f + delta + 1)
                    refs = [g for g in range(lo, hi) if decided[g, c, m]]
                    if not refs:
                        continue
                    total = [0.0, 0.0]
                    for g in refs:
                        ref_normal = normals_cam[g, c, m, choice[g, c, m]]
                        for u in range(2):
                            total[u] += _angle(normals_cam[f, c, m, u], ref_normal)
                    updates.append((f, c, m, 1 if total[1] < total[0] else 0, abs(total[0] - total[1])))
        if not updates:
            return choice, sweeps
        sweeps += 1
        for f, c, m, u, mg in updates:
            choice[f, c, m] = u
            margin[f, c, m] = mg


def _override_fields(o: Any) -> tuple[str, int, int, int, int]:
    if isinstance(o, (tuple, list)):
        cam, marker, f0, f1, u = o
    else:
        cam, marker, f0, f1, u = o.camera, o.marker, o.first_frame, o.last_frame, o.u
    return str(cam), int(marker), int(f0), int(f1), int(u)


def reference_select(
    poses: dict[str, np.ndarray],
    R_cam: Sequence[np.ndarray | None],
    registered: Sequence[bool],
    delta: int = 15,
    overrides: Iterable[Any] = (),
    camera_names: Sequence[str] = (),
    marker_ids: Sequence[int] = (),
) -> dict[str, np.ndarray]:
    """Algorithms 1 and 2 (and manual overrides) with loops.

    Args:
        poses: output of :func:`reference_poses`.
        R_cam: per camera the camera→reference rotation (None = unregistered).
        registered: per camera, has extrinsics (takes part in Algorithm 1).
        delta: Algorithm 2 half window (frames).
        overrides: (camera, marker ID, first_frame, last_frame, u) rows or
            objects with those attributes.
        camera_names, marker_ids: resolve the overrides' names to indices.

    Returns:
        dict: ``choice`` int8 (F, C, M); ``stage`` int8 (0 none, 1 Algorithm 1,
        2 Algorithm 2, 3 override); ``margin`` (F, C, M) rad, the decision's
        margin (|angle(u=0) − angle(u=1)| of the deciding rule; NaN where
        undecided or overridden) — a tiny margin is a numerical tie.
    """
    R, visible = poses["R"], poses["visible"]
    F, C, M = visible.shape
    normals_ref = np.full((F, C, M, 2, 3), np.nan)
    for c in range(C):
        if registered[c]:
            for f in range(F):
                for m in range(M):
                    for u in range(2):
                        normals_ref[f, c, m, u] = R_cam[c] @ R[f, c, m, u][:, 2]
    normals_cam = R[..., :, 2]  # Algorithm 2 compares normals within one camera
    choice, margin = _algorithm1(normals_ref, visible, registered)
    stage = np.where(choice >= 0, 1, 0).astype(np.int8)
    choice, sweeps = _algorithm2(normals_cam, visible, choice, delta, margin)
    stage[(choice >= 0) & (stage == 0)] = 2
    overrides = list(overrides)
    if overrides:
        cams = {n: i for i, n in enumerate(camera_names)}
        slots = {int(m): i for i, m in enumerate(marker_ids)}
        for o in overrides:
            cam, marker, f0, f1, u = _override_fields(o)
            c, m = cams[cam], slots[marker]
            for f in range(f0, min(f1, F - 1) + 1):
                if visible[f, c, m]:
                    choice[f, c, m] = u
                    stage[f, c, m] = 3
                    margin[f, c, m] = np.nan
        choice, more = _algorithm2(normals_cam, visible, choice, delta, margin)
        stage[(choice >= 0) & (stage == 0)] = 2
        sweeps += more
    return {"choice": choice, "stage": stage, "margin": margin, "sweeps": np.int64(sweeps)}


# --------------------------------------------------------------------------- 3. angles


def _yzx(Jm: np.ndarray) -> np.ndarray:
    """(β, γ, α) rad of ``J = R_y(β) R_z(γ) R_x(α)``."""
    beta = np.arctan2(-Jm[2, 0], Jm[0, 0])
    gamma = np.arcsin(np.clip(Jm[1, 0], -1.0, 1.0))
    alpha = np.arctan2(-Jm[1, 2], Jm[1, 1])
    return np.array([beta, gamma, alpha])


def _nearest_rotation(A: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(A)
    d = np.sign(np.linalg.det(U @ Vt))
    return U @ np.diag([1.0, 1.0, d]) @ Vt


def _signed_angle(v_prx: np.ndarray, v_dis: np.ndarray, v_ref: np.ndarray, projected: bool) -> float:
    """Eq. 3: sign((V_prx × V_dis) · V_ref) · arccos(V_prx · V_dis), rad."""
    if projected:
        v_prx = v_prx - (v_prx @ v_ref) * v_ref
        v_dis = v_dis - (v_dis @ v_ref) * v_ref
    a, b = _unit(v_prx), _unit(v_dis)
    return float(np.sign(_cross(a, b) @ v_ref) * np.arccos(np.clip(a @ b, -1.0, 1.0)))


def _vector_angles(seg_vec: np.ndarray, seg_ncam: np.ndarray, layout: HandLayout, variant: str) -> tuple[np.ndarray, np.ndarray]:
    """Vector-method angles (F, J, 3) deg and n_cameras (F, J) from segment vectors (F, S, 3)."""
    F = seg_vec.shape[0]
    seg_i = {n: i for i, n in enumerate(layout.segments)}
    hx, hp = seg_i[layout.hand_x_segment], seg_i[layout.hand_plane_segment]
    h = layout.handedness_sign
    projected = variant == "projected"
    J = len(layout.joints)
    out = np.full((F, J, 3), np.nan)
    ncam = np.zeros((F, J), dtype=np.int64)
    for f in range(F):
        x = _unit(seg_vec[f, hx])
        z = h * _unit(_cross(seg_vec[f, hp], seg_vec[f, hx]))
        y = _cross(z, x)
        for j, joint in enumerate(layout.joints):
            p, d = seg_i[joint.proximal], seg_i[joint.distal]
            vp, vd = seg_vec[f, p], seg_vec[f, d]
            out[f, j, 0] = np.degrees(_signed_angle(vp, vd, y, projected))
            out[f, j, 1] = np.degrees(_signed_angle(vp, vd, z, projected)) * h
            ncam[f, j] = min(seg_ncam[f, p], seg_ncam[f, d], seg_ncam[f, hx], seg_ncam[f, hp])
    return out, ncam


def _rest_value(series: np.ndarray, ncam: np.ndarray, window: int = 15, min_cameras: int = 2) -> float:
    """The ``"rest"`` reference of one series, by the rule of :mod:`tensorhand.rest` written as a plain loop:
    the lower median of its first ``window`` frames seen by ≥ ``min_cameras`` cameras (if the first such frame
    comes within 2·window frames of the first measured one, else of its first measured frames), within
    3·window frames of the first of them."""
    measured = [f for f in range(len(series)) if np.isfinite(series[f])]
    if not measured:
        return np.nan
    good = [f for f in measured if ncam[f] >= min_cameras]
    frames = good if good and good[0] - measured[0] <= 2 * window else measured
    start = frames[0]
    vals = sorted([series[f] for f in frames if f < start + 3 * window][:window])
    return float(vals[(len(vals) - 1) // 2])


def _zero(angles: np.ndarray, mode: Any, ncam: np.ndarray | None = None) -> np.ndarray:
    """Relative to the resting pose: per (joint, DOF) series, minus its first finite value (``"first"``),
    minus the NaN-mean over frames f0..f1 (``(f0, f1)``), minus the window median of :func:`_rest_value`
    (``"rest"``; ``ncam`` (F, J) cameras per joint), or unchanged (``"absolute"``)."""
    if mode == "absolute":
        return angles.copy()
    out = angles.copy()
    F, J, D = angles.shape
    for j in range(J):
        for d in range(D):
            if mode == "rest":
                ref = _rest_value(angles[:, j, d], ncam[:, j])
            elif isinstance(mode, (tuple, list)):
                window = [angles[f, j, d] for f in range(int(mode[0]), int(mode[1]) + 1) if np.isfinite(angles[f, j, d])]
                ref = float(np.mean(window)) if window else np.nan
            else:
                ref = next((angles[f, j, d] for f in range(F) if np.isfinite(angles[f, j, d])), np.nan)
            out[:, j, d] = angles[:, j, d] - ref
    return out


def reference_angles(
    det: Detections,
    rig: Rig,
    layout: HandLayout,
    methods: Sequence[str] = REFERENCE_METHODS,
    variants: dict[str, str] | None = None,
    delta: int = 15,
    overrides: Iterable[Any] = (),
    zero: Any = "first",
    undistort_iters: int = 20,
    undistort: str = "auto",
    reproj_space: str = "undistorted",
) -> dict[str, Any]:
    """The whole pipeline, corners → joint angles, with plain loops.

    Args:
        det: detections (any marker IDs; the layout's are used, in layout order).
        rig: intrinsics, extrinsics, marker sizes.
        layout: hand layout (handedness gives the left-hand sign flips).
        methods: subset of ``pos``, ``orient_x``, ``orient_mat``.
        variants: per method ``paper``/``projected`` or ``mean``/``median``/``rotavg``.
        delta: Algorithm 2 half window (frames).
        overrides: manual choices (camera, marker ID, first_frame, last_frame, u).
        zero: ``"rest"``, ``"first"``, ``"absolute"`` or a frame window ``(f0, f1)``.
        undistort_iters, undistort, reproj_space: see :func:`reference_poses`.

    Returns:
        dict with ``choice`` int8 (F, C, M), ``stage``, ``margin`` (see
        :func:`reference_select`), ``poses`` (see :func:`reference_poses`),
        ``angles`` {method: (F, J, 3) deg}, ``n_cameras`` {method: int (F, J)},
        ``marker_ids`` (layout order), ``camera_names``.
    """
    variants = {**_DEFAULT_VARIANTS, **(variants or {})}
    names = list(det.camera_names)
    cam = _camera_arrays(rig, names)
    F, C, _ = det.shape
    ids = list(layout.marker_ids)
    M = len(ids)
    det_slot = {int(m): i for i, m in enumerate(det.marker_ids)}
    corners = np.full((F, C, M, 4, 2), np.nan, dtype=np.float32)
    for k, mid in enumerate(ids):
        if mid in det_slot:
            corners[:, :, k] = det.corners[:, :, det_slot[mid]]

    poses = reference_poses(corners, cam["K"], cam["dist"], rig.marker_size_mm, undistort_iters, undistort,
                            reproj_space)
    sel = reference_select(poses, cam["R"], cam["registered"], delta, overrides, names, ids)
    choice, visible = sel["choice"], poses["visible"]

    # selected solution per entry
    R_sel = np.full((F, C, M, 3, 3), np.nan)
    t_sel = np.full((F, C, M, 3), np.nan)
    for f in range(F):
        for c in range(C):
            for m in range(M):
                if not visible[f, c, m]:
                    continue
                u = max(int(choice[f, c, m]), 0)  # position: u = 0 where undecided
                t_sel[f, c, m] = poses["t"][f, c, m, u] * cam["size_factor"][c]
                if choice[f, c, m] >= 0:
                    R_sel[f, c, m] = poses["R"][f, c, m, u]

    slot = {mid: k for k, mid in enumerate(ids)}
    segs = list(layout.segments.values())
    seg_i = {s.name: i for i, s in enumerate(segs)}
    S, J = len(segs), len(layout.joints)
    h = layout.handedness_sign
    out_angles: dict[str, np.ndarray] = {}
    out_ncam: dict[str, np.ndarray] = {}
    for method in methods:
        variant = variants[method]
        if method == "pos":
            pos = np.full((F, M, 3), np.nan)
            n_m = np.zeros((F, M), dtype=np.int64)
            for f in range(F):
                for m in range(M):
                    pts = [cam["R"][c] @ t_sel[f, c, m] - cam["T"][c]
                           for c in range(C) if cam["registered"][c] and visible[f, c, m]]
                    n_m[f, m] = len(pts)
                    if pts:
                        pos[f, m] = np.mean(pts, axis=0)
            seg_vec = np.full((F, S, 3), np.nan)
            seg_n = np.zeros((F, S), dtype=np.int64)
            for f in range(F):
                for s_i, seg in enumerate(segs):
                    p, d = slot[seg.proximal_marker], slot[seg.distal_marker]
                    seg_vec[f, s_i] = pos[f, d] - pos[f, p]
                    seg_n[f, s_i] = min(n_m[f, p], n_m[f, d])
            ang, n = _vector_angles(seg_vec, seg_n, layout, variant)
        elif method == "orient_x":
            seg_vec = np.full((F, S, 3), np.nan)
            seg_n = np.zeros((F, S), dtype=np.int64)
            for f in range(F):
                for s_i, seg in enumerate(segs):
                    p = slot[seg.proximal_marker]
                    xs = [cam["R"][c] @ R_sel[f, c, p][:, 0]
                          for c in range(C) if cam["registered"][c] and choice[f, c, p] >= 0]
                    seg_n[f, s_i] = len(xs)
                    if xs:
                        seg_vec[f, s_i] = _unit(np.mean(xs, axis=0))
            ang, n = _vector_angles(seg_vec, seg_n, layout, variant)
        elif method == "orient_mat":
            ang = np.full((F, J, 3), np.nan)
            n = np.zeros((F, J), dtype=np.int64)
            flip = np.array([1.0, h, h])
            for f in range(F):
                for j, joint in enumerate(layout.joints):
                    mp = slot[segs[seg_i[joint.proximal]].proximal_marker]
                    md = slot[segs[seg_i[joint.distal]].proximal_marker]
                    cs = [c for c in range(C) if choice[f, c, mp] >= 0 and choice[f, c, md] >= 0]
                    Js = [R_sel[f, c, mp].T @ R_sel[f, c, md] for c in cs]
                    n[f, j] = len(Js)
                    if not Js:
                        continue
                    if variant == "weighted":  # inverse-variance weights from each marker's tilt and distance
                        def cos_tilt(c, m):
                            tt = poses["t"][f, c, m, int(choice[f, c, m])]
                            return -R_sel[f, c, m][:, 2] @ tt / np.linalg.norm(tt), tt @ tt

                        def prec(c, m):
                            cos, d2 = cos_tilt(c, m)
                            return max(1.0 - cos * cos, np.sin(np.radians(8.0)) ** 2) / d2
                        if not any(max(cos_tilt(c, mp)[0], cos_tilt(c, md)[0]) <= np.cos(np.radians(20.0))
                                   for c in cs):
                            n[f, j] = 0  # only head-on views: not reported
                            continue
                        w = np.array([1.0 / (1.0 / prec(c, mp) + 1.0 / prec(c, md)) for c in cs])
                        a = np.sum([wc * _yzx(Jm) for wc, Jm in zip(w, Js)], axis=0) / w.sum()
                    elif variant == "rotavg":
                        a = _yzx(_nearest_rotation(np.mean(Js, axis=0)))
                    elif variant == "median":
                        a = np.median([_yzx(Jm) for Jm in Js], axis=0)
                    else:
                        a = np.mean([_yzx(Jm) for Jm in Js], axis=0)
                    ang[f, j] = np.degrees(a) * flip
        else:
            raise ValueError(f"unknown method {method!r}; methods are {list(REFERENCE_METHODS)}")
        out_angles[method] = _zero(ang, zero, n)
        out_ncam[method] = n
    return {
        "choice": choice, "stage": sel["stage"], "margin": sel["margin"], "sweeps": int(sel["sweeps"]),
        "poses": poses, "angles": out_angles, "n_cameras": out_ncam,
        "marker_ids": ids, "camera_names": names,
    }
