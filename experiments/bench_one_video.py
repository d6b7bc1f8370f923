"""One video's decode + detect against decoding alone, on 10-second videos with ``process``'s own settings.

``experiments/bench_throughput.py`` compares every decoding and detection path on 2-second
(60-frame) videos with 32-frame chunks. A user's video is minutes long and ``process``
detects it in chunks of ``ProcessOptions().chunk_frames`` (64) frames, so that benchmark's
one-video ratio carries costs a real run spreads over thousands of frames: opening the
file and starting the decoder's frame threads, the whole-frame search that seeds the first
chunk and closes every chunk (one more per chunk of 32 than of 64), and the decoder's
pipeline filling and draining. This benchmark measures the issue's target, decode +
detect frames/s ≥ 0.8 × decode-alone frames/s, the way a user meets it: ``detect_cameras``
(what ``process`` and ``tensorhand batch`` run) with one worker and ``process``'s chunks, on
300-frame videos at the bitrates of ``bench_throughput.py``, each repeat timing decoding
alone (the faster of AUTO and SLICE threading) and then the pipeline back to back, so both
see the same machine. The ratio of each repeat, their median, and the pipeline's corners
against the rendered truth (recall, error) are reported.

Also measured here (``--process-decoder 2560x1440``): the decoder in a process of its own, handing
frames over through shared memory, against the decoder thread ``process`` uses.

Run: ``python experiments/bench_one_video.py --process-decoder 2560x1440`` (about 25 minutes on
2 cores; the 300-frame videos are rendered once into ``$TENSORHAND_RENDERS/throughput``, about
15 minutes more).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_throughput import N_MARKERS, RENDERS, _accuracy, _timed, ensure_video, write_results  # noqa: E402


def _decode_alone(path: Path, threading) -> tuple[int, float, float]:
    from tensorhand.video.media import DecodeStats, iter_gray_frames

    def run() -> int:
        st = DecodeStats()
        for _ in iter_gray_frames(path, threading=threading, stats=st):
            pass
        return st.frames

    return _timed(run)


def _pipeline(path: Path, work: Path, chunk: int) -> tuple[np.ndarray, float, float, dict]:
    from tensorhand.video.detect import DetectorSettings
    from tensorhand.video.jobs import detect_cameras

    shutil.rmtree(work, ignore_errors=True)
    tim: dict = {}
    res, wall, cpu = _timed(lambda: detect_cameras({"cam": path}, list(range(N_MARKERS)), work, DetectorSettings(),
                                                   chunk, jobs=1, show_progress=False, timings=tim))
    return res["cam"][0], wall, cpu, tim["cam"]


def _process_decoder_frames(path: Path, slots: int = 6):
    """Grey frames decoded in a spawned process, handed over through ``slots`` shared-memory frames (copied out
    on this side, as the tracker keeps frames)."""
    import multiprocessing as mp
    from multiprocessing import shared_memory

    from tensorhand.video.media import probe_video

    info = probe_video(path)
    shape = (info.height, info.width)
    ctx = mp.get_context("spawn")
    shm = shared_memory.SharedMemory(create=True, size=slots * shape[0] * shape[1])
    buf = np.ndarray((slots,) + shape, np.uint8, buffer=shm.buf)
    free_q, data_q = ctx.Queue(), ctx.Queue()
    for s in range(slots):
        free_q.put(s)
    p = ctx.Process(target=_decoder_process, args=(str(path), shm.name, shape, slots, free_q, data_q), daemon=True)
    p.start()
    try:
        while (m := data_q.get(timeout=300)) is not None:  # a decoder that died raises queue.Empty here
            idx, s = m
            img = buf[s].copy()
            free_q.put(s)
            yield idx, img
    finally:
        p.join()
        del buf
        shm.close()
        shm.unlink()


def _decoder_process(path: str, name: str, shape: tuple[int, int], slots: int, free_q, data_q) -> None:
    from multiprocessing import shared_memory

    from tensorhand.video.media import iter_gray_frames

    shm = shared_memory.SharedMemory(name=name)
    buf = np.ndarray((slots,) + shape, np.uint8, buffer=shm.buf)
    for idx, img in iter_gray_frames(path):
        s = free_q.get()
        np.copyto(buf[s], img)
        data_q.put((idx, s))
    data_q.put(None)
    del buf
    shm.close()


def _tracked(frames, chunk: int) -> tuple[int, float, float]:
    """Tracked detection (``track_frames``, in ``chunk``-frame chunks) of the consecutive ``(index, image)`` frames
    that ``frames()`` yields, decoded meanwhile."""
    import cv2

    from tensorhand.video.detect import DetectorSettings
    from tensorhand.video.tracking import track_frames

    cv2.setNumThreads(1)
    return _timed(lambda: len(track_frames((img for _, img in frames()), list(range(N_MARKERS)), DetectorSettings(),
                                           chunk)))


def bench(size: tuple[int, int], codec: str, frames: int, repeats: int, chunk: int, work: Path,
          process_decoder: bool) -> dict:
    from tensorhand.video.media import DecoderThreading, iter_gray_frames, prefetch

    path, truth, _ = ensure_video(size, frames, codec)
    row: dict = {"size": f"{size[0]}x{size[1]}", "codec": codec, "frames": frames,
                 "mbit_s": round(path.stat().st_size * 8 / (frames / 30) / 1e6, 1), "repeats": []}
    found = None
    for _ in range(repeats):
        rep: dict = {}
        for th in (DecoderThreading("AUTO", 0), DecoderThreading("SLICE", 0)):
            n, wall, cpu = _decode_alone(path, th)
            rep[f"decode_{th.label()}"] = {"fps": round(n / wall, 2), "cpu_ms_per_frame": round(cpu / n * 1e3, 1)}
        best = max(v["fps"] for k, v in rep.items() if k.startswith("decode_"))
        found, wall, cpu, tim = _pipeline(path, work, chunk)
        rep["pipeline"] = {"fps": round(frames / wall, 2), "cpu_ms_per_frame": round(cpu / frames * 1e3, 1),
                           "decode_busy_s": round(tim["decode_busy_s"], 2),
                           "detect_busy_s": round(tim["detect_busy_s"], 2), "decoder": tim["decoder"]}
        rep["ratio"] = round(rep["pipeline"]["fps"] / best, 3)
        if process_decoder:  # the same tracked detection fed by a decoder thread and by a decoder process
            for key, src in (("thread_decoder", lambda: prefetch(iter_gray_frames(path))),
                             ("process_decoder", lambda: _process_decoder_frames(path))):
                n, wall, cpu = _tracked(src, chunk)
                rep[key] = {"fps": round(n / wall, 2), "cpu_ms_per_frame": round(cpu / n * 1e3, 1),
                            "ratio": round(n / wall / best, 3)}
        row["repeats"].append(rep)
        print(json.dumps({"size": row["size"], "codec": codec, **rep}), flush=True)
    row["median_ratio"] = round(statistics.median(r["ratio"] for r in row["repeats"]), 3)
    if process_decoder:
        for key in ("thread_decoder", "process_decoder"):
            row[f"median_ratio_{key}"] = round(statistics.median(r[key]["ratio"] for r in row["repeats"]), 3)
    row["accuracy"] = _accuracy(found, truth)
    return row


def _md(res: dict) -> str:
    L = ["# One video: decode + detect against decoding alone (10-second videos, `process`'s chunks)\n",
         f"Command: `{res['command']}`  \ngit HEAD: `{res['git_head']}`  \nMachine: {res['machine']}  \n"
         f"Load: {res['load']}  \nChunks: {res['chunk_frames']} frames (`ProcessOptions().chunk_frames`); "
         f"{res['rows'][0]['frames'] if res['rows'] else 0} frames a video; each repeat times decoding alone "
         "(AUTO and SLICE threading, FFmpeg's thread count) and then `detect_cameras` with one worker, back to "
         "back. Ratio = pipeline frames/s / the faster decode-alone frames/s of the same repeat.\n",
         "| video | Mbit/s | decode alone, frames/s (AUTO / SLICE) | decode + detect, frames/s | ratio per repeat "
         "| median ratio | recall | corner err mean / p95 (px) |",
         "| --- | ---: | --- | --- | --- | ---: | ---: | --- |"]
    for r in res["rows"]:
        reps = r["repeats"]
        dec = ", ".join(f"{x['decode_AUTO/auto']['fps']} / {x['decode_SLICE/auto']['fps']}" for x in reps)
        pip = ", ".join(str(x["pipeline"]["fps"]) for x in reps)
        rat = ", ".join(str(x["ratio"]) for x in reps)
        a = r["accuracy"]
        L.append(f"| {r['size']} {r['codec']} | {r['mbit_s']} | {dec} | {pip} | {rat} | **{r['median_ratio']}** | "
                 f"{a['recall']} | {a['corner_err_mean_px']} / {a['corner_err_p95_px']} |")
    if any("median_ratio_process_decoder" in r for r in res["rows"]):
        L += ["", "Decoder thread vs decoder process (the same tracked detection; frames through 6 shared-memory "
              "slots, copied out; the process's start-up included):", "",
              "| video | thread: ratio per repeat (CPU ms/frame) | process: ratio per repeat (CPU ms/frame) |",
              "| --- | --- | --- |"]
        for r in (r for r in res["rows"] if "median_ratio_process_decoder" in r):
            t = ", ".join(f"{x['thread_decoder']['ratio']} ({x['thread_decoder']['cpu_ms_per_frame']})"
                          for x in r["repeats"])
            p = ", ".join(f"{x['process_decoder']['ratio']} ({x['process_decoder']['cpu_ms_per_frame']})"
                          for x in r["repeats"])
            L.append(f"| {r['size']} {r['codec']} | {t} | {p} |")
    L.append(f"\nTotal {res['total_s']} s.")
    return "\n".join(L) + "\n"


def main() -> None:
    import platform

    from tensorhand.pipeline.options import ProcessOptions

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="2560x1440,5120x2880")
    ap.add_argument("--codecs", default="h264,hevc")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--process-decoder", default="", metavar="SIZES",
                    help="at these sizes (e.g. 2560x1440), also compare a decoder thread with a decoder process "
                         "feeding the same detection")
    ap.add_argument("--out", default="experiments/results/bench_one_video")
    a = ap.parse_args()
    root = Path(__file__).resolve().parents[1]
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True,
                          text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--", "tensorhand", "experiments/bench_one_video.py",
                            "experiments/bench_throughput.py"], cwd=root, capture_output=True, text=True).stdout.strip()
    chunk = ProcessOptions().chunk_frames
    res = {"command": "python experiments/bench_one_video.py " + " ".join(sys.argv[1:]),
           "git_head": head + (" (working tree differs)" if dirty else ""),
           "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
           "load": "load average {:.1f} / {:.1f} / {:.1f} at the start".format(*os.getloadavg()),
           "chunk_frames": chunk, "rows": []}
    t0 = time.perf_counter()
    for sz in a.sizes.split(","):
        w, h = (int(x) for x in sz.split("x"))
        for codec in a.codecs.split(","):
            res["rows"].append(bench((w, h), codec, a.frames, a.repeats, chunk, RENDERS / "work_one_video",
                                     sz in a.process_decoder.split(",")))
    write_results(res, root / a.out, t0, _md)


if __name__ == "__main__":
    main()
