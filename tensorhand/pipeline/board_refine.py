"""The board bundle adjustment in ``process``: refine the closed-form rig, keep it only where it is better."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any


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
