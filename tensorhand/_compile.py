"""One mechanism for the optional ``torch.compile`` of the engine's kernels (``compile=True``)."""

from __future__ import annotations

import warnings
from typing import Any, Callable

import torch


class CompiledOrEager:
    """``torch.compile(fn)``, made on first use; if compiling fails (no C++ compiler, unsupported backend, …)
    it warns once and runs ``fallback`` (default ``fn``) from then on.

    Args:
        fn: the pure tensor function to compile.
        what: its name in the warning.
        fallback: the eager equivalent (same arguments, same results).
        **compile_kwargs: passed to ``torch.compile``.
    """

    def __init__(self, fn: Callable, what: str, fallback: Callable | None = None, **compile_kwargs: Any):
        self.fn, self.what, self.fallback, self.kwargs = fn, what, fallback or fn, compile_kwargs
        self._compiled: Callable | None = None
        self._failed = False

    def __call__(self, *args: Any) -> Any:
        if self._failed:
            return self.fallback(*args)
        if self._compiled is None:
            self._compiled = torch.compile(self.fn, **self.kwargs)
        try:
            return self._compiled(*args)
        except Exception as e:
            warnings.warn(f"torch.compile of {self.what} failed ({type(e).__name__}: {e}); using eager mode")
            self._failed = True
            return self.fallback(*args)
