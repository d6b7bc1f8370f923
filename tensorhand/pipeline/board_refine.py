"""The board bundle adjustment in ``process`` (refine the closed-form rig, keep it only where it is better) and the
marker-size factors from the hand session."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any


from ..errors import InputError
from ..io import Rig
from ..problems import is_own_warning

__all__ = ["refine_board_rig", "refinement_regressions", "jax_compilation_cache", "hand_marker_sizes"]


def jax_compilation_cache(path: Path) -> None:
    """Keep JAX's compiled executables under ``path`` unless the user configured a cache.

    A rerun of ``process`` on the same output folder (resuming, other engine
    options) then loads the board bundle adjustment instead of compiling it
    (tracing is not cached; the measured saving is in docs/DESIGN.md).
    Executables depend on the problem's shapes, so another session compiles anew.
    """
    import jax

    if jax.config.jax_compilation_cache_dir is None:
        path.mkdir(parents=True, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", str(path))


def refinement_regressions(report: dict[str, Any], **kwargs: Any) -> list[tuple[str | None, str]]:
    """``(camera or None, message)`` for every check a board refinement fails (empty = keep it).

    The checks are :func:`tensorhand.ba.api.refinement_verdict`'s (the one decision ``tensorhand refine``
    uses too); ``kwargs`` are its tolerances.
    """
    from ..ba.api import refinement_verdict

    return refinement_verdict(report, **kwargs).reasons


def refine_board_rig(det_b, rig_cf: Rig, board, max_steps: int = 60) -> tuple[Rig, dict[str, Any],
                                                                              list[tuple[str | None, str]]]:
    """Board bundle adjustment from the closed-form rig, kept only if it is better for every camera.

    Returns:
        ``(rig, report, problems)``: the refined rig (its ``extra`` holds the
        report under ``bundle_adjustment``) or, when
        :func:`tensorhand.ba.api.refinement_verdict` rejects it (not converged,
        robust cost up, non-finite values, a camera made worse), ``rig_cf``
        unchanged with the reasons and the likely causes in ``problems``
        (camera, message) — never a worse rig silently. The report holds
        ``accepted`` and the ``verdict``.
    """
    from ..ba import refine_board_session
    from ..ba.api import refinement_verdict
    from ..errors import TensorhandError

    found: list[tuple[str | None, str]] = []
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            res = refine_board_session(det_b, rig_cf, board, max_steps=max_steps, source="board detections")
    except (TensorhandError, InputError) as e:
        return rig_cf, {"accepted": False, "error": str(e)}, [(None, f"{e}; the closed-form rig is kept")]
    report = dict(res.report)
    for w in caught:
        if not is_own_warning(w):  # library-internal text (JAX, numpy) is not a message for the user
            continue
        msg = str(w.message)
        found.append((next((n for n in det_b.camera_names if f"'{n}'" in msg), None), msg))
    verdict = refinement_verdict(report, res.rig)
    report["accepted"] = verdict.accepted
    report["verdict"] = verdict.as_dict()
    if not verdict.accepted:
        return rig_cf, report, found + [(c, f"{m}; the closed-form rig is kept") for c, m in verdict.reasons] + \
            [(None, verdict.message("rig.json is the closed-form rig"))]
    return res.rig, report, found


def hand_marker_sizes(det_h, rig: Rig, max_frames: int = 3000, min_observations: int = 200,
                      min_angle_deg: float = 10.0) -> tuple[Rig, dict[str, Any]]:
    """Each registered camera's marker side as the hand session shows it.

    The board's factors (closed form or bundle adjustment) describe how a camera sees the *board's* markers:
    corners on a ChArUco board (black squares at the marker corners, other distances and blur) sit differently
    from those of a marker on paper on skin, and a camera that saw the board in a few frames only gets a noisy
    factor (rendered video: board factors up to 1.2 % off, hand factors within 0.15 %). The engine uses the
    factor on hand markers, so it is measured there: each marker's PnP depth in camera j against its
    position triangulated from the other cameras with the rig (:func:`tensorhand.intercalib.hand_size_factors`).
    Cameras with fewer than ``min_observations`` usable (frame, marker) entries keep the rig's factor.

    Args:
        det_h: hand :class:`~tensorhand.io.Detections` (the corners the engine uses).
        rig: the rig the engine will use (extrinsics needed; the reference counts as registered).
        max_frames: frames used, evenly spaced (the median settles after a few hundred observations).
        min_observations, min_angle_deg: see above and :func:`~tensorhand.intercalib.hand_size_factors`.

    Returns:
        ``(rig, report)``: the rig with the hand factors as ``marker_size_mm`` where measured; the report has,
        per camera, ``board_marker_size_mm`` (the rig's), ``hand_marker_size_mm``, ``n``, ``spread_mm``
        (≈ 0.67 SD of one observation), ``used`` (``"hand"`` or ``"rig"``).
    """
    import dataclasses

    import numpy as np
    import torch

    from ..intercalib import hand_size_factors
    from ..pose import solve_marker_poses
    from ..rig_tensors import rig_tensors

    names = list(det_h.camera_names)
    rt = rig_tensors(rig, names)
    F = det_h.corners.shape[0]
    frames = np.unique(np.linspace(0, F - 1, min(F, max_frames)).round().astype(np.int64)) if F else \
        np.zeros(0, np.int64)
    s0 = float(rig.marker_size_mm)
    sol = solve_marker_poses(torch.as_tensor(np.asarray(det_h.corners)[frames]), rt.K, rt.dist, s0)
    fac, n, spread = hand_size_factors(sol.t[..., 0, :], sol.visible, rt.R, rt.T, rt.has_extrinsics, min_angle_deg)
    cams = dict(rig.cameras)
    report: dict[str, Any] = {"frames_used": int(frames.size), "min_observations": int(min_observations),
                              "cameras": {}}
    for j, name in enumerate(names):
        old = rig.marker_size_of(name)
        ok = bool(n[j] >= min_observations and torch.isfinite(fac[j]))
        new = float(fac[j]) * s0 if torch.isfinite(fac[j]) else None
        report["cameras"][name] = {"board_marker_size_mm": old, "hand_marker_size_mm": new, "n": int(n[j]),
                                   "spread_mm": float(spread[j]) * s0 if new is not None else None,
                                   "used": "hand" if ok else "rig"}
        if ok:
            cams[name] = dataclasses.replace(cams[name], marker_size_mm=new)
    return Rig(rig.reference_camera, rig.marker_size_mm, cams, rig.extra), report
