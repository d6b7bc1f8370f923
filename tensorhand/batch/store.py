"""A study's own outputs: ``DIR/study.parquet`` (every session's angles) and ``DIR/study_report.csv/.json``.

- ``study.parquet`` is a folder of Parquet files partitioned the Hive way by
  session (``study.parquet/session=<name>/part-0.parquet``), so that pandas,
  polars, duckdb and pyarrow read it as one table with a ``session`` column.
  It is rebuilt from every finished session's ``angles.parquet`` at the end of
  a run (into a temporary folder, then swapped in), unless no session changed.
- ``study_report.csv``/``.json``: one row per session of the study: status
  (``done``/``failed``/``skipped``), reason, frames, cameras, sync confidence
  (the weakest camera's), board residuals (the worst camera's), undecided
  percentage, problem count and the wall time of each stage (``wall_<stage>_s``:
  process's ``timings``; ``batch_detection_s``: the session's detection tasks,
  summed over workers; ``batch_session_s``: its process task), read from the
  session's ``process_report.json``, ``sync.json``, ``board_report.json`` and
  ``selection.json``.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path
from typing import Any, Sequence

from ..errors import InputError

__all__ = ["write_study_outputs", "load_study", "session_row", "STUDY_PARQUET", "REPORT_CSV", "REPORT_JSON"]

STUDY_PARQUET = "study.parquet"
REPORT_CSV = "study_report.csv"
REPORT_JSON = "study_report.json"


def _json(p: Path) -> dict[str, Any]:
    try:
        d = json.loads(p.read_text())
        return d if isinstance(d, dict) else {}
    except (OSError, ValueError):
        return {}


def _finite_max(values) -> float | None:
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    return max(v) if v else None


def session_row(name: str, sdir: Path, status: str, reason: str = "", wall_s: float = 0.0,
                detection_wall_s: float = 0.0, frames_detected: int = 0) -> dict[str, Any]:
    """The study-report row of one session, from the files in its folder ``sdir`` (None where absent)."""
    from ..pipeline.camera_checks import board_residuals

    row: dict[str, Any] = {"session": name, "status": status, "reason": reason, "out": str(sdir)}
    rep = _json(sdir / "process_report.json") if status != "failed" else {}
    sync = _json(sdir / "sync.json") if rep else {}
    sel = _json(sdir / "selection.json") if rep else {}
    board = _json(sdir / "board_report.json") if rep else {}
    cams = rep.get("cameras") or []
    confs = [c.get("confidence") for c in ((sync.get("hand") or {}).get("cameras") or {}).values()
             if not c.get("reference")]
    res = board_residuals(board)
    und = sel.get("undecided_fraction")
    row.update({
        "session_yaml": rep.get("session"), "frames": rep.get("n_frames"), "cameras": len(cams) if rep else None,
        "camera_names": ",".join(cams) if rep else None,
        "sync_confidence_min": min((float(c) for c in confs if c is not None), default=None),
        "rig_residual_mm_max": _finite_max(r.get("mean_mm") for r in res.values()),
        "rig_residual_deg_max": _finite_max(r.get("mean_deg") for r in res.values()),
        "rig_used": rep.get("rig_used"),
        "undecided_pct": None if und is None else 100.0 * float(und),
        "problems": len(rep.get("problems") or []) if rep else None,
        "partial": rep.get("partial"),
        "batch_frames_detected": frames_detected or None, "batch_detection_s": detection_wall_s or None,
        "batch_session_s": wall_s or None,
    })
    stage = dict(rep.get("stage_wall_s") or rep.get("timings") or {})
    row["stage_wall_s"] = stage
    for k, v in stage.items():
        row[f"wall_{k[:-2] if k.endswith('_s') else k}_s"] = v
    return row


def _write_parquet(out: Path, names: Sequence[str]) -> None:
    import pyarrow as pa
    import pyarrow.dataset as ds
    import pyarrow.parquet as pq

    target = out / STUDY_PARQUET
    tmp, old = out / f".{STUDY_PARQUET}.tmp", out / f".{STUDY_PARQUET}.old"
    for p in (tmp, old):
        shutil.rmtree(p, ignore_errors=True)
    tables = []
    for n in names:
        t = pq.read_table(out / n / "angles.parquet")
        tables.append(t.append_column("session", pa.array([n] * t.num_rows, pa.string())))
    if tables:
        table = pa.concat_tables(tables, promote_options="default")
        ds.write_dataset(table, tmp, format="parquet", partitioning=["session"], partitioning_flavor="hive",
                         basename_template="part-{i}.parquet")
    if target.exists():
        os.replace(target, old)
    if tables:
        os.replace(tmp, target)
    shutil.rmtree(old, ignore_errors=True)


def _parquet_sessions(out: Path) -> set[str] | None:
    target = out / STUDY_PARQUET
    if not target.is_dir():
        return None
    return {p.name[len("session="):] for p in target.iterdir() if p.name.startswith("session=")}


def write_study_outputs(out: Path, study, outcomes) -> list[dict[str, Any]]:
    """Write ``study.parquet`` (when a session changed) and the study report; returns the report rows."""
    import pandas as pd

    from ..io._atomic import write_text_atomic
    from ..io.outputs import write_json

    rows = [session_row(o.name, out / o.name, o.status, o.reason, o.wall_s, o.detection_wall_s, o.frames_detected)
            for o in outcomes]
    ok = [o.name for o in outcomes if o.status in ("done", "skipped") and (out / o.name / "angles.parquet").is_file()]
    changed = any(o.status == "done" for o in outcomes)  # processed in this run (skipped ones are as they were)
    if changed or _parquet_sessions(out) != set(ok):
        _write_parquet(out, ok)
    flat = [{k: v for k, v in r.items() if k != "stage_wall_s"} for r in rows]
    write_text_atomic(out / REPORT_CSV, pd.DataFrame(flat).to_csv(index=False))
    write_json(out / REPORT_JSON, {"study": str(study.source) if study.source else None, "sessions": rows})
    return rows


def load_study(out_dir: str | os.PathLike):
    """Every finished session's angles of the study in ``out_dir`` as one DataFrame with a ``session`` column.

    Raises:
        InputError: ``out_dir`` holds no ``study.parquet`` (no ``tensorhand batch`` run finished a session there).
    """
    import pandas as pd

    p = Path(out_dir) / STUDY_PARQUET
    if not p.is_dir():
        raise InputError(f"{p}: no study table (run `tensorhand batch ... --out {out_dir}` first)")
    df = pd.read_parquet(p)
    df["session"] = df["session"].astype(str)
    return df
