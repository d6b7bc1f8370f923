"""torch ↔ JAX hand-off through DLPack (zero-copy where both sides can share a buffer).

* :func:`to_jax` — ``jax.dlpack.from_dlpack(tensor)`` for a contiguous CPU/CUDA
  tensor shares its memory; fallbacks: a non-contiguous tensor, one that
  requires grad, or a dtype JAX lacks is copied (``.contiguous()`` /
  ``.detach()`` / NumPy), and float32 can be promoted with ``dtype``.
* :func:`to_torch` — ``torch.from_dlpack(jax_array)``; falls back to a NumPy
  copy where DLPack export fails (e.g. a JAX array on a device torch lacks).

Never write in place into a tensor that came from JAX (or vice versa): the
buffer is shared and JAX assumes its arrays are immutable.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import torch

__all__ = ["to_jax", "to_torch"]


def to_jax(t: torch.Tensor, dtype: Any = None) -> jax.Array:
    """torch tensor → JAX array (shared memory when contiguous, else a copy)."""
    if not isinstance(t, torch.Tensor):
        return jnp.asarray(t, dtype=dtype)
    t = t.detach()
    if not t.is_contiguous():
        t = t.contiguous()
    try:
        out = jax.dlpack.from_dlpack(t)
    except Exception:  # unsupported dtype/device: copy through NumPy
        out = jnp.asarray(t.cpu().numpy())
    return out if dtype is None or out.dtype == dtype else out.astype(dtype)


def to_torch(x: jax.Array) -> torch.Tensor:
    """JAX array → torch tensor (shared memory through DLPack, else a NumPy copy)."""
    try:
        return torch.from_dlpack(x)
    except Exception:
        return torch.as_tensor(np.asarray(x))
