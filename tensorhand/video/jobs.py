"""Detection jobs: ArUco detection on every frame of every video → ``detections.npz`` (SPEC §4.2).

Each frame goes through a :class:`~tensorhand.video.tracking.MarkerTracker`: OpenCV
searches the whole frame on keyframes and regions around the markers seen lately in
between, the corners of a found marker being those of
:func:`tensorhand.video.detect.detect_markers`; the tracker restarts on every chunk from
the whole-frame search of the frame before it, so a chunk's detections depend on its own
frames and that one only (resume and any split into frame ranges give the same result; a
range decodes from the frame before its first).

Worker processes (``ProcessPoolExecutor``) over cameras, or over frame ranges of
each camera when there are more workers than cameras; a tqdm progress bar over all
frames; resumable: each camera's results are written in chunks of
``chunk_frames`` frames to ``work_dir/<camera>/chunk_<first frame>.npz``
(atomically), next to a ``meta.json`` that fingerprints the video and the
detection settings; a rerun skips the chunks already written and a changed
video or setting starts the camera afresh. ``done.json`` marks a camera whose
video was read to the end. The final ``detections.npz`` is written atomically.

Within each worker a decoder thread (:func:`~tensorhand.video.media.prefetch`) decodes
ahead into a small bounded queue while the worker's thread detects (PyAV and OpenCV
release the GIL); grey frames are the luma plane (:func:`~tensorhand.video.media.luma_frame`,
bit-identical to swscale's grey for 8-bit video). Every task reports its frames and the
busy seconds of decoding and of detection (:func:`throughput_summary`: the
``throughput`` of ``process_report.json``).

Why one module: the work folder's contract (fingerprint in ``meta.json``, chunk files,
``done.json``, messages) is written by the range runner and read by the planner, the
resume logic and the assembly; ``process``, ``tensorhand batch`` (:func:`run_detection_task`)
and the tests rely on all of them agreeing, so they change together here.

Convention: session frame k of camera j is camera frame ``k + offset_j``
(SPEC §4.1); ``corners`` are raw (distorted) pixels in ArUco order TL, TR, BR,
BL, NaN where a marker was not detected.
"""

from __future__ import annotations

import hashlib
import json
import os
import queue as queue_mod
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from ..errors import InputError
from ..io._atomic import atomic_path, write_text_atomic
from .detect import DetectorSettings, make_detector
from .tracking import MarkerTracker
from .media import DecodeStats, DecoderThreading, iter_gray_frames, prefetch, probe_decoder_threading, probe_video

__all__ = ["detect_video", "detect_cameras", "assemble_detections", "DetectionInterrupted", "die_with_parent",
           "throughput_summary"]


class DetectionInterrupted(RuntimeError):
    """Raised by the ``max_new_chunks`` test hook after writing that many chunks (simulated crash)."""


def _fingerprint(path: Path, marker_ids: Sequence[int], settings: DetectorSettings, chunk_frames: int) -> dict:
    st = path.stat()
    h = hashlib.sha1()
    with open(path, "rb") as f:
        h.update(f.read(1 << 20))
    return {"video": str(path.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns, "head_sha1": h.hexdigest(),
            "marker_ids": [int(m) for m in marker_ids], "settings": settings.to_dict(), "chunk_frames": chunk_frames,
            "version": 1}


def _chunk_path(cam_dir: Path, start: int) -> Path:
    return cam_dir / f"chunk_{start:08d}.npz"


def _done_chunks(cam_dir: Path) -> dict[int, Path]:
    out = {}
    for p in cam_dir.glob("chunk_*.npz"):
        try:
            out[int(p.stem.split("_")[1])] = p
        except (IndexError, ValueError):
            continue
    return out


def _prepare_dir(path: Path, marker_ids: Sequence[int], settings: DetectorSettings, chunk_frames: int,
                 cam_dir: Path) -> None:
    """Create the camera's work folder; wipe partial results made from another video or setting."""
    cam_dir.mkdir(parents=True, exist_ok=True)
    fp = _fingerprint(path, marker_ids, settings, chunk_frames)
    meta_p = cam_dir / "meta.json"
    if meta_p.exists():
        try:
            old = json.loads(meta_p.read_text())
        except json.JSONDecodeError:
            old = None
        if old == fp:
            return
        for p in list(cam_dir.glob("chunk_*.npz")) + list(cam_dir.glob("messages_*.json")):
            p.unlink()
        (cam_dir / "done.json").unlink(missing_ok=True)
    write_text_atomic(meta_p, json.dumps(fp, indent=1))


def _detect_range(
    path: Path, marker_ids: Sequence[int], cam_dir: Path, camera: str, settings: DetectorSettings,
    chunk_frames: int, start: int = 0, stop: int | None = None, progress=None, max_new_chunks: int | None = None,
    fps: float | None = None, decoder: DecoderThreading | str | None = None, overlap: bool = True,
    luma: str = "exact",
) -> dict:
    """Detect the chunks starting in [start, stop) that are not written yet (stop None = to the end).

    The range that runs to the end of the video writes ``done.json`` with the frame count.
    With ``overlap`` (default) a decoder thread (:func:`~tensorhand.video.media.prefetch`)
    decodes ahead while this thread detects.

    Args:
        decoder: decoder threading; ``"probe"`` times the candidates on this video first
            (:func:`~tensorhand.video.media.probe_decoder_threading`); None: ``DecoderThreading()``.
        overlap: decode in a background thread (False: decode and detect in turn).
        luma: grey-frame mode (:func:`~tensorhand.video.media.luma_frame`).

    Returns:
        Timings of this call: ``frames`` (frames detected now), ``decode_busy_s``,
        ``detect_busy_s``, ``wall_s``, ``decoder`` (threading label), ``pix_fmt``, ``luma``.
    """
    t_start = time.perf_counter()
    timing = {"frames": 0, "decode_busy_s": 0.0, "detect_busy_s": 0.0, "wall_s": 0.0, "decoder": None,
              "pix_fmt": None, "luma": None}
    M = len(marker_ids)
    done = _done_chunks(cam_dir)
    if stop is None and (cam_dir / "done.json").exists():
        return timing
    first = start
    while first in done and (stop is None or first < stop):
        first += chunk_frames
    if progress is not None and first > start:
        progress(first - start)
    if stop is not None and first >= stop:
        return timing
    if decoder == "probe":
        decoder, _ = probe_decoder_threading(path, camera)
    elif isinstance(decoder, str):
        raise InputError(f"decoder {decoder!r}: expected a DecoderThreading or 'probe'")
    detector = make_detector(settings)
    tracker = MarkerTracker(detector, marker_ids, settings)
    messages: list[str] = []
    buf: list[tuple[int, np.ndarray]] = []
    new_chunks = 0
    cur = first

    def flush(c0: int, items: list[tuple[int, np.ndarray]]) -> None:
        n = max(i for i, _ in items) - c0 + 1 if items else 0
        arr = np.full((n, M, 4, 2), np.nan, np.float32)
        for i, c in items:
            arr[i - c0] = c
        with atomic_path(_chunk_path(cam_dir, c0), suffix=".npz") as tmp:  # np.savez wants the .npz suffix
            np.savez(tmp, corners=arr, first=np.int64(c0))

    n_seen = first
    stats = DecodeStats()
    # from the frame before ``first``: the tracker's prior for the first chunk (MarkerTracker.seed)
    frames = iter_gray_frames(path, camera, start_frame=max(first - 1, 0), fps=fps, on_error=messages,
                              threading=decoder, luma=luma, stats=stats)
    frames = prefetch(frames) if overlap else frames
    det_s = 0.0
    prev: tuple[int, np.ndarray] | None = None  # the last frame before the current one
    try:
        for idx, img in frames:
            if idx < first:
                prev = (idx, img)
                continue
            while idx >= cur + chunk_frames:  # chunk complete
                if stop is not None and cur >= stop:
                    break  # the chunks from ``stop`` on belong to the next range
                if cur not in done:
                    t = time.perf_counter()
                    tracker.end_chunk()  # the closing keyframe and the last edge fits: detection time too
                    det_s += time.perf_counter() - t
                    flush(cur, buf)
                    new_chunks += 1
                    if max_new_chunks is not None and new_chunks >= max_new_chunks:
                        raise DetectionInterrupted(f"{camera}: stopped after {new_chunks} chunk(s) (test hook)")
                buf = []
                cur += chunk_frames
            if stop is not None and cur >= stop:
                break
            if cur in done:
                prev = (idx, img)
                if progress is not None:
                    progress(1)
                continue
            t = time.perf_counter()
            if tracker.last_key is None and prev is not None:  # a chunk's first frame: prior from the one before
                tracker.seed(prev[1], prev[0])
            buf.append((idx, tracker.detect(img, idx)))
            prev = (idx, img)
            det_s += time.perf_counter() - t
            timing["frames"] += 1
            n_seen = idx + 1
            if progress is not None:
                progress(1)
        else:  # the video ended inside this range
            if buf and cur not in done:
                t = time.perf_counter()
                tracker.end_chunk()
                det_s += time.perf_counter() - t
                flush(cur, buf)
            if stop is None:
                write_text_atomic(cam_dir / "done.json", json.dumps({"n_frames": int(n_seen)}))
    finally:
        close = getattr(frames, "close", None)
        if close is not None:
            close()  # stops the decoder thread (and closes the file) before the stats are read
    if messages:
        write_text_atomic(cam_dir / f"messages_{start:08d}.json", json.dumps(messages))
    timing.update(decode_busy_s=stats.busy_s, detect_busy_s=det_s, wall_s=time.perf_counter() - t_start,
                  decoder=stats.threading.label() if stats.threading else None, pix_fmt=stats.pix_fmt,
                  luma=stats.luma)
    return timing


def _collect(path: Path, marker_ids: Sequence[int], cam_dir: Path, camera: str, n_listed: int) \
        -> tuple[np.ndarray, list[str]]:
    """Assemble a finished camera's chunks into (F_cam, M, 4, 2)."""
    M = len(marker_ids)
    messages: list[str] = []
    for p in sorted(cam_dir.glob("messages_*.json")):
        messages += json.loads(p.read_text())
    chunks = {}
    for first, p in sorted(_done_chunks(cam_dir).items()):
        with np.load(p) as z:
            chunks[first] = z["corners"]
    n_total = max([first + a.shape[0] for first, a in chunks.items()], default=0)
    out = np.full((n_total, M, 4, 2), np.nan, np.float32)
    for first, arr in chunks.items():
        out[first:first + arr.shape[0]] = arr
    if n_total < n_listed - 1:
        messages.append(f"camera {camera!r} ({path}): decoded {n_total} of {n_listed} frames the container lists")
    return out, messages


def detect_video(
    path: str | os.PathLike,
    marker_ids: Sequence[int],
    work_dir: str | os.PathLike,
    camera: str = "cam",
    settings: DetectorSettings = DetectorSettings(),
    chunk_frames: int = 64,
    progress=None,
    max_new_chunks: int | None = None,
    fps: float | None = None,
) -> tuple[np.ndarray, list[str]]:
    """Detect markers in every frame of one video, resumably.

    Args:
        path: the video.
        marker_ids: the M IDs to look for.
        work_dir: this camera's folder for partial results (created).
        camera: name used in messages.
        settings: detector settings.
        chunk_frames: frames per partial-result file.
        progress: optional callable ``progress(n_frames_done)`` (called with increments).
        max_new_chunks: test hook: raise :class:`DetectionInterrupted` after writing this
            many new chunks (simulates a crash half-way).
        fps: frame rate for timestamp → index (default: the stream's).

    Returns:
        ``(corners, messages)``: float32 (F_cam, M, 4, 2) in camera frame order, and
        warnings about corrupt frames.
    """
    path = Path(path)
    info = probe_video(path, camera)
    cam_dir = Path(work_dir)
    _prepare_dir(path, marker_ids, settings, chunk_frames, cam_dir)
    _detect_range(path, marker_ids, cam_dir, camera, settings, chunk_frames, 0, None, progress, max_new_chunks, fps)
    return _collect(path, marker_ids, cam_dir, camera, info.n_frames)


_PROGRESS_QUEUE = None

#: Seconds between a worker's checks that its parent is still alive (the watchdog thread).
PARENT_POLL_S = 0.5


def die_with_parent(parent_pid: int, poll_s: float = PARENT_POLL_S) -> None:
    """Make the calling (worker) process end as soon as its parent ``parent_pid`` does.

    Two mechanisms, so that a ``kill -9`` of ``tensorhand process`` leaves no
    detection worker behind (nor, once the workers are gone, the multiprocessing
    resource tracker, which exits when the last holder of its pipe does):

    - Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)`` (libc via ctypes): the kernel kills
      this process when the thread that started it ends;
    - everywhere: a daemon thread that polls ``os.getppid()`` every ``poll_s`` seconds
      and calls ``os._exit`` once it changes (the process was re-parented). It also
      covers a parent that died before the ``prctl`` call.
    """
    import sys
    import threading as _threading

    if sys.platform.startswith("linux"):
        try:
            import ctypes
            import signal

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):  # no libc prctl: the watchdog alone
            pass
    if os.getppid() != parent_pid:
        os._exit(1)

    def watch() -> None:
        import time

        while True:
            time.sleep(poll_s)
            if os.getppid() != parent_pid:
                os._exit(1)

    _threading.Thread(target=watch, name="tensorhand-parent-watchdog", daemon=True).start()


def _init_worker(q, parent_pid: int | None = None) -> None:
    global _PROGRESS_QUEUE
    if parent_pid is not None:
        die_with_parent(parent_pid)
    _PROGRESS_QUEUE = q
    cv2.setNumThreads(1)


def _worker(args: dict) -> None:
    q = _PROGRESS_QUEUE

    def prog(n: int) -> None:
        if q is not None:
            q.put(n)

    return _detect_range(progress=prog, **args)


def _sum_timings(parts: list[dict]) -> dict:
    """One camera's timings from those of its tasks (frame ranges): sums; ``worker_s`` = summed wall."""
    out = {"frames": sum(p["frames"] for p in parts),
           "decode_busy_s": sum(p["decode_busy_s"] for p in parts),
           "detect_busy_s": sum(p["detect_busy_s"] for p in parts),
           "worker_s": sum(p["wall_s"] for p in parts), "tasks": len(parts)}
    for k in ("decoder", "pix_fmt", "luma"):
        vals = sorted({str(p[k]) for p in parts if p.get(k)})
        out[k] = ",".join(vals) if vals else None
    return out


def _rate(n: float, s: float) -> float | None:
    return round(n / s, 2) if s > 0 else None


def throughput_summary(timings: dict[str, dict], wall_s: float, workers: int) -> dict:
    """Frames/s of each stage from :func:`detect_cameras`' ``timings`` (the ``throughput`` of process_report.json).

    Per camera: ``decode_fps`` (frames / seconds the decoder thread was busy: decoding
    alone, as fast as it ran beside detection), ``detect_fps`` (frames / seconds in
    ``detect_markers``), ``decode_detect_fps`` (frames / the camera's worker wall seconds:
    the pipeline) and ``decode_busy_fraction`` (decoder busy / worker wall: 1 when the
    pipeline is bound by decoding). ``total``: the same over all cameras, with
    ``decode_detect_fps`` = frames / the stage's wall seconds ``wall_s``, and ``workers``
    (the worker processes asked for).
    Frames detected in an earlier (resumed) run are not counted.
    """
    cams = {}
    for n, t in timings.items():
        cams[n] = {**t, "decode_fps": _rate(t["frames"], t["decode_busy_s"]),
                   "detect_fps": _rate(t["frames"], t["detect_busy_s"]),
                   "decode_detect_fps": _rate(t["frames"], t["worker_s"]),
                   "decode_busy_fraction": _rate(t["decode_busy_s"], t["worker_s"])}
    f = sum(t["frames"] for t in timings.values())
    dec = sum(t["decode_busy_s"] for t in timings.values())
    det = sum(t["detect_busy_s"] for t in timings.values())
    wk = sum(t["worker_s"] for t in timings.values())
    total = {"frames": f, "wall_s": round(wall_s, 3), "workers": int(workers),
             "decode_fps_per_decoder": _rate(f, dec), "detect_fps_per_detector": _rate(f, det),
             "decode_detect_fps": _rate(f, wall_s), "decode_busy_fraction": _rate(dec, wk)}
    return {"cameras": cams, "total": total}


def detect_cameras(
    videos: dict[str, str | os.PathLike],
    marker_ids: Sequence[int],
    work_dir: str | os.PathLike,
    settings: DetectorSettings = DetectorSettings(),
    chunk_frames: int = 64,
    jobs: int | None = None,
    show_progress: bool = True,
    max_new_chunks: int | None = None,
    desc: str = "detect",
    decoder: DecoderThreading | str | None = None,
    timings: dict | None = None,
    hwaccel: str | None = None,
) -> dict[str, tuple[np.ndarray, list[str]]]:
    """Detect markers in several cameras' videos in parallel (one process per camera).

    Args:
        videos: camera name → video path.
        marker_ids: the M IDs to look for.
        work_dir: partial results go to ``work_dir/<camera>/``.
        jobs: worker processes (default: CPU count); 1 runs in-process. With more workers
            than cameras, each camera's video is split into frame ranges (each worker seeks
            to its range), so a 16-core machine keeps 16 detectors busy on 5 videos.
        max_new_chunks: test hook (see :func:`detect_video`).
        decoder: decoder threading of every task; ``"probe"``: each task times the candidates
            on its video (:func:`~tensorhand.video.media.probe_decoder_threading`); None
            (default): :meth:`~tensorhand.video.media.DecoderThreading.for_workers` (AUTO: FFmpeg's
            own thread count for one worker, each worker's share of the cores for several).
        timings: if given, filled with camera → ``{frames, decode_busy_s, detect_busy_s,
            worker_s, tasks, decoder, pix_fmt, luma}`` (frames detected in this call; busy
            seconds of the decoder thread and of detection; ``worker_s``: wall seconds of the
            camera's tasks, summed).
        hwaccel: hardware decoder of the default decoder rule (``"cuda"``: NVDEC;
            :class:`~tensorhand.video.media.DecoderThreading`); None: the CPU. Ignored when
            ``decoder`` is given.

    Returns:
        camera name → (float32 (F_cam, M, 4, 2) corners, messages).

    Raises:
        InputError: naming the camera and file of a video that cannot be read.
    """
    from tqdm.auto import tqdm

    work_dir = Path(work_dir)
    names = list(videos)
    infos = {n: probe_video(videos[n], n) for n in names}
    total = sum(i.n_frames for i in infos.values())
    jobs = max(1, jobs or os.cpu_count() or 1)
    ids = [int(m) for m in marker_ids]
    for n in names:  # in the parent: workers of one camera must not race on the fingerprint
        _prepare_dir(Path(videos[n]), ids, settings, chunk_frames, work_dir / n)
    # tasks: whole cameras, or frame ranges of a camera when there are more workers than cameras
    per_cam = max(1, -(-jobs // len(names))) if names else 1
    tasks = []
    for n in names:
        seg = -(-max(infos[n].n_frames, 1) // per_cam)
        seg = max(chunk_frames, -(-seg // chunk_frames) * chunk_frames)
        starts = list(range(0, max(infos[n].n_frames, 1), seg))
        for i, a in enumerate(starts):
            b = None if i == len(starts) - 1 else starts[i + 1]
            tasks.append(dict(path=Path(videos[n]), marker_ids=ids, cam_dir=work_dir / n, camera=n,
                              settings=settings, chunk_frames=chunk_frames, start=a, stop=b,
                              max_new_chunks=max_new_chunks))
    jobs = min(jobs, len(tasks))
    if decoder is None:
        decoder = DecoderThreading.for_workers(jobs, hwaccel=hwaccel)
    for t in tasks:
        t["decoder"] = decoder
    results: list[dict] = []
    bar = tqdm(total=total, desc=desc, unit="frame", disable=not show_progress, smoothing=0.1)
    try:
        if jobs == 1:
            for t in tasks:
                results.append(_detect_range(progress=bar.update, **t))
        else:
            import multiprocessing as mp

            ctx = mp.get_context("spawn")  # fork is unsafe with threaded libraries (torch, OpenCV)
            q = ctx.Queue()
            stop = threading.Event()

            def pump() -> None:
                while not stop.is_set():
                    try:
                        bar.update(q.get(timeout=0.1))
                    except queue_mod.Empty:
                        continue
                    except (EOFError, OSError, ValueError):
                        return

            th = threading.Thread(target=pump, daemon=True)
            th.start()
            try:
                with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_init_worker,
                                         initargs=(q, os.getpid())) as ex:
                    futs = [ex.submit(_worker, t) for t in tasks]
                    first_exc = None
                    for f in futs:
                        try:
                            results.append(f.result())
                        except BaseException as e:  # let the others finish; re-raise the first
                            first_exc = first_exc or e
                    if first_exc is not None:
                        raise first_exc
            finally:
                stop.set()
                th.join(timeout=2)
                while True:  # drain what is left
                    try:
                        bar.update(q.get_nowait())
                    except (queue_mod.Empty, EOFError, OSError, ValueError):
                        break
    finally:
        bar.close()
    if timings is not None:
        for n in names:
            timings[n] = _sum_timings([r for t, r in zip(tasks, results) if t["camera"] == n])
    return {n: _collect(Path(videos[n]), ids, work_dir / n, n, infos[n].n_frames) for n in names}


def assemble_detections(
    per_camera: dict[str, np.ndarray],
    camera_names: Sequence[str],
    marker_ids: Sequence[int],
    fps: float,
    offsets: dict[str, int] | None = None,
    n_frames: int | None = None,
    reference_camera: str | None = None,
) -> "Detections":  # noqa: F821
    """Align per-camera detections on the session's frame axis.

    Convention: session frame k ↔ camera frame ``k + offsets[camera]``; frames a
    camera did not record are NaN.

    Args:
        per_camera: camera → float32 (F_cam, M, 4, 2).
        camera_names: the C cameras, in output order.
        marker_ids: the M IDs.
        fps: session frame rate.
        offsets: camera → integer frame offset (default 0).
        n_frames: session length F; default: the reference camera's frame count
            (or the longest camera's span when no reference is given).
        reference_camera: camera whose frames define the session.

    Returns:
        :class:`~tensorhand.io.detections.Detections` with corners (F, C, M, 4, 2) and
        extra arrays ``frame_offsets`` (C,) and ``camera_frames`` (C,) (frames each video holds).
    """
    from ..io.detections import Detections

    offsets = {n: int(offsets.get(n, 0)) if offsets else 0 for n in camera_names}
    M = len(marker_ids)
    if n_frames is None:
        if reference_camera is not None and reference_camera in per_camera:
            n_frames = per_camera[reference_camera].shape[0] - offsets[reference_camera]
        else:
            n_frames = max(per_camera[n].shape[0] - offsets[n] for n in camera_names)
    F = max(int(n_frames), 0)
    corners = np.full((F, len(camera_names), M, 4, 2), np.nan, np.float32)
    k = np.arange(F)
    for j, n in enumerate(camera_names):
        a = per_camera[n]
        src = k + offsets[n]
        ok = (src >= 0) & (src < a.shape[0])
        corners[k[ok], j] = a[src[ok]]
    return Detections(corners=corners, marker_ids=np.asarray(marker_ids, np.int64), camera_names=list(camera_names),
                      fps=fps, extra={"frame_offsets": np.asarray([offsets[n] for n in camera_names], np.int64),
                                      "camera_frames": np.asarray([per_camera[n].shape[0] for n in camera_names],
                                                                  np.int64)})


def prepare_detection_dir(path: str | os.PathLike, marker_ids: Sequence[int], settings: DetectorSettings,
                          chunk_frames: int, cam_dir: str | os.PathLike) -> None:
    """Create one camera's work folder as :func:`detect_cameras` does (wiping results of another video or
    setting); called once per camera before its :func:`run_detection_task` ranges (``tensorhand batch``)."""
    _prepare_dir(Path(path), [int(m) for m in marker_ids], settings, chunk_frames, Path(cam_dir))


def run_detection_task(task: dict) -> int:
    """Run one frame range of one camera (the keyword arguments of a :func:`detect_cameras` task: ``path``,
    ``marker_ids``, ``cam_dir``, ``camera``, ``settings``, ``chunk_frames``, ``start``, ``stop``,
    ``max_new_chunks``) in this process; returns the frames it covered (those already done included)."""
    cv2.setNumThreads(1)
    n = [0]

    def prog(k: int) -> None:
        n[0] += k

    _detect_range(progress=prog, **task)
    return n[0]
