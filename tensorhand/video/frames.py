"""Decoded video frames as grey images: the luma plane, decoder threading, a decoder thread.

Grey frames are the decoder's luma plane (:func:`luma_frame`): for 8-bit planar or
semi-planar YUV (yuv420p, yuvj420p, nv12, …) a view of ``frame.planes[0]`` with its
line stride, mapped through the same limited→full range table that FFmpeg's swscale
applies (``to_ndarray(format="gray")``, the grey frames tensorhand used before), so the
frames are bit-identical to those at the cost of one table look-up instead of a
swscale pass. 10-bit YUV (HEVC Main 10) is scaled to 8 bits without swscale's
dithering (differs from it by at most 1 grey level); other formats go through swscale.

Decoder threading (PyAV's ``thread_type`` / ``thread_count``) and an optional hardware
decoder (PyAV's ``hwaccel``: NVDEC with ``"cuda"``) are a :class:`DecoderThreading`; they
change only the speed: decoding is bit-exact in every mode (H.264 and HEVC decoding are
exactly specified; a hardware decoder's frames are downloaded to system memory as NV12 /
P010, whose luma plane is read as for software frames). :func:`prefetch` runs a frame
iterator in a background thread (decoding overlaps detection).
:mod:`tensorhand.video.media` opens the files and iterates over them.

No torch here: detection worker processes import this module.
"""

from __future__ import annotations

import os
import queue
import threading as _threading
from dataclasses import dataclass
from functools import lru_cache
from typing import Iterator, Literal

import cv2
import numpy as np

from ..errors import InputError

__all__ = ["DecoderThreading", "DecodeStats", "luma_frame", "prefetch", "hwaccel_devices"]


def hwaccel_devices() -> list[str]:
    """The hardware decoder device types this PyAV build offers (e.g. ``cuda``, ``vaapi``, ``qsv``); whether a
    device of that type exists is known only when one is opened."""
    try:
        from av.codec.hwaccel import hwdevices_available
    except ImportError:  # PyAV before 14
        return []
    return list(hwdevices_available())


@dataclass(frozen=True)
class DecoderThreading:
    """PyAV/FFmpeg decoder threading (speed only: decoded frames are identical in every mode).

    Attributes:
        thread_type: ``"AUTO"`` (frame and slice threads where the codec has them),
            ``"FRAME"``, ``"SLICE"`` (helps only streams encoded with several slices) or ``"NONE"``.
        thread_count: decoder threads; 0 lets FFmpeg pick (the CPU count).
        hwaccel: a hardware decoder device type (:func:`hwaccel_devices`; ``"cuda"`` = NVDEC on
            an NVIDIA GPU), or None (default): decode on the CPU. No silent software fallback: a
            device that cannot be opened, or a stream it cannot decode, is an
            :class:`~tensorhand.errors.InputError` naming the file.
    """

    thread_type: str = "AUTO"
    thread_count: int = 0
    hwaccel: str | None = None

    def __post_init__(self) -> None:
        if self.thread_type not in ("AUTO", "FRAME", "SLICE", "NONE"):
            raise InputError(f"decoder thread_type {self.thread_type!r}: expected AUTO, FRAME, SLICE or NONE")
        if int(self.thread_count) < 0:
            raise InputError(f"decoder thread_count {self.thread_count}: expected >= 0 (0 = FFmpeg's choice)")
        if self.hwaccel is not None and self.hwaccel not in hwaccel_devices():
            raise InputError(f"hardware decoder {self.hwaccel!r}: this PyAV build offers "
                             f"{', '.join(hwaccel_devices()) or 'none'}")

    def apply(self, stream) -> None:
        """Set the threading of a PyAV video ``stream`` (before its first packet is decoded)."""
        stream.codec_context.thread_type = "NONE" if self.thread_type == "NONE" else self.thread_type
        stream.codec_context.thread_count = 1 if self.thread_type == "NONE" else int(self.thread_count)

    def label(self) -> str:
        return f"{self.thread_type}/{self.thread_count or 'auto'}" + (f"+{self.hwaccel}" if self.hwaccel else "")

    def open_options(self) -> dict:
        """Keyword arguments of ``av.open`` for this decoder (the hardware device, if any)."""
        if self.hwaccel is None:
            return {}
        from av.codec.hwaccel import HWAccel

        return {"hwaccel": HWAccel(device_type=self.hwaccel, allow_software_fallback=False)}

    @staticmethod
    def for_workers(workers: int, cores: int | None = None, hwaccel: str | None = None) -> "DecoderThreading":
        """The default rule: ``AUTO`` with the worker's share of the cores (at least 1 thread).

        One worker (``jobs=1``) keeps FFmpeg's own count (``thread_count=0``: one frame thread
        more than there are cores, as decoding alone uses): with the detector beside it on the
        same cores, the extra decoder thread fills the gaps the detector leaves (faster than
        ``N`` threads in every paired run measured, docs/DESIGN.md "Session 6"). ``W`` workers on ``N`` cores give each decoder ``N // W`` threads, so
        decoders and detectors together do not ask for many more threads than there are cores
        (experiments/bench_throughput.md). ``hwaccel``: the hardware decoder every worker uses
        (None: the CPU).
        """
        if int(workers) <= 1:
            return DecoderThreading("AUTO", 0, hwaccel)
        n = cores or os.cpu_count() or 1
        return DecoderThreading("AUTO", max(1, n // int(workers)), hwaccel)


@dataclass
class DecodeStats:
    """What one :func:`iter_gray_frames` call did (filled while it runs).

    Attributes:
        frames: frames yielded (frames decoded only to reach ``start_frame`` are not counted).
        decoded: frames decoded, those skipped included.
        busy_s: wall seconds spent demuxing, decoding and reading the luma plane (the time
            between a frame's request and its delivery, so not the consumer's time).
        threading: the decoder threading used.
        pix_fmt: the decoder's pixel format; ``luma``: how grey frames were read
            (``"view"``, ``"table"``, ``"scale10"``, ``"swscale"``).
    """

    frames: int = 0
    decoded: int = 0
    busy_s: float = 0.0
    threading: DecoderThreading | None = None
    pix_fmt: str = ""
    luma: str = ""


#: 8-bit YUV formats whose first plane is the luma at one byte per sample
_YUV8 = frozenset({"yuv420p", "yuvj420p", "yuv422p", "yuvj422p", "yuv444p", "yuvj444p", "yuv440p", "yuvj440p",
                   "yuv411p", "yuvj411p", "yuv410p", "nv12", "nv21", "nv16", "nv24", "nv42", "gray"})
#: 10-bit YUV formats: little-endian 16-bit luma samples, value in the low bits (shift 0) or high bits (P010)
_YUV10 = {"yuv420p10le": 0, "yuv422p10le": 0, "yuv444p10le": 0, "gray10le": 0, "p010le": 6}


@lru_cache(maxsize=4)
def _limited_to_full_table() -> np.ndarray:
    """swscale's own limited→full range luma mapping (256 entries), read off a frame holding every value."""
    import av

    y = np.arange(256, dtype=np.uint8).reshape(16, 16)
    fr = av.VideoFrame.from_ndarray(np.concatenate([y, np.full((8, 16), 128, np.uint8)]), format="yuv420p")
    fr.color_range = 1  # MPEG (limited)
    return np.ascontiguousarray(fr.to_ndarray(format="gray").reshape(256))


def _plane_view(frame, dtype) -> np.ndarray:
    p = frame.planes[0]
    item = np.dtype(dtype).itemsize
    return np.frombuffer(p, dtype).reshape(p.height, p.line_size // item)[:, :p.width]


def luma_frame(frame, mode: Literal["exact", "raw", "swscale"] = "exact") -> tuple[np.ndarray, str]:
    """The uint8 (H, W) grey image of a decoded PyAV video frame, read from its luma plane.

    Args:
        frame: ``av.VideoFrame``.
        mode: ``"exact"`` (default): the frames ``to_ndarray(format="gray")`` gives, bit for
            bit for 8-bit YUV: a view of the luma plane (full-range video: no copy) or its
            limited→full range look-up through swscale's own table; 10-bit: scaled to 8 bits
            and to full range with rounding (swscale dithers instead: ±1 grey level).
            ``"raw"``: the luma samples as they are (limited range stays 16–235; 10-bit: the
            top 8 bits), no copy for 8-bit. ``"swscale"``: ``to_ndarray(format="gray")``.

    Returns:
        ``(image, how)``: the image (may be a strided view into the frame's buffer, which it
        keeps alive) and ``"view"``, ``"table"``, ``"scale10"`` or ``"swscale"``.
    """
    name = frame.format.name
    if mode == "swscale" or (name not in _YUV8 and name not in _YUV10):
        return frame.to_ndarray(format="gray"), "swscale"
    full = name.startswith("yuvj") or name == "gray" or int(frame.color_range) == 2
    if name in _YUV8:
        y = _plane_view(frame, np.uint8)
        if mode == "raw" or full:
            return y, "view"
        return cv2.LUT(y, _limited_to_full_table()), "table"
    y16 = _plane_view(frame, "<u2")
    k = 1 << _YUV10[name]  # P010 keeps its 10 bits in the high bits
    if mode == "raw" or full:  # the top 8 bits (rounded)
        alpha, beta = 255.0 / (1023 * k), 0.0
    else:  # limited range: black 64, white 940 (of 1023)
        alpha, beta = 255.0 / (876 * k), -64 * 255.0 / 876
    # saturate_cast(round(alpha·y + beta)) in one pass (convertScaleAbs would fold negatives)
    return cv2.addWeighted(y16, alpha, y16, 0.0, beta, dtype=cv2.CV_8U), "scale10"


def prefetch(items: Iterator, maxsize: int = 4) -> Iterator:
    """Run the iterator ``items`` in a background thread, ``maxsize`` items ahead of the consumer.

    Decoding (PyAV) and detection (OpenCV) release the GIL, so a decoder thread feeding
    a bounded queue overlaps the two. Exceptions of ``items`` are re-raised in the
    consumer; when the consumer stops early (``break``, ``close()``) the producer stops
    and ``items`` is closed in its own thread.
    """
    q: queue.Queue = queue.Queue(maxsize=max(1, int(maxsize)))
    stop = _threading.Event()
    end = object()

    def put(x) -> bool:
        while not stop.is_set():
            try:
                q.put(x, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def run() -> None:
        try:
            for x in items:
                if not put((None, x)):
                    break
        except BaseException as e:  # handed to the consumer
            put((e, None))
        finally:
            close = getattr(items, "close", None)
            if close is not None:
                close()
            put((None, end))

    th = _threading.Thread(target=run, name="tensorhand-decoder", daemon=True)
    th.start()
    try:
        while True:
            err, x = q.get()
            if err is not None:
                raise err
            if x is end:
                return
            yield x
    finally:
        stop.set()
        while True:  # unblock a producer waiting on a full queue
            try:
                q.get_nowait()
            except queue.Empty:
                break
        th.join(timeout=10)
