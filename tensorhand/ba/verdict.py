"""Whether a rig refinement may replace its start: :func:`refinement_verdict` and :class:`BAVerdict`.

The one decision used by ``tensorhand refine`` and by ``process``'s board stage
(:mod:`tensorhand.pipeline.board_refine`); a pure function on the report of
:func:`tensorhand.ba.api.refine_board_session` / :func:`tensorhand.ba.hand.refine_hand_session`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..io.rig import Rig

__all__ = ["BAVerdict", "refinement_verdict", "CAUSE_PATTERN", "CAUSE_SPEC", "CAUSE_SYNC", "CAUSE_INTRINSICS",
           "CAUSE_START"]

#: The likely causes named when a board refinement is rejected (issue 15 item 3).
CAUSE_PATTERN = ("the board's legacy pattern (OpenCV >= 4.6 changed the ChArUco layout: 'legacy' in the session "
                 "or board.json must match how the board was printed)")
CAUSE_SPEC = "the board spec (squares, square and marker sizes, dictionary) not matching the printed board"
CAUSE_SYNC = "the board videos' synchronisation (a moving board seen at different times by the cameras)"
CAUSE_INTRINSICS = "the camera's intrinsics (calibrated on a different resolution or zoom, or poorly covered)"
CAUSE_START = "a poor starting calibration (check the closed-form rig's registration residuals)"


@dataclass
class BAVerdict:
    """Whether a refined rig may replace its start, and why not.

    Attributes:
        accepted: the refined rig is the result.
        reasons: ``(camera or None, message)`` for every failed check (empty when accepted).
        causes: the likely causes, most likely first (empty when accepted).
        checks: per camera, the compared values ``{what: {before, after, slack, unit}}``.
    """

    accepted: bool
    reasons: list[tuple[str | None, str]] = field(default_factory=list)
    causes: list[str] = field(default_factory=list)
    checks: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)

    def message(self, kept: str = "the closed-form rig is kept") -> str:
        """One paragraph: rejected because …; likely causes …"""
        if self.accepted:
            return "bundle adjustment accepted"
        return (f"bundle adjustment rejected ({kept}): " + "; ".join(m for _, m in self.reasons)
                + ". Likely causes: " + "; ".join(self.causes))

    def as_dict(self) -> dict[str, Any]:
        return {"accepted": self.accepted, "reasons": [{"camera": c, "message": m} for c, m in self.reasons],
                "likely_causes": list(self.causes), "checks": self.checks}


def _fin(x) -> bool:
    return x is not None and bool(np.isfinite(x))


def _se(d: dict | None, key: str) -> float:
    """Standard error of a registration mean (``sd / sqrt(n)``; 0 where the SD is not known)."""
    if not d:
        return 0.0
    sd, n = d.get(key), d.get("n") or 0
    return float(sd) / np.sqrt(n) if _fin(sd) and n > 0 else 0.0


def refinement_verdict(report: dict[str, Any], rig: Rig | None = None, *, rel_tol: float = 1e-3,
                       n_se: float = 2.0, gross: float = 0.25, diverged_px: float = 5.0) -> BAVerdict:
    """Accept a refinement only if it converged, lowered its robust cost and made no camera worse.

    The one decision used by ``tensorhand refine`` and by ``process``'s board stage. Checks, from a
    :func:`refine_board_session` / :func:`refine_hand_session` report (pure function on the report):

    * the solver converged (its result code, checked on the host after the jitted solve) and every
      refined value is finite (``rig``, when given);
    * the robust cost (at the final loss scale) did not rise (``rel_tol`` relative slack);
    * per camera, the reprojection RMS (px) did not rise (``rel_tol``);
    * per camera (board sessions), the registered-marker residuals stay plausible: the whole-board ones
      (``registered_board_*``, one board pose per view,
      :func:`tensorhand.pipeline.calibration.board_registration_residuals`)
      may not rise by more than ``n_se`` standard errors of their mean (or ``rel_tol``) — noise, not
      a change of the rig; the paper's Table 2 (``registered_*``, one planar pose per marker) only
      within ``gross`` (relative) of its value before. Those per-marker residuals are dominated by the
      depth noise and view-dependent bias of single small markers, which the closed-form Kabsch fit of
      exactly those positions absorbs into its extrinsics, so a better rig can raise them a little
      (measured on rendered sessions: a camera moved from 2.3 mm / 0.71° to 0.16 mm / 0.035° off the
      true extrinsics has its per-marker mean distance rise from 1.19 to 1.43 mm, its whole-board one
      fall 0.89 → 0.52 mm); a board layout that does not match the video shows there as a gross rise
      (the other ``legacy`` pattern: 1.2 → 14.8° and 1.2 → 27.6 mm). Where a camera shares no
      whole-board pose with the reference, its per-marker distance must not rise by more than
      ``n_se`` standard errors.

    The likely causes are named from the pattern of failures: a diverged solve (not converged, cost
    up, or reprojection after above ``diverged_px``) or gross per-marker rises point to the board's
    legacy pattern and spec first; residuals rising for some cameras only to their board videos'
    synchronisation and intrinsics.

    Args:
        report: ``BARefinement.report``.
        rig: the refined rig (its extrinsics and sizes are checked for finite values).

    Returns:
        :class:`BAVerdict`.
    """
    bad: list[tuple[str | None, str]] = []
    checks: dict[str, dict[str, dict[str, float]]] = {}
    s = report["solver"]
    diverged = False
    if not s.get("success"):
        first = str(s.get("result")).split(". ")[0].rstrip(".")       # optimistix's message, first sentence
        bad.append((None, f"the solver did not converge (result {first!r})"))
        diverged = True
    c0, c1 = s.get("cost_before"), s.get("cost_after")
    if _fin(c0) and (not _fin(c1) or c1 > c0 * (1 + rel_tol)):
        bad.append((None, f"the robust cost rose from {c0:.6g} to {c1:.6g}"))
        diverged = True
    gross_rise = False
    cams_worse: set[str] = set()
    for n, c in report["cameras"].items():
        rb, ra = c["reprojection_before"]["rms_px"], c["reprojection_after"]["rms_px"]
        rows = [("reprojection RMS", "px", rb, ra, (rb or 0.0) * rel_tol)]
        b, a = c.get("registered_before"), c.get("registered_after")
        wb, wa = c.get("registered_board_before"), c.get("registered_board_after")
        if b is not None and a is not None:
            rows += [("registered-marker angle (per-marker poses)", "deg", b.get("mean_deg"), a.get("mean_deg"),
                      (b.get("mean_deg") or 0.0) * gross),
                     ("registered-marker distance (per-marker poses)", "mm", b.get("mean_mm"), a.get("mean_mm"),
                      (b.get("mean_mm") or 0.0) * gross)]
        if wb is not None and wa is not None and (wb.get("n") or 0) > 0:
            rows += [("registered-marker distance (whole-board poses)", "mm", wb["mean_mm"], wa.get("mean_mm"),
                      max(wb["mean_mm"] * rel_tol, n_se * np.hypot(_se(wb, "sd_mm"), _se(wa, "sd_mm")))),
                     ("registered-marker angle (whole-board poses)", "deg", wb["mean_deg"], wa.get("mean_deg"),
                      max(wb["mean_deg"] * rel_tol, n_se * np.hypot(_se(wb, "sd_deg"), _se(wa, "sd_deg"))))]
        elif b is not None and a is not None:
            rows.append(("registered-marker distance (per-marker poses, within noise)", "mm", b.get("mean_mm"),
                         a.get("mean_mm"), n_se * _se(b, "sd_mm")))
        checks[n] = {}
        for what, unit, before, after, slack in rows:
            if not _fin(before):
                continue
            checks[n][what] = {"before": float(before), "after": float(after) if _fin(after) else float("nan"),
                               "slack": float(slack), "unit": unit}
            if not _fin(after) or after > before + slack:
                bad.append((n, f"camera {n!r}: the {what} rose from {before:.3f} to "
                               f"{after if _fin(after) else float('nan'):.3f} {unit}"))
                cams_worse.add(n)
                if "per-marker" in what and _fin(after) and after > 2.0 * before + 1.0:
                    gross_rise = True
        if _fin(ra) and ra > diverged_px and ra > 2 * (rb or 0.0):
            diverged = True
    if rig is not None:
        for n, c in rig.cameras.items():
            vals = [c.marker_size_mm or 1.0] + ([c.R_to_ref, c.T_to_ref] if c.has_extrinsics else [])
            if not all(np.isfinite(np.asarray(v, dtype=np.float64)).all() for v in vals):
                bad.append((n, f"camera {n!r}: the refinement gave non-finite values"))
                diverged = True
    causes: list[str] = []
    if bad:
        board = any("registered_before" in c or "registered_board_before" in c for c in report["cameras"].values())
        some = 0 < len(cams_worse) < max(1, len(report["cameras"]) - 1)    # not every non-reference camera
        if not board:
            causes = [CAUSE_START, "the hand videos' synchronisation", CAUSE_INTRINSICS]
        elif diverged or gross_rise:
            causes = [CAUSE_PATTERN, CAUSE_SPEC, CAUSE_SYNC]
        elif some:
            causes = [f"{CAUSE_SYNC}, for camera(s) {', '.join(map(repr, sorted(cams_worse)))}", CAUSE_INTRINSICS,
                      CAUSE_PATTERN, CAUSE_SPEC]
        else:
            causes = [CAUSE_SYNC, CAUSE_PATTERN, CAUSE_SPEC, CAUSE_INTRINSICS]
    return BAVerdict(not bad, bad, causes, checks)
