"""The task graph of a study: detection tasks per (session, kind, camera, frame range), then one session task.

The detection tasks write exactly the resumable chunks that ``tensorhand
process`` would write for that session (same video, marker IDs, detector
settings, ``chunk_frames`` and work folder ``DIR/<session>/work/<kind>/<camera>/``,
see :func:`tensorhand.pipeline.frontend.detect_videos`), so the session's
``process`` run that follows finds every chunk done and detects nothing.

A camera that ``process`` leaves out later (no intrinsics, failed sync) is
still detected here: wasted work at worst, never a different result.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import InputError
from .study import StudySession, options_from_argv

__all__ = ["DetectionTask", "SessionPlan", "plan_session", "session_fingerprint", "DEFAULT_TASK_FRAMES"]

#: Frames per detection task (rounded up to whole chunks): about a minute of 30 fps video.
DEFAULT_TASK_FRAMES = 1800


@dataclass(frozen=True)
class DetectionTask:
    """One frame range ``[start, stop)`` of one camera's ``kind`` video (``stop`` None: to the end)."""

    session: str
    kind: str
    camera: str
    n_frames: int
    kwargs: dict[str, Any]

    @property
    def frames(self) -> int:
        stop = self.kwargs["stop"]
        return (self.n_frames if stop is None else min(stop, self.n_frames)) - self.kwargs["start"]


@dataclass
class SessionPlan:
    """A session's detection tasks (``error``: why the session cannot run at all, then no tasks)."""

    session: StudySession
    out: Path
    tasks: list[DetectionTask] = field(default_factory=list)
    error: str | None = None


def _stat(p: Path | None) -> Any:
    if p is None:
        return None
    try:
        st = Path(p).stat()
        return [str(p), st.st_size, st.st_mtime_ns]
    except OSError:
        return [str(p), "missing"]


def session_fingerprint(ss: StudySession) -> dict[str, Any]:
    """What a finished session's outputs depend on: session.yaml's text, the size and modification time of
    every file it names (videos, intrinsics, layout, overrides), the resolved options and the version."""
    import tensorhand
    from ..video.session import load_session

    text = ss.session_yaml.read_bytes() if ss.session_yaml.is_file() else b""
    files: list[Any] = []
    try:
        sess = load_session(ss.session_yaml)
        for n, c in sess.cameras.items():
            files += [[n, _stat(c.hand_video), _stat(c.board_video), _stat(c.intrinsics),
                       _stat(c.checkerboard_video)]]
        lay = Path(sess.layout)
        if lay.suffix in (".yaml", ".yml", ".json") or lay.is_file():
            files.append(["layout", _stat(lay)])
    except InputError as e:  # the session will fail; its fingerprint is never stored
        files.append(["error", str(e)])
    if "overrides" in ss.options:
        files.append(["overrides", _stat(Path(str(ss.options["overrides"])))])
    return {"session_yaml": str(ss.session_yaml), "session_sha1": hashlib.sha1(text).hexdigest(), "files": files,
            "options": list(ss.argv), "version": tensorhand.__version__}


def plan_session(ss: StudySession, out: Path, task_frames: int = DEFAULT_TASK_FRAMES,
                 max_new_chunks: int | None = None) -> SessionPlan:
    """The detection tasks of one session, its camera work folders prepared (once, here in the parent).

    A session that cannot be read (bad session.yaml, layout, options, no usable reference hand video) gets
    ``error`` and no tasks; the others get one task per ``task_frames`` frames of every usable video.
    """
    from ..layout import load_layout
    from ..pipeline.frontend import check_videos, detector_settings
    from ..problems import Problems
    from ..video.jobs import prepare_detection_dir
    from ..video.media import probe_video
    from ..video.session import load_session

    plan = SessionPlan(ss, out)
    try:
        opt = options_from_argv(ss.argv, str(ss.session_yaml))
        sess = load_session(ss.session_yaml)
        layout = load_layout(sess.layout)
    except InputError as e:
        plan.error = str(e)
        return plan
    problems = Problems()  # process reports these itself; here only which videos to detect
    hand = check_videos(sess, "hand", problems, opt.fps_tolerance)
    if sess.reference_camera not in hand:  # process raises the InputError naming the camera and file
        return plan
    board = check_videos(sess, "board", problems, opt.fps_tolerance)
    if sess.reference_camera not in board:  # process skips the board stage then
        board = {}
    step = max(1, opt.chunk_frames)
    seg = max(step, -(-int(task_frames) // step) * step)
    for kind, vids, ids, dictionary in (("board", board, sess.board.marker_ids, sess.board.dictionary),
                                        ("hand", hand, layout.marker_ids, sess.dictionary)):
        settings = detector_settings(opt, dictionary)
        ids = [int(m) for m in ids]
        for n in sess.camera_names:
            if n not in vids:
                continue
            n_frames = probe_video(vids[n], n).n_frames
            cam_dir = out / "work" / kind / n
            prepare_detection_dir(vids[n], ids, settings, opt.chunk_frames, cam_dir)
            starts = list(range(0, max(n_frames, 1), seg))
            for i, a in enumerate(starts):
                b = None if i == len(starts) - 1 else starts[i + 1]
                plan.tasks.append(DetectionTask(ss.name, kind, n, n_frames, dict(
                    path=Path(vids[n]), marker_ids=ids, cam_dir=cam_dir, camera=n, settings=settings,
                    chunk_frames=opt.chunk_frames, start=a, stop=b, max_new_chunks=max_new_chunks,
                    hwaccel=opt.hwaccel)))
    return plan
