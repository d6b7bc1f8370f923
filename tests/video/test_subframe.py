"""Sub-frame resampling of corners onto the reference's frame times (truth: an analytic trajectory)."""

import numpy as np
import pytest

from tensorhand.video.subframe import resample_to_reference_times, subframe_shifts


def _track(times: np.ndarray, moving: bool) -> np.ndarray:
    """(T, 4, 2) corners of a square moving at constant image velocity (or static) at the given frame times."""
    base = np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 20.0], [0.0, 20.0]]) + 500.0
    v = np.array([3.5, -1.25]) if moving else np.zeros(2)
    return base[None] + times[:, None, None] * v[None, None]


def test_linear_motion_is_recovered_and_static_markers_unchanged():
    F = 30
    exact = np.array([0.0, 3.3, -6.45, 2.04])            # audio offsets (frames); the last one nearly integer
    rounded = np.round(exact)
    shift = subframe_shifts(exact, rounded)
    k = np.arange(F, dtype=np.float64)
    corners = np.full((F, 4, 2, 4, 2), np.nan)
    truth = np.full_like(corners, np.nan)
    for j in range(4):
        for m, moving in enumerate((True, False)):
            corners[:, j, m] = _track(k + rounded[j], moving)     # what the camera's frames hold (rounded alignment)
            truth[:, j, m] = _track(k + exact[j], moving)         # the corners at the reference's frame times
    out, interp = resample_to_reference_times(corners, shift)
    inner = slice(1, F - 1)
    # moving marker: exact at the reference times (interior frames; the edge neighbour is outside the session)
    np.testing.assert_allclose(out[inner, :3, 0], truth[inner, :3, 0], atol=1e-9)
    assert interp[inner, 1:3].all() and not interp[:, 0].any()
    # without resampling the moving marker is off by |δ| × velocity (so the check can fail)
    assert np.abs(corners[inner, 1, 0] - truth[inner, 1, 0]).max() > 1.0
    # static marker: unchanged everywhere
    np.testing.assert_allclose(out[:, :, 1], corners[:, :, 1], atol=1e-12)
    # |δ| = 0.04 < default min_shift: the camera keeps its frames bit for bit
    np.testing.assert_array_equal(out[:, 3], corners[:, 3])


def test_missing_neighbour_falls_back_to_the_nearest_frame_or_nan():
    F = 6
    corners = np.zeros((F, 1, 1, 4, 2)) + np.arange(F, dtype=np.float64)[:, None, None, None, None]
    corners[3] = np.nan                                    # frame 3 not detected
    out, interp = resample_to_reference_times(corners, np.array([0.4]))
    assert out[2, 0, 0, 0, 0] == 2.0 and not interp[2, 0, 0]   # its neighbour (3) is missing: nearest frame
    assert out[1, 0, 0, 0, 0] == pytest.approx(1.4) and interp[1, 0, 0]
    assert np.isnan(out[3]).all() and out[5, 0, 0, 0, 0] == 5.0  # the last frame has no neighbour
    out_nan, _ = resample_to_reference_times(corners, np.array([0.4]), fallback="nan")
    assert np.isnan(out_nan[2]).all() and np.isnan(out_nan[5]).all()
    back, _ = resample_to_reference_times(corners, np.array([-0.25]))
    assert back[2, 0, 0, 0, 0] == pytest.approx(1.75)


def test_shape_is_checked():
    with pytest.raises(Exception, match="shift"):
        resample_to_reference_times(np.zeros((3, 2, 1, 4, 2)), np.zeros(3))
