"""Run a study: detection tasks and session tasks on a backend, resumable, one failing session isolated.

- A session whose fingerprint (:func:`~tensorhand.batch.plan.session_fingerprint`)
  matches the one stored at its last success (``DIR/<session>/batch_session.json``)
  is skipped: nothing is planned, submitted or written for it.
- Any other session is planned (:func:`~tensorhand.batch.plan.plan_session`);
  its detection tasks resume from the chunks already written (a killed run loses
  at most the chunks in flight), and ``process`` writes its outputs as one staged,
  journaled output set, as it always does.
- A session task is submitted as soon as that session's last detection task is
  done; session tasks go before waiting detection tasks, so sessions finish one
  after another instead of all at the end.
- A session that raises (bad input, a failed outcome check, any exception) is
  recorded as failed with its reason; the others go on. A rerun retries a
  failed session unless it failed on its input (``InputError``,
  ``OutcomeError``) and that input is unchanged (``--rerun`` retries it anyway).

This module is imported by backend workers: it must not import torch at module level.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import datetime
import json
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

from ..errors import InputError, TensorhandError
from .backends import Backend, make_backend
from .plan import DEFAULT_TASK_FRAMES, SessionPlan, plan_session, session_fingerprint
from .study import Study, options_from_argv

__all__ = ["SessionOutcome", "StudyResult", "run_study", "STATE_FILE"]

#: Per-session state of the batch, beside process's outputs in ``DIR/<session>/``.
STATE_FILE = "batch_session.json"


@dataclass
class SessionOutcome:
    """What this run did with one session.

    Attributes:
        name: the session's name in the study.
        status: ``done`` (processed now), ``skipped`` (unchanged since its last success) or ``failed``.
        reason: why it failed or was skipped ('' when done).
        wall_s: seconds of its session task (``process``); 0 when skipped.
        detection_wall_s: seconds its detection tasks ran (summed over workers).
        detection_tasks: detection tasks run for it.
        frames_detected: video frames its detection tasks covered.
    """

    name: str
    status: str
    reason: str = ""
    wall_s: float = 0.0
    detection_wall_s: float = 0.0
    detection_tasks: int = 0
    frames_detected: int = 0
    detection_errors: list[str] = field(default_factory=list)


@dataclass
class StudyResult:
    """The outcome of :func:`run_study`: per-session outcomes, the report rows and the tasks submitted."""

    out: Path
    sessions: list[SessionOutcome]
    rows: list[dict[str, Any]]
    submitted: int = 0
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        """Every session done or skipped."""
        return all(s.status != "failed" for s in self.sessions)

    @property
    def failed(self) -> list[SessionOutcome]:
        return [s for s in self.sessions if s.status == "failed"]


def _detect(kwargs: dict) -> tuple[int, float]:
    """A detection task (in a worker): (frames covered, seconds). Its ``hwaccel`` (the session's
    ``--hwaccel``) goes into the backend's decoder threading."""
    import dataclasses

    from ..video.jobs import run_detection_task
    from ..video.media import DecoderThreading

    kwargs = dict(kwargs)
    hw = kwargs.pop("hwaccel", None)
    if hw is not None:
        kwargs["decoder"] = dataclasses.replace(kwargs.get("decoder") or DecoderThreading(), hwaccel=hw)
    t0 = time.perf_counter()
    n = run_detection_task(kwargs)
    return n, time.perf_counter() - t0


def _session_task(session_yaml: str, out: str, argv: Sequence[str]) -> dict[str, Any]:
    """``process`` on one session (in a worker), never raising: ``{status, reason, wall_s, ...}``."""
    from ..pipeline.process import process_session

    t0 = time.perf_counter()
    try:
        opt = options_from_argv([*argv, "--quiet"], str(session_yaml))
        opt.jobs = 1  # the detection is done; the backend's workers are the parallelism
        rep = process_session(session_yaml, out, opt)
        return {"status": "done", "reason": "", "wall_s": time.perf_counter() - t0,
                "partial": bool(rep.get("partial"))}
    except TensorhandError as e:  # bad input or a failed outcome check: the user's to fix
        return {"status": "failed", "reason": f"{type(e).__name__}: {e}", "wall_s": time.perf_counter() - t0,
                "input_error": True}
    except Exception as e:  # an internal error: recorded with its traceback, the study goes on
        return {"status": "failed", "reason": f"internal error: {type(e).__name__}: {e}",
                "traceback": traceback.format_exc(), "wall_s": time.perf_counter() - t0}


def detection_task_decoding(backend: Backend) -> dict[str, Any]:
    """How a detection task decodes on ``backend`` (keyword arguments of ``video.jobs._detect_range``).

    Local pool: each decoder gets its worker's share of this machine's cores (process's rule,
    ``DecoderThreading.for_workers``) and decodes in a thread beside the detector. Ray (any other
    backend): a task reserves one CPU (``num_cpus=1``), so it decodes single-threaded without the
    decoder thread — otherwise one task keeps more than one core busy, a node runs more threads than it
    has cores, and throughput stops growing in proportion to the workers (the measurement is in
    docs/SCALING.md §4).
    """
    from ..video.media import DecoderThreading

    w = max(1, backend.workers)
    if backend.name == "local":
        return {"decoder": DecoderThreading.for_workers(w)}
    return {"decoder": DecoderThreading("NONE"), "overlap": False}


def _read_state(sdir: Path) -> dict[str, Any] | None:
    try:
        return json.loads((sdir / STATE_FILE).read_text())
    except (OSError, ValueError):
        return None


def _write_state(sdir: Path, fp: dict, outcome: SessionOutcome, extra: dict | None = None) -> None:
    from ..io.outputs import write_json

    sdir.mkdir(parents=True, exist_ok=True)
    write_json(sdir / STATE_FILE, {"fingerprint": fp, "finished_utc": datetime.datetime.now(
        datetime.timezone.utc).isoformat(timespec="seconds"), **asdict(outcome), **(extra or {})})


def run_study(study: Study, out_dir: str | Path, backend: Backend | None = None, *, rerun: bool = False,
              quiet: bool = False, task_frames: int = DEFAULT_TASK_FRAMES,
              max_new_chunks: int | None = None) -> StudyResult:
    """Run every session of ``study`` into ``out_dir/<session>/`` and write the study outputs.

    Args:
        study: from :func:`~tensorhand.batch.study.load_study_file` or
            :func:`~tensorhand.batch.study.study_from_paths`.
        out_dir: the study folder ``DIR`` (created).
        backend: where tasks run (default: a :class:`~tensorhand.batch.backends.LocalBackend`, shut down at
            the end; a backend passed in is left running).
        rerun: process every session again, even unchanged finished ones and those that failed on unchanged
            input (detection chunks of unchanged videos and settings are still reused).
        quiet: no progress bar.
        task_frames: frames per detection task.
        max_new_chunks: test hook: a detection task stops with
            :class:`~tensorhand.video.jobs.DetectionInterrupted` after writing this many chunks, and the run
            stops there as if killed (no session task, no study outputs).

    Returns:
        :class:`StudyResult`; ``DIR/study.parquet``, ``DIR/study_report.csv`` and ``.json`` are written
        (:mod:`tensorhand.batch.store`).
    """
    from ..io.output_lock import OutputLock

    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"--out {out}: cannot create the study folder ({e})") from None
    lock = OutputLock(out, f"tensorhand batch {study.source or ' '.join(str(s.session_yaml) for s in study.sessions)}")
    lock.acquire()  # one batch at a time per study folder (each session's process run locks its own folder)
    try:
        return _run_study(study, out, backend, rerun, quiet, task_frames, max_new_chunks)
    finally:
        lock.release()


def _run_study(study: Study, out: Path, backend: Backend | None, rerun: bool, quiet: bool, task_frames: int,
               max_new_chunks: int | None) -> StudyResult:
    from tqdm.auto import tqdm

    from ..video.jobs import DetectionInterrupted
    from .store import write_study_outputs

    t_start = time.perf_counter()
    outcomes: dict[str, SessionOutcome] = {}
    fps: dict[str, dict] = {}
    plans: list[SessionPlan] = []
    for ss in study.sessions:
        sdir = out / ss.name
        fp = session_fingerprint(ss)
        fps[ss.name] = fp
        prev = _read_state(sdir)
        same = not rerun and prev is not None and prev.get("fingerprint") == fp
        if same and prev.get("status") == "done" and (sdir / "process_report.json").is_file():
            outcomes[ss.name] = SessionOutcome(
                ss.name, "skipped", f"unchanged since {prev.get('finished_utc')}", float(prev.get("wall_s") or 0),
                float(prev.get("detection_wall_s") or 0), int(prev.get("detection_tasks") or 0),
                int(prev.get("frames_detected") or 0))  # the figures of the run that made the outputs
            continue
        if same and prev.get("status") == "failed" and prev.get("input_error"):  # the same input fails again
            outcomes[ss.name] = SessionOutcome(ss.name, "failed", f"unchanged since it failed at "
                                                                  f"{prev.get('finished_utc')}: {prev['reason']}")
            continue
        plan = plan_session(ss, sdir, task_frames, max_new_chunks)
        if plan.error is not None:
            outcomes[ss.name] = o = SessionOutcome(ss.name, "failed", plan.error)
            _write_state(sdir, fp, o, {"input_error": True})
            continue
        outcomes[ss.name] = SessionOutcome(ss.name, "running")
        plans.append(plan)

    by_name = {p.session.name: p for p in plans}
    pending = collections.deque(t for p in plans for t in p.tasks)
    remaining = {p.session.name: len(p.tasks) for p in plans}
    ready = collections.deque(n for n, k in remaining.items() if k == 0)
    n_sessions = len(study.sessions)
    finished = sum(o.status != "running" for o in outcomes.values())
    submitted = 0
    own = backend is None and bool(plans)
    if own:
        backend = make_backend("local")
    bar = tqdm(total=sum(t.frames for t in pending), desc="batch", unit="frame", disable=quiet or not plans,
               smoothing=0.1)
    bar.set_postfix_str(f"sessions {finished}/{n_sessions}")
    inflight: dict[cf.Future, tuple[str, Any]] = {}
    interrupted: BaseException | None = None
    try:
        limit = 2 * max(1, backend.workers) if plans else 0
        task_decoding = detection_task_decoding(backend) if plans else {}
        while (pending or ready or inflight) and plans:
            while interrupted is None and len(inflight) < limit and (ready or pending):
                if ready:
                    name = ready.popleft()
                    ss = by_name[name].session
                    fut = backend.submit(_session_task, str(ss.session_yaml), str(by_name[name].out), ss.argv)
                    inflight[fut] = ("session", name)
                else:
                    t = pending.popleft()
                    inflight[backend.submit(_detect, {**t.kwargs, **task_decoding})] = ("detect", t)
                submitted += 1
            if not inflight:
                break
            done, _ = cf.wait(list(inflight), return_when=cf.FIRST_COMPLETED)
            for f in done:
                what, obj = inflight.pop(f)
                if what == "detect":
                    o = outcomes[obj.session]
                    try:
                        n, wall = f.result()
                        o.frames_detected += n
                        o.detection_wall_s += wall
                    except DetectionInterrupted as e:
                        interrupted = interrupted or e
                    except Exception as e:  # process detects this range again and reports what is wrong
                        o.detection_errors.append(f"{obj.kind} {obj.camera} from frame {obj.kwargs['start']}: "
                                                  f"{type(e).__name__}: {e}")
                        # a later range of this camera may have marked it read to the end: not so now
                        (Path(obj.kwargs["cam_dir"]) / "done.json").unlink(missing_ok=True)
                    o.detection_tasks += 1
                    bar.update(obj.frames)
                    remaining[obj.session] -= 1
                    if remaining[obj.session] == 0:
                        ready.append(obj.session)
                else:
                    o = outcomes[obj]
                    try:
                        r = f.result()
                    except Exception as e:  # the worker itself died (killed, out of memory)
                        r = {"status": "failed", "reason": f"session task lost: {type(e).__name__}: {e}",
                             "wall_s": 0.0}
                    o.status, o.reason, o.wall_s = r["status"], r["reason"], float(r.get("wall_s", 0.0))
                    _write_state(by_name[obj].out, fps[obj], o, {k: r[k] for k in ("traceback", "input_error")
                                                                  if k in r})
                    finished += 1
                    bar.set_postfix_str(f"sessions {finished}/{n_sessions}")
            if interrupted is not None:
                pending.clear()
                ready.clear()
        if interrupted is not None:
            raise interrupted
    finally:
        bar.close()
        if own:
            backend.shutdown()
    result = StudyResult(out, [outcomes[s.name] for s in study.sessions], [], submitted)
    result.rows = write_study_outputs(out, study, result.sessions)
    result.wall_s = time.perf_counter() - t_start
    return result
