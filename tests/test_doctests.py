"""The ``Examples:`` in the docstrings of the main public functions run as tests.

Listed modules rather than ``--doctest-modules`` over the package, so that ``python -m pytest -q`` stays the test
command without importing every module (JAX, plotly, the CLI) for it. A module listed here must keep at least one
example, so that dropping them all fails too.
"""

import doctest
import importlib

import pytest

MODULES = [
    "tensorhand.geometry.rotations",
    "tensorhand.geometry.square",
    "tensorhand.geometry.camera_graph",
    "tensorhand.geometry.camera",
    "tensorhand.geometry.planar",
    "tensorhand.pose",
    "tensorhand.angles",
    "tensorhand.intercalib",
    "tensorhand.selection",
]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    mod = importlib.import_module(name)
    res = doctest.testmod(mod, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, verbose=False)
    assert res.attempted > 0, f"{name}: no docstring examples"
    assert res.failed == 0, f"{name}: {res.failed} of {res.attempted} docstring examples failed (printed above)"
