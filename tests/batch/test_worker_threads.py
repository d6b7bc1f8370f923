"""Local pool workers give torch and BLAS their share of the cores (no workers × cores threads)."""

import os

import pytest

from tensorhand.batch._cpus import cpu_count
from tensorhand.batch.backends import THREAD_VARS, LocalBackend, worker_threads


def _threads_seen() -> tuple[str | None, int]:
    import torch

    return os.environ.get("OMP_NUM_THREADS"), torch.get_num_threads()


def test_worker_threads_share_the_cores():
    assert worker_threads(1, cores=8) == 8
    assert worker_threads(3, cores=8) == 2
    assert worker_threads(16, cores=8) == 1


@pytest.mark.parametrize("user_set", [False, True])
def test_a_pool_worker_caps_torch_to_its_share_unless_the_user_set_it(monkeypatch, user_set):
    share = max(1, cpu_count() // 2)
    for v in THREAD_VARS:
        monkeypatch.delenv(v, raising=False)
    if user_set:  # a count other than the share: the user's wins
        monkeypatch.setenv("OMP_NUM_THREADS", str(share + 1))
    want = share + 1 if user_set else share
    be = LocalBackend(workers=2)
    try:
        env, torch_threads = be.submit(_threads_seen).result(timeout=120)
    finally:
        be.shutdown()
    assert env == str(want) and torch_threads == want
