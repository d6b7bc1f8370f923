"""Options of :func:`tensorhand.pipeline.process.process_session`."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

from ..errors import InputError
from ..problems import MAX_NAN_FRACTION
from ..video.detect import DetectorSettings
from ..video.subframe import DEFAULT_MIN_SHIFT

__all__ = ["ProcessOptions"]


@dataclass
class ProcessOptions:
    """Options of :func:`process_session`.

    Attributes:
        jobs: detection worker processes (default: CPU count).
        chunk_frames: frames per resumable detection chunk.
        allow_low_sync_confidence: accept low-confidence audio offsets.
        engine: :class:`tensorhand.engine.EngineOptions` (None = defaults).
        plots: write the PNG plots.
        progress: progress bars.
        fps_tolerance: relative frame-rate mismatch accepted between a video and the session.
        max_new_chunks: test hook: stop detection after writing this many new chunks per camera.
        detector: ArUco detector settings (the dictionary comes from the session).
        refine: run the board bundle adjustment after the closed-form rig (False:
            the closed-form rig of the paper, SPEC §4.3–§4.4).
        refine_max_steps: outer LM steps of that bundle adjustment.
        subframe: interpolate each camera's corners in time by its sub-frame offset
            remainder (False: rounded offsets only, as in the paper).
        subframe_min_shift: remainders (frames) below which a camera keeps its frames.
        allow_partial: write the outputs even when an outcome check fails (no camera
            beyond the reference registered, a method mostly NaN); the failures are
            in the report's problems with ``fatal: true``.
        max_nan_fraction: the largest fraction of NaN (joint, dof, frame) values a
            method may have before the outcome check fails.
        recalibrate_from_hand: re-estimate the extrinsics of every camera the hand-session check
            flags (:mod:`tensorhand.rigcheck`; the other cameras fixed) and rerun the engine with them;
            ``rig.json`` is then that rig. Off: flagged cameras are only reported.
        filter: ``butterworth:FC[:ORDER]`` (:func:`tensorhand.filtering.parse_filter`): zero-lag low-pass
            of the angles after estimation (``angle_filtered_deg`` added, ``angle_deg`` kept raw); None: none.
        fill_gaps: before filtering, fill interior gaps of at most this many frames (PCHIP).
        export: formats (``c3d``, ``mot``, ``trc``) written into ``DIR/export/`` (:mod:`tensorhand.export`).
        export_method: the method whose angles the exports carry.
        report: write ``DIR/report.html`` (:mod:`tensorhand.report`).
        hwaccel: decode the videos on a hardware decoder (``"cuda"``: NVDEC on an NVIDIA GPU;
            :func:`tensorhand.video.media.hwaccel_devices`); None: on the CPU. Same frames, so the
            same detections (decoding is bit-exact); a device that cannot be opened is an error.
        overrides_file: the manual-override CSV ``engine.overrides`` was read from: read
            again once the detections are known, so that its cameras, markers and
            frames are checked against them (errors name the file and line).
    """

    jobs: int | None = None
    chunk_frames: int = 64
    allow_low_sync_confidence: bool = False
    engine: Any = None
    plots: bool = True
    progress: bool = True
    fps_tolerance: float = 0.002
    max_new_chunks: int | None = None
    detector: DetectorSettings | None = None
    refine: bool = True
    refine_max_steps: int = 60
    subframe: bool = True
    subframe_min_shift: float = DEFAULT_MIN_SHIFT
    allow_partial: bool = False
    max_nan_fraction: float = MAX_NAN_FRACTION
    overrides_file: str | os.PathLike | None = None
    recalibrate_from_hand: bool = False
    filter: str | None = None
    fill_gaps: int = 0
    export: tuple[str, ...] = ()
    export_method: str = "fused"
    report: bool = True
    hwaccel: str | None = None

    def validate(self) -> None:
        """InputError naming the option for values no run can use."""
        for name, ok, want in (("jobs", self.jobs is None or self.jobs >= 1, "a positive number of processes"),
                               ("chunk_frames", self.chunk_frames >= 1, "a positive number of frames"),
                               ("refine_max_steps", self.refine_max_steps >= 1, "a positive number of steps"),
                               ("max_nan_fraction", 0 <= self.max_nan_fraction <= 1, "a fraction in [0, 1]"),
                               ("fps_tolerance", self.fps_tolerance >= 0, "a non-negative fraction"),
                               ("fill_gaps", self.fill_gaps >= 0, "a non-negative number of frames")):
            if not ok:
                raise InputError(f"process option {name}: expected {want}, got {getattr(self, name)!r}")
        if self.hwaccel is not None:
            from ..video.frames import DecoderThreading

            try:
                DecoderThreading(hwaccel=self.hwaccel)
            except InputError as e:
                raise InputError(f"process option hwaccel: {e}") from None
