"""``DIR/.tensorhand.lock``: one run at a time per output folder.

The lock file (``flock``, released by the kernel when the process dies, SIGKILL
included) refuses a second concurrent run on the same ``DIR``, naming the other
process (pid, host, start time, command); a lock file left by a dead process is
taken over with a note. Taken by :func:`tensorhand.io.outputs.output_dir` before
it recovers an interrupted commit and stages a new output set.
"""

from __future__ import annotations

import datetime
import json
import os
import socket
from pathlib import Path

from ..errors import InputError

__all__ = ["OutputLock", "LOCK"]

LOCK = ".tensorhand.lock"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class OutputLock:
    """``DIR/.tensorhand.lock``: one run at a time per output folder (module doc).

    Raises :class:`~tensorhand.errors.InputError` from :meth:`acquire` when
    another live run holds it, naming that run.
    """

    def __init__(self, out_dir: str | os.PathLike, command: str):
        self.out = Path(out_dir)
        self.path = self.out / LOCK
        self.command = command
        self.fd: int | None = None
        self.note: str | None = None

    def _describe(self, info: dict) -> str:
        return (f"pid {info.get('pid')} on host {info.get('host')!r}, started {info.get('started')}"
                + (f": {info['command']}" if info.get("command") else ""))

    def _read(self, fd: int) -> dict:
        os.lseek(fd, 0, os.SEEK_SET)
        raw = os.read(fd, 65536)
        try:
            info = json.loads(raw.decode("utf-8")) if raw.strip() else {}
        except (UnicodeDecodeError, ValueError):
            info = {"unreadable": raw[:80].decode("utf-8", "replace")}
        return info if isinstance(info, dict) else {}

    def acquire(self) -> None:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX: an exclusive create and the pid instead
            return self._acquire_excl()
        for _ in range(10):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                info = self._read(fd)
                os.close(fd)
                raise InputError(f"--out {self.out}: another tensorhand run is writing into this folder "
                                 f"({self._describe(info)}); wait for it to finish or choose another --out "
                                 f"(lock file {self.path})") from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # the holder removed the file between our open and our flock: take the new one
                os.close(fd)
                continue
            break
        else:  # pragma: no cover - ten lost races in a row
            raise InputError(f"--out {self.out}: could not take the lock file {self.path}")
        old = self._read(fd)
        host = socket.gethostname()
        if old:
            if old.get("host") not in (None, host) and not old.get("unreadable"):
                os.close(fd)
                raise InputError(f"--out {self.out}: locked by a run on another host ({self._describe(old)}); "
                                 f"if that run is gone, delete {self.path}")
            alive = isinstance(old.get("pid"), int) and old["pid"] != os.getpid() and _pid_alive(old["pid"])
            self.note = (f"took over the lock of an earlier run that ended without releasing it "
                         f"({self._describe(old)}{', pid reused by another process' if alive else ''})")
        info = self._info()
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, (json.dumps(info) + "\n").encode())
        self.fd = fd

    def _info(self) -> dict:
        return {"pid": os.getpid(), "host": socket.gethostname(),
                "started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                "command": self.command}

    def _acquire_excl(self) -> None:
        for _ in range(10):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                fd = os.open(self.path, os.O_RDONLY)
                old = self._read(fd)
                os.close(fd)
                pid = old.get("pid")
                if old.get("host") == socket.gethostname() and isinstance(pid, int) and not _pid_alive(pid):
                    self.note = ("took over the lock of an earlier run that is no longer running "
                                 f"({self._describe(old)})")
                    self.path.unlink(missing_ok=True)
                    continue
                raise InputError(f"--out {self.out}: another tensorhand run is writing into this folder "
                                 f"({self._describe(old)}); wait for it to finish or choose another --out "
                                 f"(if it is gone, delete {self.path})") from None
            os.write(fd, (json.dumps(self._info()) + "\n").encode())
            self.fd = fd
            return
        raise InputError(f"--out {self.out}: could not take the lock file {self.path}")

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)
        finally:
            os.close(self.fd)  # closing drops the flock
            self.fd = None
