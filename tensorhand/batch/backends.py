"""Where a study's tasks run: the backend interface shared by every backend.

A backend runs module-level (picklable) functions and hands back
:class:`concurrent.futures.Future` objects, so the study runner
(:mod:`tensorhand.batch.run`) drives every backend with the same
``concurrent.futures.wait(..., FIRST_COMPLETED)`` loop.

- ``local`` (default): :class:`LocalBackend`, a ``spawn`` process pool on this
  machine (workers: the CPU count).
- ``ray``: :class:`tensorhand.batch.ray_backend.RayBackend` on a local or remote
  Ray cluster (optional extra: ``pip install tensorhand[ray]``); videos and the
  output folder must be on storage every node sees at the same path.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
from typing import Any, Callable, Protocol, TypeVar, runtime_checkable

from ._cpus import cpu_count
from ..errors import InputError

R = TypeVar("R")

BACKENDS = ("local", "ray")


@runtime_checkable
class Backend(Protocol):
    """Runs tasks somewhere; ``submit`` returns a future of the task's result.

    ``fn`` must be a module-level function (picklable by reference) and its
    arguments picklable; a task that raises sets that exception on its future.
    """

    name: str
    workers: int

    def submit(self, fn: Callable[..., R], *args: Any) -> "concurrent.futures.Future[R]": ...

    def shutdown(self) -> None: ...




#: Thread-count variables of the numerical libraries a worker may load (torch reads OMP_NUM_THREADS).
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def worker_threads(workers: int, cores: int | None = None) -> int:
    """Threads each of ``workers`` pool processes may give torch / BLAS: its share of the cores (at least 1).

    Without a cap every worker's torch would start one thread per core, ``workers × cores``
    threads competing for ``cores`` (the same rule as the decoder's
    :meth:`~tensorhand.video.media.DecoderThreading.for_workers`).
    """
    return max(1, (cores or cpu_count()) // max(1, int(workers)))


def _init_local_worker(parent_pid: int, threads: int) -> None:
    """A local worker ends with the batch that started it (a killed ``tensorhand batch`` leaves none), and
    gives torch and BLAS ``threads`` threads unless the user's environment sets one of :data:`THREAD_VARS`."""
    from ..video.jobs import die_with_parent

    die_with_parent(parent_pid)
    if any(os.environ.get(v) for v in THREAD_VARS):  # the user's choice (torch takes MKL's over OMP's)
        return
    for var in THREAD_VARS:
        os.environ[var] = str(threads)
    import sys

    if "torch" in sys.modules:  # already imported (its thread pool read the environment before this)
        sys.modules["torch"].set_num_threads(threads)


class LocalBackend:
    """A ``spawn`` :class:`~concurrent.futures.ProcessPoolExecutor` on this machine.

    ``spawn`` (not ``fork``) so that workers start clean (no copied torch
    threads or open files); a detection task imports only the torch-free
    detection path. Each worker gives torch and BLAS its share of the cores
    (:func:`worker_threads`; Ray does the same for its ``num_cpus=1`` tasks by
    setting ``OMP_NUM_THREADS=1``).
    """

    name = "local"

    def __init__(self, workers: int | None = None) -> None:
        if workers is not None and int(workers) < 1:
            raise InputError(f"option --workers: expected a positive integer, got {workers}")
        self.workers = int(workers) if workers is not None else cpu_count()
        self._pool = concurrent.futures.ProcessPoolExecutor(
            max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_local_worker, initargs=(os.getpid(), worker_threads(self.workers)))

    def submit(self, fn: Callable[..., R], *args: Any) -> "concurrent.futures.Future[R]":
        return self._pool.submit(fn, *args)

    def shutdown(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def make_backend(name: str = "local", workers: int | None = None, address: str | None = None) -> Backend:
    """The backend called ``name`` (``local`` or ``ray``) with ``workers`` workers.

    ``address`` is the Ray cluster address (``ray`` only; None starts a local
    Ray instance). Ray not installed raises :class:`InputError`.
    """
    if name == "local":
        if address is not None:
            raise InputError("option --address: only used with --backend ray")
        return LocalBackend(workers)
    if name == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise InputError("option --backend ray: Ray is not installed; pip install tensorhand[ray]") from None
        from .ray_backend import RayBackend
        return RayBackend(workers, address)
    raise InputError(f"option --backend: expected one of {', '.join(BACKENDS)}, got {name!r}")
