"""Exceptions raised at the boundaries of tensorhand.

Pure batched maths never raises for degenerate *data* (it returns NaN and
masks); these errors are for bad *input*: wrong shapes, malformed files,
unknown names.
"""

from __future__ import annotations


class TensorhandError(Exception):
    """Base class of every error tensorhand raises on purpose."""


class InputError(TensorhandError, ValueError):
    """Bad input: a file, key, shape, name or value that cannot be used.

    The message names what is wrong (file, key, camera, marker, frame) and
    what was expected.
    """


class ShapeError(InputError):
    """A tensor has the wrong shape at a public boundary."""
