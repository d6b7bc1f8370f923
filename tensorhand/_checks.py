"""The one shape-check helper used at every public boundary (kornia style).

``check_shape(x, "F C M 4 2", "corners")`` checks the rank and the fixed sizes
and returns the sizes bound to the letters; ``"*"`` as the first token accepts
any number of leading dimensions. Letters seen twice in a call must agree.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Mapping

from .errors import ShapeError

if TYPE_CHECKING:  # only for the annotations: the check reads ``.shape``, so io/ and the workers stay torch-free
    import numpy as np
    import torch

__all__ = ["check_shape"]


def check_shape(
    x: torch.Tensor | np.ndarray,
    spec: str,
    name: str,
    bound: Mapping[str, int] | None = None,
) -> dict[str, int]:
    """Check ``x`` against a shape spec like ``"F C M 4 2"`` or ``"* 3 3"``.

    Args:
        x: tensor or array to check.
        spec: space-separated tokens: integers are exact sizes, names bind a
            size (the same name must have the same size), ``*`` (first token
            only) matches any leading dimensions.
        name: what to call ``x`` in the error message.
        bound: sizes already bound by earlier checks (e.g. ``{"C": 5}``).

    Returns:
        The sizes bound to the names, merged with ``bound``.

    Raises:
        ShapeError: naming ``name``, the expected spec and the actual shape.
    """
    if not hasattr(x, "shape"):
        raise ShapeError(f"{name}: expected an array of shape ({spec}), got {type(x).__name__}")
    tokens = spec.split()
    shape = tuple(int(s) for s in x.shape)
    sizes = dict(bound or {})
    star = bool(tokens) and tokens[0] == "*"
    if star:
        tokens = tokens[1:]
        if len(shape) < len(tokens):
            raise ShapeError(f"{name}: expected shape (..., {' '.join(tokens)}), got {shape}")
        tail = shape[len(shape) - len(tokens):]
    else:
        if len(shape) != len(tokens):
            raise ShapeError(f"{name}: expected shape ({spec}) with {len(tokens)} dims, got {shape}")
        tail = shape
    for tok, n in zip(tokens, tail):
        if tok.lstrip("-").isdigit():
            if int(tok) != n:
                raise ShapeError(f"{name}: expected shape ({spec}), got {shape} (size {n} where {tok} is required)")
        elif tok in sizes and sizes[tok] != n:
            raise ShapeError(f"{name}: expected shape ({spec}) with {tok}={sizes[tok]}, got {shape}")
        else:
            sizes[tok] = n
    return sizes

