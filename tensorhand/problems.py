"""Problems of a run as data, and the outcome checks that decide whether a run's result may be written.

A :class:`Problem` is one thing that went wrong (stage, camera, file, message);
``fatal`` ones make the result unusable. Commands collect them in a
:class:`Problems` log and the CLI prints each once: nothing is printed twice
(once as a Python ``UserWarning`` with a source line, once as a problem), and
no library-internal text (raw torch / numpy / JAX warnings) reaches the user or
``process_report.json`` — :meth:`Problems.capture` keeps tensorhand's own
warnings and only counts the others.

The outcome checks are pure functions over a run's results:

* :func:`check_detections` — no frame, no marker entry at all, or marker IDs
  that are none of the layout's (wrong dictionary, wrong IDs, all corners NaN);
* :func:`check_registration` — no camera beyond the reference has extrinsics
  (the board stage failed everywhere else), so Algorithm 1, ``pos``,
  ``orient_x`` and ``fused`` have nothing to work with;
* :func:`check_angles` — more than ``max_nan_fraction`` of a method's
  (joint, dof, frame) values are NaN.

Measured on normal simulated sessions (3 cameras, ``tensorhand.synth``): 10–13 %
NaN rows per method at 30 frames, 31–42 % at 300 frames (markers come and go),
hence the default threshold of 50 %.
"""

from __future__ import annotations

import contextlib
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from .errors import InputError, TensorhandError

__all__ = ["Problem", "Problems", "OutcomeError", "check_detections", "check_cameras_left", "check_registration",
           "check_angles",
           "check_zero_window", "is_own_warning", "MAX_NAN_FRACTION"]

#: Default for :func:`check_angles`: a method with more NaN (joint, dof, frame) values than this fails the run.
MAX_NAN_FRACTION = 0.5

_PACKAGE_DIR = str(Path(__file__).resolve().parent)


@dataclass(frozen=True)
class Problem:
    """One thing that went wrong in a run.

    Attributes:
        stage: where (``hand``, ``board``, ``sync-hand``, ``detect-hand``, ``engine``, ``outcome``, …).
        message: what, and what to do about it (names the camera, file, key or option).
        camera: the camera concerned, if one.
        file: the file concerned, if one.
        fatal: the run's result is unusable (an outcome check failed).
    """

    stage: str
    message: str
    camera: str | None = None
    file: str | None = None
    fatal: bool = False

    def to_dict(self) -> dict:
        return asdict(self)


class OutcomeError(TensorhandError):
    """A run whose result is empty or mostly unusable: its outputs are not written.

    Attributes:
        fatal: the failed checks (:class:`Problem` s with ``fatal=True``).
        problems: every problem of the run (the context: cameras left out, boards never seen, …).
        allow_partial_helps: whether ``--allow-partial`` would write a (partial) result; False when
            there is nothing to write (no marker detected at all).
    """

    def __init__(self, fatal: Sequence[Problem], problems: Sequence[Problem] = (), allow_partial_helps: bool = True):
        self.fatal = list(fatal)
        self.problems = list(problems) or self.fatal
        self.allow_partial_helps = allow_partial_helps
        super().__init__("; ".join(p.message for p in self.fatal))

    def __reduce__(self):
        # Pickled with its fields, not its message, so that it crosses process pools and Ray tasks
        # (the default rebuilds it from args = (message,), which this __init__ cannot take).
        return (type(self), (self.fatal, self.problems, self.allow_partial_helps))


def _library_dirs() -> tuple[str, ...]:
    import sysconfig

    paths = sysconfig.get_paths()
    return tuple(str(Path(paths[k]).resolve()) for k in ("stdlib", "platstdlib", "purelib", "platlib") if k in paths)


_LIBRARY_DIRS = _library_dirs()


def is_own_warning(w: warnings.WarningMessage) -> bool:
    """Whether a caught warning is tensorhand's own text (kept) rather than a library's (dropped).

    Own: a ``UserWarning`` attributed to a tensorhand file, or to a file outside
    the installed libraries and the standard library (a tensorhand warning whose
    ``stacklevel`` points at its caller's script), that is not a torch C++
    warning surfacing there (those carry "Triggered internally at"). Numpy's
    ``RuntimeWarning`` s (empty slices, invalid values) are the NaN propagation
    the batched maths expects, not messages for the user; deprecation notices
    are for developers.
    """
    if not issubclass(w.category, UserWarning) or issubclass(w.category, (DeprecationWarning, FutureWarning)):
        return False
    if "Triggered internally" in str(w.message):
        return False
    f = str(Path(w.filename).resolve())
    return f.startswith(_PACKAGE_DIR) or not f.startswith(_LIBRARY_DIRS)


@dataclass
class Problems:
    """The problems of one run, in the order found; ``suppressed`` counts dropped library warnings per stage."""

    items: list[Problem] = field(default_factory=list)
    suppressed: dict[str, int] = field(default_factory=dict)
    _pending: list = field(default_factory=list, repr=False)

    def add(self, stage: str, camera: str | None, message: str, file: str | None = None,
            fatal: bool = False) -> Problem:
        p = Problem(stage, message, camera, None if file is None else str(file), fatal)
        self.items.append(p)
        return p

    def extend(self, problems: Sequence[Problem]) -> None:
        self.items.extend(problems)

    @property
    def fatal(self) -> list[Problem]:
        self.flush()
        return [p for p in self.items if p.fatal]

    def as_dicts(self) -> list[dict]:
        self.flush()
        return [p.to_dict() for p in self.items]

    @contextlib.contextmanager
    def capture(self, stage: str, cameras: Sequence[str] = (), files: dict[str, str] | None = None,
                file_label: str | None = None) -> Iterator[None]:
        """Collect the warnings raised inside as problems of ``stage`` (library-internal ones only counted).

        A warning naming one of ``cameras`` (as ``'name'``) is attributed to it,
        with ``files[name]`` as its file (added to the message as ``(file_label
        FILE)`` when ``file_label`` is given). Warnings caught so far are turned
        into problems whenever the problems are read (:meth:`as_dicts`), so a
        report written inside the block has them.
        """
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            entry = [stage, tuple(cameras), dict(files or {}), file_label, caught, 0]
            self._pending.append(entry)
            try:
                yield
            finally:
                self._flush_one(entry)
                self._pending.remove(entry)

    def flush(self) -> None:
        """Turn the warnings the open :meth:`capture` blocks caught so far into problems."""
        for entry in self._pending:
            self._flush_one(entry)

    def _flush_one(self, entry: list) -> None:
        stage, cameras, files, label, caught, done = entry
        known = {(p.stage, p.message) for p in self.items}
        for w in caught[done:]:
            if not is_own_warning(w):
                self.suppressed[stage] = self.suppressed.get(stage, 0) + 1
                continue
            msg = str(w.message)
            cam = next((n for n in cameras if f"'{n}'" in msg), None)
            f = files.get(cam) if cam else None
            if label and f:
                msg = f"{msg} ({label} {f})"
            if (stage, msg) not in known:  # the same text from several chunks or calls: once
                known.add((stage, msg))
                self.add(stage, cam, msg, f)
        entry[5] = len(caught)


def check_detections(det, layout_ids: Sequence[int], source: str, hint: str | None = None,
                     screened: dict | None = None) -> list[Problem]:
    """Fatal problems of a session's detections: nothing the engine could measure.

    Args:
        det: :class:`~tensorhand.io.Detections`, corners (F, C, M, 4, 2) (screened, when ``screened`` is given).
        layout_ids: the layout's marker IDs.
        source: what to call the detections in messages (a file or "the hand videos").
        hint: the likely cause to add when no marker was detected (e.g. the session's dictionary).
        screened: what :func:`tensorhand.engine.screen_detections` dropped (``dropped_per_camera``), quoted
            when that left nothing.

    Returns:
        Empty, or one fatal :class:`Problem` (stage ``outcome``).
    """
    F, C, M = det.shape
    ids = np.asarray(det.marker_ids, np.int64)
    lay = np.asarray(list(layout_ids), np.int64)
    if F == 0 or C == 0:
        return [Problem("outcome", f"{source}: the session holds no frames (F = {F}, cameras {det.camera_names})",
                        file=source, fatal=True)]
    in_layout = np.isin(ids, lay)
    if not in_layout.any():
        return [Problem("outcome", f"{source}: none of its marker IDs {_ids(ids)} is in the layout "
                                   f"(layout IDs {_ids(lay)}); wrong layout or wrong marker IDs", file=source,
                        fatal=True)]
    vis = det.visible[:, :, in_layout]
    dropped = sum((screened or {}).get("dropped_per_camera", {}).values())
    if not vis.any() and dropped:
        return [Problem("outcome", f"{source}: every detected corner is impossible: all {dropped} entries were "
                                   "dropped (absurd values, corners far outside the image or degenerate quads; "
                                   "see tensorhand.screen), so no marker of the layout is left", file=source,
                        fatal=True)]
    if not vis.any():
        why = hint or ("every corner is NaN or was dropped as implausible; check the dictionary the markers "
                       "were detected with and the layout")
        return [Problem("outcome", f"{source}: no marker of the layout was detected in any frame of any camera "
                                   f"({', '.join(det.camera_names)}); {why}", file=source, fatal=True)]
    return []


def check_cameras_left(used: Sequence[str], configured: Sequence[str], reference: str,
                       problems: Sequence[Problem] = ()) -> list[Problem]:
    """Fatal problem when only the reference camera is left of several (the others' videos, intrinsics or
    sync failed), quoting what left each one out.

    Args:
        used: the cameras of the hand detections.
        configured: the cameras the session lists with a hand video.
        reference: the reference camera.
        problems: the run's problems so far (their messages about the cameras left out are quoted).
    """
    if list(used) != [reference] or len(configured) < 2:
        return []
    why = [p.message for p in problems if p.camera is not None and p.camera != reference]
    return [Problem("outcome", f"only the reference camera {reference!r} is left of the cameras "
                               f"{', '.join(map(repr, configured))}: no second view to select solutions or register "
                               f"markers" + (f" ({'; '.join(why)})" if why else ""), fatal=True)]


def check_registration(rig, cameras: Sequence[str], hint: str | None = None) -> list[Problem]:
    """Fatal problem when several cameras are in play but none beyond the reference has extrinsics.

    Args:
        rig: :class:`~tensorhand.io.Rig`.
        cameras: the cameras of the hand detections.
        hint: the likely cause (e.g. the board stage's inputs).
    """
    others = [n for n in cameras if n != rig.reference_camera and n in rig.cameras]
    if not others or any(rig.cameras[n].has_extrinsics for n in others):
        return []
    return [Problem("outcome", f"no camera beyond the reference {rig.reference_camera!r} is registered "
                               f"(no extrinsics for {', '.join(map(repr, others))}): Algorithm 1, pos, orient_x "
                               f"and fused cannot work and the solutions stay undecided"
                               + (f"; {hint}" if hint else ""), fatal=True)]


def check_angles(angles, max_nan_fraction: float = MAX_NAN_FRACTION, undecided_fraction: float | None = None) \
        -> list[Problem]:
    """Fatal problems for methods whose (joint, dof, frame) values are mostly NaN.

    Args:
        angles: the angles table (columns ``method``, ``variant``, ``angle_deg``; one row per
            frame, joint, dof and method).
        max_nan_fraction: the largest NaN fraction accepted per method and variant.
        undecided_fraction: the selection's undecided fraction, quoted as a likely cause.
    """
    if len(angles) == 0:
        return [Problem("outcome", "the engine produced no angle at all", fatal=True)]
    nan = angles["angle_deg"].isna().groupby([angles["method"], angles["variant"]], observed=True).mean()
    cause = (f"; {100 * undecided_fraction:.1f} % of the visible entries stayed undecided"
             if undecided_fraction else "")
    return [Problem("outcome", f"method {m} ({v}): {100 * f:.1f} % of its (joint, dof, frame) values are NaN "
                               f"(more than {100 * max_nan_fraction:g} %){cause}", fatal=True)
            for (m, v), f in nan.items() if f > max_nan_fraction]


def check_zero_window(zero, n_frames: int, source: str, approx: bool = False) -> None:
    """InputError unless a ``--zero F0:F1`` window lies in the session's frames ``0..n_frames-1`` (inclusive).

    Other zero modes (``rest``, ``first``, ``absolute``) pass. ``approx``: ``n_frames``
    is an estimate (a container's frame count, before decoding): only windows
    clearly beyond it (by more than 2 % + 2 frames) are refused.
    """
    if isinstance(zero, (tuple, list)):
        f0, f1 = int(zero[0]), int(zero[1])
        end = int(n_frames * 1.02) + 2 if approx else n_frames
        if not 0 <= f0 <= f1 < end:
            raise InputError(f"--zero {f0}:{f1}: the window must lie within the session's frames "
                             f"0..{n_frames - 1} ({source} holds {'about ' if approx else ''}{n_frames} frames)")


def _ids(ids: np.ndarray, n: int = 8) -> str:
    ids = np.unique(ids)
    s = ", ".join(str(int(i)) for i in ids[:n])
    return f"[{s}{', …' if ids.size > n else ''}]"
