import warnings

import pytest
import torch

from tensorhand._compile import CompiledOrEager


def test_falls_back_to_eager_once_with_a_warning(monkeypatch):
    def broken(*_a, **_k):
        def run(*_args):
            raise RuntimeError("no C++ compiler")
        return run

    monkeypatch.setattr(torch, "compile", broken)
    k = CompiledOrEager(lambda x: x + 1, "the test kernel", fallback=lambda x: x + 2)
    with pytest.warns(UserWarning, match="torch.compile of the test kernel failed"):
        assert k(torch.tensor(1)).item() == 3
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no second warning: the fallback is kept
        assert k(torch.tensor(1)).item() == 3


def test_uses_the_compiled_function_when_it_works(monkeypatch):
    made = []

    def fake_compile(fn, **kw):
        made.append(kw)
        return lambda *a: fn(*a) * 10

    monkeypatch.setattr(torch, "compile", fake_compile)
    k = CompiledOrEager(lambda x: x + 1, "the test kernel", dynamic=False)
    assert k(torch.tensor(1)).item() == 20 and k(torch.tensor(2)).item() == 30
    assert made == [{"dynamic": False}]  # compiled once, with the given options
