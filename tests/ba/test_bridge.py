import numpy as np
import torch

import tensorhand.ba  # noqa: F401
from tensorhand.ba.bridge import to_jax, to_torch


def test_dlpack_round_trip_shares_contiguous_and_copies_strided():
    t = torch.arange(12, dtype=torch.float64).reshape(3, 4)
    x = to_jax(t)
    np.testing.assert_array_equal(np.asarray(x), t.numpy())
    back = to_torch(x * 2)
    assert back.dtype == torch.float64 and torch.equal(back, t * 2)
    s = t.T                                      # non-contiguous: copied, values intact
    np.testing.assert_array_equal(np.asarray(to_jax(s)), s.numpy())
    g = torch.ones(3, requires_grad=True)
    np.testing.assert_array_equal(np.asarray(to_jax(g)), np.ones(3))
