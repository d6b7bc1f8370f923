"""The board bundle adjustment in ``process``: refine the closed-form rig, keep it only where it is better."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..io import Rig
from ..problems import is_own_warning

__all__ = ["refine_board_rig", "refinement_regressions", "jax_compilation_cache"]


def jax_compilation_cache(path: Path) -> None:
    """Keep JAX's compiled executables under ``path`` unless the user configured a cache.

    A rerun of ``process`` on the same output folder (resuming, other engine
    options) then loads the board bundle adjustment instead of compiling it
    (measured on the rendered test session: 60 → 16 s of compile time; the
    rest is tracing, which is not cached). Executables depend on the problem's
    shapes, so another session compiles anew.
    """
    import jax

    if jax.config.jax_compilation_cache_dir is None:
        path.mkdir(parents=True, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", str(path))


def refinement_regressions(report: dict[str, Any], rel_tol: float = 1e-3, n_se: float = 2.0,
                           gross: float = 0.25) -> list[tuple[str | None, str]]:
    """What makes a board bundle adjustment worse than its start, from its report.

    A refinement is kept only when the solver reports success and, for every
    camera, neither the reprojection RMS (px) nor the registered-marker
    residuals (mean distance, mm, and angle, deg, of the board's markers
    registered to the reference through the rig) are higher after than before
    (``rel_tol`` relative slack for round-off).

    The registered-marker residuals used are the whole-board ones
    (``registered_board_*``: one board pose per camera view from all its
    marker centres, :func:`tensorhand.pipeline.calibration.board_registration_residuals`).
    The paper's Table 2 (``registered_*``: one planar pose per marker) only has
    to stay within ``gross`` (relative) of its value before: it is independent
    of the board's layout, so a board spec that does not match the video shows
    there as a gross rise (measured: the other ``legacy`` pattern, 1.2 → 14.8°
    and 1.2 → 27.6 mm), but its values are dominated by the depth noise and
    view-dependent bias of single 9 mm markers (SD 1.5–3 mm, 1–5°), which the
    closed-form Kabsch fit — the least-squares fit of exactly those positions —
    absorbs into the extrinsics. Measured on rendered sessions: a camera the
    bundle adjustment moves from 2.3 mm / 0.71° to 0.16 mm / 0.035° off the
    true extrinsics has its per-marker mean distance rise from 1.19 to 1.43 mm
    (whole-board residual 0.89 → 0.52 mm); one whose whole-board residual falls
    from 14.6 mm / 0.68° to 0.37 mm / 0.22° has its per-marker angle rise from
    1.69 to 1.72°. Where a camera shares no whole-board pose with the reference,
    its per-marker distance must not rise by more than ``n_se`` standard errors.

    Args:
        report: ``BARefinement.report`` (``refine_board_session(..., table2=True)``).

    Returns:
        ``(camera or None, message)`` for every failed check; empty = keep it.
    """
    bad: list[tuple[str | None, str]] = []
    if not report["solver"]["success"]:
        bad.append((None, f"bundle adjustment did not converge (result {report['solver']['result']!r})"))
    for n, c in report["cameras"].items():
        rb, ra = c["reprojection_before"]["rms_px"], c["reprojection_after"]["rms_px"]
        checks = [("reprojection RMS", "px", rb, ra, rb * rel_tol)]
        b, a = c.get("registered_before"), c.get("registered_after")
        wb, wa = c.get("registered_board_before"), c.get("registered_board_after")
        if b is not None:
            checks += [("registered-marker angle (per-marker poses)", "deg", b.get("mean_deg"), a.get("mean_deg"),
                        (b.get("mean_deg") or 0.0) * gross),
                       ("registered-marker distance (per-marker poses)", "mm", b["mean_mm"], a["mean_mm"],
                        b["mean_mm"] * gross)]
        if wb is not None and wb["n"] > 0:
            checks += [("registered-marker distance (whole-board poses)", "mm", wb["mean_mm"], wa["mean_mm"],
                        wb["mean_mm"] * rel_tol),
                       ("registered-marker angle (whole-board poses)", "deg", wb["mean_deg"], wa["mean_deg"],
                        wb["mean_deg"] * rel_tol)]
        elif b is not None:
            se = b["sd_mm"] / np.sqrt(max(b["n"], 1)) if np.isfinite(b.get("sd_mm", np.nan)) else 0.0
            checks.append(("registered-marker distance (per-marker poses)", "mm", b["mean_mm"], a["mean_mm"],
                           n_se * se))
        for what, unit, before, after, slack in checks:
            if before is None or not np.isfinite(before):
                continue
            if after is None or not np.isfinite(after) or after > before + slack:
                bad.append((n, f"camera {n!r}: the bundle adjustment raises the {what} "
                               f"from {before:.3f} to {after:.3f} {unit}"))
    return bad


def refine_board_rig(det_b, rig_cf: Rig, board, max_steps: int = 60) -> tuple[Rig, dict[str, Any],
                                                                              list[tuple[str | None, str]]]:
    """Board bundle adjustment from the closed-form rig, kept only if it is better for every camera.

    Returns:
        ``(rig, report, problems)``: the refined rig (its ``extra`` holds the
        report under ``bundle_adjustment``) or, when the solver fails, produces
        non-finite values or :func:`refinement_regressions` finds a camera it
        makes worse, ``rig_cf`` unchanged with the reasons in ``problems``
        (camera, message) — never a worse rig silently.
    """
    from ..ba import refine_board_session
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
    worse = refinement_regressions(report)
    for n, c in res.rig.cameras.items():
        if c.has_extrinsics and not (np.isfinite(c.R_to_ref).all() and np.isfinite(c.T_to_ref).all()
                                     and np.isfinite(c.marker_size_mm or 1.0)):
            worse.append((n, f"camera {n!r}: the bundle adjustment gave non-finite values"))
    report["accepted"] = not worse
    if not report["accepted"]:
        cams = sorted({c for c, _ in worse if c is not None})
        return rig_cf, report, found + [(c, f"{m}; the closed-form rig is kept") for c, m in worse] + \
            ([(None, f"bundle adjustment rejected (cameras {cams}); rig.json is the closed-form rig")] if cams else [])
    return res.rig, report, found
