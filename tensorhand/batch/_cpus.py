"""The CPU count both batch backends default to (the cores this process may run on)."""

from __future__ import annotations

import os


def cpu_count() -> int:
    """Cores available to this process (its affinity mask where the OS has one), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)
