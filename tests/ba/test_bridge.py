import numpy as np
import torch

import tensorhand.ba  # noqa: F401
from tensorhand.ba.bridge import to_jax, to_torch


def test_dlpack_round_trip_shares_contiguous_and_copies_strided():
    t = torch.arange(12, dtype=torch.float64).reshape(3, 4)
    x = to_jax(t)
    np.testing.assert_array_equal(np.asarray(x), t.numpy())
    assert x.unsafe_buffer_pointer() == t.data_ptr()          # the same memory, not a copy
    y = x * 2
    back = to_torch(y)
    assert back.dtype == torch.float64 and torch.equal(back, t * 2)
    assert back.data_ptr() == y.unsafe_buffer_pointer()       # and back without a copy
    s = t.T                                      # non-contiguous: copied, values intact
    xs = to_jax(s)
    np.testing.assert_array_equal(np.asarray(xs), s.numpy())
    assert xs.unsafe_buffer_pointer() != s.data_ptr()
    g = torch.ones(3, requires_grad=True)
    np.testing.assert_array_equal(np.asarray(to_jax(g)), np.ones(3))
