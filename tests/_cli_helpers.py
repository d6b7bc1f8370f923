"""Helpers of the command-line tests (the shared simulated session is the ``sim_cli`` fixture in conftest)."""

from pathlib import Path

import numpy as np


def npz_with(src: Path, dst: Path, **changes) -> Path:
    """A copy of the ``.npz`` file ``src`` at ``dst`` with some arrays replaced."""
    z = dict(np.load(src))
    z.update(changes)
    np.savez(dst, **z)
    return dst
