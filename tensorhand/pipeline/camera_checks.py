"""After the engine: the rig checked against the hand session, and the per-camera table ``process`` prints.

:func:`hand_rig_check` — :func:`tensorhand.rigcheck.check_rig_on_detections` on the hand session with the
rig the engine used; each flagged camera becomes a problem naming it and its estimated change; with
``recalibrate`` the flagged cameras' extrinsics are re-estimated from the hand session (the others fixed,
:func:`tensorhand.rigcheck.recalibrated_rig`) for the caller to rerun the engine with.

:func:`camera_summary_table` — one compact per-camera table from JSON-ready pieces (pure: dicts in,
text out): intrinsics RMS and coverage, board residuals (the paper's Table 2: mean ± SD, mm and deg),
sync offset and confidence, hand-session consistency, and the count of problems found.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from ..io.detections import Detections
from ..io.rig import Rig
from ..problems import Problems

__all__ = ["hand_rig_check", "board_residuals", "sync_summary", "intrinsics_table", "camera_summary_table"]


def hand_rig_check(det: Detections, rig: Rig, marker_ids: Sequence[int], problems: Problems,
                   recalibrate: bool = False, stage: str = "rig-check") -> tuple[dict[str, Any], Rig | None]:
    """The rig against the hand session; problems for the flagged cameras.

    Args:
        det: the hand detections the engine measured.
        rig: the rig the engine used (its cameras = ``det``'s).
        marker_ids: the layout's markers.
        problems: where the flagged cameras are reported (``stage``, camera named).
        recalibrate: re-estimate the flagged cameras' extrinsics from the hand session.

    Returns:
        ``(report, rig_recalibrated)``: the check as a dict (:meth:`tensorhand.rigcheck.RigCheck.as_dict`,
        plus ``recalibrated``: the cameras replaced) and the recalibrated rig, or None when nothing was
        flagged or ``recalibrate`` is off.
    """
    from ..rigcheck import check_rig_on_detections, recalibrated_rig

    chk = check_rig_on_detections(det, rig, marker_ids)
    rep = chk.as_dict()
    rep["recalibrated"] = []
    for n, msg in zip(chk.flagged_names, chk.messages()):
        problems.add(stage, n, msg if not recalibrate else
                     msg.replace("(--recalibrate-from-hand re-estimates it from the hand session)",
                                 "— re-estimated from the hand session (--recalibrate-from-hand)"))
    if not (recalibrate and chk.flagged_names):
        return rep, None
    new = recalibrated_rig(rig, chk)
    rep["recalibrated"] = list(chk.flagged_names)
    after = check_rig_on_detections(det, new, marker_ids)
    rep["after_recalibration"] = after.as_dict()
    return rep, new


def intrinsics_table(intrinsics: Mapping[str, Any]) -> dict[str, dict]:
    """Per camera :func:`tensorhand.video.intrinsics.intrinsics_summary` of its ``Intrinsics``."""
    from ..video.intrinsics import intrinsics_summary

    return {n: intrinsics_summary(i) for n, i in intrinsics.items()}


def _stat(d: Mapping | None, key: str) -> tuple[float, float]:
    if not d:
        return float("nan"), float("nan")
    m, s = d.get(f"mean_{key}"), d.get(f"sd_{key}")
    return (float("nan") if m is None else float(m)), (float("nan") if s is None else float(s))


def board_residuals(board_report: Mapping[str, Any]) -> dict[str, dict]:
    """Per camera, the registration residuals (the paper's Table 2) of the rig ``process`` used.

    From ``board_report.json``: the bundle adjustment's ``registered_after`` when its rig was used, else
    the closed form's ``residuals``. Keys ``mean_mm``, ``sd_mm``, ``mean_deg``, ``sd_deg``, ``n``.
    """
    out: dict[str, dict] = {}
    ba = board_report.get("bundle_adjustment") or {}
    used_ba = board_report.get("rig_used") == "bundle_adjustment"
    for n, c in (board_report.get("cameras") or {}).items():
        r = c.get("residuals")
        if used_ba:
            r = ((ba.get("cameras") or {}).get(n) or {}).get("registered_after") or r
        if r:
            out[n] = dict(r)
    return out


def sync_summary(sync_report: Mapping[str, Any], offsets: Mapping[str, float]) -> dict[str, dict]:
    """Per camera ``offset_frames`` (the exact audio offset where there is one) and ``confidence``."""
    cams = (sync_report or {}).get("cameras") or {}
    out = {}
    for n, off in offsets.items():
        c = cams.get(n) or {}
        out[n] = {"offset_frames": c.get("offset_exact_frames", off), "confidence": c.get("confidence"),
                  "reference": bool(c.get("reference", False))}
    return out


def _f(x: Any, fmt: str) -> str:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return "-"
    return "-" if not np.isfinite(v) else format(v, fmt)


def camera_summary_table(cameras: Sequence[str], reference: str, *,
                         intrinsics: Mapping[str, Mapping] | None = None,
                         board: Mapping[str, Mapping] | None = None,
                         sync: Mapping[str, Mapping] | None = None,
                         rig_check: Mapping[str, Any] | None = None,
                         problems: Sequence[Mapping[str, Any]] = ()) -> str:
    """The compact per-camera table at the end of ``process`` (text, one row per camera).

    Args:
        cameras: the cameras, in rig order.
        reference: the reference camera (its board residuals are zero by definition: shown as ``ref``).
        intrinsics: per camera :func:`tensorhand.video.intrinsics.intrinsics_summary` (``rms_px``,
            ``n_views`` (0: intrinsics given, not calibrated: shown as ``given``), ``coverage_fraction``,
            ``uncertainty_corners_px``).
        board: per camera registration residuals (:func:`board_residuals`: ``mean_mm``, ``sd_mm``,
            ``mean_deg``, ``sd_deg``).
        sync: per camera :func:`sync_summary` (``offset_frames``, ``confidence``).
        rig_check: :meth:`tensorhand.rigcheck.RigCheck.as_dict` (``cameras``: ``rotation_change_deg``,
            ``translation_change_mm``, ``flagged``), with ``recalibrated``.
        problems: the run's problems (``stage``, ``camera``, ``message``, ``fatal`` dicts).

    Returns:
        The table: camera | intrinsics RMS px, coverage %, spread at the image corners px | board
        residual mm and deg (mean ± SD) | sync offset (frames) and confidence | hand-session change
        (deg, mm) and verdict | problems; then one line counting the problems by stage.
    """
    intrinsics, board, sync = intrinsics or {}, board or {}, sync or {}
    rc = (rig_check or {}).get("cameras") or {}
    recal = set((rig_check or {}).get("recalibrated") or ())
    head = ("camera", "intr RMS px", "cover %", "corner ±px", "board mm", "board deg", "sync fr", "conf",
            "hand Δ deg", "hand Δ mm", "hand check", "problems")
    rows = []
    per_cam: dict[str | None, int] = {}
    for p in problems:
        per_cam[p.get("camera")] = per_cam.get(p.get("camera"), 0) + 1
    for n in cameras:
        i, b, s, h = intrinsics.get(n) or {}, board.get(n), sync.get(n) or {}, rc.get(n) or {}
        cov = i.get("coverage_fraction")
        if n == reference:
            bmm = bdeg = "ref"
        elif b:
            (m, sd), (md, sdd) = _stat(b, "mm"), _stat(b, "deg")
            bmm, bdeg = f"{_f(m, '.2f')} ± {_f(sd, '.2f')}", f"{_f(md, '.2f')} ± {_f(sdd, '.2f')}"
        else:
            bmm = bdeg = "-"
        if not h:
            verdict = "-"
        elif h.get("flagged"):
            verdict = "RECALIBRATED" if n in recal else "MOVED?"
        else:
            verdict = "ok" if h.get("n_frames") else "not judged"
        conf = "ref" if s.get("reference") else _f(s.get("confidence"), ".1f")
        rms = "given" if i and not i.get("n_views") else _f(i.get("rms_px"), ".3f")   # loaded, not calibrated
        rows.append((n, rms, _f(None if cov is None else 100 * cov, ".0f"),
                     _f(i.get("uncertainty_corners_px"), ".2g"), bmm, bdeg, _f(s.get("offset_frames"), ".2f"), conf,
                     _f(h.get("rotation_change_deg"), ".2f"), _f(h.get("translation_change_mm"), ".1f"), verdict,
                     str(per_cam.get(n, 0))))
    widths = [max(len(r[k]) for r in [head, *rows]) for k in range(len(head))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in [head, *rows]]
    by_stage: dict[str, int] = {}
    for p in problems:
        by_stage[p.get("stage", "?")] = by_stage.get(p.get("stage", "?"), 0) + 1
    n_fatal = sum(bool(p.get("fatal")) for p in problems)
    if problems:
        lines.append(f"problems found: {len(problems)} ({', '.join(f'{k}: {v}' for k, v in by_stage.items())})"
                     + (f", {n_fatal} fatal" if n_fatal else "") + f"; {per_cam.get(None, 0)} not about one camera")
    else:
        lines.append("problems found: none")
    return "\n".join(lines)
