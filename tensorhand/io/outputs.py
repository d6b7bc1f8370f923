"""Output files of the engine: ``angles.parquet``, ``angles.csv``, ``selection.json``.

``angles.*`` hold one row per (frame, joint, dof, method):

============  ======================================================
column        meaning
============  ======================================================
frame         session frame index
time_s        frame / fps
joint         ``thumb_TMCJ``, ``index_PIPJ``, …, ``wrist``
dof           ``flex_ext``, ``rad_uln``, ``self_rot``
method        ``pos``, ``orient_x``, ``orient_mat``, ``fused``
variant       ``paper``/``projected`` (vector methods),
              ``mean``/``rotavg``/``median`` (orient_mat), ``gn`` (fused)
angle_deg     degrees, flexion and radial deviation positive; relative to
              the resting pose unless run with ``--zero absolute``; NaN
              where not measurable
n_cameras     cameras behind the value (orient_mat: cameras seeing both
              markers; vector methods: fewest cameras of any marker used;
              fused: the fewer of the two segments' contributing
              registered cameras)
============  ======================================================

``selection.json`` is the selection report (counts per stage, undecided
(camera, marker, frame range) runs, zero frames, warnings).

Output sets and the lock
------------------------

A run's final files are one set (``angles.*``, ``selection.json`` for
``angles``; those plus ``rig*.json``, ``board*.json``, ``*detections.npz``,
``sync.json``, ``plots/``, ``process_report.json`` for ``process``), written by
:func:`output_dir` as a unit:

1. every file is written into a staging folder inside the output folder
   (``DIR/.tensorhand-staging/``), then flushed to disk;
2. only when all of them succeeded, a journal ``DIR/.tensorhand-commit.json``
   (the list of entries to install and the command's other entries to
   remove) is written atomically: the commit point;
3. entry by entry, the old one (if any) is moved into
   ``DIR/.tensorhand-previous/`` and the staged one renamed into place;
   renames need no disk space and take microseconds;
4. the journal is deleted, then the previous set and the staging folder.

A crash or full disk before step 2 leaves the old set untouched (the staging
folder is removed by the next run); a crash during step 3 leaves the journal,
and the next run on ``DIR`` (:func:`recover`, called when the lock is taken)
completes the renames before doing anything else, so ``DIR`` holds either the
old set or the new one, never a mix of the two. Entries a command does not
manage (``DIR/work/`` of the resumable detection, ``DIR/intrinsics/``, the
user's own files) are never touched; an entry of the command's set that the
new run does not write (e.g. ``board_detections.npz`` of a run without board
videos) is moved out with the old set.

A lock file ``DIR/.tensorhand.lock`` (``flock``, released by the kernel when
the process dies, SIGKILL included) refuses a second concurrent run on the
same ``DIR``, naming the other process (pid, host, start time, command); a
lock file left by a dead process is taken over with a note
(:class:`~tensorhand.io.output_lock.OutputLock`, re-exported here).
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import shutil
from pathlib import Path
from typing import Any, Iterator, Sequence

import pandas as pd

from ..errors import InputError
from ._atomic import atomic_path, write_text_atomic
from .output_lock import LOCK, OutputLock  # noqa: F401  (re-exported: LOCK names the lock file)

__all__ = ["write_angles", "write_json", "write_outputs", "OutputSet", "output_dir", "recover", "OutputLock",
           "describe_os_error", "ANGLES_FILES", "PROCESS_FILES"]

#: The entries ``tensorhand angles`` writes (its output set).
ANGLES_FILES = ("angles.parquet", "angles.csv", "selection.json")
#: The entries ``tensorhand process`` writes (its output set).
PROCESS_FILES = ANGLES_FILES + ("rig.json", "rig_closed_form.json", "board.json", "board_report.json",
                                "board_detections.npz", "detections.npz", "sync.json", "plots",
                                "process_report.json", "report.html", "export")

STAGING = ".tensorhand-staging"
PREVIOUS = ".tensorhand-previous"
JOURNAL = ".tensorhand-commit.json"


def write_angles(out_dir: str | os.PathLike, df: pd.DataFrame, csv: bool = True) -> list[Path]:
    """Write ``angles.parquet`` (and ``angles.csv``) atomically."""
    out = Path(out_dir)
    paths = [out / "angles.parquet"]
    with atomic_path(paths[0]) as tmp:
        df.to_parquet(tmp, index=False)
    if csv:
        paths.append(out / "angles.csv")
        with atomic_path(paths[1]) as tmp:
            df.to_csv(tmp, index=False, float_format="%.6g")
    return paths


def _clean(o: Any) -> Any:
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    return o


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write JSON atomically (NaN → null)."""
    write_text_atomic(path, json.dumps(_clean(obj), indent=2) + "\n")
    return Path(path)


def write_outputs(out_dir: str | os.PathLike, result: Any, csv: bool = True) -> list[Path]:
    """Write an :class:`~tensorhand.engine.EngineResult`'s files into ``out_dir``."""
    paths = write_angles(out_dir, result.angles, csv=csv)
    paths.append(write_json(Path(out_dir) / "selection.json", result.selection_report))
    return paths


def _fsync_tree(path: Path) -> None:
    """Flush every file under ``path`` (and the folders) to disk, so the journal never precedes the data."""
    for p in [path, *path.rglob("*")]:
        try:
            fd = os.open(p, os.O_RDONLY)
        except OSError:  # pragma: no cover - e.g. folders on platforms that cannot open them
            continue
        try:
            os.fsync(fd)
        except OSError:  # pragma: no cover - some file systems refuse fsync on folders
            pass
        finally:
            os.close(fd)


def _apply(out: Path, journal: dict) -> None:
    """Steps 3–4 of the commit (idempotent: a rerun after a crash half-way finishes it)."""
    staging, previous = out / journal["staging"], out / journal["previous"]
    previous.mkdir(exist_ok=True)
    for name in journal["install"] + journal["remove"]:
        dst = out / name
        staged = staging / name
        if name in journal["remove"] or staged.exists() or staged.is_symlink():
            if dst.exists() or dst.is_symlink():
                old = previous / name
                if old.is_dir() and not old.is_symlink():
                    shutil.rmtree(old)
                os.replace(dst, old)
        if name in journal["install"] and (staged.exists() or staged.is_symlink()):
            os.replace(staged, dst)
    (out / JOURNAL).unlink(missing_ok=True)
    shutil.rmtree(previous, ignore_errors=True)
    shutil.rmtree(staging, ignore_errors=True)


def recover(out_dir: str | os.PathLike) -> str | None:
    """Finish a commit a crash interrupted (journal present) or drop a staging folder left before one.

    Call with the lock held. Returns a note saying what was done, or None.
    """
    out = Path(out_dir)
    j = out / JOURNAL
    if j.exists():
        try:
            journal = json.loads(j.read_text())
            names = journal["install"], journal["remove"], journal["staging"], journal["previous"]
        except (ValueError, KeyError, TypeError):
            journal = None
        if journal is not None and all(isinstance(n, list) for n in names[:2]):
            _apply(out, journal)
            return f"{out}: completed the output set an interrupted run had committed ({j.name})"
        j.unlink()
    left = [p for p in (out / STAGING, out / PREVIOUS) if p.exists()]
    for p in left:
        shutil.rmtree(p, ignore_errors=True)
    return f"{out}: removed the unfinished output files of an interrupted run" if left else None


class OutputSet:
    """The files of one run, staged in ``DIR/.tensorhand-staging/`` and committed as a unit (module doc).

    Writers write into :attr:`staging` (``path(name)``); :meth:`commit` installs
    them. ``manages`` is the command's set: its entries the run did not write
    are moved out at commit time.
    """

    def __init__(self, out_dir: str | os.PathLike, manages: Sequence[str]):
        self.out = Path(out_dir)
        self.manages = tuple(manages)
        self.staging = self.out / STAGING
        if self.staging.exists():
            shutil.rmtree(self.staging)
        self.staging.mkdir()
        self.committed = False

    def path(self, name: str) -> Path:
        """Where to write the entry ``name`` (a file or folder directly under DIR)."""
        if "/" in name.strip("/") or name not in self.manages:
            raise ValueError(f"{name!r} is not an entry of this output set {self.manages}")
        return self.staging / name

    def final(self, p: str | os.PathLike) -> Path:
        """The path a staged path will have once committed."""
        p = Path(p)
        try:
            return self.out / p.relative_to(self.staging)
        except ValueError:
            return p

    def commit(self) -> list[Path]:
        """Install the staged entries (and move out the set's entries not written); returns the final paths."""
        names = sorted(p.name for p in self.staging.iterdir() if not p.name.startswith("."))
        _fsync_tree(self.staging)
        journal = {"staging": STAGING, "previous": PREVIOUS, "install": names,
                   "remove": [n for n in self.manages if n not in names]}
        write_text_atomic(self.out / JOURNAL, json.dumps(journal, indent=1) + "\n")
        _apply(self.out, journal)
        self.committed = True
        return [self.out / n for n in names]

    def discard(self) -> None:
        """Drop the staged files (not once the journal is written: :func:`recover` completes that commit)."""
        if not self.committed and not (self.out / JOURNAL).exists():
            shutil.rmtree(self.staging, ignore_errors=True)


def _writable_dir(out: Path) -> None:
    """Create ``out`` if needed; InputError naming it when it is not a writable folder."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise InputError(f"--out {out}: exists and is not a folder") from None
    except OSError as e:
        raise InputError(f"--out {out}: cannot create the output folder ({e.strerror or e})") from None
    if not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")


@contextlib.contextmanager
def output_dir(out_dir: str | os.PathLike, command: str, manages: Sequence[str]) -> Iterator[OutputSet]:
    """Lock ``out_dir``, finish or clean up an interrupted run, and stage this run's files.

    The caller writes into ``OutputSet.path(name)`` and calls ``commit()``
    when everything succeeded; leaving the block without a commit (an error, a
    failed outcome check) drops the staged files and keeps the old set. The
    lock's and the recovery's notes are in ``OutputSet.notes``.

    Raises:
        InputError: ``out_dir`` is not a writable folder, or another run holds its lock.
    """
    out = Path(out_dir)
    _writable_dir(out)
    lock = OutputLock(out, command)
    try:
        lock.acquire()
    except OSError as e:
        raise InputError(f"--out {out}: cannot write into the output folder ({e.strerror or e})") from None
    try:
        notes = [n for n in (lock.note, recover(out)) if n]
        try:
            oset = OutputSet(out, manages)
        except OSError as e:
            raise InputError(f"--out {out}: cannot write into the output folder ({e.strerror or e})") from None
        oset.notes = notes
        try:
            yield oset
        finally:
            oset.discard()
    finally:
        lock.release()


def describe_os_error(e: OSError, what: str) -> str:
    """A one-line message for an OSError while writing ``what`` (full disk, read-only, permissions)."""
    reason = {errno.ENOSPC: "no space left on the device", errno.EDQUOT: "disk quota exceeded",
              errno.EROFS: "read-only file system", errno.EACCES: "permission denied"}.get(e.errno)
    reason = reason or e.strerror or str(e)
    return f"could not write {what}: {reason}" + (f" ({e.filename})" if getattr(e, "filename", None) else "")
