"""The Ray backend of ``tensorhand batch``: the study's tasks on a local or remote Ray cluster.

:class:`RayBackend` runs the same module-level task functions as
:class:`~tensorhand.batch.backends.LocalBackend` (detection chunks, per-session
engine runs) as Ray tasks of one CPU each, and hands back ordinary
:class:`concurrent.futures.Future` objects, so the study runner drives both
backends with one loop and their results are the same.

Convention: tasks receive *paths*, never video bytes or result arrays: every
node must see the videos and the study's output folder at the same path
(shared storage: NFS, a cluster file system, a mounted bucket). Each task
writes its outputs there and returns only a small summary. Every node also
needs the same tensorhand (and Ray) version installed in its Python.

Ray is an optional extra (``pip install tensorhand[ray]``); this module
imports it when a backend is made, not at import time.
"""

from __future__ import annotations

import concurrent.futures
import logging
import socket
import threading
from collections import deque
from typing import Any, Callable, TypeVar

from ..errors import InputError
from ._cpus import cpu_count as _cpu_count

R = TypeVar("R")

#: Object store of a local Ray instance (bytes): tasks pass paths and small summaries only.
OBJECT_STORE_BYTES = 256 * 1024 ** 2


def _import_ray():
    try:
        import ray
    except ImportError:
        raise InputError("option --backend ray: Ray is not installed; pip install tensorhand[ray]") from None
    return ray


def _check_reachable(address: str, timeout_s: float = 10.0) -> None:
    """Raises InputError unless ``HOST:PORT`` (or ``ray://HOST:PORT``) accepts a TCP connection.

    Ray itself keeps retrying an unreachable head node for minutes; ``auto``
    and other forms are left to Ray.
    """
    rest = address.split("://", 1)[1] if "://" in address else address
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit() or not host:
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise InputError(f"option --address {address}: no Ray head node answers there ({e}); "
                         "start one with `ray start --head` or give its HOST:PORT") from None


def _call(fn: Callable[..., R], args: tuple) -> R:
    """Runs in a Ray worker: the task function on its arguments."""
    return fn(*args)


def _unwrap(exc: BaseException) -> BaseException:
    """The task's own exception from Ray's wrapper (``RayTaskError`` → its cause, same type and message).

    The worker's traceback is kept as a note on the exception (shown with
    tracebacks; ``str(exc)`` is unchanged). Ray's own failures (a worker or
    node lost, a task cancelled) are returned as they are.
    """
    from ray.exceptions import RayTaskError

    if isinstance(exc, RayTaskError):
        cause = getattr(exc, "cause", None)
        if isinstance(cause, BaseException):
            if hasattr(cause, "add_note"):  # Python >= 3.11
                cause.add_note(str(exc))  # Ray's text: the worker and its traceback
            return cause
    return exc


class RayBackend:
    """Study tasks as Ray tasks (``num_cpus=1`` each), at most ``workers`` running at once.

    Args:
        workers: tasks run at once. A local instance gets that many CPUs
            (``None``: this machine's CPU count); on a cluster ``None`` means
            all its CPUs (``ray.cluster_resources()["CPU"]`` when connecting).
        address: a Ray cluster to connect to (``auto``, ``HOST:6379`` of a
            running head node, or ``ray://HOST:10001`` for Ray Client); ``None``
            starts a local Ray instance (no dashboard, a 256 MB object store),
            shut down again by :meth:`shutdown`.

    If Ray is already initialised in this process (by the caller), that
    instance is used and :meth:`shutdown` leaves it running.
    """

    name = "ray"

    def __init__(self, workers: int | None = None, address: str | None = None) -> None:
        ray = _import_ray()
        if workers is not None and int(workers) < 1:
            raise InputError(f"option --workers: expected a positive integer, got {workers}")
        self._ray = ray
        self._owns = False
        if not ray.is_initialized():
            kw: dict[str, Any] = dict(log_to_driver=True)
            if address is None:  # Ray's own start-up messages off; the tasks' warnings still shown
                kw.update(logging_level=logging.ERROR)
                n = int(workers) if workers is not None else _cpu_count()
                # "local": a new instance even where `ray start` left a cluster address behind
                kw.update(address="local", num_cpus=n, include_dashboard=False,
                          object_store_memory=OBJECT_STORE_BYTES)
            else:
                _check_reachable(address)
                kw.update(address=address, logging_level=logging.WARNING)
            from ray.exceptions import AuthenticationError

            try:
                ray.init(**kw)
            except (ConnectionError, ValueError, RuntimeError, TimeoutError, AuthenticationError) as e:
                where = f"--address {address}" if address is not None else "a local Ray instance"
                raise InputError(f"option --backend ray: could not start or reach {where}: {e}") from None
            self._owns = True
        if workers is not None:
            self.workers = int(workers)
        else:
            self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        self._remote = ray.remote(num_cpus=1)(_call)
        self._cond = threading.Condition()
        self._queue: deque = deque()  # (future, fn, args) not yet handed to Ray
        self._running: dict[concurrent.futures.Future, Any] = {}  # future -> ObjectRef
        self._closed = False
        self._dispatcher = threading.Thread(target=self._dispatch, name="tensorhand-ray-dispatch", daemon=True)
        self._dispatcher.start()

    def submit(self, fn: Callable[..., R], *args: Any) -> "concurrent.futures.Future[R]":
        """Queues ``fn(*args)``; it goes to Ray as soon as fewer than ``workers`` tasks run."""
        fut: concurrent.futures.Future = concurrent.futures.Future()
        with self._cond:
            if self._closed:
                raise RuntimeError("RayBackend.submit after shutdown")
            self._queue.append((fut, fn, args))
            self._cond.notify_all()
        return fut

    def _dispatch(self) -> None:
        # One thread hands tasks to Ray (never from Ray's completion callbacks).
        while True:
            with self._cond:
                while not self._closed and (not self._queue or len(self._running) >= self.workers):
                    self._cond.wait()
                if self._closed:
                    return
                fut, fn, args = self._queue.popleft()
                if not fut.set_running_or_notify_cancel():
                    continue
                try:
                    ref = self._remote.remote(fn, args)
                except Exception as e:  # e.g. an argument that cannot be pickled
                    fut.set_exception(e)
                    continue
                self._running[fut] = ref
            ref.future().add_done_callback(lambda rf, fut=fut: self._done(fut, rf))

    def _done(self, fut: concurrent.futures.Future, rf: concurrent.futures.Future) -> None:
        try:
            exc = rf.exception()
        except concurrent.futures.CancelledError as e:
            exc = e
        if exc is None:
            fut.set_result(rf.result())
        else:
            fut.set_exception(_unwrap(exc))
        with self._cond:  # after the result is set: shutdown() returns with every future done
            self._running.pop(fut, None)
            self._cond.notify_all()

    def shutdown(self) -> None:
        """Cancels queued tasks, waits for running ones, then stops the Ray instance if this backend started it.

        Connected to a cluster, stopping means disconnecting this driver; the
        cluster keeps running.
        """
        with self._cond:
            if self._closed:
                return
            while self._queue:
                self._queue.popleft()[0].cancel()
            while self._running:
                self._cond.wait()
            self._closed = True
            self._cond.notify_all()
        self._dispatcher.join()
        if self._owns and self._ray.is_initialized():
            self._ray.shutdown()
        self._owns = False
